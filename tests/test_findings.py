"""The paper's findings as tests over seeds (arb4wm.findings), the ranking's rank frequencies and
its partial-ranking title, and the intervals beside Tables 2 and 4: synthetic episode frames in
the shape of arb4wm.grid.load."""
from __future__ import annotations

import numpy as np
import pandas as pd
import pytest

from arb4wm import analysis, findings, metrics

GRADIENT = findings.GRADIENT
TASKS = ("dmc/cartpole-balance", "dmc/reacher-easy")


def episodes(sign: float = 1.0, seeds=range(20, 30), noise: float = 0.02, scale: float = 1.0,
             victims=("r2dreamer", "dreamer"), sparse=(2, 4, 6), rng_seed: int = 0,
             parts=("02", "03", "04", "05")) -> pd.DataFrame:
    """One frame holding every notebook's cells. ``sign`` +1: every effect in the paper's
    direction, well beyond its margin; -1: every effect the other way; ``scale`` 0 (with
    noise): no effect at all. Scores are damage below a clean score of 0.95, per seed noisy."""
    rng = np.random.default_rng(rng_seed)
    paper = sign > 0
    rows = []
    base = dict(mode="full", n=np.nan, defense=None, adaptive=False, source=None)

    def add(victim, task, score, **kw):
        for s in seeds:
            rows.append(dict(base, victim=victim, task=task, episode_seed=int(s),
                             score=float(score + rng.normal(0, noise)), **kw))

    for v in victims:
        # the ranking: R2-Dreamer loses half the damage (the paper) or twice it
        f = (0.5 if v == "r2dreamer" else 1.0) if paper else (1.0 if v == "r2dreamer" else 0.5)
        f = 0.75 + (f - 0.75) * scale

        def dmg(x):
            return 0.95 - scale * f * x - (1 - scale) * 0.2

        for t in TASKS:
            add(v, t, 0.95, objective="none", optimizer="none", eps=0.0)
            if "02" in parts:
                add(v, t, dmg(0.05 if paper else 0.45), objective="random", optimizer="none",
                    eps=0.08)
                for o in GRADIENT:
                    strong = (0.1 if paper else -0.1) if o in findings.STRONGEST else 0.0
                    for opt, extra in (("fgsm", 0.0), ("pgd", 0.15 if paper else -0.15)):
                        add(v, t, dmg(0.25 + strong + extra), objective=o, optimizer=opt,
                            eps=0.08)
            if "03" in parts:
                if "02" not in parts:  # 03's full-frame cell is 02's
                    add(v, t, dmg(0.25), objective="latent_drift", optimizer="fgsm", eps=0.08)
                modes = {"first_half": 0.15, "second_half": 0.05} if paper else \
                    {"first_half": 0.5, "second_half": 0.7}
                for m, x in modes.items():
                    add(v, t, dmg(x), objective="latent_drift", optimizer="fgsm", eps=0.08, mode=m)
                for n in sparse:
                    x = 0.6 / n if paper else 0.1 * n
                    add(v, t, dmg(x), objective="latent_drift", optimizer="fgsm", eps=0.08,
                        mode="sparse", n=n)
            if "04" in parts:
                atk = dmg(0.25)  # 02's policy divergence, FGSM
                drop = 0.95 - atk
                for adaptive, rec in ((False, 0.5 if paper else -0.5),
                                      (True, 0.2 if paper else 0.9)):
                    rec = rec * (f if paper else 1 / f) * scale  # scale 0: no recovery
                    add(v, t, atk + rec * drop, objective="policy_divergence", optimizer="fgsm",
                        eps=0.08, defense="jpeg", adaptive=adaptive)
                if "02" not in parts:
                    add(v, t, atk, objective="policy_divergence", optimizer="fgsm", eps=0.08)
            if "05" in parts and t == "dmc/reacher-easy":
                add(v, t, dmg(0.4), objective="policy_divergence", optimizer="mifgsm", eps=0.08)
                for src in victims:
                    if src != v:
                        add(v, t, dmg(0.1 if paper else 0.7), objective="policy_divergence",
                            optimizer="mifgsm", eps=0.08, source=src)
    return pd.DataFrame(rows)


def verdicts(t):
    return dict(zip(t.finding, t.verdict))


@pytest.fixture(scope="module")
def paper_table():
    return findings.table(episodes(+1.0))


def test_every_finding_holds_on_effects_beyond_their_margins(paper_table):
    assert set(verdicts(paper_table).values()) == {"holds"}, paper_table[["finding", "verdict",
                                                                          "p", "note"]]
    assert len(paper_table) == len(findings.FINDINGS)
    row = paper_table.set_index("finding").loc["PGD >= FGSM"]
    assert row["estimate"] == pytest.approx(-0.15 / 2 * 0.75, abs=0.01)  # nAUC: half the drop
    assert "student-t" in row["interval"] and "n=10" in row["interval"] and row["n"] == 10
    rank = paper_table.set_index("finding").loc["R2-Dreamer ranks first"]
    assert "not algorithms" in rank["note"]


def test_every_finding_is_contradicted_by_the_opposite_effects():
    t = findings.table(episodes(-1.0))
    assert set(verdicts(t).values()) == {"contradicted"}, t[["finding", "verdict", "p", "note"]]
    assert (t["p"] > 0.5).all()


def test_noise_alone_leaves_every_finding_unresolved_with_its_detectable_effect():
    t = findings.table(episodes(+1.0, scale=0.0, noise=0.05, rng_seed=3))
    v = verdicts(t)
    # PGD >= FGSM is non-inferiority within delta: equal optimizers satisfy it
    assert v.pop("PGD >= FGSM") == "holds"
    assert set(v.values()) == {"unresolved"}, t[["finding", "verdict", "p", "note"]]
    open_ = t[t.verdict == "unresolved"]
    assert (open_["MDE"] > 0).all() and np.isfinite(open_["MDE"]).all()
    assert open_.note.str.contains("MDE").all()
    assert (open_["p (Holm)"] > findings.ALPHA).all()


def test_missing_cells_are_not_measured_and_say_what_they_need():
    t = findings.table(episodes(+1.0, parts=("02",)))
    v = verdicts(t)
    assert v["gradient > random"] == "holds"
    for name in ("full <= first-half <= second-half", "sparse weakens with n",
                 "defenses partly recover", "adaptive lowers recovery", "transfer < white-box",
                 "R2-Dreamer ranks first"):
        assert v[name] == "not measured", name
    notes = t.set_index("finding").note
    assert "first_half" in notes["full <= first-half <= second-half"]
    assert "two sparse:N" in notes["sparse weakens with n"]
    assert "Sparse n=2 nAUC" in notes["R2-Dreamer ranks first"]
    # one sparse n only: nothing to compare
    one = findings.table({"03": episodes(+1.0, parts=("03",), sparse=(4,))}, notebook="03")
    assert verdicts(one)["sparse weakens with n"] == "not measured"
    assert verdicts(one)["full <= first-half <= second-half"] == "holds"


def test_the_family_is_holm_adjusted_and_a_notebook_gets_its_own_rows(paper_table):
    t = findings.table(episodes(+1.0, scale=0.15, noise=0.03, rng_seed=1))
    assert np.allclose(t["p (Holm)"], metrics.holm(t["p"]), equal_nan=True)
    holds = t.verdict == "holds"
    assert (t.loc[holds, "p (Holm)"] <= findings.ALPHA).all()
    assert (t.loc[t.verdict == "unresolved", "p (Holm)"] > findings.ALPHA).all()
    # a raw p below the level that Holm lifts above it is not a finding that holds
    raw_only = (t["p"] <= findings.ALPHA) & (t["p (Holm)"] > findings.ALPHA)
    assert not holds[raw_only].any()
    two = findings.table(episodes(+1.0), notebook="03")
    assert list(two.finding) == [f.name for f in findings.FINDINGS if f.notebook == "03"]
    assert "2 rows" in two.attrs["caption"]
    md = findings.markdown(two)
    assert md.count("| holds |") == 2


def test_the_intersection_union_test_needs_every_component():
    """First-half more damaging than full-frame: the order fails on one component only, so the
    finding does not hold (and the note gives both components)."""
    df = episodes(+1.0, parts=("03",))
    first = (df["mode"] == "first_half")
    df.loc[first, "score"] -= 0.6  # first-half now below full-frame
    t = findings.table({"03": df}, notebook="03").set_index("finding")
    row = t.loc["full <= first-half <= second-half"]
    assert row.verdict == "contradicted"
    assert "full - first-half" in row.note and "first-half - second-half" in row.note


def test_the_registry_is_frozen():
    f = findings.FINDINGS[0]
    with pytest.raises(Exception):
        f.margin = 1.0
    assert findings.FINDINGS[1].margin == analysis.STRENGTH_MARGIN
    assert {g.notebook for g in findings.FINDINGS} <= set(findings.NOTEBOOKS)


# ----------------------------------------------------------------------------- the ranking


def _ranking_inputs(df):
    full = analysis.nauc_cells(df, n_resamples=200)
    modes = analysis.nauc_cells(df, extra=("mode", "n"), n_resamples=200)
    rec = analysis.recovery_cells(df)
    return full, modes, rec


def test_rank_frequencies_sum_to_one_and_a_dominant_victim_is_first():
    df = episodes(+1.0, victims=("r2dreamer", "dreamer", "infonce"))
    full, modes, rec = _ranking_inputs(df)
    t = analysis.ranking_table(full, modes, rec, episodes=(df, df, df), n_resamples=300)
    cols = ["P(1st)", "P(2nd)", "P(3rd)"]
    assert np.allclose(t[cols].sum(axis=1), 1.0)
    assert np.allclose(t[cols].sum(axis=0), 1.0)  # each rank goes to one victim per resample
    top = t.set_index("victim").loc["R2-Dreamer"]
    assert top["rank"] == 1 and top["P(1st)"] > 0.99
    assert "300 seed resamples of 10 seeds" in t.attrs["rank_frequencies"]
    assert not t.attrs["partial"] and "partial" not in t.attrs["title"]
    # seeded: the same frequencies again, and each resample draws whole seeds
    per_seed = np.random.default_rng(0).normal(size=(6, 3, 5)) + [0, 0, 0, 0, 5]
    one, used = analysis.rank_frequencies(per_seed, [0, 3], [0.5, 0.5], 200, seed=1)
    assert used == 200 and np.array_equal(
        one, analysis.rank_frequencies(per_seed, [0, 3], [0.5, 0.5], 200, seed=1)[0])


def test_two_equal_victims_share_the_first_rank():
    df = episodes(+1.0, scale=0.0, noise=0.05)
    full, modes, rec = _ranking_inputs(df)
    t = analysis.ranking_table(full, modes, rec, episodes=(df, df, df), n_resamples=400)
    assert (t["P(1st)"] > 0.05).all() and (t["P(1st)"] < 0.95).all()


def test_a_ranking_without_sparse_2_is_named_partial_with_the_weights_used():
    df = episodes(+1.0, sparse=(4,))
    full, modes, rec = _ranking_inputs(df)
    t = analysis.ranking_table(full, modes, rec)
    title = t.attrs["title"]
    assert t.attrs["partial"] and title.startswith("partial ranking")
    assert "Sparse n=2 nAUC (not in these results)" in title
    w = np.array(metrics.RANKING_WEIGHTS)[[0, 1, 3]]
    w = w / w.sum()
    assert f"Full-frame nAUC {w[0]:.3g}" in title and f"Defense recovery {w[2]:.3g}" in title
    assert (t["ranking"] == title).all()
    assert t["Sparse n=2 nAUC"].isna().all()
    full_title = analysis.ranking_table(*_ranking_inputs(episodes(+1.0))).attrs["title"]
    assert not full_title.startswith("partial")


def test_the_radar_title_says_partial_ranking():
    from arb4wm import plots

    df = episodes(+1.0, sparse=(4,))
    t = analysis.ranking_table(*_ranking_inputs(df))
    fig = plots.radar(t, analysis.RANKING_DIMENSIONS)
    text = " ".join(a.get_title() for a in fig.axes) + fig._suptitle.get_text()
    assert "partial ranking" in text and "Sparse n=2" in text


# ----------------------------------------------------------------------------- Tables 2 and 4


def test_table2_intervals_give_each_average_and_the_worst_case_an_interval():
    df = episodes(+1.0, parts=("02",))
    cells = analysis.nauc_cells(df, n_resamples=200)
    t = analysis.table2_intervals(df, cells, n_resamples=500, literal=True)
    t2 = analysis.table2(cells, literal=True)
    assert list(t.victim) == list(t2.victim)
    assert np.allclose(t["Avg."], t2["Avg."])
    assert np.allclose(t[analysis.WORST], t2[analysis.WORST])
    for _, r in t.iterrows():
        lo, hi = (float(x) for x in r["Avg. interval"].strip("[]").split(","))
        assert lo < r["Avg."] < hi
        wlo, whi = (float(x) for x in r[f"{analysis.WORST} interval"].strip("[]").split(","))
        assert wlo < whi
        assert r["method"] == "student-t" and r["seeds"] == 10 and r["tasks"] == 2
    assert "over the evaluation seeds, conditional on these tasks" in t.attrs["caption"]
    assert "biased low" in t.attrs["caption"]


def test_the_worst_case_bootstrap_sees_the_minimum_is_biased_low():
    """Five objectives of equal true strength: the minimum of their noisy means lies below the
    common value, and the bootstrap's bias estimate is negative."""
    df = episodes(+1.0, parts=("02",), scale=0.0, noise=0.1, rng_seed=5)
    t = analysis.table2_intervals(df, n_resamples=500)
    assert (t[f"{analysis.WORST} bias"] < 0).all()


def test_table4_intervals_per_mode():
    df = episodes(+1.0, parts=("03",))
    cells = analysis.nauc_cells(df, extra=("mode", "n"), n_resamples=200)
    t = analysis.table4_intervals(df, cells, literal=True)
    t4 = analysis.table4(cells, literal=True)
    assert list(zip(t["mode"], t.victim)) == list(zip(t4["mode"], t4.victim))
    assert np.allclose(t["Avg."], t4["Avg."])
    assert t["Avg. interval"].str.startswith("[").all() and (t.seeds == 10).all()
    assert "conditional on these tasks" in t.attrs["caption"]


def test_the_findings_and_the_ranking_keep_the_pairs_the_one_exclusion_rule_keeps():
    """kept_pairs (the ranking's and the findings' filter) is Tables 2-4's exclusion rule where
    the zoo has gate-block records at the cells' horizon: on the shipped zoo at full length,
    Dreamer-Pro's lower bound on reacher-easy is below the blind baseline, so reacher-easy
    leaves for every victim although each scored above 0 clean; at a horizon never gated the
    nothing-to-lose rule still applies."""
    import pandas as pd

    from arb4wm import analysis, zoo

    g = zoo.gate_result(zoo.entry("dreamerpro", "dmc/reacher-easy"), None)
    assert g["lower"] <= g["baseline"]  # the fact the test stands on
    rows = [dict(victim=v, task=t, objective="policy_divergence", optimizer="pgd", nauc=0.3,
                 r0=0.5, episode_frames=None)
            for v in ("dreamer", "dreamerpro") for t in ("dmc/cartpole-balance", "dmc/reacher-easy")]
    nauc = pd.DataFrame(rows)
    assert analysis.kept_pairs(nauc) == {("dreamer", "dmc/cartpole-balance"),
                                         ("dreamerpro", "dmc/cartpole-balance")}
    short = nauc.assign(episode_frames=37)  # never gated at 37 frames: clean 0 is the rule
    short.loc[0, "r0"] = 0.0
    assert analysis.kept_pairs(short) == {(v, t) for v, t in zip(nauc.victim, nauc.task)} - {
        ("dreamer", "dmc/cartpole-balance")}


def test_no_finding_is_decided_on_fewer_than_ten_seeds():
    """Effects far beyond their margins on three seeds (the quick profile's n) leave every
    finding unresolved, saying why: a claim needs >= 10 seeds (findings.MIN_SEEDS)."""
    t = findings.table(episodes(+1.0, seeds=range(20, 23)))
    measured = t[t.verdict != "not measured"]
    assert len(measured) and set(measured.verdict) == {"unresolved"}
    assert all("< 10 seeds: no verdict" in n for n in measured.note)
