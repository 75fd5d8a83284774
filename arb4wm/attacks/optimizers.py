"""FGSM, PGD and MI-FGSM: one L-inf loop for all (paper §4.5, Algorithm 1); APGD, the
parameter-free attack with restarts (Croce & Hein 2020), for the ``strong`` setting.

``loss_fn`` maps a batch of images (B, 3, 64, 64) in [0, 1] to per-sample losses (B,) to
*maximise*; every optimizer returns the perturbed batch, projected onto the eps-ball around ``x``
and onto [0, 1]. The update order follows the reference formulation (Madry et al. for PGD, Dong
et al. for MI-FGSM), so the perturbations equal torchattacks' to float precision (tested).
"""
from __future__ import annotations

import torch

from ..agents.nets import rand


def check_eps(eps: float) -> float:
    eps = float(eps)
    if not 0.0 <= eps <= 1.0:
        raise ValueError(f"eps={eps} outside [0, 1] (budgets are on the [0, 1] pixel scale)")
    return eps


def _project(x_adv: torch.Tensor, x: torch.Tensor, eps: float) -> torch.Tensor:
    delta = torch.clamp(x_adv - x, min=-eps, max=eps)
    return torch.clamp(x + delta, min=0.0, max=1.0)


def attack_loop(loss_fn, x: torch.Tensor, eps: float, alpha: float, steps: int,
                random_start: bool | torch.Tensor = False, decay: float | None = None,
                generator: torch.Generator | None = None) -> torch.Tensor:
    """The one loop. ``decay`` set = MI-FGSM momentum on L1-normalised gradients.
    ``random_start``: for every sample, or a (B,) bool tensor naming the samples that take it
    (the noise is drawn for all; per-row generators make each row's draw its own)."""
    eps = check_eps(eps)
    x = x.detach()
    if eps == 0.0 or alpha == 0.0 or steps <= 0:
        return x.clone()
    x_adv = x.clone()
    mask = random_start if isinstance(random_start, torch.Tensor) else None
    if mask is not None or random_start:
        noise = rand(x.shape, generator=generator, device=x.device, dtype=x.dtype)
        started = torch.clamp(x_adv + (2 * noise - 1) * eps, 0.0, 1.0)
        x_adv = started if mask is None else torch.where(mask.view(-1, 1, 1, 1), started, x_adv)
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


def pgd_madry(loss_fn, x: torch.Tensor, eps: float, alpha: float | None = None,
              steps: int = 10, random_start: bool = False,
              generator: torch.Generator | None = None) -> torch.Tensor:
    """PGD with a step that can use the whole budget: alpha = 2.5 eps / steps (Madry et al.
    2018), so a pixel can cross the eps-ball from a random start; the ``strong`` setting's PGD.
    The paper's eps / 10 moves a pixel at most eps in 10 steps in all."""
    alpha = 2.5 * eps / max(steps, 1) if alpha is None else alpha
    return attack_loop(loss_fn, x, eps, alpha, steps, random_start=random_start,
                       generator=generator)


def mifgsm(loss_fn, x: torch.Tensor, eps: float, alpha: float | None = None, steps: int = 10,
           decay: float = 1.0, random_start: bool = False,
           generator: torch.Generator | None = None) -> torch.Tensor:
    """Momentum iterative FGSM (Dong et al. 2018), for transfer; decay 1.0."""
    alpha = eps / 10 if alpha is None else alpha
    return attack_loop(loss_fn, x, eps, alpha, steps, random_start=random_start, decay=decay,
                       generator=generator)


def _clip(x_new: torch.Tensor, x: torch.Tensor, eps: float) -> torch.Tensor:
    """Onto the eps-ball around x and [0, 1], as min/max of the bounds (APGD's form)."""
    return torch.clamp(torch.minimum(torch.maximum(x_new, x - eps), x + eps), 0.0, 1.0)


def apgd_checkpoints(steps: int) -> list[int]:
    """The iterations (0-based) after which APGD checks its progress: the first period is
    p1 = 0.22 * steps, each next one 0.03 * steps shorter, never below 0.06 * steps (Croce &
    Hein 2020, §3.2, rounded down, at least 1)."""
    period, shrink, floor = (max(int(f * steps), 1) for f in (0.22, 0.03, 0.06))
    marks, at = [], period - 1
    while at < steps:
        marks.append(at)
        period = max(period - shrink, floor)
        at += period
    return marks


def _apgd_run(loss_fn, x, eps, steps, rho, generator):
    """One APGD run from a random start; returns the best iterate and its loss (per sample)."""
    b = x.shape[0]
    rows = (b,) + (1,) * (x.dim() - 1)

    def value_and_grad(xa):
        xa = xa.detach().requires_grad_(True)
        loss = loss_fn(xa)
        assert loss.shape == (b,), f"loss_fn must return per-sample losses, got {loss.shape}"
        (grad,) = torch.autograd.grad(loss.sum(), xa)
        return loss.detach(), grad.detach()

    # a random start on the sphere of the L-inf ball: each sample's largest |delta| is eps
    t = 2 * rand(x.shape, generator=generator, device=x.device, dtype=x.dtype) - 1
    x_adv = (x + eps * t / t.reshape(b, -1).abs().amax(1).reshape(rows)).clamp(0.0, 1.0)
    loss, grad = value_and_grad(x_adv)
    x_best, grad_best, loss_best = x_adv.clone(), grad.clone(), loss.clone()
    step = torch.full(rows, 2.0 * eps, device=x.device, dtype=x.dtype)  # eta = 2 eps
    x_old = x_adv.clone()
    checks = set(apgd_checkpoints(steps))
    since = last = 0  # the iterate count at the last checkpoint: 0 = the start
    history = [loss]  # f(x^(0)), f(x^(1)), ...
    best_at_check = loss_best.clone()
    halved_at_check = torch.ones(b, dtype=torch.bool, device=x.device)
    for i in range(steps):
        momentum = x_adv - x_old
        x_old = x_adv
        a = 0.75 if i > 0 else 1.0  # no momentum on the first step
        z = _clip(x_adv + step * grad.sign(), x, eps)
        x_adv = _clip(x_adv + a * (z - x_adv) + (1 - a) * momentum, x, eps)
        loss, grad = value_and_grad(x_adv)
        history.append(loss)
        better = loss > loss_best
        x_best = torch.where(better.reshape(rows), x_adv, x_best)
        grad_best = torch.where(better.reshape(rows), grad, grad_best)
        loss_best = torch.where(better, loss, loss_best)
        since += 1
        if i in checks:
            # condition 1: the loss rose in at most rho of the steps since the last checkpoint;
            # condition 2: the step was not halved then and the best loss has not improved since
            rises = sum((history[j] > history[j - 1]).to(x.dtype)
                        for j in range(last + 1, i + 2))
            halve = (rises <= rho * since) | (~halved_at_check & (best_at_check >= loss_best))
            halved_at_check, best_at_check = halve, loss_best.clone()
            step = torch.where(halve.reshape(rows), step / 2, step)
            # restart a halved sample from its best point
            x_adv = torch.where(halve.reshape(rows), x_best, x_adv)
            grad = torch.where(halve.reshape(rows), grad_best, grad)
            since, last = 0, i + 1
    return x_best, loss_best


def apgd(loss_fn, x: torch.Tensor, eps: float, steps: int = 10, restarts: int = 1,
         rho: float = 0.75, generator: torch.Generator | None = None) -> torch.Tensor:
    """APGD under L-inf (Croce & Hein 2020, Algorithm 1): step size 2 eps, halved at
    checkpoints where progress stalled (then restarted from the best point), momentum 0.75,
    the best iterate kept; ``restarts`` random starts, each sample keeps its best. Each run
    costs ``steps + 1`` forward/backward passes (the start is evaluated too).

    One detail differs from torchattacks' and AutoAttack's code: their first checkpoint
    counts a rise of the loss from 0 (an empty log entry) to the first iterate; here it is
    from the start's loss, as the paper defines it. The two agree whenever the objective is
    positive at the start and the first step does not lower it (tested against torchattacks)."""
    eps = check_eps(eps)
    x = x.detach()
    if eps == 0.0 or steps <= 0:
        return x.clone()
    best, best_loss = None, None
    for _ in range(int(restarts)):
        x_run, loss_run = _apgd_run(loss_fn, x, eps, int(steps), rho, generator)
        if best is None:
            best, best_loss = x_run, loss_run
        else:
            better = loss_run > best_loss
            best = torch.where(better.reshape((-1,) + (1,) * (x.dim() - 1)), x_run, best)
            best_loss = torch.where(better, loss_run, best_loss)
    return best.detach()


OPTIMIZERS = {"fgsm": fgsm, "pgd": pgd, "mifgsm": mifgsm, "pgd_madry": pgd_madry, "apgd": apgd}
# The named attack settings: the optimizers a table's attacks come from, one single-step and one
# iterative each, so Eq. 15's average weighs them alike. ``paper`` is the paper's protocol
# exactly (FGSM alpha = eps; PGD 10 steps of eps / 10); ``strong`` replaces PGD by APGD (step
# size adapted, momentum, restarts, the best iterate kept), the comparison the standard profile
# pre-registers (apgd against pgd cells, paired by seed). ``pgd_madry`` (PGD whose step can use
# the whole budget) is an optimizer in no setting; MI-FGSM is the transfer attack.
SETTINGS = {"paper": ("fgsm", "pgd"), "strong": ("fgsm", "apgd")}


def check_setting(name: str) -> tuple[str, ...]:
    if name not in SETTINGS:
        raise ValueError(f"unknown attack setting {name!r}; valid settings: {', '.join(SETTINGS)}")
    return SETTINGS[name]


def uniform_noise(x: torch.Tensor, eps: float, generator: torch.Generator | None = None):
    """The random baseline: uniform noise in the eps-ball, clipped to [0, 1]."""
    eps = check_eps(eps)
    noise = rand(x.shape, generator=generator, device=x.device, dtype=x.dtype)
    return torch.clamp(x + (2 * noise - 1) * eps, 0.0, 1.0)
