"""Whether a Dreamer checkpoint's world model carries a small object: the reach goal, the ball.

    python tools/decode_probe.py CHECKPOINT [--hide KIND:NAME] [--seeds 60-67] [--at 5,30]
    python tools/decode_probe.py dreamer@dmc/reacher-easy   # a shipped victim, from the zoo

Plays a policy-mean episode on each seed (the posterior's samples from a generator seeded per
episode, as ``tools/reach_probe.py`` plays) and, at the agent steps ``--at``, decodes the
posterior. The object's pixels are those that change by more than 20 of 255 when the model
element ``--hide`` (``site:goal``, ``geom:ball``; default: the task's small object) is drawn
transparent. On them the probe prints ``kept``: 1 minus the decoder's mean absolute error there
as a fraction of the error of a frame without the object. 0 means the reconstruction drops the
object, 1 that it draws it exactly. It also prints the decoder's error on the other pixels and
the object's share of the decoder's summed squared error (its training loss) on the frame.
Seeds outside 20-49, so that nothing here touches the seeds that choose or report a victim.
Used for docs/zoo.md ("Does Dreamer's decoder draw the object?").
"""
from __future__ import annotations

import argparse

import numpy as np

# the small object each task's success depends on (a reach goal is a 5-7 pixel dot at 64x64)
OBJECT = {"metaworld/reach": "site:goal", "dmc/ball-in-cup-catch": "geom:ball",
          "dmc/reacher-easy": "geom:target"}


def _seeds(text: str) -> list[int]:
    lo, _, hi = text.partition("-")
    return list(range(int(lo), int(hi or lo) + 1))


def _mj_model(env):
    """The env's raw ``mujoco.MjModel`` (dm_control wraps it; MetaWorld holds it)."""
    inner = env._backend._env
    return inner.physics.model.ptr if hasattr(inner, "physics") else inner.model


def hidden_frame(env, hide: str) -> np.ndarray:
    """The env's current frame with the element ``hide`` (``KIND:NAME``) transparent, (3, 64, 64)."""
    import mujoco

    kind, _, name = hide.partition(":")
    if kind not in ("site", "geom"):
        raise SystemExit(f"--hide {hide!r}: the kind must be site or geom, as in site:goal")
    model = _mj_model(env)
    idx = mujoco.mj_name2id(model, getattr(mujoco.mjtObj, f"mjOBJ_{kind.upper()}"), name)
    if idx < 0:
        raise SystemExit(f"--hide {hide!r}: the task's model has no {kind} named {name!r}")
    rgba = getattr(model, f"{kind}_rgba")
    saved = rgba[idx].copy()
    rgba[idx][3] = 0.0
    try:
        return np.moveaxis(env._backend.render(), -1, 0)
    finally:
        rgba[idx] = saved


def object_scores(recon: np.ndarray, shown: np.ndarray, without: np.ndarray,
                  threshold: float = 20 / 255.0) -> dict | None:
    """How much of an object a reconstruction keeps. All three (3, H, W) floats in [0, 1]:
    the decoder's output, the frame it decoded, the same frame without the object. The object's
    pixels: where ``shown`` and ``without`` differ by more than ``threshold`` in some channel.
    Returns ``pixels`` (their count), ``kept`` = 1 - mean |recon - shown| / mean |without - shown|
    over them (0: drawn as absent, 1: exact), ``error_elsewhere`` (mean |recon - shown| on the
    other pixels) and ``share`` (their part of the summed squared error, the decoder's loss);
    None when no pixel shows the object."""
    mask = np.abs(shown - without).max(0) > threshold  # (H, W)
    if not mask.any():
        return None
    err = np.abs(recon - shown).mean(0)  # (H, W)
    sq = ((recon - shown) ** 2).sum(0)  # the decoder loss's terms, (H, W)
    return dict(pixels=int(mask.sum()),
                kept=float(1.0 - err[mask].mean() / np.abs(without - shown).mean(0)[mask].mean()),
                error_elsewhere=float(err[~mask].mean()),
                share=float(sq[mask].sum() / max(sq.sum(), 1e-12)))


def probe(checkpoint: str, hide: str | None, seeds: list[int], at: list[int]) -> float:
    import torch

    from arb4wm import zoo
    from arb4wm.envs import make_env
    from arb4wm.train import load_checkpoint
    from arb4wm.zoo import round_as_shipped

    torch.set_num_threads(1)
    if "@" in checkpoint:  # AGENT@TASK: the shipped victim (float16 weights, its render look)
        agent, task = checkpoint.split("@", 1)
        v = zoo.load(agent, task, device="cpu")
    else:
        ck = load_checkpoint(checkpoint, device="cpu")
        task, v = ck.config["task"], ck.agent
        round_as_shipped(v)
    if not hasattr(v.rep, "decoder"):
        raise SystemExit(f"{checkpoint} is a {v.agent_name} run, which has no decoder; "
                         "the probe needs a dreamer checkpoint")
    hide = hide or OBJECT.get(task)
    if hide is None:
        raise SystemExit(f"no default object for {task}; name one with --hide KIND:NAME")
    v.eval()
    kept_all = []
    for seed in seeds:
        env = make_env(task, seed=seed, render=zoo.render_look(task))
        try:
            obs, st = env.reset(seed), v.initial_state(1)
            first = torch.ones(1, dtype=torch.bool)
            gen = torch.Generator().manual_seed(seed)
            row = []
            for t in range(max(at) + 1):
                with torch.no_grad():
                    out, st = v.observe(torch.as_tensor(obs[None]).float() / 255.0, st, first,
                                        generator=gen)
                if t in at:
                    with torch.no_grad():
                        recon = v.rep.decoder(out.z.flatten(1), out.h)[0].clamp(0, 1).numpy()
                    sc = object_scores(recon, obs.astype(float) / 255.0,
                                       hidden_frame(env, hide).astype(float) / 255.0)
                    if sc is None:
                        row.append(f"step {t}: the object is out of view")
                    else:
                        kept_all.append(sc["kept"])
                        row.append(f"step {t}: {sc['pixels']} object pixels, kept "
                                   f"{sc['kept']:+.2f}, error elsewhere "
                                   f"{sc['error_elsewhere']:.3f}, share of the loss "
                                   f"{sc['share']:.0%}")
                first = torch.zeros(1, dtype=torch.bool)
                obs, *_ = env.step(out.action[0].numpy())
                if env.done:
                    break
            print(f"seed {seed}: " + "; ".join(row), flush=True)
        finally:
            env.close()
    mean = float(np.mean(kept_all)) if kept_all else float("nan")
    print(f"{task} {hide}: mean kept {mean:+.2f} over {len(kept_all)} frames", flush=True)
    return mean


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("checkpoint", help="a dreamer run's candidates/step-*.pt, best.pt or "
                    "checkpoint.pt, or AGENT@TASK for a shipped victim")
    ap.add_argument("--hide", help="KIND:NAME of the object (default: " +
                    ", ".join(f"{v} on {k}" for k, v in OBJECT.items()) + ")")
    ap.add_argument("--seeds", default="60-67")
    ap.add_argument("--at", default="5,30", help="agent steps to decode at, comma-separated")
    args = ap.parse_args(argv)
    probe(args.checkpoint, args.hide, _seeds(args.seeds), [int(s) for s in args.at.split(",")])
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
