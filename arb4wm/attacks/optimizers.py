"""FGSM, PGD and MI-FGSM: one L-inf loop for all (paper §4.5, Algorithm 1).

``loss_fn`` maps a batch of images (B, 3, 64, 64) in [0, 1] to per-sample losses (B,) to
*maximise*; every optimizer returns the perturbed batch, projected onto the eps-ball around ``x``
and onto [0, 1]. The update order follows the reference formulation (Madry et al. for PGD, Dong
et al. for MI-FGSM), so the perturbations equal torchattacks' to float precision (tested).
"""
from __future__ import annotations

import torch

from ..agents.nets import rand


def _check_eps(eps: float) -> float:
    eps = float(eps)
    if not 0.0 <= eps <= 1.0:
        raise ValueError(f"eps={eps} outside [0, 1] (budgets are on the [0, 1] pixel scale)")
    return eps


def _project(x_adv: torch.Tensor, x: torch.Tensor, eps: float) -> torch.Tensor:
    delta = torch.clamp(x_adv - x, min=-eps, max=eps)
    return torch.clamp(x + delta, min=0.0, max=1.0)


def attack_loop(loss_fn, x: torch.Tensor, eps: float, alpha: float, steps: int,
                random_start: bool = False, decay: float | None = None,
                generator: torch.Generator | None = None) -> torch.Tensor:
    """The one loop. ``decay`` set = MI-FGSM momentum on L1-normalised gradients."""
    eps = _check_eps(eps)
    x = x.detach()
    if eps == 0.0 or alpha == 0.0 or steps <= 0:
        return x.clone()
    x_adv = x.clone()
    if random_start:
        noise = rand(x.shape, generator=generator, device=x.device, dtype=x.dtype)
        x_adv = torch.clamp(x_adv + (2 * noise - 1) * eps, 0.0, 1.0)
    momentum = torch.zeros_like(x)
    for _ in range(steps):
        x_adv.requires_grad_(True)
        loss = loss_fn(x_adv)
        assert loss.shape == (x.shape[0],), f"loss_fn must return per-sample losses, got {loss.shape}"
        (grad,) = torch.autograd.grad(loss.sum(), x_adv)
        if decay is not None:
            # a sample whose gradient is exactly zero keeps its momentum (0/0 would make it NaN,
            # sign(NaN) = 0, and freeze the sample for the rest of the loop)
            grad = grad / grad.abs().mean(dim=(1, 2, 3), keepdim=True).clamp(min=1e-12)
            grad = grad + momentum * decay
            momentum = grad
        x_adv = x_adv.detach() + alpha * grad.sign()
        x_adv = _project(x_adv, x, eps).detach()
    return x_adv


def fgsm(loss_fn, x: torch.Tensor, eps: float, random_start: bool = False,
         generator: torch.Generator | None = None) -> torch.Tensor:
    """Single step, alpha = eps (Goodfellow et al.). ``random_start`` for zero-gradient losses."""
    return attack_loop(loss_fn, x, eps, eps, 1, random_start=random_start, generator=generator)


def pgd(loss_fn, x: torch.Tensor, eps: float, alpha: float | None = None, steps: int = 10,
        random_start: bool = False, generator: torch.Generator | None = None) -> torch.Tensor:
    """Projected gradient ascent, default 10 steps of alpha = eps / 10 (the paper's setting)."""
    alpha = eps / 10 if alpha is None else alpha
    return attack_loop(loss_fn, x, eps, alpha, steps, random_start=random_start,
                       generator=generator)


def mifgsm(loss_fn, x: torch.Tensor, eps: float, alpha: float | None = None, steps: int = 10,
           decay: float = 1.0, random_start: bool = False,
           generator: torch.Generator | None = None) -> torch.Tensor:
    """Momentum iterative FGSM (Dong et al. 2018), for transfer; decay 1.0."""
    alpha = eps / 10 if alpha is None else alpha
    return attack_loop(loss_fn, x, eps, alpha, steps, random_start=random_start, decay=decay,
                       generator=generator)


OPTIMIZERS = {"fgsm": fgsm, "pgd": pgd, "mifgsm": mifgsm}


def uniform_noise(x: torch.Tensor, eps: float, generator: torch.Generator | None = None):
    """The random baseline: uniform noise in the eps-ball, clipped to [0, 1]."""
    eps = _check_eps(eps)
    noise = rand(x.shape, generator=generator, device=x.device, dtype=x.dtype)
    return torch.clamp(x + (2 * noise - 1) * eps, 0.0, 1.0)
