"""Seed blocks (arb4wm.seeds), the schema's seed bounds and the gate's lower bounds."""
from __future__ import annotations

import numpy as np
import pytest

from arb4wm import metrics, schema, seeds, zoo


def test_blocks_are_disjoint_and_below_every_training_seed():
    spans = sorted((b.start, b.stop, b.name) for b in seeds.BLOCKS)
    for (a0, a1, a), (b0, b1, b) in zip(spans, spans[1:]):
        assert a1 <= b0, f"blocks {a} and {b} overlap"
    from arb4wm.train import EVAL_SEED_BASE, TRAIN_SEED_BASE
    from arb4wm.zoo import VALIDATION_SEEDS

    assert seeds.TRAINING.start == TRAIN_SEED_BASE and seeds.TRAINING.stop == seeds.SEED_MAX + 1
    assert EVAL_SEED_BASE in seeds.PERIODIC and all(s in seeds.VALIDATION for s in VALIDATION_SEEDS)
    assert set(seeds.CHOOSING) | set(seeds.REPORTING) == {b.name for b in seeds.BLOCKS}
    assert not set(seeds.CHOOSING) & set(seeds.REPORTING)
    assert seeds.GATE_SEEDS == tuple(range(100, 120))
    with pytest.raises(ValueError, match="holds 20 seeds; asked for 21"):
        seeds.GATE.take(21)
    with pytest.raises(ValueError, match="unknown seed block 'test'; valid: legacy"):
        seeds.block("test")


def test_no_shipped_victim_was_chosen_or_trained_on_the_gate_or_reporting_blocks():
    """Every seed that chose a shipped victim (periodic evaluation, validation) lies in a
    choosing block other than the gate; its training seeds start at 1000, above every other
    block, and its longest run could not reach past 2**32."""
    for e in zoo.entries():
        chose = zoo.selection_seeds(e.get("selected"))
        where = {seeds.block_of(s).name for s in chose}
        assert where <= {"legacy", "validation", "periodic", "probes"}, (e["agent"], e["task"])
        assert e.get("run_steps", e["steps"]) < seeds.SEED_MAX - seeds.TRAINING.start


@pytest.mark.parametrize("bad", [-1, 2**32, 2**64 + 5])
def test_seeds_out_of_the_simulators_range_are_refused_in_the_schema(bad):
    with pytest.raises(schema.SchemaError, match=r"out of range; seeds are integers in \[0, "
                                                 r"4294967295\]"):
        schema.seeds([20, bad], "spec: key 'seeds'")
    assert schema.seeds([0, seeds.SEED_MAX], "ok") == [0, seeds.SEED_MAX]


def test_many_seeds_are_checked_for_repeats_in_linear_time():
    """20,000 distinct seeds and one repeat: found and named (the check counts once)."""
    values = list(range(20_000)) + [7]
    with pytest.raises(schema.SchemaError, match=r"seed\(s\) \[7\] appear more than once"):
        schema.seeds(values, "spec")


def test_clopper_pearson_lower_bound_covers_every_rate_exactly():
    """Exact binomial coverage of the one-sided 95% bound: >= 95% at every true rate."""
    from scipy import stats

    for n in (10, 20, 40):
        bounds = np.array([metrics.clopper_pearson_lower(k, n) for k in range(n + 1)])
        for p in np.linspace(0.05, 0.95, 19):
            covered = bounds <= p  # the bound lies below the truth
            cover = float(stats.binom.pmf(np.arange(n + 1), n, p)[covered].sum())
            assert cover >= 0.95 - 1e-12, (n, p, cover)
    assert metrics.clopper_pearson_lower(0, 20) == 0.0
    # Dreamer on reach passed the old gate at 6/20 = 0.300 against the bar 0.30: its bound
    assert metrics.clopper_pearson_lower(6, 20) == pytest.approx(0.1396, abs=1e-4)


@pytest.mark.parametrize("n", [5, 10, 20])
def test_t_lower_bound_holds_its_level(n):
    """Simulated coverage of the one-sided 95% t bound over 4,000 cells: normal data and a
    bimodal mixture like reacher's clean scores (SD about 0.4) both within 93-97%."""
    rng = np.random.default_rng(n)
    normal = rng.normal(0.5, 0.2, (4000, n))
    bimodal = np.where(rng.random((4000, n)) < 0.55, rng.normal(0.9, 0.05, (4000, n)),
                       rng.normal(0.1, 0.05, (4000, n)))
    for data, mean in ((normal, 0.5), (bimodal, 0.55 * 0.9 + 0.45 * 0.1)):
        lower = np.array([metrics.t_lower_bound(row) for row in data])
        cover = float(np.mean(lower <= mean))
        assert 0.93 <= cover <= 0.97, (n, cover)


def test_the_gate_judges_the_lower_bound_not_the_point_estimate():
    base = dict(random=[0.0] * 20, zero=[0.0] * 20)
    six = [1.0] * 6 + [0.0] * 14  # 0.300: at the old bar exactly
    g = zoo.judge(six, "metaworld/reach", base)
    assert g["mean"] == pytest.approx(0.3) and g["bar"] == pytest.approx(0.3)
    assert g["method"] == "clopper-pearson" and not g["passed"] and g["clears_baseline"]
    strong = zoo.judge([1.0] * 17 + [0.0] * 3, "metaworld/reach", base)
    assert strong["passed"] and strong["lower"] > 0.3
    dmc = zoo.judge(np.full(20, 0.6) + np.linspace(-0.05, 0.05, 20), "dmc/reacher-easy",
                    dict(random=[0.1] * 20, zero=[0.2] * 20))
    assert dmc["method"] == "student-t" and dmc["bar"] == pytest.approx(0.35) and dmc["passed"]
    with pytest.raises(ValueError, match="needs 0/1 scores"):
        zoo.judge([0.5] * 20, "metaworld/reach", base)


def _profile_seeds(profile: str) -> dict:
    """Every episode seed each notebook of ``profile`` reports on."""
    from arb4wm import notebook as nb
    from arb4wm.reproduce import notebooks
    from arb4wm.ui.report import UIConfig

    out = {}
    for name in notebooks():
        p = nb.load_params(profile, name)
        if "seeds" in p:
            out[name] = list(p["seeds"])
        elif name.startswith("06"):
            out[name] = [p["seed"]]
        elif "config" in p:
            out[name] = UIConfig(seeds=p["config"]["seeds"]).seed_list()
    return out


@pytest.mark.parametrize("profile", ["smoke", "standard"])
def test_each_profile_reports_on_seeds_of_its_own_block(profile):
    block = seeds.block(profile)
    for name, used in _profile_seeds(profile).items():
        outside = [s for s in used if s not in block]
        assert not outside, f"{profile} {name}: seeds {outside} are outside {block}"


def test_the_quick_profile_reports_on_seeds_of_its_own_block():
    test_each_profile_reports_on_seeds_of_its_own_block("quick")


def test_the_quick_profile_plays_only_the_tasks_every_victim_clears_at_its_horizon():
    """Quick is honest: its tasks are the zoo's tasks on which every victim's gate-block lower
    bound clears the better blind baseline at the quick horizon (analysis.eligible_tasks, from
    the records `arb4wm zoo gate --frames 100` wrote into the manifest); each notebook plays
    those (03 and 04: the DMC ones; 05: the DMC ones, for want of an eligible reacher-easy)."""
    from arb4wm import analysis
    from arb4wm import notebook as nb

    eligible, left_out = analysis.eligible_tasks(100)
    assert eligible, "no task is eligible at 100 frames"
    assert set(eligible) | set(left_out.task) == {e["task"] for e in zoo.entries()}
    dmc = [t for t in eligible if t.startswith("dmc/")]
    for name, want in (("01_clean_performance", eligible), ("02_attack_objectives", eligible),
                       ("03_temporal_modes", dmc), ("04_defenses", dmc), ("05_transfer", dmc)):
        p = nb.load_params("quick", name)
        assert p["episode_frames"] == 100
        assert sorted(p["tasks"]) == sorted(want), (name, p["tasks"], want)
