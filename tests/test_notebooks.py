"""Notebook parameters, the YAML profiles, and the smoke profile executed through papermill."""
from __future__ import annotations

import dataclasses
import json
import re
from types import SimpleNamespace

import numpy as np
import pandas as pd
import papermill as pm
import pytest
import torch
import yaml

import arb4wm
from arb4wm import notebook as nb
from arb4wm.agents import AGENTS
from arb4wm import reproduce, zoo

NOTEBOOKS = reproduce.notebooks()


def test_every_notebook_has_a_schema_and_an_overlay_per_other_profile():
    assert NOTEBOOKS == ["01_clean_performance", "02_attack_objectives", "03_temporal_modes",
                         "04_defenses", "05_transfer", "06_saliency", "07_ranking",
                         "08_testing_interface"]
    for name in NOTEBOOKS:
        declared = list(pm.inspect_notebook(str(nb.NOTEBOOK_DIR / f"{name}.ipynb")))
        assert set(declared) == {f.name for f in dataclasses.fields(nb.SCHEMAS[name])}, name
        for profile in ("smoke", "standard", "paper"):
            assert (nb.PARAMS_DIR / profile / f"{name}.yaml").exists(), (profile, name)
    # the quick profile is the notebooks' own parameters cells: it has no folder to drift from
    assert not (nb.PARAMS_DIR / "quick").exists()


@pytest.mark.parametrize("name", NOTEBOOKS)
def test_run_all_in_jupyterlab_computes_the_quick_profile(name):
    """The parameters cell holds the quick profile's values (profile = "quick"), so running the
    notebook top to bottom computes what `arb4wm reproduce --profile quick` computes."""
    defaults = nb.notebook_defaults(name)
    assert defaults["profile"] == "quick"
    assert nb.load_params("quick", name) == nb.check_parameters(defaults, name, name)
    # and the notebook's own validation accepts them as they are
    nb.parameters(dict(defaults), name)


def test_a_profile_set_in_the_parameters_cell_computes_that_profile(tmp_path, monkeypatch,
                                                                      capsys):
    """In JupyterLab, profile = "smoke" in the cell (the other values at the cell's defaults)
    lays params/smoke/ over the cell, saying so in one line; a value changed in the cell, or
    one papermill injected (reproduce: the overlay and its overrides), wins over the overlay."""
    name = "02_attack_objectives"
    cell = nb.notebook_defaults(name)
    smoke = nb.load_params("smoke", name)
    p = nb.parameters(dict(cell, profile="smoke"), name)
    assert vars(p) == nb.resolve_zoo(smoke)
    out = capsys.readouterr().out
    assert out.count("\n") == 1 and out.startswith(
        "profile smoke: params/smoke/02_attack_objectives.yaml laid over the parameters cell "
        "(victims, tasks, pairs, seeds, episode_frames, workers, ")
    p = nb.parameters(dict(cell, profile="smoke", seeds=[5, 6]), name)
    assert p.seeds == [5, 6] and p.episode_frames == smoke["episode_frames"]
    assert "; kept as set in the cell: seeds\n" in capsys.readouterr().out
    # papermill injected seeds equal to the cell's: set, not left at the default
    run = dict(smoke, seeds=cell["seeds"])
    p = nb.parameters(dict(run, In=["", "# Parameters\nprofile = 'smoke'\nseeds = [20, 21, 22]\n"]),
                      name)
    assert vars(p) == nb.resolve_zoo(run) and capsys.readouterr().out == ""
    assert nb.parameters(dict(cell), name).seeds == cell["seeds"]  # quick: the cell as it is
    assert capsys.readouterr().out == ""
    # a notebook saved with profile smoke outside a git checkout: its defaults are unknown
    import shutil

    import nbformat

    monkeypatch.setattr(nb, "NOTEBOOK_DIR", tmp_path)
    doc = nbformat.read(str(nb.REPO / "notebooks" / f"{name}.ipynb"), as_version=4)
    for c in doc.cells:
        c.source = c.source.replace('profile = "quick"', 'profile = "smoke"')
    nbformat.write(doc, str(tmp_path / f"{name}.ipynb"))
    assert nb.parameters(dict(cell, profile="smoke"), name).seeds == cell["seeds"]
    assert "not laid over the parameters cell: its defaults are unknown" in (
        capsys.readouterr().out)
    shutil.copyfile(nb.REPO / "notebooks" / f"{name}.ipynb", tmp_path / f"{name}.ipynb")
    assert vars(nb.parameters(dict(cell, profile="smoke"), name)) == nb.resolve_zoo(smoke)


@pytest.mark.parametrize("path", sorted(nb.PARAMS_DIR.glob("*/*.yaml")),
                         ids=lambda p: f"{p.parent.name}/{p.name}")
def test_every_overlay_key_exists_in_its_notebooks_schema_and_changes_something(path):
    assert path.parent.name in ("smoke", "standard", "paper")
    assert path.stem in NOTEBOOKS, f"{path} belongs to no notebook"
    overlay = yaml.safe_load(path.read_text()) or {}
    names = {f.name for f in dataclasses.fields(nb.SCHEMAS[path.stem])}
    assert set(overlay) <= names, set(overlay) - names
    assert "profile" not in overlay  # set by the folder
    defaults = nb.notebook_defaults(path.stem)
    same = [k for k, v in overlay.items() if defaults[k] == v]
    assert not same, f"{path} repeats the parameters cell's values for {same}"
    loaded = nb.load_params(path.parent.name, path.stem)  # the check reproduce runs
    assert loaded == nb.check_parameters({**defaults, **overlay, "profile": path.parent.name},
                                         path.stem, str(path))


def test_zoo_values_resolve_to_what_the_zoo_holds_when_the_notebook_runs():
    entries = zoo.entries()
    got = nb.resolve_zoo(dict(victims="zoo", tasks="zoo", seed=3))
    assert set(got["victims"]) == {e["agent"] for e in entries} and got["seed"] == 3
    assert got["tasks"] == [t for t in arb4wm.tasks() if t in {e["task"] for e in entries}]
    dmc = nb.resolve_zoo(dict(tasks="zoo:dmc"))["tasks"]
    assert dmc and all(t.startswith("dmc/") for t in dmc)
    if not any(e["task"].startswith("metaworld/") for e in entries):
        with pytest.raises(ValueError, match="parameter 'tasks': zoo:metaworld, and the zoo"):
            nb.resolve_zoo(dict(tasks="zoo:metaworld"))
    # lists pass through; the quick profile's grid notebooks follow the zoo's victims and play
    # the tasks every victim clears at 100 frames (test_seeds checks which)
    assert nb.resolve_zoo(dict(victims=["dreamer"]))["victims"] == ["dreamer"]
    p = nb.parameters(nb.notebook_defaults("02_attack_objectives"), "02_attack_objectives")
    assert set(p.tasks) <= set(got["tasks"]) and p.victims == got["victims"]
    with pytest.raises(ValueError, match="parameter 'task'"):  # 06's one task is named
        nb.check_parameters(dict(task="zoo"), "06_saliency", "06", complete=False)


def test_the_py_percent_twins_hold_the_notebooks_cells():
    """Each notebook is a jupytext pair (notebooks/jupytext.toml): the .py and the .ipynb hold
    the same cells, so an edit of either that was not synced fails here."""
    import jupytext
    import nbformat

    assert "ipynb,py:percent" in (nb.NOTEBOOK_DIR / "jupytext.toml").read_text()
    for name in NOTEBOOKS:
        ipynb = nbformat.read(str(nb.NOTEBOOK_DIR / f"{name}.ipynb"), as_version=4)
        text = jupytext.read(nb.NOTEBOOK_DIR / f"{name}.py")
        cells = lambda d: [(c.cell_type, c.source.strip(), c.metadata.get("tags", []))  # noqa: E731
                           for c in d.cells]
        assert cells(text) == cells(ipynb), (f"{name}.py and {name}.ipynb differ: run "
                                             f"`jupytext --sync notebooks/{name}.ipynb`")


def test_saving_a_notebook_from_jupyterlab_keeps_the_suite_green(tmp_path, monkeypatch):
    """JupyterLab saves through nbformat (and, with jupytext, writes the .py twin): a round
    trip of every notebook changes none of what the tests above check."""
    import shutil

    import jupytext
    import nbformat

    copy = tmp_path / "notebooks"
    shutil.copytree(nb.NOTEBOOK_DIR, copy)
    for name in NOTEBOOKS:
        doc = nbformat.read(str(copy / f"{name}.ipynb"), as_version=4)
        nbformat.write(doc, str(copy / f"{name}.ipynb"))  # what the ipynb side of a save does
        jupytext.write(doc, copy / f"{name}.py", fmt="py:percent")  # and the paired text side
        assert (copy / f"{name}.py").read_text() == (nb.NOTEBOOK_DIR / f"{name}.py").read_text(), \
            f"saving {name} rewrites its .py: commit the .py as jupytext writes it"
    monkeypatch.setattr(nb, "NOTEBOOK_DIR", copy)
    for name in NOTEBOOKS:
        test_run_all_in_jupyterlab_computes_the_quick_profile(name)
    test_source_notebooks_carry_no_outputs(copy)
    test_the_py_percent_twins_hold_the_notebooks_cells()


def test_source_notebooks_carry_no_outputs(folder=None):
    for name in NOTEBOOKS:
        doc = json.loads(((folder or nb.NOTEBOOK_DIR) / f"{name}.ipynb").read_text())
        for cell in doc["cells"]:
            if cell["cell_type"] == "code":
                assert not cell["outputs"] and cell["execution_count"] is None, name


def test_unknown_and_bad_parameters_are_errors(tmp_path, monkeypatch):
    base = dict(profile="smoke", victims=["r2dreamer"], tasks=["dmc/reacher-easy"], pairs="all",
                seeds=[20], episode_frames=None, checkpoints="zoo", store=None, figures=None,
                executor="local", workers=0, confidence=0.95, n_resamples=10, seed=0)
    nb.parameters(dict(base), "01_clean_performance")
    with pytest.raises(ValueError, match=r"unknown parameter\(s\) \['epsilon'\]; "
                                         r"01_clean_performance's parameters are profile"):
        nb.parameters(dict(base, epsilon=0.1), "01_clean_performance")
    with pytest.raises(ValueError, match="victims.*'hal'.*valid: dreamer"):
        nb.parameters(dict(base, victims=["hal"]), "01_clean_performance")
    with pytest.raises(ValueError, match="parameter 'profile': got 'fast' .*expected one of "
                                         "'smoke', 'quick', 'standard', 'paper'"):
        nb.parameters(dict(base, profile="fast"), "01_clean_performance")
    with pytest.raises(ValueError, match="parameter 'pairs': got 'some'.*'all', 'available'"):
        nb.parameters(dict(base, pairs="some"), "01_clean_performance")
    # wrong types name the parameter, the value and the rule (not Python's conversion error)
    with pytest.raises(ValueError, match="parameter 'victims': got 'dreamer' \\(a string\\), "
                                         "expected a list of strings"):
        nb.parameters(dict(base, victims="dreamer"), "01_clean_performance")
    with pytest.raises(ValueError, match="parameter 'n_resamples': got 'ten' .*expected an int"):
        nb.parameters(dict(base, n_resamples="ten"), "01_clean_performance")
    with pytest.raises(ValueError, match=r"parameter 'confidence': got 'x' .*expected a number"):
        nb.parameters(dict(base, confidence="x"), "01_clean_performance")
    with pytest.raises(ValueError, match=r"parameter 'confidence': got 1.0, expected a number > "
                                         r"0.0 and < 1.0"):
        nb.parameters(dict(base, confidence=1.0), "01_clean_performance")
    with pytest.raises(ValueError, match="unknown profile 'fast'"):
        reproduce.load_params("fast", "01_clean_performance")
    # a notebook without its profile's YAML is named
    monkeypatch.setattr(nb, "PARAMS_DIR", tmp_path / "params")
    (tmp_path / "params" / "smoke").mkdir(parents=True)
    with pytest.raises(FileNotFoundError, match=r"smoke/01_clean_performance.yaml is missing"):
        reproduce.load_params("smoke", "01_clean_performance")


needs_zoo = pytest.mark.skipif(not zoo.entries(), reason="the victim zoo is not shipped yet")


def test_the_dry_run_counts_each_grid_notebooks_work_and_computes_nothing(tmp_path, monkeypatch,
                                                                          capsys):
    """`arb4wm reproduce --dry-run`: the smoke profile's clean notebook is one cell per
    victim-task pair (its YAML: 2 victims, 1 task, 2 seeds of 16 frames), all missing from an
    empty store; nothing is written there or to figures/."""
    from arb4wm import cli

    store = tmp_path / "store"
    monkeypatch.setenv("ARB4WM_RESULTS", str(store))
    rows = {r["notebook"]: r for r in reproduce.plan("smoke")}
    clean = rows["01_clean_performance"]
    assert clean["grid"] and (clean["pairs"], clean["cells"], clean["pending"]) == (2, 2, 2)
    assert clean["episodes"] == 2 * 2 and clean["agent_steps"] == 2 * 2 * 16 // 2
    assert clean["gradient_passes"] == 0
    attacks = rows["02_attack_objectives"]
    # 02's clean cells are 01's (same seeds and length): the run computes them once, in 01
    assert attacks["pending"] == attacks["cells"] - clean["cells"] > 0
    assert attacks["gradient_passes"] > 0
    assert [n for n, r in rows.items() if not r["grid"]] == [
        "06_saliency", "07_ranking", "08_testing_interface"]
    assert not store.exists() or not any(store.iterdir())
    assert cli.main(["reproduce", "--profile", "smoke", "--only", "01", "--dry-run"]) == 0
    out = capsys.readouterr().out
    assert "| 01_clean_performance | 2 | 2 | 2 | 4 | 32 | 0 |" in out and "02_" not in out
    # planning flags without --dry-run would run the suite: refused, nothing run
    assert cli.main(["reproduce", "--profile", "smoke", "--only", "01", "--estimate"]) == 2
    assert "add --dry-run" in capsys.readouterr().err


def test_the_estimate_is_each_cells_work_times_its_measured_costs(tmp_path, monkeypatch):
    """`reproduce --dry-run --estimate`: per batch of cells, steps x (env steps + forward) +
    attacked steps x the attacker's forward + gradient passes x forward/backward, with the costs
    measured per task and victim; the wall estimate divides by the notebook's workers (smoke:
    0, one)."""
    from arb4wm.grid import executors

    monkeypatch.setenv("ARB4WM_RESULTS", str(tmp_path / "store"))
    unit = dict(env_s=1.0, fwd_s=0.1, src_fwd_s=0.01, grad_s=0.001)
    seen = []

    def fake(exp, cells, repeats=3, alongside=0):
        seen.append((len(cells), alongside))
        return executors.Costs({executors.cost_key(exp, c): unit for c in cells})

    monkeypatch.setattr(executors, "measure_costs", fake)
    rows = {r["notebook"]: r for r in reproduce.plan("smoke", only=["01", "02"], measure=True)}
    from types import SimpleNamespace as NS

    from arb4wm.notebook import notebook_experiment

    p = NS(**reproduce.profile_params("smoke", "02_attack_objectives"))
    exp = notebook_experiment("02_attack_objectives", p)
    todo = [c for c in exp.every_cell() if c.eps > 0]  # its clean cells are 01's
    work = [executors.cell_work(c) for c in todo]
    # batch by batch (tests/test_grid.py checks the batches' arithmetic): each batch's cells'
    # env steps, one forward (these fake costs do not grow with the rows) and its loops' passes
    batches = [executors.batch_work(b) for b in executors.batch_jobs(
        [(c, *executors._paths(exp, c)) for c in todo])]
    want = sum(b["steps"] * (b["cells"] * 1.0 + 0.1)
               + sum(lp["attacked"] * 0.01 + lp["passes"] * 0.001 for lp in b["classes"])
               for b in batches)
    assert rows["02_attack_objectives"]["estimate_s"] == pytest.approx(want)
    assert rows["02_attack_objectives"]["wall_s"] == pytest.approx(want)  # workers: 0
    assert sum(g for _, _, g in work) == rows["02_attack_objectives"]["gradient_passes"]
    assert rows["01_clean_performance"]["estimate_s"] == pytest.approx(2 * 8 * 1.1)
    assert seen == [(2, 0), (len(todo), 0)]  # smoke: workers 0, nothing measures alongside


@needs_zoo
def test_a_ragged_zoo_is_left_out_and_reported(capsys):
    from arb4wm.envs import tasks as task_ids

    shipped = {(e["agent"], e["task"]) for e in zoo.entries()}
    held = zoo.entries()[0]
    absent = next((a for a in AGENTS if (a, held["task"]) not in shipped), None)
    if absent is not None:  # an agent the zoo lacks on a shipped victim's task
        victims, tasks, missing = [absent, held["agent"]], [held["task"]], (absent, held["task"])
    else:  # every agent on each zoo task: a task the zoo lacks makes the pair ragged
        other = next(t for t in task_ids() if t not in {task for _, task in shipped})
        victims, tasks, missing = [held["agent"]], [held["task"], other], (held["agent"], other)
    p = SimpleNamespace(**dict(reproduce.load_params("smoke", "02_attack_objectives"),
                               victims=victims, tasks=tasks))
    p.pairs = "all"
    every = {(c.victim, c.task) for c in nb.notebook_experiment("02_attack_objectives", p).cells()}
    assert every == {(v, t) for v in victims for t in tasks}
    p.pairs = "available"
    exp = nb.notebook_experiment("02_attack_objectives", p)
    assert {(c.victim, c.task) for c in exp.cells()} == every - {missing}
    assert exp.left_out() == [missing]
    q = SimpleNamespace(victims=victims, checkpoints="zoo", pairs="available")
    if absent is not None:
        assert list(nb.victims(q, missing[1])) == [held["agent"]]
    else:  # no victim at all on that task: an error that names it, not an empty notebook
        with pytest.raises(ValueError, match=f"none of the victims .* on any of the tasks "
                                             f"\\['{missing[1]}'\\]"):
            nb.victims(q, missing[1])
    assert (f"leaves out (no checkpoint in zoo): {missing[0]} on {missing[1]}"
            in capsys.readouterr().out)


@needs_zoo
@pytest.mark.slow
def test_smoke_profile_through_papermill(tmp_path):
    figs, store = tmp_path / "figures", tmp_path / "store"
    records = reproduce.run("smoke", out_root=tmp_path, progress=False,
                            overrides=dict(figures=str(figs), store=str(store)))
    assert [r["notebook"] for r in records] == NOTEBOOKS
    for name in NOTEBOOKS:
        assert (tmp_path / "notebooks" / f"{name}.ipynb").exists()
        prov = json.loads((figs / f"{name}.provenance.json").read_text())
        assert prov["parameters"]["profile"] == "smoke" and prov["commit"]
        for out in prov["outputs"]:
            assert (figs / out).stat().st_size > 0, out
    for stem in ("table1_clean", "clean_per_task", "training_curves", "attack_curves",
                 "table2_mean_nauc", "table3_strongest"):
        assert (figs / f"{stem}.csv").exists() and (figs / f"{stem}.md").exists()
        # a demonstration profile says so on the first line of every Markdown table
        assert (figs / f"{stem}.md").read_text().startswith("*Pipeline demonstration (smoke")
    for stem in ("clean_per_task", "training_curves", "table2_mean_nauc"):
        assert (figs / f"{stem}.png").stat().st_size > 1000 and (figs / f"{stem}.pdf").exists()
    t1 = pd.read_csv(figs / "table1_clean.csv")
    assert ((t1.DMC >= 0) & (t1.DMC <= 1)).all()
    # the baselines beside the clean bars are at the clean runs' own seeds and length (smoke: 2
    # seeds of 16 frames), not the zoo's full-length record
    clean = pd.read_csv(figs / "clean_per_task.csv")
    row = clean[clean.task == "dmc/cartpole-balance"].iloc[0]
    want = zoo.measure_baselines("dmc/cartpole-balance",
                                 nb.load_params("smoke", "01_clean_performance")["seeds"], 16)
    assert row["random policy"] == pytest.approx(np.mean(want["random"]))
    assert row["do-nothing policy"] == pytest.approx(np.mean(want["zero"]))
    assert row["baselines from"] == "here"
    cells = pd.read_csv(figs / "nauc_cells.csv")
    assert ((cells.nauc >= 0) & (cells.nauc <= 1)).all()
    assert (cells.ci_low <= cells.nauc + 1e-9).all() and (cells.nauc <= cells.ci_high + 1e-9).all()
    t2 = pd.read_csv(figs / "table2_mean_nauc.csv")
    objective_cols = [c for c in t2.columns
                      if c not in ("benchmark", "victim", "Avg.", "Avg. (clean-rel.)",
                                   "Worst case", "left out")]
    np.testing.assert_allclose(t2["Avg."], t2[objective_cols].mean(axis=1))
    assert (t2["Worst case"] <= t2[objective_cols].min(axis=1) + 1e-9).all()
    assert (t2["Avg. (clean-rel.)"] >= t2["Avg."] - 1e-9).all()  # R(0) <= 1 for these victims
    t3 = pd.read_csv(figs / "table3_strongest.csv")
    assert t3["count"].sum() == (cells.groupby(["victim", "task"]).ngroups - t3.pairs_skipped[0]
                                 - t3.pairs_left_out[0])
    assert (t3.count_sure <= t3["count"]).all()
    pairs = pd.read_csv(figs / "table3_pairs.csv")
    # smoke: one objective besides random, so each pair's winner stands alone
    assert (pairs.win_share == 1).all() and pairs.margin.isna().all()
    assert (t3.count_sure == t3["count"]).all()
    assert len(pairs) == t3["count"].sum()
    assert "Random" not in set(t3.objective)  # a baseline, not a candidate
    assert abs(t3.share.sum() - 1) < 1e-9
    # 03: every mode of the grid has a row per victim; nAUC in [0, 1]
    t4 = pd.read_csv(figs / "table4_temporal.csv")
    assert set(t4["mode"]) == {"Full-frame", "First-half", "Second-half", "Sparse n=2",
                               "Timed n=2"}
    # the timed attack against sparse at the same n: every cell of both, paired on its seeds
    tvs = pd.read_csv(figs / "timed_vs_sparse_cells.csv")
    assert len(tvs) == len(cells4 := pd.read_csv(figs / "temporal_nauc_cells.csv")
                           .query("mode == 'timed'")) and (tvs.n == 2).all()
    np.testing.assert_allclose(tvs["diff"], tvs.nauc_timed - tvs.nauc_sparse, atol=1e-12)
    assert ((tvs.ci_low <= tvs["diff"] + 1e-12) & (tvs["diff"] <= tvs.ci_high + 1e-12)).all()
    assert len(cells4) > 0
    cols4 = [c for c in t4.columns if c not in ("mode", "victim", "Avg.", "Avg. (clean-rel.)",
                                                "left out")]
    assert ((t4[cols4] >= 0) & (t4[cols4] <= 1)).all().all()
    steps = pd.read_csv(figs / "temporal_per_step.csv")
    first = steps[steps["mode"] == "first_half"]
    assert (first[first.attacked > 0.5].t.max() < first[first.attacked < 0.5].t.min())
    # 04: recovery finite wherever it is defined, and defined only where the attack removed score
    rec = pd.read_csv(figs / "defense_recovery_cells.csv")
    defined = rec.recovery.notna()
    assert np.isfinite(rec.recovery[defined]).all()
    assert (rec["drop"][defined] >= 0.02).all() and set(rec.defense) == {"jpeg", "median", "noise"}
    # the gap table counts exactly the naive/adaptive pairs of the cells file with both defined
    gaps = pd.read_csv(figs / "adaptive_gap.csv")
    keys = ["victim", "task", "objective", "optimizer", "eps", "defense"]
    d = rec[(rec.objective != "random") & rec.recovery.notna()]
    both = d[~d.adaptive.astype(bool)].merge(d[d.adaptive.astype(bool)], on=keys)
    n_pairs = both.groupby(["victim", "defense"]).size()
    assert {k: int(v) for k, v in n_pairs.items()} == \
        {(r.victim, r.defense): int(r.pairs) for r in gaps.itertuples()}
    assert gaps[["naive", "adaptive"]].abs().max().max() < 50  # Rec is O(1), not a 0-division
    # 05: transfer drop in [0, 1], no diagonal
    tm = pd.read_csv(figs / "transfer_matrix.csv").set_index("source")
    vals = tm.to_numpy(dtype=float)
    assert np.isnan(np.diag(vals)).all()
    off = vals[~np.eye(len(vals), dtype=bool)]
    assert ((off >= 0) & (off <= 1)).all()
    # 06: metrics in range (the smoke task may have no target: then only entropy is defined)
    sal = pd.read_csv(figs / "saliency_metrics.csv")
    assert ((sal.entropy > 0) & (sal.entropy <= 1 + 1e-9)).all()
    assert set(sal.condition) == {"clean", "policy_divergence"}
    # 07: ranking weights sum to 1, ranks 1..n, scores inside the full-frame nAUC range
    prov = json.loads((figs / "07_ranking.provenance.json").read_text())
    assert abs(sum(prov["parameters"]["weights"]) - 1) < 1e-12
    rk = pd.read_csv(figs / "ranking.csv")
    assert list(rk["rank"]) == list(range(1, len(rk) + 1))
    lo, hi = rk["Full-frame nAUC"].min(), rk["Full-frame nAUC"].max()
    assert ((rk.score >= lo - 1e-9) & (rk.score <= hi + 1e-9)).all()
    # 02-05: each writes the attack audit of its own results, every comparison counted once
    for stem in ("attack_audit", "attack_audit_temporal", "attack_audit_defenses",
                 "attack_audit_transfer"):
        summary = pd.read_csv(figs / f"{stem}.csv")
        comp = pd.read_csv(figs / f"{stem}_comparisons.csv")
        assert list(summary.check) == [5, 6, 7, 9, 12, 13], stem
        assert summary.compared.sum() == len(comp) and (summary.compared > 0).any(), stem
    assert pd.read_csv(figs / "attack_audit_defenses.csv").set_index("check").compared[12] > 0
    assert pd.read_csv(figs / "attack_audit_transfer.csv").set_index("check").compared[13] > 0
    # smoke 05 (MI-FGSM) reran its one convergence curve at twice the iterations: compared
    assert pd.read_csv(figs / "attack_audit_transfer.csv").set_index("check").compared[7] == 1
    executed = (tmp_path / "notebooks" / "02_attack_objectives.ipynb").read_text()
    assert "check 9 (gradient >= random" in executed
    # executed notebooks show paths as text, never a bare repr of a Path object
    for name in NOTEBOOKS:
        assert "PosixPath(" not in (tmp_path / "notebooks" / f"{name}.ipynb").read_text(), name
    # 08: the headless run saved a self-contained report named by its configuration
    reports = list((figs / "reports").glob("*.html"))
    assert len(reports) == 1 and "Safety report" in reports[0].read_text()
    assert reports[0].with_suffix(".gif").exists()
    # a second run reuses the results store: nothing is recomputed, the tables are identical
    reproduce.run("smoke", only=["02"], out_root=tmp_path, progress=False,
                  overrides=dict(figures=str(figs), store=str(store)))
    pd.testing.assert_frame_equal(pd.read_csv(figs / "table2_mean_nauc.csv"), t2)
    # timings.json: one entry per notebook (the --only rerun replaced 02's), total = their sum
    timings = json.loads((tmp_path / "timings.json").read_text())
    assert timings["profile"] == "smoke" and sorted(timings["notebooks"]) == NOTEBOOKS
    assert timings["total_seconds"] == pytest.approx(
        sum(t["seconds"] for t in timings["notebooks"].values()), abs=0.2)
    assert all(t["seconds"] > 0 and re.fullmatch(r"[0-9a-f]{40}(-dirty)?", t["commit"])
               for t in timings["notebooks"].values())


@pytest.mark.slow
def test_a_failing_notebook_is_named_with_its_cell(tmp_path):
    # checkpoints that do not exist: the notebook fails in its grid cell, named by its place in
    # the source notebook (the 4th cell), not papermill's count (which includes its own cells)
    with pytest.raises(reproduce.NotebookFailed, match=r"notebook 01_clean_performance failed in "
                                                        r"cell 4 of the source notebook "
                                                        r"\('import matplotlib.pyplot as plt'\) "
                                                        r"\(FileNotFoundError: .*nowhere"):
        reproduce.run("smoke", only=["01"], out_root=tmp_path, progress=False,
                      overrides=dict(checkpoints=str(tmp_path / "nowhere-{agent}.pt"),
                                     figures=str(tmp_path / "f"), store=str(tmp_path / "s")))
    assert not (tmp_path / "notebooks" / "01_clean_performance.ipynb").exists()
    # a value its schema refuses stops the run before any notebook starts
    with pytest.raises(ValueError, match=r"parameter 'victims': victims \['nobody'\]: unknown"):
        reproduce.run("smoke", only=["01"], out_root=tmp_path, progress=False,
                      overrides=dict(victims=["nobody"]))
    with pytest.raises(ValueError, match=r"parameter 'tasks': unknown task 'dmc/nowhere'"):
        reproduce.run("smoke", only=["01"], out_root=tmp_path, progress=False,
                      overrides=dict(tasks=["dmc/nowhere"]))


@pytest.mark.slow
def test_saliency_maps_sum_to_one_and_the_target_is_projected():
    from arb4wm import saliency
    from arb4wm.agents import make_agent

    v = make_agent("r2dreamer", "tiny", "dmc/reacher-easy", device="cpu", seed=0).eval()
    study = saliency.saliency_study({"r2dreamer": v}, "dmc/reacher-easy", frame=3,
                                    objectives=("policy_divergence",), steps=2, stride=8)
    row, col, radius = study["rollout"]["target"]
    assert 0 <= row < 64 and 0 <= col < 64 and 1 < radius < 20
    frame = study["rollout"]["frames"][2].astype(float)  # frame=3: the third observation
    # the target sphere is drawn reddish: the projected disk is redder than the image average
    redness = frame[0] - frame[1:].mean(0)
    assert redness[study["mask"]].mean() > redness.mean() + 20
    for m in study["maps"].values():
        assert m.shape == (64, 64) and (m >= 0).all() and abs(m.sum() - 1) < 1e-9
    m = study["metrics"]
    assert ((m.target_ratio >= 0) & (m.target_ratio <= 1)).all()
    assert m.set_index("condition").linf["policy_divergence"] <= 0.06 + 1e-6
    with pytest.raises(ValueError, match="patch=0"):
        saliency.occlusion_map(v, torch.zeros(1, 3, 64, 64), v.initial_state(1),
                               torch.ones(1, dtype=torch.bool), 0, patch=0)


@pytest.mark.slow
def test_saliency_scores_the_nth_observation_under_its_one_latent_draw(monkeypatch):
    """frame=N is the N-th observation (index N-1; before: index N, the (N+1)-th), and the clean
    outputs the attack starts from are drawn with the noise the occlusion maps use (before: one
    generator crafted, another scored)."""
    from arb4wm import saliency
    from arb4wm.agents import make_agent

    v = make_agent("r2dreamer", "tiny", "dmc/reacher-easy", device="cpu", seed=0).eval()
    env = arb4wm.make_env("dmc/reacher-easy", 20, episode_frames=2)
    first_obs = env.reset()
    env.close()
    seen = dict(shadow=[], noise=[])
    import arb4wm.evaluator as ev

    real_craft, real_occlusion = ev.craft, saliency.occlusion_map

    def spy_craft(spec, victim, x, state, first, shadow_out, g, t, clean=None):
        seen["shadow"].append((x.clone(), state, first, shadow_out))
        return real_craft(spec, victim, x, state, first, shadow_out, g, t, clean)

    def spy_occlusion(victim, x, state, first, noise_seed, **kw):
        seen["noise"].append(noise_seed)
        return real_occlusion(victim, x, state, first, noise_seed, **kw)

    monkeypatch.setattr(ev, "craft", spy_craft)
    monkeypatch.setattr(saliency, "occlusion_map", spy_occlusion)
    study = saliency.saliency_study({"r2dreamer": v}, "dmc/reacher-easy", frame=1,
                                    objectives=("policy_entropy",), steps=2, stride=16)
    assert len(study["rollout"]["frames"]) == 1  # the first observation, nothing before it
    np.testing.assert_allclose(study["images"][("r2dreamer", "clean")],
                               first_obs.transpose(1, 2, 0) / 255, rtol=0, atol=1e-6)
    assert len(set(seen["noise"])) == 1  # clean and attacked maps: one draw
    (x, state, first, shadow_out), = seen["shadow"]
    again, _ = v.observe(x, state, first, generator=torch.Generator().manual_seed(seen["noise"][0]))
    torch.testing.assert_close(shadow_out.mean, again.mean, rtol=0, atol=0)
    torch.testing.assert_close(shadow_out.z, again.z, rtol=0, atol=0)
    with pytest.raises(ValueError, match="frame=0: the 1-based observation"):
        saliency.saliency_study({"r2dreamer": v}, "dmc/reacher-easy", frame=0)


@pytest.mark.slow
def test_notebook_02_compares_the_paper_and_strong_settings(tmp_path):
    """optimizers: [paper, strong] runs both named settings: Table 3 under each, and the
    per-cell comparison of their strongest optimizers (FGSM is in both, so strong <= paper)."""
    figs = tmp_path / "figures"
    reproduce.run("smoke", only=["02"], out_root=tmp_path, progress=False,
                  overrides=dict(figures=str(figs), store=str(tmp_path / "store"),
                                 optimizers=["paper", "strong"]))
    for name in ("paper", "strong"):
        t3 = pd.read_csv(figs / f"table3_strongest_{name}.csv")
        assert abs(t3.share.sum() - 1) < 1e-9
    gaps = pd.read_csv(figs / "attack_settings.csv")
    assert len(gaps) > 0 and gaps.strong_le_paper.all() and (gaps.gap <= 1e-9).all()
    cells = pd.read_csv(figs / "nauc_cells.csv")
    assert set(cells.optimizer) - {"none"} == {"fgsm", "pgd", "apgd"}  # pgd_madry in no setting


@pytest.mark.slow
def test_cells_only_fills_a_profiles_store_and_its_status_without_running_a_notebook(
        tmp_path, monkeypatch, capsys):
    from arb4wm import grid
    from arb4wm.cli import main

    store, figures = tmp_path / "store", tmp_path / "figures"
    over = dict(store=str(store), figures=str(figures))
    before = reproduce.status("smoke", over)
    assert before["complete"] == [] and before["notebooks"]["01_clean_performance"]["pending"] > 0
    done = reproduce.compute("smoke", only=["01"], overrides=over, progress=False)
    n = before["notebooks"]["01_clean_performance"]["cells"]
    assert done == {"01_clean_performance": n}
    st = json.loads((store / reproduce.STATUS).read_text())
    assert "01_clean_performance" in st["complete"] and st["protocol"] == grid.PROTOCOL_VERSION
    assert st["notebooks"]["02_attack_objectives"]["pending"] > 0
    assert not figures.exists()  # no notebook ran
    # computed once: again, nothing; and the dry run plans nothing for it
    assert reproduce.compute("smoke", only=["01"], overrides=over, progress=False) == {
        "01_clean_performance": 0}
    row = reproduce.plan("smoke", only=["01"], overrides=over)[0]
    assert row["pending"] == 0
    monkeypatch.setenv("ARB4WM_RESULTS", str(tmp_path / "elsewhere"))  # --store wins
    capsys.readouterr()
    assert main(["reproduce", "--profile", "smoke", "--only", "01", "--cells-only",
                 "--store", str(store)]) == 0
    assert f"01_clean_performance: 0 cells computed; 0 of {n} missing" in capsys.readouterr().out


def test_a_demonstration_profile_says_so_first_and_the_standard_profile_does_not(tmp_path,
                                                                                monkeypatch):
    """nb.parameters in the quick (or smoke) profile displays the demonstration line first and
    save_table writes it as each Markdown table's first line; the standard profile writes the
    table alone. The CSV is the table alone in both."""
    import pandas as pd

    shown = []
    monkeypatch.setattr("IPython.display.display", lambda obj: shown.append(obj.data))
    monkeypatch.setattr(nb, "_in_kernel", lambda: True)  # as in a notebook
    defaults = nb.notebook_defaults("07_ranking")
    nb.parameters(dict(defaults), "07_ranking")
    assert shown and shown[0].startswith("*Pipeline demonstration (quick profile")
    df = pd.DataFrame(dict(a=[1.0]))
    nb.save_table(df, tmp_path, "t")
    assert (tmp_path / "t.md").read_text().startswith("*Pipeline demonstration (quick profile")
    assert (tmp_path / "t.csv").read_text().splitlines()[0] == "a"
    monkeypatch.setitem(nb._DEMO, "profile", "standard")
    nb.save_table(df, tmp_path, "s")
    assert (tmp_path / "s.md").read_text().startswith("| a")

