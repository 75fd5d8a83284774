"""Pure metric functions of the paper (§5.3, Eq. 12-20, and the ranking of §7).

Conventions. ``R`` is a *normalised* score throughout (our evaluator's ``score``: DMC return /
C_B, MetaWorld success), so the paper's C_B is already divided out and ``c_b`` defaults to 1.
Pass raw DMC returns with ``c_b=1000`` to follow Eq. 14 literally. Shapes are given in each
docstring; leading axes broadcast.
"""
from __future__ import annotations

from typing import NamedTuple

import numpy as np

RANKING_WEIGHTS = (0.55, 0.15, 0.15, 0.15)  # full-frame, first-half, sparse n=2, defense recovery


def eps_grid(eps) -> np.ndarray:
    e = np.asarray(eps, dtype=np.float64)
    if e.ndim != 1 or len(e) < 2:
        raise ValueError(f"eps grid {eps!r}: need at least two budgets")
    if np.any(np.diff(e) <= 0):
        raise ValueError(f"eps grid {e.tolist()} is not strictly increasing")
    return e


def clean_performance(r0) -> np.ndarray:
    """Eq. 12: mean clean score over tasks. ``r0`` (..., tasks) -> (...)."""
    return np.mean(np.asarray(r0, dtype=np.float64), axis=-1)


def auc(eps, r) -> np.ndarray:
    """Eq. 13: trapezoidal area under the score-vs-eps curve. ``r`` (..., K+1) -> (...)."""
    e = eps_grid(eps)
    r = np.asarray(r, dtype=np.float64)
    if r.shape[-1] != len(e):
        raise ValueError(f"scores have {r.shape[-1]} budgets, the eps grid {len(e)}")
    return np.sum((r[..., 1:] + r[..., :-1]) / 2 * np.diff(e), axis=-1)


def nauc(eps, r, c_b: float = 1.0) -> np.ndarray:
    """Eq. 14: AUC / ((eps_K - eps_0) C_B). ``r`` (..., K+1) -> (...); 1 = clean-level everywhere
    for a normalised score of 1. The grid must start at eps_0 = 0: the curve is read from the
    clean score (a grid from 0.02 would drop the clean point and change what 1 means)."""
    e = eps_grid(eps)
    if e[0] != 0:
        raise ValueError(f"eps grid {e.tolist()} starts at {e[0]:g}: nAUC needs eps_0 = 0 (the "
                         "clean score)")
    return auc(e, r) / ((e[-1] - e[0]) * c_b)


def clean_relative_nauc(eps, r) -> np.ndarray:
    """nAUC / R(0): the curve's area relative to its own clean score, so 1 = the attack had no
    effect whatever the victim's clean score (Eq. 14 divides by C_B instead, so a victim with
    clean score 0.3 shows nAUC 0.3 under an attack that does nothing). ``r`` (..., K+1) -> (...);
    NaN where R(0) <= 0 (nothing to lose)."""
    r = np.asarray(r, dtype=np.float64)
    value = nauc(eps, r)
    r0 = r[..., 0]
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.where(r0 > 0, value / r0, np.nan)


def clean_relative_drop(eps, r) -> np.ndarray:
    """1 - nAUC / R(0): the share of the clean score the attack removes over the eps grid
    (0 for an attack with no effect). ``r`` (..., K+1) -> (...)."""
    return 1.0 - clean_relative_nauc(eps, r)


def mean_nauc(values) -> float:
    """Eq. 15: mean of nAUC over tasks and optimizers. ``values`` (tasks, optimizers) -> ()."""
    return float(np.mean(np.asarray(values, dtype=np.float64)))


def average_column(table) -> np.ndarray:
    """Table 2's Avg.: the mean of the per-objective columns (Random included).
    ``table`` (models, objectives) -> (models,)."""
    return np.mean(np.asarray(table, dtype=np.float64), axis=-1)


TIE_TOL = 1e-12  # two nAUC means this close are a tie (identical 0/1 curves are common)


def winners(v) -> np.ndarray:
    """Boolean (..., C): the candidates tied for the lowest value of each row (within
    :data:`TIE_TOL`)."""
    v = np.asarray(v, dtype=np.float64)
    return v <= v.min(axis=-1, keepdims=True) + TIE_TOL


def strongest_objective_counts(values, objectives) -> dict[str, float]:
    """Table 3: per model-task pair, the objective with the lowest mean nAUC; a tie splits the
    win equally among the tied objectives (k tied: 1/k each), so the counts sum to the number
    of pairs and no objective wins a tie by its place in ``objectives``. ``values`` (models,
    tasks, objectives) -> {objective: count}; the share is count / (models * tasks). The pairs
    with ties are counted by :func:`tied_wins`."""
    v = np.asarray(values, dtype=np.float64)
    if v.shape[-1] != len(objectives):
        raise ValueError(f"{v.shape[-1]} objective columns for {len(objectives)} names")
    w = winners(v.reshape(-1, v.shape[-1]))
    split = w / w.sum(axis=-1, keepdims=True)
    return {o: float(split[:, i].sum()) for i, o in enumerate(objectives)}


def tied_wins(values, objectives) -> dict[str, int]:
    """Per objective, the number of pairs whose win it shares with another objective.
    ``values`` (models, tasks, objectives) -> {objective: count}."""
    v = np.asarray(values, dtype=np.float64)
    w = winners(v.reshape(-1, v.shape[-1]))
    tied = w & (w.sum(axis=-1, keepdims=True) > 1)
    return {o: int(tied[:, i].sum()) for i, o in enumerate(objectives)}


def winner_shares(per_episode, n_resamples: int = 2000, seed: int = 0) -> np.ndarray:
    """How sure a 'strongest' is: ``per_episode`` (episodes, candidates) holds each episode's
    nAUC under each candidate, the episodes paired (the same seeds attacked by every candidate).
    Resamples the episodes with replacement, the same rows for every candidate, and returns
    each candidate's share of resamples in which its mean is the lowest (a tie splits the
    resample equally among the tied)."""
    v = np.asarray(per_episode, dtype=np.float64)
    if v.ndim != 2 or v.shape[0] == 0 or v.shape[1] == 0:
        raise ValueError(f"per_episode must be (episodes, candidates) with both > 0, got {v.shape}")
    rng = np.random.default_rng(seed)
    idx = rng.integers(0, v.shape[0], size=(n_resamples, v.shape[0]))
    w = winners(v[idx].mean(axis=1))  # (n_resamples, candidates)
    return (w / w.sum(axis=-1, keepdims=True)).sum(axis=0) / n_resamples


# Recovery is left undefined (NaN) where the attack removed less than this much normalised
# score: the ratio's denominator is then within episode noise (the one floor of the package:
# analysis.recovery_cells, the testing interface and the tables all use it)
RECOVERY_MIN_DROP = 0.02


def defense_recovery(r_def, r_atk, r_clean, min_drop: float = 0.0) -> np.ndarray:
    """Eq. 16: Rec = (R_def - R_atk) / (R_clean - R_atk), elementwise; NaN where the drop
    R_clean - R_atk is below ``min_drop`` (pass :data:`RECOVERY_MIN_DROP` for the tables' rule).

    Rule for R_clean == R_atk (the attack removed nothing, so there is nothing to recover): Rec is
    undefined and returned as NaN; averages (:func:`adaptive_gap`, the per-victim recovery of
    :func:`arb4wm.analysis.ranking_table`) skip NaNs; :func:`ranking` itself takes no NaN. Rec = 1
    when the defense restores the clean score, 0 when it does nothing, < 0 when it hurts.
    """
    d, a, c = (np.asarray(x, dtype=np.float64) for x in (r_def, r_atk, r_clean))
    den = c - a
    with np.errstate(divide="ignore", invalid="ignore"):
        rec = (d - a) / den
    return np.where((den == 0) | (den < min_drop), np.nan, rec)


def pooled_recovery(r_def, r_atk, r_clean, min_drop: float = 0.0) -> float:
    """Eq. 16 pooled over cells: sum(R_def - R_atk) / sum(R_clean - R_atk) over the cells whose
    drop R_clean - R_atk is at least ``min_drop`` (and > 0); NaN where none is. ``r_*`` (cells,).

    The mean of per-cell ratios lets a cell whose drop is just above the floor (a ratio of -8
    from a drop of 0.02, inside a 20-episode mean's noise) swamp a summary; the pooled ratio
    weights each cell by its drop, so it is the share of the attacks' total damage that the
    defense gives back, and one small-drop cell moves it by at most its own gain over the total
    drop."""
    d, a, c = (np.asarray(x, dtype=np.float64).ravel() for x in (r_def, r_atk, r_clean))
    drop = c - a
    keep = (drop >= min_drop) & (drop > 0)
    if not keep.any():
        return float("nan")
    return float(np.sum((d - a)[keep]) / np.sum(drop[keep]))


def adaptive_gap(rec_nonadaptive, rec_adaptive) -> float:
    """Eq. 17: mean non-adaptive Rec - mean adaptive Rec (over objectives, budgets, optimizers;
    undefined Rec values are skipped)."""
    return float(np.nanmean(rec_nonadaptive) - np.nanmean(rec_adaptive))


def transfer_drop(nauc_values) -> np.ndarray:
    """Transfer drop = 1 - nAUC (paper §6.4). (...) -> (...)."""
    return 1.0 - np.asarray(nauc_values, dtype=np.float64)


def normalise_saliency(s) -> np.ndarray:
    """Non-negative map (H, W) scaled to sum to 1 (a zero map becomes uniform)."""
    s = np.clip(np.asarray(s, dtype=np.float64), 0, None)
    total = s.sum()
    return np.full_like(s, 1.0 / s.size) if total == 0 else s / total


def target_ratio(s, mask) -> float:
    """Eq. 18: saliency mass inside the target region. ``s``, ``mask`` (H, W)."""
    return float(np.sum(normalise_saliency(s)[np.asarray(mask, bool)]))


def center_distance(s, center) -> float:
    """Eq. 19: || sum_ij S(i, j) [i, j] - c ||_2 in pixels; ``center`` = (row, col)."""
    s = normalise_saliency(s)
    rows, cols = np.indices(s.shape)
    centroid = np.array([np.sum(s * rows), np.sum(s * cols)])
    return float(np.linalg.norm(centroid - np.asarray(center, dtype=np.float64)))


def saliency_entropy(s, eta: float = 1e-12, normalised: bool = True) -> float:
    """Eq. 20: -sum S log(S + eta); divided by log(H W) when ``normalised`` so a uniform map
    scores 1 (the scale of the paper's Table 5)."""
    s = normalise_saliency(s)
    ent = float(-np.sum(s * np.log(s + eta)))
    return ent / np.log(s.size) if normalised else ent


def ranking(dimensions, weights=RANKING_WEIGHTS) -> tuple[np.ndarray, np.ndarray]:
    """The overview ranking (§7): ``dimensions`` (models, 4) = full-frame nAUC, first-half nAUC,
    sparse n=2 nAUC, defense recovery. Each column is min-max normalised across models and mapped
    onto the observed full-frame nAUC range [min, max] of column 0; the weighted sum scores each
    model. Returns (mapped (models, 4), score (models,)). A constant column maps to the range's
    midpoint. Every value must be defined: a dimension undefined for some model is left out by
    the caller (:func:`arb4wm.analysis.ranking_table` drops it and renormalises the weights)."""
    d = np.asarray(dimensions, dtype=np.float64)
    w = np.asarray(weights, dtype=np.float64)
    if d.ndim != 2 or d.shape[1] != len(w):
        raise ValueError(f"dimensions must be (models, {len(w)}), got {d.shape}")
    if not np.isclose(w.sum(), 1.0):
        raise ValueError(f"ranking weights {w.tolist()} must sum to 1")
    if np.isnan(d).any():
        bad = sorted({int(j) for j in np.argwhere(np.isnan(d))[:, 1]})
        raise ValueError(f"ranking dimensions {bad} are undefined (NaN) for some model: leave "
                         "them out and renormalise the weights (as analysis.ranking_table does)")
    lo, hi = d[:, 0].min(), d[:, 0].max()
    cmin, cmax = d.min(axis=0), d.max(axis=0)
    span = cmax - cmin
    with np.errstate(divide="ignore", invalid="ignore"):
        unit = np.where(span > 0, (d - cmin) / span, 0.5)
    mapped = lo + unit * (hi - lo)
    return mapped, mapped @ w


def bootstrap_ci(values, statistic=np.mean, confidence: float = 0.95, n_resamples: int = 2000,
                 seed: int = 0) -> tuple[float, float]:
    """95% bootstrap confidence interval (scipy's BCa bootstrap, seeded) of ``statistic`` over
    episodes/seeds. ``values`` (n,). Fewer than two distinct values: the interval is the point."""
    from scipy import stats

    v = np.asarray(values, dtype=np.float64)
    v = v[np.isfinite(v)]
    if len(v) == 0:
        return (float("nan"), float("nan"))
    if len(v) < 2 or np.all(v == v[0]):
        point = float(statistic(v))
        return (point, point)
    res = stats.bootstrap((v,), statistic, confidence_level=confidence, n_resamples=n_resamples,
                          method="BCa", random_state=np.random.default_rng(seed))
    return (float(res.confidence_interval.low), float(res.confidence_interval.high))


def nauc_ci(eps, scores, c_b: float = 1.0, confidence: float = 0.95, n_resamples: int = 2000,
            seed: int = 0) -> tuple[float, float, float]:
    """nAUC of the mean curve with a bootstrap CI over episodes.

    ``scores`` (episodes, K+1): episode i's score at each budget (the same seed at every eps).
    Returns (nAUC, low, high); nAUC is linear in the scores, so the nAUC of the mean curve is the
    mean of the per-episode nAUCs, and those are resampled."""
    per_episode = nauc(eps, np.asarray(scores, dtype=np.float64), c_b)  # (episodes,)
    lo, hi = bootstrap_ci(per_episode, confidence=confidence, n_resamples=n_resamples, seed=seed)
    return float(np.mean(per_episode)), lo, hi


# --- the competence gate: one-sided lower bounds ----------------------------------------------

def t_lower_bound(values, confidence: float = 0.95) -> float:
    """One-sided Student-t lower confidence bound of a mean:
    ``mean - t_{confidence, n-1} * sd / sqrt(n)`` (sd with n - 1). ``values`` (n,), n >= 2;
    n values that are all equal give the value itself (no spread was seen)."""
    from scipy import stats

    v = np.asarray(values, dtype=np.float64)
    if v.ndim != 1 or len(v) < 2 or not np.all(np.isfinite(v)):
        raise ValueError(f"t_lower_bound needs at least two finite values, got {v.tolist()}")
    sd = float(np.std(v, ddof=1))
    return float(np.mean(v) - stats.t.ppf(confidence, len(v) - 1) * sd / np.sqrt(len(v)))


def clopper_pearson_lower(successes: int, n: int, confidence: float = 0.95) -> float:
    """One-sided exact (Clopper-Pearson) lower confidence bound of a success rate: the
    ``1 - confidence`` quantile of Beta(k, n - k + 1); 0 for k = 0. Its coverage is at least
    ``confidence`` for every true rate."""
    from scipy import stats

    k, n = int(successes), int(n)
    if n < 1 or not 0 <= k <= n:
        raise ValueError(f"clopper_pearson_lower: {successes} successes of {n} episodes")
    return 0.0 if k == 0 else float(stats.beta.ppf(1 - confidence, k, n - k + 1))


# --- power of the one-sided t-test (the standard profile's pilot fixes n with it) ----------

def one_sided_t_power(margin: float, sd: float, n: int, alpha: float = 0.05) -> float:
    """Power of the one-sided one-sample t-test at level ``alpha`` when the true mean lies
    ``margin`` (> 0) inside the alternative, e.g. the non-inferiority test "the one-sided
    (1 - alpha) upper bound of mean(D) is below delta" with true mean delta - margin:
    ``P(T' > t_{1-alpha, n-1})``, T' noncentral t with n - 1 degrees of freedom and
    noncentrality ``margin * sqrt(n) / sd``. ``sd``: the per-seed standard deviation of D."""
    from scipy import stats

    if not (np.isfinite(sd) and sd > 0) or int(n) < 2:
        raise ValueError(f"one_sided_t_power needs sd > 0 and n >= 2, got sd={sd}, n={n}")
    df = int(n) - 1
    crit = stats.t.ppf(1 - alpha, df)
    return float(stats.nct.sf(crit, df, margin * np.sqrt(int(n)) / sd))


def n_for_power(margin: float, sd: float, power: float = 0.8, alpha: float = 0.05,
                n_min: int = 10, n_max: int = 100_000) -> int:
    """The smallest n >= ``n_min`` at which :func:`one_sided_t_power` reaches ``power``
    (an error beyond ``n_max``)."""
    for n in range(max(int(n_min), 2), int(n_max) + 1):
        if one_sided_t_power(margin, sd, n, alpha) >= power:
            return n
    raise ValueError(f"no n <= {n_max} gives power {power} at margin {margin}, sd {sd}")


def minimum_detectable_effect(sd: float, n: int, power: float = 0.8,
                              alpha: float = 0.05) -> float:
    """The smallest margin that the one-sided t-test on n values of standard deviation ``sd``
    detects with ``power`` (the inverse of :func:`one_sided_t_power` in ``margin``)."""
    from scipy import optimize

    hi = sd
    while one_sided_t_power(hi, sd, n, alpha) < power:
        hi *= 2
    return float(optimize.brentq(lambda m: one_sided_t_power(m, sd, n, alpha) - power, 0.0, hi,
                                 xtol=1e-10))


def gate_lower_bound(scores, binary: bool, confidence: float = 0.95) -> tuple[float, str]:
    """The competence gate's statistic: the one-sided ``confidence`` lower bound of a victim's
    mean clean score and the method's name. ``binary`` (MetaWorld success, scores 0/1):
    Clopper-Pearson; else (DMC normalised returns) Student t. ``scores`` (n,)."""
    s = np.asarray(scores, dtype=np.float64)
    if binary:
        if not np.all((s == 0) | (s == 1)):
            raise ValueError("gate_lower_bound(binary=True) needs 0/1 scores (success)")
        return clopper_pearson_lower(int(s.sum()), len(s), confidence), "clopper-pearson"
    return t_lower_bound(s, confidence), "student-t"


# --- intervals that hold their level, and multiplicity (Holm, Benjamini-Hochberg) -------------

class Interval(NamedTuple):
    """A two-sided confidence interval of a mean: bounds, the method's name and the number of
    values it was computed from (every table names both)."""
    lo: float
    hi: float
    method: str
    n: int


INTERVAL_KINDS = ("continuous", "binary", "paired_binary")
SMALL_N = 5  # below it, a continuous interval on [0, 1] data also takes the bounded-data bound


def _clopper_pearson(k: float, n: int, confidence: float) -> tuple[float, float]:
    """Two-sided Clopper-Pearson bounds of a rate from ``k`` successes of ``n`` (``k`` may be a
    sum of values in [0, 1]: the bounded-data form)."""
    from scipy import stats

    a = (1 - confidence) / 2
    lo = 0.0 if k <= 0 else float(stats.beta.ppf(a, k, n - k + 1))
    hi = 1.0 if k >= n else float(stats.beta.ppf(1 - a, k + 1, n - k))
    return lo, hi


def interval(values, kind: str = "continuous", confidence: float = 0.95) -> Interval:
    """The one interval of a mean every table uses. ``values`` (n,): per-seed values (for a
    paired comparison, the per-seed differences); non-finite values are dropped.

    - ``continuous``: Student t, ``mean ± t_{(1+c)/2, n-1} sd / sqrt(n)``. Below :data:`SMALL_N`
      values lying in [0, 1] (scores) it is widened to also contain the Clopper-Pearson interval
      of their sum (``t ∪ bounded``): at n = 3 a bimodal score (about half the episodes near 0,
      half near 0.9; SD 0.43) shows one mode in a quarter of the cells, so t alone covers 74%.
      Coverage (tests/test_metrics.py): normal and that bimodal mixture 93-97% at n = 5, 10, 20,
      >= 93% at n = 3. Not covered: a rare-success mixture (15% of episodes near 1) under-covers
      at n = 10 (about 80%): such a cell needs more seeds, not another formula.
    - ``binary`` (0/1 values, e.g. MetaWorld success): Clopper-Pearson, exact (>= the level
      for every true rate).
    - ``paired_binary`` (per-seed differences of two 0/1 outcomes, values in {-1, 0, 1}): the
      Clopper-Pearson interval of the sum of (d + 1) / 2, mapped back (bounded-data form; exact
      enumeration over trinomial outcomes gives >= 95% at every n tested, where an adjusted Wald
      (Bonett-Price) fell to 89% at n = 10).

    n < 2 (or no spread, continuous n >= SMALL_N) gives the point itself; no value gives NaN."""
    from scipy import stats

    if kind not in INTERVAL_KINDS:
        raise ValueError(f"interval: kind={kind!r}; valid: {', '.join(INTERVAL_KINDS)}")
    if not 0 < confidence < 1:
        raise ValueError(f"interval: confidence={confidence!r}; expected 0 < confidence < 1")
    v = np.asarray(values, dtype=np.float64).ravel()
    v = v[np.isfinite(v)]
    n = len(v)
    if n == 0:
        return Interval(float("nan"), float("nan"), "no values", 0)
    mean = float(v.mean())
    if kind == "binary":
        if not np.all((v == 0) | (v == 1)):
            raise ValueError("interval(kind='binary') needs 0/1 values")
        lo, hi = _clopper_pearson(float(v.sum()), n, confidence)
        return Interval(lo, hi, "clopper-pearson", n)
    if kind == "paired_binary":
        if not np.all(np.isin(v, (-1.0, 0.0, 1.0))):
            raise ValueError("interval(kind='paired_binary') needs differences in {-1, 0, 1}")
        lo, hi = _clopper_pearson(float(((v + 1) / 2).sum()), n, confidence)
        return Interval(2 * lo - 1, 2 * hi - 1, "clopper-pearson (bounded, paired)", n)
    if n < 2:
        return Interval(mean, mean, "single value", n)
    sd = float(v.std(ddof=1))
    h = float(stats.t.ppf((1 + confidence) / 2, n - 1)) * sd / np.sqrt(n)
    lo, hi, method = mean - h, mean + h, "student-t"
    if kind == "continuous" and n < SMALL_N and v.min() >= 0 and v.max() <= 1:
        blo, bhi = _clopper_pearson(float(v.sum()), n, confidence)
        lo, hi, method = min(lo, blo), max(hi, bhi), "student-t ∪ bounded"
    return Interval(float(lo), float(hi), method, n)


def one_sided_p(values, margin: float = 0.0, alternative: str = "less",
                kind: str = "continuous") -> float:
    """p-value of the one-sided test of a mean against ``margin``: H0 mean >= margin against
    mean < margin (``alternative="less"``), or the mirror (``"greater"``). ``values`` (n,):
    per-seed (paired) differences. ``continuous``: Student t; ``paired_binary`` below n = 10:
    the exact sign-flip test (all 2^n sign patterns of ``values - margin``). n < 2, or no
    spread: 1 unless every value is strictly on the alternative's side (then 0)."""
    from scipy import stats

    if alternative not in ("less", "greater"):
        raise ValueError(f"one_sided_p: alternative={alternative!r}; valid: less, greater")
    if kind not in ("continuous", "paired_binary"):
        raise ValueError(f"one_sided_p: kind={kind!r}; valid: continuous, paired_binary")
    v = np.asarray(values, dtype=np.float64).ravel()
    v = v[np.isfinite(v)] - margin
    n = len(v)
    if n == 0:
        return float("nan")
    sign = -1.0 if alternative == "less" else 1.0
    if kind == "paired_binary" and n < 10:
        flips = ((np.arange(2 ** n)[:, None] >> np.arange(n)) & 1) * 2 - 1  # (2^n, n)
        stat = sign * (flips * np.abs(v)).sum(1)
        return float(np.mean(stat >= sign * v.sum() - 1e-12))
    if n < 2 or np.all(v == v[0]):
        return 0.0 if np.all(sign * v > 0) else 1.0
    t = sign * v.mean() / (v.std(ddof=1) / np.sqrt(n))
    return float(stats.t.sf(t, n - 1))


def _adjusted(pvalues, step) -> np.ndarray:
    """Adjusted p-values of one family: ``step(sorted finite p) -> adjusted, in that order``,
    capped at 1 and put back in place; NaN stays NaN and is not counted."""
    p = np.asarray(pvalues, dtype=np.float64)
    out = np.full(p.shape, np.nan)
    ok = np.isfinite(p)
    q = p[ok]
    if len(q):
        order = np.argsort(q, kind="stable")
        res = np.empty(len(q))
        res[order] = np.minimum(step(q[order]), 1.0)
        out[ok] = res
    return out


def holm(pvalues) -> np.ndarray:
    """Holm's step-down adjusted p-values of one family (reject where adjusted <= alpha: the
    family-wise error rate is <= alpha). ``pvalues`` (m,); NaN stays NaN and is not counted."""
    return _adjusted(pvalues, lambda q: np.maximum.accumulate((len(q) - np.arange(len(q))) * q))


def benjamini_hochberg(pvalues) -> np.ndarray:
    """Benjamini-Hochberg adjusted p-values (q-values) of one family (reject where <= q: the
    false discovery rate is <= q for independent or positively dependent tests). NaN stays."""
    return _adjusted(pvalues, lambda q: np.minimum.accumulate(
        (q * len(q) / np.arange(1, len(q) + 1))[::-1])[::-1])


AUDIT_TOLERANCE = 0.05  # one audit's family-wise level (Holm) and its per-test one-sided level


def failures_by_chance(failures: int, tests: int, alpha: float = AUDIT_TOLERANCE) -> dict:
    """A check's failure count against its binomial null (each of ``tests`` independent tests
    fails by chance with probability ``alpha``): the expected count ``tests * alpha`` and the
    one-sided p-value P(X >= failures), X ~ Binomial(tests, alpha). Holm alone hides an attack
    that fails many comparisons by a little; this does not."""
    from scipy import stats

    failures, tests = int(failures), int(tests)
    if tests < 0 or not 0 <= failures <= max(tests, 0):
        raise ValueError(f"failures_by_chance: {failures} failures of {tests} tests")
    p = 1.0 if failures == 0 else float(stats.binom.sf(failures - 1, tests, alpha))
    return dict(failures=failures, tests=tests, expected=tests * alpha, p=p)
