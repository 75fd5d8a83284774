"""How strong an attack is as an optimizer, apart from what its perturbation does to an episode.

A grid cell measures damage: the episode's score under the attack, closed loop. Damage is the
question a benchmark answers, but it does not say whether an optimizer reached a high value of
its objective: an episode goes where the victim's actions take it, and a perturbation that
lowers the predicted value more (value suppression) need not make the actions worse. Carlini et
al. ("On Evaluating Adversarial Robustness") ask an attack to show the loss it reached.

:func:`objective_attained` does that on the states of clean play: at every step of clean
episodes, each optimizer crafts its perturbation exactly as the evaluator does
(:func:`arb4wm.evaluator.craft`, the attacker's own latent draws) on the same state, and the
objective of each perturbed frame is averaged over ``samples`` latent draws that no attack used
(its expected value, which is what a sampled latent lets an attack raise). The unperturbed
frame's value (``none``) is the floor every optimizer should rise above.
"""
from __future__ import annotations

import numpy as np
import pandas as pd
import torch

from .attacks import get_objective
from .evaluator import AttackSpec, Seeds, attack_reference, craft, evaluate

PROBE = 7  # the stream of the measuring draws (apart from every stream an attack uses)
OPTIMIZERS = ("fgsm", "pgd", "pgd_madry", "apgd")


def objective_attained(victim, task_id: str, objective: str, eps: float,
                       optimizers=OPTIMIZERS, seeds=range(20, 25),
                       episode_frames: int | None = None, samples: int = 16, seed: int = 0,
                       progress: bool = False) -> pd.DataFrame:
    """One row per episode seed, step and optimizer (``none``: the unperturbed frame): the
    objective's expected value (``objective_value``, mean over ``samples`` fresh latent draws)
    at the step's state of clean play, after that optimizer's perturbation of budget ``eps``
    (its default step size and iterations, as in a grid cell with attack seed ``seed``).
    ``optimizers``: names, or a mapping of a label to :class:`AttackSpec` fields (e.g.
    ``{"apgd-20": dict(optimizer="apgd", steps=20)}``) to compare variants."""
    from .schema import positive_int

    positive_int(samples, "objective_attained: samples")
    if objective == "random":
        raise ValueError("objective_attained: random noise has no objective to attain; pick "
                         "a gradient objective")
    variants = (dict(optimizers) if isinstance(optimizers, dict)
                else {opt: dict(optimizer=opt) for opt in optimizers})
    if "none" in variants:
        raise ValueError("objective_attained: 'none' labels the unperturbed frame; give the "
                         "variant another name")
    specs = {label: AttackSpec(**dict(dict(objective=objective, eps=float(eps)), **fields))
             for label, fields in variants.items()}
    obj = get_objective(objective)
    rows = []
    seeds = list(seeds)

    def probe(t, attacker, x, state, first, shadow_out, g, clean):
        ref = attack_reference(objective, attacker, x, state, first, shadow_out, g, t, clean)
        measure = Seeds(seed, g.device, g.episodes)
        frames = {"none": x}
        for opt, spec in specs.items():
            frames[opt] = craft(spec, attacker, x, state, first, shadow_out, g, t, clean)
        with torch.no_grad():
            for opt, xa in frames.items():
                total = 0.0
                for k in range(samples):
                    out, _ = attacker.observe(xa, state, first,
                                              generator=measure(t, PROBE, k))
                    total = total + obj(out, ref, attacker)
                vals = (total / samples).cpu().numpy()
                rows.extend(dict(episode_seed=s, t=t, optimizer=opt, objective_value=float(v))
                            for s, v in zip(seeds, vals))

    # clean play: the zero budget crafts nothing, so the episodes are the clean cell's
    evaluate(victim, task_id, seeds, attack=AttackSpec(objective=objective, optimizer="fgsm",
                                                       eps=0.0),
             episode_frames=episode_frames, seed=seed, progress=progress, probe=probe)
    return pd.DataFrame(rows)


def attained_summary(rows: pd.DataFrame, against: str = "pgd") -> pd.DataFrame:
    """Per optimizer: the mean attained objective over states, its rise above the unperturbed
    frame's (``gain``) and the share of states where it reaches at least ``against``'s value
    (``share_ge_<against>``)."""
    wide = rows.pivot_table(index=["episode_seed", "t"], columns="optimizer",
                            values="objective_value")
    out = []
    for opt in wide.columns:
        r = dict(optimizer=opt, mean=float(wide[opt].mean()),
                 gain=float((wide[opt] - wide["none"]).mean()) if "none" in wide else np.nan,
                 states=int(wide[opt].notna().sum()))
        if against in wide:
            r[f"share_ge_{against}"] = float((wide[opt] >= wide[against] - 1e-9).mean())
        out.append(r)
    order = {o: i for i, o in enumerate(("none",) + OPTIMIZERS)}
    # the named optimizers in their order, then each variant after its optimizer (OPT-zK)
    key = [(order.get(o.split("-")[0], len(order)), o) for o in (r["optimizer"] for r in out)]
    rank = {o: i for i, (_, o) in enumerate(sorted(key))}
    return pd.DataFrame(out).sort_values("optimizer", key=lambda c: c.map(rank)
                                         ).reset_index(drop=True)
