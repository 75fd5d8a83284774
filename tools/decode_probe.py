"""Whether a Dreamer checkpoint's world model carries a small object: the reach goal, the ball.

    python tools/decode_probe.py CHECKPOINT [--hide KIND:NAME] [--seeds 60-67] [--at 5,30]
    python tools/decode_probe.py dreamer@dmc/reacher-easy   # a shipped victim, from the zoo
    python tools/decode_probe.py CHECKPOINT --carried [--steps 200]   # any agent
    python tools/decode_probe.py CHECKPOINT --refit 500 [--seeds 60-67]

Plays a policy-mean episode on each seed (the posterior's samples from a generator seeded per
episode, as ``tools/reach_probe.py`` plays) and, at the agent steps ``--at``, decodes the
posterior. The object's pixels are those that change by more than 20 of 255 when the model
element ``--hide`` (``site:goal``, ``geom:ball``; default: the task's small object) is drawn
transparent. On them the probe prints ``kept``: 1 minus the decoder's mean absolute error there
as a fraction of the error of a frame without the object. 0 means the reconstruction drops the
object, 1 that it draws it exactly. It also prints the decoder's error on the other pixels and
the object's share of the decoder's summed squared error (its training loss) on the frame.
``--carried`` asks instead whether the posterior feature holds the object's position at all:
a ridge regression from the feature (z, h) to the object's world position, fitted on all seeds
but one and scored on that one (R², per coordinate that moves), over the first ``--steps``
steps of each episode (``--random-actions``: the env driven by seeded random actions, so that
victims are compared on the same frames, not on what their own policies make). Any agent, with
or without a decoder. High R² with ``kept`` near 0 means the decoder fails to draw what the
latent knows; low R², that the latent does not know it.
``--refit N`` asks whether the decoder could draw the object from this latent: on frames of
seeded random-action episodes (all seeds but the last two, ``--steps`` each) it trains a copy of
the decoder alone for N Adam steps (``--lr``, batches of 64 frames; the encoder and RSSM
frozen, so the latent is the checkpoint's), then scores ``kept`` on every frame of the last two
seeds before and after.
Seeds outside 20-53, so that nothing here touches the seeds that choose (40-53) or report
(20-39) a victim.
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


def _mj(env):
    """The env's raw ``mujoco.MjModel`` and ``MjData`` (dm_control wraps them; MetaWorld holds
    them)."""
    inner = env._backend._env
    if hasattr(inner, "physics"):
        return inner.physics.model.ptr, inner.physics.data.ptr
    return inner.model, inner.data


def _element(env, hide: str) -> tuple[str, int]:
    """(kind, index) of ``KIND:NAME`` in the env's model; SystemExit naming a bad one."""
    import mujoco

    kind, _, name = hide.partition(":")
    if kind not in ("site", "geom"):
        raise SystemExit(f"--hide {hide!r}: the kind must be site or geom, as in site:goal")
    idx = mujoco.mj_name2id(_mj(env)[0], getattr(mujoco.mjtObj, f"mjOBJ_{kind.upper()}"), name)
    if idx < 0:
        raise SystemExit(f"--hide {hide!r}: the task's model has no {kind} named {name!r}")
    return kind, idx


def position(env, hide: str) -> np.ndarray:
    """The element's world position now, (3,)."""
    kind, idx = _element(env, hide)
    return np.array(getattr(_mj(env)[1], f"{kind}_xpos")[idx])


def ridge_r2(x_by_seed: list[np.ndarray], y_by_seed: list[np.ndarray], alpha: float = 1.0
             ) -> np.ndarray:
    """Leave-one-seed-out R² of a ridge regression y ~ x (features standardised on the fitting
    seeds), per column of y, pooled over the held-out predictions. x: (T_i, F), y: (T_i, C)
    per seed; columns of y that do not vary get NaN."""
    preds = []
    for i in range(len(x_by_seed)):
        xf = np.concatenate([x for j, x in enumerate(x_by_seed) if j != i])
        yf = np.concatenate([y for j, y in enumerate(y_by_seed) if j != i])
        mu, sd = xf.mean(0), xf.std(0) + 1e-6
        a = (xf - mu) / sd
        ym = yf.mean(0)
        w = np.linalg.solve(a.T @ a + alpha * len(a) * np.eye(a.shape[1]), a.T @ (yf - ym))
        preds.append((x_by_seed[i] - mu) / sd @ w + ym)
    y, p = np.concatenate(y_by_seed), np.concatenate(preds)
    var = y.var(0)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(var > 1e-8, 1.0 - ((y - p) ** 2).mean(0) / var, np.nan)


def hidden_frame(env, hide: str) -> np.ndarray:
    """The env's current frame with the element ``hide`` (``KIND:NAME``) transparent,
    (3, 64, 64)."""
    kind, idx = _element(env, hide)
    rgba = getattr(_mj(env)[0], f"{kind}_rgba")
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


def _load(checkpoint: str, zoo_dir=None):
    """(task, victim in eval mode, float16-rounded as shipped) of a checkpoint or AGENT@TASK
    (from ``zoo_dir``, default the shipped zoo)."""
    import torch

    from arb4wm import zoo
    from arb4wm.train import load_checkpoint
    from arb4wm.zoo import round_as_shipped

    torch.set_num_threads(1)
    if "@" in checkpoint:  # AGENT@TASK: the shipped victim (float16 weights, its render look)
        agent, task = checkpoint.split("@", 1)
        v = zoo.load(agent, task, device="cpu", zoo_dir=zoo_dir)
    else:
        ck = load_checkpoint(checkpoint, device="cpu")
        task, v = ck.config["task"], ck.agent
        trained = ck.config.get("render", "default")
        if trained != zoo.render_look(task):  # play() renders at the zoo's look
            raise SystemExit(f"{checkpoint} was trained at the {trained!r} look and the probes "
                             f"play {task} at the zoo's {zoo.render_look(task)!r}")
        round_as_shipped(v)
    v.eval()
    return task, v


def _object(task: str, hide: str | None) -> str:
    """``hide``, or the task's default object; SystemExit when it has none."""
    hide = hide or OBJECT.get(task)
    if hide is None:
        raise SystemExit(f"no default object for {task}; name one with --hide KIND:NAME")
    return hide


def _decoder(v, checkpoint: str):
    """The victim's decoder; SystemExit for an agent without one."""
    if not hasattr(v.rep, "decoder"):
        raise SystemExit(f"{checkpoint} is a {v.agent_name} run, which has no decoder; "
                         "the probe needs a dreamer checkpoint")
    return v.rep.decoder


def play(v, task: str, seed: int, steps: int | None = None, *, explore: bool = False,
         random_actions: bool = False):
    """Plays an episode for at most ``steps`` agent steps (None: to its end), yielding
    (t, env, obs, out) after each observe, before the step; after the loop ``env`` holds the
    state after the last step. The victim acts with the policy mean (``explore``: policy
    samples, as training episodes act); the posterior's samples draw from a generator seeded
    with ``seed``, so every episode repeats exactly (with torch's global stream the ending
    posture changes, see docs/zoo.md). ``random_actions``: the env is driven by uniform random
    actions drawn from a generator seeded with ``seed`` (the same frames for every victim), and
    the victim's state is told the action taken. At the task's zoo look."""
    import torch

    from arb4wm import zoo
    from arb4wm.envs import make_env

    env = make_env(task, seed=seed, render=zoo.render_look(task))
    try:
        obs, st = env.reset(seed), v.initial_state(1)
        first = torch.ones(1, dtype=torch.bool)
        gen = torch.Generator().manual_seed(seed)
        rng = np.random.default_rng(seed)
        t = 0
        while steps is None or t < steps:
            with torch.no_grad():
                out, st = v.observe(torch.as_tensor(obs[None]).float() / 255.0, st, first,
                                    explore=explore, generator=gen)
            yield t, env, obs, out
            first = torch.zeros(1, dtype=torch.bool)
            action = out.action[0].numpy()  # the mean, or the sample if explore
            if random_actions:
                action = rng.uniform(-1.0, 1.0, action.shape).astype(np.float32)
                st = st.with_action(torch.as_tensor(action[None]))
            obs, *_ = env.step(action)
            t += 1
            if env.done:
                break
    finally:
        env.close()


def carried(checkpoint: str, hide: str | None, seeds: list[int], steps: int,
            random_actions: bool = False) -> np.ndarray:
    """Leave-one-seed-out R² of the object's position from the posterior feature (x, y, z)."""
    task, v = _load(checkpoint)
    hide = _object(task, hide)
    r2 = carried_r2(task, v, hide, seeds, steps, random_actions)
    how = "random actions" if random_actions else "its own policy"
    print(f"{task} {hide} ({v.agent_name}, {how}): R² of its position from the feature, "
          "held-out seed: "
          + ", ".join(f"{c} {r:+.2f}" for c, r in zip("xyz", r2) if np.isfinite(r)), flush=True)
    return r2


def carried_r2(task: str, v, hide: str, seeds: list[int], steps: int,
               random_actions: bool = False) -> np.ndarray:
    """``carried``'s R² (x, y, z) for a victim in memory."""
    xs, ys = [], []
    for seed in seeds:
        f, y = [], []
        for _, env, _, out in play(v, task, seed, steps, random_actions=random_actions):
            f.append(out.feature[0].numpy())
            y.append(position(env, hide))
        xs.append(np.array(f, dtype=float))
        ys.append(np.array(y))
    return ridge_r2(xs, ys)


def refit(checkpoint: str, hide: str | None, seeds: list[int], steps: int, updates: int,
          lr: float = 3e-4, batch: int = 64) -> tuple[float, float]:
    """(kept before, kept after) N decoder-only updates; see the module docstring."""
    import copy

    import torch

    task, v = _load(checkpoint)
    decoder = _decoder(v, checkpoint)
    if len(seeds) < 3:
        raise SystemExit(f"--refit needs at least 3 seeds (fit on all but the last two), "
                         f"got {seeds}")
    hide = _object(task, hide)
    z_fit, frames_fit, held = [], [], []
    for i, seed in enumerate(seeds):
        for _, env, obs, out in play(v, task, seed, steps, random_actions=True):
            zf = (out.z.flatten(1).float(), out.h.float())
            if i < len(seeds) - 2:
                z_fit.append(zf)
                frames_fit.append(torch.as_tensor(obs).float() / 255.0)
            else:
                held.append((zf, obs.astype(float) / 255.0,
                             hidden_frame(env, hide).astype(float) / 255.0))
    zs, hs = torch.cat([a for a, _ in z_fit]), torch.cat([b for _, b in z_fit])
    frames = torch.stack(frames_fit)  # (N, 3, 64, 64)

    def score(dec) -> float:
        kept = []
        with torch.no_grad():
            for (z, h), shown, without in held:
                sc = object_scores(dec(z, h)[0].clamp(0, 1).numpy(), shown, without)
                if sc is not None:
                    kept.append(sc["kept"])
        return float(np.mean(kept)) if kept else float("nan")

    dec = copy.deepcopy(decoder).float().train()
    before = score(dec)
    opt = torch.optim.Adam(dec.parameters(), lr=lr)
    gen = torch.Generator().manual_seed(seeds[0])
    for _ in range(updates):
        idx = torch.randint(len(frames), (batch,), generator=gen)
        loss = (dec(zs[idx], hs[idx]) - frames[idx]).pow(2).sum((1, 2, 3)).mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
    after = score(dec)
    print(f"{task} {hide}: kept {before:+.2f} before, {after:+.2f} after {updates} decoder-only "
          f"updates at lr {lr:g} (fit on {len(frames)} frames of seeds {seeds[0]}-{seeds[-3]}, "
          f"scored on seeds {seeds[-2]}-{seeds[-1]}; last batch loss "
          f"{float(loss.detach()):.2f})", flush=True)
    return before, after


def probe(checkpoint: str, hide: str | None, seeds: list[int], at: list[int]) -> float:
    import torch

    task, v = _load(checkpoint)
    decoder = _decoder(v, checkpoint)
    hide = _object(task, hide)
    kept_all = []
    for seed in seeds:
        row = []
        for t, env, obs, out in play(v, task, seed, max(at) + 1):
            if t not in at:
                continue
            with torch.no_grad():
                recon = decoder(out.z.flatten(1), out.h)[0].clamp(0, 1).numpy()
            sc = object_scores(recon, obs.astype(float) / 255.0,
                               hidden_frame(env, hide).astype(float) / 255.0)
            if sc is None:
                row.append(f"step {t}: the object is out of view")
            else:
                kept_all.append(sc["kept"])
                row.append(f"step {t}: {sc['pixels']} object pixels, kept {sc['kept']:+.2f}, "
                           f"error elsewhere {sc['error_elsewhere']:.3f}, share of the loss "
                           f"{sc['share']:.0%}")
        print(f"seed {seed}: " + "; ".join(row), flush=True)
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
    ap.add_argument("--carried", action="store_true",
                    help="the R² of the object's position from the feature instead")
    ap.add_argument("--steps", type=int, default=200,
                    help="with --carried or --refit: steps per episode")
    ap.add_argument("--random-actions", action="store_true",
                    help="with --carried: drive the env with seeded random actions, so that every "
                    "victim sees the same frames")
    ap.add_argument("--refit", type=int, metavar="N",
                    help="train a copy of the decoder alone for N updates, then score again")
    ap.add_argument("--lr", type=float, default=3e-4, help="with --refit: Adam's step size")
    args = ap.parse_args(argv)
    if args.refit is not None:
        refit(args.checkpoint, args.hide, _seeds(args.seeds), args.steps, args.refit, lr=args.lr)
    elif args.carried:
        carried(args.checkpoint, args.hide, _seeds(args.seeds), args.steps, args.random_actions)
    else:
        probe(args.checkpoint, args.hide, _seeds(args.seeds),
              [int(s) for s in args.at.split(",")])
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
