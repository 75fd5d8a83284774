"""Where a reacher run found reward: its training episodes binned by the target's distance from
the arm's base, with the share of episodes that earned any reward, their mean return and their
share of all the reward in the replay, for the first and the second half of training.

    MUJOCO_GL=egl python tools/reacher_targets.py RUN_DIR [RUN_DIR ...]

Reads RUN_DIR/replay.npz (the trainer's replay: every step of every training episode, episodes
in order per collection env) and recomputes each episode's target from its seed (the trainer's
``train_seeds``). Asks whether a victim that reaches
only near targets at evaluation never met the reward further out (an exploration limit) or met
it and did not learn to go there.
"""
import sys

import numpy as np

import arb4wm
from arb4wm.train import TRAIN_SEED_BASE, train_seeds

BINS = [(0.0, 0.10), (0.10, 0.15), (0.15, 0.21)]  # DMC draws the radius in [0.05, 0.20]


def target_distance(env, seed: int) -> float:
    env.reset(seed=seed)
    physics = env._backend._env.physics  # dm_control's physics behind our pixel wrapper
    return float(np.linalg.norm(physics.named.model.geom_pos["target", :2]))


def episode_slices(reward, first) -> list[tuple[int, int, int, int]]:
    """(seed, env, start, end) of every episode in a replay's ``reward``/``is_first`` arrays
    (envs x steps), in seed order: env i's k-th episode is the trainer's k-th reset of env i."""
    envs = reward.shape[0]
    out = []
    for i in range(envs):
        starts = list(np.flatnonzero(first[i])) + [reward.shape[1]]
        out += [(train_seeds(k * envs, envs)[i], i, a, b)
                for k, (a, b) in enumerate(zip(starts[:-1], starts[1:]))]
    return sorted(out)


def episodes(run: str) -> list[tuple[int, float]]:
    """(seed, return) of every episode in the run's replay, in seed order."""
    with np.load(f"{run}/replay.npz") as z:
        reward, first = z["reward"], z["is_first"]
    return [(seed, float(reward[i, a:b].sum())) for seed, i, a, b in episode_slices(reward, first)]


def main(runs) -> None:
    env = arb4wm.make_env("dmc/reacher-easy", seed=TRAIN_SEED_BASE)
    for run in runs:
        eps = episodes(run)
        dist = np.array([target_distance(env, s) for s, _ in eps])
        ret = np.array([r for _, r in eps])
        late = np.arange(len(eps)) >= len(eps) // 2
        print(f"{run}: {len(eps)} training episodes")
        for lo, hi in BINS:
            for half, m in (("first half ", ~late), ("second half", late)):
                sel = (dist >= lo) & (dist < hi) & m
                if sel.any():
                    print(f"  target {lo:.2f}-{hi:.2f} m, {half}: {sel.sum():3d} episodes, "
                          f"reward in {np.mean(ret[sel] > 0):.0%}, mean return {ret[sel].mean():6.1f}, "
                          f"{ret[sel].sum() / ret.sum():.1%} of all reward")
    env.close()


if __name__ == "__main__":
    if len(sys.argv) < 2:
        sys.exit(__doc__)
    main(sys.argv[1:])
