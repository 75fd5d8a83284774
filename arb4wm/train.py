"""Replay buffer, trainer and checkpoints (resumable, written atomically).

A run directory holds ``checkpoint.pt`` (weights, optimizer, trainer state, config, curve),
``replay.npz`` (the replay buffer, so a resumed run continues the same data) and
``metrics.jsonl`` (one JSON object per evaluation or loss report). Every file but the log is
written to a temporary name and renamed, so a run killed at any moment leaves the previous good
copy; the log is appended to, and rewritten on resume to agree with the checkpoint
(:func:`reconcile_log`).
"""
from __future__ import annotations

import json
import math
import os
import subprocess
import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import torch

from . import __version__
from .agents import Victim, get_preset, make_agent, resolve_device
from .agents.optim import LaProp
from .agents.presets import Preset
from .envs import EnvPool, check_render, task_spec, zoo_render_look
from .io import (FORMAT, Checkpoint, CheckpointError, atomic_write,  # noqa: F401 (re-exported)
                 check_compatible, load_checkpoint, save_checkpoint)

TRAIN_SEED_BASE = 1000  # training episodes use seeds >= 1000: the evaluation seeds 20-39 are held out


def train_seeds(episodes_done: int, envs: int) -> list[int]:
    """The seeds of the next reset of the ``envs`` collection envs after ``episodes_done``
    training episodes: env i's k-th episode has seed ``TRAIN_SEED_BASE + k * envs + i``."""
    return [TRAIN_SEED_BASE + episodes_done + i for i in range(envs)]


# The periodic evaluation (training curves, best.pt, the validation candidates) runs on seeds
# 50, 51, ...: apart from the reported seeds 20-39 and the validation seeds 40-49, so no seed a
# table reports takes part in choosing a victim (runs before this change used 20-23).
EVAL_SEED_BASE = 50


def code_version() -> str:
    try:
        rev = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True,
                             text=True, cwd=Path(__file__).parent, timeout=5).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        rev = ""
    return f"{__version__}+{rev}" if rev else __version__


# ----------------------------------------------------------------------------- replay


class ReplayBuffer:
    """uint8 frames with their step data, one stream per collection env.

    Step t of a stream holds obs_t, the action taken at obs_t, the reward received on arriving at
    obs_t (0 at an episode's first step), is_first_t and is_terminal_t. Sampled sequences may
    cross an episode start: ``is_first`` marks it and the world model resets its state there; the
    first step of every sampled sequence is marked ``is_first`` too, since training starts each
    sequence from the zero state.
    """

    KEYS = ("obs", "action", "reward", "is_first", "is_terminal")

    def __init__(self, streams: int, capacity: int, action_dim: int):
        self.streams, self.action_dim = streams, action_dim
        self.cap = max(1, capacity // streams)
        self.data = {
            "obs": np.zeros((streams, self.cap, 3, 64, 64), np.uint8),
            "action": np.zeros((streams, self.cap, action_dim), np.float32),
            "reward": np.zeros((streams, self.cap), np.float32),
            "is_first": np.zeros((streams, self.cap), bool),
            "is_terminal": np.zeros((streams, self.cap), bool),
        }
        self.count = 0  # steps written per stream (all streams advance together)

    def __len__(self) -> int:
        return min(self.count, self.cap) * self.streams

    def add(self, obs, action, reward, is_first, is_terminal) -> None:
        """One step for every stream: obs (E, 3, 64, 64), action (E, A), ... (E,)."""
        i = self.count % self.cap
        for k, v in zip(self.KEYS, (obs, action, reward, is_first, is_terminal)):
            self.data[k][:, i] = v
        self.count += 1

    def sample(self, batch: int, length: int, rng: np.random.Generator) -> dict[str, np.ndarray]:
        filled = min(self.count, self.cap)
        if filled < length:
            raise ValueError(f"replay holds {filled} steps per stream, need {length}")
        stream = rng.integers(0, self.streams, batch)
        # valid starts: sequences that do not cross the write head of a full ring buffer
        offset = rng.integers(0, filled - length + 1, batch)
        base = (self.count - filled) % self.cap if self.count > self.cap else 0
        idx = (base + offset[:, None] + np.arange(length)) % self.cap  # (B, T)
        out = {k: self.data[k][stream[:, None], idx] for k in self.KEYS}
        out["is_first"][:, 0] = True
        return out

    def state_dict(self) -> dict[str, np.ndarray]:
        n = min(self.count, self.cap)
        d = {k: v[:, :n] if self.count <= self.cap else v for k, v in self.data.items()}
        d["count"] = np.array(self.count)
        return d

    def load_state_dict(self, d) -> None:
        self.count = int(d["count"])
        for k in self.KEYS:
            arr = d[k]
            self.data[k][:, : arr.shape[1]] = arr


# ----------------------------------------------------------------------------- evaluation


CANDIDATES = "candidates"  # a run's folder of its best periodic evaluations' weights


def candidate_scores(folder) -> dict[Path, tuple[float, int]]:
    """``{path: (periodic score, step)}`` of the candidates kept in ``folder``."""
    held = {}
    for path in sorted(Path(folder).glob("step-*.pt")):
        try:
            payload = torch.load(path, map_location="cpu", weights_only=True)
            sel = payload["config"]["selected"]
            held[path] = (float(sel["score"]), int(sel["step"]))
        except Exception as err:  # truncated zip, foreign file, missing keys
            raise CheckpointError(f"candidate {path} is damaged ({type(err).__name__}: {err}); "
                                  f"restore it or delete it (the run's other weights are "
                                  f"unaffected)") from None
    return held


def keep_candidate(folder, agent: Victim, config: dict, curve: list, keep: int) -> bool:
    """Keep this evaluation's compact weights (``folder/step-NNNNNNN.pt``) if it is among the
    ``keep`` best periodic evaluations so far (ties keep the earlier one; a re-evaluated step
    replaces its file), then drop whatever is beyond the ``keep`` best. Returns whether it was
    kept. The new file is complete before any other is removed."""
    folder = Path(folder)
    score, step = float(config["selected"]["score"]), int(config["selected"]["step"])
    path = folder / f"step-{step:07d}.pt"
    held = {p: v for p, v in candidate_scores(folder).items() if p != path}
    rank = lambda kv: (-kv[1][0], kv[1][1])  # noqa: E731  higher score first, then earlier
    kept = sorted([*held.items(), (path, (score, step))], key=rank).index(
        (path, (score, step))) < keep
    if kept:
        save_checkpoint(path, agent, config, curve)
        held[path] = (score, step)
    elif path.exists():  # a re-evaluated step that no longer qualifies
        path.unlink()
    for stale, _ in sorted(held.items(), key=rank)[keep:]:
        stale.unlink()
    return kept


def evaluate_clean(agent: Victim, task_id: str, seeds, episode_frames: int | None = None,
                   workers: int | None = None, seed: int = 0, progress: bool = False) -> np.ndarray:
    """Normalised scores of clean episodes (policy mean), one per seed: the evaluator's
    eps = 0 cell, so training curves and attack results come from one code path."""
    from .evaluator import evaluate

    was_training = agent.training
    agent.eval()
    try:
        res = evaluate(agent, task_id, seeds=seeds, objective="random", eps=0.0,
                       episode_frames=episode_frames, workers=workers, seed=seed, progress=progress)
    finally:
        agent.train(was_training)
    return res.scores()


# ----------------------------------------------------------------------------- trainer


def _stop_flag():
    """SIGINT/SIGTERM set a flag the training loop checks between steps (so a stop never lands
    half-way through an optimizer step); returns (flag list, restore function)."""
    import signal
    import threading

    flag: list = []
    if threading.current_thread() is not threading.main_thread():
        return flag, lambda: None
    old = {sig: signal.getsignal(sig) for sig in (signal.SIGINT, signal.SIGTERM)}

    def handler(signum, frame):
        if flag:  # a second signal: stop right away
            raise KeyboardInterrupt
        flag.append(signum)

    for sig in old:
        signal.signal(sig, handler)
    return flag, lambda: [signal.signal(sig, h) for sig, h in old.items()]


def _savez(path: Path, arrays: dict) -> None:
    with open(path, "wb") as f:
        np.savez(f, **arrays)


def _log(path: Path, record: dict) -> None:
    with open(path, "a") as f:
        f.write(json.dumps(record) + "\n")


_KIND_ORDER = {"loss": 0, "retune": 1, "eval": 2}  # within one step: the order they happen


def reconcile_log(path: Path, curve: list, updates: int, retuned: list) -> int:
    """Rewrite ``metrics.jsonl`` (atomically) to agree with the checkpoint a run resumes from:
    its evaluations are exactly the checkpoint's curve, loss reports those up to its update
    count, retunes those its config records, each once; a line torn by a kill is dropped.
    Records written after the checkpoint (by the run that was killed) are removed, since the
    resumed run writes them again. Returns how many lines were dropped."""
    path = Path(path)
    lines = path.read_text().splitlines() if path.exists() else []
    kept, seen = [], set()
    for line in lines:
        try:
            rec = json.loads(line)
        except json.JSONDecodeError:
            continue  # torn by a kill mid-write
        kind = rec.get("kind") if isinstance(rec, dict) else None
        if kind == "loss" and rec.get("updates", updates + 1) <= updates:
            key = ("loss", rec["updates"])
        elif kind == "retune":
            key = ("retune", rec.get("step"), rec.get("field"), rec.get("new"))
            if not any((r.get("step"), r.get("field"), r.get("new")) == key[1:] for r in retuned):
                continue
        else:
            continue  # evaluations come from the curve; anything else is not ours
        if key not in seen:
            seen.add(key)
            kept.append(rec)
    kept += [dict(r) for r in curve]
    kept.sort(key=lambda r: (r.get("step", 0), _KIND_ORDER.get(r.get("kind"), 3)))
    text = "".join(json.dumps(r) + "\n" for r in kept)
    atomic_write(path, lambda tmp: Path(tmp).write_text(text))
    return len(lines) - len(kept)


def _check_train_args(steps, seed, threads, train_ratio, eval_every, eval_episodes, eval_frames,
                      episode_frames, prefill, checkpoint_every, out) -> None:
    """Refuse settings that would train nothing, or something else than asked, silently."""
    from .schema import number, positive_int

    positive_int(steps, "train: steps (agent steps, the run's total)")
    positive_int(seed, "train: seed", 0)
    for name, value, low in (("threads", threads, 1), ("eval_every", eval_every, 1),
                             ("eval_episodes", eval_episodes, 1), ("eval_frames", eval_frames, 2),
                             ("episode_frames", episode_frames, 2), ("prefill", prefill, 0)):
        if value is not None:
            positive_int(value, f"train: {name}", low)
    if train_ratio is not None:
        number(train_ratio, "train: train_ratio (replayed steps per env step)", 0.0, open_lo=True)
    number(checkpoint_every, "train: checkpoint_every (seconds)", 0.0, open_lo=True)
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise ValueError(f"train: out {out} is a file; a run writes a folder")


RETUNABLE = ("lr", "entropy")  # preset fields a resumed run may change (recorded)


def train(agent_name: str, task_id: str, preset: str = "tiny", steps: int = 10_000,
          out: str | Path = "runs/run", resume: bool = False, seed: int = 0,
          device: str = "auto", train_ratio: float | None = None, eval_every: int | None = None,
          eval_episodes: int | None = None, eval_frames: int | None = None,
          episode_frames: int | None = None, checkpoint_every: float = 600.0,
          replay_capacity: int = 200_000, prefill: int | None = None,
          overrides: dict | None = None, progress: bool = True,
          threads: int | None = None, retune: dict | None = None,
          compile: bool = False, keep_candidates: int = 5, render: str = "zoo") -> Checkpoint:
    """Train one victim for ``steps`` agent steps (2 frames each); returns the final checkpoint.

    ``train_ratio``: replayed steps per environment step (default: the preset's).
    ``overrides``: preset fields to change (recorded in the checkpoint's ``preset_values``).
    ``threads``: torch CPU threads (default: every core; 1 lets two runs share 2 cores).
    ``retune``: with ``resume``, change one of :data:`RETUNABLE` from the current step on (e.g.
    anneal the learning rate); each change is recorded in the config's ``retuned`` list with
    its step, the old and the new value, and logged to ``metrics.jsonl``.
    ``compile``: ``torch.compile`` the RSSM transition (:meth:`Victim.compile`; measure first
    with ``arb4wm bench train --compile``).
    ``keep_candidates``: keep the compact weights of this many best periodic evaluations in
    ``out/candidates/`` (0: none), the pool ``arb4wm zoo add --select validation`` chooses from
    on held-out validation seeds (a four-seed evaluation is a noisy selector).
    ``render``: the render look of training and evaluation episodes (``arb4wm.envs.RENDER_LOOKS``;
    ``zoo``: the zoo's look for this task, :func:`arb4wm.envs.zoo_render_look`), recorded in the
    checkpoint so the victim is always evaluated with it.
    """
    from tqdm.auto import tqdm

    task_spec(task_id)
    _check_train_args(steps, seed, threads, train_ratio, eval_every, eval_episodes, eval_frames,
                      episode_frames, prefill, checkpoint_every, out)
    render = check_render(zoo_render_look(task_id) if render == "zoo" else render)
    if isinstance(keep_candidates, bool) or int(keep_candidates) != keep_candidates \
            or keep_candidates < 0:
        raise ValueError(f"keep_candidates={keep_candidates!r}: expected an integer >= 0")
    p = get_preset(preset)
    if overrides:
        p = Preset.from_dict({**p.to_dict(), **overrides})
    out = Path(out)
    if resume and (out / "checkpoint.pt").exists():
        # a resumed run keeps the preset values it was started with (the preset may have been
        # retuned since); overrides given now must agree with them
        saved = load_checkpoint(out / "checkpoint.pt", device="cpu").config
        check_compatible(out / "checkpoint.pt", saved,
                         dict(agent=agent_name, preset=preset, task=task_id,
                              action_dim=saved.get("action_dim"),
                              render=render))
        saved_p = Preset.from_dict(saved["preset_values"])
        clash = {k: (getattr(saved_p, k), v) for k, v in (overrides or {}).items()
                 if getattr(saved_p, k) != getattr(Preset.from_dict({**saved_p.to_dict(), k: v}), k)}
        if clash:
            raise CheckpointError(f"{out / 'checkpoint.pt'} was started with "
                                  + ", ".join(f"{k}={a!r}" for k, (a, b) in clash.items())
                                  + "; --resume cannot change preset values")
        p = saved_p
        if retune:
            bad = sorted(set(retune) - set(RETUNABLE))
            if bad:
                raise ValueError(f"--retune {bad}: only {', '.join(RETUNABLE)} can change mid-run")
            for k, v in retune.items():
                if isinstance(v, bool):
                    raise ValueError(f"--retune {k}={v!r}: expected a number")
            p = Preset.from_dict({**saved_p.to_dict(), **retune})
            if p.lr <= 0 or p.entropy < 0:
                raise ValueError(f"--retune: lr must be > 0 and entropy >= 0 (got lr={p.lr}, "
                                 f"entropy={p.entropy})")
            # a no-op is not recorded (lr: checked below against the lr in force)
            retune = {k: (getattr(saved_p, k), getattr(p, k)) for k in retune
                      if k == "lr" or getattr(saved_p, k) != getattr(p, k)}
    elif retune:
        raise ValueError(f"--retune changes a resumed run, and {out / 'checkpoint.pt'} does not "
                         "exist" if resume else
                         "--retune changes a resumed run; pass --resume (new runs take --set)")
    ratio = p.train_ratio if train_ratio is None else float(train_ratio)
    eval_every = p.eval_every if eval_every is None else eval_every
    eval_episodes = p.eval_episodes if eval_episodes is None else eval_episodes
    prefill = p.prefill if prefill is None else prefill
    ckpt_path, replay_path, log_path = out / "checkpoint.pt", out / "replay.npz", out / "metrics.jsonl"
    best_path = out / "best.pt"  # compact checkpoint of the best periodic evaluation so far
    dev = resolve_device(device)
    if dev.type == "cpu":
        torch.set_num_threads(threads or max(1, os.cpu_count() or 1))
    agent = make_agent(agent_name, p, task_id, device=dev, seed=seed)
    agent.render = render
    if compile:
        agent.compile()
    config = dict(agent=agent_name, preset=preset, preset_values=p.to_dict(), task=task_id,
                  action_dim=agent.action_dim, seed=seed, steps=0, frames=0, train_ratio=ratio,
                  episode_frames=episode_frames, code_version=code_version(), retuned=[],
                  render=render)
    opt = LaProp(agent.trainable_parameters(), lr=p.lr, betas=p.betas, eps=p.eps, agc=p.agc,
                 agc_pmin=p.agc_pmin, warmup=p.warmup)
    replay = ReplayBuffer(p.envs, replay_capacity, agent.action_dim)
    rng = np.random.default_rng(seed)
    torch.manual_seed(seed)
    tr = dict(env_steps=0, updates=0, episodes=0, wall=0.0, next_eval=0)
    curve: list = []

    def record_change(field_name, old, new, **how):  # a --retune or the schedule's lr drop
        change = dict(step=tr["env_steps"], updates=tr["updates"], field=field_name, old=old,
                      new=new, **how)
        config["retuned"].append(change)
        _log(log_path, dict(kind="retune", **change))

    if resume and ckpt_path.exists():
        ck = load_checkpoint(ckpt_path, device=dev)
        check_compatible(ckpt_path, ck.config, config)
        agent.load_state_dict(ck.agent.state_dict())
        opt.load_state_dict(ck.optimizer)
        config["retuned"] = list(ck.config.get("retuned", []))
        if retune and "lr" in retune:
            # the lr in force is the optimizer's (a scheduled decay may have changed it)
            in_force = opt.param_groups[0]["lr"]
            if in_force == p.lr:
                del retune["lr"]
                p = replace(p, lr=saved_p.lr)
                config["preset_values"] = p.to_dict()
            else:
                retune["lr"] = (in_force, p.lr)
                for group in opt.param_groups:  # the loaded state carries the old learning rate
                    group["lr"] = p.lr
        tr, curve = dict(ck.trainer), list(ck.curve)
        rng.bit_generator.state = json.loads(tr.pop("np_rng"))
        for k, (old, new) in (retune or {}).items():
            record_change(k, old, new)
        torch.set_rng_state(torch.as_tensor(tr.pop("torch_rng"), dtype=torch.uint8))
        if replay_path.exists():
            try:
                with np.load(replay_path) as d:
                    replay.load_state_dict(d)
            except Exception as e:
                raise CheckpointError(f"{replay_path}: cannot read the replay buffer ({e}); "
                                      "restore it or delete it to resume with an empty one") from e
        tr.pop("best_score", None)
        tr.pop("best_step", None)
        if best_path.exists():  # best.pt on disk is the truth (it may be newer than this state)
            sel = load_checkpoint(best_path, device="cpu").config.get("selected") or {}
            if "score" in sel:
                tr.update(best_score=sel["score"], best_step=sel["step"])
        if tr["env_steps"] >= steps:
            raise ValueError(f"train: {ckpt_path} already has {tr['env_steps']} agent steps and "
                             f"--steps {steps} is the run's total; ask for more to continue")
        candidate_scores(out / CANDIDATES)  # a damaged candidate is named now, not mid-run
        reconcile_log(log_path, curve, tr["updates"], config["retuned"])
    elif ckpt_path.exists() and not resume:
        raise CheckpointError(f"{ckpt_path} exists; pass --resume to continue it or pick another --out")
    else:  # a fresh run: candidates left by an earlier one that never saved are not its own
        for stale in sorted((out / CANDIDATES).glob("step-*.pt")):
            stale.unlink()
        if resume and out.exists():
            print(f"arb4wm train --resume: {out} has no checkpoint.pt (the run was stopped "
                  f"before its first save, every {checkpoint_every:.0f} s); starting from step 0"
                  + (" and clearing its metrics.jsonl" if log_path.exists() else ""),
                  file=sys.stderr, flush=True)
        if log_path.exists():  # records of a run that never saved agree with no checkpoint
            atomic_write(log_path, lambda tmp: Path(tmp).write_text(""))
    out.mkdir(parents=True, exist_ok=True)

    def save():
        config.update(steps=tr["env_steps"], frames=2 * tr["env_steps"])
        state = dict(tr, np_rng=json.dumps(rng.bit_generator.state),
                     torch_rng=torch.get_rng_state().tolist())
        atomic_write(replay_path, lambda tmp: _savez(tmp, replay.state_dict()))
        save_checkpoint(ckpt_path, agent, config, curve, opt, state)

    if retune:  # make the change durable now, not at the next periodic save
        save()

    eval_seeds = list(range(EVAL_SEED_BASE, EVAL_SEED_BASE + eval_episodes))

    def run_eval():
        scores = evaluate_clean(agent, task_id, eval_seeds, episode_frames=eval_frames, seed=seed)
        rec = dict(kind="eval", step=tr["env_steps"], frames=2 * tr["env_steps"],
                   updates=tr["updates"], wall=round(tr["wall"], 1),
                   score=float(np.mean(scores)), scores=[float(s) for s in scores])
        curve.append(rec)
        _log(log_path, rec)
        def selected_cfg(by):
            return dict(config, steps=tr["env_steps"], frames=2 * tr["env_steps"],
                        selected=dict(by=by, step=rec["step"], score=rec["score"],
                                      eval_frames=eval_frames, eval_seeds=eval_seeds))

        if rec["score"] > tr.get("best_score", -np.inf):  # keep the weights of the best evaluation
            tr.update(best_score=rec["score"], best_step=rec["step"])
            save_checkpoint(best_path, agent, selected_cfg("best periodic evaluation"), list(curve))
        if keep_candidates:
            keep_candidate(out / CANDIDATES, agent, selected_cfg("periodic evaluation"),
                           list(curve), keep_candidates)
        return rec["score"]

    seq = p.batch * p.seq_len
    start_wall = time.time() - tr["wall"]
    last_save = time.time()
    bar = tqdm(total=steps, initial=tr["env_steps"], desc=f"{agent_name} {task_id}",
               unit="step", disable=not progress)
    latest = curve[-1]["score"] if curve else float("nan")
    pool = EnvPool(task_id, train_seeds(tr["episodes"], p.envs),
                   episode_frames=episode_frames, render=render)
    stop, restore_signals = _stop_flag()
    try:
        agent.train()
        while tr["env_steps"] < steps:
            # --- one episode per env, in lockstep (all have the same length)
            obs = pool.reset(train_seeds(tr["episodes"], p.envs))
            tr["episodes"] += p.envs
            state = agent.initial_state(p.envs)
            reward = np.zeros(p.envs, np.float32)
            first = np.ones(p.envs, bool)
            while True:
                if tr["env_steps"] >= tr["next_eval"]:
                    latest = run_eval()
                    tr["next_eval"] += eval_every
                    bar.set_postfix(score=f"{latest:.3f}", updates=tr["updates"])
                with torch.no_grad():
                    image = torch.as_tensor(obs, device=dev).float() / 255.0
                    step_out, state = agent.observe(image, state, torch.as_tensor(first, device=dev),
                                                    explore=True)
                    action = step_out.action.cpu().numpy()
                if len(replay) < prefill:
                    action = rng.uniform(-1, 1, action.shape).astype(np.float32)
                    state = state.with_action(torch.as_tensor(action, device=dev))
                replay.add(obs, action, reward, first, np.zeros(p.envs, bool))
                if not pool.alive.any():
                    break
                obs, reward, done, _ = pool.step(action)
                reward = reward.astype(np.float32)
                first = np.zeros(p.envs, bool)
                tr["env_steps"] += p.envs
                bar.update(p.envs)
                # --- updates owed by the train ratio
                if len(replay) >= max(prefill, p.seq_len * p.envs):
                    due = math.floor((tr["env_steps"] * ratio) / seq)
                    while tr["updates"] < due:
                        batch = replay.sample(p.batch, p.seq_len, rng)
                        batch = {k: torch.as_tensor(v, device=dev) for k, v in batch.items()}
                        loss, metrics = agent.loss(batch)
                        opt.zero_grad(set_to_none=True)
                        loss.backward()
                        opt.step()
                        agent.after_update()
                        tr["updates"] += 1
                        # the schedule's drop, unless the lr was already retuned by hand
                        if (p.lr_decay_at and tr["updates"] == p.lr_decay_at
                                and not any(r["field"] == "lr" and "by" not in r
                                            for r in config["retuned"])):
                            record_change("lr", opt.param_groups[0]["lr"], p.lr_decay_to,
                                          by="lr_decay_at")
                            for group in opt.param_groups:
                                group["lr"] = p.lr_decay_to
                            save()  # durable now, as a --retune is
                            last_save = time.time()
                        if tr["updates"] % 100 == 0:
                            _log(log_path, dict(kind="loss", step=tr["env_steps"],
                                                updates=tr["updates"], **metrics))
                            bar.set_postfix(score=f"{latest:.3f}", updates=tr["updates"])
                tr["wall"] = time.time() - start_wall
                if stop:
                    raise KeyboardInterrupt
                if time.time() - last_save > checkpoint_every:
                    save()
                    last_save = time.time()
                if tr["env_steps"] >= steps:
                    break
        latest = run_eval()
        tr["wall"] = time.time() - start_wall
        save()
    except KeyboardInterrupt:  # Ctrl-C or SIGTERM, at a step boundary: keep the progress made
        tr["wall"] = time.time() - start_wall
        save()
        raise
    finally:
        restore_signals()
        pool.close()
        bar.close()
    return load_checkpoint(ckpt_path, device=dev)


def export_victim(checkpoint_path, out_path) -> dict:
    """A compact victim (weights, config, curve; no optimizer, trainer or replay)."""
    ck = load_checkpoint(checkpoint_path, device="cpu")
    save_checkpoint(out_path, ck.agent, ck.config, ck.curve)
    return ck.config
