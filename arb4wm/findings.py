"""The paper's qualitative findings as the library computes them, each a one-sided test over seeds.

Each finding of the paper is a :class:`Finding` of the frozen registry :data:`FINDINGS`, fixed in
code before any result is read: the claim in words, the statistic, the one-sided null it must
reject, the direction, the margin and the notebook whose results it reads. Its statistic is
computed from per-seed paired values of the tidy episode frame (:func:`arb4wm.grid.load`): per
pair of cells that the results hold (say PGD and FGSM on the same victim, task, objective and
eps grid), each seed's difference of its episodes' nAUC (or score); the per-seed values are
averaged over the pairs present, and the test is over seeds
(:func:`arb4wm.metrics.one_sided_p`, Student t).

A finding that orders more than two things (full-frame <= first-half <= second-half) is an
intersection-union test: every component's one-sided test must reject, so its p is the largest
component p; it is contradicted when some component's opposite test rejects (Bonferroni over
its components). The findings of one table are one family: the p-values are Holm-adjusted
(:func:`arb4wm.metrics.holm`) at :data:`ALPHA`, the claims' and the opposites' separately.

Verdicts: **holds** (the Holm-adjusted test rejects in the paper's direction), **contradicted**
(the opposite one-sided test rejects, Holm-adjusted), **unresolved** (neither: the row gives the
minimum detectable effect at its n and observed SD, :func:`arb4wm.metrics.minimum_detectable_effect`,
power 0.8) and **not measured** (the results lack the cells the finding needs; the note says
which). Pairs the tables leave out (:func:`arb4wm.analysis.kept_pairs`: the exclusion rule of
Tables 2-4 where the zoo has gate-block records at the results' horizon, else pairs with nothing
to lose) are left out.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Callable, Mapping

import numpy as np
import pandas as pd

from . import analysis, metrics

ALPHA = metrics.AUDIT_TOLERANCE  # the family-wise level of one findings table
MIN_SEEDS = 10  # a finding is decided (holds / contradicted) on at least this many seeds only
POWER = 0.8  # the power at which "unresolved" rows give their minimum detectable effect
NOTEBOOKS = {"02": "02_attack_objectives", "03": "03_temporal_modes", "04": "04_defenses",
             "05": "05_transfer", "06": "06_saliency", "07": "07_ranking"}
VERDICTS = ("holds", "contradicted", "unresolved", "not measured")
GRADIENT = ("policy_divergence", "policy_entropy", "value_suppression", "latent_drift",
            "dynamics_consistency")
STRONGEST = ("value_suppression", "policy_entropy")  # the paper's VSA and PEA (Table 3)
RANKING_FIRST = "r2dreamer"  # Fig. 10's first


@dataclass(frozen=True)
class Finding:
    """One qualitative finding of the paper, as a test. ``direction``: the alternative that the
    paper's claim is ("less": the statistic lies below ``margin``; "greater": above it);
    ``null``: the one-sided null the claim must reject; ``notebook``: the results it reads
    ("02"-"07"; "07" reads 02-04's); ``needs``: the cells it needs, for "not measured"."""
    name: str
    claim: str
    statistic: str
    null: str
    direction: str
    margin: float
    notebook: str
    needs: str
    compute: Callable


# ------------------------------------------------------------------------ per-seed statistics


def _kept(long: pd.DataFrame, df: pd.DataFrame, extra=()) -> pd.DataFrame:
    """``long`` (episode nAUCs) less the pairs the tables leave out."""
    if long.empty:
        return long
    cells = (long.groupby(["victim", "task", "objective", "optimizer", *extra], dropna=False)
             .nauc.mean().reset_index())
    clean = df[(df.eps == 0) & df.defense.isna() & df.source.isna()].groupby(
        ["victim", "task"]).score.mean()
    cells["r0"] = [clean.get((v, t), np.nan) for v, t in zip(cells.victim, cells.task)]
    if "episode_frames" in df and len(df):  # the horizon, for the exclusion rule
        frames = set(pd.to_numeric(df.episode_frames, errors="coerce").dropna().astype(int))
        if len(frames) <= 1 and not (frames and df.episode_frames.isna().any()):
            cells["episode_frames"] = frames.pop() if frames else None
    keep = analysis.kept_pairs(cells)
    return long[[(v, t) in keep for v, t in zip(long.victim, long.task)]]


_MEMO: dict = {}  # per table() call: the episode nAUCs of each frame read (cleared by table)


_SELECT = {"white-box": lambda d: d[(d["mode"] == "full") & d.defense.isna() & d.source.isna()],
           "undefended white-box": lambda d: d[d.defense.isna() & d.source.isna()],
           "undefended full-frame": lambda d: d[(d["mode"] == "full") & d.defense.isna()]}


def _naucs(df: pd.DataFrame, extra=(), select: str = "white-box") -> pd.DataFrame:
    """Episode nAUCs of the ``select`` rows of ``df``, pairs with nothing to lose left out."""
    if df is None or df.empty:
        return pd.DataFrame(columns=["victim", "task", "objective", "optimizer", *extra,
                                     "episode_seed", "nauc"])
    key = (id(df), len(df), tuple(extra), select)
    if key not in _MEMO:
        d = _SELECT[select](df)
        _MEMO[key] = (df, _kept(analysis.episode_naucs(d, extra), d, extra))
    return _MEMO[key][1]


def _pooled(a: pd.DataFrame, b: pd.DataFrame, on: list, value: str = "nauc") -> pd.Series:
    """Per seed, the mean over the pairs present (matched on ``on``) of a - b."""
    m = a.merge(b, on=[*on, "episode_seed"], suffixes=("_a", "_b"))
    if m.empty:
        return pd.Series(dtype=float)
    m["d"] = m[f"{value}_a"] - m[f"{value}_b"]
    return m.groupby([*on, "episode_seed"], dropna=False).d.mean().groupby("episode_seed").mean()


def _white_box(df):
    if df is None or df.empty:
        return df
    return df[(df["mode"] == "full") & df.defense.isna() & df.source.isna()]


def gradient_vs_random(frames) -> tuple[list, str]:
    """nAUC(gradient objective, optimizer) - nAUC(random noise), per victim, task, objective
    and optimizer, on the same seeds."""
    long = _naucs(frames["02"])
    grad = long[long.objective.isin(GRADIENT)]
    rnd = long[long.objective == "random"].drop(columns=["objective", "optimizer"])
    d = _pooled(grad, rnd, ["victim", "task"])
    return ([("gradient - random", d)] if len(d) else []), ""


def pgd_vs_fgsm(frames) -> tuple[list, str]:
    long = _naucs(frames["02"])
    long = long[long.objective.isin(GRADIENT)]
    pgd = long[long.optimizer == "pgd"].drop(columns="optimizer")
    fgsm = long[long.optimizer == "fgsm"].drop(columns="optimizer")
    d = _pooled(pgd, fgsm, ["victim", "task", "objective"])
    return ([("PGD - FGSM", d)] if len(d) else []), ""


def _mode(long, mode, n=None):
    g = long[long["mode"] == mode]
    if n is not None:
        g = g[g["n"] == n]
    return g.drop(columns=["mode", "n"])


def temporal_order(frames) -> tuple[list, str]:
    long = _naucs(frames["03"], ("mode", "n"), "undefended white-box")
    on = ["victim", "task", "objective", "optimizer"]
    full, first, second = (_mode(long, m) for m in ("full", "first_half", "second_half"))
    parts = [("full - first-half", _pooled(full, first, on)),
             ("first-half - second-half", _pooled(first, second, on))]
    return ([p for p in parts if len(p[1])] if all(len(p[1]) for p in parts) else []), ""


def sparse_weakens(frames) -> tuple[list, str]:
    long = _naucs(frames["03"], ("mode", "n"), "undefended white-box")
    ns = sorted(int(n) for n in long[long["mode"] == "sparse"]["n"].dropna().unique())
    on = ["victim", "task", "objective", "optimizer"]
    parts = [(f"sparse n={b} - n={a}", _pooled(_mode(long, "sparse", b), _mode(long, "sparse", a),
                                               on)) for a, b in zip(ns[:-1], ns[1:])]
    parts = [p for p in parts if len(p[1])]
    return parts, f"sparse n in {ns}" if ns else ""


def _defended(df):
    """Per seed R_def, R_atk and R_clean of each defended gradient-attack cell whose drop (cell
    means) is at least the recovery floor: long, with columns victim, task, objective,
    optimizer, eps, defense, adaptive, episode_seed, r_def, r_atk, r_clean."""
    if df is None or df.empty:
        return pd.DataFrame()
    d = df[(df["mode"] == "full") & df.source.isna()]
    keys = ["victim", "task", "objective", "optimizer", "eps", "defense", "adaptive"]
    s = d.groupby([*keys, "episode_seed"], dropna=False).score.mean().reset_index()
    und = s[s.defense.isna()]
    clean = und[und.eps == 0][["victim", "task", "episode_seed", "score"]].rename(
        columns={"score": "r_clean"})
    atk = und[und.eps > 0].drop(columns=["defense", "adaptive"]).rename(columns={"score": "r_atk"})
    dfd = s[s.defense.notna() & (s.eps > 0) & s.objective.isin(GRADIENT)].rename(
        columns={"score": "r_def"})
    m = dfd.merge(atk, on=["victim", "task", "objective", "optimizer", "eps", "episode_seed"]) \
        .merge(clean, on=["victim", "task", "episode_seed"])
    if m.empty:
        return m
    drop = (m.r_clean - m.r_atk).groupby([m[k] for k in keys], dropna=False).transform("mean")
    m = m[(drop >= metrics.RECOVERY_MIN_DROP) & (drop > 0)]
    pairs = analysis.kept_pairs(m.groupby(["victim", "task"]).r_clean.mean().rename("r0")
                                .reset_index().assign(objective="none", optimizer="none",
                                                      nauc=np.nan))
    return m[[(v, t) in pairs for v, t in zip(m.victim, m.task)]]


def _per_seed(m: pd.DataFrame, value: pd.Series, keys) -> pd.Series:
    return value.groupby([m[k] for k in keys] + [m.episode_seed], dropna=False).mean() \
        .groupby("episode_seed").mean()


def defenses_recover(frames) -> tuple[list, str]:
    m = _defended(frames["04"])
    if m.empty:
        return [], ""
    m = m[~m.adaptive.astype(bool)]
    if m.empty:
        return [], ""
    keys = ["victim", "task", "objective", "optimizer", "eps", "defense"]
    rec = metrics.pooled_recovery(m.r_def, m.r_atk, m.r_clean)
    return ([("R_def - R_atk (naive)", _per_seed(m, m.r_def - m.r_atk, keys)),
             ("R_clean - R_def (naive)", _per_seed(m, m.r_clean - m.r_def, keys))],
            f"pooled naive recovery {rec:.3f}")


def adaptive_lowers(frames) -> tuple[list, str]:
    m = _defended(frames["04"])
    if m.empty:
        return [], ""
    keys = ["victim", "task", "objective", "optimizer", "eps", "defense"]
    naive = m[~m.adaptive.astype(bool)]
    adapt = m[m.adaptive.astype(bool)]
    both = naive.merge(adapt, on=[*keys, "episode_seed"], suffixes=("_n", "_a"))
    if both.empty:
        return [], ""
    d = _per_seed(both, both.r_def_n - both.r_def_a, keys)
    return [("R_def(naive) - R_def(adaptive)", d)], ""


def transfer_weaker(frames) -> tuple[list, str]:
    df = frames["05"]
    if df is None or df.empty:
        return [], ""
    long = _naucs(df, ("source",), "undefended full-frame")
    white = long[long.source.isna()].drop(columns="source")
    moved = long[long.source.notna()].drop(columns="source")
    d = _pooled(moved, white, ["victim", "task", "objective", "optimizer"])
    return ([("transferred - white-box", d)] if len(d) else []), ""


def vsa_pea_strongest(frames) -> tuple[list, str]:
    long = _naucs(frames["02"])
    long = long[long.objective.isin(GRADIENT)]
    per = long.groupby(["victim", "task", "objective", "episode_seed"]).nauc.mean().reset_index()
    wide = per.pivot_table(index=["victim", "task", "episode_seed"], columns="objective",
                           values="nauc")
    if not set(STRONGEST) <= set(wide.columns) or len(set(wide.columns) - set(STRONGEST)) == 0:
        return [], ""
    others = [c for c in wide.columns if c not in STRONGEST]
    gap = wide[list(STRONGEST)].mean(axis=1) - wide[others].mean(axis=1)
    d = gap.dropna().groupby(["victim", "task", "episode_seed"]).mean().groupby(
        "episode_seed").mean()
    return ([("mean(VSA, PEA) - mean(others)", d)] if len(d) else []), \
        f"others: {', '.join(analysis.OBJECTIVE_LABELS.get(o, o) for o in others)}"


def ranking_first(frames) -> tuple[list, str]:
    """R2-Dreamer's weighted ranking score minus each other victim's, seed by seed: the
    mapping (each dimension's min-max and the full-frame range) fixed at the point estimate,
    so the score is linear in the per-seed dimensions (recovery: each seed's summed gain over
    the mean summed drop)."""
    full_df, modes_df, def_df = frames["02"], frames["03"], frames["04"]
    if any(f is None or f.empty for f in (full_df, modes_df, def_df)):
        return [], ""
    victims = analysis.ordered(_white_box(full_df).victim, analysis.AGENT_LABELS)
    if RANKING_FIRST not in victims or len(victims) < 2:
        return [], ""
    per_seed, seeds = analysis.seed_dimensions(full_df, modes_df, def_df, victims)
    import warnings

    with np.errstate(all="ignore"), warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # a dimension no victim has: NaN
        mean = np.nanmean(per_seed, axis=0)  # (victims, 5)
        rec_seed = per_seed[:, :, 3] / mean[None, :, 4]
    dims = np.column_stack([mean[:, 0], mean[:, 1], mean[:, 2], mean[:, 3] / mean[:, 4]])
    keep = [j for j in range(4) if not np.isnan(dims[:, j]).any()]
    missing = [analysis.RANKING_DIMENSIONS[j] for j in range(4) if j not in keep]
    if missing:  # the paper's ranking has all four dimensions: a partial one is another claim
        return [], f"{', '.join(missing)} undefined or absent"
    w = np.asarray(metrics.RANKING_WEIGHTS)[keep]
    w = w / w.sum()
    lo, hi = dims[:, 0].min(), dims[:, 0].max()
    cmin, span = dims.min(axis=0), dims.max(axis=0) - dims.min(axis=0)
    seed_dims = np.stack([per_seed[:, :, 0], per_seed[:, :, 1], per_seed[:, :, 2], rec_seed],
                         axis=-1)  # (seeds, victims, 4)
    with np.errstate(all="ignore"):
        unit = np.where(span > 0, (seed_dims - cmin) / np.where(span > 0, span, 1), 0.5)
    score = (lo + unit * (hi - lo))[:, :, keep] @ w  # (seeds, victims)
    i = victims.index(RANKING_FIRST)
    parts = [(f"R2-Dreamer - {analysis.AGENT_LABELS.get(v, v)}",
              pd.Series(score[:, i] - score[:, j], index=seeds))
             for j, v in enumerate(victims) if j != i]
    return parts, "ranks these checkpoints (one training run per agent and task), not algorithms"


# ------------------------------------------------------------------------ the registry

FINDINGS: tuple[Finding, ...] = (
    Finding("gradient > random",
            "the gradient objectives reduce returns much more than random noise of the same "
            "budget (§6.1)",
            "per seed: mean over victim, task, objective, optimizer of nAUC(objective) - "
            "nAUC(random)", "mean >= 0", "less", 0.0, "02",
            "02: a gradient objective and random noise on the same victim-task pairs",
            gradient_vs_random),
    Finding("PGD >= FGSM",
            "the multi-step optimizer is at least as damaging as the single-step one (§4.2)",
            "per seed: mean over victim, task, objective of nAUC(PGD) - nAUC(FGSM)",
            f"mean >= {analysis.STRENGTH_MARGIN} (delta)", "less", analysis.STRENGTH_MARGIN,
            "02", "02: optimizers fgsm and pgd on the same cells", pgd_vs_fgsm),
    Finding("full <= first-half <= second-half",
            "full-frame attacks are the most damaging, first-half more than second-half (§6.2)",
            "per seed: mean over pairs of nAUC(full) - nAUC(first-half) and of "
            "nAUC(first-half) - nAUC(second-half); intersection-union", "either mean >= 0",
            "less", 0.0, "03", "03: modes full, first_half and second_half", temporal_order),
    Finding("sparse weakens with n",
            "sparse attacks weaken as the interval n grows (§6.2)",
            "per seed: mean over pairs of nAUC(sparse n') - nAUC(sparse n), each consecutive "
            "n < n'; intersection-union", "some mean <= 0", "greater", 0.0, "03",
            "03: at least two sparse:N modes", sparse_weakens),
    Finding("defenses partly recover",
            "input defenses recover part, not all, of the naive attacks' damage (§6.3)",
            "per seed: mean over defended naive cells of R_def - R_atk and of R_clean - R_def; "
            "intersection-union", "either mean <= 0", "greater", 0.0, "04",
            "04: defended naive cells whose undefended attack removed >= "
            f"{metrics.RECOVERY_MIN_DROP}", defenses_recover),
    Finding("adaptive lowers recovery",
            "defense-aware (adaptive) attacks lower the recovery (§6.3, Eq. 17)",
            "per seed: mean over defended cells of R_def(naive) - R_def(adaptive) (the recovery "
            "gap times the cell's drop)", "mean <= 0", "greater", 0.0, "04",
            "04: naive and adaptive cells of the same attack and defense", adaptive_lowers),
    Finding("transfer < white-box",
            "a transferred attack is weaker than the target's own white-box attack (§6.4)",
            "per seed: mean over target, task, objective, optimizer, source of "
            "nAUC(transferred) - nAUC(white-box)", "mean <= 0", "greater", 0.0, "05",
            "05: transferred (source) and white-box cells of the same target", transfer_weaker),
    Finding("VSA/PEA strongest",
            "value suppression (VSA) and policy entropy (PEA) are most often the strongest "
            "objective (Table 3)",
            "per seed: mean over victim-task pairs of mean nAUC(VSA, PEA) - mean nAUC(other "
            "gradient objectives), optimizers averaged", "mean >= 0", "less", 0.0, "02",
            "02: value_suppression, policy_entropy and another gradient objective",
            vsa_pea_strongest),
    Finding("R2-Dreamer ranks first",
            "R2-Dreamer obtains the highest weighted robustness score (Fig. 10)",
            "per seed: R2-Dreamer's weighted score minus each other victim's, the mapping fixed "
            "at the point estimate; intersection-union", "some mean <= 0", "greater", 0.0, "07",
            "02-04: R2-Dreamer and another victim; full-frame, first-half, sparse:2, defenses",
            ranking_first),
)


# ------------------------------------------------------------------------ the table

COLUMNS = ["finding", "claim", "statistic", "null", "estimate", "interval", "n", "p", "p (Holm)",
           "verdict", "MDE", "note"]


def _frames(results) -> dict:
    """``results``: one episode frame (every finding reads it), or a mapping from notebook
    ("02", "02_attack_objectives", ...) to its frame."""
    if isinstance(results, pd.DataFrame):
        return {k: results for k in NOTEBOOKS}
    out = {k: None for k in NOTEBOOKS}
    for key, df in (results or {}).items():
        short = str(key)[:2]
        if short in out:
            out[short] = df
    return out


def _evaluate(f: Finding, frames: dict) -> dict:
    needs = ("02", "03", "04") if f.notebook == "07" else (f.notebook,)
    row = dict(finding=f.name, claim=f.claim, statistic=f.statistic, null=f.null,
               estimate=np.nan, interval="", n=0, p=np.nan, p_opposite=np.nan, MDE=np.nan,
               note="")
    if any(frames.get(k) is None or frames[k].empty for k in needs):
        row.update(verdict="not measured", note=f"needs {f.needs}")
        return row
    parts, note = f.compute(frames)
    parts = [(label, s.dropna()) for label, s in parts if len(s.dropna())]
    if not parts:
        row.update(verdict="not measured", note=f"needs {f.needs}" + (f" ({note})" if note else ""))
        return row
    opposite = "greater" if f.direction == "less" else "less"
    p_claim = [metrics.one_sided_p(s.to_numpy(), f.margin, f.direction) for _, s in parts]
    p_opp = [metrics.one_sided_p(s.to_numpy(), f.margin, opposite) for _, s in parts]
    b = int(np.argmax(p_claim))  # the component that decides an intersection-union test
    label, s = parts[b]
    v = s.to_numpy(dtype=float)
    iv = metrics.interval(v, "continuous")
    sd = float(np.std(v, ddof=1)) if len(v) > 1 else np.nan
    mde = (metrics.minimum_detectable_effect(sd, len(v), POWER, ALPHA)
           if np.isfinite(sd) and sd > 0 and len(v) >= 2 else np.nan)
    comps = "; ".join(f"{lab} {x.mean():+.3f} (n {len(x)})" for lab, x in parts)
    row.update(estimate=float(v.mean()), interval=f"[{iv.lo:.3f}, {iv.hi:.3f}] ({iv.method}, "
               f"n={iv.n})", n=len(v), p=float(max(p_claim)),
               p_opposite=float(min(1.0, len(parts) * min(p_opp))), MDE=mde,
               note="; ".join(x for x in (comps if len(parts) > 1 else "", note) if x),
               verdict=None, _label=label)
    return row


def table(results, notebook: str | None = None, alpha: float = ALPHA) -> pd.DataFrame:
    """The findings table: one row per finding of :data:`FINDINGS` (only those reading
    ``notebook``, e.g. "02", when given; the family Holm adjusts over is then that notebook's
    rows), with the estimate (the deciding component's mean over seeds), its interval
    (:func:`arb4wm.metrics.interval`, method and n named), n (seeds), p (raw, one-sided in the
    paper's direction), p (Holm), verdict, MDE (the smallest true effect beyond the margin the
    test detects with power 0.8 at this n and SD) and a note. ``results``: an episode frame or
    a mapping from notebook to frame (:func:`arb4wm.notebook.load_results`' ``frames``)."""
    frames = _frames(results)
    _MEMO.clear()
    chosen = [f for f in FINDINGS if notebook is None or f.notebook == str(notebook)[:2]]
    try:
        rows = [_evaluate(f, frames) for f in chosen]
    finally:
        _MEMO.clear()
    p = np.array([r["p"] for r in rows], dtype=float)
    q = np.array([r["p_opposite"] for r in rows], dtype=float)
    p_holm, q_holm = metrics.holm(p), metrics.holm(q)
    for r, ph, qh, f in zip(rows, p_holm, q_holm, chosen):
        r["p (Holm)"] = ph
        if r["verdict"] == "not measured":
            continue
        if r["n"] < MIN_SEEDS:  # a claim needs >= 10 seeds: t's level is not trusted below
            r["verdict"] = "unresolved"
            r["note"] = "; ".join(x for x in (r["note"], f"n = {r['n']} < {MIN_SEEDS} seeds: no "
                                              f"verdict (p (Holm) {ph:.3g})") if x)
        elif ph <= alpha:
            r["verdict"] = "holds"
        elif qh <= alpha:
            r["verdict"] = "contradicted"
            r["note"] = "; ".join(x for x in (r["note"], f"opposite p (Holm) {qh:.3g}") if x)
        else:
            r["verdict"] = "unresolved"
            r["note"] = "; ".join(x for x in (r["note"], f"MDE {r['MDE']:.3f} at n={r['n']} "
                                              f"beyond the margin {f.margin:g}") if x)
        if f.notebook == "07" and "checkpoints" not in r["note"]:
            r["note"] += "; ranks these checkpoints, not algorithms"
    out = pd.DataFrame(rows).reindex(columns=COLUMNS)
    out.attrs["caption"] = (f"Findings: one-sided tests over seeds, Holm-adjusted over these "
                            f"{len(rows)} rows at {alpha:g}; MDE at power {POWER:g}.")
    return out


def markdown(t: pd.DataFrame) -> str:
    """The findings table as Markdown (its caption first)."""
    cols = ["finding", "verdict", "estimate", "interval", "n", "p", "p (Holm)", "MDE", "note"]

    def fmt(v):
        if isinstance(v, float):
            return "" if np.isnan(v) else (f"{v:.3g}" if abs(v) < 1e-3 and v else f"{v:.3f}")
        return str(v).replace("|", "\\|")

    lines = [t.attrs.get("caption", ""), "", "| " + " | ".join(cols) + " |",
             "|" + "---|" * len(cols)]
    for _, r in t.iterrows():
        lines.append("| " + " | ".join(fmt(r[c]) for c in cols) + " |")
    return "\n".join(lines)


def show(results, notebook: str | None = None) -> pd.DataFrame:
    """Display a notebook's findings rows as Markdown (in a notebook) and return them."""
    from IPython.display import Markdown, display

    t = table(results, notebook)
    if t.empty:
        display(Markdown(f"No finding of the registry reads notebook {notebook}."))
    else:
        display(Markdown(markdown(t)))
    return t
