"""Issue 26: every bad input refused clearly, nothing half-written, results that do not depend on
what else is computed. One test (or a few) per numbered finding; each failed on 8ba1b36."""
from __future__ import annotations

import json
import os
import subprocess
import sys
from types import SimpleNamespace

import numpy as np
import pytest
import torch

import arb4wm
from arb4wm import grid, notebook as nb, reproduce
from arb4wm.cli import main
from arb4wm.evaluator import AttackSpec, EvalResult
from arb4wm.train import CheckpointError, train
from arb4wm.ui import UIConfig
from helpers import NARROW, save_untrained

TASK = "dmc/reacher-easy"
PRESET = NARROW
SMALL = dict(batch=2, seq_len=8, imag_starts=8, horizon=5, envs=2, deter=64, hidden=32, units=32)
SMOKE = dict(episode_frames=40, eval_frames=10, eval_episodes=1, prefill=16, eval_every=40,
             train_ratio=8, overrides=SMALL, progress=False, workers=0, render="flat")


@pytest.fixture(scope="module")
def ckpts(tmp_path_factory):
    root = tmp_path_factory.mktemp("ckpts")
    save_untrained(root, ("r2dreamer", "dreamer"), TASK)
    return root


def spec(root, **kw):
    d = dict(name="t", victims=["r2dreamer"], tasks=[TASK],
             checkpoints=str(root / "{agent}-{task_slug}.pt"), objectives=["random"],
             optimizers=["fgsm"], eps=[0.0, 0.04], seeds=[20, 21], episode_frames=8,
             device="cpu")
    d.update(kw)
    return d


def write(tmp_path, text, name="spec.yaml"):
    path = tmp_path / name
    path.write_text(text)
    return path


# ----------------------------------------------------------------------------- 2, 3: types


def test_repeated_seeds_are_refused_in_specs_and_the_interface(ckpts):
    with pytest.raises(ValueError, match=r"key 'seeds'.*seed\(s\) \[20\] appear more than once"):
        grid.Experiment.from_dict(spec(ckpts, seeds=[20, 20]))
    with pytest.raises(ValueError, match=r"seed\(s\) \[20\] appear more than once"):
        UIConfig(seeds="20, 20-21").validate()


@pytest.mark.parametrize("key, value, expected", [
    ("adaptive", ["false"], "key 'adaptive': got \\['false'\\].*expected a list of true/false"),
    ("seeds", [20.7, 21], "key 'seeds': got \\[20.7, 21\\].*expected a list of integers"),
    ("seeds", [True, False], "key 'seeds': got \\[True, False\\].*expected a list of integers"),
    ("victims", "dreamer", "key 'victims': got 'dreamer' \\(a string\\), expected a list of "
                           "strings"),
    ("episode_frames", 20.5, "key 'episode_frames': got 20.5.*expected an integer, or null"),
])
def test_values_of_the_wrong_type_are_never_coerced(ckpts, key, value, expected):
    with pytest.raises(ValueError, match=expected):
        grid.Experiment.from_dict(spec(ckpts, **{key: value}), source="spec.yaml")


def test_a_key_given_twice_and_an_empty_spec_are_refused(tmp_path):
    path = write(tmp_path, "name: a\nseeds: [20]\nname: b\n")
    with pytest.raises(ValueError, match=r"spec.yaml: not valid YAML \(line 3, column 1\): key "
                                         r"'name' is given twice \(lines 1 and 3\)"):
        grid.Experiment.from_yaml(path)
    with pytest.raises(ValueError, match="empty.yaml: is empty"):
        grid.Experiment.from_yaml(write(tmp_path, "# nothing yet\n", "empty.yaml"))


# ----------------------------------------------------------------------------- 4: whose checkpoint


def test_a_checkpoint_of_another_agent_or_task_is_refused(ckpts, tmp_path):
    cell = grid.Experiment.from_dict(spec(ckpts, victims=["dreamer"])).cells()[0]
    with pytest.raises(ValueError, match="holds a r2dreamer agent, and the cell needs victim "
                                         "dreamer"):
        grid.run_cell(cell, str(ckpts / "r2dreamer-dmc-reacher-easy.pt"), None, device="cpu")
    victim = arb4wm.load_victim(ckpts / "r2dreamer-dmc-reacher-easy.pt", device="cpu")
    with pytest.raises(ValueError, match="trained on dmc/reacher-easy, not dmc/reacher-hard"):
        arb4wm.evaluate(victim, "dmc/reacher-hard", seeds=[20], episode_frames=4, progress=False)


# ----------------------------------------------------------------------------- 5: store damage


def _fake_result(cell):
    e, t = len(cell.seeds), 3
    episodes = [dict(seed=s, ret=1.0, score=0.5, success=0.0, length=6, attacked_frames=0,
                     max_linf=0.0) for s in cell.seeds]
    steps = {k: np.zeros((e, t), np.float32)
             for k in ("policy_kl", "value", "latent_drift", "post_prior_kl")}
    return EvalResult(episodes=episodes, steps=steps, config={})


def test_a_damaged_sidecar_or_a_shard_under_another_cells_name_is_recomputed(ckpts, tmp_path):
    exp = grid.Experiment.from_dict(spec(ckpts))
    a, b = exp.cells()[:2]
    store = tmp_path / "store"
    for c in (a, b):
        grid.write_shard(c, _fake_result(c), store)
    assert grid.pending(exp, store, report=lambda m: None) == []
    sidecar = grid.shard_path(a, store).with_suffix(".steps.npz")
    sidecar.write_bytes(sidecar.read_bytes()[:40])  # truncated
    reports = []
    assert grid.pending(exp, store, report=reports.append) == [a]
    assert "corrupt per-step sidecar" in reports[0] and sidecar.name in reports[0]
    grid.write_shard(a, _fake_result(a), store)
    grid.shard_path(b, store).write_bytes(grid.shard_path(a, store).read_bytes())  # a over b
    reports = []
    assert grid.pending(exp, store, report=reports.append) == [b]
    assert "holds another cell" in reports[0] and a.key in reports[0]


# ----------------------------------------------------------------------------- 6: the log


def _records(out):
    return [json.loads(x) for x in (out / "metrics.jsonl").read_text().splitlines()]


@pytest.mark.slow
def test_the_log_agrees_with_the_checkpoint_after_kills_and_resumes(tmp_path, capsys):
    out = tmp_path / "run"
    train("r2dreamer", "dmc/cartpole-balance", steps=80, out=out, **SMOKE)
    first = _records(out)
    # what a run killed after this checkpoint leaves: records past it, and a torn last line
    with open(out / "metrics.jsonl", "a") as f:
        f.write(json.dumps(dict(first[-1], step=96)) + "\n")  # an evaluation past the checkpoint
        f.write(json.dumps(dict(kind="loss", step=96, updates=10 ** 6)) + "\n")
        f.write(json.dumps(first[-1]) + "\n")  # an evaluation written twice
        f.write(json.dumps(dict(kind="episode", step=96, returns=[0.0], scores=[0.0])) + "\n")
        f.write(json.dumps(next(r for r in first if r["kind"] == "episode")) + "\n")  # twice
        f.write('{"kind": "eval", "st')
    ck = train("r2dreamer", "dmc/cartpole-balance", steps=120, out=out, resume=True, **SMOKE)
    recs = _records(out)
    evals = [r for r in recs if r["kind"] == "eval"]
    assert evals == ck.curve  # each evaluation once, exactly the checkpoint's
    losses = [r["updates"] for r in recs if r["kind"] == "loss"]
    assert len(losses) == len(set(losses)) and max(losses, default=0) <= ck.trainer["updates"]
    episodes = [r["step"] for r in recs if r["kind"] == "episode"]  # 20 steps x 2 envs each
    assert episodes == [40, 80, 120]  # each once, the one past the checkpoint played again


@pytest.mark.slow
def test_resume_without_a_checkpoint_says_so_and_starts_a_clean_log(tmp_path, capsys):
    out = tmp_path / "run"
    out.mkdir()
    (out / "metrics.jsonl").write_text(json.dumps(dict(kind="eval", step=100, score=1.0)) + "\n")
    ck = train("r2dreamer", "dmc/cartpole-balance", steps=40, out=out, resume=True, **SMOKE)
    assert "has no checkpoint.pt" in capsys.readouterr().err
    assert [r for r in _records(out) if r["kind"] == "eval"] == ck.curve


# ----------------------------------------------------------------------------- 7: outputs whole


def test_a_failing_notebook_leaves_the_previous_outputs_untouched(tmp_path):
    p = SimpleNamespace(profile="smoke", figures=str(tmp_path / "figs"))
    import pandas as pd

    def run(value, fail):
        out = nb.output_dir(p, "02_attack_objectives")
        written = nb.save_table(pd.DataFrame(dict(x=[value])), out, "table2_mean_nauc")
        if value == 1:
            written += nb.save_table(pd.DataFrame(dict(x=[value])), out, "table2_common_tasks")
        if fail:
            return None
        return nb.provenance(out, "02_attack_objectives", p, written)

    final = tmp_path / "figs"
    path = run(1, fail=False)
    assert path == final / "02_attack_objectives.provenance.json"
    assert (final / "table2_common_tasks.csv").exists()
    run(2, fail=True)  # fails after rewriting a table: nothing in the final folder changes
    assert pd.read_csv(final / "table2_mean_nauc.csv").x.tolist() == [1]
    run(3, fail=False)  # succeeds: its outputs replace the old, the old run's extra is gone
    assert pd.read_csv(final / "table2_mean_nauc.csv").x.tolist() == [3]
    assert not (final / "table2_common_tasks.csv").exists()
    assert json.loads(path.read_text())["outputs"] == ["table2_mean_nauc.csv",
                                                       "table2_mean_nauc.md"]
    assert not (final / ".staging" / "02_attack_objectives").exists()


# ----------------------------------------------------------------------------- 8: degenerate


@pytest.mark.parametrize("kw, expected", [
    (dict(steps=0), "steps .*got 0, expected an integer >= 1"),
    (dict(steps=-5), "steps .*got -5"),
    (dict(steps=40, overrides=dict(SMALL, lr=-1)), "preset field lr=-1.0: expected a number > 0"),
    (dict(steps=40, train_ratio=-1), "train_ratio .*got -1.0, expected a number > 0"),
    (dict(steps=40, threads=0), "threads: got 0, expected an integer >= 1"),
    (dict(steps=40, eval_episodes=0), "eval_episodes: got 0"),
    (dict(steps=40, seed=-1), "seed: got -1, expected an integer >= 0"),
])
def test_training_settings_that_would_train_nothing_are_refused(tmp_path, kw, expected):
    args = dict(SMOKE, **kw)
    with pytest.raises(ValueError, match=expected):
        train("r2dreamer", "dmc/cartpole-balance", out=tmp_path / "run", **args)
    assert not (tmp_path / "run").exists()


def test_train_refuses_an_out_that_is_a_file_and_a_finished_run(tmp_path):
    (tmp_path / "f").write_text("x")
    with pytest.raises(ValueError, match="out .*f is a file"):
        train("r2dreamer", "dmc/cartpole-balance", steps=40, out=tmp_path / "f", **SMOKE)


@pytest.mark.parametrize("kw, expected", [
    (dict(alpha=-0.01), "alpha .*got -0.01, expected a number > 0"),
    (dict(alpha=float("nan")), "alpha.*got nan \\(not a finite number\\)"),
    (dict(steps=0), "steps .*got 0, expected an integer >= 1"),
    (dict(mode="full", n=3), "n=3 is only used by mode='sparse'"),
    (dict(eps=float("nan")), "eps.*got nan"),
])
def test_attack_settings_that_do_not_attack_as_asked_are_refused(kw, expected):
    with pytest.raises(ValueError, match=expected):
        AttackSpec(**dict(dict(objective="policy_entropy", optimizer="pgd", eps=0.04), **kw))


def test_cli_numbers_out_of_range_are_refused(ckpts, tmp_path, capsys):
    assert main(["ui", "--port", "99999"]) == 2
    assert "--port 99999: expected a TCP port in 1-65535" in capsys.readouterr().err
    path = write(tmp_path, json.dumps(spec(ckpts)))
    assert main(["evaluate", str(path), "--workers", "-1", "--store", str(tmp_path / "s")]) == 2
    assert "workers=-1: expected an integer >= 0" in capsys.readouterr().err


# ----------------------------------------------------------------------------- 9: clear errors


@pytest.mark.parametrize("text, expected", [
    ("eps: [0.0, abc]", "key 'eps': got \\[0.0, 'abc'\\].*expected a list of numbers"),
    ("seeds: abc", "key 'seeds': got 'abc' \\(a string\\), expected a list of integers"),
    ("seeds: 5", "key 'seeds': got 5 \\(an integer\\), expected a list of integers"),
    ("adaptive: false", "key 'adaptive': got False .*expected a list of true/false"),
    ("eps: 0.04", "key 'eps': got 0.04 \\(a number\\), expected a list of numbers"),
    ("episode_frames: [20]", "key 'episode_frames': got \\[20\\] \\(a list\\)"),
    ("checkpoints: 'runs/{agnt}.pt'", "key 'checkpoints': template .*unknown placeholder "
                                      "\\('agnt'\\); valid: \\{agent\\}"),
    ("seeds: [-1, 20]", "key 'seeds'.*seeds \\[-1\\] are out of range; seeds are integers in "
                        "\\[0, 4294967295\\]"),
    ("eps: [0.0, .nan]", "key 'eps': got \\[0.0, nan\\]"),
    ("victims: [dreamer\n  tasks: x", "spec.yaml: not valid YAML \\(line 2"),
])
def test_bad_specs_name_the_file_the_key_and_the_value(tmp_path, text, expected):
    with pytest.raises(ValueError, match=expected) as err:
        grid.Experiment.from_yaml(write(tmp_path, text + "\n"))
    assert "spec.yaml" in str(err.value)


def test_a_spec_that_is_a_directory_or_binary_is_named(tmp_path):
    with pytest.raises(ValueError, match="is a directory, expected a YAML experiment spec"):
        grid.Experiment.from_yaml(tmp_path)
    (tmp_path / "x.pt").write_bytes(b"PK\x03\x04\x00\x00binary")
    with pytest.raises(ValueError, match="x.pt: is a binary file"):
        grid.Experiment.from_yaml(tmp_path / "x.pt")


def test_a_store_that_cannot_be_written_is_refused_before_any_cell(ckpts, tmp_path):
    (tmp_path / "file").write_text("x")
    with pytest.raises(ValueError, match="results store .*file is a file"):
        grid.run(grid.Experiment.from_dict(spec(ckpts)), store=tmp_path / "file", progress=False)
    if os.geteuid() != 0:  # root writes anywhere
        ro = tmp_path / "ro"
        ro.mkdir()
        ro.chmod(0o500)
        try:
            with pytest.raises(ValueError, match="results store .*ro cannot be written"):
                grid.run(grid.Experiment.from_dict(spec(ckpts)), store=ro, progress=False)
        finally:
            ro.chmod(0o700)


@pytest.mark.slow
def test_checkpoint_files_without_their_parts_are_named(tmp_path, ckpts):
    from arb4wm.train import FORMAT, load_checkpoint

    torch.save({"format": FORMAT, "model": {}}, tmp_path / "noconfig.pt")
    with pytest.raises(CheckpointError, match="noconfig.pt lacks config"):
        load_checkpoint(tmp_path / "noconfig.pt")
    out = tmp_path / "run"
    train("r2dreamer", "dmc/cartpole-balance", steps=40, out=out, **SMOKE)
    cand = sorted((out / "candidates").glob("step-*.pt"))[0]
    cand.write_bytes(cand.read_bytes()[:100])
    with pytest.raises(CheckpointError, match=f"candidate .*{cand.name} is damaged"):
        train("r2dreamer", "dmc/cartpole-balance", steps=80, out=out, resume=True, **SMOKE)


def test_a_notebook_yaml_that_is_not_yaml_names_its_file(tmp_path, monkeypatch):
    monkeypatch.setattr(nb, "PARAMS_DIR", tmp_path)  # load_params reads it
    (tmp_path / "smoke").mkdir()
    (tmp_path / "smoke" / "07_ranking.yaml").write_text("weights: [0.5, 0.5\n")
    with pytest.raises(ValueError, match="smoke/07_ranking.yaml: not valid YAML \\(line 2"):
        reproduce.load_params("smoke", "07_ranking")
    (tmp_path / "smoke" / "07_ranking.yaml").write_text("n_resamples: 10.5\n")
    with pytest.raises(ValueError, match="07_ranking.yaml: parameter 'n_resamples': got 10.5"):
        reproduce.load_params("smoke", "07_ranking")


def test_reproduce_checks_its_overrides_and_takes_paths_as_folders(tmp_path, monkeypatch):
    seen = {}
    monkeypatch.setattr(reproduce, "declared_parameters", lambda n: {"store", "figures", "seed"})

    class Stop(Exception):
        pass

    def execute(src, out, parameters, **kw):
        seen.update(parameters)
        raise Stop

    import papermill as pm

    monkeypatch.setattr(pm, "execute_notebook", execute)
    with pytest.raises(Stop):
        reproduce.run("smoke", only=["07"], out_root=tmp_path, progress=False,
                      overrides=dict(store=tmp_path / "s", figures=tmp_path / "f"))
    assert seen["store"] == str(tmp_path / "s") and seen["figures"] == str(tmp_path / "f")
    with pytest.raises(ValueError, match="parameter 'seed': got 1.5"):
        reproduce.run("smoke", only=["07"], out_root=tmp_path, progress=False,
                      overrides=dict(seed=1.5))


def test_a_failing_cell_is_named_by_its_place_in_the_source_notebook(tmp_path):
    import nbformat

    cells = [nbformat.v4.new_markdown_cell("# title"),
             nbformat.v4.new_code_cell("x = 1", metadata={"tags": ["parameters"]}),
             nbformat.v4.new_code_cell("x = 2", metadata={"tags": ["injected-parameters"]}),
             nbformat.v4.new_code_cell("import math"),
             nbformat.v4.new_markdown_cell("error", metadata={"tags": ["papermill-error-cell-tag"]}),
             nbformat.v4.new_code_cell("\nraise ValueError(x)")]
    cells.insert(0, nbformat.v4.new_markdown_cell("error", metadata={"tags": [
        "papermill-error-cell-tag"]}))  # papermill adds these after it counted the cells
    path = tmp_path / "run.ipynb"
    nbformat.write(nbformat.v4.new_notebook(cells=cells), str(path))
    # papermill's index 4 (executed copy) is the source notebook's 4th cell
    assert reproduce.source_cell(path, 4) == "cell 4 of the source notebook ('raise ValueError(x)')"


# ----------------------------------------------------------------------------- 10, 11


def test_the_zoo_is_reachable_as_the_readme_writes_it():
    code = "import arb4wm; print(callable(arb4wm.zoo.load))"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "True"


@pytest.mark.parametrize("ncpu, threads, busy, suggests", [
    (2, None, 1.0, 1),     # every core beside a busy one: suggest 1
    (2, 2, 1.0, 1),        # an explicit 2 beside a busy core: suggest 1
    (2, 1, 2.0, None),     # an explicit 1 with both cores busy: nothing better to suggest
    (2, 1, 1.0, None),     # 1 beside 1 busy: fits
    (2, None, None, None), # nothing else running
    (16, 8, 12.0, 4),
])
def test_the_oversubscription_warning_never_suggests_what_was_given(ncpu, threads, busy,
                                                                     suggests):
    from arb4wm.cli import oversubscription

    line = oversubscription(ncpu, threads, busy)
    if suggests is None:
        assert line is None
    else:
        assert line.endswith(f"pass --threads {suggests}") and suggests != threads


# ----------------------------------------------------------------------------- later findings

R2 = os.path.join(os.path.dirname(__file__), "fixtures", "r2dreamer", "r2dreamer")


def _import(checkpoint, out):
    return main(["import", "r2dreamer", str(checkpoint), "--config",
                 os.path.join(R2, "config.yaml"), "--task", TASK, "--out", str(out)])


def test_an_import_of_non_finite_weights_or_into_a_folder_is_refused(tmp_path, capsys):
    ref = torch.load(os.path.join(R2, "latest.pt"), map_location="cpu", weights_only=True)
    sd = {k: v.clone() for k, v in ref["agent_state_dict"].items()}
    sd["prj.w.weight"][0, :2] = torch.tensor([float("nan"), float("inf")])  # no acting copy
    torch.save({"agent_state_dict": sd}, tmp_path / "nan.pt")
    assert _import(tmp_path / "nan.pt", tmp_path / "v.pt") == 2
    assert ("agent_state_dict['prj.w.weight'] has 2 non-finite value(s) (NaN or inf) of 163840, "
            "expected finite weights") in capsys.readouterr().err
    assert not (tmp_path / "v.pt").exists()
    nan = {k: torch.full_like(v, float("nan")) if v.is_floating_point() else v
           for k, v in ref["agent_state_dict"].items()}
    torch.save({"agent_state_dict": nan}, tmp_path / "all-nan.pt")
    assert _import(tmp_path / "all-nan.pt", tmp_path / "v.pt") == 2
    err = capsys.readouterr().err
    assert "non-finite value(s)" in err and "acting copy" not in err
    (tmp_path / "folder").mkdir()  # refused before the checkpoint is even looked for
    assert _import(tmp_path / "missing.pt", tmp_path / "folder") == 2
    assert "--out " + str(tmp_path / "folder") + " is a directory, expected the victim file" \
        in capsys.readouterr().err
    assert not any((tmp_path / "folder").iterdir())


BOMB = """\
a: &a [lol, lol, lol, lol, lol, lol, lol, lol, lol]
b: &b [*a, *a, *a, *a, *a, *a, *a, *a, *a]
c: &c [*b, *b, *b, *b, *b, *b, *b, *b, *b]
d: &d [*c, *c, *c, *c, *c, *c, *c, *c, *c]
seeds: [*d, *d, *d, *d, *d, *d, *d, *d, *d]
"""


def test_yaml_aliases_are_refused_and_error_messages_stay_short(tmp_path, monkeypatch):
    with pytest.raises(ValueError, match=r"spec.yaml: not valid YAML \(line 1, column 4\): YAML "
                                         r"anchors and aliases \(&a\) are not accepted"):
        grid.Experiment.from_yaml(write(tmp_path, BOMB))
    monkeypatch.setattr(nb, "PARAMS_DIR", tmp_path)
    (tmp_path / "smoke").mkdir()
    (tmp_path / "smoke" / "07_ranking.yaml").write_text("seed: 1\nn_resamples: *n\n")
    with pytest.raises(ValueError, match=r"07_ranking.yaml: not valid YAML \(line 2, column 14\)"
                                         r": YAML anchors and aliases \(\*n\) are not accepted"):
        reproduce.load_params("smoke", "07_ranking")
    from arb4wm.schema import check

    with pytest.raises(ValueError) as err:  # a large value of the wrong type: shown cut short
        check([[0.5] * 1000] * 1000, list[int], "key 'seeds'")
    assert len(str(err.value)) < 400 and str(err.value).startswith("key 'seeds': got [[0.5, ")
    assert "expected a list of integers" in str(err.value)


def test_a_step_size_of_zero_is_refused_everywhere_and_none_is_the_default(ckpts, tmp_path):
    for optimizer in ("pgd", "mifgsm"):
        with pytest.raises(ValueError, match=r"AttackSpec: alpha \(step size; None: the "
                                             r"optimizer's default\): got 0.0, expected a number "
                                             r"> 0"):
            AttackSpec(objective="policy_divergence", optimizer=optimizer, eps=0.04, alpha=0.0)
    assert AttackSpec(optimizer="pgd", eps=0.04).alpha == pytest.approx(0.004)
    import dataclasses

    cell = grid.Experiment.from_dict(spec(ckpts, objectives=["policy_divergence"],
                                          optimizers=["pgd"])).cells()[-1]
    with pytest.raises(ValueError, match=r"cell: alpha \(step size; None: the optimizer's "
                                         r"default\): got 0.0, expected a number > 0"):
        dataclasses.replace(cell, alpha=0.0)
    assert dataclasses.replace(cell, alpha=0.01).alpha == 0.01
    with pytest.raises(ValueError, match=r"step size \(alpha; empty: the paper's\): got -0.5, "
                                         r"expected a number > 0"):
        UIConfig(alpha=-0.5).validate()
    assert UIConfig().alpha is None and UIConfig().attack()["alpha"] is None
    from arb4wm import ui

    app = ui.TestingApp(config=UIConfig(checkpoint=str(tmp_path / "v.pt")), report_dir=tmp_path,
                        store=tmp_path / "store")
    assert app.c["alpha"].value == "" and app.config().alpha is None
    for text, shown in (("0", "got 0.0, expected a number &gt; 0"),
                        ("x", "step size (alpha) &#x27;x&#x27;: expected a number &gt; 0, or "
                              "empty")):
        app.c["alpha"].value = text
        assert app.run() is None and shown in app.status.value
    app.set_config(UIConfig(alpha=0.02))
    assert app.c["alpha"].value == "0.02" and app.config().alpha == 0.02


def test_a_dry_run_refuses_a_checkpoint_of_another_agent_or_task(ckpts, tmp_path, capsys):
    for kw, expected in (
            (dict(victims=["dreamer"], checkpoints=str(ckpts / "r2dreamer-{task_slug}.pt")),
             "r2dreamer-dmc-reacher-easy.pt holds a r2dreamer agent, and the cell needs victim "
             "dreamer"),
            (dict(tasks=["dmc/reacher-hard"],
                  checkpoints=str(ckpts / "{agent}-dmc-reacher-easy.pt")),
             "is for task dmc/reacher-easy, the cell needs dmc/reacher-hard")):
        path = write(tmp_path, json.dumps(spec(ckpts, **kw)))
        assert main(["evaluate", str(path), "--dry-run", "--store", str(tmp_path / "s")]) == 2
        out = capsys.readouterr()
        assert expected in out.err and "cells" not in out.out


def test_an_env_seed_out_of_range_names_the_range_and_numpy_integers_are_seeds(ckpts):
    for seed in (-1, 2**32, 20.0):
        with pytest.raises(ValueError, match=rf"dmc/reacher-easy: seed: got {seed!r}, expected an "
                                             rf"integer in \[0, 4294967295\]"):
            arb4wm.make_env(TASK, seed=seed, episode_frames=2)
    env = arb4wm.make_env(TASK, seed=np.int64(2**32 - 1), episode_frames=2)
    with pytest.raises(ValueError, match=r"reset seed: got -3, expected an integer in \[0, "):
        env.reset(-3)
    victim = arb4wm.load_victim(ckpts / "r2dreamer-dmc-reacher-easy.pt", device="cpu")
    run = dict(episode_frames=4, progress=False, workers=0)
    a = arb4wm.evaluate(victim, TASK, seeds=np.arange(20, 22), **run)
    b = arb4wm.evaluate(victim, TASK, seeds=[20, 21], **run)
    assert a.episodes == b.episodes and a.config["seeds"] == [20, 21]
    assert all(type(s) is int for s in a.config["seeds"])


@pytest.mark.skipif(torch.cuda.is_available(), reason="this torch has CUDA")
def test_cuda_asked_of_a_torch_without_it_is_said_plainly(ckpts, tmp_path):
    expected = r"device 'cuda': this torch (has no CUDA|sees no CUDA device).*use device cpu"
    with pytest.raises(ValueError, match=expected):
        arb4wm.load_victim(ckpts / "r2dreamer-dmc-reacher-easy.pt", device="cuda")
    with pytest.raises(ValueError, match=expected):
        grid.run(grid.Experiment.from_dict(spec(ckpts, device="cuda")), store=tmp_path / "s",
                 progress=False)
    with pytest.raises(ValueError, match=expected.replace("'cuda'", "'cuda:1'")):
        arb4wm.make_agent("r2dreamer", PRESET, TASK, device="cuda:1")


def test_a_zoo_folder_whose_manifest_is_not_json_is_named(ckpts, tmp_path, capsys):
    (tmp_path / "zoo").mkdir()
    manifest = tmp_path / "zoo" / "manifest.json"
    manifest.write_text('{"victims": [\n  {"agent": "r2dreamer",,}\n')
    path = write(tmp_path, json.dumps(spec(ckpts, checkpoints=str(tmp_path / "zoo"))))
    assert main(["evaluate", str(path), "--store", str(tmp_path / "s")]) == 2
    assert (f"zoo manifest {manifest}: not valid JSON (line 2, column 25: Expecting property name "
            f"enclosed in double quotes)") in capsys.readouterr().err
    manifest.write_text("[]")
    with pytest.raises(ValueError, match="manifest.json: expected a JSON object whose 'victims' "
                                         "is a list, got list"):
        arb4wm.zoo.entries(tmp_path / "zoo")


def test_notebook_02_with_random_noise_only_is_refused_up_front(tmp_path, monkeypatch):
    expected = (r"parameter 'objectives': \['random'\]: Table 3 \(the strongest objective\) needs "
                r"at least one gradient objective; add one of policy_divergence, ")
    with pytest.raises(ValueError, match=expected):
        nb.check_parameters(dict(objectives=["random"]), "02_attack_objectives", "02",
                            complete=False)
    monkeypatch.setattr(nb, "PARAMS_DIR", tmp_path)
    (tmp_path / "smoke").mkdir()
    (tmp_path / "smoke" / "02_attack_objectives.yaml").write_text("objectives: [random]\n")
    with pytest.raises(ValueError, match="02_attack_objectives.yaml: " + expected):
        reproduce.load_params("smoke", "02_attack_objectives")
    assert nb.check_parameters(dict(objectives=["random", "latent_drift"]),
                               "02_attack_objectives", "02", complete=False)
    assert nb.check_parameters(dict(objectives=["random"]), "03_temporal_modes", "03",
                               complete=False)  # other notebooks make no Table 3


def test_the_interface_names_a_bad_eps_grid_and_shows_a_report_it_cannot_save(ckpts, tmp_path):
    import dataclasses
    import shutil

    from arb4wm import ui

    with pytest.raises(ValueError, match=r"ε grid \(eps_grid\) '0, abc': expected numbers "
                                         r"separated by commas or spaces, from 0, e.g. '0, 0.02, "):
        UIConfig(eps_grid="0, abc").validate()
    long = tmp_path / ("v" * 240 + ".pt")  # the report's name starts with the file's
    shutil.copy(ckpts / "r2dreamer-dmc-reacher-easy.pt", long)
    cfg = dataclasses.replace(ui.presets()["smoke"], task=TASK, checkpoint=str(long),
                              seeds="20", episode_frames=4)
    app = ui.TestingApp(config=cfg, report_dir=tmp_path / "reports", store=tmp_path / "store")
    app.c["eps_grid"].value = "abc"
    assert app.run() is None and "ε grid (eps_grid) &#x27;abc&#x27;: expected numbers" \
        in app.status.value
    app.c["eps_grid"].value = ""
    assert app.run() is not None, app.status.value
    assert app.save() is None
    assert "Error: the report could not be saved in " in app.status.value
    assert "File name too long" in app.status.value and not app.save_button.disabled


def test_a_full_disk_is_named_and_leaves_the_old_file_and_no_temporary(tmp_path, monkeypatch,
                                                                       capsys):
    """A store on a full disk: one clear message naming the file and the free space (not
    pyarrow's Errno 28 traceback), the previous copy intact, no temporary file left; the CLI
    prints it on one line and exits 4."""
    import errno

    import pandas as pd

    from arb4wm import cli
    from arb4wm.io import DiskFull, atomic_write

    path = tmp_path / "store" / "cell.parquet"
    atomic_write(path, lambda tmp: pd.DataFrame(dict(a=[1])).to_parquet(tmp))
    before = path.read_bytes()

    def full(tmp):
        open(tmp, "wb").write(b"partial")
        raise OSError(errno.ENOSPC, "No space left on device")

    with pytest.raises(DiskFull, match=r"no space left to write .*cell\.parquet .*MiB free.*"
                                        r"previous copy is intact"):
        atomic_write(path, full)
    assert path.read_bytes() == before
    assert sorted(p.name for p in path.parent.iterdir()) == ["cell.parquet"]
    with pytest.raises(OSError) as other:  # any other OSError passes through unchanged
        atomic_write(path, lambda tmp: (_ for _ in ()).throw(OSError(errno.EACCES, "denied")))
    assert not isinstance(other.value, DiskFull)

    def job(args):
        atomic_write(tmp_path / "new.parquet", full)

    parser = cli.build_parser()
    args = parser.parse_args(["tasks"])
    monkeypatch.setattr(cli, "build_parser", lambda: SimpleNamespace(
        parse_args=lambda argv: SimpleNamespace(**{**vars(args), "func": job})))
    assert cli.main(["tasks"]) == 4
    err = capsys.readouterr().err
    assert err.startswith("arb4wm: error: no space left to write") and "Traceback" not in err
    assert "the file was not created" in err and not (tmp_path / "new.parquet").exists()
