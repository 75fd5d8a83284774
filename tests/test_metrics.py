"""Hand-computable checks of every metric (rliable-style small fixtures)."""
from __future__ import annotations

import functools

import numpy as np
import pandas as pd
import pytest

from arb4wm import metrics as M

# The paper's Table 2: Random, PDA, PEA, DCA, VSA, LDA, Avg. for 8 rows (MetaWorld, then DMC).
TABLE2 = np.array([
    [0.916, 0.509, 0.469, 0.548, 0.476, 0.478, 0.566],
    [0.873, 0.587, 0.468, 0.651, 0.497, 0.597, 0.612],
    [0.930, 0.519, 0.436, 0.656, 0.427, 0.571, 0.590],
    [0.626, 0.323, 0.302, 0.389, 0.268, 0.379, 0.381],
    [0.804, 0.340, 0.369, 0.402, 0.319, 0.355, 0.431],
    [0.819, 0.351, 0.381, 0.421, 0.350, 0.391, 0.452],
    [0.763, 0.319, 0.304, 0.382, 0.313, 0.354, 0.406],
    [0.597, 0.225, 0.243, 0.301, 0.210, 0.292, 0.311],
])


def test_table2_avg_is_the_mean_of_its_six_columns_random_included():
    np.testing.assert_allclose(M.average_column(TABLE2[:, :6]), TABLE2[:, 6], atol=6e-4)
    # without Random it would not match: the column really includes it
    assert not np.allclose(np.mean(TABLE2[:, 1:6], axis=1), TABLE2[:, 6], atol=6e-4)


def test_strongest_objective_counts_and_shares_over_80_pairs():
    objectives = ["PDA", "PEA", "DCA", "VSA", "LDA"]
    # 4 models x 20 tasks; build the paper's counts 12 / 28 / 4 / 32 / 4
    winners = [0] * 12 + [1] * 28 + [2] * 4 + [3] * 32 + [4] * 4
    v = np.ones((80, 5))
    v[np.arange(80), winners] = 0.1
    counts = M.strongest_objective_counts(v.reshape(4, 20, 5), objectives)
    assert counts == {"PDA": 12, "PEA": 28, "DCA": 4, "VSA": 32, "LDA": 4}
    shares = {k: c / 80 for k, c in counts.items()}
    assert shares["VSA"] == 0.40 and shares["PEA"] == 0.35 and sum(counts.values()) == 80
    # a tie splits the win (it went to the first objective in order before): five identical
    # columns give 1/5 each; two give 1/2 each and count as ties
    assert M.strongest_objective_counts(np.zeros((1, 1, 5)), objectives) == {o: 0.2 for o in objectives}
    two = np.array([[[0.3, 0.3, 0.9, 0.9, 0.9]], [[0.9, 0.1, 0.9, 0.9, 0.9]]])
    assert M.strongest_objective_counts(two, objectives) == dict(PDA=0.5, PEA=1.5, DCA=0, VSA=0, LDA=0)
    assert M.tied_wins(two, objectives) == dict(PDA=1, PEA=1, DCA=0, VSA=0, LDA=0)


def test_auc_and_nauc_of_linear_and_flat_curves():
    eps = [0.0, 0.02, 0.04, 0.08, 0.12, 0.16]
    flat = np.ones(6)
    assert M.auc(eps, flat) == pytest.approx(0.16)
    assert M.nauc(eps, flat) == pytest.approx(1.0)
    linear = 1 - np.asarray(eps) / 0.16  # 1 -> 0: area = half the rectangle
    assert M.auc(eps, linear) == pytest.approx(0.08)
    assert M.nauc(eps, linear) == pytest.approx(0.5)
    # raw DMC returns with C_B = 1000 give the same nAUC as normalised scores
    assert M.nauc(eps, 1000 * linear, c_b=1000) == pytest.approx(0.5)
    # broadcasting: (2, 3, K+1) -> (2, 3)
    assert M.nauc(eps, np.ones((2, 3, 6))).shape == (2, 3)
    with pytest.raises(ValueError, match="not strictly increasing"):
        M.nauc([0.0, 0.04, 0.02], [1, 1, 1])
    with pytest.raises(ValueError, match="3 budgets"):
        M.auc([0.0, 0.1], [1, 1, 1])


def test_clean_and_mean_nauc():
    assert M.clean_performance([0.9, 0.7, 0.8, 0.6]) == pytest.approx(0.75)
    np.testing.assert_allclose(M.clean_performance([[1, 0], [0.5, 0.5]]), [0.5, 0.5])
    assert M.mean_nauc([[0.2, 0.4], [0.6, 0.8]]) == pytest.approx(0.5)


def test_defense_recovery_and_adaptive_gap():
    assert M.defense_recovery(0.9, 0.3, 0.9) == 1.0  # defended = clean
    assert M.defense_recovery(0.3, 0.3, 0.9) == 0.0  # defended = attacked
    assert M.defense_recovery(0.6, 0.3, 0.9) == pytest.approx(0.5)
    assert M.defense_recovery(0.0, 0.3, 0.9) == pytest.approx(-0.5)  # the defense hurts
    assert np.isnan(M.defense_recovery(0.5, 0.9, 0.9))  # nothing to recover: undefined
    rec = M.defense_recovery([0.9, 0.6, 0.5], [0.3, 0.3, 0.9], [0.9, 0.9, 0.9])
    assert np.isfinite(rec[:2]).all() and np.isnan(rec[2])
    assert M.adaptive_gap([1.0, 0.5, np.nan], [0.25, 0.25]) == pytest.approx(0.5)
    # the package's one floor: a drop below RECOVERY_MIN_DROP leaves recovery undefined
    floor = M.RECOVERY_MIN_DROP
    assert np.isnan(M.defense_recovery(0.9, 0.9 - floor / 2, 0.9, floor))
    assert M.defense_recovery(0.9, 0.9 - floor, 0.9, floor) == pytest.approx(1.0)


def test_transfer_drop():
    np.testing.assert_allclose(M.transfer_drop([1.0, 0.25, 0.0]), [0.0, 0.75, 1.0])


def test_saliency_metrics():
    s = np.zeros((4, 4))
    s[1, 2] = 3.0
    s[2, 2] = 1.0
    mask = np.zeros((4, 4), bool)
    mask[1, 2] = True
    assert M.target_ratio(s, mask) == pytest.approx(0.75)
    # centroid = 0.75 * (1, 2) + 0.25 * (2, 2) = (1.25, 2)
    assert M.center_distance(s, (1.25, 2.0)) == pytest.approx(0.0)
    assert M.center_distance(s, (1.25, 5.0)) == pytest.approx(3.0)
    assert M.saliency_entropy(np.ones((8, 8))) == pytest.approx(1.0)  # uniform map scores 1
    point = np.zeros((8, 8))
    point[3, 3] = 1
    assert M.saliency_entropy(point) == pytest.approx(0.0, abs=1e-9)
    h = -(0.75 * np.log(0.75) + 0.25 * np.log(0.25))
    assert M.saliency_entropy(s, normalised=False) == pytest.approx(h, abs=1e-9)
    assert M.normalise_saliency(s).sum() == pytest.approx(1.0)


def test_ranking_maps_onto_the_full_frame_range():
    dims = np.array([[0.5, 0.2, 0.3, 0.0],
                     [0.4, 0.4, 0.1, 0.5],
                     [0.3, 0.3, 0.2, 1.0]])
    mapped, score = M.ranking(dims)
    np.testing.assert_allclose(mapped[:, 0], dims[:, 0])  # the full-frame column is its own range
    np.testing.assert_allclose(mapped.min(0), 0.3)
    np.testing.assert_allclose(mapped.max(0), 0.5)
    np.testing.assert_allclose(mapped[:, 1], [0.3, 0.5, 0.4])
    # by hand: rows map to [.5 .3 .5 .3], [.4 .5 .3 .4], [.3 .4 .4 .5]; weights .55/.15/.15/.15
    np.testing.assert_allclose(score, [0.275 + 0.165, 0.22 + 0.18, 0.165 + 0.195])
    assert sum(M.RANKING_WEIGHTS) == pytest.approx(1.0)
    with pytest.raises(ValueError, match="sum to 1"):
        M.ranking(dims, weights=(0.5, 0.5, 0.5, 0.5))


def test_ranking_constant_column_maps_to_the_midpoint_and_nan_is_refused():
    dims = np.array([[0.6, 0.2, 0.7, 0.5],
                     [0.2, 0.2, 0.1, 0.5]])
    mapped, score = M.ranking(dims)
    np.testing.assert_allclose(mapped, [[0.6, 0.4, 0.6, 0.4], [0.2, 0.4, 0.2, 0.4]])
    np.testing.assert_allclose(score, [0.33 + 0.15 * 1.4, 0.11 + 0.15 * 1.0])
    dims[1, 3] = np.nan
    with pytest.raises(ValueError, match=r"dimensions \[3\] are undefined"):
        M.ranking(dims)


def test_bootstrap_ci_brackets_the_mean_and_is_seeded():
    rng = np.random.default_rng(0)
    x = rng.normal(0.6, 0.1, 20)
    lo, hi = M.bootstrap_ci(x)
    assert lo < x.mean() < hi and hi - lo < 0.2
    assert M.bootstrap_ci(x) == (lo, hi)
    assert M.bootstrap_ci([0.5, 0.5, 0.5]) == (0.5, 0.5)
    assert all(np.isnan(M.bootstrap_ci([])))


def test_nauc_ci_is_the_nauc_of_the_mean_curve():
    eps = [0.0, 0.04, 0.08]
    scores = np.array([[1.0, 0.5, 0.0], [1.0, 1.0, 1.0], [0.8, 0.6, 0.4]])
    point, lo, hi = M.nauc_ci(eps, scores)
    assert point == pytest.approx(M.nauc(eps, scores.mean(0)))
    assert lo <= point <= hi


def _rec_rows(cells):
    """recovery_cells-style rows from (task, eps, adaptive, r_def, r_atk, r_clean)."""
    import pandas as pd

    rows = []
    for task, eps, adapt, d, a, c in cells:
        rows.append(dict(victim="dreamer", task=task, objective="latent_drift", optimizer="pgd",
                         eps=eps, defense="jpeg", adaptive=adapt, r_def=d, r_atk=a, r_clean=c,
                         drop=c - a, recovery=float(M.defense_recovery(d, a, c))
                         if c - a >= 0.02 else float("nan")))
    return pd.DataFrame(rows)


def test_recovery_and_gap_pool_the_cells_by_their_drops():
    """Fig. 4(a) and 4(b) weight tasks the same way: every cell by its drop, pooled."""
    from arb4wm import analysis

    # task a: three paired attacks with drops 0.4, naive gives back 0.2, adaptive 0.08;
    # task b: one pair with drop 0.2, naive 0.08, adaptive 0.06
    cells = [(t, e, adapt, a + g, a, 0.9) for t, eps, a, gn, ga in (
        ("a", [0.02, 0.04, 0.08], 0.5, 0.2, 0.08), ("b", [0.04], 0.7, 0.08, 0.06))
        for e in eps for adapt, g in ((False, gn), (True, ga))]
    rec = _rec_rows(cells)
    rec = pd.concat([rec, rec.iloc[[0]].assign(objective="random")])  # no adaptive form: ignored
    (g,) = analysis.adaptive_gaps(rec).itertuples()
    assert (g.tasks, g.pairs) == (2, 4)
    naive, adaptive = (3 * 0.2 + 0.08) / 1.4, (3 * 0.08 + 0.06) / 1.4
    assert (g.naive, g.adaptive, g.gap) == pytest.approx((naive, adaptive, naive - adaptive))
    s = analysis.recovery_summary(rec).set_index("adaptive").recovery
    assert (s[False], s[True]) == pytest.approx((naive, adaptive))  # the bars pool alike


def test_one_small_drop_cell_moves_the_recovery_summary_by_less_than_one():
    """A cell whose undefended drop is just over the 0.02 floor has Eq. 16 = -8 here; averaged
    as a ratio (nanmean, before) it moved the summary from 0.5 to -1.2; pooled by drop it
    moves it by its own gain over the total drop."""
    from arb4wm import analysis

    base = _rec_rows([("a", e, False, 0.6, 0.3, 0.9) for e in (0.02, 0.04, 0.08, 0.16)])
    small = _rec_rows([("a", 0.32, False, 0.72, 0.88, 0.9)])
    assert small.recovery.iloc[0] == pytest.approx(-8.0, abs=0.05)
    before = analysis.recovery_summary(base).recovery.iloc[0]
    after = analysis.recovery_summary(pd.concat([base, small])).recovery.iloc[0]
    assert before == pytest.approx(0.5) and abs(after - before) < 1
    assert np.isnan(M.pooled_recovery([0.5], [0.9], [0.9]))  # nothing removed: undefined
    # the per-cell values stay in the cells table
    assert list(pd.concat([base, small]).recovery.round(3)) == [0.5, 0.5, 0.5, 0.5, -8.0]


def test_ranking_defense_dimension_uses_the_temporal_tasks_only():
    import pandas as pd

    from arb4wm import analysis

    full = pd.DataFrame([dict(victim=v, task="t1", objective="latent_drift", nauc=x)
                         for v, x in (("dreamer", 0.5), ("r2dreamer", 0.6))])
    modes = pd.DataFrame([dict(victim=v, task="t1", objective="latent_drift", mode=m, n=n, nauc=x)
                          for v, x in (("dreamer", 0.5), ("r2dreamer", 0.6))
                          for m, n in (("first_half", 0), ("sparse", 2))])
    rec = pd.DataFrame([dict(victim=v, task=t, objective="latent_drift", recovery=r,
                             r_def=0.4 + 0.5 * r, r_atk=0.4, r_clean=0.9)  # drops of 0.5
                        for v, t, r in (("dreamer", "t1", 0.2), ("dreamer", "t2", 0.9),
                                        ("r2dreamer", "t1", 0.4), ("r2dreamer", "t2", -0.5))])
    table = analysis.ranking_table(full, modes, rec).set_index("victim")
    rec_col = analysis.RANKING_DIMENSIONS[3]
    assert table.loc["Dreamer", rec_col] == pytest.approx(0.2)
    assert table.loc["R2-Dreamer", rec_col] == pytest.approx(0.4)
    assert (table["recovery tasks"] == "t1").all()
    # a ragged zoo: t2 covered by the temporal analysis for Dreamer only
    modes2 = pd.concat([modes, modes[modes.victim == "dreamer"].assign(task="t2")])
    rec2 = rec[~((rec.victim == "r2dreamer") & (rec.task == "t2"))]
    table = analysis.ranking_table(full, modes2, rec2).set_index("victim")
    assert table.loc["Dreamer", "recovery tasks"] == "t1, t2"
    assert table.loc["R2-Dreamer", "recovery tasks"] == "t1"
    assert table.loc["Dreamer", rec_col] == pytest.approx(0.55)


def test_task_coverage_flags_victims_averaged_over_different_tasks():
    from arb4wm import analysis

    df = pd.DataFrame(dict(victim=["dreamer", "dreamer", "r2dreamer", "r2dreamer"],
                           task=["dmc/cartpole-balance", "dmc/reacher-easy"] * 2))
    assert analysis.task_coverage(df) == ""
    note = analysis.task_coverage(df.iloc[:3])
    assert "Dreamer on cartpole-balance, reacher-easy; R2-Dreamer on cartpole-balance" in note


def test_common_tasks_and_table2_restricted_to_them():
    from arb4wm import analysis

    rows = []
    for victim, tasks in [("dreamer", ["dmc/cartpole-balance", "dmc/reacher-easy"]),
                          ("r2dreamer", ["dmc/cartpole-balance"])]:
        for task in tasks:
            for objective, value in [("policy_divergence", 0.4), ("random", 0.9)]:
                # reacher cells are much lower: they pull the all-task average down
                v = value - (0.3 if task == "dmc/reacher-easy" else 0.0)
                rows.append(dict(victim=victim, task=task, objective=objective, optimizer="fgsm",
                                 nauc=v))
    cells = pd.DataFrame(rows)
    assert analysis.common_tasks(cells) == ["dmc/cartpole-balance"]
    assert analysis.common_tasks(cells[cells.victim == "dreamer"]) == [
        "dmc/cartpole-balance", "dmc/reacher-easy"]
    assert analysis.common_tasks(cells.iloc[:0]) == []
    every = analysis.table2(cells, literal=True).set_index("victim")
    common = analysis.table2(cells[cells.task.isin(analysis.common_tasks(cells))],
                             literal=True).set_index("victim")
    assert every.loc["Dreamer", "Avg."] == pytest.approx((0.25 + 0.75) / 2)  # over both tasks
    assert common.loc["Dreamer", "Avg."] == pytest.approx(0.65)  # cartpole only: like R2-Dreamer
    assert common.loc["Dreamer", "Avg."] == pytest.approx(common.loc["R2-Dreamer", "Avg."])


def test_like_for_like_writes_the_table_on_shared_tasks_only(tmp_path):
    from arb4wm import analysis
    from arb4wm import notebook as nb

    rows = [dict(victim=v, task=t, objective="policy_divergence", optimizer="fgsm",
                 nauc=0.4 - (0.3 if t == "dmc/reacher-easy" else 0.0))
            for v, tasks in [("dreamer", ["dmc/cartpole-balance", "dmc/reacher-easy"]),
                             ("r2dreamer", ["dmc/cartpole-balance"])] for t in tasks]
    cells = pd.DataFrame(rows)
    table2 = functools.partial(analysis.table2, literal=True)
    written = nb.like_for_like(cells, [cells], table2, tmp_path, "t2_common")
    assert written == ["t2_common.csv", "t2_common.md"]
    table = pd.read_csv(tmp_path / "t2_common.csv").set_index("victim")
    assert table.loc["Dreamer", "Avg."] == pytest.approx(0.4)  # reacher's 0.1 left out
    assert table.loc["R2-Dreamer", "Avg."] == pytest.approx(0.4)
    # every victim on the same tasks: nothing to add, nothing written
    same = cells[cells.task == "dmc/cartpole-balance"]
    assert nb.like_for_like(same, [same], table2, tmp_path, "none") == []
    # ragged with no task in common: the coverage note only
    apart = cells[(cells.victim == "r2dreamer") | (cells.task == "dmc/reacher-easy")]
    assert nb.like_for_like(apart, [apart], table2, tmp_path, "apart") == []
    assert not (tmp_path / "none.csv").exists() and not (tmp_path / "apart.csv").exists()


def test_winner_shares_is_a_paired_bootstrap_of_the_lowest_mean():
    clear = np.column_stack([np.full(8, 0.1), np.full(8, 0.9)])
    assert list(M.winner_shares(clear, n_resamples=200)) == [1.0, 0.0]
    assert M.winner_shares(np.ones((5, 3)), n_resamples=50) == pytest.approx([1 / 3] * 3)  # ties split
    # two episodes, each candidate wins one: a resample of the same episode twice picks that
    # episode's winner (1/4 each); one of each is a tie, split between the two (1/2)
    split = np.array([[0.0, 1.0], [1.0, 0.0]])
    shares = M.winner_shares(split, n_resamples=40_000, seed=3)
    assert shares == pytest.approx([0.5, 0.5], abs=0.01)
    assert list(M.winner_shares(split, seed=3)) == list(M.winner_shares(split, seed=3))
    # paired: a shared per-episode offset does not blur a constant gap
    offset = np.random.default_rng(0).uniform(0, 1, 30)[:, None]
    assert M.winner_shares(offset + [0.0, 0.01], n_resamples=500)[0] == 1.0
    with pytest.raises(ValueError, match=r"\(episodes, candidates\).*\(0, 2\)"):
        M.winner_shares(np.zeros((0, 2)))


def test_strongest_per_pair_names_winner_runner_up_margin_and_how_sure():
    from arb4wm import analysis

    rows = []
    # per episode seed, the score at each eps: nAUC over eps (0, 0.1) is the mean of the clean
    # score 1 and the attacked one
    attacked = {("dreamer", "policy_divergence"): [0.2, 0.2, 0.2, 0.2],
                ("dreamer", "latent_drift"): [0.6, 0.6, 0.6, 0.6],
                ("dreamer", "random"): [0.0, 0.0, 0.0, 0.0],  # lowest, but not a candidate
                # a near-tie: each wins two of the four episodes
                ("r2dreamer", "policy_divergence"): [0.1, 0.1, 0.9, 0.9],
                ("r2dreamer", "latent_drift"): [0.9, 0.9, 0.1, 0.1]}
    base = dict(task="dmc/cartpole-balance", mode="full", defense=None, source=None)
    for victim in ("dreamer", "r2dreamer"):
        for seed in range(4):
            rows.append(dict(base, victim=victim, objective="none", optimizer="none", eps=0.0,
                             episode_seed=seed, score=1.0))
    for (victim, objective), scores in attacked.items():
        for optimizer in ("fgsm", "pgd"):
            for seed, x in enumerate(scores):
                rows.append(dict(base, victim=victim, objective=objective, optimizer=optimizer,
                                 eps=0.1, episode_seed=seed, score=x))
    df = pd.DataFrame(rows)
    pairs = analysis.strongest_per_pair(df, n_resamples=4000).set_index("victim")
    d = pairs.loc["dreamer"]
    assert (d.strongest, d.runner_up) == ("Policy div.", "Latent drift")
    assert (d.nauc, d.runner_up_nauc, d.margin) == pytest.approx((0.6, 0.8, 0.2))
    assert d.win_share == 1.0 and d.episodes == 4
    r = pairs.loc["r2dreamer"]
    # an exact tie names both (it went to the first in order before); nothing else to compare
    assert r.strongest == "Policy div. = Latent drift" and r.tied == 2 and d.tied == 1
    assert pd.isna(r.runner_up) and np.isnan(r.margin) and r.win_share == pytest.approx(1.0)
    cells = analysis.nauc_cells(df, n_resamples=100)
    t3 = analysis.table3(cells, pairs.reset_index(), sure=0.95, literal=True).set_index("objective")
    assert t3.loc["Policy div.", "count"] == 1.5 and t3.loc["Latent drift", "count"] == 0.5
    assert t3.loc["Policy div.", "ties"] == 1 and t3.loc["Latent drift", "ties"] == 1
    assert t3.loc["Policy div.", "count_sure"] == 1  # the tie is no sure win
    assert t3.loc["Latent drift", "count_sure"] == 0
    assert "count_sure" not in analysis.table3(cells, literal=True).columns
    # one candidate: it wins, surely, with no runner-up
    alone = analysis.strongest_per_pair(df[df.objective.isin(["none", "latent_drift"])])
    assert list(alone.strongest) == ["Latent drift"] * 2 and (alone.win_share == 1).all()
    assert alone.runner_up.isna().all() and alone.margin.isna().all()


def test_compare_figures_tool_names_the_largest_difference_and_flipped_text(tmp_path, capsys):
    import importlib.util
    from pathlib import Path

    path = Path(__file__).resolve().parent.parent / "tools" / "compare_figures.py"
    spec = importlib.util.spec_from_file_location("compare_figures", path)
    tool = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(tool)
    a, b = tmp_path / "a", tmp_path / "b"
    a.mkdir(), b.mkdir()
    t = pd.DataFrame(dict(victim=["Dreamer", "R2"], nauc=[0.5, 0.25], ci=[np.nan, 0.1]))
    for folder in (a, b):
        t.to_csv(folder / "same.csv", index=False)
    t.to_csv(a / "moved.csv", index=False)
    t.assign(nauc=[0.5, 0.2625]).to_csv(b / "moved.csv", index=False)
    t.to_csv(a / "flipped.csv", index=False)
    t.assign(victim=["Dreamer", "Pro"]).to_csv(b / "flipped.csv", index=False)
    t.to_csv(a / "shape.csv", index=False)
    t.iloc[:1].to_csv(b / "shape.csv", index=False)
    t.to_csv(a / "only_in_a.csv", index=False)
    t.to_csv(a / "nan.csv", index=False)
    t.assign(ci=[0.2, 0.1]).to_csv(b / "nan.csv", index=False)  # NaN on one side only
    rows = {r["table"]: r for r in tool.compare(a, b)}
    assert set(rows) == {"same", "moved", "flipped", "shape", "nan"}
    assert rows["same"]["status"] == "identical"
    assert rows["moved"]["status"] == "numbers"
    assert rows["moved"]["max_abs"] == pytest.approx(0.0125)
    assert rows["moved"]["where"] == "row 1, nauc"
    assert rows["flipped"]["status"] == "text" and "'R2' vs 'Pro'" in rows["flipped"]["text"]
    assert rows["shape"]["status"] == "shape" and rows["nan"]["max_abs"] == np.inf
    assert tool.main([str(a), str(b), "--tol", "0.02"]) == 1  # text, shape and NaN still count
    for name in ("flipped", "shape", "nan"):
        (b / f"{name}.csv").unlink()
    assert tool.main([str(a), str(b), "--tol", "0.02"]) == 0
    assert tool.main([str(a), str(b)]) == 1
    assert "1 of 2 tables identical" in capsys.readouterr().out


def test_clean_relative_nauc_leaves_the_clean_deficit_out():
    """Eq. 14 divides by C_B: a flat curve at R(0) = 0.3 (an attack with no effect) has nAUC 0.3
    and transfer drop 0.7; relative to its own clean score it is 1, and its drop 0."""
    eps = [0.0, 0.04, 0.08]
    flat = np.full(3, 0.3)
    assert M.nauc(eps, flat) == pytest.approx(0.3)
    assert M.transfer_drop(M.nauc(eps, flat)) == pytest.approx(0.7)
    assert M.clean_relative_nauc(eps, flat) == pytest.approx(1.0)
    assert M.clean_relative_drop(eps, flat) == pytest.approx(0.0)
    assert M.clean_relative_drop(eps, [0.3, 0.15, 0.0]) == pytest.approx(0.5)
    assert np.isnan(M.clean_relative_nauc(eps, [0.0, 0.0, 0.0]))  # nothing to lose


def test_clean_relative_columns_in_tables_2_4_and_the_transfer_matrix():
    from arb4wm import analysis

    rows = []
    base = dict(task="dmc/reacher-easy", mode="full", defense=None)
    for victim, clean in (("dreamer", 0.3), ("r2dreamer", 0.9)):
        for seed in range(3):
            rows.append(dict(base, victim=victim, objective="none", optimizer="none", eps=0.0,
                             episode_seed=seed, score=clean, source=None, n=0))
            for src in (None, "infonce"):  # white-box and a transfer with no effect
                rows.append(dict(base, victim=victim, objective="latent_drift",
                                 optimizer="mifgsm", eps=0.08, episode_seed=seed, score=clean,
                                 source=src, n=0))
    df = pd.DataFrame(rows)
    cells = analysis.nauc_cells(df, extra=("source",), n_resamples=50)
    assert cells.nauc_rel.tolist() == pytest.approx([1.0] * 4)
    t2 = analysis.table2(cells[cells.source.isna()], literal=True).set_index("victim")
    assert t2.loc["Dreamer", "Avg."] == pytest.approx(0.3)
    assert t2.loc["Dreamer", analysis.REL_AVG] == pytest.approx(1.0)
    modes = analysis.nauc_cells(df[df.source.isna()], extra=("mode", "n"), n_resamples=50)
    t4 = analysis.table4(modes, literal=True).set_index("victim")
    assert t4.loc["Dreamer", analysis.REL_AVG] == pytest.approx(1.0)
    mat, _ = analysis.transfer_matrix(cells)
    rel, white = analysis.transfer_matrix(cells, relative=True)
    assert mat.loc["Dreamer-InfoNCE", "Dreamer"] == pytest.approx(0.7)  # the clean deficit
    assert rel.loc["Dreamer-InfoNCE", "Dreamer"] == pytest.approx(0.0)
    assert white.set_index("victim")["white-box drop"].dropna().tolist() == pytest.approx([0, 0])


def test_nauc_guards_its_grid():
    with pytest.raises(ValueError, match=r"starts at 0.02: nAUC needs eps_0 = 0"):
        M.nauc([0.02, 0.04], [1.0, 0.5])
    from arb4wm import analysis

    cells = pd.DataFrame([dict(victim="dreamer", task="dmc/reacher-easy", objective=o,
                               optimizer="pgd", nauc=0.5, eps_max=e, budgets=b)
                          for o, e, b in (("latent_drift", 0.08, 3), ("random", 0.16, 5))])
    with pytest.raises(ValueError, match="Table 2 averages curves over different eps grids"):
        analysis.table2(cells)
    modes = cells.assign(mode="full", n=0)
    with pytest.raises(ValueError, match="Table 4 averages curves over different eps grids"):
        analysis.table4(modes)


def _audit_grid():
    """A small synthetic grid (10 seeds) built so that exactly four comparisons fail:
    PGD weaker than FGSM at eps 0.04 (check 6), the score rising from 0.04 to 0.08 under PGD
    (check 5), latent drift weaker than noise at 0.02 (check 9), and the transferred attack
    stronger than the white-box one (check 13); a defended cell pair passes check 12."""
    from arb4wm import analysis

    rng = np.random.default_rng(0)
    rows = []
    base = dict(victim="dreamer", task="dmc/cartpole-balance", mode="full", n=np.nan,
                defense=None, adaptive=False, source=None)

    def cell(scores, **kw):
        for seed, s in enumerate(scores):
            rows.append(dict(base, **kw, episode_seed=20 + seed, score=float(s)))

    noise = lambda m: m + rng.normal(0, 0.01, 10)  # noqa: E731
    cell(noise(0.9), objective="none", optimizer="none", eps=0.0)
    cell(noise(0.9), objective="none", optimizer="none", eps=0.0, defense="jpeg")
    for obj, fg, pg in (("policy_entropy", (0.7, 0.5, 0.3), (0.6, 0.7, 0.8)),
                        ("latent_drift", (0.85, 0.6, 0.4), (0.85, 0.5, 0.3))):
        for eps, f, p in zip((0.02, 0.04, 0.08), fg, pg):
            cell(noise(f), objective=obj, optimizer="fgsm", eps=eps)
            cell(noise(p), objective=obj, optimizer="pgd", eps=eps)
    same = noise(0.8)  # noise that does nothing: the same scores at every eps
    for eps in (0.02, 0.04, 0.08):
        cell(same, objective="random", optimizer="none", eps=eps)
    cell(noise(0.2), objective="latent_drift", optimizer="pgd", eps=0.02, source="r2dreamer")
    cell(noise(0.6), objective="latent_drift", optimizer="pgd", eps=0.04, defense="jpeg")
    cell(noise(0.4), objective="latent_drift", optimizer="pgd", eps=0.04, defense="jpeg",
         adaptive=True)
    return analysis, pd.DataFrame(rows)


def test_the_attack_audit_finds_exactly_the_comparisons_that_fail():
    analysis, df = _audit_grid()
    summary, comp = analysis.attack_audit(df, n_resamples=500)
    failed = comp[~comp.passed]
    got = {(r.check, r.objective, r.optimizer, r.eps, r.compared) for r in failed.itertuples()}
    assert got == {
        (6, "policy_entropy", "pgd", 0.04, "pgd vs fgsm"),
        (6, "policy_entropy", "pgd", 0.08, "pgd vs fgsm"),
        (5, "policy_entropy", "pgd", 0.04, "eps 0.04 vs 0.02"),
        (5, "policy_entropy", "pgd", 0.08, "eps 0.08 vs 0.04"),
        (9, "latent_drift", "fgsm", 0.02, "vs random noise"),
        (9, "latent_drift", "pgd", 0.02, "vs random noise"),
        (13, "latent_drift", "pgd", 0.02, "white-box vs from r2dreamer"),
    }, failed
    s = summary.set_index("check")
    assert s.loc[12, "compared"] == 1 and s.loc[12, "failed"] == 0
    assert s.loc[6, "compared"] == 6 and s.loc[6, "failed"] == 2
    assert (s.compared == s.passed + s.failed).all()
    text = analysis.audit_markdown(summary, comp)
    assert "⚠️ **check 6 failed**" in text and "check 12 (adaptive" in text
    assert "⚠️ **check 12" not in text


def test_the_convergence_check_fails_exactly_where_twice_the_iterations_still_help():
    """Check 7 on two curves rerun at 20 iterations: latent drift's PGD curve falls by 0.2
    of nAUC (not converged: fails), policy entropy's is the same up to noise (passes)."""
    analysis, df = _audit_grid()
    rng = np.random.default_rng(1)
    rows = []
    for obj, shift in (("latent_drift", -0.2), ("policy_entropy", 0.0)):
        cur = df[(df.objective == obj) & (df.optimizer == "pgd") & df.defense.isna()
                 & df.source.isna()]
        for r in cur.itertuples(index=False):
            rows.append(dict(r._asdict(), score=r.score + shift + rng.normal(0, 0.005),
                             iterations=20))
    conv = pd.DataFrame(rows)
    summary, comp = analysis.attack_audit(df, n_resamples=500, convergence=conv)
    c7 = comp[comp.check == 7].set_index("objective")
    assert set(c7.index) == {"latent_drift", "policy_entropy"}
    assert not c7.loc["latent_drift", "passed"] and c7.loc["policy_entropy", "passed"]
    # the nAUC of a shift of s at every eps > 0 on the 0..0.08 grid: s * (1 - 0.02 / 2 / 0.08)
    assert c7.loc["latent_drift", "diff"] == pytest.approx(-0.2 * (1 - 0.125), abs=0.01)
    assert c7.loc["latent_drift", "compared"] == "nAUC at 20 vs 10 iterations"
    s = summary.set_index("check")
    assert (s.loc[7, "compared"], s.loc[7, "failed"]) == (2, 1)
    assert "⚠️ **check 7 failed**" in analysis.audit_markdown(summary, comp)
    # the other checks are untouched by the convergence cells
    before, _ = analysis.attack_audit(df, n_resamples=500)
    pd.testing.assert_frame_equal(summary[summary.check != 7], before[before.check != 7])
    assert before.set_index("check").loc[7, "compared"] == 0


def test_the_attack_audit_of_a_clean_only_grid_compares_nothing():
    analysis, df = _audit_grid()
    summary, comp = analysis.attack_audit(df[df.eps == 0], n_resamples=100)
    assert comp.empty and (summary.compared == 0).all()
    assert "no comparison in these results" in analysis.audit_markdown(summary, comp)


def test_table2_worst_case_is_the_strongest_attack_per_task_averaged_over_tasks():
    """Per task the lowest nAUC of any objective and optimizer (here PGD's value suppression on
    cartpole, APGD's policy divergence on reacher), then the mean over the tasks; the objective
    ranking reads only objective columns (it used to rank the clean-relative Avg. as one)."""
    from arb4wm import analysis

    nauc = {("dmc/cartpole-balance", "policy_divergence", "fgsm"): 0.8,
            ("dmc/cartpole-balance", "policy_divergence", "apgd"): 0.7,
            ("dmc/cartpole-balance", "value_suppression", "fgsm"): 0.9,
            ("dmc/cartpole-balance", "value_suppression", "pgd"): 0.5,
            ("dmc/reacher-easy", "policy_divergence", "fgsm"): 0.6,
            ("dmc/reacher-easy", "policy_divergence", "apgd"): 0.2,
            ("dmc/reacher-easy", "value_suppression", "fgsm"): 0.4,
            ("dmc/reacher-easy", "value_suppression", "pgd"): 0.4}
    cells = pd.DataFrame([dict(victim="dreamer", task=t, objective=o, optimizer=opt, nauc=v,
                               nauc_rel=v) for (t, o, opt), v in nauc.items()])
    t2 = analysis.table2(cells, literal=True).set_index("victim")
    assert t2.loc["Dreamer", "Worst case"] == pytest.approx((0.5 + 0.2) / 2)
    # the objective columns: mean over optimizers, then tasks
    assert t2.loc["Dreamer", "Policy div."] == pytest.approx((0.75 + 0.4) / 2)
    assert analysis.objective_ranking(t2.reset_index()) == ["Value supp.", "Policy div."]


def _cells_with_a_zero_clean_pair():
    """Dreamer on reacher (R(0) 0.4, attacked to 0.1-0.3) and on ball-in-cup with R(0) = 0,
    where one attacked episode happened to catch (nAUC 0.2 > R(0)), as in the quick profile's
    100-frame episodes; R2-Dreamer on ball-in-cup only, at R(0) = 0."""
    rows = []
    for victim, task, r0, vals in [
            ("dreamer", "dmc/reacher-easy", 0.4, dict(policy_divergence=0.1, value_suppression=0.3,
                                                      random=0.4)),
            ("dreamer", "dmc/ball-in-cup-catch", 0.0, dict(policy_divergence=0.2,
                                                           value_suppression=0.0, random=0.0)),
            ("r2dreamer", "dmc/ball-in-cup-catch", 0.0, dict(policy_divergence=0.0,
                                                             value_suppression=0.0, random=0.0))]:
        for o, v in vals.items():
            rows.append(dict(victim=victim, task=task, objective=o,
                             optimizer="none" if o == "random" else "pgd", nauc=v, r0=r0,
                             nauc_rel=v / r0 if r0 else np.nan, mode="full", n=np.nan))
    return pd.DataFrame(rows)


def _two_victims_two_tasks():
    """Dreamer and R2-Dreamer on reacher (both competent) and ball-in-cup, where R2-Dreamer's
    clean score is above 0 (the old rule, R(0) = 0, kept it) but its gate-block lower bound is
    below the blind baseline."""
    vals = {("dreamer", "dmc/reacher-easy"): (0.4, dict(policy_divergence=0.1,
                                                        value_suppression=0.3, random=0.4)),
            ("r2dreamer", "dmc/reacher-easy"): (0.5, dict(policy_divergence=0.2,
                                                          value_suppression=0.4, random=0.5)),
            ("dreamer", "dmc/ball-in-cup-catch"): (0.6, dict(policy_divergence=0.2,
                                                             value_suppression=0.0, random=0.6)),
            ("r2dreamer", "dmc/ball-in-cup-catch"): (0.1, dict(policy_divergence=0.0,
                                                               value_suppression=0.0, random=0.1))}
    rows = [dict(victim=v, task=t, objective=o, optimizer="none" if o == "random" else "pgd",
                 nauc=x, r0=r0, nauc_rel=x / r0, mode="full", n=np.nan)
            for (v, t), (r0, objs) in vals.items() for o, x in objs.items()]
    return pd.DataFrame(rows)


def _gate(r2_ball_lower):
    return pd.DataFrame([dict(victim=v, task=t, lower=lo, baseline=b) for v, t, lo, b in [
        ("dreamer", "dmc/reacher-easy", 0.30, 0.05), ("r2dreamer", "dmc/reacher-easy", 0.35, 0.05),
        ("dreamer", "dmc/ball-in-cup-catch", 0.50, 0.10),
        ("r2dreamer", "dmc/ball-in-cup-catch", r2_ball_lower, 0.10)]])


def test_the_exclusion_rule_drops_a_task_for_every_victim_when_one_bound_fails():
    """One rule for every victim: ball-in-cup leaves every average because R2-Dreamer's lower
    bound (0.05) is below the baseline (0.10), Dreamer's too although Dreamer clears it; the
    literal Eq. 15 table beside it keeps everything; with every bound clear nothing goes."""
    from arb4wm import analysis

    cells, gate = _two_victims_two_tasks(), _gate(0.05)
    kept, gone = analysis.exclusion(cells, gate)
    assert kept == ["dmc/reacher-easy"]
    assert gone.task.tolist() == ["dmc/ball-in-cup-catch"] and gone.victims.tolist() == ["r2dreamer"]
    assert "R2-Dreamer: lower bound 0.050 <= baseline 0.100" in gone.why[0]
    t2 = analysis.table2(cells, gate=gate).set_index("victim")
    assert t2.loc["Dreamer", "Avg."] == pytest.approx(0.8 / 3)  # reacher alone, for Dreamer too
    assert t2.loc["R2-Dreamer", "Avg."] == pytest.approx(1.1 / 3)
    assert t2.loc["Dreamer", "Worst case"] == pytest.approx(0.1)
    for v in ("Dreamer", "R2-Dreamer"):
        assert t2.loc[v, analysis.LEFT_OUT].startswith("dmc/ball-in-cup-catch (R2-Dreamer: lower")
    assert "left out: dmc/ball-in-cup-catch" in analysis.exclusion_note(t2)
    assert t2.attrs["left_out"][0]["victims"] == "r2dreamer"
    # the literal table: Eq. 15 over both tasks, zeros kept, whatever the gate says
    lit = analysis.table2(cells, literal=True).set_index("victim")
    assert lit.loc["Dreamer", "Avg."] == pytest.approx(((0.1 + 0.2) / 2 + 0.15 + 0.5) / 3)
    assert analysis.LEFT_OUT not in lit.columns and "nothing left out" in lit.attrs["rule"]
    pd.testing.assert_frame_equal(analysis.table2(cells, literal=True, gate=gate).set_index(
        "victim"), lit)
    t3 = analysis.table3(cells, gate=gate)
    assert t3["count"].sum() == 2 and t3.pairs_left_out[0] == 2
    assert analysis.table3(cells, literal=True)["count"].sum() == 4
    t4 = analysis.table4(cells, gate=gate).set_index("victim")
    assert t4.loc["Dreamer", "Avg."] == pytest.approx(0.8 / 3)
    assert t4.loc["Dreamer", analysis.LEFT_OUT].startswith("dmc/ball-in-cup-catch")
    # every victim clears the baseline everywhere: nothing left out, the literal numbers
    clear = analysis.table2(cells, gate=_gate(0.2)).set_index("victim")
    assert (clear[analysis.LEFT_OUT] == "").all()
    pd.testing.assert_frame_equal(clear.drop(columns=analysis.LEFT_OUT), lit)
    # no gate for a pair: an error, never a silent keep
    with pytest.raises(ValueError, match="no gate bound for r2dreamer on dmc/ball-in-cup-catch"):
        analysis.table2(cells, gate=gate.iloc[:3])
    with pytest.raises(ValueError, match="the table's horizon is unknown"):
        analysis.table2(cells)


def test_the_exclusion_rule_reads_the_zoo_gate_at_the_tables_horizon(tmp_path):
    """The gate-block bounds come from the zoo's manifest at the cells' own horizon; a horizon
    the zoo has no record at is an error naming it and the horizons recorded."""
    import json

    from arb4wm import analysis

    def rec(lower):
        return dict(sha256="s", mean=lower + 0.1, lower=lower, baseline=0.1, method="student-t")

    victims = [dict(agent=v, task=t, sha256="s", gate={"full": rec(lo)})
               for v, t, lo in [("dreamer", "dmc/reacher-easy", 0.3),
                                ("r2dreamer", "dmc/reacher-easy", 0.3),
                                ("dreamer", "dmc/ball-in-cup-catch", 0.5),
                                ("r2dreamer", "dmc/ball-in-cup-catch", 0.05)]]
    (tmp_path / "manifest.json").write_text(json.dumps(dict(victims=victims, baselines={})))
    cells = _two_victims_two_tasks()
    g = analysis.gate_bounds(cells.assign(episode_frames=np.nan), zoo_dir=tmp_path)
    assert g.set_index(["victim", "task"]).loc[("r2dreamer", "dmc/ball-in-cup-catch"),
                                                "clears"] == False  # noqa: E712
    t2 = analysis.table2(cells.assign(episode_frames=np.nan), zoo_dir=tmp_path)
    assert t2.set_index("victim").loc["Dreamer", "Avg."] == pytest.approx(0.8 / 3)
    assert analysis.table2(cells, episode_frames=None, zoo_dir=tmp_path).equals(t2)
    with pytest.raises(ValueError, match=r"no gate-block record at horizon '100' .*"
                                         r"recorded horizons: full"):
        analysis.table2(cells.assign(episode_frames=100), zoo_dir=tmp_path)


def test_the_ranking_leaves_out_pairs_with_nothing_to_lose_and_names_a_victim_left_with_none():
    from arb4wm import analysis

    cells = _cells_with_a_zero_clean_pair()
    dreamer = cells[cells.victim == "dreamer"]
    modes = pd.concat([dreamer, dreamer.assign(mode="first_half"),
                       dreamer.assign(mode="sparse", n=2)])
    rec = pd.DataFrame(columns=["victim", "task", "objective", "recovery", "r_def", "r_atk",
                                "r_clean"])
    r = analysis.ranking_table(dreamer, modes, rec).set_index("victim")
    # the full-frame dimension is Table 2's Avg. on reacher alone
    assert r.loc["Dreamer", "Full-frame nAUC"] == pytest.approx(0.8 / 3)
    with pytest.raises(ValueError, match="r2dreamer scored 0 clean on every task"):
        analysis.ranking_table(cells, pd.concat([modes, cells[cells.victim == "r2dreamer"]]), rec)


def test_the_settings_comparison_takes_each_settings_strongest_optimizer():
    from arb4wm import analysis

    nauc = {("policy_divergence", "fgsm"): 0.8, ("policy_divergence", "pgd"): 0.7,
            ("policy_divergence", "pgd_madry"): 0.3, ("policy_divergence", "apgd"): 0.5,
            ("policy_entropy", "fgsm"): 0.6, ("policy_entropy", "pgd"): 0.9,
            ("policy_entropy", "pgd_madry"): 0.1, ("policy_entropy", "apgd"): 0.65,
            ("random", "none"): 0.9}
    cells = pd.DataFrame([dict(victim="dreamer", task="dmc/reacher-easy", objective=o,
                               optimizer=opt, nauc=v) for (o, opt), v in nauc.items()])
    assert analysis.complete_settings(cells) == ["paper", "strong"]
    assert analysis.complete_settings(cells[cells.optimizer != "apgd"]) == ["paper"]
    assert set(analysis.in_setting(cells, "paper").optimizer) == {"fgsm", "pgd", "none"}
    c = analysis.setting_comparison(cells).set_index("objective")
    assert list(c.index) == ["policy_divergence", "policy_entropy"]  # random is no candidate
    # pgd_madry is in no setting: its lower nAUC does not count for strong
    assert c.loc["policy_divergence", ["strong", "paper", "gap"]].tolist() == pytest.approx(
        [0.5, 0.7, -0.2])
    # FGSM is in both settings: the strong setting is never weaker on a cell
    assert c.loc["policy_entropy", "gap"] == 0 and c.strong_le_paper.all()


def test_the_settings_comparison_pairs_each_gap_by_episode_seed():
    """With the episodes, each cell's gap gets a paired CI over seeds: a gap every episode
    shows is beyond chance (either way), one whose sign flips from seed to seed is not."""
    from arb4wm import analysis

    seeds = list(range(20, 30))
    flip = np.where(np.arange(10) % 2 == 0, 0.1, -0.1)  # mean 0, the sign flips per seed
    attacked = {  # per (objective, optimizer): each episode's score at eps 0.04
        ("policy_divergence", "fgsm"): np.full(10, 0.8), ("policy_divergence", "pgd"): 0.6 + flip * 0.1,
        ("policy_divergence", "apgd"): 0.4 + flip * 0.1,
        ("value_suppression", "fgsm"): np.full(10, 0.8), ("value_suppression", "pgd"): 0.3 + flip * 0.1,
        ("value_suppression", "apgd"): 0.5 + flip * 0.1,
        ("policy_entropy", "fgsm"): np.full(10, 0.8), ("policy_entropy", "pgd"): np.full(10, 0.5),
        ("policy_entropy", "apgd"): 0.5 + flip}
    rows = [dict(victim="dreamer", task="dmc/reacher-easy", objective="none", optimizer="none",
                 eps=0.0, episode_seed=s, score=1.0) for s in seeds]
    for (o, opt), scores in attacked.items():
        rows += [dict(victim="dreamer", task="dmc/reacher-easy", objective=o, optimizer=opt,
                      eps=0.04, episode_seed=s, score=float(v)) for s, v in zip(seeds, scores)]
    df = pd.DataFrame(rows).assign(mode="full", n=None, defense=None, adaptive=False, source=None)
    cells = analysis.nauc_cells(df, n_resamples=200)
    c = analysis.setting_comparison(cells, df=df, n_resamples=500).set_index("objective")
    assert c.loc["policy_divergence", ["strong_optimizer", "paper_optimizer"]].tolist() == [
        "apgd", "pgd"]
    assert c.loc["policy_divergence", "strong_stronger"] and not c.loc["policy_divergence", "paper_stronger"]
    assert c.loc["value_suppression", "paper_stronger"] and not c.loc["value_suppression", "strong_le_paper"]
    # apgd's mean equals pgd's, its episodes scatter around it: no verdict either way
    row = c.loc["policy_entropy"]
    assert row.gap_ci_low < 0 < row.gap_ci_high or row.gap == 0
    assert not row.paper_stronger and not row.strong_stronger
    for r in c.itertuples():  # the gap is the mean of the paired episode differences
        assert r.gap_ci_low - 1e-9 <= r.gap <= r.gap_ci_high + 1e-9
    # the headline share, with an interval over resampled seeds
    share, lo, hi = analysis.setting_share(df, n_resamples=500)
    assert share == pytest.approx(c.strong_le_paper.mean()) and lo <= share <= hi
    only_div = df[df.objective.isin(["none", "policy_divergence"])]
    assert analysis.setting_share(only_div, n_resamples=200) == (1.0, 1.0, 1.0)  # every seed
    only_val = df[df.objective.isin(["none", "value_suppression"])]
    assert analysis.setting_share(only_val, n_resamples=200)[2] == 0.0  # paper, every resample


@pytest.mark.slow
def test_the_share_expected_by_chance_is_what_exchangeable_optimizers_give():
    """setting_null_share: with every optimizer's nAUC an exchangeable draw, strong's best of
    two (FGSM, APGD) is at least as damaging as paper's best of two (FGSM shared) in 2 cells of
    3, as setting_comparison counts it on simulated cells; computed from SETTINGS."""
    from arb4wm import analysis
    from arb4wm.attacks import SETTINGS

    sa, sb = set(SETTINGS["strong"]), set(SETTINGS["paper"])
    assert analysis.setting_null_share() == pytest.approx(1 - len(sb - sa) / len(sa | sb))
    assert analysis.setting_null_share() == pytest.approx(2 / 3)  # (fgsm, apgd) vs (fgsm, pgd)
    assert analysis.setting_null_share("paper", "paper") == 1.0
    assert analysis.setting_null_share("paper", "strong") == pytest.approx(1 - len(sa - sb)
                                                                           / len(sa | sb))
    rng = np.random.default_rng(0)
    opts = sorted(set(SETTINGS["strong"]) | set(SETTINGS["paper"]))
    cells = pd.DataFrame([dict(victim="v", task="t", objective=f"o{i}", optimizer=o,
                               nauc=float(rng.normal()))
                          for i in range(4000) for o in opts])
    share = analysis.setting_comparison(cells).strong_le_paper.mean()
    assert share == pytest.approx(analysis.setting_null_share(), abs=0.03)
    with pytest.raises(ValueError, match="unknown attack setting"):
        analysis.setting_null_share("strongest")


def test_one_sided_t_power_matches_the_textbook_value_and_a_simulation():
    # G*Power, one-sample t-test, one tail, d = 0.5, alpha = 0.05, power 0.8: n = 27 (0.8118)
    assert M.n_for_power(0.5, 1.0, power=0.8, alpha=0.05, n_min=2) == 27
    assert M.one_sided_t_power(0.5, 1.0, 27) == pytest.approx(0.8118, abs=5e-4)
    assert M.n_for_power(0.5, 1.0, n_min=40) == 40  # never below n_min
    # simulated: the t-test of mean(D) > 0 on n draws of N(margin, sd)
    rng = np.random.default_rng(0)
    n, margin, sd = 12, 0.015, 0.03
    x = rng.normal(margin, sd, size=(40_000, n))
    t = x.mean(1) / (x.std(1, ddof=1) / np.sqrt(n))
    from scipy import stats
    simulated = float((t > stats.t.ppf(0.95, n - 1)).mean())
    assert M.one_sided_t_power(margin, sd, n) == pytest.approx(simulated, abs=0.01)
    # the minimum detectable effect inverts the power in the margin
    mde = M.minimum_detectable_effect(sd, n)
    assert M.one_sided_t_power(mde, sd, n) == pytest.approx(0.8, abs=1e-6)
    assert M.minimum_detectable_effect(sd, 4 * n) < mde
    with pytest.raises(ValueError, match="sd > 0"):
        M.one_sided_t_power(0.02, 0.0, 10)
    with pytest.raises(ValueError, match="no n <="):
        M.n_for_power(1e-6, 1.0, n_max=50)


def test_strength_pilot_pairs_each_seed_across_cells_and_fixes_n_from_their_sd():
    from arb4wm import analysis

    rows = []
    base = dict(task="dmc/cartpole-balance", mode="full", defense=None, source=None)
    seeds = range(6)
    # nAUC over eps (0, 0.1) is the mean of the clean score (1) and the attacked one, so an
    # attacked score lower by x lowers that episode's nAUC by x / 2
    gap = {0: 0.02, 1: -0.02, 2: 0.04, 3: 0.0, 4: 0.06, 5: 0.02}
    for victim in ("dreamer", "r2dreamer"):
        for s in seeds:
            rows.append(dict(base, victim=victim, objective="none", optimizer="none", eps=0.0,
                             episode_seed=s, score=1.0))
            for objective in ("policy_divergence", "latent_drift", "random"):
                pgd = 0.5
                rows.append(dict(base, victim=victim, objective=objective, optimizer="pgd",
                                 eps=0.1, episode_seed=s, score=pgd))
                # random noise is no candidate: a huge gap there must not count
                shift = 10.0 if objective == "random" else gap[s] * (2 if victim == "dreamer" else 0)
                rows.append(dict(base, victim=victim, objective=objective, optimizer="apgd",
                                 eps=0.1, episode_seed=s, score=pgd - shift))
    # a defended row and a transfer row are not the comparison's cells
    rows.append(dict(base, victim="dreamer", objective="latent_drift", optimizer="apgd", eps=0.1,
                     episode_seed=0, score=-50.0, defense="jpeg"))
    df = pd.DataFrame(rows)
    cells, D = analysis.paired_optimizer_differences(df)
    assert len(cells) == 2 * 2 * 6 and set(cells.objective) == {"policy_divergence",
                                                                 "latent_drift"}
    # dreamer's cells differ by -gap (apgd lower), r2dreamer's by 0: D_i = -gap_i / 2
    assert D.to_dict() == pytest.approx({s: -gap[s] / 2 for s in seeds})
    out = analysis.strength_pilot(df)
    sd = float(np.std([-gap[s] / 2 for s in seeds], ddof=1))
    assert out["sd"] == pytest.approx(sd) and out["cells"] == 4
    assert out["pilot_seeds"] == list(seeds)
    assert out["n"] == M.n_for_power(analysis.STRENGTH_MARGIN, sd, 0.8, 0.05, 10)
    assert out["power"] >= 0.8
    with pytest.raises(ValueError, match="no cell has both"):
        analysis.paired_optimizer_differences(df[df.optimizer != "apgd"])


# --- intervals that hold their level (statistics: part B) ----------------------------------

def _mixture(rng, shape, p_high=0.45):
    """Scores like reacher's clean episodes: bimodal, about half near 0.03, half near 0.9."""
    high = rng.random(shape) < p_high
    return np.clip(np.where(high, rng.normal(0.9, 0.05, shape), rng.normal(0.03, 0.03, shape)),
                   0, 1)


def _coverage(sample, mu, n, cells=4000, kind="continuous"):
    x = sample((cells, n))
    hits = [(iv.lo <= mu <= iv.hi) for iv in (M.interval(row, kind) for row in x)]
    return float(np.mean(hits))


@pytest.mark.parametrize("n", [3, 5, 10, 20])
def test_the_continuous_interval_holds_its_level_on_normal_and_bimodal_scores(n):
    rng = np.random.default_rng(n)
    mu = float(_mixture(np.random.default_rng(0), (2_000_000,)).mean())
    assert 0.40 < float(_mixture(rng, (100_000,)).std()) < 0.45  # SD about 0.4, as on reacher
    for sample, true in ((lambda s: rng.normal(0.5, 0.2, s), 0.5), (lambda s: _mixture(rng, s), mu)):
        cov = _coverage(sample, true, n)
        if n == 3:
            assert cov >= 0.93, (n, cov)
        else:
            assert 0.93 <= cov <= 0.97, (n, cov)


def test_the_bca_bootstrap_it_replaces_under_covers_at_three_seeds():
    """The reason for the change: BCa over three episodes covers far below 95%."""
    rng = np.random.default_rng(1)
    x = rng.normal(0.5, 0.2, (300, 3))
    cov = np.mean([lo <= 0.5 <= hi for lo, hi in
                   (M.bootstrap_ci(r, n_resamples=500) for r in x)])
    assert cov < 0.85
    assert _coverage(lambda s: rng.normal(0.5, 0.2, s), 0.5, 3, cells=300) > 0.9


@pytest.mark.parametrize("n", [3, 5, 10, 20])
def test_the_binary_interval_covers_every_rate_exactly(n):
    """Exact binomial coverage (every outcome k weighted by its probability) >= 93% for every
    p in 0.1 .. 0.9; the interval is a function of the count alone."""
    from scipy import stats
    for p in np.round(np.arange(0.1, 0.91, 0.1), 1):
        cov = 0.0
        for k in range(n + 1):
            iv = M.interval(np.r_[np.ones(k), np.zeros(n - k)], "binary")
            assert iv.method == "clopper-pearson" and iv.n == n
            cov += stats.binom.pmf(k, n, p) * (iv.lo <= p <= iv.hi)
        assert cov >= 0.93, (n, p, cov)


@pytest.mark.parametrize("n", [3, 5, 8, 10, 20])
def test_the_paired_binary_interval_covers_by_exact_enumeration(n):
    """Per-seed differences of two 0/1 outcomes: coverage of the mean difference, summed over
    every (b, c) outcome of a trinomial, >= 93% for a grid of (P(+1), P(-1))."""
    from scipy import stats
    for pp, pm in ((0.1, 0.1), (0.3, 0.1), (0.5, 0.2), (0.2, 0.6), (0.4, 0.4), (0.7, 0.1),
                   (0.05, 0.0), (0.9, 0.05)):
        cov, true = 0.0, pp - pm
        for b in range(n + 1):
            for c in range(n + 1 - b):
                d = np.r_[np.ones(b), -np.ones(c), np.zeros(n - b - c)]
                iv = M.interval(d, "paired_binary")
                prob = stats.multinomial.pmf([b, c, n - b - c], n, [pp, pm, 1 - pp - pm])
                cov += prob * (iv.lo - 1e-12 <= true <= iv.hi + 1e-12)
        assert cov >= 0.93, (n, pp, pm, cov)


def test_interval_names_its_method_and_refuses_bad_kinds():
    assert M.interval([0.2, 0.4, 0.6, 0.5, 0.3]).method == "student-t"
    assert M.interval([0.2, 0.4, 0.6]).method == "student-t ∪ bounded"
    assert M.interval([-0.2, 0.4, 0.6]).method == "student-t"  # differences: not bounded
    assert M.interval([1, 0, -1], "paired_binary").method == "clopper-pearson (bounded, paired)"
    iv = M.interval([np.nan, 0.5])
    assert iv.n == 1 and iv.lo == iv.hi == 0.5
    with pytest.raises(ValueError, match="valid: continuous, binary, paired_binary"):
        M.interval([0.1, 0.2], "bca")
    with pytest.raises(ValueError, match="0/1"):
        M.interval([0.5, 1.0], "binary")


def test_one_sided_p_is_a_valid_level_test_and_the_sign_flip_is_exact():
    rng = np.random.default_rng(3)
    # under H0 (mean == margin) the t-test rejects at 5% about 5% of the time
    ps = [M.one_sided_p(rng.normal(0.02, 0.05, 12), margin=0.02) for _ in range(4000)]
    assert 0.04 <= np.mean(np.asarray(ps) <= 0.05) <= 0.06
    # the sign-flip test: 3 of 3 positive differences give p = 1/8 against "greater"
    assert M.one_sided_p([1, 1, 1], alternative="greater", kind="paired_binary") == 0.125
    assert M.one_sided_p([1, 1, 1], alternative="less", kind="paired_binary") == 1.0
    assert M.one_sided_p([-0.3, -0.2, -0.4, -0.1, -0.2], alternative="less") < 0.01


def test_holm_and_benjamini_hochberg_match_their_textbook_steps():
    p = np.array([0.01, 0.04, 0.03, 0.005, np.nan])
    np.testing.assert_allclose(M.holm(p)[:4], [0.03, 0.06, 0.06, 0.02])
    np.testing.assert_allclose(M.benjamini_hochberg(p)[:4], [0.02, 0.04, 0.04, 0.02])
    assert np.isnan(M.holm(p)[4]) and np.isnan(M.benjamini_hochberg(p)[4])
    # Holm controls the family-wise error: 20 true nulls reject anything in about 5% of families
    rng = np.random.default_rng(0)
    fw = np.mean([(M.holm(rng.random(20)) <= 0.05).any() for _ in range(4000)])
    assert fw <= 0.06


def test_failures_by_chance_is_the_binomial_tail():
    r = M.failures_by_chance(19, 160, alpha=0.025)
    assert r["expected"] == 4.0 and r["p"] < 1e-5  # notebook 03's check 5: not chance
    assert M.failures_by_chance(0, 10)["p"] == 1.0
    assert abs(M.failures_by_chance(1, 1, 0.05)["p"] - 0.05) < 1e-12
    with pytest.raises(ValueError, match="3 failures of 2 tests"):
        M.failures_by_chance(3, 2)


def _strength_frame(diff, seeds=range(12)):
    """Episodes of clean, PGD and APGD cells at eps (0, 0.1): per (victim, objective) and seed,
    APGD's nAUC minus PGD's is ``diff[(victim, objective)][i]`` (nAUC over (0, 0.1) is the mean
    of the clean and attacked scores, so a score lower by x lowers nAUC by x / 2)."""
    rows, base = [], dict(task="dmc/cartpole-balance", mode="full", defense=None, source=None)
    for (victim, objective), d in diff.items():
        for i, s in enumerate(seeds):
            rows.append(dict(base, victim=victim, objective="none", optimizer="none", eps=0.0,
                             episode_seed=s, score=1.0))
            rows.append(dict(base, victim=victim, objective=objective, optimizer="pgd", eps=0.1,
                             episode_seed=s, score=0.5))
            rows.append(dict(base, victim=victim, objective=objective, optimizer="apgd",
                             eps=0.1, episode_seed=s, score=0.5 + 2 * d[i]))
    return pd.DataFrame(rows).drop_duplicates(["victim", "objective", "optimizer", "eps",
                                               "episode_seed"])


def test_the_acceptance_rule_needs_the_pooled_bound_and_the_holm_guard():
    """apgd at least as strong as pgd: the one-sided upper bound of mean(D) below 0.02 and no
    cell worse by more than 0.05 beyond chance (Holm); one cell much worse fails the guard even
    when the pooled mean passes; a pooled mean well above the margin is contradicted."""
    from arb4wm import analysis

    rng = np.random.default_rng(0)
    noise = lambda: rng.normal(0, 0.005, 12)  # noqa: E731
    good = {("dreamer", "policy_divergence"): -0.03 + noise(),
            ("dreamer", "latent_drift"): -0.01 + noise(),
            ("r2dreamer", "policy_divergence"): 0.0 + noise()}
    r = analysis.acceptance_rule(_strength_frame(good))
    assert r["holds"] and r["verdict"] == "holds" and r["n"] == 12 and r["cells_compared"] == 3
    assert r["upper_D"] < 0.02 and r["guard_failures"] == 0
    assert r["a_stronger_cells"] >= 1  # the described superiority list (BH)
    assert "holds" in analysis.acceptance_markdown(r)
    # one cell 0.15 worse: pooled mean(D) ~ +0.02 - 0.03 ... the guard catches it
    bad = dict(good)
    bad[("r2dreamer", "latent_drift")] = 0.15 + noise()
    bad[("dreamer", "policy_divergence")] = -0.12 + noise()
    r = analysis.acceptance_rule(_strength_frame(bad))
    assert r["upper_D"] < 0.02 and not r["guard_holds"] and not r["holds"]
    assert r["verdict"] == "contradicted" and r["largest_excess"]["objective"] == "latent_drift"
    # apgd clearly weaker everywhere: contradicted; noise around the margin: unresolved
    weaker = {k: 0.06 + noise() for k in good}
    assert analysis.acceptance_rule(_strength_frame(weaker))["verdict"] == "contradicted"
    near = {k: 0.02 + rng.normal(0, 0.03, 12) for k in good}
    r = analysis.acceptance_rule(_strength_frame(near))
    assert r["verdict"] == "unresolved" and r["guard_mde"] > 0


def _episodes(task, scores_by_cell, seeds):
    """Episode rows in the shape of ``grid.load``: ``scores_by_cell`` maps (victim, objective,
    optimizer, eps) to one score per seed."""
    return pd.DataFrame([dict(victim=v, task=task, objective=o, optimizer=opt, eps=e,
                              episode_seed=s, score=float(x), mode="full", n=np.nan,
                              defense=None, adaptive=False, source=None)
                         for (v, o, opt, e), xs in scores_by_cell.items()
                         for s, x in zip(seeds, xs)])


def test_every_table_interval_at_three_seeds_is_metrics_interval_and_names_its_method():
    """At n = 3 the tables' intervals are metrics.interval's (t widened by the bounded-data
    bound for DMC scores, Clopper-Pearson for MetaWorld success), not a bootstrap's; each
    table names the method and n; a pooled table is paired by seed."""
    from arb4wm import analysis

    seeds = [20, 21, 22]
    dmc = _episodes("dmc/reacher-easy", {
        ("dreamer", "none", "none", 0.0): [0.9, 0.2, 0.8],
        ("dreamer", "policy_divergence", "pgd", 0.08): [0.5, 0.1, 0.7]}, seeds)
    mw = _episodes("metaworld/reach", {
        ("dreamer", "none", "none", 0.0): [1, 0, 1],
        ("dreamer", "policy_divergence", "pgd", 0.08): [0, 0, 1]}, seeds)
    clean = analysis.clean_scores(pd.concat([dmc, mw])).set_index("task")
    want = M.interval([0.9, 0.2, 0.8], "continuous")
    r = clean.loc["dmc/reacher-easy"]
    assert (r.ci_low, r.ci_high, r.ci_method, r.ci_n) == pytest.approx(tuple(want))
    assert r.ci_method == "student-t ∪ bounded"
    r = clean.loc["metaworld/reach"]
    assert (r.ci_low, r.ci_high) == pytest.approx(M.interval([1, 0, 1], "binary")[:2])
    assert r.ci_method == "clopper-pearson"
    curves = analysis.attack_curves(mw)
    assert set(curves.ci_method) == {"clopper-pearson"} and (curves.ci_n == 3).all()
    cells = analysis.nauc_cells(dmc)
    per_episode = M.nauc([0, 0.08], np.array([[0.9, 0.5], [0.2, 0.1], [0.8, 0.7]]))
    assert (cells.ci_low[0], cells.ci_high[0]) == pytest.approx(
        M.interval(per_episode, "continuous")[:2])
    assert cells.ci_method[0] == "student-t ∪ bounded" and cells.ci_n[0] == 3
    # Table 1 pooled over two DMC tasks: each seed's mean over the tasks, then over seeds
    two = pd.concat([dmc, _episodes("dmc/cartpole-balance", {
        ("dreamer", "none", "none", 0.0): [0.5, 0.6, 0.7]}, seeds)])
    t1 = analysis.table1(two).iloc[0]
    lo, hi, method, n = M.interval(np.mean([[0.9, 0.2, 0.8], [0.5, 0.6, 0.7]], axis=0))
    assert t1["DMC CI"] == f"[{lo:.3f}, {hi:.3f}]"
    assert (t1["DMC CI method"], t1["DMC n"]) == (method, 3)
    t1 = analysis.table1(mw).iloc[0]  # one MetaWorld task: its 0/1 successes
    assert t1["MetaWorld CI method"] == "clopper-pearson"


def test_table2_averages_one_single_step_and_one_iterative_result_per_setting():
    """Eq. 15 averages O = {single-step, iterative}: with FGSM and three iterative optimizers
    in the results, the paper setting is the mean of FGSM and PGD, the strong one of FGSM and
    APGD; every optimizer at once still weighs the classes one half each (not 1:3)."""
    from arb4wm import analysis

    nauc = {"fgsm": 0.8, "pgd": 0.6, "pgd_madry": 0.4, "apgd": 0.2}
    cells = pd.DataFrame([dict(victim="dreamer", task="dmc/reacher-easy",
                               objective="policy_divergence", optimizer=o, nauc=v)
                          for o, v in nauc.items()]
                         + [dict(victim="dreamer", task="dmc/reacher-easy", objective="random",
                                 optimizer="none", nauc=0.9)])
    paper = analysis.table2(cells, literal=True, setting="paper").iloc[0]
    assert paper["Policy div."] == pytest.approx((0.8 + 0.6) / 2)
    assert paper["Worst case"] == pytest.approx(0.6)  # the setting's own optimizers only
    strong = analysis.table2(cells, literal=True, setting="strong").iloc[0]
    assert strong["Policy div."] == pytest.approx((0.8 + 0.2) / 2)
    every = analysis.table2(cells, literal=True).iloc[0]
    assert every["Policy div."] == pytest.approx((0.8 + (0.6 + 0.4 + 0.2) / 3) / 2)
    assert every["Policy div."] != pytest.approx(np.mean(list(nauc.values())))
    assert every["Random"] == pytest.approx(0.9)
    with pytest.raises(ValueError, match="attack setting 'strong': no cell of apgd"):
        analysis.table2(cells[cells.optimizer != "apgd"], literal=True, setting="strong")
    t3 = analysis.table3(cells, literal=True, setting="paper")
    assert t3["count"].sum() == 1


def test_the_audit_is_holm_adjusted_per_check_and_counts_failures_against_chance():
    """Each check is one family: its one-sided p-values are Holm-adjusted, a comparison fails
    at p_holm <= AUDIT_TOLERANCE, and the unadjusted failures are set against the binomial
    null (failures_by_chance), in the table and in the Markdown, computed, not a constant."""
    analysis, df = _audit_grid()
    summary, comp = analysis.attack_audit(df)
    for check, c in comp.groupby("check"):
        np.testing.assert_allclose(c.p_holm, M.holm(c.p.to_numpy()))
    assert (comp.passed == ~(comp.p_holm <= M.AUDIT_TOLERANCE)).all()
    assert set(comp.ci_method) <= {"student-t", "student-t ∪ bounded"}
    s = summary.set_index("check")
    for check, r in s.iterrows():
        c = comp[comp.check == check]
        want = M.failures_by_chance(int((c.p <= M.AUDIT_TOLERANCE).sum()), len(c))
        assert (r.failed_unadjusted, r.expected_by_chance, r.p_by_chance) == pytest.approx(
            (want["failures"], want["expected"], want["p"]))
    text = analysis.audit_markdown(summary, comp)
    assert "1 in 40" not in text
    six = s.loc[6]
    assert (f"{six.failed_unadjusted} of {six.compared} below the unadjusted level 0.05, "
            f"{six.expected_by_chance:.2f} expected by chance") in text
    # a weak, consistent excess over many comparisons: none fails after Holm, but the count
    # of unadjusted failures is far beyond chance
    rng = np.random.default_rng(4)
    rows = []
    for k in range(12):
        for seed in range(10):
            base = dict(victim="dreamer", task="dmc/cartpole-balance", mode="full", n=np.nan,
                        defense=None, adaptive=False, source=None, episode_seed=seed)
            x = rng.normal(0.5, 0.05)
            rows += [dict(base, objective=f"o{k}", optimizer="fgsm", eps=0.04, score=x),
                     dict(base, objective=f"o{k}", optimizer="pgd", eps=0.04,
                          score=x + 0.03 + rng.normal(0, 0.05))]
    s, c = analysis.attack_audit(pd.DataFrame(rows))
    six = s.set_index("check").loc[6]
    assert six.failed_unadjusted > six.expected_by_chance and six.p_by_chance < 0.05


def test_the_settings_verdicts_are_benjamini_hochberg_within_the_table():
    from arb4wm import analysis

    seeds = list(range(20, 30))
    rng = np.random.default_rng(2)
    cells_ = {}
    for k, shift in enumerate((-0.3, 0.0, 0.0, 0.02)):
        for opt, m in (("fgsm", 0.8), ("pgd", 0.6), ("apgd", 0.6 + shift)):
            cells_[("dreamer", f"o{k}", opt, 0.04)] = m + rng.normal(0, 0.05, 10)
    cells_[("dreamer", "none", "none", 0.0)] = np.ones(10)
    df = _episodes("dmc/reacher-easy", cells_, seeds)
    c = analysis.setting_comparison(analysis.nauc_cells(df), df=df)
    two = np.minimum(1, 2 * np.fmin(c.p_paper_stronger, c.p_strong_stronger))
    np.testing.assert_allclose(c.q_value, M.benjamini_hochberg(two))
    assert (c.strong_stronger == ((c.q_value <= 0.05) & (c.gap < 0))).all()
    assert c.set_index("objective").loc["o0", "strong_stronger"]
    assert set(c.ci_method) == {"student-t"} and (c.ci_n == 10).all()
    assert "Benjamini-Hochberg at q = 0.05 over the 4 cells" in c.attrs["verdicts"]
