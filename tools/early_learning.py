"""Early learning of training runs, from their logged training episodes.

    python tools/early_learning.py RUN_DIR [RUN_DIR ...] [--window 10] [--prefill STEPS]

Prints, per run, :func:`arb4wm.train.early_learning`: the episodes of the random prefill (the
run's own random baseline), then each window of later episodes, with the mean return, the mean
normalised score and the successes (MetaWorld). Used to choose the zoo's second MetaWorld task:
short runs of one agent on each candidate, compared at equal agent steps (docs/zoo.md).
"""
from __future__ import annotations

import argparse
from pathlib import Path

from arb4wm.train import early_learning


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("runs", nargs="+", type=Path)
    ap.add_argument("--window", type=int, default=10, help="episodes per row")
    ap.add_argument("--prefill", type=int, default=None,
                    help="random agent steps (default: the run's checkpoint's)")
    args = ap.parse_args(argv)
    for run in args.runs:
        rows = early_learning(run, window=args.window, prefill=args.prefill)
        print(f"\n{run}")
        print(f"{'phase':9} {'steps':>13} {'episodes':>8} {'mean return':>11} {'mean score':>10} "
              f"{'successes':>9}")
        for r in rows:
            steps = f"{r['first_step']}-{r['last_step']}"
            print(f"{r['phase']:9} {steps:>13} {r['episodes']:>8} {r['mean_return']:>11.1f} "
                  f"{r['mean_score']:>10.3f} {r['successes']:>9}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
