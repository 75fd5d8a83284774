"""How fast a configuration's latent learns a task's small object, trained offline on a saved replay.

    python tools/wm_screen.py RUN_DIR [--set FIELD=VALUE ...] [--updates 1500] [--at 500,1000,1500]
        [--seed 0] [--seeds 60-65] [--steps 200] [--hide KIND:NAME] [--out screen.jsonl]

Builds a fresh victim of the run's agent with the preset values the run started with (before
any ``--retune``; ``--set`` lays changes over them, as ``arb4wm train --set`` does), and trains it with the trainer's optimizer and its
whole loss (world model, actor and critic, as one online update does) on batches drawn from the
run's saved replay (``RUN_DIR/replay.npz``, which stays fixed: no collection). At each count of
updates in ``--at`` it scores, on a float16-rounded copy (as shipped), the held-out-seed R² of
the object's position from the posterior feature on seeded random-action episodes: the number
``tools/decode_probe.py CHECKPOINT --carried --random-actions`` prints (same seeds, same
steps, same fit). Every configuration screened on one replay sees the same frames, so the
screen compares how soon configurations' latents take up the object, without the hours of
collection a run from zero needs; what a policy would then do with it is not measured, and
whether an early count ranks configurations as their later level does is not established
(docs/zoo.md, "An offline screen").

Seeds outside 20-53, as in the other probes. Used for docs/zoo.md ("An offline screen").
"""
from __future__ import annotations

import argparse
import copy
import json
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
import decode_probe  # noqa: E402


def _settings(pairs: list[str]) -> dict:
    out = {}
    for pair in pairs:
        if "=" not in pair:
            raise SystemExit(f"--set {pair!r}: expected FIELD=VALUE")
        k, v = pair.split("=", 1)
        out[k] = v
    return out


def started_with(cfg: dict) -> dict:
    """The preset values a run started with: its recorded values with every ``--retune`` undone.
    Each changed field takes the ``old`` of its first recorded change, the value in force until
    then (for lr, the preset's: the schedule's drop, recorded ``by`` it, comes first or not at
    all before a hand retune)."""
    values = dict(cfg["preset_values"])
    seen = set()
    for change in cfg.get("retuned", []):
        if change["field"] not in seen:
            values[change["field"]] = change["old"]
            seen.add(change["field"])
    return values


def build(run_dir: Path, overrides: dict, seed: int, threads: int = 1):
    """(task, victim, optimizer, replay, preset, config) for a fresh victim on the run's replay."""
    import torch

    from arb4wm.agents import make_agent
    from arb4wm.agents.presets import Preset
    from arb4wm.io import load_checkpoint
    from arb4wm.train import ReplayBuffer, make_optimizer
    from arb4wm.zoo import render_look

    torch.set_num_threads(threads)
    cfg = load_checkpoint(run_dir / "checkpoint.pt", device="cpu").config
    task = cfg["task"]
    if cfg.get("render", "default") != render_look(task):
        raise SystemExit(f"{run_dir}'s replay was rendered at the {cfg.get('render')!r} look and "
                         f"the screen scores {task} at the zoo's {render_look(task)!r}")
    p = Preset.from_dict({**started_with(cfg), **overrides})
    v = make_agent(cfg["agent"], p, task, device="cpu", seed=seed)
    opt = make_optimizer(v, p)
    with np.load(run_dir / "replay.npz") as d:  # as a resumed run loads it, each array once
        streams, held = d["is_first"].shape
        replay = ReplayBuffer(streams, streams * held, v.action_dim)
        replay.load_state_dict(d)
    return task, v, opt, replay, p, cfg


def update(v, opt, replay, p, rng, updates_done: int) -> dict:
    """One update as ``Trainer.update`` makes it (the schedule's lr drop included)."""
    from arb4wm.train import gradient_step

    metrics = gradient_step(v, opt, replay, p, rng, "cpu")
    if p.lr_decay_at and updates_done + 1 == p.lr_decay_at:
        for group in opt.param_groups:
            group["lr"] = p.lr_decay_to
    return metrics


def score(task: str, v, hide: str, seeds: list[int], steps: int) -> np.ndarray:
    """R² (x, y, z) of the object's position on a float16-rounded copy of ``v``."""
    from arb4wm.zoo import round_as_shipped

    w = copy.deepcopy(v)
    round_as_shipped(w)
    w.eval()
    return decode_probe.carried_r2(task, w, hide, seeds, steps, random_actions=True)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("run_dir", type=Path, help="a run folder holding checkpoint.pt and replay.npz")
    ap.add_argument("--set", action="append", default=[], metavar="FIELD=VALUE",
                    help="a preset value to change (repeatable)")
    ap.add_argument("--updates", type=int, default=1500)
    ap.add_argument("--at", default="500,1000,1500", help="update counts to score at")
    ap.add_argument("--seed", type=int, default=0, help="the victim's initialisation and batches")
    ap.add_argument("--seeds", default="60-65", help="the random-action episodes scored")
    ap.add_argument("--steps", type=int, default=200, help="steps per scored episode")
    ap.add_argument("--hide", help="KIND:NAME of the object (default: the task's)")
    ap.add_argument("--out", type=Path, help="append one JSON line per scored point")
    args = ap.parse_args(argv)
    at = sorted({int(a) for a in args.at.split(",")})
    if at and (at[0] < 0 or at[-1] > args.updates):
        raise SystemExit(f"--at {args.at}: every count must lie in 0..--updates ({args.updates})")
    overrides = _settings(args.set)
    task, v, opt, replay, p, cfg = build(args.run_dir, overrides, args.seed)
    hide = decode_probe._object(task, hide=args.hide)
    seeds = decode_probe._seeds(args.seeds)
    rng = np.random.default_rng(args.seed)
    label = " ".join(f"{k}={x}" for k, x in overrides.items()) or "the run's preset"
    print(f"{cfg['agent']} {task}, {label}: {args.updates} updates on {len(replay)} replayed "
          f"steps of {args.run_dir}", flush=True)
    start, metrics = time.time(), {}
    for n in range(args.updates + 1):
        if n in at:
            r2 = score(task, v, hide, seeds, args.steps)
            rec = dict(run=str(args.run_dir), set=overrides, seed=args.seed, updates=n,
                       r2={c: round(float(r), 3) for c, r in zip("xyz", r2) if np.isfinite(r)},
                       decoder=(round(metrics["decoder"], 3) if "decoder" in metrics
                                else None),
                       seconds=round(time.time() - start, 1))
            loss = ("" if rec["decoder"] is None
                    else f"last decoder loss {rec['decoder']:.2f}; ")
            print(f"  {n:>5} updates: R² " + ", ".join(f"{c} {r:+.2f}" for c, r in
                                                      rec["r2"].items())
                  + f" ({loss}{rec['seconds']:.0f} s)", flush=True)
            if args.out:
                with open(args.out, "a") as f:
                    f.write(json.dumps(rec) + "\n")
        if n < args.updates:
            metrics = update(v, opt, replay, p, rng, n)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
