"""Why a victim does not reach: where its hand ends, and whether the goal is in the frame.

    python tools/reach_probe.py hand   AGENT ZOO_DIR [--seeds 60-67]
    python tools/reach_probe.py pixels [--seeds 60-67]
    python tools/reach_probe.py sample CHECKPOINT [--seeds 60-69]

``hand``: plays the victim (policy mean) on each seed; prints the closest and final hand-goal
distance (hand = the first three state entries, goal = the last three), success, and where the
hand and the goal are at the end. ``pixels``: how many pixels of each seed's first frame change
(by more than 20 of 255) when the ``goal`` site is made transparent, at the default look and at the
task's zoo look. ``sample``: a training checkpoint (a run's ``candidates/step-*.pt``, rounded to
float16 as the zoo ships it) played on each seed with the policy mean, as every evaluation acts,
and with policy samples, as training episodes act; prints each seed's success and the means.
Used for docs/zoo.md
("Without a decoder they do not reach yet either"); seeds outside 20-49, so that nothing here
touches the seeds that choose or report a victim.
"""
from __future__ import annotations

import argparse

import numpy as np

TASK = "metaworld/reach"


def _seeds(text: str) -> list[int]:
    lo, _, hi = text.partition("-")
    return list(range(int(lo), int(hi or lo) + 1))


def _victim(agent: str, zoo_dir: str):
    import torch

    from arb4wm import zoo

    torch.set_num_threads(1)
    v = zoo.load(agent, TASK, device="cpu", zoo_dir=zoo_dir)
    v.eval()
    return v


def _episode(victim, seed: int, explore: bool = False):
    """Plays one policy-mean episode (``explore``: policy samples, drawn from the same per-episode
    generator), yielding the env before each step and once after the last.
    The posterior's latent sample draws from a generator seeded with ``seed``, so every episode
    repeats exactly (with torch's global stream the ending posture changes, see docs/zoo.md)."""
    import torch

    from arb4wm import zoo
    from arb4wm.envs import make_env

    env = make_env(TASK, seed=seed, render=zoo.render_look(TASK))
    try:
        obs, st = env.reset(seed), victim.initial_state(1)
        first = torch.ones(1, dtype=torch.bool)
        gen = torch.Generator().manual_seed(seed)
        while not env.done:
            yield env
            with torch.no_grad():
                out, st = victim.observe(torch.as_tensor(obs[None]).float() / 255.0, st, first,
                                         explore=explore, generator=gen)
            first = torch.zeros(1, dtype=torch.bool)
            obs, *_ = env.step(out.action[0].numpy())  # the mean, or the sample if explore
        yield env
    finally:
        env.close()


def hand(args) -> None:
    v = _victim(args.agent, args.zoo)
    for seed in _seeds(args.seeds):
        dist = []
        for env in _episode(v, seed):
            dist.append(float(np.linalg.norm(env.state[:3] - env.state[-3:])))
        s = env.state  # after the last step
        print(f"seed {seed}: closest {min(dist):.3f} m, final {dist[-1]:.3f} m, success "
              f"{env.episode_success}, hand {np.round(s[:3], 2)}, goal {np.round(s[-3:], 2)}",
              flush=True)


def sample(args) -> None:
    import torch

    from arb4wm.train import load_checkpoint
    from arb4wm.zoo import round_as_shipped

    torch.set_num_threads(1)
    ck = load_checkpoint(args.checkpoint, device="cpu")
    if ck.config["task"] != TASK:
        raise SystemExit(f"{args.checkpoint} is a {ck.config['task']} run, not {TASK}")
    v = ck.agent
    v.eval()
    round_as_shipped(v)
    seeds = _seeds(args.seeds)
    for explore in (False, True):
        wins = []
        for seed in seeds:
            for env in _episode(v, seed, explore):
                pass
            wins.append(int(env.episode_success))
        print(f"{'samples' if explore else 'mean'}: success {np.mean(wins):.2f} on seeds "
              f"{seeds[0]}-{seeds[-1]} {wins}", flush=True)


def pixels(args) -> None:
    import mujoco

    from arb4wm import zoo
    from arb4wm.envs import make_env

    for look in ("default", zoo.render_look(TASK)):
        for seed in _seeds(args.seeds):
            env = make_env(TASK, seed=seed, render=look)
            try:
                shown = env.reset(seed)  # (3, 64, 64)
                model = env._backend._env.model
                site = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_SITE, "goal")
                rgba = model.site_rgba[site].copy()
                model.site_rgba[site][3] = 0.0
                hidden = np.moveaxis(env._backend.render(), -1, 0)
                model.site_rgba[site] = rgba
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
    p.add_argument("checkpoint", help="a run's candidates/step-*.pt, best.pt or checkpoint.pt")
    p.add_argument("--seeds", default="60-69")
    args = ap.parse_args(argv)
    dict(hand=hand, pixels=pixels, sample=sample)[args.cmd](args)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
