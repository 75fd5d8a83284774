"""LaProp with adaptive gradient clipping and linear warm-up (``docs/design/agents.md`` §5)."""
from __future__ import annotations

import torch


class LaProp(torch.optim.Optimizer):
    """LaProp (Ziyin et al. 2020): normalise the gradient by its RMS, then apply momentum.

    v = b2 v + (1 - b2) g^2;  m = b1 m + (1 - b1) g / (sqrt(v / (1 - b2^t)) + eps);
    p -= lr * m / (1 - b1^t). Before that, adaptive gradient clipping per tensor scales g so
    that ||g|| <= agc * max(||p||, pmin), and the learning rate warms up linearly.
    """

    def __init__(self, params, lr: float, betas=(0.9, 0.999), eps: float = 1e-20,
                 agc: float = 0.3, agc_pmin: float = 1e-3, warmup: int = 0):
        defaults = dict(lr=lr, betas=tuple(betas), eps=eps, agc=agc, agc_pmin=agc_pmin,
                        warmup=warmup)
        super().__init__(params, defaults)

    @torch.no_grad()
    def step(self, closure=None):
        for group in self.param_groups:
            b1, b2 = group["betas"]
            for p in group["params"]:
                if p.grad is None:
                    continue
                g = p.grad
                if group["agc"] > 0:
                    limit = group["agc"] * p.norm().clamp(min=group["agc_pmin"])
                    gnorm = g.norm()
                    g = g * (limit / gnorm.clamp(min=1e-12)).clamp(max=1.0)
                state = self.state[p]
                if not state:
                    state["step"] = torch.zeros((), dtype=torch.float64)
                    state["m"] = torch.zeros_like(p)
                    state["v"] = torch.zeros_like(p)
                state["step"] += 1
                t = float(state["step"])
                v, m = state["v"], state["m"]
                v.mul_(b2).addcmul_(g, g, value=1 - b2)
                denom = (v / (1 - b2**t)).sqrt_().add_(group["eps"])
                m.mul_(b1).add_(g / denom, alpha=1 - b1)
                lr = group["lr"] * (min(1.0, t / group["warmup"]) if group["warmup"] else 1.0)
                p.add_(m, alpha=-lr / (1 - b1**t))
        return None
