"""A model-free pixel actor-critic, plugged into arb4wm the way a user would (README, "Your own
agent"): a small CNN from the 64x64 frame to a bounded-normal policy and a value, with no latent
state or world model. ``ARB4WM_PLUGINS=pixel_actor_critic`` (this folder on PYTHONPATH) makes
notebooks, grid workers and the testing interface load its checkpoints.
"""
from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn as nn

import arb4wm
from arb4wm.protocol import Stateless


@dataclass
class Output:
    mean: torch.Tensor  # (B, A) the action taken when evaluating, in [-1, 1]
    std: torch.Tensor  # (B, A)
    value: torch.Tensor  # (B,)
    action: torch.Tensor  # (B, A)


class PixelActorCritic(nn.Module):
    def __init__(self, action_dim: int, width: int = 16):
        super().__init__()
        self.action_dim = action_dim
        self.body = nn.Sequential(
            nn.Conv2d(3, width, 4, stride=4), nn.ReLU(),  # 64 -> 16
            nn.Conv2d(width, width, 4, stride=4), nn.ReLU(),  # 16 -> 4
            nn.Flatten(), nn.Linear(width * 16, 64), nn.ReLU())
        self.policy = nn.Linear(64, 2 * action_dim)
        self.critic = nn.Linear(64, 1)

    @property
    def device(self) -> torch.device:
        return next(self.parameters()).device

    def initial_state(self, batch: int):
        return Stateless()

    def observe(self, image, state, is_first, explore=False, generator=None):
        x = self.body(image - 0.5)
        mu, s = self.policy(x).chunk(2, -1)
        mean, std = torch.tanh(mu), 0.9 * torch.sigmoid(s + 2) + 0.1
        action = mean
        if explore:
            noise = torch.randn(mean.shape, generator=generator, device=mean.device)
            action = (mean + std * noise).clamp(-1, 1)
        return Output(mean=mean, std=std, value=self.critic(x)[:, 0], action=action), state


arb4wm.agents.register_agent("pixel-ac", lambda config: PixelActorCritic(config["action_dim"]))
