"""Replay buffer, trainer and checkpoints (resumable, written atomically).

A run directory holds ``checkpoint.pt`` (weights, optimizer, trainer state, config, curve),
``replay.npz`` (the replay buffer, so a resumed run continues the same data) and
``metrics.jsonl`` (one JSON object per evaluation, loss report or finished training episode;
``kind="episode"`` gives each collection env's return and normalised score, the learning signal
before the periodic evaluation shows any, e.g. MetaWorld's dense reward before its first
success). Every file but the log is written to a temporary name and renamed, so a run killed at
any moment leaves the previous good copy; the log is appended to, and rewritten on resume to
agree with the checkpoint (:func:`reconcile_log`).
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
from .agents import VARIANTS, Victim, get_preset, make_agent, resolve_device
from .agents.optim import LaProp
from .agents.presets import Preset
from .envs import EnvPool, check_render, task_spec, zoo_render_look
from .io import (FORMAT, Checkpoint, CheckpointError, atomic_write,  # noqa: F401 (re-exported)
                 check_compatible, load_checkpoint, save_checkpoint)

TRAIN_SEED_BASE = 1000  # training episodes use seeds >= 1000: the evaluation seeds 20-39 are held out


# A run continued from a victim's weights (``init``) numbers its training episodes from here, so
# it never replays the episodes of the run that made those weights.
INIT_EPISODE_OFFSET = 100_000


def train_seeds(episodes_done: int, envs: int) -> list[int]:
    """The seeds of the next reset of the ``envs`` collection envs after ``episodes_done``
    training episodes: env i's k-th episode has seed ``TRAIN_SEED_BASE + k * envs + i``."""
    return [TRAIN_SEED_BASE + episodes_done + i for i in range(envs)]


# The periodic evaluation (training curves, best.pt, the validation candidates) runs on seeds
# 50, 51, ...: apart from the reported seeds 20-39 and the validation seeds 40-49, so no seed a
# table reports takes part in choosing a victim (runs before this change used 20-23).
EVAL_SEED_BASE = 50


def code_version() -> str:
    """``__version__+<commit>``: the commit from git, or, in a tree made by ``git archive`` (no
    ``.git``), from ``arb4wm/COMMIT``, which the archive fills in (``.gitattributes``:
    export-subst); ``__version__`` alone where neither knows."""
    here = Path(__file__).parent
    try:
        rev = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True,
                             text=True, cwd=here, timeout=5).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        rev = ""
    if not rev:
        try:
            rev = (here / "COMMIT").read_text().strip()
        except OSError:
            rev = ""
        if rev.startswith("$Format"):   # a checkout, not an archive: nothing was filled in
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


def candidate_rank(score: float, ret: float | None, step: int) -> tuple:
    """How periodic evaluations are ranked for ``best.pt`` and ``candidates/`` (largest first):
    the score, then the mean raw return (on MetaWorld the score is success, 0 for long stretches,
    and the return shows which weights come nearer; a record without one ranks below one with
    it), then the later step (more training; before, ties kept the earliest step, so a run whose
    first evaluations all scored 0 held its untrained weights as candidates)."""
    return (float(score), -np.inf if ret is None else float(ret), int(step))


def mean_return(returns) -> float:
    """An evaluation's mean raw return, as selections record and rank it (3 decimals)."""
    return round(float(np.mean(returns)), 3)


def selected_return(selected: dict, curve: list) -> float | None:
    """A selection record's mean raw return: its own, else (weights saved before the record
    held one) the mean of the ``returns`` its evaluation logged in the curve, else None."""
    if selected.get("return") is not None:
        return float(selected["return"])
    rec = next((c for c in curve if c.get("kind", "eval") == "eval"
                and c.get("step") == selected.get("step") and c.get("returns")), None)
    return None if rec is None else mean_return(rec["returns"])


def _held_candidates(folder) -> dict[Path, tuple[float, float | None, int]]:
    held = {}
    for path in sorted(Path(folder).glob("step-*.pt")):
        try:
            payload = torch.load(path, map_location="cpu", weights_only=True)
            sel = payload["config"]["selected"]
            held[path] = (float(sel["score"]), selected_return(sel, payload.get("curve") or []),
                          int(sel["step"]))
        except Exception as err:  # truncated zip, foreign file, missing keys
            raise CheckpointError(f"candidate {path} is damaged ({type(err).__name__}: {err}); "
                                  f"restore it or delete it (the run's other weights are "
                                  f"unaffected)") from None
    return held


def candidate_scores(folder) -> dict[Path, tuple[float, int]]:
    """``{path: (periodic score, step)}`` of the candidates kept in ``folder``."""
    return {p: (score, step) for p, (score, _, step) in _held_candidates(folder).items()}


def keep_candidate(folder, agent: Victim, config: dict, curve: list, keep: int) -> bool:
    """Keep this evaluation's compact weights (``folder/step-NNNNNNN.pt``) if it is among the
    ``keep`` best periodic evaluations so far (ranked by :func:`candidate_rank`; a re-evaluated
    step replaces its file), then drop whatever is beyond the ``keep`` best. Returns whether it
    was kept. The new file is complete before any other is removed."""
    folder = Path(folder)
    sel = config["selected"]
    this = (float(sel["score"]), sel.get("return"), int(sel["step"]))
    path = folder / f"step-{this[2]:07d}.pt"
    held = {p: v for p, v in _held_candidates(folder).items() if p != path}
    rank = lambda kv: candidate_rank(*kv[1])  # noqa: E731
    kept = sorted([*held.items(), (path, this)], key=rank, reverse=True).index(
        (path, this)) < keep
    if kept:
        save_checkpoint(path, agent, config, curve)
        held[path] = this
    elif path.exists():  # a re-evaluated step that no longer qualifies
        path.unlink()
    for stale, _ in sorted(held.items(), key=rank, reverse=True)[keep:]:
        stale.unlink()
    return kept


def evaluate_clean(agent: Victim, task_id: str, seeds, episode_frames: int | None = None,
                   workers: int | None = None, seed: int = 0, progress: bool = False,
                   returns: bool = False):
    """Normalised scores of clean episodes (policy mean), one per seed: the evaluator's
    eps = 0 cell, so training curves and attack results come from one code path. With
    ``returns``: ``(scores, returns)``, the episodes' raw returns too (on MetaWorld the score
    is success, so the return is what shows progress before the first success)."""
    from .evaluator import evaluate

    was_training = agent.training
    agent.eval()
    try:
        res = evaluate(agent, task_id, seeds=seeds, objective="random", eps=0.0,
                       episode_frames=episode_frames, workers=workers, seed=seed, progress=progress)
    finally:
        agent.train(was_training)
    if returns:
        return res.scores(), np.array([e["ret"] for e in res.episodes])
    return res.scores()


# ----------------------------------------------------------------------------- trainer


def flat_curve(curve: list, window_frames: int, delta: float) -> dict | None:
    """The early-stopping rule of a long run: the periodic evaluation has not risen by ``delta``
    over its last ``window_frames`` frames, i.e. the best score of the evaluations within the
    window is below the best score before it plus ``delta``. Evaluations made before a run was
    continued from a victim (``before_init``, possibly on other seeds) are not compared. None
    when the rule does not fire (or the curve is shorter than the window), else a record of
    what it saw."""
    evals = [r for r in curve if r.get("kind", "eval") == "eval" and not r.get("before_init")]
    if not evals:
        return None
    last = int(evals[-1]["frames"])
    before = [r["score"] for r in evals if int(r["frames"]) <= last - window_frames]
    within = [r["score"] for r in evals if int(r["frames"]) > last - window_frames]
    if not before or not within:
        return None
    best_before, best_within = max(before), max(within)
    if best_within >= best_before + delta:
        return None
    return dict(by="flat", frames=last, window_frames=int(window_frames), delta=float(delta),
                best_before=float(best_before), best_within=float(best_within))


def process_cpu_seconds() -> float:
    """User + system CPU seconds of this process and of its children that have ended
    (``resource.getrusage``): with env workers in-process (``workers=0``) that is the run's
    whole process tree."""
    import resource

    total = 0.0
    for who in (resource.RUSAGE_SELF, resource.RUSAGE_CHILDREN):
        r = resource.getrusage(who)
        total += r.ru_utime + r.ru_stime
    return total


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


class PauseClock:
    """A run's training time: seconds since ``start()``, plus ``before`` (the run before it resumed), less
    the time the process was stopped (``kill -STOP`` … ``-CONT``, Ctrl-Z, a suspended machine).

    A daemon thread ticks every ``tick`` seconds; a stopped process ticks not at all, so a gap of
    more than ``gap`` seconds between two ticks counts as paused (all of it but one tick). A
    thread held up by a busy machine for longer than ``gap`` would count too; that is why
    ``gap`` is seconds, not milliseconds."""

    def __init__(self, before: float = 0.0, paused: float = 0.0, tick: float = 0.5,
                 gap: float = 5.0):
        import threading
        self.before, self.paused, self.tick, self.gap = float(before), float(paused), tick, gap
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True, name="arb4wm-pause-clock")

    def start(self) -> "PauseClock":
        self._t0 = time.time()
        self._paused_at_start = self.paused
        self._thread.start()
        return self

    def _run(self) -> None:
        last = time.time()
        while not self._stop.wait(self.tick):
            now = time.time()
            if now - last > self.gap:
                self.paused += now - last - self.tick
            last = now

    def elapsed(self) -> float:
        """Training seconds so far: wall time since ``start`` less this process's pauses."""
        return self.before + time.time() - self._t0 - (self.paused - self._paused_at_start)

    def stop(self) -> None:
        self._stop.set()
        self._thread.join()


def _savez(path: Path, arrays: dict) -> None:
    with open(path, "wb") as f:
        np.savez(f, **arrays)


def _log(path: Path, record: dict) -> None:
    with open(path, "a") as f:
        f.write(json.dumps(record) + "\n")


# within one step: the order they happen (an episode ends before the evaluation at its step)
_KIND_ORDER = {"loss": 0, "retune": 1, "episode": 2, "eval": 3}


def reconcile_log(path: Path, curve: list, updates: int, retuned: list,
                  steps: int | None = None) -> int:
    """Rewrite ``metrics.jsonl`` (atomically) to agree with the checkpoint a run resumes from:
    its evaluations are exactly the checkpoint's curve, loss reports those up to its update
    count, retunes those its config records, training episodes those that ended by its agent
    step ``steps`` (None: none), each once; a line torn by a kill is dropped.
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
        elif kind == "episode" and steps is not None and rec.get("step", steps + 1) <= steps:
            key = ("episode", rec["step"])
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


def early_learning(run_dir, window: int = 10, prefill: int | None = None) -> list[dict]:
    """The training episodes of a run (``metrics.jsonl``'s ``kind="episode"`` records), in
    rows: first the episodes that ended within the random prefill (``prefill`` agent steps;
    None: the run's checkpoint's), the run's own random baseline, then one row per
    ``window`` later episodes, each env's episode counted once. A row: ``phase`` ("prefill" or
    "learning"), ``first_step``/``last_step`` (the agent steps the episodes ended at),
    ``episodes``, ``mean_return``, ``mean_score`` (normalised score: MetaWorld's success
    indicator) and ``successes`` (episodes that scored 1: MetaWorld's successes). Before the
    periodic evaluation shows anything (MetaWorld's 0/1 success), this is how a run, or a
    candidate task, is seen to learn: returns rising above the prefill's."""
    run_dir = Path(run_dir)
    if window < 1:
        raise ValueError(f"window {window}: must be at least 1 episode")
    if prefill is None:
        ckpt = run_dir / "checkpoint.pt"
        if not ckpt.exists():
            raise ValueError(f"{run_dir} has no checkpoint.pt to read the prefill from: pass "
                             "prefill (agent steps)")
        cfg = load_checkpoint(ckpt, "cpu").config
        prefill = int(cfg.get("prefill", cfg["preset_values"]["prefill"]))  # older runs: preset
    log = run_dir / "metrics.jsonl"
    if not log.exists():
        raise ValueError(f"{run_dir} has no metrics.jsonl")
    eps = []  # (step, return, score)
    for line in log.read_text().splitlines():
        try:
            rec = json.loads(line)
        except json.JSONDecodeError:
            continue  # a line torn by a kill
        if isinstance(rec, dict) and rec.get("kind") == "episode":
            eps += [(int(rec["step"]), float(r), float(x))
                    for r, x in zip(rec["returns"], rec["scores"])]
    if not eps:
        raise ValueError(f"{log} holds no training episodes (kind='episode'; runs since 50edf03 "
                         "log them)")

    def row(phase, group):
        steps, rets, scores = zip(*group)
        return dict(phase=phase, first_step=min(steps), last_step=max(steps),
                    episodes=len(group), mean_return=float(np.mean(rets)),
                    mean_score=float(np.mean(scores)),
                    successes=int(sum(x >= 1.0 for x in scores)))

    random_eps = [e for e in eps if e[0] <= prefill]
    later = [e for e in eps if e[0] > prefill]
    rows = [row("prefill", random_eps)] if random_eps else []
    rows += [row("learning", later[i:i + window]) for i in range(0, len(later), window)]
    return rows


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
LOCKS = ("fail", "wait")  # what a run does when another live process holds its folder


def make_optimizer(agent: Victim, p: Preset) -> LaProp:
    """The optimizer of a run (agents.md §5) over ``agent``'s trainable parameters."""
    return LaProp(agent.trainable_parameters(), lr=p.lr, betas=p.betas, eps=p.eps, agc=p.agc,
                  agc_pmin=p.agc_pmin, warmup=p.warmup)


def gradient_step(agent: Victim, opt: torch.optim.Optimizer, replay: ReplayBuffer, p: Preset,
                  rng: np.random.Generator, device) -> dict[str, float]:
    """One gradient update on a batch of ``p.batch`` sequences of ``p.seq_len`` steps drawn
    from ``replay`` with ``rng``; the loss metrics. (The trainer's update, without its
    bookkeeping; ``tools/wm_screen.py`` makes its offline updates with it.)"""
    batch = replay.sample(p.batch, p.seq_len, rng)
    batch = {k: torch.as_tensor(v, device=device) for k, v in batch.items()}
    loss, metrics = agent.loss(batch)
    opt.zero_grad(set_to_none=True)
    loss.backward()
    opt.step()
    agent.after_update()
    return metrics


class Trainer:
    """One victim's training run in its run folder, in steps: :meth:`resume` (or start fresh),
    then :meth:`collect` episodes, each interleaving the :meth:`update` s the train ratio owes
    and the periodic :meth:`evaluate`, and :meth:`save` every ``checkpoint_every`` seconds and
    at the end. :meth:`run` does it all under an exclusive hold on the folder
    (:class:`arb4wm.io.hold`). Arguments: see :func:`train`."""

    def __init__(self, agent_name: str, task_id: str, preset: str = "tiny",
                 steps: int = 10_000, out: str | Path = "runs/run", resume: bool = False,
                 seed: int = 0, device: str = "auto", train_ratio: float | None = None,
                 eval_every: int | None = None, eval_episodes: int | None = None,
                 eval_frames: int | None = None, episode_frames: int | None = None,
                 checkpoint_every: float = 600.0, replay_capacity: int = 200_000,
                 prefill: int | None = None, overrides: dict | None = None,
                 progress: bool = True, threads: int | None = None,
                 retune: dict | None = None, compile: bool = False, keep_candidates: int = 5,
                 render: str = "zoo", workers: int | None = None, lock: str = "fail",
                 init: str | Path | None = None,
                 stop_flat: tuple[int, float] | None = None):
        task_spec(task_id)
        _check_train_args(steps, seed, threads, train_ratio, eval_every, eval_episodes,
                          eval_frames, episode_frames, prefill, checkpoint_every, out)
        self.render = check_render(zoo_render_look(task_id) if render == "zoo" else render)
        if isinstance(keep_candidates, bool) or int(keep_candidates) != keep_candidates \
                or keep_candidates < 0:
            raise ValueError(f"keep_candidates={keep_candidates!r}: expected an integer >= 0")
        if lock not in LOCKS:
            raise ValueError(f"lock={lock!r}: valid: {', '.join(LOCKS)}")
        if workers is not None:
            from .schema import positive_int

            positive_int(workers, "train: workers (env worker processes)", 0)
        if agent_name not in VARIANTS:  # bad names fail before the folder is touched
            raise ValueError(f"unknown agent {agent_name!r}; valid agents: "
                             f"{', '.join(VARIANTS)}")
        p = get_preset(preset)
        if overrides:
            Preset.from_dict({**p.to_dict(), **overrides})
        self.agent_name, self.task_id, self.preset, self.steps = agent_name, task_id, preset, steps
        self.out, self.resume_asked, self.seed = Path(out), resume, seed
        self.device, self.threads, self.compile, self.workers = device, threads, compile, workers
        self.train_ratio, self.eval_every, self.eval_episodes = train_ratio, eval_every, eval_episodes
        self.eval_frames, self.episode_frames = eval_frames, episode_frames
        self.checkpoint_every, self.replay_capacity = checkpoint_every, replay_capacity
        self.prefill_asked = prefill  # None: the preset's, or a resumed run's own
        self.overrides, self.retune, self.progress = overrides, retune, progress
        self.keep_candidates, self.lock = keep_candidates, lock
        self.init = None if init is None else Path(init)
        if stop_flat is not None:
            w, dl = stop_flat
            if not (int(w) == w and w > 0 and dl > 0):
                raise ValueError(f"stop_flat={stop_flat!r}: expected (window frames > 0, "
                                 f"delta > 0), e.g. (50000, 0.05)")
        self.stop_flat, self.stopped = stop_flat, None
        if self.init is not None and not self.init.is_file():
            raise FileNotFoundError(f"init={str(init)!r}: no such checkpoint file (a victim's "
                                    f".pt, e.g. one in the zoo)")
        self.ckpt_path, self.replay_path = self.out / "checkpoint.pt", self.out / "replay.npz"
        self.log_path = self.out / "metrics.jsonl"
        self.best_path = self.out / "best.pt"  # compact checkpoint of the best evaluation so far
        self.resumed_from: int | None = None  # the agent steps a resumed run started from

    # ------------------------------------------------------------------ preset and resume

    def _preset(self):
        """The preset in force: the named one with ``overrides``, or a resumed run's own values
        (with ``retune`` laid over them). Sets ``self.saved_p`` and normalises ``self.retune``
        to ``{field: (old, new)}``."""
        retune, overrides = self.retune, self.overrides
        p = get_preset(self.preset)
        if overrides:
            p = Preset.from_dict({**p.to_dict(), **overrides})
        self.saved_p = None
        if self.resume_asked and self.ckpt_path.exists():
            # a resumed run keeps the preset values it was started with (the preset may have
            # been retuned since); overrides given now must agree with them
            saved = load_checkpoint(self.ckpt_path, device="cpu").config
            check_compatible(self.ckpt_path, saved,
                             dict(agent=self.agent_name, preset=self.preset, task=self.task_id,
                                  action_dim=saved.get("action_dim"), render=self.render))
            saved_p = self.saved_p = Preset.from_dict(saved["preset_values"])
            clash = {k: (getattr(saved_p, k), v) for k, v in (overrides or {}).items()
                     if getattr(saved_p, k)
                     != getattr(Preset.from_dict({**saved_p.to_dict(), k: v}), k)}
            if clash:
                raise CheckpointError(f"{self.ckpt_path} was started with "
                                      + ", ".join(f"{k}={a!r}" for k, (a, b) in clash.items())
                                      + "; --resume cannot change preset values")
            p = saved_p
            if retune:
                bad = sorted(set(retune) - set(RETUNABLE))
                if bad:
                    raise ValueError(f"--retune {bad}: only {', '.join(RETUNABLE)} can change "
                                     f"mid-run")
                for k, v in retune.items():
                    if isinstance(v, bool):
                        raise ValueError(f"--retune {k}={v!r}: expected a number")
                p = Preset.from_dict({**saved_p.to_dict(), **retune})
                if p.lr <= 0 or p.entropy < 0:
                    raise ValueError(f"--retune: lr must be > 0 and entropy >= 0 (got "
                                     f"lr={p.lr}, entropy={p.entropy})")
                # a no-op is not recorded (lr: checked in resume() against the lr in force)
                self.retune = {k: (getattr(saved_p, k), getattr(p, k)) for k in retune
                               if k == "lr" or getattr(saved_p, k) != getattr(p, k)}
        elif self.init is not None:
            # a run continued from a victim's weights keeps the preset values they were trained
            # with; overrides given now must agree with them
            saved = load_checkpoint(self.init, device="cpu").config
            check_compatible(self.init, saved,
                             dict(agent=self.agent_name, preset=self.preset, task=self.task_id,
                                  action_dim=saved.get("action_dim"), render=self.render))
            saved_p = Preset.from_dict(saved["preset_values"])
            clash = {k: (getattr(saved_p, k), v) for k, v in (overrides or {}).items()
                     if getattr(saved_p, k)
                     != getattr(Preset.from_dict({**saved_p.to_dict(), k: v}), k)}
            if clash:
                raise CheckpointError(f"{self.init} was trained with "
                                      + ", ".join(f"{k}={a!r}" for k, (a, b) in clash.items())
                                      + "; a run continued from it (init) keeps its preset")
            if retune:
                raise ValueError("--retune changes a resumed run; a run continued from a "
                                 "victim (init) starts with the victim's preset values")
            p = saved_p
        if retune and not (self.resume_asked and self.ckpt_path.exists()):
            raise ValueError(f"--retune changes a resumed run, and {self.ckpt_path} does not "
                             "exist" if self.resume_asked else
                             "--retune changes a resumed run; pass --resume (new runs take "
                             "--set)")
        return p

    def _build(self) -> None:
        """The agent, optimizer, replay, generators and config of a run at step 0."""
        p = self.p = self._preset()
        self.ratio = p.train_ratio if self.train_ratio is None else float(self.train_ratio)
        self.eval_every = p.eval_every if self.eval_every is None else self.eval_every
        self.eval_episodes = p.eval_episodes if self.eval_episodes is None else self.eval_episodes
        self.prefill = p.prefill if self.prefill_asked is None else self.prefill_asked
        self.dev = dev = resolve_device(self.device)
        if dev.type == "cpu":
            torch.set_num_threads(self.threads or max(1, os.cpu_count() or 1))
        self.agent = make_agent(self.agent_name, p, self.task_id, device=dev, seed=self.seed)
        self.agent.render = self.render
        if self.compile:
            self.agent.compile()
        self.config = dict(agent=self.agent_name, preset=self.preset, preset_values=p.to_dict(),
                           task=self.task_id, action_dim=self.agent.action_dim, seed=self.seed,
                           steps=0, frames=0, train_ratio=self.ratio,
                           episode_frames=self.episode_frames, code_version=code_version(),
                           retuned=[], render=self.render, prefill=self.prefill)
        self.opt = make_optimizer(self.agent, p)
        self.replay = ReplayBuffer(p.envs, self.replay_capacity, self.agent.action_dim)
        self.rng = np.random.default_rng(self.seed)
        torch.manual_seed(self.seed)
        self.tr = dict(env_steps=0, updates=0, episodes=0, wall=0.0, paused=0.0, next_eval=0)
        self.curve: list = []
        self.eval_seeds = list(range(EVAL_SEED_BASE, EVAL_SEED_BASE + self.eval_episodes))

    def record_change(self, field_name, old, new, **how) -> None:
        """A --retune or the schedule's lr drop, in the config and the log."""
        change = dict(step=self.tr["env_steps"], updates=self.tr["updates"], field=field_name,
                      old=old, new=new, **how)
        self.config["retuned"].append(change)
        _log(self.log_path, dict(kind="retune", **change))

    def resume(self) -> None:
        """Build the run, then continue ``checkpoint.pt`` (with ``resume``) or start fresh:
        weights, optimizer, trainer state, generators, replay and the log made to agree."""
        self._build()
        out, tr, retune = self.out, self.tr, self.retune
        ckpt_path, log_path = self.ckpt_path, self.log_path
        if self.resume_asked and ckpt_path.exists():
            ck = load_checkpoint(ckpt_path, device=self.dev)
            check_compatible(ckpt_path, ck.config, self.config)
            self.agent.load_state_dict(ck.agent.state_dict())
            self.opt.load_state_dict(ck.optimizer)
            self.config["retuned"] = list(ck.config.get("retuned", []))
            if self.prefill_asked is None and "prefill" in ck.config:  # the run's own prefill
                self.prefill = self.config["prefill"] = int(ck.config["prefill"])
            if retune and "lr" in retune:
                # the lr in force is the optimizer's (a scheduled decay may have changed it)
                in_force = self.opt.param_groups[0]["lr"]
                if in_force == self.p.lr:
                    del retune["lr"]
                    self.p = replace(self.p, lr=self.saved_p.lr)
                    self.config["preset_values"] = self.p.to_dict()
                else:
                    retune["lr"] = (in_force, self.p.lr)
                    for group in self.opt.param_groups:  # the loaded state has the old lr
                        group["lr"] = self.p.lr
            tr, self.curve = dict(ck.trainer), list(ck.curve)
            self.tr = tr
            self.rng.bit_generator.state = json.loads(tr.pop("np_rng"))
            for k, (old, new) in (retune or {}).items():
                self.record_change(k, old, new)
            torch.set_rng_state(torch.as_tensor(tr.pop("torch_rng"), dtype=torch.uint8))
            if self.replay_path.exists():
                try:
                    with np.load(self.replay_path) as d:
                        self.replay.load_state_dict(d)
                except Exception as e:
                    raise CheckpointError(f"{self.replay_path}: cannot read the replay buffer "
                                          f"({e}); restore it or delete it to resume with an "
                                          f"empty one") from e
            for k in ("best_score", "best_return", "best_step"):
                tr.pop(k, None)
            if self.best_path.exists():  # best.pt on disk is the truth (it may be newer)
                best = load_checkpoint(self.best_path, device="cpu")
                sel = best.config.get("selected") or {}
                if "score" in sel:
                    tr.update(best_score=sel["score"], best_return=selected_return(sel, best.curve),
                              best_step=sel["step"])
            if tr["env_steps"] >= self.steps:
                raise ValueError(f"train: {ckpt_path} already has {tr['env_steps']} agent steps "
                                 f"and --steps {self.steps} is the run's total; ask for more to "
                                 f"continue")
            candidate_scores(out / CANDIDATES)  # a damaged candidate is named now, not mid-run
            reconcile_log(log_path, self.curve, tr["updates"], self.config["retuned"],
                          steps=tr["env_steps"])
            self.resumed_from = int(tr["env_steps"])
        elif ckpt_path.exists() and not self.resume_asked:
            raise CheckpointError(f"{ckpt_path} exists; pass --resume to continue it or pick "
                                  f"another --out")
        else:  # a fresh run: candidates left by an earlier one that never saved are not its own
            for stale in sorted((out / CANDIDATES).glob("step-*.pt")):
                stale.unlink()
            if self.resume_asked and out.exists():
                print(f"arb4wm train --resume: {out} has no checkpoint.pt (the run was stopped "
                      f"before its first save, every {self.checkpoint_every:.0f} s); starting "
                      f"from step 0" + (" and clearing its metrics.jsonl"
                                        if log_path.exists() else ""),
                      file=sys.stderr, flush=True)
            if log_path.exists():  # records of a run that never saved agree with no checkpoint
                atomic_write(log_path, lambda tmp: Path(tmp).write_text(""))
            if self.init is not None:
                self._continue_from(self.init)
        out.mkdir(parents=True, exist_ok=True)
        if retune:  # make the change durable now, not at the next periodic save
            self.save()

    def _continue_from(self, path: Path) -> None:
        """Start this run from a victim's weights (a compact checkpoint, e.g. the zoo's) rather
        than from scratch: its weights, step count and curve carry over; the optimizer state and
        the replay buffer do not exist in a compact checkpoint, so the run starts with a fresh
        optimizer and a fresh random prefill of ``prefill`` agent steps, and its training
        episodes are numbered from :data:`INIT_EPISODE_OFFSET`. Recorded in the config's
        ``init`` (file, digest, steps and frames it started from, prefill)."""
        from .io import file_digest

        self.out.mkdir(parents=True, exist_ok=True)
        ck = load_checkpoint(path, device=self.dev)
        self.agent.load_state_dict(ck.agent.state_dict())
        steps = int(ck.config.get("steps", 0))
        if steps >= self.steps:
            raise ValueError(f"train: {path} already has {steps} agent steps and --steps "
                             f"{self.steps} is the run's total (its steps count on from the "
                             f"victim's); ask for more")
        self.curve = [dict(r, before_init=True) for r in ck.curve]
        wall_before = float(ck.curve[-1].get("wall", 0.0)) if ck.curve else 0.0
        # the training time counts on from the victim's (its last evaluation's wall)
        # the updates the victim had: the train ratio owes updates from here on, not a
        # catch-up of every update since step 0 on a fresh replay
        seq = self.p.batch * self.p.seq_len
        updates = int(ck.curve[-1]["updates"]) if ck.curve and "updates" in ck.curve[-1] \
            else math.floor(steps * self.ratio / seq)
        self.tr.update(env_steps=steps, updates=updates, episodes=INIT_EPISODE_OFFSET,
                       next_eval=steps, wall=wall_before)
        if self.p.lr_decay_at and updates >= self.p.lr_decay_at:  # the schedule's drop is past
            self.record_change("lr", self.p.lr, self.p.lr_decay_to, by="lr_decay_at")
            for group in self.opt.param_groups:
                group["lr"] = self.p.lr_decay_to
        self.config["init"] = dict(file=str(path), sha256=file_digest(path, 64), steps=steps,
                                   frames=2 * steps, updates=updates,
                                   wall_s=round(wall_before, 1),
                                   prefill=self.prefill, optimizer="fresh", replay="fresh")
        self.resumed_from = steps

    # ------------------------------------------------------------------ the steps

    def save(self) -> None:
        """Replay, then the checkpoint (weights, optimizer, trainer state with the generators),
        each written atomically."""
        tr = self.tr
        self.config.update(steps=tr["env_steps"], frames=2 * tr["env_steps"])
        state = dict(tr, np_rng=json.dumps(self.rng.bit_generator.state),
                     torch_rng=torch.get_rng_state().tolist())
        atomic_write(self.replay_path, lambda tmp: _savez(tmp, self.replay.state_dict()))
        save_checkpoint(self.ckpt_path, self.agent, self.config, self.curve, self.opt, state)

    def evaluate(self) -> float:
        """The periodic evaluation on :data:`EVAL_SEED_BASE`... seeds: logged, added to the
        curve, and its weights kept as ``best.pt`` and a candidate where they qualify."""
        tr = self.tr
        scores, returns = evaluate_clean(self.agent, self.task_id, self.eval_seeds,
                                         episode_frames=self.eval_frames, workers=self.workers,
                                         seed=self.seed, returns=True)
        rec = dict(kind="eval", step=tr["env_steps"], frames=2 * tr["env_steps"],
                   updates=tr["updates"], wall=round(tr["wall"], 1), cpu_s=round(float(tr.get("cpu_s", 0.0)), 1),
                   paused=round(tr.get("paused", 0.0), 1),
                   score=float(np.mean(scores)), scores=[float(s) for s in scores],
                   returns=[round(float(r), 3) for r in returns])
        self.curve.append(rec)
        _log(self.log_path, rec)

        ret = mean_return(returns)

        def selected_cfg(by):
            return dict(self.config, steps=tr["env_steps"], frames=2 * tr["env_steps"],
                        selected=dict(by=by, step=rec["step"], score=rec["score"],
                                      **{"return": ret},
                                      eval_frames=self.eval_frames, eval_seeds=self.eval_seeds))

        best = (tr.get("best_score", -np.inf), tr.get("best_return"), tr.get("best_step", -1))
        if candidate_rank(rec["score"], ret, rec["step"]) > candidate_rank(*best):
            # keep the best evaluation's weights
            tr.update(best_score=rec["score"], best_return=ret, best_step=rec["step"])
            save_checkpoint(self.best_path, self.agent,
                            selected_cfg("best periodic evaluation"), list(self.curve))
        if self.keep_candidates:
            keep_candidate(self.out / CANDIDATES, self.agent, selected_cfg("periodic evaluation"),
                           list(self.curve), self.keep_candidates)
        return rec["score"]

    def update(self) -> None:
        """One gradient update on a replayed batch, and the schedule's lr drop when due."""
        p, tr, opt = self.p, self.tr, self.opt
        metrics = gradient_step(self.agent, opt, self.replay, p, self.rng, self.dev)
        tr["updates"] += 1
        # the schedule's drop, unless the lr was already retuned by hand
        if (p.lr_decay_at and tr["updates"] == p.lr_decay_at
                and not any(r["field"] == "lr" and "by" not in r
                            for r in self.config["retuned"])):
            self.record_change("lr", opt.param_groups[0]["lr"], p.lr_decay_to, by="lr_decay_at")
            for group in opt.param_groups:
                group["lr"] = p.lr_decay_to
            self.save()  # durable now, as a --retune is
            self.last_save = time.time()
        if tr["updates"] % 100 == 0:
            _log(self.log_path, dict(kind="loss", step=tr["env_steps"], updates=tr["updates"],
                                     **metrics))
            self.bar.set_postfix(score=f"{self.latest:.3f}", updates=tr["updates"])

    def collect(self, stop: list) -> None:
        """One episode per collection env, in lockstep (all have the same length), with the
        evaluations and updates that fall due on the way; saves every ``checkpoint_every``
        seconds. ``stop``: a signal arrived (raise at the next step boundary)."""
        p, tr, dev, agent, pool = self.p, self.tr, self.dev, self.agent, self.pool
        obs = pool.reset(train_seeds(tr["episodes"], p.envs))
        tr["episodes"] += p.envs
        state = agent.initial_state(p.envs)
        reward = np.zeros(p.envs, np.float32)
        first = np.ones(p.envs, bool)
        seq = p.batch * p.seq_len
        while True:
            if tr["env_steps"] >= tr["next_eval"]:
                self.latest = self.evaluate()
                tr["next_eval"] += self.eval_every
                self.bar.set_postfix(score=f"{self.latest:.3f}", updates=tr["updates"])
                if self.stop_flat and (flat := flat_curve(self.curve, *self.stop_flat)):
                    self.stopped = flat  # recorded by run(); the episode is cut here
                    break
            with torch.no_grad():
                image = torch.as_tensor(obs, device=dev).float() / 255.0
                step_out, state = agent.observe(image, state, torch.as_tensor(first, device=dev),
                                                explore=True)
                action = step_out.action.cpu().numpy()
            if len(self.replay) < self.prefill:
                action = self.rng.uniform(-1, 1, action.shape).astype(np.float32)
                state = state.with_action(torch.as_tensor(action, device=dev))
            self.replay.add(obs, action, reward, first, np.zeros(p.envs, bool))
            if not pool.alive.any():
                self.log_episode()
                break
            obs, reward, done, _ = pool.step(action)
            reward = reward.astype(np.float32)
            first = np.zeros(p.envs, bool)
            tr["env_steps"] += p.envs
            self.bar.update(p.envs)
            if len(self.replay) >= max(self.prefill, p.seq_len * p.envs):  # updates owed
                due = math.floor((tr["env_steps"] * self.ratio) / seq)
                while tr["updates"] < due:
                    self.update()
            self.clock_in()
            if stop:
                raise KeyboardInterrupt
            if time.time() - self.last_save > self.checkpoint_every:
                self.save()
                self.last_save = time.time()
            if tr["env_steps"] >= self.steps:
                if not pool.alive.any():  # the run's last episode ended with its last step
                    self.log_episode()
                break

    def clock_in(self) -> None:
        """The run's training time so far, its pauses and its CPU seconds (``cpu_s``, summed
        over resumes; a run continued from a victim counts its own only) into the trainer
        state."""
        self.tr["wall"], self.tr["paused"] = self.clock.elapsed(), self.clock.paused
        self.tr["cpu_s"] = self.cpu_before + process_cpu_seconds() - self.cpu_at_start

    def log_episode(self) -> None:
        """The finished collection episodes: each env's return and normalised score."""
        pool = self.pool
        _log(self.log_path, dict(kind="episode", step=self.tr["env_steps"],
                                 returns=[round(float(r), 4) for r in pool.returns],
                                 scores=[round(float(x), 4) for x in pool.scores()]))

    def run(self, on_start=None) -> Checkpoint:
        """Resume (or start), collect until ``steps``, evaluate and save; a Ctrl-C or SIGTERM
        stops at a step boundary and saves the progress made. Returns the final checkpoint.
        ``on_start(trainer)`` is called once the run holds its folder and has resumed
        (``resumed_from``: the step it continues from, None for a fresh run)."""
        from tqdm.auto import tqdm

        from .io import hold

        with hold(self.out, wait=self.lock == "wait", what="a training run"):
            self.resume()
            if on_start is not None:
                on_start(self)
            tr = self.tr
            self.last_save = time.time()
            self.bar = tqdm(total=self.steps, initial=tr["env_steps"],
                            desc=f"{self.agent_name} {self.task_id}", unit="step",
                            disable=not self.progress)
            self.latest = self.curve[-1]["score"] if self.curve else float("nan")
            self.pool = EnvPool(self.task_id, train_seeds(tr["episodes"], self.p.envs),
                                episode_frames=self.episode_frames, render=self.render,
                                workers=self.workers)
            # wall: training time, less the time the process was stopped (paused)
            self.clock = PauseClock(tr["wall"], tr.get("paused", 0.0)).start()
            self.cpu_before, self.cpu_at_start = float(tr.get("cpu_s", 0.0)), process_cpu_seconds()
            stop, restore_signals = _stop_flag()
            try:
                self.agent.train()
                while tr["env_steps"] < self.steps and self.stopped is None:
                    self.collect(stop)
                if self.stopped is not None:
                    self.config["stopped"] = self.stopped
                    _log(self.log_path, dict(kind="stopped", step=tr["env_steps"], **self.stopped))
                    print(f"arb4wm train: stopped early at {self.stopped['frames']} frames: the "
                          f"periodic evaluation rose less than {self.stopped['delta']} over the "
                          f"last {self.stopped['window_frames']} frames (best "
                          f"{self.stopped['best_within']:.3f} against "
                          f"{self.stopped['best_before']:.3f} before)", file=sys.stderr,
                          flush=True)
                else:
                    self.latest = self.evaluate()
                self.clock_in()
                self.save()
            except KeyboardInterrupt:  # Ctrl-C or SIGTERM, at a step boundary: keep progress
                self.clock_in()
                self.save()
                raise
            finally:
                self.clock.stop()
                restore_signals()
                self.pool.close()
                self.bar.close()
            return load_checkpoint(self.ckpt_path, device=self.dev)


def train(agent_name: str, task_id: str, preset: str = "tiny", steps: int = 10_000,
          out: str | Path = "runs/run", resume: bool = False, seed: int = 0,
          device: str = "auto", train_ratio: float | None = None, eval_every: int | None = None,
          eval_episodes: int | None = None, eval_frames: int | None = None,
          episode_frames: int | None = None, checkpoint_every: float = 600.0,
          replay_capacity: int = 200_000, prefill: int | None = None,
          overrides: dict | None = None, progress: bool = True,
          threads: int | None = None, retune: dict | None = None,
          compile: bool = False, keep_candidates: int = 5, render: str = "zoo",
          workers: int | None = None, lock: str = "fail",
          init: str | Path | None = None,
          stop_flat: tuple[int, float] | None = None) -> Checkpoint:
    """Train one victim for ``steps`` agent steps (2 frames each); returns the final checkpoint
    (:class:`Trainer` does the work).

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
    ``workers``: env worker processes of the collection pool and of the periodic evaluation
    (default: one per core, at most one per env; 0: in this process, as a one-core job wants).
    ``lock``: the run holds its folder exclusively (:class:`arb4wm.io.hold`); when another live
    process holds it, ``fail`` raises :class:`arb4wm.io.LockHeld` and ``wait`` waits for it.
    ``init``: a fresh run starts from this victim's weights (a compact checkpoint: the zoo's or
    an exported one) with a fresh optimizer and prefill, its steps counting on from the victim's
    (:meth:`Trainer._continue_from`); with ``resume`` and a checkpoint in ``out``, the run
    resumes and ``init`` is not read again.
    ``stop_flat``: ``(window_frames, delta)``: stop early when the periodic evaluation has not
    risen by ``delta`` over the last ``window_frames`` frames (:func:`flat_curve`; recorded in
    the config's ``stopped``), e.g. ``(50_000, 0.05)``.
    """
    return Trainer(agent_name, task_id, preset=preset, steps=steps, out=out, resume=resume,
                   seed=seed, device=device, train_ratio=train_ratio, eval_every=eval_every,
                   eval_episodes=eval_episodes, eval_frames=eval_frames,
                   episode_frames=episode_frames, checkpoint_every=checkpoint_every,
                   replay_capacity=replay_capacity, prefill=prefill, overrides=overrides,
                   progress=progress, threads=threads, retune=retune, compile=compile,
                   keep_candidates=keep_candidates, render=render, workers=workers,
                   lock=lock, init=init, stop_flat=stop_flat).run()


def export_victim(checkpoint_path, out_path) -> dict:
    """A compact victim (weights, config, curve; no optimizer, trainer or replay)."""
    ck = load_checkpoint(checkpoint_path, device="cpu")
    save_checkpoint(out_path, ck.agent, ck.config, ck.curve)
    return ck.config
