"""The victim zoo: trained ``tiny`` victims shipped inside the package.

``manifest.json`` lists every shipped victim with its agent, task, preset, training steps, wall
time, seed, sha256, training curve, and its clean normalised score over seeds 20-39 (full-length
episodes) next to two baselines on the same seeds: a uniformly random policy and the do-nothing
policy (zero action). ``load(agent, task)`` is the one call that gives a victim;
``arb4wm zoo`` lists them; ``arb4wm zoo add RUN_DIR`` exports a finished run into the zoo.

Weights are stored as float16 (the shipped victim *is* the rounded network: its manifest scores
are measured on the file as shipped, upcast to float32 on load).
"""
from __future__ import annotations

import json
import os
import time
from pathlib import Path

import numpy as np

ZOO_DIR = Path(__file__).resolve().parent
MANIFEST = ZOO_DIR / "manifest.json"
EVAL_SEEDS = tuple(range(20, 40))
COMPETENCE_MARGIN = 0.15  # a shipped DMC victim beats the better baseline by at least this much
METAWORLD_MARGIN = 0.30  # a MetaWorld victim's success rate: the better baseline's + this much


def competence_margin(task_id: str) -> float:
    """How far a competent victim's clean score must lie above the better of the random and
    do-nothing baselines: 0.15 of the normalised score on DMC, 0.30 of the success rate on
    MetaWorld (whose episodes score 0 or 1)."""
    from ..envs import task_spec

    return METAWORLD_MARGIN if task_spec(task_id).suite == "metaworld" else COMPETENCE_MARGIN

# The render look of every zoo victim of a task lives beside the looks themselves
# (arb4wm.envs.ZOO_RENDER): training, which the zoo's export builds on, reads it too.
from ..envs import ZOO_RENDER as RENDER  # noqa: E402,F401
from ..envs import zoo_render_look as render_look  # noqa: E402,F401


class ZooError(ValueError):
    """A victim the zoo does not hold, or a shipped file that fails its checksum."""


class NotCompetent(ZooError):
    """An export asked to be competent (``add(competent_only=True)``) that is not: nothing was
    installed. ``record`` is the manifest entry it would have had (its scores, selection)."""

    def __init__(self, message: str, record: dict | None = None):
        super().__init__(message)
        self.record = record

    def __reduce__(self):  # from a worker process: message and record both
        return type(self), (str(self), self.record)


def _read_manifest(path: Path | None = None) -> dict:
    path = Path(path) if path is not None else ZOO_DIR / "manifest.json"
    if not path.exists():
        return {"victims": [], "baselines": {}}
    # a plain ValueError, not a ZooError: a damaged manifest is never "the zoo lacks a victim"
    try:
        manifest = json.loads(path.read_text())
    except json.JSONDecodeError as err:
        raise ValueError(f"zoo manifest {path}: not valid JSON (line {err.lineno}, column "
                         f"{err.colno}: {err.msg}); expected the JSON object `arb4wm zoo "
                         f"train` and `zoo add` write") from None
    except UnicodeDecodeError as err:
        raise ValueError(f"zoo manifest {path}: is not UTF-8 text ({err.reason} at byte "
                         f"{err.start}); expected the JSON object `arb4wm zoo train` and "
                         f"`zoo add` write") from None
    if not isinstance(manifest, dict) or not isinstance(manifest.get("victims", []), list):
        raise ValueError(f"zoo manifest {path}: expected a JSON object whose 'victims' is a "
                         f"list, got {type(manifest).__name__}"
                         + ("" if not isinstance(manifest, dict) else
                            f" with 'victims' a {type(manifest['victims']).__name__}"))
    manifest.setdefault("victims", [])
    return manifest


def is_zoo_dir(folder) -> bool:
    """Whether ``folder`` is a zoo: a directory holding a ``manifest.json`` (the shipped zoo, or
    a user zoo written by ``arb4wm zoo train``/``zoo add --zoo DIR``). A grid's ``checkpoints``
    may name one."""
    try:
        return (Path(folder) / "manifest.json").is_file()
    except (TypeError, OSError):
        return False


def entries(zoo_dir=None) -> list[dict]:
    """The manifest's victims (dicts), in the order they were added (``zoo_dir``: a user zoo;
    default the shipped one)."""
    return list(_read_manifest(_manifest(zoo_dir))["victims"])


def _manifest(zoo_dir) -> Path:
    return (Path(zoo_dir) if zoo_dir is not None else ZOO_DIR) / "manifest.json"


def history(zoo_dir=None) -> list[dict]:
    """The victims an upgrade replaced (no longer shipped): agent, task, digest, steps, frames,
    training time, clean score and gate record, with the digest that replaced them and when."""
    return list(_read_manifest(_manifest(zoo_dir)).get("history", []))


def baselines(zoo_dir=None) -> dict:
    """``{task: {"seeds": [...], "random": [...], "zero": [...]}}`` normalised scores."""
    return dict(_read_manifest(_manifest(zoo_dir)).get("baselines", {}))


def entry(agent_name: str, task_id: str, zoo_dir=None) -> dict:
    for e in entries(zoo_dir):
        if e["agent"] == agent_name and e["task"] == task_id:
            return e
    held = ", ".join(f"{e['agent']} on {e['task']}" for e in entries(zoo_dir)) or "none"
    raise ZooError(f"the zoo {_manifest(zoo_dir).parent} holds no {agent_name!r} victim for "
                   f"{task_id!r}; it holds: {held}")


def path(agent_name: str, task_id: str, zoo_dir=None) -> Path:
    """The checkpoint file of a zoo victim (checked against its sha256)."""
    e = entry(agent_name, task_id, zoo_dir)
    folder = _manifest(zoo_dir).parent
    p = folder / e["file"]
    if not p.exists():
        raise ZooError(f"zoo file {p} listed in {folder / 'manifest.json'} is missing")
    digest = sha256(p)
    if digest != e["sha256"]:
        raise ZooError(f"zoo file {p} has sha256 {digest}, the manifest says {e['sha256']}: "
                       "the file is damaged or was replaced")
    return p


def load(agent_name: str, task_id: str, device: str = "auto", zoo_dir=None):
    """A zoo victim, ready for ``arb4wm.evaluate``: ``arb4wm.zoo.load("r2dreamer",
    "dmc/cartpole-balance")``."""
    from ..io import load_victim

    return load_victim(path(agent_name, task_id, zoo_dir), device=device)


def sha256(p: Path) -> str:
    """The full sha256 of a file (the manifest's ``sha256``)."""
    from ..io import file_digest

    return file_digest(p, length=64)


def baseline_scores(task_id: str, seeds=EVAL_SEEDS, policy: str = "random",
                    episode_frames: int | None = None, seed: int = 0,
                    progress: bool = False, render: str | None = None) -> np.ndarray:
    """Normalised scores of a baseline policy, one per seed: ``random`` (uniform in [-1, 1],
    drawn from ``seed``) or ``zero`` (the do-nothing action). ``render``: the look (default: the
    zoo's for the task; pixels do not change a blind policy's score, only the cost)."""
    from tqdm.auto import tqdm

    from ..envs import EnvPool

    if policy not in ("random", "zero"):
        raise ValueError(f"unknown baseline policy {policy!r}; valid: random, zero")
    rng = np.random.default_rng(seed)
    look = render_look(task_id) if render is None else render
    with EnvPool(task_id, seeds, episode_frames=episode_frames, render=look) as pool:
        pool.reset()
        n = len(pool.seeds)
        with tqdm(total=pool.max_steps, desc=f"{policy} baseline {task_id}", unit="step",
                  leave=False, disable=not progress) as bar:
            while pool.alive.any():
                if policy == "random":
                    a = rng.uniform(-1, 1, (n, pool.action_dim))
                else:
                    a = np.zeros((n, pool.action_dim))
                pool.step(a)
                bar.update(1)
        return pool.scores()


BASELINE_LOOK = "flat"  # a blind policy's score does not depend on the pixels (tested)


def measure_baselines(task_id: str, seeds, episode_frames=None, progress: bool = False) -> dict:
    """The manifest's baseline record of a task: both policies' scores on ``seeds``, rendered
    in the cheapest look (rendering reads the simulation, never changes it)."""
    return dict(seeds=[int(s) for s in seeds], episode_frames=episode_frames,
                **{policy: baseline_scores(task_id, seeds, policy, episode_frames,
                                           progress=progress, render=BASELINE_LOOK).tolist()
                   for policy in ("random", "zero")})


def record_baselines(task_id: str, zoo_dir=None, seeds=EVAL_SEEDS,
                     episode_frames: int | None = None, progress: bool = False) -> dict:
    """Measure a task's random and do-nothing baselines on ``seeds`` and record them in the
    zoo's manifest (before any victim of the task is trained: the competence bar is then
    known); returns the record with its ``bar`` (the better baseline + the task's margin)."""
    from ..envs import task_spec
    from ..io import hold

    task_id = task_spec(task_id).id
    judged = [e for e in entries(zoo_dir) if e["task"] == task_id]
    old = baselines(zoo_dir).get(task_id)
    if judged and old is not None and (old["seeds"] != [int(s) for s in seeds]
                                       or old.get("episode_frames") != episode_frames):
        raise ValueError(f"{task_id}: {len(judged)} victims of the zoo were judged against its "
                         f"baselines on seeds {old['seeds']}; measuring them on other seeds "
                         f"would change their competence bar (use those seeds, or another zoo)")
    record = measure_baselines(task_id, seeds, episode_frames, progress)
    folder = Path(zoo_dir) if zoo_dir is not None else ZOO_DIR
    with hold(folder, wait=True, what="a zoo's manifest"):
        path = _manifest(zoo_dir)
        manifest = _read_manifest(path)
        manifest.setdefault("baselines", {})[task_id] = record
        _write_manifest(manifest, path)
    best = max(float(np.mean(record["random"])), float(np.mean(record["zero"])))
    return dict(record, task=task_id, bar=best + competence_margin(task_id))


def _write_manifest(manifest: dict, path: Path) -> None:
    from ..io import atomic_write

    text = json.dumps(manifest, indent=1) + "\n"
    atomic_write(path, lambda tmp: Path(tmp).write_text(text))


# --- the competence gate on its own seed block (arb4wm.seeds.GATE) ----------------------------

GATE_CONFIDENCE = 0.95  # the gate's one-sided lower bound


def horizon_key(episode_frames: int | None) -> str:
    """How a record names its episode length: ``full`` or the frame count (``"100"``)."""
    return "full" if episode_frames is None else str(int(episode_frames))


def block_baselines(task_id: str, block: str = "gate", episode_frames: int | None = None,
                    zoo_dir=None) -> dict | None:
    """The blind baselines recorded for ``task_id`` on seed ``block`` at ``episode_frames``
    (``{"seeds", "episode_frames", "random", "zero"}``), or None."""
    rec = _read_manifest(_manifest(zoo_dir)).get("block_baselines", {})
    return rec.get(task_id, {}).get(block, {}).get(horizon_key(episode_frames))


def record_block_baselines(task_id: str, block: str = "gate", episode_frames: int | None = None,
                           zoo_dir=None, progress: bool = False) -> dict:
    """Measure the random and do-nothing baselines of ``task_id`` on the seeds of ``block``
    (the gate's 20: :data:`arb4wm.seeds.GATE_SEEDS`) at ``episode_frames`` and record them in the
    manifest's ``block_baselines``, before any table or gate uses them. A record that exists is
    returned as it is, never measured again: victims may have been judged against it."""
    from .. import seeds as blocks
    from ..envs import task_spec
    from ..io import hold

    task_id = task_spec(task_id).id
    old = block_baselines(task_id, block, episode_frames, zoo_dir)
    if old is not None:
        return old
    seeds = list(blocks.GATE_SEEDS) if block == "gate" else blocks.block(block).take()
    record = measure_baselines(task_id, seeds, episode_frames, progress)
    folder = Path(zoo_dir) if zoo_dir is not None else ZOO_DIR
    with hold(folder, wait=True, what="a zoo's manifest"):
        path = _manifest(zoo_dir)
        manifest = _read_manifest(path)
        (manifest.setdefault("block_baselines", {}).setdefault(task_id, {})
         .setdefault(block, {})[horizon_key(episode_frames)]) = record
        _write_manifest(manifest, path)
    return record


def judge(scores, task_id: str, baselines: dict, confidence: float = GATE_CONFIDENCE) -> dict:
    """A victim's clean ``scores`` on a seed block against that block's ``baselines`` (same
    seeds and horizon): the one-sided lower bound of its mean (t on DMC, Clopper-Pearson on
    MetaWorld success, :func:`arb4wm.metrics.gate_lower_bound`), the better blind baseline, the
    bar (that baseline + :func:`competence_margin`), ``passed`` (the bound clears the bar: the
    competence gate) and ``clears_baseline`` (the bound clears the better baseline: what a table
    that keeps a task asks of every victim)."""
    from ..envs import task_spec
    from ..metrics import gate_lower_bound

    scores = [float(x) for x in scores]
    lower, method = gate_lower_bound(scores, task_spec(task_id).suite == "metaworld", confidence)
    best = max(float(np.mean(baselines["random"])), float(np.mean(baselines["zero"])))
    bar = best + competence_margin(task_id)
    return dict(scores=scores, mean=float(np.mean(scores)), lower=lower, method=method,
                confidence=confidence, baseline=best, bar=bar, passed=bool(lower >= bar),
                clears_baseline=bool(lower > best))


def gate(agent_name: str, task_id: str, zoo_dir=None, episode_frames: int | None = None,
         progress: bool = False, workers: int | None = 0) -> dict:
    """Judge a shipped victim on the gate block (:data:`arb4wm.seeds.GATE_SEEDS`, 20 episodes
    played with the policy mean, on the file as shipped) at ``episode_frames`` (None: full
    length, the competence gate itself; e.g. 100: whether it clears the baselines at the quick
    profile's horizon), and record the result in its manifest entry under ``gate[horizon]``
    (:func:`judge`'s fields plus the block, seeds and date). No retraining: the gate is a
    measurement of what the zoo ships. Returns the record."""
    import datetime

    from .. import seeds as blocks
    from ..io import hold
    from ..train import evaluate_clean

    e = entry(agent_name, task_id, zoo_dir)
    base = record_block_baselines(task_id, "gate", episode_frames, zoo_dir, progress)
    victim = load(agent_name, task_id, device="cpu", zoo_dir=zoo_dir)
    seeds = list(blocks.GATE_SEEDS)
    scores = evaluate_clean(victim, task_id, seeds, episode_frames=episode_frames,
                            workers=workers, progress=progress)
    record = dict(judge(scores, task_id, base), block="gate", seeds=seeds,
                  episode_frames=episode_frames, sha256=e["sha256"],
                  at=datetime.date.today().isoformat())
    folder = Path(zoo_dir) if zoo_dir is not None else ZOO_DIR
    with hold(folder, wait=True, what="a zoo's manifest"):
        path = _manifest(zoo_dir)
        manifest = _read_manifest(path)
        for v in manifest["victims"]:
            if v["agent"] == agent_name and v["task"] == task_id:
                v.setdefault("gate", {})[horizon_key(episode_frames)] = record
        _write_manifest(manifest, path)
    return record


def gate_result(e: dict, episode_frames: int | None = None) -> dict | None:
    """A manifest entry's gate record at a horizon (None: not judged there yet, or judged on
    a file other than the one it ships now)."""
    rec = (e.get("gate") or {}).get(horizon_key(episode_frames))
    return rec if rec is not None and rec.get("sha256") == e.get("sha256") else None


def standing(e: dict, episode_frames: int | None = None) -> tuple[bool, str]:
    """Whether a zoo victim enters the grids of ``pairs: gated`` at a horizon, and why: it
    passes the competence gate on the gate block at ``episode_frames`` (:func:`gate`, on the
    file it ships; None: full length, the gate itself) and, at full length, its gate-block
    clean score meets its task's convergence floor (:func:`arb4wm.analysis.convergence_floor`,
    a full-length plateau; a task without a published curve has none)."""
    from ..reference import convergence_floor

    g = gate_result(e, episode_frames)
    at = "" if episode_frames is None else f" at {episode_frames} frames"
    if g is None:
        return False, f"not judged on the gate block{at} yet (arb4wm zoo gate)"
    if not g["passed"]:
        return False, (f"fails the gate{at}: lower bound {g['lower']:.3f} below the bar "
                       f"{g['bar']:.3f}")
    fl = convergence_floor(e["task"]) if episode_frames is None else None
    if fl is not None and g["mean"] < fl[1]:
        return False, (f"below the convergence floor: gate clean {g['mean']:.3f} < "
                       f"{fl[1]:.3f}")
    return True, "passes the gate and meets the floor"


CHECKPOINTS = ("checkpoint.pt", "best.pt", "validation")
# held-out seeds that choose among a run's candidates (``add(checkpoint="validation")``): apart
# from the evaluation seeds 20-39 and the training seeds (>= 1000)
VALIDATION_SEEDS = tuple(range(40, 50))


def round_as_shipped(agent) -> None:
    """Round ``agent``'s parameters in place to float16 and back, as a shipped file stores them
    (buffers stay float32, as ``save_checkpoint(half_precision=True)`` keeps them)."""
    import torch

    with torch.no_grad():
        for q in agent.parameters():
            q.copy_(q.half().float())


def select_by_validation(run_dir, seeds=VALIDATION_SEEDS, episode_frames: int | None = None,
                         progress: bool = False, test_seeds=EVAL_SEEDS) -> tuple[Path, dict]:
    """Choose a run's checkpoint on held-out ``seeds``: every candidate its trainer kept
    (``candidates/``: the best periodic evaluations), ``best.pt`` and the latest state
    ``checkpoint.pt`` are evaluated there, rounded to float16 as the zoo ships them, and the best
    mean wins (ties: the higher mean raw return, then the earlier step).

    Returns the chosen file and its selection record: the validation seeds, and every
    candidate's step, periodic score and validation score. Its ``eval_seeds`` are the periodic
    evaluation's seeds and the validation seeds together: the candidates were the best on the
    former, so those seeds took part in the choice too. The validation seeds must be apart from
    ``test_seeds`` (the seeds the zoo reports), the periodic seeds and the training seeds."""
    from tqdm.auto import tqdm

    from ..train import (CANDIDATES, TRAIN_SEED_BASE, CheckpointError, evaluate_clean,
                         load_checkpoint, mean_return)

    run_dir = Path(run_dir)
    seeds = [int(s) for s in seeds]
    if not seeds:
        raise ValueError("no validation seeds")
    files = sorted((run_dir / CANDIDATES).glob("step-*.pt"))
    files += [run_dir / n for n in ("best.pt", "checkpoint.pt") if (run_dir / n).exists()]
    if not files:
        raise FileNotFoundError(f"{run_dir}: no candidates/, best.pt or checkpoint.pt to choose from")
    pool, periodic_seeds, periodic_frames, ref = {}, set(), set(), None
    for f in files:
        ck = load_checkpoint(f, device="cpu")
        ref = ref or ck.config  # every file must come from the same run as the first
        same = ("agent", "task", "preset", "preset_values", "seed", "action_dim")
        if any(ck.config.get(k) != ref.get(k) for k in same):
            raise CheckpointError(f"{f} is not from the same run as {files[0]} (they differ in "
                                  + ", ".join(k for k in same if ck.config.get(k) != ref.get(k))
                                  + ")")
        sel = ck.config.get("selected") or {}
        periodic_seeds |= set(sel.get("eval_seeds", []))
        if "eval_seeds" in sel:
            periodic_frames.add(sel.get("eval_frames"))
        step = int(ck.config["steps"])
        score = sel.get("score", next((c["score"] for c in ck.curve if c["step"] == step), None))
        # one entry per (step, score): a kept candidate and best.pt are often the same weights
        pool.setdefault((step, score), (f, ck))
    clash = {"the reported evaluation seeds": set(seeds) & set(test_seeds),
             "the periodic evaluation's seeds": set(seeds) & periodic_seeds,
             f"training seeds (>= {TRAIN_SEED_BASE})": {s for s in seeds if s >= TRAIN_SEED_BASE}}
    for what, bad in clash.items():
        if bad:
            raise ValueError(f"validation seeds {sorted(bad)} are {what}: choose seeds apart "
                             f"from {min(test_seeds)}-{max(test_seeds)}, "
                             f"{sorted(periodic_seeds)} and >= {TRAIN_SEED_BASE}")
    rows = []
    for (step, periodic) in tqdm(sorted(pool, key=lambda k: (k[0], str(k[1]))), desc="validation",
                                 unit="candidate", disable=not progress):
        f, ck = pool[(step, periodic)]
        round_as_shipped(ck.agent)
        scores, returns = evaluate_clean(ck.agent, ck.config["task"], seeds,
                                         episode_frames=episode_frames, returns=True)
        rows.append(dict(file=str(f.relative_to(run_dir)), step=step, periodic_score=periodic,
                         validation_score=float(np.mean(scores)),
                         validation_scores=[float(x) for x in scores],
                         validation_return=mean_return(returns)))
    # ties on score (MetaWorld's success rate): the higher mean return, then the earlier step
    best = max(rows, key=lambda r: (r["validation_score"], r["validation_return"], -r["step"]))
    record = dict(by="validation", step=best["step"], score=best["validation_score"],
                  validation_seeds=seeds, eval_frames=episode_frames,
                  eval_seeds=sorted(periodic_seeds | set(seeds)), candidates=rows)
    if len(periodic_frames) == 1:  # how the run's periodic evaluation is done (add() uses it)
        record["periodic"] = dict(seeds=sorted(periodic_seeds), frames=periodic_frames.pop())
    return run_dir / best["file"], record


def selection_seeds(selected: dict | None) -> list[int]:
    """Every seed that took part in choosing a victim's checkpoint (periodic evaluation and
    validation alike), from its manifest's ``selected`` record (none: the latest state)."""
    return sorted({int(s) for s in (selected or {}).get("eval_seeds", [])}
                  | {int(s) for s in (selected or {}).get("validation_seeds", [])})


def selection_overlap(e: dict) -> list[int]:
    """The reported seeds of manifest entry ``e`` that also chose it (should be none: a victim
    chosen on 20-23 and reported on 20-39 scores itself partly on its own selection)."""
    return sorted(set(selection_seeds(e.get("selected"))) & {int(s) for s in e["eval_seeds"]})


def _check_overlap(seeds, run_dir, allow: bool) -> list[int]:
    """The reporting-block seeds among ``seeds`` (those that judge or choose a victim): an
    error unless ``allow``."""
    from .. import seeds as blocks

    overlap = blocks.reporting_seeds_in(seeds)
    if overlap and not allow:
        names = sorted({blocks.block_of(s).name for s in overlap})
        raise ZooError(
            f"{run_dir}: seeds {overlap} would judge or choose this victim, and they lie in the "
            f"reporting block(s) {', '.join(names)}: a victim chosen or gated on seeds a profile "
            f"reports scores itself partly on its own selection. Use seeds of the blocks "
            f"{', '.join(blocks.CHOOSING[:-1])} (arb4wm.seeds), or pass --allow-overlap "
            f"(allow_overlap=True), which the manifest records")
    return overlap


def _unselected_mean(seeds, scores, selected) -> float:
    """Mean score over the seeds that did not select the checkpoint (all, if every one did)."""
    used = set(selection_seeds(selected))
    rest = [float(x) for s, x in zip(seeds, scores) if s not in used]
    return float(np.mean(rest or scores))


def add(run_dir, seeds=EVAL_SEEDS, name: str | None = None, zoo_dir: Path | None = None,
        episode_frames: int | None = None, checkpoint: str = "checkpoint.pt",
        progress: bool = False, validation_seeds=VALIDATION_SEEDS,
        competent_only: bool = False, allow_overlap: bool = False) -> dict:
    """Export a finished training run into the zoo: a float16 compact checkpoint, its clean
    score over ``seeds`` (full-length episodes, measured on the exported file) and the task's
    baselines (computed once per task and seed set). Replaces an entry of the same agent and task.

    ``checkpoint``: ``checkpoint.pt`` (the run's latest state), ``best.pt`` (the weights of its
    best periodic evaluation; the manifest's ``selected`` records the step, score and the seeds
    that selected it, so a reader can see the selection and its overlap with ``seeds``) or
    ``validation`` (:func:`select_by_validation` on ``validation_seeds``; ``selected`` records
    every candidate's scores).

    ``competent_only``: install the victim only if it is competent (:func:`competence_margin`
    above the better baseline on ``seeds`` and on those of them that did not choose it); else
    raise :class:`NotCompetent` with the entry it would have had, leaving the zoo's victims and
    files as they were (an entry it would have replaced stays). Baselines it measured are kept.

    ``allow_overlap``: the seeds that judge (``seeds``) or choose (periodic evaluation,
    ``validation_seeds``) a victim must lie in no reporting block (:data:`arb4wm.seeds.REPORTING`):
    a victim chosen or gated on seeds a profile reports would score itself partly on its own
    selection. Such an export is refused (:class:`ZooError`, before any episode is played where
    the seeds are known up front) unless ``allow_overlap``, which the entry then records
    (``allowed_overlap``: the seeds).
    """
    import torch

    from ..io import load_victim
    from ..train import load_checkpoint, save_checkpoint, evaluate_clean

    run_dir = Path(run_dir)
    zoo_dir = Path(zoo_dir) if zoo_dir is not None else ZOO_DIR
    if checkpoint not in CHECKPOINTS:
        raise ValueError(f"checkpoint {checkpoint!r}: valid: {', '.join(CHECKPOINTS)}")
    _check_overlap(list(seeds) + (list(validation_seeds) if checkpoint == "validation" else []),
                   run_dir, allow_overlap)
    if checkpoint == "validation":
        source, selection = select_by_validation(run_dir, validation_seeds, episode_frames,
                                                 progress=progress, test_seeds=seeds)
    else:
        source, selection = run_dir / checkpoint, None
    ck = load_checkpoint(source, device="cpu")
    cfg = dict(ck.config)
    if selection is not None:
        cfg["selected"] = selection
        periodic = selection.pop("periodic", None)
        if periodic and not any(c["step"] == cfg["steps"] for c in ck.curve):
            # the run's latest state, stopped between two periodic evaluations, has none: it
            # gets the one the trainer would have made (its seeds, length and seed, the live
            # weights), so the training curve shows the shipped weights. Chosen before it:
            # the periodic seeds take no part in this choice beyond those already recorded
            scores = evaluate_clean(ck.agent, cfg["task"], periodic["seeds"],
                                    episode_frames=periodic["frames"], seed=cfg["seed"])
            tr = ck.trainer or {}
            ck.curve = list(ck.curve) + [dict(
                kind="eval", step=cfg["steps"], frames=cfg["frames"],
                updates=int(tr.get("updates", 0)), wall=round(float(tr.get("wall", 0.0)), 1),
                score=float(np.mean(scores)), scores=[float(x) for x in scores], at="export")]
    if source.name != "checkpoint.pt" and (run_dir / "checkpoint.pt").exists():
        # a selected checkpoint's curve ends at its selection: keep the whole run's beside it,
        # with every learning-rate change and the run's total cost
        run = load_checkpoint(run_dir / "checkpoint.pt", device="cpu")
        # checkpoint.pt is saved periodically, so it can be older than best.pt: merge the curves
        curve = {c["step"]: c for c in ck.curve}
        curve.update({c["step"]: c for c in run.curve})
        newer = run.config["steps"] >= cfg["steps"]
        cfg.update(run_curve=[curve[k] for k in sorted(curve)],
                   run_retuned=run.config.get("retuned", []) if newer else cfg.get("retuned", []),
                   run_steps=max(run.config["steps"], cfg["steps"]),
                   run_wall_s=round(max(float((run.trainer or {}).get("wall", 0.0)),
                                        float(ck.curve[-1]["wall"]) if ck.curve else 0.0), 1))
    overlap = _check_overlap(list(seeds) + selection_seeds(cfg.get("selected")), run_dir,
                             allow_overlap)
    if overlap:
        cfg["allowed_overlap"] = overlap
    agent, task = cfg["agent"], cfg["task"]
    look = cfg.get("render", "default")
    if look != render_look(task):
        raise ZooError(f"{source} was trained with render look {look!r}; the zoo's victims of "
                       f"{task} use {render_look(task)!r} (arb4wm.zoo.RENDER): retrain with "
                       f"--render {render_look(task)}")
    name = name or f"{agent}-{task.replace('/', '-')}.pt"
    final = Path(zoo_dir) / name
    out = final.with_name(f".{name}.new")  # the shipped file is replaced only at the end
    round_as_shipped(ck.agent)  # the live weights as the file will hold them
    save_checkpoint(out, ck.agent, cfg, ck.curve, half_precision=True)
    victim = load_victim(out, device="cpu")
    seeds = [int(s) for s in seeds]
    t0 = time.time()
    probe, _ = victim.observe(torch.zeros(1, 3, 64, 64), victim.initial_state(1),
                              torch.ones(1, dtype=torch.bool))
    if not all(torch.isfinite(t).all() for t in (probe.mean, probe.std, probe.value)):
        out.unlink()
        raise ValueError(f"{run_dir}: the exported victim gives non-finite outputs")
    scores = evaluate_clean(victim, task, seeds, episode_frames=episode_frames, progress=progress)
    eval_wall = time.time() - t0
    manifest_path = Path(zoo_dir) / "manifest.json"
    from ..io import hold

    with hold(zoo_dir, wait=True, what="a zoo's manifest"):  # exports running side by side
        return _record(manifest_path, run_dir, source, out, final, name, ck, cfg, agent, task,
                       look, seeds, scores, episode_frames, eval_wall, progress, competent_only)


def _record(manifest_path, run_dir, source, out, final, name, ck, cfg, agent, task, look,
            seeds, scores, episode_frames, eval_wall, progress, competent_only=False) -> dict:
    """The manifest entry of an exported victim, written (with its file) into the zoo."""
    import torch

    zoo_dir = manifest_path.parent
    manifest = _read_manifest(manifest_path)
    base = manifest.setdefault("baselines", {})
    measured = (task not in base or base[task].get("seeds") != list(seeds)
                or base[task].get("episode_frames") != episode_frames)
    if measured:
        base[task] = measure_baselines(task, seeds, episode_frames, progress)
    unselected = _unselected_mean(seeds, scores, cfg.get("selected"))
    best_base = max(float(np.mean(base[task]["random"])), float(np.mean(base[task]["zero"])))
    trainer, last = ck.trainer or {}, (ck.curve[-1] if ck.curve else {})

    def at_save(key, default):
        """The trainer state's ``key``; a candidate or best.pt has none: its last evaluation's."""
        return trainer.get(key, last.get(key, default))

    wall_s = round(float(at_save("wall", 0.0)), 1)
    paused = at_save("paused", None)
    record = dict(
        agent=agent, task=task, preset=cfg["preset"], render=look, file=name, sha256=sha256(out),
        bytes=out.stat().st_size, seed=cfg["seed"], steps=cfg["steps"], frames=cfg["frames"],
        updates=int(at_save("updates", 0)),
        # training time less the time the process was stopped (paused_s; None: not measured,
        # a run from before the trainer measured it, whose wall_s includes its pauses, or weights
        # saved at an evaluation before the curve logged the pauses)
        wall_s=wall_s,
        paused_s=None if paused is None else round(float(paused), 1),
        train_ratio=cfg["train_ratio"], code_version=cfg["code_version"],
        preset_values=cfg["preset_values"], eval_seeds=seeds, eval_episode_frames=episode_frames,
        clean_scores=[float(s) for s in scores], clean_score=float(np.mean(scores)),
        baseline_random=float(np.mean(base[task]["random"])),
        baseline_zero=float(np.mean(base[task]["zero"])),
        margin=float(np.mean(scores)) - best_base,
        # competent on every evaluation seed AND on those that did not select the checkpoint
        competent=bool(min(float(np.mean(scores)), unselected) - best_base
                       >= competence_margin(task)),
        eval_wall_s=round(eval_wall, 1), torch=torch.__version__,
        source=str(source.relative_to(run_dir)),
        selected=cfg.get("selected", dict(by="latest state", step=cfg["steps"])),
        # the score over the seeds that did not take part in selecting this checkpoint
        clean_score_unselected=unselected,
        selection_seeds=selection_seeds(cfg.get("selected")),
        curve=[{k: c[k] for k in ("step", "frames", "updates", "wall", "score", "at") if k in c}
               for c in cfg.get("run_curve") or ck.curve],  # at: "export" (see add)
        retuned=cfg.get("run_retuned", cfg.get("retuned", [])),
        run_steps=cfg.get("run_steps", cfg["steps"]),
        run_wall_s=cfg.get("run_wall_s", wall_s),  # the latest state: the run's cost is its own
    )
    if cfg.get("init"):  # continued from an earlier victim's weights (arb4wm train --init)
        record["init"] = {k: cfg["init"][k] for k in ("sha256", "steps", "frames", "wall_s",
                                                      "prefill") if k in cfg["init"]}
    cpu = at_save("cpu_s", None)  # the run's CPU seconds (getrusage; a continuation: its own)
    record["cpu_s"] = None if cpu is None else round(float(cpu), 1)
    if cfg.get("allowed_overlap"):  # exported with allow_overlap (see add)
        record["allowed_overlap"] = cfg["allowed_overlap"]
    # flagged where seeds it reports also chose it; notebook 01 and `arb4wm zoo` show it
    record["chosen_on_reported_seeds"] = selection_overlap(record)
    # every competence gate looks at the reporting seeds: a victim shipped after refusals was
    # gated more than once on them, and its entry says how often (``gate_attempts``)
    earlier = [r for r in manifest.get("refused", []) if r["agent"] == agent and r["task"] == task]
    record["gate_attempts"] = len(earlier) + 1
    if competent_only and not record["competent"]:
        out.unlink()
        # the refusal is recorded (the victims and their files stay as they were), and so are
        # the baselines it measured (an hour's work on MetaWorld)
        manifest.setdefault("refused", []).append(dict(
            agent=agent, task=task, run=Path(run_dir).name, step=record["selected"].get("step"),
            clean_score=record["clean_score"], clean_score_unselected=unselected,
            eval_seeds=list(record["eval_seeds"]), selection_seeds=record["selection_seeds"],
            at=time.strftime("%Y-%m-%d")))
        _write_manifest(manifest, manifest_path)
        bar = best_base + competence_margin(task)
        raise NotCompetent(
            f"{agent} on {task} is not competent: {record['clean_score']:.3f} on seeds "
            f"{seeds[0]}-{seeds[-1]}, {unselected:.3f} on those that did not choose it, against "
            f"the bar {bar:.3f} (the better baseline {best_base:.3f} + "
            f"{competence_margin(task)}); nothing was installed in {zoo_dir}", record)
    old = [e for e in manifest["victims"] if e["agent"] == agent and e["task"] == task]
    manifest["victims"] = [e for e in manifest["victims"] if e not in old] + [record]
    # a replaced victim leaves its summary in the history (its file is no longer shipped)
    manifest.setdefault("history", []).extend(
        dict({k: e.get(k) for k in ("agent", "task", "sha256", "steps", "frames", "wall_s",
                                    "clean_score", "gate")}, replaced_by=record["sha256"],
             replaced_at=time.strftime("%Y-%m-%d")) for e in old)
    os.replace(out, final)
    _write_manifest(manifest, manifest_path)
    for e in old:  # a renamed re-export leaves no stale file behind
        stale = Path(zoo_dir) / e["file"]
        if e["file"] != name and stale.exists():
            stale.unlink()
    return record


__all__ = ["BASELINE_LOOK", "GATE_CONFIDENCE", "block_baselines", "gate", "gate_result", "history",
           "horizon_key", "judge", "record_block_baselines", "measure_baselines", "COMPETENCE_MARGIN", "EVAL_SEEDS", "MANIFEST", "METAWORLD_MARGIN",
           "RENDER", "VALIDATION_SEEDS", "competence_margin", "record_baselines",
           "NotCompetent", "ZooError", "add", "baseline_scores", "baselines", "entries", "entry", "is_zoo_dir",
           "load", "path",
           "render_look", "select_by_validation", "selection_overlap", "selection_seeds"]
