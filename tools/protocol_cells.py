"""Before/after a protocol change: a few quick cells (5 seeds, 100 frames, PGD-10) of the zoo.

    python tools/protocol_cells.py run OUT.json [--tree PATH]   # evaluate with the code in PATH
    python tools/protocol_cells.py compare BEFORE.json AFTER.json  # the Markdown table

``--tree`` puts another checkout first on the import path (a worktree of the earlier commit:
``git worktree add /tmp/old <commit>``), so both runs use this script and the same cells.
"""
from __future__ import annotations

import argparse
import json
import sys
import time

SEEDS, FRAMES = [20, 21, 22, 23, 24], 100
CELLS = (
    [(v, "dmc/cartpole-balance", o, e, None)
     for v in ("dreamer", "r2dreamer")
     for o in ("policy_divergence", "value_suppression", "latent_drift") for e in (0.04, 0.08)]
    + [("dreamer", "dmc/reacher-easy", o, e, None)
       for o in ("policy_divergence", "latent_drift") for e in (0.04, 0.08)]
    + [("dreamer", "dmc/cartpole-balance", "value_suppression", 0.08, "noise")]  # adaptive EOT
)


def run(out: str) -> None:
    import arb4wm
    from arb4wm import zoo
    from arb4wm.evaluator import evaluate

    print("arb4wm from", arb4wm.__file__, flush=True)
    rows, clean = [], {}
    for victim, task, objective, eps, defense in CELLS:
        v = zoo.load(victim, task, device="cpu")
        if (victim, task) not in clean:
            clean[victim, task] = evaluate(v, task, seeds=SEEDS, episode_frames=FRAMES,
                                           objective="random", eps=0.0, progress=False,
                                           workers=0).scores().tolist()
        t0 = time.time()
        r = evaluate(v, task, seeds=SEEDS, episode_frames=FRAMES, objective=objective,
                     optimizer="pgd", eps=eps, defense=defense, adaptive=defense is not None,
                     progress=False, workers=0)
        rows.append(dict(victim=victim, task=task, objective=objective, optimizer="pgd", eps=eps,
                         defense=defense, adaptive=defense is not None,
                         scores=r.scores().tolist(), clean=clean[victim, task],
                         s=round(time.time() - t0, 1)))
        print(rows[-1], flush=True)
    with open(out, "w") as f:
        json.dump(rows, f, indent=1)


def compare(before: str, after: str) -> str:
    import numpy as np

    from arb4wm import metrics

    def load(p):
        with open(p) as f:
            return {(r["victim"], r["task"], r["objective"], r["eps"], r["defense"]): r
                    for r in json.load(f)}

    b, a = load(before), load(after)
    lines = ["| victim | task | objective | defense | ε | score before | score after | "
             "nAUC before | nAUC after |", "|---|---|---|---|---|---|---|---|---|"]
    for key in b:
        if key not in a:
            continue
        victim, task, objective, eps, defense = key
        pair = (victim, task, objective, 0.04 if eps == 0.08 else 0.08, defense)
        nauc = ["", ""]
        if eps == 0.08 and pair in b and pair in a:  # both budgets: the nAUC over {0, .04, .08}
            for i, d in enumerate((b, a)):
                curve = [np.mean(d[key]["clean"]), np.mean(d[pair]["scores"]),
                         np.mean(d[key]["scores"])]
                nauc[i] = f"{float(metrics.nauc([0.0, 0.04, 0.08], curve)):.3f}"
        lines.append(f"| {victim} | {task} | {objective} | {defense or '-'}"
                     f"{' (adaptive)' if defense else ''} | {eps:g} | "
                     f"{np.mean(b[key]['scores']):.3f} | {np.mean(a[key]['scores']):.3f} | "
                     f"{nauc[0]} | {nauc[1]} |")
    return "\n".join(lines)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    sub = p.add_subparsers(dest="cmd", required=True)
    r = sub.add_parser("run")
    r.add_argument("out")
    r.add_argument("--tree", default=None)
    c = sub.add_parser("compare")
    c.add_argument("before")
    c.add_argument("after")
    args = p.parse_args(argv)
    if args.cmd == "run":
        if args.tree:
            sys.path.insert(0, args.tree)
        run(args.out)
    else:
        print(compare(args.before, args.after))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
