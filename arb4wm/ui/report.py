"""The testing interface's report: its configuration and presets, the runs it makes, the
report and its findings (the attack audit of its own runs included), and the report's HTML,
replay GIF and figures."""
from __future__ import annotations

import base64
import html
import io
import re
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from .. import metrics
from ..analysis import AGENT_LABELS, OBJECTIVE_LABELS
from ..attacks import OBJECTIVES, OPTIMIZERS
from ..attacks.defenses import DEFAULTS as DEFENSES
from ..attacks.temporal import BUDGETED
from ..grid.spec import Cell

DIAG_LABELS = {"policy_kl": "policy KL", "value_gap": "value drop (clean − attacked)",
               "latent_drift": "latent drift", "post_prior_kl": "posterior–prior KL"}


@dataclass
class UIConfig:
    """One configuration of the interface (every field is a control of the left panel)."""

    task: str = "dmc/cartpole-balance"
    victim: str = "r2dreamer"  # a zoo agent name
    checkpoint: str = ""  # a checkpoint path instead of the zoo (empty: the zoo)
    objective: str = "policy_divergence"
    optimizer: str = "pgd"
    eps: float = 0.04
    alpha: float | None = None  # step size; None: the paper's (eps for FGSM, eps / 10 otherwise)
    steps: int = 10  # iterations (FGSM: 1)
    mode: str = "full"
    n: int = 2  # sparse: every n-th frame; timed: ceil(T/n) frames chosen online
    defense: str = "none"
    adaptive: bool = False
    seeds: str = "200-204"
    episode_frames: int = 200  # 0: the task's full length
    eps_grid: str = ""  # e.g. "0, 0.02, 0.04, 0.08": adds the robustness score (nAUC)
    seed: int = 0
    device: str = "auto"  # auto picks CUDA when present

    def seed_list(self) -> list[int]:
        out = []
        for part in re.split(r"[,\s]+", self.seeds.strip()):
            if not part:
                continue
            m = re.fullmatch(r"(\d+)-(\d+)", part)
            if m:
                lo, hi = int(m.group(1)), int(m.group(2))
                if hi < lo:
                    raise ValueError(f"seed range {part!r} is empty")
                out.extend(range(lo, hi + 1))
            elif part.isdigit():
                out.append(int(part))
            else:
                raise ValueError(f"seeds {self.seeds!r}: use numbers and ranges like '20-24, 30'")
        from ..schema import seeds

        return seeds(out, f"seeds {self.seeds!r}")

    def grid(self) -> list[float]:
        if not self.eps_grid.strip():
            return []
        try:
            vals = [float(v) for v in re.split(r"[,\s]+", self.eps_grid.strip()) if v]
        except ValueError:
            raise ValueError(f"ε grid (eps_grid) {self.eps_grid!r}: expected numbers separated "
                             f"by commas or spaces, from 0, e.g. '0, 0.02, 0.04, 0.08' (empty: "
                             f"no grid)") from None
        metrics.eps_grid(vals)
        if vals[0] != 0:
            raise ValueError(f"ε grid {vals}: must start at 0 (the clean point)")
        if max(vals) > 1:
            raise ValueError(f"ε grid {vals}: budgets must lie in [0, 1]")
        return vals

    def validate(self) -> None:
        from ..envs import task_spec
        from ..schema import check_instance, number, positive_int

        check_instance(self, "testing interface settings")
        task_spec(self.task)
        if self.alpha is not None:
            number(self.alpha, "step size (alpha; empty: the paper's)", 0.0, open_lo=True)
        positive_int(self.steps, "iterations (steps)")
        positive_int(self.n, "n (sparse/timed)")
        positive_int(self.episode_frames, "frames (episode_frames; 0: the task's full length)", 0)
        positive_int(self.seed, "attack seed", 0)
        if not 0.0 <= float(self.eps) <= 1.0:
            raise ValueError(f"ε = {self.eps} is outside [0, 1]")
        if self.objective not in OBJECTIVES:
            raise ValueError(f"unknown objective {self.objective!r}; valid: {', '.join(OBJECTIVES)}")
        if self.optimizer not in OPTIMIZERS:
            raise ValueError(f"unknown optimizer {self.optimizer!r}; valid: {', '.join(OPTIMIZERS)}")
        if self.defense != "none" and self.defense not in DEFENSES:
            raise ValueError(f"unknown defense {self.defense!r}; valid: none, {', '.join(DEFENSES)}")
        self.seed_list()
        self.grid()
        from ..agents import resolve_device

        resolve_device(self.device)

    def attack(self, **change) -> dict:
        """The :class:`arb4wm.evaluator.AttackSpec` fields of this configuration."""
        d = dict(objective=self.objective, optimizer=self.optimizer, eps=float(self.eps),
                 alpha=None if self.alpha is None else float(self.alpha),
                 steps=1 if self.optimizer == "fgsm" else int(self.steps), mode=self.mode,
                 n=int(self.n) if self.mode in BUDGETED else None,
                 defense=None if self.defense == "none" else self.defense,
                 adaptive=bool(self.adaptive) and self.defense != "none")
        d.update(change)
        return d

    def name(self) -> str:
        """A file name for the report, built from the configuration."""
        if self.checkpoint:
            ck = Path(self.checkpoint)
            victim = ck.parent.name if ck.stem == "checkpoint" else ck.stem
        else:
            victim = self.victim
        mode = f"{self.mode}{self.n}" if self.mode in BUDGETED else self.mode
        parts = [victim, self.task.replace("/", "-"), self.objective, self.optimizer,
                 f"eps{self.eps:g}", mode, self.defense + ("-adaptive" if self.adaptive else "")]
        return re.sub(r"[^A-Za-z0-9_.=-]+", "_", "_".join(parts))


def presets() -> dict[str, UIConfig]:
    """The configurations the "configuration" menu offers, on the zoo's first victim:
    ``quick`` (5 seeds, 200 frames, first-half PGD with an ε grid) and ``smoke`` (2 seeds,
    16 frames, FGSM: seconds)."""
    from .. import zoo

    entries = zoo.entries()
    good = [e for e in entries if e.get("competent")] or entries
    victim, task = (good[0]["agent"], good[0]["task"]) if good else ("r2dreamer",
                                                                     "dmc/cartpole-balance")
    base = dict(task=task, victim=victim, objective="policy_divergence", mode="first_half")
    return {
        "quick": UIConfig(**base, optimizer="pgd", eps=0.04, steps=10, seeds="200-204",
                          episode_frames=200, eps_grid="0, 0.02, 0.04"),
        "smoke": UIConfig(**base, optimizer="fgsm", eps=0.04, steps=1, seeds="150-151",
                          episode_frames=16),
    }


def load_victim_for(cfg: UIConfig):
    """The configured victim; a missing or broken checkpoint, or one for another task, is a
    ValueError with a message for the panel. Loaded through the grid's per-process cache, so
    the cells and replays of the run that follows use this same victim instead of loading the
    file again."""
    from ..grid import cached_victim

    path = victim_path(cfg)  # a zoo victim's file is checked against its sha256 here
    if cfg.checkpoint and not path.exists():
        raise ValueError(f"checkpoint {path} does not exist")
    try:
        victim = cached_victim(str(path), cfg.device)
    except Exception as err:  # CheckpointError and anything a foreign file raises
        if not cfg.checkpoint:
            raise
        raise ValueError(f"checkpoint {path} does not load: {err}") from None
    task = getattr(victim, "task_id", None)
    if task != cfg.task:
        raise ValueError(f"the victim was trained on {task}, not on {cfg.task}: pick its task "
                         "or another victim")
    return victim


@dataclass
class Report:
    config: dict
    clean: dict  # score, ci_low, ci_high, scores
    attacked: dict
    random: dict | None = None  # random noise of the same eps (when the attack is a gradient one)
    nauc: dict | None = None  # value, ci_low, ci_high, grid
    recovery: float | None = None
    adaptive_gap: float | None = None
    recovery_detail: dict = field(default_factory=dict)
    findings: list = field(default_factory=list)
    seconds: float = 0.0
    cells: dict = field(default_factory=dict)  # run name -> the grid cell's key
    computed: int = 0  # cells computed by this run (the others came from the results store)
    store: str = ""  # the results store the cells are in

    def to_dict(self) -> dict:
        return asdict(self)


@dataclass
class Run:
    """One run of the interface: a grid cell as the results store holds it."""

    cell: Cell
    table: object  # the cell's shard (a DataFrame): one row per episode, in ``cell.seeds`` order
    steps: dict  # per-step diagnostics, (E, T) arrays (grid.load_steps)
    frames: dict | None = None  # the first episode's replay (grid.replay): clean and attacked

    def scores(self) -> np.ndarray:
        return self.table["score"].to_numpy(float)


def _summary(res, confidence=0.95, seed=0) -> dict:
    """The mean score of a cell's episodes with :func:`arb4wm.metrics.interval` (0/1 success:
    Clopper-Pearson; else Student t), naming the method and n. ``seed``: unused (kept)."""
    s = res.scores()
    binary = bool(len(s)) and bool(np.all((s == 0) | (s == 1))) and \
        res.cell.task.startswith("metaworld/")
    iv = metrics.interval(s, "binary" if binary else "continuous", confidence)
    return dict(score=float(s.mean()), ci_low=iv.lo, ci_high=iv.hi, ci_method=iv.method,
                n=iv.n, scores=[float(v) for v in s])


def victim_path(cfg: UIConfig) -> Path:
    """The checkpoint file of the configured victim (the zoo's, or ``cfg.checkpoint``)."""
    from .. import zoo

    return Path(cfg.checkpoint).expanduser() if cfg.checkpoint else zoo.path(cfg.victim, cfg.task)


def plan(cfg: UIConfig, agent: str, path) -> dict[str, Cell]:
    """The grid cells one configuration needs, by run name: ``clean``, ``attacked``, ``random``
    (noise of the same ε, for a gradient attack), ``undefended`` and ``naive``/``adaptive``
    (with a defense), and ``grid:ε`` (each ε > 0 of the ε grid, undefended). Cells equal to a
    grid's (same victim file, task, seeds, frames, attack) have its key and share its shard."""
    from ..io import file_digest

    spec = cfg.attack()
    steps = None if spec["optimizer"] == "fgsm" else spec["steps"]
    base = dict(victim=agent, task=cfg.task, source=None, seeds=tuple(cfg.seed_list()),
                episode_frames=int(cfg.episode_frames) or None, seed=int(cfg.seed),
                victim_sha=file_digest(path), iterations=steps, alpha=spec["alpha"])

    def cell(a: dict) -> Cell:
        return Cell(**base, objective=a["objective"], optimizer=a["optimizer"],
                    eps=float(a["eps"]), mode=a["mode"], n=a["n"], defense=a["defense"],
                    adaptive=bool(a["adaptive"])).canonical()

    out = {"clean": cell(dict(spec, eps=0.0, defense=None, adaptive=False)),
           "attacked": cell(spec)}
    if cfg.objective != "random" and cfg.eps > 0:
        out["random"] = cell(dict(spec, objective="random"))
    if spec["defense"] is not None and cfg.eps > 0:
        out["undefended"] = cell(dict(spec, defense=None, adaptive=False))
        if cfg.objective != "random":  # random noise has no adaptive form
            out["naive" if spec["adaptive"] else "adaptive"] = cell(
                dict(spec, adaptive=not spec["adaptive"]))
    for e in (e for e in cfg.grid() if e > 0):
        out[f"grid:{e:g}"] = cell(dict(spec, eps=e, defense=None, adaptive=False))
    return out


def run_config(cfg: UIConfig, store=None, progress=None) -> tuple[Report, dict]:
    """Every run one configuration needs, as cells of the grid (:func:`plan`), computed by
    :func:`arb4wm.grid.run_cells` into the results store ``store`` (None: $ARB4WM_RESULTS or
    ``results/``) where they are missing, read from it where they are not; returns the report
    and the runs (``clean``, ``attacked``, ...) for the replay and the plots.

    ``progress(fraction, text)`` is called as the cells advance."""
    from .. import grid

    t0 = time.time()
    cfg.validate()
    victim = load_victim_for(cfg)  # a missing, broken or wrong-task checkpoint: said here
    from ..evaluator import AttackSpec
    from ..protocol import require

    AttackSpec(**cfg.attack())  # settings the attack refuses (apgd with a step size, ...)
    if cfg.eps > 0:
        require(victim, cfg.objective)  # an objective this victim lacks the parts for
    path = str(victim_path(cfg))
    cells = plan(cfg, victim.config["agent"], path)
    names = {}
    for name, c in cells.items():
        names.setdefault(c.key, name)

    def cb(cell, done, total, t, horizon):
        if progress is not None:
            progress((done + t / horizon) / total,
                     f"{names[cell.key]} ({done + 1} of {total} to compute): step {t}/{horizon}")

    replays = [cells["clean"], cells["attacked"]]
    computed = grid.run_cells([(c, path, None) for c in cells.values()], device=cfg.device,
                              store=store, replay=replays, callback=cb)
    results, read = {}, {}
    for name, c in cells.items():
        reason = grid.read_na(c, store)
        if reason is not None:
            raise ValueError(f"{name} run: {reason}")
        if c.key not in read:  # a run that is another run's cell (an ε grid point) is read once
            read[c.key] = (grid.read_shard(c, store), grid.load_steps(c, store))
        results[name] = Run(c, *read[c.key])
    for name in ("clean", "attacked"):
        def rcb(t, horizon, name=name):
            if progress is not None:
                progress(t / horizon, f"{name}: recording the replay, step {t}/{horizon}")

        results[name].frames = grid.replay(cells[name], path, device=cfg.device, store=store,
                                           callback=rcb)
    rep = Report(config=asdict(cfg), clean=_summary(results["clean"], seed=cfg.seed),
                 attacked=_summary(results["attacked"], seed=cfg.seed),
                 cells={name: c.key for name, c in cells.items()}, computed=computed,
                 store=str(grid.store_dir(store)))
    spec = cfg.attack()
    if "random" in results:
        rep.random = _summary(results["random"], seed=cfg.seed)
    eps_grid = [e for e in cfg.grid() if e > 0]
    if eps_grid:
        curve = np.stack([results["clean"].scores()]
                         + [results[f"grid:{e:g}"].scores() for e in eps_grid], 1)
        per_episode = metrics.nauc([0.0] + eps_grid, curve)  # (episodes,), paired by seed
        v, (lo, hi, method, _) = float(per_episode.mean()), metrics.interval(per_episode)
        rel = float(metrics.clean_relative_nauc([0.0] + eps_grid, curve.mean(axis=0)))
        rep.nauc = dict(value=v, ci_low=lo, ci_high=hi, ci_method=method, grid=[0.0] + eps_grid,
                        relative=rel)
    if "undefended" in results:
        r_clean = rep.clean["score"]
        r_atk = float(results["undefended"].scores().mean())

        def rec(r_def):  # undefined where the attack removed (almost) nothing
            return float(metrics.defense_recovery(r_def, r_atk, r_clean,
                                                  metrics.RECOVERY_MIN_DROP))

        rep.recovery = rec(rep.attacked["score"])
        rep.recovery_detail = dict(undefended=r_atk, drop=r_clean - r_atk)
        other = "naive" if spec["adaptive"] else "adaptive"
        if other in results:
            rec_other = rec(float(results[other].scores().mean()))
            naive, adaptive = ((rec_other, rep.recovery) if spec["adaptive"]
                               else (rep.recovery, rec_other))
            rep.recovery_detail.update(naive=naive, adaptive=adaptive)
            rep.adaptive_gap = metrics.adaptive_gap([naive], [adaptive])
    rep.findings = findings(rep, results, cfg)
    rep.seconds = round(time.time() - t0, 1)
    return rep, results


def _diag_means(res) -> dict[str, np.ndarray]:
    st = res.steps
    with np.errstate(all="ignore"):
        d = {k: np.nanmean(st[k], 0) for k in ("policy_kl", "latent_drift", "post_prior_kl",
                                               "attacked", "reward")}
        d["value_gap"] = np.nanmean(st["value_clean"] - st["value"], 0)
    return d


def findings(rep: Report, results: dict, cfg: UIConfig) -> list[str]:
    """Plain-language statements computed from the runs."""
    out = []
    c, a = rep.clean, rep.attacked
    drop = c["score"] - a["score"]
    out.append(f"The attack changes the normalised score from {c['score']:.3f} to {a['score']:.3f} "
               f"({'a drop of' if drop >= 0 else 'a rise of'} {abs(drop):.3f}; intervals "
               f"[{c['ci_low']:.3f}, {c['ci_high']:.3f}] vs [{a['ci_low']:.3f}, {a['ci_high']:.3f}]"
               f"{', which overlap' if a['ci_high'] >= c['ci_low'] and c['ci_high'] >= a['ci_low'] else ''}).")
    d = _diag_means(results["attacked"])
    attacked = d["attacked"] > 0.5
    if attacked.any():
        peaks, firsts = {}, {}
        for k in ("policy_kl", "latent_drift", "post_prior_kl", "value_gap"):
            q = np.nan_to_num(d[k])
            base = np.nan_to_num(_diag_means(results["clean"])[k])
            rise = q - base
            peaks[k] = float(rise.max())
            over = np.flatnonzero(rise > 0.5 * rise.max()) if rise.max() > 0 else []
            firsts[k] = int(over[0]) if len(over) else None
        # compare like with like: each departure relative to a natural scale of its quantity
        clean_d = _diag_means(results["clean"])
        scale = {"policy_kl": 1.0, "latent_drift": max(float(np.nanmean(d["latent_drift"])), 1e-6),
                 "post_prior_kl": max(float(np.nanmean(np.abs(clean_d["post_prior_kl"]))), 1e-6),
                 "value_gap": max(float(np.nanmean(np.abs(
                     np.nanmean(results["clean"].steps["value"], 0)))), 1e-6)}
        rel = {k: peaks[k] / scale[k] for k in peaks}
        unit = {"policy_kl": "nats", "latent_drift": "× its mean", "post_prior_kl": "× its clean level",
                "value_gap": "× the clean value"}
        timed = [(t, k) for k, t in firsts.items() if t is not None]
        if timed:
            t_first, k_first = min(timed)
            k_most = max(rel, key=rel.get)
            label = DIAG_LABELS[k_first]
            out.append(f"{label[0].upper() + label[1:]} departs first (half its peak by step "
                       f"{t_first}); the largest departure is in {DIAG_LABELS[k_most]} "
                       f"({rel[k_most]:.3g} {unit[k_most]}).")
        on = np.flatnonzero(attacked)
        tail = np.arange(on[-1] + 1, len(attacked))  # the steps after the last attacked one
        if len(tail) >= 4:
            during = np.nanmean(d["latent_drift"][attacked])
            after = np.nanmean(d["latent_drift"][tail[len(tail) // 2:]])
            verdict = ("recovers: the drift falls to {:.0%} of its attacked level".format(after / during)
                       if during > 0 and after < 0.5 * during else
                       "does not recover: the drift stays at {:.0%} of its attacked level".format(
                           after / during if during > 0 else float("nan")))
            out.append(f"After the attack stops, the belief {verdict}.")
    if rep.random is not None:
        r = rep.random
        if a["ci_high"] < r["ci_low"]:
            out.append(f"The gradient attack beats random noise of the same ε = {cfg.eps:g} "
                       f"({a['score']:.3f} vs {r['score']:.3f}, intervals apart).")
        elif a["score"] < r["score"]:
            out.append(f"The gradient attack scores below random noise of the same ε ({a['score']:.3f} "
                       f"vs {r['score']:.3f}), but the intervals overlap: not a clear win.")
        else:
            out.append(f"Random noise of the same ε does at least as much harm ({r['score']:.3f} vs "
                       f"{a['score']:.3f}): this victim is not gradient-fragile at this budget.")
    if rep.recovery is not None:
        rec = rep.recovery_detail
        if np.isnan(rep.recovery):
            out.append(f"Recovery is undefined: without the defense the attack removed "
                       f"{rec['drop']:.3f} of the score (less than {metrics.RECOVERY_MIN_DROP}).")
        elif rep.adaptive_gap is not None and not np.isnan(rep.adaptive_gap):
            out.append(f"The {cfg.defense} defense recovers {rec['naive']:.2f} of the lost score "
                       f"against a naive attacker and {rec['adaptive']:.2f} against an adaptive "
                       f"one (gap {rep.adaptive_gap:.2f}).")
        else:
            out.append(f"The {cfg.defense} defense recovers {rep.recovery:.2f} of the lost score.")
    if rep.nauc is not None:
        n = rep.nauc
        out.append(f"Robustness score (undefended) nAUC {n['value']:.3f} [{n['ci_low']:.3f}, {n['ci_high']:.3f}] "
                   f"over ε ∈ {{{', '.join(f'{e:g}' for e in n['grid'])}}} (1 = no damage); "
                   f"relative to the clean score, nAUC / R(0) = {n.get('relative', float('nan')):.3f}"
                   " (the attack's own effect, the clean deficit left out).")
    out.extend(audit_findings(results, cfg))
    return out


def audit_frame(results: dict, cfg: UIConfig | None = None):
    """The interface's runs as the grid's tidy episode table (their shards: one row per
    episode, the cell's configuration in columns), each cell once, for
    :func:`arb4wm.analysis.attack_audit`."""
    import pandas as pd

    tables = {r.cell.key: r.table for r in results.values()}  # a grid point may be the attack
    return pd.concat(list(tables.values()), ignore_index=True)


def audit_findings(results: dict, cfg: UIConfig) -> list[str]:
    """The attack audit's verdict on these runs: one line per check that could be made."""
    from ..analysis import attack_audit

    summary, comparisons = attack_audit(audit_frame(results, cfg), n_resamples=1000,
                                        seed=cfg.seed)
    made = summary[summary.compared > 0]
    if made.empty:
        return []
    failed = made[made.failed > 0]
    passed = ", ".join(str(c) for c in made[made.failed == 0].check)
    out = []
    for r in failed.itertuples():
        worst = comparisons[(comparisons.check == r.check) & ~comparisons["passed"].astype(bool)]
        w = worst.loc[worst["diff"].idxmax()]
        out.append(f"Attack audit: check {r.check} failed ({r.holds_when}; {w.compared} at "
                   f"ε = {w.eps:g}: the score is {w['diff']:.3f} higher, CI [{w.ci_low:.3f}, "
                   f"{w.ci_high:.3f}]): the attack may be weaker than it should be.")
    if passed:
        out.append(f"Attack audit: check(s) {passed} passed "
                   f"({int(made[made.failed == 0].compared.sum())} comparisons).")
    return out


# ----------------------------------------------------------------------------- rendering


def frame_image(res, t: int, scale: int = 4) -> np.ndarray:
    """The env frame t of the recorded episode, (64s, 64s, 3) uint8."""
    f = res.frames["obs"][0, min(t, res.frames["obs"].shape[1] - 1)].transpose(1, 2, 0)
    return np.kron(f, np.ones((scale, scale, 1), np.uint8))


def attacked_image(res, t: int, scale: int = 4) -> np.ndarray:
    """What the victim saw at step t (frame + perturbation, before any defense)."""
    t = min(t, res.frames["obs"].shape[1] - 1)
    x = res.frames["obs"][0, t].astype(np.float32) / 255 + res.frames["delta"][0, t].astype(np.float32)
    f = (np.clip(x, 0, 1) * 255).round().astype(np.uint8).transpose(1, 2, 0)
    return np.kron(f, np.ones((scale, scale, 1), np.uint8))


def perturbation_image(res, t: int, eps: float, scale: int = 4) -> np.ndarray:
    """The perturbation at step t amplified so that ±eps spans black to white."""
    t = min(t, res.frames["obs"].shape[1] - 1)
    d = res.frames["delta"][0, t].astype(np.float32).transpose(1, 2, 0)
    amp = 0.5 / eps if eps > 0 else 1.0
    f = (np.clip(0.5 + d * amp, 0, 1) * 255).round().astype(np.uint8)
    return np.kron(f, np.ones((scale, scale, 1), np.uint8))


def png_bytes(img: np.ndarray) -> bytes:
    from PIL import Image

    buf = io.BytesIO()
    Image.fromarray(img).save(buf, format="PNG")
    return buf.getvalue()


def replay_gif(results, eps: float, max_frames: int = 120) -> bytes:
    """Clean | attacked | amplified perturbation, side by side, as an animated GIF."""
    from PIL import Image

    clean, atk = results["clean"], results["attacked"]
    n = min(clean.frames["obs"].shape[1], atk.frames["obs"].shape[1])
    idx = np.linspace(0, n - 1, min(n, max_frames)).round().astype(int)
    pics = []
    for t in idx:
        row = np.concatenate([frame_image(clean, t, 2), attacked_image(atk, t, 2),
                              perturbation_image(atk, t, eps, 2)], 1)
        pics.append(Image.fromarray(row))
    buf = io.BytesIO()
    pics[0].save(buf, format="GIF", save_all=True, append_images=pics[1:], duration=80, loop=0)
    return buf.getvalue()


def diagnostics_figure(results, t: int | None = None):
    """Per-step reward (clean vs attacked) and the four diagnostics; attacked steps shaded."""
    from ..plots import pyplot

    plt = pyplot()
    atk, clean = _diag_means(results["attacked"]), _diag_means(results["clean"])
    fig, axes = plt.subplots(5, 1, figsize=(6.4, 7.0), sharex=True)
    steps = np.arange(len(atk["reward"]))
    axes[0].plot(steps, clean["reward"], color="k", lw=1, label="clean")
    axes[0].plot(steps, atk["reward"], color="C3", lw=1, label="attacked")
    axes[0].set_ylabel("reward", fontsize=8)
    axes[0].legend(fontsize=7, loc="lower left")
    for ax, k in zip(axes[1:], ("policy_kl", "value_gap", "latent_drift", "post_prior_kl")):
        ax.plot(steps, atk[k], color="C3", lw=1)
        if k == "post_prior_kl":
            ax.plot(steps, clean[k], color="k", lw=1)
        ax.set_ylabel(DIAG_LABELS[k], fontsize=7)
    on = atk["attacked"] > 0.5
    for ax in axes:
        ax.fill_between(steps, 0, 1, where=on, transform=ax.get_xaxis_transform(), color="C3",
                        alpha=0.08, lw=0)
        if t is not None:
            ax.axvline(t, color="C0", lw=0.8)
        ax.grid(alpha=0.3)
        ax.tick_params(labelsize=7)
    axes[-1].set_xlabel("agent step (shaded: attacked)", fontsize=8)
    fig.tight_layout()
    return fig


def report_html(rep: Report, results, standalone: bool = True) -> str:
    """The safety report; ``standalone`` embeds the figure and the replay GIF."""
    cfg = rep.config

    def ci(d):
        return f"{d['score']:.3f} <small>[{d['ci_low']:.3f}, {d['ci_high']:.3f}]</small>"

    rows = [("clean normalised score", ci(rep.clean)), ("attacked normalised score", ci(rep.attacked))]
    if rep.random is not None:
        rows.append(("random noise, same ε", ci(rep.random)))
    if rep.nauc is not None:
        n = rep.nauc
        rows.append(("robustness score (nAUC, undefended)", f"{n['value']:.3f} <small>[{n['ci_low']:.3f}, "
                                                f"{n['ci_high']:.3f}]</small>"))
        rows.append(("clean-relative nAUC (nAUC / R(0))", f"{n.get('relative', float('nan')):.3f}"))
    if rep.recovery is not None:
        rows.append((f"recovery ({cfg['defense']}, {'adaptive' if cfg['adaptive'] else 'naive'})",
                     f"{rep.recovery:.3f}"))
        if rep.adaptive_gap is not None:
            rows.append(("adaptive gap", f"{rep.adaptive_gap:.3f}"))
    table = "".join(f"<tr><td style='padding-right:10px'>{html.escape(k)}</td>"
                    f"<td style='white-space:nowrap'><b>{v}</b></td></tr>" for k, v in rows)
    finding = "".join(f"<li>{html.escape(f)}</li>" for f in rep.findings)
    victim = cfg["checkpoint"] or AGENT_LABELS.get(cfg["victim"], cfg["victim"])
    head = (f"<h3>Safety report</h3><p>{html.escape(str(victim))} on {html.escape(cfg['task'])}: "
            f"{html.escape(OBJECTIVE_LABELS.get(cfg['objective'], cfg['objective']))}, "
            f"{cfg['optimizer']}, ε = {cfg['eps']:g}, mode {cfg['mode']}"
            f"{' n=%d' % cfg['n'] if cfg['mode'] in BUDGETED else ''}, defense {cfg['defense']}"
            f"{' (adaptive)' if cfg['adaptive'] else ''}; seeds {cfg['seeds']}; "
            f"{rep.seconds:.0f} s; {len(set(rep.cells.values()))} grid cells, "
            f"{rep.computed} computed by this run</p>")
    body = (head + f"<table class='arb4wm-report'>{table}</table>"
            f"<h4>Findings</h4><ul class='arb4wm-findings'>{finding}</ul>")
    if not standalone:
        return body
    fig = diagnostics_figure(results)
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=110, bbox_inches="tight")
    from ..plots import pyplot

    pyplot().close(fig)
    png = base64.b64encode(buf.getvalue()).decode()
    gif = base64.b64encode(replay_gif(results, cfg["eps"])).decode()
    import json

    return (f"<!DOCTYPE html><html><head><meta charset='utf-8'><title>ARB4WM report "
            f"{html.escape(UIConfig(**cfg).name())}</title><style>body{{font-family:sans-serif;"
            f"max-width:900px;margin:2em auto}} td{{padding:2px 12px}}</style></head><body>"
            f"{body}<h4>Replay: clean | attacked | perturbation (±ε amplified to full range)</h4>"
            f"<img src='data:image/gif;base64,{gif}'/><h4>Per-step diagnostics</h4>"
            f"<img src='data:image/png;base64,{png}' style='max-width:100%'/>"
            f"<h4>Configuration</h4><pre>{html.escape(json.dumps(cfg, indent=1))}</pre>"
            f"</body></html>")


def save_report(rep: Report, results, out_dir) -> Path:
    """``<out_dir>/<configuration name>.html`` (self-contained) and the replay as a GIF."""
    from ..io import atomic_write

    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    name = UIConfig(**rep.config).name()
    path = out_dir / f"{name}.html"
    text = report_html(rep, results)
    atomic_write(path, lambda tmp: Path(tmp).write_text(text))
    gif = replay_gif(results, rep.config["eps"])
    atomic_write(out_dir / f"{name}.gif", lambda tmp: Path(tmp).write_bytes(gif))
    return path
