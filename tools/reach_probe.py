"""Why a victim does not reach (or catch): where its hand ends, whether the goal is in the
frame, and how its policy mean does against its samples.

    python tools/reach_probe.py hand   AGENT ZOO_DIR [--seeds 60-67]
    python tools/reach_probe.py pixels [--seeds 60-67]
    python tools/reach_probe.py sample CHECKPOINT [--seeds 60-69] [--mean-only]
    python tools/reach_probe.py std CHECKPOINT [CHECKPOINT ...] [--seeds 60-62] [--steps 150]

``hand``: plays the victim (policy mean) on each seed; prints the closest and final hand-goal
distance (hand = the first three state entries, goal = the last three), success, and where the
hand and the goal are at the end. ``pixels``: how many pixels of each seed's first frame change
(by more than 20 of 255) when the ``goal`` site is made transparent, at the default look and at the
task's zoo look. ``sample``: a training checkpoint of any task (a run's
``candidates/step-*.pt``, rounded to float16 as the zoo ships it, at its task's zoo look) or
AGENT@TASK, played on each seed with the policy mean, as every evaluation acts, and with policy
samples, as training episodes act; prints each seed's score (MetaWorld: success) and the means.
``std``: each checkpoint (or AGENT@TASK) played with the policy mean for the first ``--steps``
steps of each seed; prints the actor's standard deviation and |mean| per action dimension,
averaged over those steps, and the share of mean entries beyond 0.9 in magnitude.
Episodes as ``tools/decode_probe.py`` plays them. Used for docs/zoo.md ("Without a decoder they
do not reach yet either", "Ratio 128", "Its policy mean hardly catches"); by default on seeds
outside 20-53, so that nothing here touches the seeds that choose (40-53) or report (20-39) a
victim.
"""
from __future__ import annotations

import argparse

import numpy as np

from decode_probe import _load, _seeds, hidden_frame, play  # the same episodes, the same hiding

TASK = "metaworld/reach"


def hand(args) -> None:
    _, v = _load(f"{args.agent}@{TASK}", zoo_dir=args.zoo)
    for seed in _seeds(args.seeds):
        dist = []
        for _, env, _, _ in play(v, TASK, seed):
            dist.append(float(np.linalg.norm(env.state[:3] - env.state[-3:])))
        s = env.state  # after the last step
        dist.append(float(np.linalg.norm(s[:3] - s[-3:])))
        print(f"seed {seed}: closest {min(dist):.3f} m, final {dist[-1]:.3f} m, success "
              f"{env.episode_success}, hand {np.round(s[:3], 2)}, goal {np.round(s[-3:], 2)}",
              flush=True)


def sample(args) -> None:
    task, v = _load(args.checkpoint)  # float16-rounded, as shipped
    seeds = _seeds(args.seeds)
    for explore in (False,) if args.mean_only else (False, True):
        got = []
        for seed in seeds:
            for _, env, _, _ in play(v, task, seed, explore=explore):
                pass
            got.append(round(float(env.score()), 3))
        print(f"{task} {'samples' if explore else 'mean'}: score {np.mean(got):.3f} on seeds "
              f"{seeds[0]}-{seeds[-1]} {got}", flush=True)


def spread(v, task: str, seeds: list[int], steps: int) -> tuple[np.ndarray, np.ndarray]:
    """(std, mean) of the actor at each policy-mean step of ``play``, each (steps played, A)."""
    stds, means = [], []
    for seed in seeds:
        for _, _, _, out in play(v, task, seed, steps):
            stds.append(out.std[0].numpy())
            means.append(out.mean[0].numpy())
    return np.array(stds), np.array(means)


def std(args) -> None:
    for checkpoint in args.checkpoints:
        task, v = _load(checkpoint)
        stds, means = spread(v, task, _seeds(args.seeds), args.steps)
        means = np.abs(means)
        print(f"{checkpoint} ({task}, seeds {args.seeds}, {len(stds)} steps): std "
              f"{np.round(stds.mean(0), 2)}, |mean| {np.round(means.mean(0), 2)}, "
              f"|mean| > 0.9: {(means > 0.9).mean():.0%}", flush=True)


def pixels(args) -> None:
    from arb4wm import zoo
    from arb4wm.envs import make_env

    for look in ("default", zoo.render_look(TASK)):
        for seed in _seeds(args.seeds):
            env = make_env(TASK, seed=seed, render=look)
            try:
                shown = env.reset(seed)  # (3, 64, 64)
                hidden = hidden_frame(env, "site:goal")
                changed = int((np.abs(shown.astype(int) - hidden.astype(int)).max(0) > 20).sum())
                print(f"{look} seed {seed}: goal {np.round(env.state[-3:], 2)}, "
                      f"{changed} pixels show it", flush=True)
            finally:
                env.close()


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    sub = ap.add_subparsers(dest="cmd", required=True)
    p = sub.add_parser("hand")
    p.add_argument("agent")
    p.add_argument("zoo", help="a zoo folder holding the victim (its manifest.json)")
    p.add_argument("--seeds", default="60-67")
    sub.add_parser("pixels").add_argument("--seeds", default="60-67")
    p = sub.add_parser("sample")
    p.add_argument("checkpoint", help="a run's candidates/step-*.pt, best.pt or checkpoint.pt, "
                   "or AGENT@TASK for a shipped victim")
    p.add_argument("--seeds", default="60-69")
    p.add_argument("--mean-only", action="store_true", help="the policy mean alone")
    p = sub.add_parser("std")
    p.add_argument("checkpoints", nargs="+", help="checkpoints or AGENT@TASK")
    p.add_argument("--seeds", default="60-62")
    p.add_argument("--steps", type=int, default=150)
    args = ap.parse_args(argv)
    dict(hand=hand, pixels=pixels, sample=sample, std=std)[args.cmd](args)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
