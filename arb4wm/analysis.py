"""From the results store's tidy episode table to the paper's tables (the notebooks' library).

Every function takes the DataFrame of :func:`arb4wm.grid.load` (one row per episode, the cell's
configuration in columns) and returns a DataFrame; the metric formulas themselves live in
:mod:`arb4wm.metrics`. Confidence intervals are seeded BCa bootstraps over evaluation episodes;
where several tasks are pooled, episodes are paired by seed (every cell of a grid runs the same
seeds) so a resample draws whole seeds.
"""
from __future__ import annotations

import numpy as np
import pandas as pd

from . import metrics
from .envs import task_spec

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


def _ordered(values, order) -> list:
    present = list(dict.fromkeys(values))
    return [v for v in order if v in present] + [v for v in present if v not in order]


def _seed_matrix(df: pd.DataFrame, by: str) -> np.ndarray:
    """(seeds, groups) matrix of scores, rows paired by episode seed."""
    return df.pivot_table(index="episode_seed", columns=by, values="score",
                          aggfunc="mean").to_numpy()


def _ci(values, confidence, n_resamples, seed) -> tuple[float, float]:
    return metrics.bootstrap_ci(values, confidence=confidence, n_resamples=n_resamples, seed=seed)


# ----------------------------------------------------------------------------- Table 1


def clean_scores(df: pd.DataFrame, confidence: float = 0.95, n_resamples: int = 2000,
                 seed: int = 0) -> pd.DataFrame:
    """Per victim and task: the clean (eps = 0, undefended, white-box) mean score and its CI."""
    clean = df[(df.eps == 0) & df.defense.isna()]
    if clean.empty:
        raise ValueError("no clean (eps = 0, undefended) episodes in these results")
    rows = []
    for (victim, task), g in clean.groupby(["victim", "task"], sort=False):
        lo, hi = _ci(g.score.to_numpy(), confidence, n_resamples, seed)
        rows.append(dict(victim=victim, task=task, benchmark=benchmark_of(task),
                         score=float(g.score.mean()), ci_low=lo, ci_high=hi, episodes=len(g)))
    return pd.DataFrame(rows)


def table1(df: pd.DataFrame, confidence: float = 0.95, n_resamples: int = 2000,
           seed: int = 0) -> pd.DataFrame:
    """Table 1: clean score per victim (rows) and benchmark (columns), Eq. 9 (mean over the
    benchmark's tasks), with a CI over seeds (each resample draws whole seeds across tasks)."""
    clean = df[(df.eps == 0) & df.defense.isna()]
    rows = []
    for victim in _ordered(clean.victim, AGENT_LABELS):
        g = clean[clean.victim == victim]
        row = {"victim": AGENT_LABELS.get(victim, victim)}
        for bench in _ordered([benchmark_of(t) for t in g.task], BENCHMARK_LABELS.values()):
            gb = g[[benchmark_of(t) == bench for t in g.task]]
            m = _seed_matrix(gb, "task")  # (seeds, tasks)
            per_seed = np.nanmean(m, axis=1)
            lo, hi = _ci(per_seed, confidence, n_resamples, seed)
            row[bench] = float(metrics.clean_performance(np.nanmean(m, axis=0)))
            row[f"{bench} CI"] = f"[{lo:.3f}, {hi:.3f}]"
            row[f"{bench} tasks"] = m.shape[1]
        rows.append(row)
    return pd.DataFrame(rows)


def training_curves(exp) -> pd.DataFrame:
    """The evaluation curves stored in each victim checkpoint of ``exp`` (score on held-out
    seeds vs env steps, as the trainer logged them)."""
    from .grid import checkpoint_path
    from .train import load_checkpoint

    rows = []
    for task in exp.tasks:
        for victim in exp.victims:
            ck = load_checkpoint(checkpoint_path(exp, victim, task), device="cpu")
            for c in ck.curve:
                rows.append(dict(victim=victim, task=task, step=c["step"], updates=c["updates"],
                                 wall_h=c["wall"] / 3600, score=c["score"]))
    return pd.DataFrame(rows)


def zoo_baselines(tasks) -> dict:
    """``{task: {"random": mean, "zero": mean, "seeds": [...]}}`` from the zoo manifest."""
    from . import zoo

    base = zoo.baselines()
    return {t: dict(random=float(np.mean(base[t]["random"])), zero=float(np.mean(base[t]["zero"])),
                    seeds=base[t]["seeds"]) for t in tasks if t in base}


# ----------------------------------------------------------------------------- Fig. 2-3, Tables 2-3


def _white_box(df: pd.DataFrame) -> pd.DataFrame:
    return df[df.defense.isna() & df.source.isna() & (df["mode"] == "full")]


def attack_curves(df: pd.DataFrame, confidence: float = 0.95, n_resamples: int = 1000,
                  seed: int = 0) -> pd.DataFrame:
    """Score vs eps per victim, task, objective and optimizer (mean and CI over episodes). The
    eps = 0 point (one clean cell) is repeated at the start of every curve."""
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
            lo, hi = _ci(ge.score.to_numpy(), confidence, n_resamples, seed)
            rows.append(dict(victim=victim, task=task, objective=objective, optimizer=optimizer,
                             eps=float(eps), score=float(ge.score.mean()), ci_low=lo, ci_high=hi,
                             episodes=len(ge)))
    return pd.DataFrame(rows).sort_values(["victim", "task", "objective", "optimizer", "eps"],
                                          ignore_index=True)


def nauc_cells(df: pd.DataFrame, confidence: float = 0.95, n_resamples: int = 1000,
               seed: int = 0) -> pd.DataFrame:
    """nAUC (Eq. 11) per victim, task, objective and optimizer over the whole eps grid of the
    results, with a CI over episodes (episode i's curve pairs the same seed at every eps)."""
    wb = _white_box(df)
    clean = wb[wb.eps == 0]
    rows = []
    for (victim, task, objective, optimizer), g in wb[wb.eps > 0].groupby(
            ["victim", "task", "objective", "optimizer"], sort=False):
        c = clean[(clean.victim == victim) & (clean.task == task)]
        if c.empty:
            raise ValueError(f"no clean cell for {victim} on {task}: nAUC needs eps = 0")
        both = pd.concat([c, g])
        m = both.pivot_table(index="episode_seed", columns="eps", values="score")
        m = m.dropna()  # seeds present at every eps
        eps = m.columns.to_numpy(dtype=float)
        value, lo, hi = metrics.nauc_ci(eps, m.to_numpy(), confidence=confidence,
                                        n_resamples=n_resamples, seed=seed)
        rows.append(dict(victim=victim, task=task, objective=objective, optimizer=optimizer,
                         nauc=value, ci_low=lo, ci_high=hi, eps_max=float(eps[-1]),
                         budgets=len(eps), episodes=len(m)))
    return pd.DataFrame(rows)


def table2(nauc: pd.DataFrame) -> pd.DataFrame:
    """Table 2: mean nAUC (Eq. 12: over tasks and optimizers) per victim and objective, plus the
    Avg. column (the mean of the objective columns, Random included)."""
    means = nauc.groupby(["victim", "objective"]).nauc.apply(
        lambda s: metrics.mean_nauc(s.to_numpy())).unstack("objective")
    cols = _ordered(means.columns, OBJECTIVE_ORDER)
    victims = _ordered(means.index, AGENT_LABELS)
    means = means.loc[victims, cols]
    out = means.rename(columns=OBJECTIVE_LABELS)
    out["Avg."] = metrics.average_column(means.to_numpy())
    out.index = [AGENT_LABELS.get(v, v) for v in victims]
    out.index.name = "victim"
    return out.reset_index()


def table3(nauc: pd.DataFrame) -> pd.DataFrame:
    """Table 3: how often each objective is the strongest (lowest mean nAUC over optimizers) over
    the victim-task pairs, and its share."""
    per = nauc.groupby(["victim", "task", "objective"]).nauc.mean().unstack("objective")
    objectives = _ordered(per.columns, OBJECTIVE_ORDER)
    counts = metrics.strongest_objective_counts(per[objectives].to_numpy(), objectives)
    total = len(per)
    return pd.DataFrame([dict(objective=OBJECTIVE_LABELS.get(o, o), count=n,
                              share=n / total if total else float("nan"))
                         for o, n in counts.items()])


def objective_ranking(table: pd.DataFrame) -> list[str]:
    """Objective labels of a Table 2 frame from strongest (lowest mean over victims) down."""
    cols = [c for c in table.columns if c not in ("victim", "Avg.")]
    return list(table[cols].mean().sort_values().index)


__all__ = ["attack_curves", "benchmark_of", "clean_scores", "nauc_cells", "objective_ranking",
           "table1", "table2", "table3", "training_curves", "zoo_baselines"]
