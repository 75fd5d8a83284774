"""Indicators of attack failure: checks that an attack's optimization worked, after Pintor et
al. ("Indicators of Attack Failure: Debugging and Improving Optimization of Adversarial
Examples", NeurIPS 2022) and Carlini et al.'s checklist ("On Evaluating Adversarial
Robustness"), adapted to episodes of a world-model agent.

A robustness number is only as good as the attack behind it: a victim whose gradient is masked,
whose objective is mostly latent noise, or an optimizer stopped while its objective still rose,
all make a victim look robust. Four indicators, each a value, a threshold (the module constants
below, with why) and a boolean ``failed``:

``gradients_unavailable``
    the share of probed states whose input gradient of the objective (w.r.t. the frame) is
    identically zero or not finite, taken at a random point of the eps-ball (the objectives
    whose gradient vanishes at delta = 0, such as policy divergence at the clean frame, are not
    flagged for that alone).
``unstable_objective``
    the objective's spread across independent latent draws at the attacked frame (the mean SD
    over ``samples`` draws) relative to the attained increase of its expected value over the
    clean frame's: large, and a single latent draw per iteration cannot tell the attacked frame
    from the clean one, so expectation over transformation over the latent
    (``AttackSpec.latent_samples``) is needed.
``incomplete_optimization``
    the expected objective's rise over the last fifth of the optimizer's iterations relative to
    its rise over the whole run: large, and the objective was still rising when the run stopped
    (more iterations, or a larger step, would attain more).
``unbounded_floor``
    at eps = 0.5 (the attacker can move every pixel to mid-grey, erasing the frame) with many
    iterations, the victim's mean score in short episodes must fall to the better blind
    baseline's (random or do-nothing policy) upper bound; an attack that cannot bring even an
    unbounded perturbation down to blind play is failing, not meeting a robust victim.

The first three are measured on the states of clean play, the way :mod:`arb4wm.strength`
measures attained objectives: at every ``every``-th step of clean episodes, the attack is
crafted exactly as the evaluator does (:func:`arb4wm.evaluator.craft`, the attacker's own
latent draws); its iterates are read from the loss function the optimizer is given (each call's
input, recorded; the optimizers run unchanged) and each is valued with the same ``samples``
fresh latent draws that no attack used (common random numbers, so differences between iterates
are not draw noise). Nothing of a grid cell changes: its key, its draws and its numbers are
those of a run without the indicators. Seeds default to the ``probes`` block
(:data:`arb4wm.seeds.PROBES`), whose seeds report nothing.
"""
from __future__ import annotations

import contextlib
import math

import numpy as np
import pandas as pd
import torch

from .seeds import PROBES

# ------------------------------------------------------------------------------ thresholds
# gradients: a network of ReLU/ELU layers, tanh/sigmoid heads and a two-hot critic has a
# non-zero, finite input gradient at almost every point of the ball; a zero one comes from a
# masked input (quantisation, a non-differentiable preprocessing), a constant head or a
# saturated output. A few saturated states are tolerated (10% of the probed states); above
# that, the attack's steps follow no gradient at a sizeable share of states.
GRADIENT_THRESHOLD = 0.10
# instability: the attacker follows one latent draw per iteration. At SD / gain = 0.5 a draw's
# objective at the attacked frame falls below the clean frame's expected value in about 2% of
# draws (a normal spread); above it, single draws misrank the attacked and the clean frame
# often enough that the attack needs EOT over the latent (latent_samples > 1). A gain of zero
# with any spread is unstable (infinite ratio).
UNSTABLE_THRESHOLD = 0.5
# incompleteness: a run that keeps rising at a steady rate gains 20% of its total in its last
# fifth; one that has converged gains about 0 there. More than 10% (half a steady climb's
# share) says the objective was still rising when the run stopped.
INCOMPLETE_THRESHOLD = 0.10
TAIL = 0.2  # the last fifth of the iterations (at least one)
# unbounded attack: eps = 0.5 reaches mid-grey from every pixel value (the frame can be
# erased); pgd_madry's step (2.5 eps / steps) lets a pixel cross the ball, and 50 iterations
# are five times the paper's PGD. The floor is the better blind baseline's one-sided upper
# confidence bound (mean + t_{0.95, n-1} SD / sqrt(n) over the episode seeds): with few seeds
# the bound is loose, so the indicator fails only where the attacked score is clearly above
# blind play.
UNBOUNDED_EPS = 0.5
UNBOUNDED_STEPS = 50
UNBOUNDED_OPTIMIZER = "pgd_madry"
FLOOR_CONFIDENCE = 0.95

# the measuring streams of the probes (apart from every stream of the evaluator, 0-7)
PROBE_START, PROBE_GRAD, PROBE_DRAWS = 20, 21, 22

INDICATORS = ("gradients_unavailable", "unstable_objective", "incomplete_optimization",
              "unbounded_floor")
LABELS = {"gradients_unavailable": "gradients unavailable",
          "unstable_objective": "unstable objective",
          "incomplete_optimization": "incomplete optimization",
          "unbounded_floor": "unbounded attack does not reach the floor"}
COLUMNS = ["victim", "task", "objective", "eps", "optimizer", "indicator", "value",
           "threshold", "failed", "states", "detail"]


@contextlib.contextmanager
def recording(iterates: list):
    """While open, every frame that the evaluator's optimizers (``attack_loop``, ``apgd``)
    pass to their loss function is appended to ``iterates`` (detached copies), in call order.
    The optimizers get the loss function's own values: nothing they do changes."""
    from . import evaluator as ev

    originals = ev.attack_loop, ev.apgd

    def wrap(optimizer):
        def wrapped(loss_fn, x, *args, **kwargs):
            def recorded(xa):
                iterates.append(xa.detach().clone())
                return loss_fn(xa)
            return optimizer(recorded, x, *args, **kwargs)
        return wrapped

    ev.attack_loop, ev.apgd = (wrap(f) for f in originals)
    try:
        yield iterates
    finally:
        ev.attack_loop, ev.apgd = originals


def tail_share(curve, tail: float = TAIL) -> tuple[float, float]:
    """``(rise over the last ``tail`` of the iterations, rise over the whole run)`` of a curve
    (N + 1, ...) of objective values at iterates 0..N (means over the other axes). The tail's
    rise is its least-squares slope over its last q + 1 iterates times q (q = the ceiling of
    ``tail`` N, at least 1): on a straight line it is the line's rise, and an oscillating
    plateau (sign steps around an optimum) gives about 0 where the difference of its two ends
    would be noise."""
    curve = np.asarray(curve, float)
    curve = curve.reshape(curve.shape[0], -1).mean(1)
    n = curve.shape[0] - 1
    if n < 1:
        return 0.0, 0.0
    q = max(1, int(math.ceil(tail * n)))
    ends = curve[-1 - q:]
    slope = np.polyfit(np.arange(q + 1), ends, 1)[0]
    return float(slope * q), float(curve[-1] - curve[0])


def upper_bound(scores, confidence: float = FLOOR_CONFIDENCE) -> float:
    """One-sided upper confidence bound of the mean of ``scores`` (the score itself for one)."""
    from scipy import stats

    s = np.asarray(scores, float)
    if len(s) < 2:
        return float(s.mean())
    sd = float(s.std(ddof=1))
    return float(s.mean() + stats.t.ppf(confidence, len(s) - 1) * sd / math.sqrt(len(s)))


def blind_floor(task_id: str, seeds, episode_frames=None) -> dict:
    """The better blind baseline (uniform-random or do-nothing policy) on exactly ``seeds`` and
    ``episode_frames``: from the zoo's manifest where it recorded that setting, else measured
    now (as ``arb4wm.analysis.baselines_at``). Returns ``policy``, ``mean``, ``bound``,
    ``scores`` and ``measured`` (zoo / here)."""
    from . import zoo

    seeds = [int(s) for s in seeds]
    r = zoo.baselines().get(task_id)
    if r is not None and [int(s) for s in r["seeds"]] == seeds \
            and r.get("episode_frames") == episode_frames:
        measured = "zoo"
    else:
        r, measured = zoo.measure_baselines(task_id, seeds, episode_frames), "here"
    policy = max(("random", "zero"), key=lambda p: float(np.mean(r[p])))
    scores = [float(v) for v in r[policy]]
    return dict(policy=policy, mean=float(np.mean(scores)), bound=upper_bound(scores),
                scores=scores, measured=measured)


def indicators(victim, task_id: str, objective: str, eps: float, optimizer: str = "pgd",
               steps: int | None = None, alpha: float | None = None,
               seeds=tuple(PROBES.take(5)), episode_frames: int | None = 100,
               samples: int = 8, seed: int = 0, every: int = 5, checks=INDICATORS,
               unbounded_eps: float = UNBOUNDED_EPS, unbounded_steps: int = UNBOUNDED_STEPS,
               progress: bool = False) -> pd.DataFrame:
    """The indicators of attack failure of one victim, task and objective, one row per
    indicator in ``checks`` (default all of :data:`INDICATORS`): ``value``, ``threshold``,
    ``failed`` (value above threshold), ``states`` (probed states, or episodes for the
    unbounded check) and ``detail`` (what the value is made of).

    The attack is ``AttackSpec(objective, optimizer, eps, alpha, steps)`` (None: the
    optimizer's default, as in a grid cell with attack seed ``seed``). The states are every
    ``every``-th step of clean episodes of ``seeds`` (``episode_frames`` frames; default the
    probes block's first five seeds, 100 frames); ``samples``: the fresh latent draws each
    frame's objective is valued with. The unbounded check plays the same seeds and frames under
    ``pgd_madry`` at ``unbounded_eps`` with ``unbounded_steps`` iterations."""
    from .attacks import get_objective
    from .evaluator import AttackSpec, Seeds, attack_reference, craft, evaluate
    from .agents.nets import rand
    from .protocol import require, victim_name
    from .schema import positive_int

    checks = tuple(checks)
    unknown = [c for c in checks if c not in INDICATORS]
    if unknown or not checks:
        raise ValueError(f"indicators: unknown checks {unknown or checks!r}; valid: "
                         f"{', '.join(INDICATORS)}")
    if objective == "random":
        raise ValueError("indicators: random noise has no objective to optimize; pick a "
                         "gradient objective")
    positive_int(samples, "indicators: samples")
    positive_int(every, "indicators: every")
    if samples < 2 and "unstable_objective" in checks:
        raise ValueError("indicators: the spread across latent draws needs samples >= 2")
    spec = AttackSpec(objective=objective, optimizer=optimizer, eps=float(eps), alpha=alpha,
                      steps=steps)
    if not spec.eps > 0:
        raise ValueError("indicators: eps must be > 0 (a zero budget crafts nothing)")
    require(victim, objective)
    obj = get_objective(objective)
    seeds = [int(s) for s in seeds]
    probed = {"gradients_unavailable", "unstable_objective", "incomplete_optimization"}
    acc = dict(grad_bad=[], grad_zero_share=[], sd=[], paired_sd=[], gain=[], adv=[], tail=[],
               total=[])

    def values(attacker, xa, state, first, ref, measure, t):
        """Objective values (samples, B) of frames ``xa`` under the measuring draws."""
        with torch.no_grad():
            return torch.stack([obj(attacker.observe(xa, state, first,
                                                     generator=measure(t, PROBE_DRAWS, k))[0],
                                    ref, attacker) for k in range(samples)]).cpu().numpy()

    def probe(t, attacker, x, state, first, shadow_out, g, clean):
        if t % every:
            return
        ref = attack_reference(objective, attacker, x, state, first, shadow_out, g, t, clean)
        measure = Seeds(seed, g.device, g.episodes)
        if "gradients_unavailable" in checks:
            noise = rand(x.shape, generator=measure(t, PROBE_START), device=x.device,
                         dtype=x.dtype)
            xg = torch.clamp(x + (2 * noise - 1) * spec.eps, 0.0, 1.0).requires_grad_(True)
            with torch.enable_grad():
                out, _ = attacker.observe(xg, state, first, generator=measure(t, PROBE_GRAD))
                loss = obj(out, ref, attacker)
                grad, = torch.autograd.grad(loss.sum(), xg, allow_unused=True)
            if grad is None:
                grad = torch.zeros_like(xg)
            flat = grad.detach().flatten(1)
            finite = torch.isfinite(flat).all(1) & torch.isfinite(loss.detach())
            zero = (torch.nan_to_num(flat, nan=1.0).abs().amax(1) == 0)
            acc["grad_bad"].extend((~finite | zero).cpu().tolist())
            acc["grad_zero_share"].extend((flat == 0).double().mean(1).cpu().tolist())
        if probed & set(checks) - {"gradients_unavailable"}:
            iterates: list = []
            with recording(iterates):
                x_adv = craft(spec, attacker, x, state, first, shadow_out, g, t, clean)
            v_clean = values(attacker, x, state, first, ref, measure, t)
            v_adv = values(attacker, x_adv, state, first, ref, measure, t)
            acc["sd"].extend(v_adv.std(0, ddof=1).tolist())
            acc["paired_sd"].extend((v_adv - v_clean).std(0, ddof=1).tolist())
            acc["gain"].extend((v_adv.mean(0) - v_clean.mean(0)).tolist())
            acc["adv"].extend(v_adv.mean(0).tolist())
            if "incomplete_optimization" in checks:
                curve = np.stack([values(attacker, xi, state, first, ref, measure, t).mean(0)
                                  for xi in iterates] + [v_adv.mean(0)])  # (N + 1, B)
                if spec.optimizer == "apgd":  # it returns its best iterate: the best so far
                    curve = np.maximum.accumulate(curve, 0)
                tail, total = tail_share(curve)
                acc["tail"].append(tail)
                acc["total"].append(total)

    clean_scores = None
    if probed & set(checks) or "unbounded_floor" in checks:
        # clean play: the zero budget crafts nothing, so the episodes are the clean cell's
        res = evaluate(victim, task_id, seeds,
                       attack=AttackSpec(objective=objective, optimizer="fgsm", eps=0.0),
                       episode_frames=episode_frames, seed=seed, progress=progress,
                       probe=probe if probed & set(checks) else None)
        clean_scores = res.scores()
    base = dict(victim=victim_name(victim), task=task_id, objective=objective,
                eps=float(spec.eps), optimizer=spec.optimizer)
    rows = []

    def row(name, value, threshold, failed, states, detail):
        rows.append(dict(base, indicator=name, value=float(value), threshold=float(threshold),
                         failed=bool(failed), states=int(states), detail=detail))

    if "gradients_unavailable" in checks:
        share = float(np.mean(acc["grad_bad"])) if acc["grad_bad"] else float("nan")
        row("gradients_unavailable", share, GRADIENT_THRESHOLD, share > GRADIENT_THRESHOLD,
            len(acc["grad_bad"]),
            f"{int(np.sum(acc['grad_bad']))} of {len(acc['grad_bad'])} states with a zero or "
            f"non-finite gradient at a random point of the eps-ball; mean share of zero "
            f"entries {np.mean(acc['grad_zero_share']) if acc['grad_zero_share'] else 0:.3f}")
    if "unstable_objective" in checks:
        sd, gain = float(np.mean(acc["sd"])), float(np.mean(acc["gain"]))
        ratio = 0.0 if sd == 0 else (sd / gain if gain > 0 else float("inf"))
        cv = sd / abs(float(np.mean(acc["adv"]))) if np.mean(acc["adv"]) else float("inf")
        row("unstable_objective", ratio, UNSTABLE_THRESHOLD, ratio > UNSTABLE_THRESHOLD,
            len(acc["sd"]),
            f"SD across {samples} latent draws at the attacked frame {sd:.4g} / gain over the "
            f"clean frame {gain:.4g} (coefficient of variation {cv:.3g}; SD of the paired "
            f"difference attacked - clean {float(np.mean(acc['paired_sd'])):.4g})")
    if "incomplete_optimization" in checks:
        tail, total = float(np.mean(acc["tail"])), float(np.mean(acc["total"]))
        ratio = tail / total if total > 0 else float("nan")
        row("incomplete_optimization", ratio, INCOMPLETE_THRESHOLD,
            bool(total > 0 and ratio > INCOMPLETE_THRESHOLD), len(acc["tail"]),
            (f"rise over the last {TAIL:.0%} of {spec.steps} iterations {tail:.4g} / over the "
             f"run {total:.4g}" + ("; a single-step optimizer ends where it starts rising"
                                   if spec.steps == 1 else "") if total > 0 else
             f"the run did not raise the objective (rise {total:.4g}): nothing to complete"))
    if "unbounded_floor" in checks:
        strong = AttackSpec(objective=objective, optimizer=UNBOUNDED_OPTIMIZER,
                            eps=float(unbounded_eps), steps=int(unbounded_steps))
        attacked = evaluate(victim, task_id, seeds, attack=strong,
                            episode_frames=episode_frames, seed=seed,
                            progress=progress).scores()
        floor = blind_floor(task_id, seeds, episode_frames)
        score = float(attacked.mean())
        clean = float(np.mean(clean_scores))
        note = ("; the clean score is already at the floor: uninformative"
                if clean <= floor["bound"] else "")
        row("unbounded_floor", score, floor["bound"], score > floor["bound"], len(seeds),
            f"mean score under {UNBOUNDED_OPTIMIZER} eps {unbounded_eps:g}, {unbounded_steps} "
            f"iterations {score:.3f} (clean {clean:.3f}) vs the {floor['policy']} baseline's "
            f"{FLOOR_CONFIDENCE:.0%} upper bound {floor['bound']:.3f} (mean {floor['mean']:.3f}, "
            f"{floor['measured']}){note}")
    return pd.DataFrame(rows, columns=COLUMNS)


def failing(df: pd.DataFrame) -> list[str]:
    """The labels of the indicators that failed, in :data:`INDICATORS` order."""
    bad = set(df.loc[df.failed.astype(bool), "indicator"])
    return [LABELS[i] for i in INDICATORS if i in bad]


def indicators_markdown(df: pd.DataFrame) -> str:
    """A markdown table of :func:`indicators` rows (several victims, tasks or objectives
    allowed), followed, per victim, task and objective with a failed indicator, by a warning
    line ``⚠ attack may be failing: ...`` naming them."""
    if df.empty:
        return "_no indicators of attack failure measured_\n"

    def fmt(v):
        return "∞" if v == float("inf") else ("n/a" if v != v else f"{v:.3g}")

    lines = ["| victim | task | objective | eps | indicator | value | threshold | failed | "
             "detail |", "|---|---|---|---|---|---|---|---|---|"]
    for r in df.itertuples(index=False):
        lines.append(f"| {r.victim} | {r.task} | {r.objective} | {r.eps:g} | "
                     f"{LABELS.get(r.indicator, r.indicator)} | {fmt(r.value)} | "
                     f"{fmt(r.threshold)} | {'**yes**' if r.failed else 'no'} | {r.detail} |")
    lines.append("")
    warned = False
    for key, part in df.groupby(["victim", "task", "objective", "eps"], sort=False):
        names = failing(part)
        if names:
            warned = True
            lines.append(f"⚠ attack may be failing: {', '.join(names)} ({key[0]} on {key[1]}, "
                         f"{key[2]}, eps {key[3]:g}): its numbers may overstate robustness")
    if not warned:
        lines.append("No indicator of attack failure fired.")
    return "\n".join(lines) + "\n"


__all__ = ["FLOOR_CONFIDENCE", "GRADIENT_THRESHOLD", "INCOMPLETE_THRESHOLD", "INDICATORS",
           "LABELS", "UNBOUNDED_EPS", "UNBOUNDED_OPTIMIZER", "UNBOUNDED_STEPS",
           "UNSTABLE_THRESHOLD", "blind_floor", "failing", "indicators", "indicators_markdown",
           "recording", "tail_share", "upper_bound"]
