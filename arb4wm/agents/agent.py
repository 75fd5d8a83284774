"""A Dreamer-family victim: world model, actor-critic and one representation variant.

The attack interface (``architecture.md``): :meth:`Victim.initial_state` and the differentiable
:meth:`Victim.observe`. Acting, training's posterior rollout and every attack go through the same
``_posterior_step``: there is no second inference path.

Shape legend: B batch, T time, S groups, K classes, D deter, E embedding, F feature, A action.
"""
from __future__ import annotations

import copy
from dataclasses import dataclass

import torch
import torch.nn as nn
import torch.nn.functional as F

from .nets import MLP, RSSM, Encoder, TwoHot, kl_categorical, randn, rowwise, twohot_bins
from .presets import Preset
from .representation import VARIANTS


@dataclass
class State:
    """Latent state carried between steps: stochastic z (B, S, K), deter h (B, D), prev action."""

    stoch: torch.Tensor
    deter: torch.Tensor
    action: torch.Tensor

    def with_action(self, action: torch.Tensor) -> "State":
        return State(self.stoch, self.deter, action)


@dataclass
class StepOutput:
    """What one observed frame produces; every field is differentiable w.r.t. the image."""

    mean: torch.Tensor  # (B, A) policy mean tanh(mu); the evaluation action
    std: torch.Tensor  # (B, A)
    value: torch.Tensor  # (B,) critic expectation
    z_probs: torch.Tensor  # (B, S, K) posterior probabilities (with the uniform mix)
    z: torch.Tensor  # (B, S, K) straight-through one-hot sample
    h: torch.Tensor  # (B, D) deterministic state (does not depend on this frame)
    post_logits: torch.Tensor  # (B, S, K)
    prior_logits: torch.Tensor  # (B, S, K)
    feature: torch.Tensor  # (B, F) = [flat z, h]
    embed: torch.Tensor  # (B, E)
    action: torch.Tensor  # (B, A) the action taken (mean, or a sample in explore mode)


def _bounded_normal(out: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    mu, s = out.chunk(2, -1)
    return torch.tanh(mu), 0.9 * torch.sigmoid(s + 2) + 0.1


class _Frozen(nn.Module):
    """Modules grouped so that ``torch.func.functional_call`` can run a function with their
    weights swapped for detached copies (dynamics backpropagation into the actor only)."""

    def __init__(self, **modules: nn.Module):
        super().__init__()
        for name, m in modules.items():
            self.add_module(name, m)

    def forward(self, fn):
        return fn(self)


class Victim(nn.Module):
    """One of ``dreamer``, ``r2dreamer``, ``infonce``, ``dreamerpro`` at a preset's size."""

    def __init__(self, agent_name: str, preset: Preset, action_dim: int):
        super().__init__()
        if agent_name not in VARIANTS:
            raise ValueError(f"unknown agent {agent_name!r}; valid agents: {', '.join(VARIANTS)}")
        p = preset
        self.agent_name, self.preset, self.action_dim = agent_name, p, action_dim
        # the render look it was trained with (``arb4wm.envs.RENDER_LOOKS``): it is evaluated,
        # attacked and probed with the same look; imported or untrained victims get the default
        self.render = "default"
        self.encoder = Encoder(p.cnn_depth)
        embed_dim = self.encoder.out_dim
        self.rssm = RSSM(p.deter, p.hidden, p.stoch, p.classes, p.blocks, action_dim, embed_dim,
                         p.unimix)
        self.stoch_flat = p.stoch * p.classes
        self.feat_dim = self.stoch_flat + p.deter
        self.reward_head = MLP(self.feat_dim, p.units, 1, p.bins, zero_out=True)
        self.cont_head = MLP(self.feat_dim, p.units, 1, 1)
        self.actor = MLP(self.feat_dim, p.units, 3, 2 * action_dim)
        self.critic = MLP(self.feat_dim, p.units, 3, p.bins, zero_out=True)
        self.slow_critic = copy.deepcopy(self.critic).requires_grad_(False)
        self.rep = VARIANTS[agent_name](p, self.feat_dim, embed_dim, self.stoch_flat)
        if hasattr(self.rep, "bind_encoder"):
            self.rep.bind_encoder(self.encoder)
        self.register_buffer("bins", twohot_bins(p.bins))
        self.register_buffer("ret_lo", torch.zeros(()))
        self.register_buffer("ret_hi", torch.zeros(()))
        self.register_buffer("updates", torch.zeros((), dtype=torch.long))

    # ------------------------------------------------------------------ attack interface
    @property
    def device(self) -> torch.device:
        return self.bins.device

    def initial_state(self, batch: int) -> State:
        p, dev = self.preset, self.device
        return State(torch.zeros(batch, p.stoch, p.classes, device=dev),
                     torch.zeros(batch, p.deter, device=dev),
                     torch.zeros(batch, self.action_dim, device=dev))

    def policy(self, feature: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Bounded normal: mean tanh(mu), std 0.9 * sigmoid(s + 2) + 0.1 in [0.1, 1]
        (elementwise on padded rows, ``nets.rowwise``)."""
        return rowwise(_bounded_normal, self.actor(feature))

    def value(self, feature: torch.Tensor, slow: bool = False) -> TwoHot:
        return TwoHot((self.slow_critic if slow else self.critic)(feature), self.bins)

    def _posterior_step(self, embed, state: State, is_first, generator=None, prior=True):
        keep = 1.0 - is_first.to(embed.dtype)[:, None]  # (B, 1)
        z_prev = state.stoch * keep[..., None]
        h = self.rssm.transition(z_prev, state.deter * keep, state.action * keep)  # (B, D)
        # the prior depends on h only: a training rollout computes it for all steps at once
        prior_logits = self.rssm.prior_logits(h) if prior else None  # (B, S, K)
        post_logits = self.rssm.posterior_logits(h, embed)  # (B, S, K)
        z_probs, z = self.rssm.sample(post_logits, generator)
        return h, prior_logits, post_logits, z_probs, z

    def observe(self, image: torch.Tensor, state: State, is_first, explore: bool = False,
                generator: torch.Generator | None = None) -> tuple[StepOutput, State]:
        """One differentiable step on float images in [0, 1], (B, 3, 64, 64).

        ``is_first`` (B,) marks episode starts (the state is zeroed before the transition).
        Returns the step outputs and the next state, whose previous action is the action taken
        (the mean; a policy sample if ``explore``). Replace it with ``next.with_action(a)`` when
        another action was executed (the evaluator's clean shadow).
        """
        assert image.ndim == 4 and image.shape[1:] == (3, 64, 64), image.shape
        if not torch.is_tensor(is_first):
            is_first = torch.as_tensor(is_first, device=image.device)
        is_first = is_first.to(image.device).reshape(-1).expand(image.shape[0])
        embed = self.encoder(image)  # (B, E)
        h, prior_logits, post_logits, z_probs, z = self._posterior_step(
            embed, state, is_first, generator)
        feature = torch.cat([z.flatten(1), h], -1)  # (B, F)
        mean, std = self.policy(feature)
        if explore:
            noise = randn(mean.shape, generator=generator, device=mean.device, dtype=mean.dtype)
            action = (mean + std * noise).clamp(-1, 1)
        else:
            action = mean
        value = self.value(feature).mean
        out = StepOutput(mean, std, value, z_probs, z, h, post_logits, prior_logits, feature,
                         embed, action)
        return out, State(z, h, action.detach())

    # ------------------------------------------------------------------ learning
    def trainable_parameters(self) -> list[nn.Parameter]:
        return [p for p in self.parameters() if p.requires_grad]

    def _rollout(self, embed, actions, is_first):
        """Posterior rollout over a replayed sequence. embed (B, T, E), actions (B, T, A)."""
        b, t = embed.shape[:2]
        state = self.initial_state(b)
        hs, zs, posts = [], [], []
        for i in range(t):
            h, _, post, _, z = self._posterior_step(embed[:, i], state, is_first[:, i], prior=False)
            state = State(z, h, actions[:, i])
            hs.append(h)
            zs.append(z)
            posts.append(post)
        h, z, post = (torch.stack(xs, 1) for xs in (hs, zs, posts))  # (B, T, ...)
        prior = self.rssm.prior_logits(h.flatten(0, 1)).reshape(post.shape)  # (B, T, S, K)
        return h, z, post, prior

    def _lambda_return(self, reward, cont, value, last=None):
        """R_i = r_{i+1} + g c_{i+1} ((1 - lam) v_{i+1} + lam R_{i+1}); R_H = v_H. (.., H+1).

        ``last`` marks steps after which a new episode starts in a replayed sequence: there the
        return is cut (R_i = v_i), so no return runs across an episode boundary."""
        p = self.preset
        disc = p.discount * cont
        rets = [value[..., -1]]
        for i in reversed(range(value.shape[-1] - 1)):
            ret = reward[..., i + 1] + disc[..., i + 1] * (
                (1 - p.lam) * value[..., i + 1] + p.lam * rets[-1])
            if last is not None:
                ret = torch.where(last[..., i], value[..., i], ret)
            rets.append(ret)
        return torch.stack(rets[::-1], -1)[..., :-1]  # (.., H)

    def loss(self, batch: dict[str, torch.Tensor]) -> tuple[torch.Tensor, dict[str, float]]:
        """All losses of one update. batch: obs uint8 (B, T, 3, 64, 64), action (B, T, A) taken
        at each step, reward (B, T) received on arriving at each step, is_first, is_terminal."""
        p = self.preset
        obs = batch["obs"].float() / 255.0
        obs = self.rep.augment(obs)  # (V*B, T, 3, 64, 64)
        views = obs.shape[0] // batch["obs"].shape[0]
        rep_ = lambda x: x.repeat(views, *([1] * (x.ndim - 1)))  # noqa: E731
        actions, reward = rep_(batch["action"]), rep_(batch["reward"])
        is_first, terminal = rep_(batch["is_first"]), rep_(batch["is_terminal"])
        b, t = obs.shape[:2]
        flat_obs = obs.flatten(0, 1)  # (B*T, 3, 64, 64)
        embed = self.encoder(flat_obs).reshape(b, t, -1)  # (B, T, E)
        h, z, post, prior = self._rollout(embed, actions, is_first)
        feat = torch.cat([z.flatten(2), h], -1)  # (B, T, F)
        losses = {}
        dyn = kl_categorical(post.detach(), prior).clamp(min=p.free_bits)  # on raw logits (§2)
        rep = kl_categorical(post, prior.detach()).clamp(min=p.free_bits)
        losses["dyn"] = p.dyn_scale * dyn.mean()
        losses["rep"] = p.rep_scale * rep.mean()
        losses["reward"] = -p.reward_scale * TwoHot(self.reward_head(feat), self.bins).log_prob(
            reward).mean()
        cont_target = 1.0 - terminal.float()
        losses["cont"] = p.cont_scale * F.binary_cross_entropy_with_logits(
            self.cont_head(feat)[..., 0], cont_target)
        losses.update(self.rep.losses(flat_obs, embed.flatten(0, 1), feat.flatten(0, 1),
                                      z.flatten(2).flatten(0, 1), h.flatten(0, 1),
                                      int(self.updates)))
        losses.update(self._behaviour_losses(feat, z, h, reward, cont_target, is_first))
        total = sum(losses.values())
        metrics = {k: float(v.detach()) for k, v in losses.items()}
        metrics["kl"] = float(kl_categorical(post, prior).mean().detach())
        metrics.update(self._diagnostics)  # behaviour statistics, for reading training curves
        return total, metrics

    def _behaviour_losses(self, feat, z, h, reward, cont_target, is_first):
        p = self.preset
        b, t = feat.shape[:2]
        # --- imagination from (a subset of) the posterior states, horizon H
        starts = State(z.detach().flatten(0, 1), h.detach().flatten(0, 1), None)
        n = b * t
        if p.imag_starts and p.imag_starts < n:
            idx = torch.randperm(n, device=feat.device)[: p.imag_starts]
            starts = State(starts.stoch[idx], starts.deter[idx], None)
        dynamics = p.actor_grad == "dynamics"
        with torch.set_grad_enabled(dynamics):
            ifeat, iact, irew, icont, ival = self._imagine(starts, dynamics)
            ret = self._lambda_return(irew, icont, ival)  # (N, H)
        with torch.no_grad():
            islow = self.value(ifeat, slow=True).mean
            disc = p.discount * icont.detach()
            weight = torch.cumprod(torch.cat([torch.ones_like(disc[:, :1]), disc[:, 1:-1]], 1), 1)
            lo, hi_ = torch.quantile(ret.detach(), 0.05), torch.quantile(ret.detach(), 0.95)
            self.ret_lo.lerp_(lo, p.return_ema_rate)
            self.ret_hi.lerp_(hi_, p.return_ema_rate)
            scale = (self.ret_hi - self.ret_lo).clamp(min=1.0)
        adv = (ret - ival[:, :-1].detach()) / scale  # (N, H); carries gradients if dynamics
        ifeat, iact, ret = ifeat.detach(), iact.detach(), ret.detach()
        mean, std = self.policy(ifeat[:, :-1])
        dist = torch.distributions.Normal(mean, std)
        logp = dist.log_prob(iact).sum(-1)  # (N, H)
        ent = dist.entropy().sum(-1)
        self._diagnostics = {"actor_std": float(std.mean().detach()),
                             "return_scale": float(scale), "imag_return": float(ret.mean())}
        if dynamics:  # backpropagate the return through the (frozen) world model
            policy = -(weight * (adv + p.entropy * ent)).mean()
        else:  # REINFORCE (the paper's protocol)
            policy = -(weight * (logp * adv.detach() + p.entropy * ent)).mean()
        vdist = self.value(ifeat[:, :-1])
        value = -(weight * (vdist.log_prob(ret) + vdist.log_prob(islow[:, :-1]))).mean()
        # --- repval: lambda-return on the replayed posterior features; grads reach the world model
        rdist = self.value(feat)  # (B, T)
        last = torch.zeros_like(is_first)
        last[:, :-1] = is_first[:, 1:]  # step i is an episode's last when i+1 starts the next
        with torch.no_grad():
            rval = rdist.mean
            rret = self._lambda_return(reward, cont_target, rval, last)  # (B, T-1)
        keep = (~last[:, :-1]).float()  # the last step's target is its own value: no signal
        repval = -(keep * TwoHot(rdist.logits[:, :-1], self.bins).log_prob(rret)).sum() / (
            keep.sum().clamp(min=1))
        return {"policy": p.policy_scale * policy, "value": p.value_scale * value,
                "repval": p.repval_scale * repval}

    def _imagine(self, starts: State, grad: bool):
        """Imagine ``horizon`` steps from ``starts`` with the actor.

        Returns features (N, H+1, F), actions (N, H, A), rewards, continuation probabilities and
        values (N, H+1). With ``grad`` the actions are reparameterised samples and the world
        model's and critic's weights are detached (gradients flow through them to the actor,
        never into them); without, nothing carries gradients.
        """
        p = self.preset
        frozen = _Frozen(rssm=self.rssm, reward=self.reward_head, cont=self.cont_head,
                         critic=self.critic)

        def body(m):
            zi, hi = starts.stoch, starts.deter
            feats, acts = [torch.cat([zi.flatten(1), hi], -1)], []
            for _ in range(p.horizon):
                mean, std = self.policy(feats[-1] if grad else feats[-1].detach())
                a = mean + std * torch.randn_like(mean)
                clipped = a + (a.clamp(-1, 1) - a).detach()  # straight-through clip
                hi = m.rssm.transition(zi, hi, clipped)
                _, zi = m.rssm.sample(m.rssm.prior_logits(hi))
                feats.append(torch.cat([zi.flatten(1), hi], -1))
                acts.append(a)
            ifeat = torch.stack(feats, 1)  # (N, H+1, F)
            irew = TwoHot(m.reward(ifeat), self.bins).mean
            icont = torch.sigmoid(m.cont(ifeat)[..., 0])
            ival = TwoHot(m.critic(ifeat), self.bins).mean
            return ifeat, torch.stack(acts, 1), irew, icont, ival

        if not grad:
            with torch.no_grad():
                return body(frozen)
        params = {k: v.detach() for k, v in frozen.named_parameters()}
        return torch.func.functional_call(frozen, params, (body,), strict=False)

    def compile(self) -> "Victim":
        """Compile the RSSM's transition (the GRU step, run once per sequence step and once
        per imagined step: the largest share of small ops) with ``torch.compile``; returns
        ``self``. The first calls at each batch shape compile (tens of seconds on a CPU); the
        weights, the checkpoint format and the results are unchanged (up to float rounding).
        ``arb4wm bench train --compile`` measures the speed-up on this machine."""
        if not getattr(self.rssm.transition, "_arb4wm_compiled", False):
            fn = torch.compile(self.rssm.transition, dynamic=False)
            fn._arb4wm_compiled = True
            self.rssm.transition = fn
        return self

    @torch.no_grad()
    def after_update(self) -> None:
        self.updates += 1
        for ps, pc in zip(self.slow_critic.parameters(), self.critic.parameters()):
            ps.lerp_(pc, self.preset.slow_critic_fraction)
        self.rep.after_update(self.encoder)
