"""Closed loop, the strong optimizers with EOT over the sampled latent, on quick cells.

    python tools/latent_eot_cells.py VICTIM TASK OBJECTIVE [VICTIM TASK OBJECTIVE ...]
        [--samples 4] [--figures figures/quick] [--out eot_cells.jsonl]

Each (victim, task, objective) is evaluated as notebook 02's quick cell is (zoo victim, seeds
20-24, 100 frames, attack seed 0, eps 0.04 and 0.08) with APGD and PGD 2.5eps/10 averaging their
objective over ``--samples`` latent draws per iteration (``AttackSpec.latent_samples``), and set
beside that cell's curves in ``--figures``/attack_curves.csv (the clean score at eps 0 comes from
there too). Results are appended to ``--out`` one evaluation at a time, so a killed run resumes.

Only policy divergence, policy entropy and value suppression depend on the sampled latent: latent
drift and dynamics consistency read z's probabilities, h and the prior, which the frame fixes, so
EOT over z leaves them as they are (the tool refuses them).
"""
from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np
import pandas as pd

STOCHASTIC = ("policy_divergence", "policy_entropy", "value_suppression")
EPS = (0.04, 0.08)


def main(argv=None) -> int:
    from arb4wm import evaluate, zoo
    from arb4wm.evaluator import AttackSpec
    from arb4wm.metrics import nauc

    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("cells", nargs="+", help="VICTIM TASK OBJECTIVE, repeated")
    ap.add_argument("--samples", type=int, default=4)
    ap.add_argument("--figures", default="figures/quick")
    ap.add_argument("--out", default="eot_cells.jsonl")
    a = ap.parse_args(argv)
    if len(a.cells) % 3:
        ap.error("give cells as VICTIM TASK OBJECTIVE triples")
    cells = [tuple(a.cells[i:i + 3]) for i in range(0, len(a.cells), 3)]
    for _, _, obj in cells:
        if obj not in STOCHASTIC:
            ap.error(f"objective {obj!r} does not depend on the sampled latent; valid: "
                     f"{', '.join(STOCHASTIC)}")
    curves = pd.read_csv(Path(a.figures) / "attack_curves.csv")
    out = Path(a.out)
    done = {}
    if out.exists():
        for line in out.read_text().splitlines():
            r = json.loads(line)
            done[(r["victim"], r["task"], r["objective"], r["optimizer"], r["eps"])] = r["score"]
    label = f"-z{a.samples}"
    for agent, task, obj in cells:
        victim = None
        for opt in ("apgd", "pgd_madry"):
            for eps in EPS:
                k = (agent, task, obj, opt + label, eps)
                if k in done:
                    continue
                victim = victim or zoo.load(agent, task, device="cpu")
                t0 = time.time()
                res = evaluate(victim, task, range(20, 25), episode_frames=100, seed=0,
                               progress=False, workers=1,
                               attack=AttackSpec(objective=obj, optimizer=opt, eps=eps,
                                                 latent_samples=a.samples))
                scores = [e["score"] for e in res.episodes]
                done[k] = float(np.mean(scores))
                with open(out, "a") as f:
                    f.write(json.dumps(dict(victim=agent, task=task, objective=obj,
                                            optimizer=opt + label, eps=eps, scores=scores,
                                            score=done[k], wall=round(time.time() - t0, 1)))
                            + "\n")
        c = curves[(curves.victim == agent) & (curves.task == task) & (curves.objective == obj)]
        wide = c.pivot_table(index="optimizer", columns="eps", values="score")
        r0 = float(wide[0.0].iloc[0])
        for opt in ("apgd", "pgd_madry"):
            wide.loc[opt + label] = [r0] + [done[(agent, task, obj, opt + label, e)] for e in EPS]
        wide["nauc"] = [float(nauc([0.0, *EPS], row.values)) for _, row in wide.iterrows()]
        print(f"\n{agent} {task} {obj} (scores at eps 0, {EPS[0]}, {EPS[1]}; nAUC)")
        print(wide.round(3).to_string())
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
