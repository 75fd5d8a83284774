"""From the results store's tidy episode table to the paper's tables (the notebooks' library).

Every function takes the DataFrame of :func:`arb4wm.grid.load` (one row per episode, the cell's
configuration in columns) and returns a DataFrame; the metric formulas themselves live in
:mod:`arb4wm.metrics`.

Intervals. Every confidence interval of a mean in these tables is :func:`arb4wm.metrics.interval`
over evaluation seeds, its ``kind`` chosen from the data (:func:`score_kind`): MetaWorld success
(0/1 scores) ``binary`` (Clopper-Pearson), the per-seed differences of two such outcomes
``paired_binary``, everything else (DMC scores, per-seed nAUC, differences of nAUC)
``continuous`` (Student t, widened by the bounded-data bound below five seeds). Each table names
the method and n (``ci_method`` and ``ci_n`` columns; a wide table's ``<benchmark> CI method``
and ``<benchmark> n``).
Where several tasks are pooled, seeds are paired: each seed's values are averaged over the tasks
first and the interval is taken over seeds. No table's interval is a bootstrap; the resampling
left (Table 3's win shares, :func:`setting_share`) is a share, not an interval of a mean, and the
``n_resamples`` / ``seed`` keywords of the functions whose intervals are no longer resampled are
accepted and unused.

Exclusions. Tables 2-4 average over the tasks that every victim is competent on
(:func:`exclusion`: each victim's one-sided 95% lower bound of its clean score on the zoo's gate
block clears that task's better blind baseline, at the table's horizon); a task stays for every
victim or for none, and the table names what it left out and why. ``literal=True`` gives the
paper's Eq. 15 as written instead (nothing left out, zeros kept).

Multiplicity. The attack audit tests each comparison one-sided at
:data:`arb4wm.metrics.AUDIT_TOLERANCE`, Holm-adjusted within each check, and reports each check's
unadjusted failures against their binomial null (:func:`arb4wm.metrics.failures_by_chance`);
:func:`setting_comparison`'s per-cell verdicts are Benjamini-Hochberg within the table.
"""
from __future__ import annotations

import numpy as np
import pandas as pd

from . import metrics
from .envs import task_spec
from .reference import (  # noqa: F401 - the notebooks' and the CLI's names for them
    dreamerv3_reference, dreamerv2_metaworld_reference, REFERENCE_AGENTS, published_reference,
    published_at, FLOOR_FRACTION, PLATEAU_POINTS, published_plateau, convergence_floor, dreamerv3_at)

OBJECTIVE_ORDER = ("policy_divergence", "policy_entropy", "value_suppression", "latent_drift",
                   "dynamics_consistency", "random")
OBJECTIVE_LABELS = {"policy_divergence": "Policy div.", "policy_entropy": "Policy ent.",
                    "value_suppression": "Value supp.", "latent_drift": "Latent drift",
                    "dynamics_consistency": "Dyn. cons.", "random": "Random"}
AGENT_LABELS = {"dreamer": "Dreamer", "r2dreamer": "R2-Dreamer", "infonce": "Dreamer-InfoNCE",
                "dreamerpro": "Dreamer-Pro"}
BENCHMARK_LABELS = {"dmc": "DMC", "metaworld": "MetaWorld"}


def benchmark_of(task_id: str) -> str:
    return BENCHMARK_LABELS.get(task_spec(task_id).suite, task_spec(task_id).suite)


def ordered(values, order) -> list:
    present = list(dict.fromkeys(values))
    return [v for v in order if v in present] + [v for v in present if v not in order]


def task_coverage(df: pd.DataFrame) -> str:
    """A caveat when the victims in ``df`` were evaluated on different task sets (a ragged zoo,
    ``pairs: available``): their averages over tasks are then not like for like. Empty if every
    victim has the same tasks."""
    if not len(df):
        return ""
    sets = {v: tuple(sorted(g.task.unique())) for v, g in df.groupby("victim")}
    if len(set(sets.values())) <= 1:
        return ""
    parts = [f"{AGENT_LABELS.get(v, v)} on {', '.join(t.split('/')[-1] for t in sets[v])}"
             for v in ordered(sets, AGENT_LABELS)]
    return ("**Not like for like:** the victims were evaluated on different tasks ("
            + "; ".join(parts) + "), so each average is over that victim's own tasks.")


def common_tasks(df: pd.DataFrame) -> list[str]:
    """The tasks every victim in ``df`` was evaluated on (sorted): where a ragged zoo's
    victims can be compared like for like."""
    sets = [set(g.task.unique()) for _, g in df.groupby("victim")]
    return sorted(set.intersection(*sets)) if sets else []


def _seed_matrix(df: pd.DataFrame, by: str) -> np.ndarray:
    """(seeds, groups) matrix of scores, rows paired by episode seed."""
    return df.pivot_table(index="episode_seed", columns=by, values="score",
                          aggfunc="mean").to_numpy()


def score_kind(values, tasks=(), paired: bool = False) -> str:
    """The :func:`arb4wm.metrics.interval` kind of a mean of ``values``: on MetaWorld tasks
    (success), ``binary`` for 0/1 values and, for ``paired`` per-seed differences of two such
    outcomes (values in {-1, 0, 1}), ``paired_binary``; else ``continuous``. ``tasks``: the task
    ids the values come from (every one of them MetaWorld for a 0/1 kind)."""
    v = np.asarray(values, dtype=np.float64).ravel()
    v = v[np.isfinite(v)]
    tasks = [tasks] if isinstance(tasks, str) else list(tasks)
    if not tasks or len(v) == 0 or not all(benchmark_of(t) == "MetaWorld" for t in tasks):
        return "continuous"
    if paired:
        return "paired_binary" if np.all(np.isin(v, (-1.0, 0.0, 1.0))) else "continuous"
    return "binary" if np.all((v == 0) | (v == 1)) else "continuous"


def _interval(values, confidence, tasks=(), paired: bool = False) -> metrics.Interval:
    """:func:`arb4wm.metrics.interval` of ``values`` with the kind of :func:`score_kind`."""
    return metrics.interval(values, score_kind(values, tasks, paired), confidence)


def _ci(values, confidence, tasks=(), paired: bool = False) -> tuple[float, float, str, int]:
    """(lo, hi, method, n) of :func:`_interval`."""
    i = _interval(values, confidence, tasks, paired)
    return i.lo, i.hi, i.method, i.n


# ----------------------------------------------------------------------------- Table 1


def clean_scores(df: pd.DataFrame, confidence: float = 0.95, n_resamples: int = 2000,
                 seed: int = 0) -> pd.DataFrame:
    """Per victim and task: the clean (eps = 0, undefended, white-box) mean score and its CI over
    episodes (:func:`arb4wm.metrics.interval`: Clopper-Pearson for MetaWorld success, else
    Student t; named in ``ci_method``, over ``ci_n`` episodes). ``n_resamples``, ``seed``: unused
    (kept for callers)."""
    clean = df[(df.eps == 0) & df.defense.isna()]
    if clean.empty:
        raise ValueError("no clean (eps = 0, undefended) episodes in these results")
    rows = []
    for (victim, task), g in clean.groupby(["victim", "task"], sort=False):
        lo, hi, method, n = _ci(g.score.to_numpy(), confidence, [task])
        rows.append(dict(victim=victim, task=task, benchmark=benchmark_of(task),
                         score=float(g.score.mean()), ci_low=lo, ci_high=hi, ci_method=method,
                         ci_n=n, episodes=len(g)))
    return pd.DataFrame(rows)


def table1(df: pd.DataFrame, confidence: float = 0.95, n_resamples: int = 2000,
           seed: int = 0) -> pd.DataFrame:
    """Table 1: clean score per victim (rows) and benchmark (columns), Eq. 12 (mean over the
    benchmark's tasks), with a CI over seeds paired across tasks (each seed's mean over the
    benchmark's tasks, then :func:`arb4wm.metrics.interval` over seeds; a single task's 0/1
    success takes Clopper-Pearson), named in ``<benchmark> CI method`` over ``<benchmark> n``
    seeds. ``n_resamples``, ``seed``: unused (kept for callers)."""
    clean = df[(df.eps == 0) & df.defense.isna()]
    rows = []
    for victim in ordered(clean.victim, AGENT_LABELS):
        g = clean[clean.victim == victim]
        row = {"victim": AGENT_LABELS.get(victim, victim)}
        for bench in ordered([benchmark_of(t) for t in g.task], BENCHMARK_LABELS.values()):
            gb = g[[benchmark_of(t) == bench for t in g.task]]
            m = _seed_matrix(gb, "task")  # (seeds, tasks)
            per_seed = np.nanmean(m, axis=1)
            lo, hi, method, n = _ci(per_seed, confidence, list(gb.task.unique()))
            row[bench] = float(metrics.clean_performance(np.nanmean(m, axis=0)))
            row[f"{bench} CI"] = f"[{lo:.3f}, {hi:.3f}]"
            row[f"{bench} CI method"] = method
            row[f"{bench} n"] = n
            row[f"{bench} tasks"] = m.shape[1]
        rows.append(row)
    return pd.DataFrame(rows)


def training_curves(exp) -> pd.DataFrame:
    """The evaluation curves stored in each victim checkpoint of ``exp`` (score on held-out
    seeds vs env steps, as the trainer logged them): the whole run's curve where the checkpoint
    carries it (a zoo export of ``best.pt`` does, as ``run_curve``), with ``lr`` (the learning
    rate in force, after any ``--retune``) and ``shipped`` (the evaluation whose weights these
    are; the last one for a checkpoint of the latest state). ``df.attrs["lr_changes"]`` lists
    each learning-rate change at its exact step (victim, task, step, lr: the new value)."""
    from .grid import checkpoint_path
    from .io import load_checkpoint

    rows, changes = [], []
    for victim, task in exp.victim_tasks():
        ck = load_checkpoint(checkpoint_path(exp, victim, task), device="cpu")
        curve = ck.config.get("run_curve") or ck.curve
        shipped = (ck.config.get("selected") or {}).get("step", ck.config.get("steps"))
        retuned = [r for r in ck.config.get("run_retuned", ck.config.get("retuned", []))
                   if r["field"] == "lr"]
        lr0 = retuned[0]["old"] if retuned else ck.config["preset_values"]["lr"]
        changes += [dict(victim=victim, task=task, step=r["step"], lr=r["new"]) for r in retuned]
        for c in curve:
            lr = lr0
            for r in retuned:
                lr = r["new"] if c["step"] >= r["step"] else lr
            rows.append(dict(victim=victim, task=task, step=c["step"], updates=c["updates"],
                             wall_h=c["wall"] / 3600, score=c["score"], lr=lr,
                             shipped=c["step"] == shipped))
    df = pd.DataFrame(rows)
    if len(df):  # a step logged twice (a resume's final evaluation) ships once: the last row
        df["shipped"] &= ~df.duplicated(["victim", "task", "step"], keep="last")
    df.attrs["lr_changes"] = changes
    return df


def zoo_selection(victims=None, tasks=None) -> pd.DataFrame:
    """How each zoo victim was chosen, from the manifest: the seeds that chose it, the score it
    is reported with (seeds 20-39) and the score over the reported seeds that took no part in
    choosing it, and ``chosen on reported seeds`` (those seeds, or none). A victim chosen on
    seeds it is reported on scores itself partly on its own selection: read its unselected
    score beside the reported one."""
    from . import zoo

    rows = []
    for e in zoo.entries():
        if (victims is not None and e["agent"] not in victims) or (
                tasks is not None and e["task"] not in tasks):
            continue
        overlap = zoo.selection_overlap(e)
        sel = e.get("selected") or {}
        ref = published_at(e["task"], e["frames"])
        rows.append({"victim": AGENT_LABELS.get(e["agent"], e["agent"]), "task": e["task"],
                     "render": e.get("render", "default"), "chosen by": sel.get("by", ""),
                     "selection seeds": _seed_ranges(zoo.selection_seeds(sel)),
                     "reported (20-39)": e["clean_score"],
                     "unselected seeds": e.get("clean_score_unselected", e["clean_score"]),
                     "chosen on reported seeds": _seed_ranges(overlap) or "no",
                     "frames": e["frames"],
                     "published Dreamer at these frames": np.nan if ref is None else ref[1],
                     "published agent": "" if ref is None else ref[0]})
    return pd.DataFrame(rows)


def _seed_ranges(seeds) -> str:
    """[20, 21, 22, 40, 41] -> '20-22, 40-41'."""
    seeds, out = sorted(int(s) for s in seeds), []
    for s in seeds:
        if out and s == out[-1][1] + 1:
            out[-1][1] = s
        else:
            out.append([s, s])
    return ", ".join(f"{a}-{b}" if a != b else f"{a}" for a, b in out)


def zoo_baselines(tasks) -> dict:
    """``{task: {"random": mean, "zero": mean, "seeds": [...]}}`` from the zoo manifest."""
    from . import zoo

    base = zoo.baselines()
    return {t: dict(random=float(np.mean(base[t]["random"])), zero=float(np.mean(base[t]["zero"])),
                    seeds=base[t]["seeds"]) for t in tasks if t in base}


def baselines_at(tasks, seeds, episode_frames=None, progress: bool = False) -> dict:
    """The uniform-random and do-nothing policies' mean normalised score per task on exactly
    ``seeds`` and ``episode_frames`` (None: full length), the setting a clean score is compared
    at: ``{task: {"random", "zero", "seeds", "episode_frames", "measured"}}``. From the zoo
    manifest where it recorded that setting (``measured`` "zoo"), else measured now
    (``measured`` "here": blind policies, rendered in the cheapest look; the uniform draws from
    seed 0, so the numbers repeat). A 100-frame clean score is not comparable with a
    full-length baseline: on cartpole-balance, doing nothing keeps the pole up for a while."""
    from . import zoo

    seeds = [int(s) for s in seeds]
    recorded = zoo.baselines()
    out = {}
    for t in tasks:
        r = recorded.get(t)
        if r is not None and [int(s) for s in r["seeds"]] == seeds \
                and r.get("episode_frames") == episode_frames:
            measured = "zoo"
        else:
            r, measured = zoo.measure_baselines(t, seeds, episode_frames, progress), "here"
        out[t] = dict(random=float(np.mean(r["random"])), zero=float(np.mean(r["zero"])),
                      seeds=seeds, episode_frames=episode_frames, measured=measured)
    return out


# ----------------------------------------------------------------------------- Fig. 2-3, Tables 2-3


def _white_box(df: pd.DataFrame) -> pd.DataFrame:
    return df[df.defense.isna() & df.source.isna() & (df["mode"] == "full")]


def attack_curves(df: pd.DataFrame, confidence: float = 0.95, n_resamples: int = 1000,
                  seed: int = 0) -> pd.DataFrame:
    """Score vs eps per victim, task, objective and optimizer (mean and CI over episodes,
    :func:`arb4wm.metrics.interval`: Clopper-Pearson for MetaWorld success, else Student t;
    ``ci_method``, ``ci_n``). The eps = 0 point (one clean cell) is repeated at the start of every
    curve. ``n_resamples``, ``seed``: unused (kept for callers)."""
    wb = _white_box(df)
    clean = wb[wb.eps == 0]
    attacked = wb[wb.eps > 0]
    rows = []
    for (victim, task, objective, optimizer), g in attacked.groupby(
            ["victim", "task", "objective", "optimizer"], sort=False):
        c = clean[(clean.victim == victim) & (clean.task == task)]
        for eps, ge in [(0.0, c)] + list(g.groupby("eps")):
            if ge.empty:
                continue
            lo, hi, method, n = _ci(ge.score.to_numpy(), confidence, [task])
            rows.append(dict(victim=victim, task=task, objective=objective, optimizer=optimizer,
                             eps=float(eps), score=float(ge.score.mean()), ci_low=lo, ci_high=hi,
                             ci_method=method, ci_n=n, episodes=len(ge)))
    return pd.DataFrame(rows).sort_values(["victim", "task", "objective", "optimizer", "eps"],
                                          ignore_index=True)


def _attack_frame(df: pd.DataFrame, extra=()) -> pd.DataFrame:
    """Undefended rows; full-frame and white-box unless ``mode``/``source`` are in ``extra``."""
    d = df[df.defense.isna()]
    if "mode" not in extra:
        d = d[d["mode"] == "full"]
    if "source" not in extra:
        d = d[d.source.isna()]
    return d


def nauc_cells(df: pd.DataFrame, extra=(), confidence: float = 0.95, n_resamples: int = 1000,
               seed: int = 0) -> pd.DataFrame:
    """nAUC (Eq. 14) per victim, task, objective and optimizer (and the ``extra`` columns, e.g.
    ``("mode", "n")`` or ``("source",)``) over the whole eps grid of the results, with a CI over
    episodes (episode i's curve pairs the same seed at every eps). Every curve starts at the
    victim's undefended clean cell. ``r0`` is that clean score (mean over the episodes) and
    ``nauc_rel`` the clean-relative nAUC of the mean curve, nAUC / R(0)
    (:func:`arb4wm.metrics.clean_relative_nauc`: 1 = no effect, whatever the clean score).
    The CI is :func:`arb4wm.metrics.interval` (``continuous``) of the per-episode nAUCs
    (``ci_method``, ``ci_n``). ``episode_frames``: the cells' horizon where the episodes carry it
    (the tables' exclusion rule reads the zoo's gate at it). ``n_resamples``, ``seed``: unused
    (kept for callers)."""
    horizon = _horizons(df)
    rows = []
    for info, m in _episode_curves(df, extra):
        eps = m.columns.to_numpy(dtype=float)
        per_episode = metrics.nauc(eps, m.to_numpy())
        ci = metrics.interval(per_episode, "continuous", confidence)
        mean_curve = m.to_numpy().mean(axis=0)
        row = dict(info, nauc=float(per_episode.mean()), ci_low=ci.lo, ci_high=ci.hi,
                   ci_method=ci.method, ci_n=ci.n, r0=float(mean_curve[0]),
                   nauc_rel=float(metrics.clean_relative_nauc(eps, mean_curve)),
                   eps_max=float(eps[-1]), budgets=len(eps), episodes=len(m))
        if horizon is not None:
            row["episode_frames"] = horizon.get((info["victim"], info["task"]), np.nan)
        rows.append(row)
    return pd.DataFrame(rows)


def _horizons(df: pd.DataFrame) -> dict | None:
    """{(victim, task): episode_frames (NaN: full length)} of the undefended clean cells of
    ``df`` where it has an ``episode_frames`` column, else None."""
    if "episode_frames" not in df:
        return None
    clean = df[(df.eps == 0) & df.defense.isna()]
    out = {}
    for (v, t), g in clean.groupby(["victim", "task"], sort=False):
        frames = pd.to_numeric(g.episode_frames, errors="coerce").dropna().unique()
        out[(v, t)] = float(frames[0]) if len(frames) == 1 else np.nan
    return out


def _episode_curves(df: pd.DataFrame, extra=()):
    """Per attacked cell (victim, task, objective, optimizer, *extra): its info and the
    (episode seed x eps) score matrix, the victim's undefended clean cell as eps = 0."""
    d = _attack_frame(df, extra)
    clean = d[(d.eps == 0) & d.source.isna()]
    keys = ["victim", "task", "objective", "optimizer", *extra]
    for key, g in d[d.eps > 0].groupby(keys, sort=False, dropna=False):
        info = dict(zip(keys, key))
        c = clean[(clean.victim == info["victim"]) & (clean.task == info["task"])]
        if c.empty:
            raise ValueError(f"no clean cell for {info['victim']} on {info['task']}: nAUC needs "
                             "eps = 0")
        m = pd.concat([c, g]).pivot_table(index="episode_seed", columns="eps", values="score")
        m = m.dropna()  # seeds present at every eps
        if m.empty:
            raise ValueError(f"{info}: the clean and attacked cells share no seeds")
        yield info, m


def _episode_naucs(df: pd.DataFrame, extra=()):
    """Per attacked cell (as :func:`_episode_curves`): its info, its eps grid (a tuple) and
    each episode's nAUC (Eq. 14 of its own curve), a Series indexed by episode seed."""
    for info, m in _episode_curves(df, extra):
        eps = m.columns.to_numpy(dtype=float)
        yield info, tuple(eps), pd.Series(metrics.nauc(eps, m.to_numpy()), index=m.index)


STRENGTH_MARGIN = 0.02  # delta: "at least as strong" within 0.02 nAUC (pre-registered)


def paired_optimizer_differences(df: pd.DataFrame, a: str = "apgd", b: str = "pgd",
                                 objectives=None) -> tuple[pd.DataFrame, pd.Series]:
    """The attack-strength comparison's paired differences: per cell c (victim, task,
    objective, undefended full-frame white-box) and seed i, d_ci = nAUC_i(a) - nAUC_i(b) over
    the results' eps grid (both optimizers' curves start at the same clean cell), and per seed
    D_i = the mean of d_ci over the cells. ``objectives``: the cells' objectives (default: every
    gradient objective, random noise left out). Returns (d, D): d with columns victim, task,
    objective, episode_seed, d; D indexed by episode seed. Seeds missing from any cell are
    dropped from D (it pairs every cell on the same seeds)."""
    d = df[(df["mode"] == "full") & df.defense.isna() & df.source.isna()]
    per = {}
    for info, _, nauc in _episode_naucs(d):
        if info["optimizer"] not in (a, b) or info["objective"] == "random" or (
                objectives is not None and info["objective"] not in objectives):
            continue
        per.setdefault((info["victim"], info["task"], info["objective"]), {})[
            info["optimizer"]] = nauc
    rows = []
    for (victim, task, objective), by in per.items():
        if a not in by or b not in by:
            continue
        diff = (by[a] - by[b]).dropna()
        rows += [dict(victim=victim, task=task, objective=objective, episode_seed=int(s), d=v)
                 for s, v in diff.items()]
    if not rows:
        raise ValueError(f"no cell has both {a} and {b} curves")
    cells = pd.DataFrame(rows)
    wide = cells.pivot_table(index="episode_seed", columns=["victim", "task", "objective"],
                             values="d").dropna()
    return cells, wide.mean(axis=1).rename("D")


def strength_pilot(df: pd.DataFrame, a: str = "apgd", b: str = "pgd",
                   margin: float = STRENGTH_MARGIN, power: float = 0.8, alpha: float = 0.05,
                   n_min: int = 10) -> dict:
    """What the standard profile's pilot fixes: the per-seed SD of the pooled difference D
    (:func:`paired_optimizer_differences`) and n = the smallest n >= ``n_min`` at which the
    one-sided t-test of "``a`` is at least as strong as ``b``" (upper bound of mean(D) below
    ``margin``) has ``power`` when the true mean difference is 0; with the power at that n and
    the pilot's own mean(D) (for the record only: the pilot's seeds are never reported)."""
    cells, D = paired_optimizer_differences(df, a, b)
    sd = float(D.std(ddof=1))
    n = metrics.n_for_power(margin, sd, power, alpha, n_min)
    return dict(comparison=f"{a} - {b}", cells=int(cells.groupby(
        ["victim", "task", "objective"]).ngroups), pilot_seeds=[int(s) for s in D.index],
        sd=sd, pilot_mean=float(D.mean()), margin=margin, alpha=alpha, target_power=power,
        n=n, power=metrics.one_sided_t_power(margin, sd, n, alpha))


GUARD_MARGIN = 0.05  # the acceptance rule's guard: no cell worse by more than this, beyond chance


def acceptance_rule(df: pd.DataFrame, a: str = "apgd", b: str = "pgd",
                    margin: float = STRENGTH_MARGIN, guard: float = GUARD_MARGIN,
                    alpha: float = 0.05, power: float = 0.8) -> dict:
    """The pre-registered attack-strength comparison: is ``a`` at least as strong as ``b``?

    With d_ci and D_i of :func:`paired_optimizer_differences` (nAUC of ``a`` minus ``b``,
    lower = more damaging, paired by seed): **at least as strong** when (1) the one-sided
    (1 - alpha) t upper bound of mean(D) is below ``margin`` and (2) the guard holds: no cell is
    worse by more than ``guard`` beyond chance (per cell the one-sided t-test of H0 mean(d_c) <=
    guard against > guard, Holm-adjusted over the cells at family-wise ``alpha``). Returns a dict
    with ``holds`` (both) and ``verdict``: holds; contradicted (mean(D) above ``margin``
    beyond chance, or a cell fails the guard); unresolved otherwise; the pooled test (mean, upper bound, p, n), the guard (the largest
    per-cell mean excess with its one-sided upper bound, the number of cells failing, the
    guard's minimum detectable excess beyond ``guard`` at this n with the per-cell SDs' median,
    at Bonferroni's level, the Holm family's first step), and ``cells``: per cell the mean,
    interval and p-values, with the description ``a_stronger`` (``a`` lower beyond chance under
    Benjamini-Hochberg at q = alpha; a description, not part of the rule)."""
    from scipy import stats

    cells, D = paired_optimizer_differences(df, a, b)
    n = len(D)
    if n < 2:
        raise ValueError(f"acceptance_rule: {n} seed(s) pair every cell; at least 2 are needed")
    sd = float(D.std(ddof=1))
    upper = float(D.mean() + stats.t.ppf(1 - alpha, n - 1) * sd / np.sqrt(n))
    rows = []
    for (victim, task, objective), g in cells.groupby(["victim", "task", "objective"],
                                                      sort=False):
        v = g.d.to_numpy()
        iv = metrics.interval(v)
        rows.append(dict(victim=victim, task=task, objective=objective, n=len(v),
                         mean=float(v.mean()), sd=float(v.std(ddof=1)) if len(v) > 1 else np.nan,
                         ci_low=iv.lo, ci_high=iv.hi, ci_method=iv.method,
                         upper=float(v.mean() + stats.t.ppf(1 - alpha, len(v) - 1)
                                     * v.std(ddof=1) / np.sqrt(len(v))) if len(v) > 1 else np.nan,
                         p_worse=metrics.one_sided_p(v, guard, "greater"),
                         p_stronger=metrics.one_sided_p(v, 0.0, "less")))
    per = pd.DataFrame(rows)
    per["p_worse_holm"] = metrics.holm(per.p_worse.to_numpy())
    per["worse_beyond_guard"] = per.p_worse_holm <= alpha
    per["q_stronger"] = metrics.benjamini_hochberg(per.p_stronger.to_numpy())
    per["a_stronger"] = per.q_stronger <= alpha
    worst = per.loc[per["mean"].idxmax()]
    cell_sd = float(np.nanmedian(per.sd)) if per.sd.notna().any() else float("nan")
    m = len(per)
    mde = (metrics.minimum_detectable_effect(cell_sd, int(per.n.min()), power, alpha / m)
           if np.isfinite(cell_sd) and cell_sd > 0 and per.n.min() >= 2 else float("nan"))
    pooled_ok = upper < margin
    guard_ok = not bool(per.worse_beyond_guard.any())
    p_contra = metrics.one_sided_p(D.to_numpy(), margin, "greater")  # a weaker beyond margin
    verdict = ("holds" if pooled_ok and guard_ok else
               "contradicted" if p_contra <= alpha or not guard_ok else "unresolved")
    return dict(comparison=f"{a} - {b}", holds=bool(pooled_ok and guard_ok), verdict=verdict,
                p_contradicted=p_contra, n=n,
                cells_compared=m, mean_D=float(D.mean()), sd_D=sd, upper_D=upper,
                p_pooled=metrics.one_sided_p(D.to_numpy(), margin, "less"), margin=margin,
                pooled_holds=bool(pooled_ok), guard=guard, guard_holds=guard_ok,
                guard_failures=int(per.worse_beyond_guard.sum()),
                largest_excess=dict(victim=worst.victim, task=worst.task,
                                    objective=worst.objective, mean=float(worst["mean"]),
                                    upper=float(worst.upper)),
                guard_mde=mde, guard_power=power, alpha=alpha,
                a_stronger_cells=int(per.a_stronger.sum()), cells=per)


def acceptance_markdown(rule: dict) -> str:
    """:func:`acceptance_rule` in a few sentences for notebook 02 and the audit."""
    a, b = rule["comparison"].split(" - ")
    w = rule["largest_excess"]
    verdict = rule["verdict"]
    return (f"**{a} at least as strong as {b}: {verdict}.** Pooled over {rule['cells_compared']} "
            f"cells and n = {rule['n']} seeds: mean(D) = {rule['mean_D']:+.4f} nAUC, one-sided "
            f"{1 - rule['alpha']:.0%} upper bound {rule['upper_D']:+.4f} against the margin "
            f"{rule['margin']} ({'below' if rule['pooled_holds'] else 'not below'}). Guard (no cell "
            f"worse by more than {rule['guard']} beyond chance, Holm at {rule['alpha']:.0%}): "
            f"{rule['guard_failures']} cell(s) fail; the largest excess is {w['mean']:+.4f} "
            f"(upper bound {w['upper']:+.4f}) on {AGENT_LABELS.get(w['victim'], w['victim'])} "
            f"{w['task']} {w['objective']}. At this n the guard detects, with "
            f"{rule['guard_power']:.0%} power, only an excess of {rule['guard_mde']:.3f} beyond "
            f"{rule['guard']} in one cell (the cells' median SD). Description, not part of the "
            f"rule: {a} is lower than {b} beyond chance (Benjamini-Hochberg, q = "
            f"{rule['alpha']}) in {rule['a_stronger_cells']} of {rule['cells_compared']} cells.")


def strongest_per_pair(df: pd.DataFrame, n_resamples: int = 1000, seed: int = 0) -> pd.DataFrame:
    """Table 3 pair by pair, with how sure each winner is: per victim-task pair the strongest
    objective (lowest nAUC averaged over the optimizers, single-step and iterative one half
    each as in :func:`table2`; random noise is not a candidate), the
    runner-up and the margin between them, and ``win_share``: the share of paired bootstrap
    resamples of the episode seeds (every objective and optimizer attacks the same seeds) in
    which the strongest is still the strongest. A share near 1/2 is a coin toss: the count in
    Table 3 could go either way on another machine or seed set. Objectives tied for the lowest
    mean (within ``metrics.TIE_TOL``; identical 0/1 curves are common on MetaWorld) are all
    named in ``strongest`` ("A = B"), ``tied`` counts them, the runner-up is the best of the
    rest and ``win_share`` is the tied group's."""
    per = {}  # (victim, task) -> {objective: per-episode nAUC averaged over optimizers}
    for info, _, nauc in _episode_naucs(df):
        if info["objective"] == "random":
            continue
        per.setdefault((info["victim"], info["task"]), {}).setdefault(info["objective"], {}) \
            .setdefault(optimizer_class(info["optimizer"]), []).append(nauc)

    def eq15(by_class):  # per episode: each class's mean, then the classes' (Eq. 15)
        return pd.concat([pd.concat(v, axis=1).mean(axis=1, skipna=False)
                          for v in by_class.values()], axis=1).mean(axis=1, skipna=False)

    rows = []
    for (victim, task), by_obj in per.items():
        objectives = ordered(by_obj, OBJECTIVE_ORDER)
        # episodes x objectives, on the seeds every objective and optimizer shares
        table = pd.concat({o: eq15(by_obj[o]) for o in objectives}, axis=1).dropna()
        if table.empty:
            continue
        means = table.mean().to_numpy()
        order = np.argsort(means, kind="stable")
        tied = int(metrics.winners(means).sum())  # objectives sharing the lowest mean
        shares = metrics.winner_shares(table.to_numpy(), n_resamples=n_resamples, seed=seed)
        label = [OBJECTIVE_LABELS.get(o, o) for o in objectives]
        alone = len(objectives) == tied  # nothing outside the winners to compare with
        rows.append(dict(victim=victim, task=task,
                         strongest=" = ".join(label[i] for i in order[:tied]), tied=tied,
                         nauc=float(means[order[0]]),
                         runner_up=None if alone else label[order[tied]],
                         runner_up_nauc=np.nan if alone else float(means[order[tied]]),
                         margin=np.nan if alone else float(means[order[tied]] - means[order[0]]),
                         win_share=float(shares[order[:tied]].sum()), episodes=len(table)))
    return pd.DataFrame(rows, columns=["victim", "task", "strongest", "tied", "nauc", "runner_up",
                                       "runner_up_nauc", "margin", "win_share", "episodes"])


# Tables 2-4 name the tasks the exclusion rule (:func:`exclusion`) left out, and why
LEFT_OUT = "left out"


def nothing_to_lose(nauc: pd.DataFrame) -> pd.DataFrame:
    """(The ranking's rule; Tables 2-4 use :func:`exclusion`.)
    The victim-task pairs whose clean score R(0) is 0 in every cell of ``nauc`` (from
    :func:`nauc_cells`; its ``r0`` column): no attack can lower a score of 0, so their nAUC is 0
    (or above 0 where an attacked episode happened to do better) whatever the attack, and says
    nothing about robustness; Eq. 15 would count it as total damage. A victim competent at full
    length can still score 0 in a short episode (the quick profile's 100 frames end before
    ball-in-cup's catch or reach's first success). Frame of ``victim``, ``task`` (none when
    ``nauc`` has no ``r0`` column)."""
    if "r0" not in nauc or nauc.empty:
        return pd.DataFrame(columns=["victim", "task"])
    best = nauc.groupby(["victim", "task"]).r0.max()
    return best[best <= 0].reset_index()[["victim", "task"]]


def _without_pairs(frame: pd.DataFrame, pairs: set) -> pd.DataFrame:
    """``frame``'s rows whose (victim, task) is not in ``pairs``."""
    if not pairs:
        return frame
    return frame[[(v, t) not in pairs for v, t in zip(frame.victim, frame.task)]]


def _with_something_to_lose(nauc: pd.DataFrame) -> tuple[pd.DataFrame, dict]:
    """``nauc`` less what the one exclusion rule (:func:`exclusion`, Tables 2-4's) leaves out
    where the zoo has gate-block records at the cells' horizon (every victim of a left-out task
    loses it), and those tasks per victim. Where it has none (a horizon never gated, a victim of
    one's own) the pairs of :func:`nothing_to_lose` instead."""
    if len(nauc) and "episode_frames" in nauc:
        try:
            kept, _ = exclusion(nauc)
        except ValueError:
            pass  # no gate-block records at this horizon: the nothing-to-lose rule below
        else:
            left_out: dict = {}
            for v, t in sorted(set(zip(nauc.victim, nauc.task))):
                if t not in kept:
                    left_out.setdefault(v, []).append(t)
            return nauc[nauc.task.isin(kept)], left_out
    gone = nothing_to_lose(nauc)
    left_out: dict = {}
    for v, t in zip(gone.victim, gone.task):
        left_out.setdefault(v, []).append(t)
    return _without_pairs(nauc, set(zip(gone.victim, gone.task))), left_out


def _left_out_label(tasks) -> str:
    return ", ".join(sorted(tasks)) if tasks else ""


_FROM_CELLS = object()  # gate_bounds: the horizon is the cells' own ``episode_frames``


def _horizon_of(nauc: pd.DataFrame, episode_frames):
    """The one horizon (episode frames, None: full length) of a table's cells."""
    if episode_frames is not _FROM_CELLS:
        return None if episode_frames is None else int(episode_frames)
    if "episode_frames" not in nauc:
        raise ValueError("the table's horizon is unknown (its cells carry no episode_frames): "
                         "pass episode_frames= (None: full length), gate= (a gate_bounds "
                         "frame) or literal=True (Eq. 15 as written, nothing left out)")
    frames = pd.to_numeric(nauc.episode_frames, errors="coerce")
    values = set(frames.dropna().astype(int))
    if frames.isna().any():
        values.add(None)
    if len(values) != 1:
        raise ValueError(f"the table's cells have several horizons ({sorted(values, key=str)})")
    return values.pop()


def gate_bounds(nauc: pd.DataFrame, episode_frames=_FROM_CELLS, zoo_dir=None) -> pd.DataFrame:
    """Per victim and task of ``nauc`` (any frame with ``victim`` and ``task`` columns): the
    zoo's gate-block record at the table's horizon (:func:`arb4wm.zoo.gate_result`):
    ``clean`` (the gate block's mean clean score), ``lower`` (its one-sided 95% lower bound),
    ``method``, ``baseline`` (the better blind baseline on the same seeds and horizon) and
    ``clears`` (lower > baseline). ``episode_frames``: the horizon (None: full length); by
    default the cells' own ``episode_frames`` column. A pair with no record at that horizon
    (or no zoo entry) is an error that names the horizon and the horizons recorded."""
    from . import zoo

    frames = _horizon_of(nauc, episode_frames)
    key = zoo.horizon_key(frames)
    rows, missing = [], []
    for v, t in sorted(set(zip(nauc.victim, nauc.task))):
        try:
            e = zoo.entry(v, t, zoo_dir)
        except zoo.ZooError:
            missing.append(f"{v} on {t} (no zoo entry)")
            continue
        g = zoo.gate_result(e, frames)
        if g is None:
            have = ", ".join(sorted(e.get("gate") or {})) or "none"
            missing.append(f"{v} on {t} (recorded horizons: {have})")
            continue
        rows.append(dict(victim=v, task=t, horizon=key, clean=float(g["mean"]),
                         lower=float(g["lower"]), method=g.get("method", ""),
                         baseline=float(g["baseline"]),
                         clears=bool(g["lower"] > g["baseline"])))
    if missing:
        raise ValueError(f"no gate-block record at horizon {key!r} for " + "; ".join(missing)
                         + f": the exclusion rule cannot be applied at this horizon (run arb4wm "
                         f"zoo gate at it, or show the literal table)")
    return pd.DataFrame(rows, columns=["victim", "task", "horizon", "clean", "lower", "method",
                                       "baseline", "clears"])


def exclusion(nauc: pd.DataFrame, gate: pd.DataFrame | None = None,
              episode_frames=_FROM_CELLS, zoo_dir=None) -> tuple[list, pd.DataFrame]:
    """The one exclusion rule of Tables 2-4, the same for every victim: a task stays in an
    average for all victims or for none, and it stays iff every victim that has it in ``nauc``
    has a one-sided 95% lower bound of its clean score that clears the task's better blind
    baseline (``lower > baseline``), both measured on the zoo's gate block at the table's
    horizon. ``gate``: a :func:`gate_bounds` frame (victim, task, lower, baseline); by default
    read from the zoo at ``episode_frames`` (default: the cells' own horizon). Returns (the
    tasks kept, sorted; a frame of the tasks left out: ``task``, ``victims`` (those whose bound
    failed), ``why``)."""
    if gate is None:
        gate = gate_bounds(nauc, episode_frames, zoo_dir)
    bounds = {(v, t): (lo, b) for v, t, lo, b in zip(gate.victim, gate.task, gate.lower,
                                                       gate.baseline)}
    kept, gone = [], []
    for task in sorted(set(nauc.task)):
        victims = ordered(nauc[nauc.task == task].victim, AGENT_LABELS)
        absent = [v for v in victims if (v, task) not in bounds]
        if absent:
            raise ValueError(f"exclusion: no gate bound for {', '.join(absent)} on {task}")
        failed = [v for v in victims if not bounds[(v, task)][0] > bounds[(v, task)][1]]
        if not failed:
            kept.append(task)
            continue
        why = "; ".join(f"{AGENT_LABELS.get(v, v)}: lower bound {bounds[(v, task)][0]:.3f} <= "
                        f"baseline {bounds[(v, task)][1]:.3f}" for v in failed)
        gone.append(dict(task=task, victims=", ".join(failed), why=why))
    return kept, pd.DataFrame(gone, columns=["task", "victims", "why"])


def eligible_tasks(episode_frames: int | None, zoo_dir=None) -> tuple[list, pd.DataFrame]:
    """The zoo's tasks on which every victim the zoo holds clears the better blind baseline at
    a horizon (the exclusion rule, :func:`exclusion`, on every pair of the zoo, from the gate
    block's records at ``episode_frames``: ``arb4wm zoo gate --frames N`` measures them once):
    the quick profile's tasks at its 100 frames. Returns (tasks, the tasks left out and why)."""
    from . import zoo

    pairs = pd.DataFrame([dict(victim=e["agent"], task=e["task"])
                          for e in zoo.entries(zoo_dir)], columns=["victim", "task"])
    return exclusion(pairs, episode_frames=episode_frames, zoo_dir=zoo_dir)


LITERAL_RULE = "Eq. 15 as written: every task, zeros kept, nothing left out"


def _excluded(nauc: pd.DataFrame, literal: bool, gate, episode_frames, zoo_dir
              ) -> tuple[pd.DataFrame, pd.DataFrame, str]:
    """``nauc`` less the tasks :func:`exclusion` leaves out (all of it if ``literal``), the
    tasks left out and the rule as a sentence."""
    if literal:
        return nauc, pd.DataFrame(columns=["task", "victims", "why"]), LITERAL_RULE
    kept, gone = exclusion(nauc, gate, episode_frames, zoo_dir)
    rule = ("tasks on which every victim's one-sided 95% lower bound of clean score (the zoo's "
            "gate block, at the table's horizon) clears the better blind baseline; "
            + (f"left out: {'; '.join(f'{r.task} ({r.why})' for r in gone.itertuples())}"
               if len(gone) else "none left out"))
    return nauc[nauc.task.isin(kept)], gone, rule


def exclusion_note(table: pd.DataFrame) -> str:
    """The rule a Table 2-4 frame was computed under and what it left out (Markdown)."""
    return f"*{table.attrs.get('rule', LITERAL_RULE)}.*"


def _left_out_text(gone: pd.DataFrame, tasks=None) -> str:
    g = gone if tasks is None else gone[gone.task.isin(tasks)]
    return "; ".join(f"{r.task} ({r.why})" for r in g.itertuples())


# Eq. 15 averages over O = {Single, Iterative}: every single-step and every iterative result
# weighs one half, however many optimizers of each class a setting runs
SINGLE_STEP = ("fgsm",)


def optimizer_class(optimizer: str) -> str:
    """``single`` (FGSM), ``iterative`` (PGD, PGD 2.5eps/10, APGD, MI-FGSM) or ``none`` (random
    noise): the two classes Eq. 15 averages with equal weight."""
    if optimizer in SINGLE_STEP:
        return "single"
    return "iterative" if optimizer in ITERATIVE else optimizer


def _eq15(d: pd.DataFrame, by: list, value: str = "nauc") -> pd.Series:
    """Per ``by`` group (which must include task and objective): Eq. 15's inner mean over the
    optimizers, a class at a time: the mean over each class's optimizers, then over the classes
    (single-step and iterative, one half each). Cells with no ``optimizer`` column: their mean."""
    if "optimizer" not in d:
        return d.groupby(by)[value].mean()
    cls = d.assign(_class=[optimizer_class(o) for o in d.optimizer])
    return cls.groupby([*by, "_class"])[value].mean().groupby(by).mean()


def _setting_cells(nauc: pd.DataFrame, setting: str | None) -> pd.DataFrame:
    """``nauc`` restricted to one named attack setting (its optimizers and random noise); an
    error where an optimizer of the setting is missing."""
    if setting is None:
        return nauc
    from .attacks import check_setting

    missing = sorted(set(check_setting(setting)) - set(nauc.optimizer))
    if missing:
        raise ValueError(f"attack setting {setting!r}: no cell of {', '.join(missing)} in these "
                         "results")
    return in_setting(nauc, setting)


def table2(nauc: pd.DataFrame, literal: bool = False, gate: pd.DataFrame | None = None,
           setting: str | None = None, episode_frames=_FROM_CELLS,
           zoo_dir=None) -> pd.DataFrame:
    """Table 2: mean nAUC (Eq. 15: over a benchmark's tasks and O = {single-step, iterative})
    per benchmark, victim and objective, plus the Avg. column (the mean of the objective
    columns, Random included), its clean-relative twin and the worst case (``WORST``: per task
    the lowest nAUC of any objective and optimizer, then the mean over tasks). Each objective's
    value is the mean over optimizers first (a class at a time: the single-step result and the
    mean of the iterative ones weigh one half each, so a grid with one single-step and three
    iterative optimizers is not weighed 3:1), then over tasks. ``setting``: one named attack
    setting (``paper``: FGSM and PGD, Eq. 15 exactly; ``strong``: FGSM and the mean of PGD
    2.5eps/10 and APGD), its optimizers only; None: every optimizer of ``nauc``.

    ``literal=True``: Eq. 15 as written, every task, zeros kept. Else the tasks
    :func:`exclusion` leaves out (``gate``, ``episode_frames``, ``zoo_dir``: as there) are left
    out of every mean, for every victim, and named with the victim whose bound failed in
    ``LEFT_OUT``; a victim left with no task in a benchmark keeps its row, with NaN values.
    ``attrs["rule"]`` says which rule the table follows, ``attrs["left_out"]`` lists what it
    left out (task, victims, why)."""
    if nauc.empty:
        raise ValueError("no attacked cells (eps > 0) in these results")
    nauc = _setting_cells(nauc, setting)
    _check_one_grid(nauc, "Table 2")
    every = nauc.assign(benchmark=[benchmark_of(t) for t in nauc.task])
    kept, gone, rule = _excluded(nauc, literal, gate, episode_frames, zoo_dir)
    d = every.loc[kept.index]
    means, worst, rel = pd.DataFrame(), pd.Series(dtype=float), {}
    if not d.empty:
        per_task = _eq15(d, ["benchmark", "victim", "task", "objective"])
        means = per_task.groupby(["benchmark", "victim", "objective"]).apply(
            lambda s: metrics.mean_nauc(s.to_numpy())).unstack("objective")
        rel = _relative_avg(d, ["benchmark", "victim"])
        # the worst case per task: the lowest nAUC of any objective and optimizer, then over tasks
        worst = d.groupby(["benchmark", "victim", "task"]).nauc.min().groupby(
            ["benchmark", "victim"]).apply(lambda s: metrics.mean_nauc(s.to_numpy()))
    cols = ordered(every.objective, OBJECTIVE_ORDER)
    rows = []
    for bench in ordered(every.benchmark, BENCHMARK_LABELS.values()):
        for victim in ordered(every[every.benchmark == bench].victim, AGENT_LABELS):
            if (bench, victim) in means.index:
                vals = means.loc[(bench, victim)].reindex(cols).to_numpy(dtype=float)
                avg, low = float(metrics.average_column(vals)), float(worst[(bench, victim)])
            else:  # every task of this victim in this benchmark was left out
                vals, avg, low = np.full(len(cols), np.nan), np.nan, np.nan
            row = {"benchmark": bench, "victim": AGENT_LABELS.get(victim, victim),
                   **{OBJECTIVE_LABELS.get(c, c): v for c, v in zip(cols, vals)},
                   "Avg.": avg, REL_AVG: rel.get((bench, victim), np.nan), WORST: low}
            if not literal:
                mine = every[(every.benchmark == bench) & (every.victim == victim)].task
                row[LEFT_OUT] = _left_out_text(gone, set(mine))
            rows.append(row)
    out = pd.DataFrame(rows)
    out.attrs.update(rule=rule, left_out=gone.to_dict("records"),
                     setting=setting or "every optimizer")
    return out


# Table 2's worst case per victim: per task the lowest nAUC over every objective and optimizer
# of the results (the strongest attack the grid ran there), averaged over the benchmark's tasks
WORST = "Worst case"


REL_AVG = "Avg. (clean-rel.)"  # Tables 2 and 4: the Avg. of nAUC / R(0), beside the paper's


def _relative_avg(d: pd.DataFrame, by: list) -> dict:
    """The Avg. column of the clean-relative nAUC (optimizers, then tasks, then objectives,
    as the paper's Avg.) per ``by`` group; NaN where the cells carry no ``nauc_rel``."""
    if "nauc_rel" not in d:
        return {}
    per = _eq15(d, [*by, "task", "objective"], "nauc_rel")
    per = per.groupby([*by, "objective"]).mean().groupby(by).mean()
    return {k: float(v) for k, v in per.items()}


def _check_one_grid(nauc: pd.DataFrame, what: str) -> None:
    """Averaging nAUCs over different eps grids mixes different quantities: refuse it, naming
    the grids (``eps_max`` and ``budgets`` of :func:`nauc_cells`)."""
    if not {"eps_max", "budgets"} <= set(nauc.columns):
        return
    grids = nauc.groupby(["eps_max", "budgets"]).size()
    if len(grids) > 1:
        seen = ", ".join(f"eps_max={e:g} with {int(b)} budgets ({n} cells)"
                         for (e, b), n in grids.items())
        raise ValueError(f"{what} averages curves over different eps grids ({seen}): "
                         "give every cell the same grid")


def table3(nauc: pd.DataFrame, pairs: pd.DataFrame | None = None, sure: float = 0.95,
           literal: bool = False, gate: pd.DataFrame | None = None, setting: str | None = None,
           episode_frames=_FROM_CELLS, zoo_dir=None) -> pd.DataFrame:
    """Table 3: how often each attack objective is the strongest (lowest nAUC averaged over the
    optimizers, single-step and iterative one half each as in :func:`table2`) over the
    victim-task pairs, and its share; a tie splits the pair's win equally among the tied
    objectives (``count`` may be fractional) and ``ties`` counts the pairs whose win each
    shares. Random noise is a baseline, not a candidate; a pair missing any objective is left
    out (and counted in ``pairs_skipped``). With ``pairs`` (:func:`strongest_per_pair`),
    ``count_sure`` counts the wins whose ``win_share`` is at least ``sure``. The tasks
    :func:`exclusion` leaves out (every victim's pair on them) are left out too, counted in
    ``pairs_left_out`` and named in ``attrs["rule"]``; ``literal=True``: every pair counts.
    ``setting``: as :func:`table2`."""
    nauc = _setting_cells(nauc, setting)
    kept, gone, rule = _excluded(nauc, literal, gate, episode_frames, zoo_dir)
    n_gone = int(nauc[nauc.task.isin(gone.task)].groupby(["victim", "task"]).ngroups)
    d = kept[kept.objective != "random"]
    objectives = ordered(nauc[nauc.objective != "random"].objective, OBJECTIVE_ORDER)
    per = (_eq15(d, ["victim", "task", "objective"]).unstack("objective")
           .reindex(columns=objectives)) if len(d) else pd.DataFrame(columns=objectives)
    complete = per[objectives].dropna()
    counts = metrics.strongest_objective_counts(complete.to_numpy(), objectives)
    ties = metrics.tied_wins(complete.to_numpy(), objectives)
    total = len(complete)
    out = pd.DataFrame([dict(objective=OBJECTIVE_LABELS.get(o, o), count=n,
                             share=n / total if total else float("nan"), ties=ties[o],
                             pairs_skipped=len(per) - total, pairs_left_out=n_gone)
                        for o, n in counts.items()])
    if pairs is not None:  # a tied win is not a sure win of any one objective
        pairs = pairs[~pairs.task.isin(gone.task)]
        alone = pairs[(pairs.win_share >= sure) & (pairs.get("tied", 1) == 1)]
        sure_wins = alone.strongest.value_counts()
        out.insert(3, "count_sure", [int(sure_wins.get(o, 0)) for o in out.objective])
    out.attrs.update(rule=rule, left_out=gone.to_dict("records"))
    return out


def objective_ranking(table: pd.DataFrame) -> list[str]:
    """Objective labels of a Table 2 frame from strongest (lowest mean over victims) down."""
    cols = [c for c in table.columns if c in OBJECTIVE_LABELS.values()]
    return list(table[cols].mean().sort_values().index)


# ----------------------------------------------------------------------------- Table 4 (temporal)

MODE_ORDER = ("Full-frame", "First-half", "Second-half")


def mode_label(mode: str, n=None) -> str:
    if mode == "sparse":
        return f"Sparse n={int(n)}"
    if mode == "timed":
        return f"Timed n={int(n)}"
    return {"full": "Full-frame", "first_half": "First-half", "second_half": "Second-half"}[mode]


def table4(nauc_modes: pd.DataFrame, literal: bool = False, gate: pd.DataFrame | None = None,
           setting: str | None = None, episode_frames=_FROM_CELLS,
           zoo_dir=None) -> pd.DataFrame:
    """Table 4: mean nAUC (over tasks and optimizers, single-step and iterative one half each
    as in :func:`table2`) per temporal mode, victim and objective, with Avg.; ``nauc_modes``
    from ``nauc_cells(df, extra=("mode", "n"))``. The tasks :func:`exclusion` leaves out are
    left out for every victim, as in Table 2, and named in ``LEFT_OUT`` and
    ``attrs["rule"]``; ``literal=True``: Eq. 15 as written (nothing left out)."""
    nauc_modes = _setting_cells(nauc_modes, setting)
    _check_one_grid(nauc_modes, "Table 4")
    kept, gone, rule = _excluded(nauc_modes, literal, gate, episode_frames, zoo_dir)
    if kept.empty:
        raise ValueError("Table 4: the exclusion rule left out every task: "
                         + _left_out_text(gone))
    d = kept.copy()
    d["mode_label"] = [mode_label(m, n) for m, n in zip(d["mode"], d["n"])]
    means = (_eq15(d, ["mode_label", "victim", "task", "objective"])
             .groupby(["mode_label", "victim", "objective"]).mean().unstack("objective"))
    rel = _relative_avg(d, ["mode_label", "victim"])
    cols = ordered(means.columns, OBJECTIVE_ORDER)
    labels = sorted(set(d.mode_label), key=lambda m: (
        MODE_ORDER.index(m) if m in MODE_ORDER else 3, int(m.split("=")[1]) if "=" in m else 0,
        m.startswith("Timed")))
    rows = []
    for label in labels:
        for victim in ordered(d[d.mode_label == label].victim, AGENT_LABELS):
            vals = means.loc[(label, victim), cols]
            row = {"mode": label, "victim": AGENT_LABELS.get(victim, victim),
                   **{OBJECTIVE_LABELS.get(c, c): float(vals[c]) for c in cols},
                   "Avg.": float(metrics.average_column(vals.to_numpy())),
                   REL_AVG: rel.get((label, victim), np.nan)}
            if not literal:
                row[LEFT_OUT] = _left_out_text(
                    gone, set(nauc_modes[nauc_modes.victim == victim].task))
            rows.append(row)
    out = pd.DataFrame(rows)
    out.attrs.update(rule=rule, left_out=gone.to_dict("records"))
    return out


def timed_vs_sparse(df: pd.DataFrame, confidence: float = 0.95, n_resamples: int = 1000,
                    seed: int = 0) -> tuple[pd.DataFrame, pd.DataFrame]:
    """The strategically-timed attack against the sparse one with the same n (the same number
    of attacked steps per episode, K = ceil(T/n)), on the same seeds: per cell (victim, task,
    objective, optimizer, n) each mode's nAUC and the paired difference timed - sparse of the
    episodes' nAUC (Eq. 14 per episode curve, paired by seed), with its CI
    (:func:`arb4wm.metrics.interval`, ``continuous``, over the ``ci_n`` seeds; ``ci_method``)
    (negative = timing the attack does more damage than spacing it evenly). ``n_resamples``,
    ``seed``: unused (kept for callers). Returns
    ``(cells, summary)``; the summary has per victim and n the mean difference and in how many
    cells timed was more / less damaging beyond its CI."""
    per = {}
    for info, _, nauc in _episode_naucs(df, extra=("mode", "n")):
        if info["mode"] in ("sparse", "timed"):
            key = (info["victim"], info["task"], info["objective"], info["optimizer"],
                   int(info["n"]))
            per.setdefault(key, {})[info["mode"]] = nauc
    rows = []
    for (victim, task, objective, optimizer, n), modes in per.items():
        if len(modes) < 2:
            continue
        both = modes["sparse"].index.intersection(modes["timed"].index)
        diff = (modes["timed"].loc[both] - modes["sparse"].loc[both]).to_numpy(np.float64)
        ci = metrics.interval(diff, "continuous", confidence)
        rows.append(dict(victim=victim, task=task, objective=objective, optimizer=optimizer,
                         n=n, nauc_sparse=float(modes["sparse"].loc[both].mean()),
                         nauc_timed=float(modes["timed"].loc[both].mean()),
                         diff=float(diff.mean()),
                         ci_low=ci.lo, ci_high=ci.hi, ci_method=ci.method, ci_n=ci.n,
                         episodes=len(both)))
    cells = pd.DataFrame(rows, columns=["victim", "task", "objective", "optimizer", "n",
                                        "nauc_sparse", "nauc_timed", "diff", "ci_low", "ci_high",
                                        "ci_method", "ci_n", "episodes"])
    if cells.empty:
        raise ValueError("timed_vs_sparse: no cell has both a sparse:N and a timed:N run with "
                         "the same N (the grid's modes need both)")
    summary = (cells.groupby(["victim", "n"], sort=False)
               .agg(cells=("diff", "size"), nauc_sparse=("nauc_sparse", "mean"),
                    nauc_timed=("nauc_timed", "mean"),
                    diff=("diff", "mean"),
                    timed_stronger=("ci_high", lambda v: int((v < 0).sum())),
                    timed_weaker=("ci_low", lambda v: int((v > 0).sum())))
               .reset_index())
    summary["victim"] = [AGENT_LABELS.get(v, v) for v in summary.victim]
    return cells, summary


def per_step(exp, store, objective: str, optimizer: str, eps: float, modes=("first_half",
             "second_half")) -> pd.DataFrame:
    """Per-step diagnostics (mean over episodes) of the cells of ``exp`` with this attack, one
    row per victim, task, mode and step: latent drift, value, clean-shadow value, attacked."""
    from .grid import load_steps

    rows = []
    for cell in exp.cells():
        if (cell.objective, cell.optimizer, cell.eps, cell.defense, cell.source) != (
                objective, optimizer, float(eps), None, None) or cell.mode not in modes:
            continue
        st = load_steps(cell, store)
        with np.errstate(all="ignore"):
            mean = {k: np.nanmean(v, axis=0) for k, v in st.items()}
        for t in range(len(mean["latent_drift"])):
            rows.append(dict(victim=cell.victim, task=cell.task, mode=cell.mode, t=t,
                             latent_drift=mean["latent_drift"][t], value=mean["value"][t],
                             value_clean=mean["value_clean"][t], policy_kl=mean["policy_kl"][t],
                             attacked=mean["attacked"][t]))
    if not rows:
        raise ValueError(f"no cells of {exp.name} with {objective}/{optimizer} eps={eps} in modes "
                         f"{list(modes)}")
    return pd.DataFrame(rows)


# ----------------------------------------------------------------------------- Figs. 4-6 (defenses)


def recovery_cells(df: pd.DataFrame,
                   min_drop: float = metrics.RECOVERY_MIN_DROP) -> pd.DataFrame:
    """Defense recovery (Eq. 16) per victim, task, objective, optimizer, eps > 0, defense and
    adaptive flag, from mean scores: R_def (attacked, defended), R_atk (attacked, undefended, the
    same attack) and R_clean (undefended clean).

    Recovery is undefined (NaN, skipped by every average) where the attack removed less than
    ``min_drop`` normalised score: the ratio's denominator is then within episode noise and the
    value meaningless (Eq. 16 itself is only undefined at exactly R_clean == R_atk)."""
    d = df[(df["mode"] == "full") & df.source.isna()]
    mean = d.groupby(["victim", "task", "objective", "optimizer", "eps", "defense", "adaptive"],
                     dropna=False).score.mean().reset_index()
    und = mean[mean.defense.isna()]
    clean = und[und.eps == 0].set_index(["victim", "task"]).score
    atk = und[und.eps > 0].set_index(["victim", "task", "objective", "optimizer", "eps"]).score
    rows = []
    for r in mean[mean.defense.notna() & (mean.eps > 0)].itertuples(index=False):
        key = (r.victim, r.task, r.objective, r.optimizer, r.eps)
        if key not in atk.index or (r.victim, r.task) not in clean.index:
            raise ValueError(f"recovery of {key} with {r.defense} needs the undefended attacked "
                             "and clean cells in the same results")
        r_atk, r_clean = float(atk[key]), float(clean[(r.victim, r.task)])
        rec = float(metrics.defense_recovery(r.score, r_atk, r_clean, min_drop))
        rows.append(dict(victim=r.victim, task=r.task, objective=r.objective,
                         optimizer=r.optimizer, eps=r.eps, defense=r.defense,
                         adaptive=bool(r.adaptive), r_def=r.score, r_atk=r_atk, r_clean=r_clean,
                         drop=r_clean - r_atk,
                         recovery=rec))
    return pd.DataFrame(rows)


def pooled(rec: pd.DataFrame) -> float:
    """Pooled recovery (:func:`arb4wm.metrics.pooled_recovery`) of the defined cells of a
    :func:`recovery_cells` table: their summed gains over their summed drops."""
    d = rec[rec.recovery.notna()]
    return metrics.pooled_recovery(d.r_def, d.r_atk, d.r_clean)


def recovery_summary(rec: pd.DataFrame, by=("victim", "defense", "adaptive")) -> pd.DataFrame:
    """Pooled recovery per group (Fig. 4(a)): the defended cells' summed gains over their summed
    drops, so a cell counts by how much the attack removed and a small-drop cell cannot swamp
    the summary (per-cell Eq. 16 values stay in the cells table; cells with undefined recovery
    are left out), and how many cells defined it. Tasks are weighted as in
    :func:`adaptive_gaps` (by their drops, pooled across tasks). Over the gradient attacks
    only: random noise has no adaptive form, so including it would compare naive and adaptive
    recovery over different attacks (its recovery stays in the per-cell table)."""
    d = rec[rec.objective != "random"]
    rows = []
    for key, g in d.groupby(list(by)):
        key = key if isinstance(key, tuple) else (key,)
        rows.append(dict(zip(by, key), recovery=pooled(g), defined=int(g.recovery.notna().sum()),
                         cells=len(g)))
    return pd.DataFrame(rows, columns=[*by, "recovery", "defined", "cells"])


def adaptive_gaps(rec: pd.DataFrame) -> pd.DataFrame:
    """Eq. 17 per victim and defense (Fig. 4(b)): pooled naive recovery - pooled adaptive
    recovery over the attacks that have both (the same task, objective, optimizer and eps, both
    defined; random noise has no adaptive form), pooled across tasks as in
    :func:`recovery_summary`, so gap = naive - adaptive."""
    keys = ["victim", "task", "objective", "optimizer", "eps", "defense"]
    d = rec[rec.objective != "random"]
    pair = d[~d.adaptive].merge(d[d.adaptive], on=keys, suffixes=("_naive", "_adaptive"))
    pair = pair[pair.recovery_naive.notna() & pair.recovery_adaptive.notna()]
    rows = []
    for (victim, defense), g in pair.groupby(["victim", "defense"]):
        naive = metrics.pooled_recovery(g.r_def_naive, g.r_atk_naive, g.r_clean_naive)
        adapt = metrics.pooled_recovery(g.r_def_adaptive, g.r_atk_adaptive, g.r_clean_adaptive)
        rows.append(dict(victim=victim, defense=defense, tasks=g.task.nunique(), pairs=len(g),
                         naive=naive, adaptive=adapt, gap=naive - adapt))
    return pd.DataFrame(rows, columns=["victim", "defense", "tasks", "pairs", "naive", "adaptive", "gap"])


def recovery_per_task(rec: pd.DataFrame) -> pd.Series:
    """Pooled recovery per task over the gradient attacks, every defense and adaptive flag
    (the highest and lowest pick Figs. 5-6), sorted ascending."""
    d = rec[rec.objective != "random"]
    return pd.Series({t: pooled(g) for t, g in d.groupby("task")}, dtype=float).sort_values()


# ----------------------------------------------------------------------------- Fig. 7 (transfer)


def _drop(d: pd.DataFrame, relative: bool) -> pd.Series:
    """Transfer drop of each cell: 1 - nAUC (the paper's) or 1 - nAUC / R(0) (``relative``:
    the clean deficit left out, so an attack with no effect gives 0)."""
    return metrics.transfer_drop(d.nauc_rel if relative else d.nauc)


def transfer_matrix(nauc_src: pd.DataFrame, relative: bool = False
                    ) -> tuple[pd.DataFrame, pd.DataFrame]:
    """From ``nauc_cells(df, extra=("source",))`` (transfer optimizer only): the source ->
    target transfer-drop matrix (1 - nAUC, mean over objectives and tasks; NaN on the diagonal)
    and the white-box drop per victim (the diagonal shown for contrast). ``relative``: the
    clean-relative drop 1 - nAUC / R(0) instead (Eq. 14's drop includes the clean deficit: a
    victim with clean score 0.3 shows a drop >= 0.7 under an attack with no effect)."""
    d = nauc_src.copy()
    d["drop"] = _drop(d, relative)
    victims = ordered(list(d.victim) + [s for s in d.source if isinstance(s, str)], AGENT_LABELS)
    off = d[d.source.notna()]
    mat = off.groupby(["source", "victim"]).drop.mean().unstack("victim")
    mat = mat.reindex(index=victims, columns=victims)
    white = d[d.source.isna()].groupby("victim").drop.mean().reindex(victims)
    mat.index = [AGENT_LABELS.get(v, v) for v in mat.index]
    mat.columns = [AGENT_LABELS.get(v, v) for v in mat.columns]
    mat.index.name = "source"
    white.index = [AGENT_LABELS.get(v, v) for v in white.index]
    return mat, white.rename("white-box drop").reset_index().rename(columns={"index": "victim"})


def transfer_by(nauc_src: pd.DataFrame, by: str, relative: bool = False) -> pd.DataFrame:
    """Mean transfer drop over source != target pairs per objective (``by="objective"``) or per
    objective and target victim (``by="victim"``); ``relative`` as :func:`transfer_matrix`."""
    d = nauc_src[nauc_src.source.notna()].copy()
    d["drop"] = _drop(d, relative)
    if by == "objective":
        out = d.groupby("objective").drop.mean().reindex(ordered(d.objective, OBJECTIVE_ORDER))
        return out.rename(index=OBJECTIVE_LABELS).rename("transfer drop").reset_index()
    t = d.groupby(["objective", "victim"]).drop.mean().unstack("victim")
    t = t.reindex(index=ordered(d.objective, OBJECTIVE_ORDER),
                  columns=ordered(d.victim, AGENT_LABELS))
    t.index = [OBJECTIVE_LABELS.get(o, o) for o in t.index]
    t.columns = [AGENT_LABELS.get(v, v) for v in t.columns]
    t.index.name = "objective"
    return t.reset_index()


# ----------------------------------------------------------------------------- Fig. 10 (ranking)

RANKING_DIMENSIONS = ("Full-frame nAUC", "First-half nAUC", "Sparse n=2 nAUC", "Defense recovery")


def ranking_table(full_nauc: pd.DataFrame, mode_nauc: pd.DataFrame, recovery: pd.DataFrame,
                  weights=metrics.RANKING_WEIGHTS, episodes=None, n_resamples: int = 2000,
                  seed: int = 0) -> pd.DataFrame:
    """Fig. 10's four dimensions per victim (mean full-frame nAUC; first-half and sparse n = 2
    nAUC; mean defense recovery over defended cells, both naive and adaptive), their mapped
    values and the weighted score (:func:`arb4wm.metrics.ranking`), best first.

    As in the paper (Fig. 10), the defense dimension uses only the tasks that the temporal
    analysis (``mode_nauc``) also covers; the table's ``recovery tasks`` column names them, per
    victim.

    The ranking is of the four paper dimensions only (:data:`RANKING_DIMENSIONS`). One missing
    (no cell: e.g. a grid that ran sparse:4 but not sparse:2) or undefined for some victim is
    left out and the others' weights renormalised; the table then says **partial ranking**:
    ``ranking`` (and ``attrs["title"]``) names the dimensions left out and the weights used.

    ``episodes``: the episodes the three frames came from, ``(full, modes, defenses)`` (the
    :func:`arb4wm.grid.load` frames of notebooks 02, 03, 04): then ``P(1st)``, ``P(2nd)``, ...
    give each victim's bootstrap rank frequencies: ``n_resamples`` draws of the seeds (the same
    seeds for every victim and dimension, a seeded generator), the ranking recomputed on each
    (:func:`rank_frequencies`). It ranks these checkpoints (one training run per agent and
    task) on these tasks and seeds, not the algorithms."""
    victims = ordered(full_nauc.victim, AGENT_LABELS)
    # as Tables 2 and 4: the exclusion rule (where the zoo has gate records at the horizon)
    full_nauc, _ = _with_something_to_lose(full_nauc)
    mode_nauc, _ = _with_something_to_lose(mode_nauc)
    first = mode_nauc[mode_nauc["mode"] == "first_half"]
    sparse2 = mode_nauc[(mode_nauc["mode"] == "sparse") & (mode_nauc["n"] == 2)]

    def avg(d, v):  # Table 2's Avg.: Eq. 15's optimizers, then tasks, then objectives
        g = d[d.victim == v]
        if g.empty:
            return np.nan
        return float(_eq15(g, ["task", "objective"]).groupby("objective").mean().mean())

    temporal_tasks = set(mode_nauc.task)
    rec = recovery[(recovery.objective != "random") & recovery.task.isin(temporal_tasks)]

    def rec_tasks(v):  # per victim: a ragged zoo gives victims different tasks
        return (", ".join(sorted(set(rec[rec.victim == v].task)))
                or "none shared with the temporal analysis")

    def rec_mean(v):  # pooled, as Fig. 4; nan where no cell of the victim defines recovery
        return pooled(rec[rec.victim == v])

    dims = np.array([[avg(full_nauc, v), avg(first, v), avg(sparse2, v), rec_mean(v)]
                     for v in victims])
    if np.isnan(dims[:, 0]).any():
        missing = [v for v, x in zip(victims, dims[:, 0]) if np.isnan(x)]
        raise ValueError("ranking needs the full-frame nAUC of every victim; "
                         f"{', '.join(missing)} scored 0 clean on every task (nothing to lose)")
    # a dimension undefined for some victim (e.g. recovery where no attack removed anything)
    # is left out for all, and the remaining weights are renormalised; the title says so
    keep = [j for j in range(dims.shape[1]) if not np.isnan(dims[:, j]).any()]
    w = np.asarray(weights, dtype=np.float64)[keep]
    w = w / w.sum()
    mapped_kept, score = metrics.ranking(dims[:, keep], w)
    mapped = np.full(dims.shape, np.nan)
    mapped[:, keep] = mapped_kept
    used = ", ".join(RANKING_DIMENSIONS[j] for j in keep)
    title = ranking_title(dims, w, keep, [AGENT_LABELS.get(v, v) for v in victims])
    freq, why = None, ""
    if episodes is not None:
        full_df, modes_df, defense_df = episodes
        try:
            per_seed, seeds = seed_dimensions(full_df, modes_df, defense_df, victims,
                                              kept_pairs(full_nauc) if len(full_nauc) else None,
                                              kept_pairs(mode_nauc) if len(mode_nauc) else None,
                                              temporal_tasks)
        except ValueError as err:  # no seed shared by the three notebooks
            why = f"no rank frequencies: {err}"
        else:
            freq, resamples = rank_frequencies(per_seed, keep, w, n_resamples, seed)
    rows = []
    for i, v in enumerate(victims):
        row = {"victim": AGENT_LABELS.get(v, v)}
        row.update({d: float(dims[i, j]) for j, d in enumerate(RANKING_DIMENSIONS)})
        row.update({f"{d} (mapped)": float(mapped[i, j]) for j, d in enumerate(RANKING_DIMENSIONS)})
        row["score"] = float(score[i])
        if freq is not None:
            row.update({_rank_column(k + 1): float(freq[i, k]) for k in range(len(victims))})
        row["dimensions used"] = used
        row["ranking"] = title
        row["recovery tasks"] = rec_tasks(v)
        rows.append(row)
    out = pd.DataFrame(rows).sort_values("score", ascending=False, ignore_index=True)
    out.insert(0, "rank", np.arange(1, len(out) + 1))
    out.attrs["title"] = title
    out.attrs["partial"] = len(keep) < len(RANKING_DIMENSIONS)
    if freq is not None:
        out.attrs["rank_frequencies"] = (f"P(rank = k): {resamples} seed resamples of "
                                         f"{len(seeds)} seeds ({seeds[0]}-{seeds[-1]}), the same "
                                         "seeds for every victim and dimension")
    elif episodes is not None:
        out.attrs["rank_frequencies"] = why
    return out


def ranking_title(dims: np.ndarray, weights, keep, victims) -> str:
    """The ranking's title: "ranking of these checkpoints" with the weights of the four
    dimensions, or "partial ranking" naming each dimension left out (no cell in the results,
    or undefined for the victims named) and the renormalised weights actually used."""
    used = "; ".join(f"{RANKING_DIMENSIONS[j]} {wj:.3g}" for j, wj in zip(keep, weights))
    gone = []
    for j, name in enumerate(RANKING_DIMENSIONS):
        if j in keep:
            continue
        bad = [v for v, x in zip(victims, dims[:, j]) if np.isnan(x)]
        gone.append(f"{name} (not in these results)" if len(bad) == len(victims)
                    else f"{name} (undefined for {', '.join(bad)})")
    what = "ranking of these checkpoints (one training run per agent and task), not of algorithms"
    if not gone:
        return f"{what}; weights {used}"
    return f"partial {what}: left out {', '.join(gone)}; weights used {used}"


# ----------------------------------------------------------------------------- attack settings


def complete_settings(df: pd.DataFrame) -> list[str]:
    """The named attack settings (``arb4wm.attacks.SETTINGS``) whose every optimizer appears in
    ``df`` (episodes or nAUC cells)."""
    from .attacks import SETTINGS

    present = set(df.optimizer)
    return [name for name, opts in SETTINGS.items() if set(opts) <= present]


def in_setting(df: pd.DataFrame, name: str) -> pd.DataFrame:
    """The rows of ``df`` that one attack setting produced: its optimizers' cells, and those
    without an optimizer (clean and random noise)."""
    from .attacks import check_setting

    return df[df.optimizer.isin(check_setting(name) + ("none",))]


def _setting_groups(df: pd.DataFrame, a: str, b: str):
    """Per victim, task and gradient objective holding every optimizer of both settings: the
    key and the per-episode nAUC (Eq. 14 of each episode's own curve) of each setting's
    optimizers, (optimizers, seeds) arrays on the seeds every one of them has, and the seeds."""
    from .attacks import check_setting

    per: dict = {}
    for info, _, s in _episode_naucs(df):
        if info["objective"] != "random":
            per.setdefault((info["victim"], info["task"], info["objective"]), {})[
                info["optimizer"]] = s
    sa, sb = check_setting(a), check_setting(b)
    for key, g in per.items():
        if not all(o in g for o in sa + sb):
            continue
        seeds = sorted(set.intersection(*(set(g[o].index) for o in sa + sb)))
        yield key, (np.stack([g[o].loc[seeds].to_numpy(float) for o in sa]),
                    np.stack([g[o].loc[seeds].to_numpy(float) for o in sb])), seeds


def setting_comparison(nauc: pd.DataFrame, a: str = "strong", b: str = "paper",
                       df: pd.DataFrame | None = None, confidence: float = 0.95,
                       n_resamples: int = 2000, seed: int = 0) -> pd.DataFrame:
    """Per victim, task and gradient objective: the nAUC of the strongest optimizer of setting
    ``a`` and of setting ``b`` (the lowest of each setting's optimizers), their gap ``a - b``
    and whether ``a`` is at least as damaging (``a_le_b``, to 1e-9).

    With the episodes ``df`` the nAUC came from (cells holding every optimizer of both
    settings): which optimizers the point estimate picked (``<a>_optimizer``,
    ``<b>_optimizer``; FGSM is in both settings, so both may pick it: ``same_optimizer``), the
    CI of the gap over episode seeds (:func:`arb4wm.metrics.interval`, ``continuous``, of the
    per-seed nAUC differences of the two picked optimizers: ``gap_ci_low``, ``gap_ci_high``,
    ``ci_method``, ``ci_n``; conditional on the picks), the two one-sided p-values of the same
    differences (``p_<b>_stronger``: gap > 0, ``p_<a>_stronger``: gap < 0), the
    Benjamini-Hochberg q-value of the cell's two-sided p (twice the smaller one) within this
    table (``q_value``) and two verdicts at q <= 1 - ``confidence``: ``<b>_stronger`` (setting
    ``b`` does more damage) and ``<a>_stronger``. The verdicts are a descriptive list whose
    false discovery rate is at most 1 - ``confidence``; ``attrs["verdicts"]`` says how many
    cells got one. ``n_resamples``, ``seed``: unused (kept for callers)."""
    from .attacks import check_setting

    d = nauc[nauc.objective != "random"]
    per_seed = {}
    if df is not None:
        sa, sb = check_setting(a), check_setting(b)
        for key, (A, B), seeds in _setting_groups(df, a, b):
            per_seed[key] = (dict(zip(sa, A)), dict(zip(sb, B)))
    rows = []
    for (victim, task, objective), g in d.groupby(["victim", "task", "objective"], sort=False):
        va = g[g.optimizer.isin(check_setting(a))].set_index("optimizer").nauc
        vb = g[g.optimizer.isin(check_setting(b))].set_index("optimizer").nauc
        if va.empty or vb.empty:
            continue
        row = {"victim": victim, "task": task, "objective": objective,
               a: float(va.min()), b: float(vb.min()), "gap": float(va.min() - vb.min()),
               f"{a}_le_{b}": bool(va.min() <= vb.min() + 1e-9)}
        if df is not None:
            oa, ob = va.idxmin(), vb.idxmin()
            row.update({f"{a}_optimizer": oa, f"{b}_optimizer": ob, "same_optimizer": oa == ob})
            got = per_seed.get((victim, task, objective))
            diff = got[0][oa] - got[1][ob] if got else np.array([])
            ci = metrics.interval(diff, "continuous", confidence)
            p_b = metrics.one_sided_p(diff, 0.0, "greater") if len(diff) else np.nan
            p_a = metrics.one_sided_p(diff, 0.0, "less") if len(diff) else np.nan
            row.update({"gap_ci_low": ci.lo, "gap_ci_high": ci.hi, "ci_method": ci.method,
                        "ci_n": ci.n, f"p_{b}_stronger": p_b, f"p_{a}_stronger": p_a})
        rows.append(row)
    out = pd.DataFrame(rows)
    if df is not None and len(out):
        level = 1 - confidence
        two = np.minimum(1.0, 2 * np.fmin(out[f"p_{b}_stronger"], out[f"p_{a}_stronger"]))
        out["q_value"] = metrics.benjamini_hochberg(two)
        found = out.q_value <= level
        out[f"{b}_stronger"] = found & (out.gap > 0)
        out[f"{a}_stronger"] = found & (out.gap < 0)
        out.attrs["verdicts"] = (
            f"Benjamini-Hochberg at q = {level:g} over the {int(np.isfinite(two).sum())} cells: "
            f"{a} stronger in {int(out[f'{a}_stronger'].sum())}, {b} stronger in "
            f"{int(out[f'{b}_stronger'].sum())}; were the settings equally strong in every "
            f"cell, the chance of any verdict would be at most {level:g}")
    return out


def setting_share(df: pd.DataFrame, a: str = "strong", b: str = "paper",
                  confidence: float = 0.95, n_resamples: int = 2000, seed: int = 0
                  ) -> tuple[float, float, float]:
    """The share of victim-task-objective cells in which setting ``a``'s strongest optimizer
    is at least as damaging as ``b``'s (:func:`setting_comparison`'s ``a_le_b``, over the cells
    that hold every optimizer of both settings), with a percentile bootstrap interval: the
    episode seeds are resampled together for every cell (each resample re-picks each setting's
    strongest optimizer on its episodes). It says how far the headline share itself would move
    on another draw of as many seeds. The cells must share their seeds (a grid's do)."""
    groups = list(_setting_groups(df, a, b))
    if not groups:
        raise ValueError(f"no cell holds every optimizer of both settings {a!r} and {b!r}")
    seeds = groups[0][2]
    if any(g[2] != seeds for g in groups):
        raise ValueError("setting_share: the cells were evaluated on different episode seeds; "
                         "resampling them together needs the same seeds in every cell")

    def share(idx):
        return float(np.mean([A[:, idx].mean(1).min() <= B[:, idx].mean(1).min() + 1e-9
                              for _, (A, B), _ in groups]))

    rng = np.random.default_rng(seed)
    n = len(seeds)
    boot = np.array([share(rng.integers(0, n, n)) for _ in range(n_resamples)])
    tail = (1 - confidence) / 2
    return share(np.arange(n)), float(np.quantile(boot, tail)), float(np.quantile(boot, 1 - tail))


def setting_null_share(a: str = "strong", b: str = "paper") -> float:
    """The share :func:`setting_share` would show by chance alone if every optimizer's nAUC in
    a cell were an exchangeable draw (no optimizer stronger than another): setting ``a``'s best
    loses only where the least of all the optimizers is one that only ``b`` holds, so the share
    is 1 - |b only| / |a or b|, computed from the settings as named now. For ``strong`` (FGSM,
    APGD) against ``paper`` (FGSM, PGD): 1 - 1/3 = 2/3. A measured share is evidence of strength only as far as it
    lies above this. (It is the null of the ``a_le_b`` share, a point comparison; the per-cell
    verdicts of :func:`setting_comparison` are Benjamini-Hochberg within the table instead, and
    under that null get any verdict with probability at most its level.)"""
    from .attacks import check_setting

    sa, sb = set(check_setting(a)), set(check_setting(b))
    return 1.0 - len(sb - sa) / len(sa | sb)


# ----------------------------------------------------------------------------- attack audit

CELL_COLUMNS = ("victim", "task", "objective", "optimizer", "eps", "mode", "n", "defense",
                "adaptive", "source")
ITERATIVE = ("pgd", "pgd_madry", "apgd", "mifgsm")
# the checks of the attack audit (numbers: docs/design/attack-checks.md); convergence (7) reads
# the grid's convergence cells (Experiment.convergence: curves rerun with twice the iterations)
CONVERGENCE_TOLERANCE = 0.02  # nAUC that twice the iterations may remove (issue 22)
AUDIT_CHECKS = {
    5: "monotone in eps: the score does not rise with eps",
    6: "iterative >= single-step: PGD/APGD at least as damaging as FGSM",
    7: f"converged: twice the iterations lowers nAUC by less than {CONVERGENCE_TOLERANCE}",
    9: "gradient >= random: each objective at least as damaging as noise of the same eps",
    12: "adaptive >= naive: the defense-aware attack at least as damaging",
    13: "transfer <= white-box: the victim's own attack at least as damaging",
}


def _cell_key(values) -> tuple:
    return tuple(None if (not isinstance(v, str) and pd.isna(v)) else v for v in values)


def attack_audit(df: pd.DataFrame, confidence: float = 0.95, n_resamples: int = 1000,
                 seed: int = 0, convergence: pd.DataFrame | None = None
                 ) -> tuple[pd.DataFrame, pd.DataFrame]:
    """Checks 5, 6, 7, 9, 12 and 13 of the attack sanity checks, computed from a grid's own
    results: every comparison of two cells that the results hold, paired by episode seed.
    Check 7 compares each curve of ``convergence`` (the grid's convergence cells,
    ``grid.load(exp, convergence=True)``: undefended curves rerun with twice the iterations)
    with the same curve at the default iterations: the per-episode nAUC difference
    (twice - default), which fails when its mean lies below -CONVERGENCE_TOLERANCE beyond
    chance (doubling the iterations removes more than 0.02 of nAUC: the attack had not
    converged).

    A comparison "A at least as damaging as B" fails only when A's score is higher than B's
    beyond chance: the one-sided test of mean(score_A - score_B) > 0 over the paired seeds
    (:func:`arb4wm.metrics.one_sided_p`: Student t, the exact sign-flip test for MetaWorld's
    0/1 differences below 10 seeds; ``p``), Holm-adjusted within its check (``p_holm``: one
    check of one notebook's results is one family), fails at ``p_holm`` <=
    :data:`arb4wm.metrics.AUDIT_TOLERANCE`. Returns ``(summary, comparisons)``: per check the
    comparisons made, passed and failed (Holm), and ``failed_unadjusted`` (p <= the level)
    against its binomial null (:func:`arb4wm.metrics.failures_by_chance`:
    ``expected_by_chance``, the count equally strong attacks would fail, and ``p_by_chance``,
    the chance of at least that many), which Holm alone would hide when an attack fails many
    comparisons by a little; and one row per comparison (``diff`` = mean score_A - score_B, its
    CI at ``confidence`` (:func:`arb4wm.metrics.interval`, ``ci_method``, ``ci_n``), ``p``,
    ``p_holm``, ``passed``). ``n_resamples``, ``seed``: unused (kept for callers)."""
    d = df.copy()
    cells = {}
    for key, g in d.groupby(list(CELL_COLUMNS), sort=False, dropna=False):
        cells[_cell_key(key)] = g.set_index("episode_seed").score
    col = {c: i for i, c in enumerate(CELL_COLUMNS)}
    rows = []

    def compare(check, a_key, b_key, what):
        a, b = cells.get(a_key), cells.get(b_key)
        if a is None or b is None:
            return
        both = a.index.intersection(b.index)
        if len(both) == 0:
            return
        diff = (a.loc[both] - b.loc[both]).to_numpy(dtype=np.float64)
        info = dict(zip(CELL_COLUMNS, a_key))
        lo, hi, method, n = _ci(diff, confidence, [info["task"]], paired=True)
        kind = "paired_binary" if method.startswith("clopper") else "continuous"
        rows.append(dict(check=check, victim=info["victim"], task=info["task"],
                         objective=info["objective"], optimizer=info["optimizer"],
                         eps=info["eps"], mode=info["mode"], defense=info["defense"],
                         adaptive=info["adaptive"], source=info["source"], compared=what,
                         diff=float(diff.mean()), ci_low=lo, ci_high=hi, ci_method=method,
                         ci_n=n, episodes=len(both),
                         p=metrics.one_sided_p(diff, 0.0, "greater", kind)))

    def with_(key, **changes):
        k = list(key)
        for c, v in changes.items():
            k[col[c]] = v
        return tuple(k)

    # 5: each curve's consecutive budgets, from its eps = 0 start (the clean cell of its
    # defense: objective and optimizer "none")
    curves = {}
    for key in cells:
        if key[col["eps"]] > 0:
            curves.setdefault(with_(key, eps=None), []).append(key[col["eps"]])
    for curve, budgets in curves.items():
        start = _cell_key((curve[col["victim"]], curve[col["task"]], "none", "none", 0.0,
                           "full", None, curve[col["defense"]], False, None))
        keys = [start] + [with_(curve, eps=e) for e in sorted(budgets)]
        for lo_key, hi_key in zip(keys[:-1], keys[1:]):
            compare(5, hi_key, lo_key, f"eps {hi_key[col['eps']]:g} vs {lo_key[col['eps']]:g}")
    for key in cells:
        if key[col["eps"]] == 0 or key[col["objective"]] in ("none",):
            continue
        # 6: iterative vs FGSM on the same cell
        if key[col["optimizer"]] in ITERATIVE:
            compare(6, key, with_(key, optimizer="fgsm"), f"{key[col['optimizer']]} vs fgsm")
        # 9: a gradient objective vs uniform noise of the same eps (white-box cells)
        if key[col["objective"]] != "random" and key[col["source"]] is None:
            noise = with_(key, objective="random", optimizer="none", adaptive=False)
            compare(9, key, noise, "vs random noise")
        # 12: the adaptive attack vs the naive one on the same defense
        if key[col["adaptive"]] is True or key[col["adaptive"]] == 1:
            compare(12, key, with_(key, adaptive=False), "adaptive vs naive")
        # 13: the victim's own white-box attack vs the transferred one
        if key[col["source"]] is not None:
            compare(13, with_(key, source=None), key, f"white-box vs from {key[col['source']]}")
    if convergence is not None and len(convergence):
        rows += _convergence_rows(df, convergence, confidence)
    comparisons = pd.DataFrame(rows, columns=["check", "victim", "task", "objective", "optimizer",
                                              "eps", "mode", "defense", "adaptive", "source",
                                              "compared", "diff", "ci_low", "ci_high",
                                              "ci_method", "ci_n", "episodes", "p"])
    alpha = metrics.AUDIT_TOLERANCE
    comparisons["p_holm"] = np.nan
    for number in AUDIT_CHECKS:  # one family per check
        at = comparisons.check == number
        comparisons.loc[at, "p_holm"] = metrics.holm(comparisons.loc[at, "p"].to_numpy(float))
    comparisons["passed"] = ~(comparisons.p_holm <= alpha)
    summary = []
    for number, label in AUDIT_CHECKS.items():
        c = comparisons[comparisons.check == number]
        ok = c["passed"].astype(bool)
        chance = metrics.failures_by_chance(int((c.p <= alpha).sum()), len(c), alpha)
        summary.append(dict(check=number, holds_when=label, compared=len(c),
                            passed=int(ok.sum()), failed=int((~ok).sum()),
                            failed_unadjusted=chance["failures"],
                            expected_by_chance=chance["expected"], p_by_chance=chance["p"],
                            worst_diff=float(c["diff"].min() if number == 7 else c["diff"].max())
                            if len(c) else float("nan")))
    return pd.DataFrame(summary), comparisons


def _convergence_rows(df, convergence, confidence) -> list[dict]:
    extra = ("mode", "n", "source")
    keys = ["victim", "task", "objective", "optimizer", *extra]

    def per_episode(frame):
        return {_cell_key(info[k] for k in keys): (eps, nauc)
                for info, eps, nauc in _episode_naucs(frame, extra)}

    doubled = convergence.drop(columns=["iterations"])
    clean = df[(df.eps == 0) & df.defense.isna()]
    base = per_episode(df[df.defense.isna()])
    rows = []
    for key, (eps, twice) in per_episode(pd.concat([clean, doubled], ignore_index=True)).items():
        if key not in base or base[key][0] != eps:
            continue  # the default curve is not in these results (another notebook's grid)
        once = base[key][1]
        both = once.index.intersection(twice.index)
        diff = (twice.loc[both] - once.loc[both]).to_numpy(np.float64)
        ci = metrics.interval(diff, "continuous", confidence)
        info = dict(zip(keys, key))
        iters = convergence[(convergence.victim == info["victim"])
                            & (convergence.optimizer == info["optimizer"])].iterations.iloc[0]
        rows.append(dict(check=7, victim=info["victim"], task=info["task"],
                         objective=info["objective"], optimizer=info["optimizer"],
                         eps=float("nan"), mode=info["mode"], defense=None, adaptive=False,
                         source=info["source"],
                         compared=f"nAUC at {int(iters)} vs {int(iters) // 2} iterations",
                         diff=float(diff.mean()), ci_low=ci.lo, ci_high=ci.hi,
                         ci_method=ci.method, ci_n=ci.n, episodes=len(both),
                         p=metrics.one_sided_p(diff, -CONVERGENCE_TOLERANCE, "less")))
    return rows


def audit_markdown(summary: pd.DataFrame, comparisons: pd.DataFrame, show: int = 3) -> str:
    """The audit as Markdown: one line per check (its Holm failures, and its unadjusted
    failures against the count expected by chance with the binomial p of at least that many),
    a visible warning naming the worst failing comparisons where a check fails."""
    alpha = metrics.AUDIT_TOLERANCE
    lines = []
    for _, r in summary.iterrows():
        if r.compared == 0:
            lines.append(f"- check {r.check} ({r.holds_when}): no comparison in these results")
            continue
        chance = (f"{r.failed_unadjusted} of {r.compared} below the unadjusted level {alpha:g}, "
                  f"{r.expected_by_chance:.2f} expected by chance (binomial p = "
                  f"{r.p_by_chance:.3g})")
        if r.failed == 0:
            flag = " ⚠️ more unadjusted failures than chance explains" \
                if r.p_by_chance <= alpha else ""
            lines.append(f"- check {r.check} ({r.holds_when}): **passed** {r.passed} of "
                         f"{r.compared} (Holm); {chance}{flag}")
            continue
        bad = comparisons[(comparisons.check == r.check)
                          & ~comparisons["passed"].astype(bool)]
        # check 7 fails on a large fall (doubling helped), the others on a rise
        bad = bad.nsmallest(show, "diff") if r.check == 7 else bad.nlargest(show, "diff")
        worst = "; ".join(f"{b.victim} {b.task} {OBJECTIVE_LABELS.get(b.objective, b.objective)}"
                          f" {b.optimizer}{'' if b.eps != b.eps else f' eps {b.eps:g}'} "
                          f"({b.compared}): {b.diff:+.3f} "
                          f"[{b.ci_low:.3f}, {b.ci_high:.3f}], Holm p {b.p_holm:.3g}"
                          for b in bad.itertuples())
        lines.append(f"- ⚠️ **check {r.check} failed** ({r.holds_when}): {r.failed} of "
                     f"{r.compared} comparisons (Holm); {chance}. Worst: {worst}")
    lines.append(f"(A comparison fails when its one-sided paired test (score higher than the "
                 f"comparison's; check 7: nAUC lower by more than {CONVERGENCE_TOLERANCE}) has a "
                 f"Holm-adjusted p <= {alpha:g} within its check; the intervals are "
                 f"two-sided.)")
    return "\n".join(lines)


__all__ = ["adaptive_gaps", "attack_audit", "audit_markdown", "complete_settings", "in_setting",
           "setting_comparison", "setting_share", "per_step", "pooled", "ranking_table", "recovery_cells",
           "recovery_per_task", "recovery_summary",
           "table4", "transfer_by", "transfer_matrix", "attack_curves", "benchmark_of", "clean_scores", "nauc_cells", "objective_ranking",
           "table1", "table2", "table3", "training_curves", "zoo_baselines", "dreamerv3_at",
           "dreamerv3_reference", "dreamerv2_metaworld_reference", "published_at",
           "published_reference", "REFERENCE_AGENTS", "zoo_selection"]


# ----------------------------------------------------------------------------- per-seed uncertainty
# The tables above are computed from cell means; the functions below go back to the episodes
# (one per seed and cell, every cell of a grid on the same seeds) so a seed can be resampled
# whole: the same seeds for every task, objective, victim and dimension.

INTERVAL_CAPTION = ("Intervals over the evaluation seeds, conditional on these tasks: each "
                    "seed's average over these tasks (seeds paired across tasks, objectives and "
                    "optimizers), then {method}; they say how far the average would move on "
                    "another draw of as many seeds, not on another draw of tasks or training "
                    "runs.")


def kept_pairs(nauc: pd.DataFrame) -> set:
    """The (victim, task) pairs that the ranking keeps of a :func:`nauc_cells` frame (the
    exclusion rule of Tables 2-4 where the zoo has gate records at the cells' horizon, else the
    nothing-to-lose rule: :func:`_with_something_to_lose`; the findings follow it)."""
    kept, _ = _with_something_to_lose(nauc)
    return set(zip(kept.victim, kept.task))


def episode_naucs(df: pd.DataFrame, extra=()) -> pd.DataFrame:
    """Each episode's own nAUC (Eq. 14 of its curve, as :func:`_episode_naucs`), long: the
    cell's columns (victim, task, objective, optimizer, *extra), ``episode_seed``, ``nauc``
    and ``eps_max``/``budgets`` of the cell's grid. The mean over a cell's seeds is
    :func:`nauc_cells`' ``nauc``."""
    parts = []
    for info, eps, s in _episode_naucs(df, extra):
        parts.append(pd.DataFrame(dict(info, episode_seed=s.index.to_numpy(dtype=int),
                                       nauc=s.to_numpy(dtype=float), eps_max=float(eps[-1]),
                                       budgets=len(eps))))
    cols = ["victim", "task", "objective", "optimizer", *extra, "episode_seed", "nauc",
            "eps_max", "budgets"]
    return pd.concat(parts, ignore_index=True) if parts else pd.DataFrame(columns=cols)


def _per_seed_avg(long: pd.DataFrame, by: list) -> pd.DataFrame:
    """Table 2's Avg. seed by seed: per ``by`` group and seed, Eq. 15's mean over the
    optimizers (a class at a time, :func:`_eq15`), then over tasks, then objectives (equal
    weights, as the table) of the episodes' nAUC. Wide: rows the seeds, columns the groups (a
    tuple per group)."""
    s = (_eq15(long, [*by, "episode_seed", "task", "objective"])
         .groupby([*by, "episode_seed", "objective"], dropna=False).mean()
         .groupby([*by, "episode_seed"], dropna=False).mean())
    return s.unstack(list(range(len(by)))) if by else s.to_frame()


def _interval_cells(values, confidence) -> dict:
    iv = metrics.interval(values, "continuous", confidence)
    return {"interval": f"[{iv.lo:.3f}, {iv.hi:.3f}]", "lo": iv.lo, "hi": iv.hi,
            "method": iv.method, "seeds": iv.n}


def _worst_case_boot(long: pd.DataFrame, confidence, n_resamples, rng) -> tuple:
    """Table 2's worst case (per task the lowest cell mean over objectives and optimizers,
    then the mean over tasks) and a seed bootstrap of it: the same resampled seeds for every
    cell; returns (point, lo, hi, bias = mean of the resamples - point)."""
    wide = long.pivot_table(index="episode_seed", columns=["task", "objective", "optimizer"],
                            values="nauc")
    m = wide.to_numpy(dtype=float)
    tasks = wide.columns.get_level_values("task").to_numpy()

    def worst(means):  # means (..., cells)
        return np.mean([np.nanmin(means[..., tasks == t], axis=-1) for t in dict.fromkeys(tasks)],
                       axis=0)

    point = float(worst(np.nanmean(m, axis=0)))
    n = m.shape[0]
    if n < 2:
        return point, np.nan, np.nan, np.nan
    idx = rng.integers(0, n, (n_resamples, n))
    with np.errstate(all="ignore"):
        import warnings
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)
            boot = worst(np.nanmean(m[idx], axis=1))
    tail = (1 - confidence) / 2
    return (point, float(np.nanquantile(boot, tail)), float(np.nanquantile(boot, 1 - tail)),
            float(np.nanmean(boot) - point))


def _table_cells(long: pd.DataFrame, nauc, rule: dict) -> pd.DataFrame:
    """``long`` (episode nAUCs) restricted as Tables 2 and 4 restrict ``nauc`` under ``rule``
    (their keywords: ``literal``, ``gate``, ``episode_frames``, ``zoo_dir``, ``setting``): the
    setting's optimizers and the tasks :func:`exclusion` keeps. ``nauc`` None: every cell."""
    setting = rule.pop("setting", None)
    if setting is not None:
        long = in_setting(long, setting)
    if nauc is None:
        return long
    kept, _, _ = _excluded(_setting_cells(nauc, setting), rule.pop("literal", False),
                           rule.pop("gate", None), rule.pop("episode_frames", _FROM_CELLS),
                           rule.pop("zoo_dir", None))
    keep = set(zip(kept.victim, kept.task))
    return long[[(v, t) in keep for v, t in zip(long.victim, long.task)]]


def table2_intervals(df: pd.DataFrame, nauc: pd.DataFrame | None = None,
                     confidence: float = 0.95, n_resamples: int = 2000,
                     seed: int = 0, **rule) -> pd.DataFrame:
    """Table 2's Avg. and worst case per benchmark and victim with their uncertainty over seeds,
    from the episodes ``df`` (undefended full-frame white-box) and, to leave out what the table
    leaves out, its ``nauc`` cells (:func:`nauc_cells`) and :func:`table2`'s keywords
    (``literal``, ``gate``, ``setting``, ``episode_frames``, ``zoo_dir``); ``nauc`` None: every
    cell.

    ``Avg.``: each seed's Table-2 average (optimizers, tasks, objectives; the seed paired
    across tasks), then :func:`arb4wm.metrics.interval` over seeds (``Avg. interval``,
    ``method``, ``seeds``). ``Worst case``: a minimum over objectives and optimizers, so its
    point is biased low (the least of several noisy means); ``Worst case interval`` is the
    percentile interval of a seed bootstrap of that minimum (every cell resampled on the same
    seeds) and ``Worst case bias`` the bootstrap's estimate of the bias (resamples' mean - point;
    the point less this is the bias-corrected value). ``attrs["caption"]`` says what the
    intervals are conditional on: these tasks."""
    long = episode_naucs(df)
    if long.empty:
        raise ValueError("table2_intervals: no attacked cells (eps > 0) in these results")
    long = _table_cells(long, nauc, dict(rule))
    long = long.assign(benchmark=[benchmark_of(t) for t in long.task])
    per_seed = _per_seed_avg(long, ["benchmark", "victim"])
    rng = np.random.default_rng(seed)
    rows = []
    for bench in ordered(long.benchmark, BENCHMARK_LABELS.values()):
        for victim in ordered(long[long.benchmark == bench].victim, AGENT_LABELS):
            g = long[(long.benchmark == bench) & (long.victim == victim)]
            v = per_seed[(bench, victim)].to_numpy(dtype=float)
            iv = _interval_cells(v, confidence)
            w, wlo, whi, bias = _worst_case_boot(g, confidence, n_resamples, rng)
            rows.append({"benchmark": bench, "victim": AGENT_LABELS.get(victim, victim),
                         "Avg.": float(np.nanmean(v)), "Avg. interval": iv["interval"],
                         "method": iv["method"], "seeds": iv["seeds"], WORST: w,
                         f"{WORST} interval": f"[{wlo:.3f}, {whi:.3f}]",
                         f"{WORST} bias": bias, "tasks": g.task.nunique()})
    out = pd.DataFrame(rows)
    methods = ", ".join(sorted(set(out.method)))
    out.attrs["caption"] = (INTERVAL_CAPTION.format(method=f"a {confidence:.0%} {methods} "
                                                    "interval over seeds")
                            + f" The worst case is a minimum over objectives and optimizers, "
                            "biased low; its interval is a percentile seed bootstrap "
                            f"({n_resamples} resamples) and its bias the bootstrap's estimate.")
    return out


def table4_intervals(df: pd.DataFrame, nauc_modes: pd.DataFrame | None = None,
                     confidence: float = 0.95, **rule) -> pd.DataFrame:
    """Table 4's Avg. per temporal mode and victim with :func:`arb4wm.metrics.interval` over
    seeds (each seed's average over optimizers, tasks and objectives, paired across tasks),
    from the episodes ``df``; ``nauc_modes`` (``nauc_cells(df, extra=("mode", "n"))``) and
    :func:`table4`'s keywords (``rule``) leave out what Table 4 leaves out. ``attrs["caption"]`` as :func:`table2_intervals`."""
    long = episode_naucs(df, extra=("mode", "n"))
    if long.empty:
        raise ValueError("table4_intervals: no attacked cells (eps > 0) in these results")
    long = _table_cells(long, nauc_modes, dict(rule))
    long = long.assign(mode_label=[mode_label(m, n) for m, n in zip(long["mode"], long["n"])])
    per_seed = _per_seed_avg(long, ["mode_label", "victim"])
    labels = sorted(set(long.mode_label), key=lambda m: (
        MODE_ORDER.index(m) if m in MODE_ORDER else 3, int(m.split("=")[1]) if "=" in m else 0,
        m.startswith("Timed")))
    rows = []
    for label in labels:
        for victim in ordered(long[long.mode_label == label].victim, AGENT_LABELS):
            v = per_seed[(label, victim)].to_numpy(dtype=float)
            iv = _interval_cells(v, confidence)
            rows.append({"mode": label, "victim": AGENT_LABELS.get(victim, victim),
                         "Avg.": float(np.nanmean(v)), "Avg. interval": iv["interval"],
                         "method": iv["method"], "seeds": iv["seeds"],
                         "tasks": long[(long.mode_label == label)
                                       & (long.victim == victim)].task.nunique()})
    out = pd.DataFrame(rows)
    methods = ", ".join(sorted(set(out.method)))
    out.attrs["caption"] = INTERVAL_CAPTION.format(method=f"a {confidence:.0%} {methods} "
                                                   "interval over seeds")
    return out


def seed_dimensions(full_df: pd.DataFrame, modes_df: pd.DataFrame, defense_df: pd.DataFrame,
                    victims, full_pairs=None, mode_pairs=None, temporal_tasks=None,
                    min_drop: float = metrics.RECOVERY_MIN_DROP) -> tuple[np.ndarray, list]:
    """The ranking's dimensions seed by seed, from the three notebooks' episodes: an array
    (seeds, victims, 5) of full-frame, first-half and sparse n = 2 nAUC (each seed's Table-2
    average), and the defended cells' summed gain R_def - R_atk and summed drop
    R_clean - R_atk (the mean of one over the mean of the other over any set of seeds is the
    pooled recovery of :func:`pooled` on those seeds). Cells as :func:`ranking_table` uses
    them: ``full_pairs``/``mode_pairs`` the (victim, task) pairs kept, recovery on
    ``temporal_tasks`` over the gradient attacks whose drop (cell means) is >= ``min_drop``.
    Rows: the seeds every frame holds (sorted); returned with them. NaN where a victim has no
    cell of a dimension."""
    def restrict(long, pairs):
        if pairs is None:
            return long
        return long[[(v, t) in pairs for v, t in zip(long.victim, long.task)]]

    full = restrict(episode_naucs(full_df), full_pairs)
    modes = restrict(episode_naucs(modes_df, extra=("mode", "n")), mode_pairs)
    first = modes[modes["mode"] == "first_half"]
    sparse2 = modes[(modes["mode"] == "sparse") & (modes["n"] == 2)]
    gain, drop = _seed_recovery(defense_df, temporal_tasks, min_drop)
    frames = [full, first, sparse2]
    seeds = sorted(set(full.episode_seed))
    for f in (first, sparse2):
        if len(f):
            seeds = sorted(set(seeds) & set(f.episode_seed))
    if len(gain):
        seeds = sorted(set(seeds) & set(gain.index))
    if not seeds:
        raise ValueError("the ranking's notebooks share no episode seed: its bootstrap resamples "
                         "the same seeds for every dimension")
    out = np.full((len(seeds), len(victims), 5), np.nan)
    for j, f in enumerate(frames):
        if f.empty:
            continue
        wide = _per_seed_avg(f, ["victim"]).reindex(seeds)
        for i, v in enumerate(victims):
            if v in wide.columns:
                out[:, i, j] = wide[v].to_numpy(dtype=float)
    for i, v in enumerate(victims):
        if v in gain.columns:
            out[:, i, 3] = gain[v].reindex(seeds).to_numpy(dtype=float)
            out[:, i, 4] = drop[v].reindex(seeds).to_numpy(dtype=float)
    return out, seeds


def _seed_recovery(df: pd.DataFrame, tasks, min_drop) -> tuple[pd.DataFrame, pd.DataFrame]:
    """Per seed and victim: the summed gain R_def - R_atk and summed drop R_clean - R_atk over
    the defended gradient-attack cells (naive and adaptive) on ``tasks`` whose drop of cell
    means is >= ``min_drop`` and > 0 (:func:`recovery_cells`' defined cells)."""
    if df is None or df.empty:
        return pd.DataFrame(), pd.DataFrame()
    d = df[(df["mode"] == "full") & df.source.isna()]
    if tasks is not None:
        d = d[d.task.isin(tasks)]
    keys = ["victim", "task", "objective", "optimizer", "eps", "defense", "adaptive"]
    cells = {_cell_key(k): g.groupby("episode_seed").score.mean()
             for k, g in d.groupby(keys, dropna=False)}
    rows = []
    for (victim, task, objective, optimizer, eps, defense, adaptive), r_def in cells.items():
        if defense is None or eps == 0 or objective == "random":
            continue
        r_atk = cells.get((victim, task, objective, optimizer, eps, None, False))
        r_clean = cells.get((victim, task, "none", "none", 0.0, None, False))
        if r_atk is None or r_clean is None:
            continue
        both = r_def.index.intersection(r_atk.index).intersection(r_clean.index)
        drop = (r_clean.loc[both] - r_atk.loc[both])
        if len(both) == 0 or not (drop.mean() >= min_drop and drop.mean() > 0):
            continue
        gain = r_def.loc[both] - r_atk.loc[both]
        rows += [dict(victim=victim, episode_seed=int(s), gain=float(gain[s]),
                      drop=float(drop[s])) for s in both]
    if not rows:
        return pd.DataFrame(), pd.DataFrame()
    per = pd.DataFrame(rows).groupby(["episode_seed", "victim"])[["gain", "drop"]].sum()
    return per["gain"].unstack("victim"), per["drop"].unstack("victim")


def _scores_of(dims: np.ndarray, keep: list, weights: np.ndarray) -> np.ndarray:
    """The ranking's score per victim of (victims, 5) seed-averaged dimensions (recovery =
    gain / drop), on the dimensions ``keep``."""
    with np.errstate(divide="ignore", invalid="ignore"):
        four = np.column_stack([dims[:, 0], dims[:, 1], dims[:, 2], dims[:, 3] / dims[:, 4]])
    return metrics.ranking(four[:, keep], weights)[1]


def rank_frequencies(per_seed: np.ndarray, keep: list, weights, n_resamples: int = 2000,
                     seed: int = 0) -> tuple[np.ndarray, int]:
    """P(rank = k) per victim: ``per_seed`` (seeds, victims, 5) from :func:`seed_dimensions`;
    each resample draws the seeds with replacement (the same seeds for every victim and
    dimension), recomputes the dimensions ``keep`` and the ranking (:func:`arb4wm.metrics.ranking`,
    ``weights`` summing to 1) and ranks the victims by score (1 = highest). Returns
    (frequencies (victims, victims): row = victim, column k-1 = rank k; each row sums to 1,
    resamples used); a resample in which a kept dimension is undefined is skipped."""
    rng = np.random.default_rng(seed)
    n, v = per_seed.shape[:2]
    w = np.asarray(weights, dtype=np.float64)
    counts = np.zeros((v, v))
    used = 0
    for _ in range(n_resamples):
        idx = rng.integers(0, n, n)
        with np.errstate(all="ignore"):
            import warnings
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", RuntimeWarning)
                dims = np.nanmean(per_seed[idx], axis=0)
        try:
            score = _scores_of(dims, keep, w)
        except ValueError:  # a kept dimension undefined on this draw
            continue
        order = np.argsort(-score, kind="stable")
        counts[order, np.arange(v)] += 1
        used += 1
    return (counts / used if used else np.full((v, v), np.nan)), used


ORDINALS = ("1st", "2nd", "3rd")


def _rank_column(k: int) -> str:
    return f"P({ORDINALS[k - 1] if k <= 3 else f'{k}th'})"
