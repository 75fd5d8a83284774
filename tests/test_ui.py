"""The testing interface: widget logic against arb4wm.evaluate, bad input, report export, and an
end-to-end run in a real browser (Voila + Debian's Chromium through Playwright)."""
from __future__ import annotations

import dataclasses
import re
import shutil

import numpy as np
import pytest

from arb4wm import metrics, ui
from arb4wm.agents import make_agent
from arb4wm.evaluator import AttackSpec, evaluate
from arb4wm.io import save_checkpoint
from arb4wm.notebook import REPO, UI_NOTEBOOK, notebook_defaults, served_notebook
from browser import chromium_path, voila_run
from helpers import NARROW

TASK = "dmc/cartpole-balance"
PRESET = NARROW


@pytest.fixture(scope="module")
def ckpt(tmp_path_factory):
    root = tmp_path_factory.mktemp("ui")
    v = make_agent("r2dreamer", PRESET, TASK, device="cpu", seed=0)
    cfg = dict(agent="r2dreamer", preset="custom", preset_values=PRESET.to_dict(), task=TASK,
               action_dim=v.action_dim, seed=0, steps=0)
    save_checkpoint(root / "r2.pt", v, cfg, [])
    return root / "r2.pt"


def smoke(ckpt, **kw):
    return dataclasses.replace(ui.presets()["smoke"], task=TASK, checkpoint=str(ckpt), **kw)


@pytest.mark.slow
def test_run_reports_exactly_what_evaluate_gives(ckpt, tmp_path):
    cfg = smoke(ckpt, defense="median", adaptive=True, eps_grid="0, 0.02, 0.04")
    app = ui.TestingApp(config=cfg, report_dir=tmp_path, store=tmp_path / "store")
    assert app.config() == cfg
    rep = app.run()
    assert rep is not None, app.status.value
    victim = ui.load_victim_for(cfg)
    seeds, frames = cfg.seed_list(), cfg.episode_frames

    def scores(**attack):
        return evaluate(victim, TASK, seeds, attack=AttackSpec(**attack), episode_frames=frames,
                        seed=cfg.seed, progress=False).scores()

    spec = cfg.attack()
    clean, atk = scores(**dict(spec, eps=0.0, defense=None, adaptive=False)), scores(**spec)
    assert rep.clean["scores"] == clean.tolist() and rep.attacked["scores"] == atk.tolist()
    assert rep.clean["ci_low"] <= rep.clean["score"] <= rep.clean["ci_high"]
    undefended = scores(**dict(spec, defense=None, adaptive=False)).mean()
    naive = scores(**dict(spec, adaptive=False)).mean()
    defined = clean.mean() - undefended >= metrics.RECOVERY_MIN_DROP
    rec_adaptive = metrics.defense_recovery(atk.mean(), undefended, clean.mean()) if defined else np.nan
    rec_naive = metrics.defense_recovery(naive, undefended, clean.mean()) if defined else np.nan
    np.testing.assert_allclose(rep.recovery, rec_adaptive, equal_nan=True)
    np.testing.assert_allclose(rep.adaptive_gap, rec_naive - rec_adaptive, equal_nan=True)
    curve = np.stack([clean, scores(**dict(spec, eps=0.02, defense=None, adaptive=False)),
                      scores(**dict(spec, eps=0.04, defense=None, adaptive=False))], 1)
    np.testing.assert_allclose(rep.nauc["value"], metrics.nauc([0, 0.02, 0.04], curve).mean())
    rnd = scores(**dict(spec, objective="random"))
    assert rep.random["scores"] == rnd.tolist()
    assert any("departs first" in f for f in rep.findings)
    assert any("After the attack stops" in f for f in rep.findings)  # first-half mode
    assert any(("median defense recovers" in f) if defined else ("Recovery is undefined" in f)
               for f in rep.findings)
    # the attack audit of these runs: monotone over the grid (5), vs random noise (9),
    # adaptive vs naive (12), each named in a finding as passed or failed
    named = set()
    for f in rep.findings:
        m = re.match(r"Attack audit: check(?:\(s\))? ([\d, ]+) (passed|failed)", f)
        named |= {int(x) for x in m.group(1).split(",")} if m else set()
    assert named == {5, 9, 12}, rep.findings
    # the interface's runs as the grid's episode table: one cell per run, each seed once
    from arb4wm.analysis import attack_audit

    _, results = ui.run_config(dataclasses.replace(cfg, eps_grid=""), store=tmp_path / "store")
    frame = ui.audit_frame(results, cfg)
    assert len(frame) == len(seeds) * 5  # clean, attacked, random, undefended, naive
    summary, comparisons = attack_audit(frame, n_resamples=200)
    assert summary.set_index("check").compared[12] == 1
    adaptive = comparisons[comparisons.check == 12].iloc[0]
    assert adaptive["diff"] == pytest.approx(atk.mean() - naive)
    # the panels show the run: report numbers, a frame per view, a scrubbable replay
    assert f"{rep.attacked['score']:.3f}" in app.report_box.value
    assert app.scrub.max == frames // 2 - 1 and app.img_atk.value
    app.scrub.value = 3  # scrubbing redraws the three views of step 3
    assert app.img_delta.value
    # pressing Run again works without restarting, and computes nothing: every cell is stored
    again = app.run()
    assert again.attacked["scores"] == rep.attacked["scores"] and again.computed == 0
    assert "0 of 6 cells computed" in app.status.value  # the ε grid's 0.04 is the undefended run


@pytest.mark.slow
def test_the_interface_and_the_grid_share_their_cells(ckpt, tmp_path):
    """The interface's runs are grid cells: those a grid run already holds are read, not
    computed; the replay of a cell the grid computed (no frames kept) is its first episode
    evaluated again, frame for frame what arb4wm.evaluate records; a grid run afterwards finds
    the interface's cells done."""
    from arb4wm import grid

    store = tmp_path / "store"
    cfg = smoke(ckpt)
    spec = dict(name="ui-share", victims=["r2dreamer"], tasks=[TASK], checkpoints=str(ckpt),
                objectives=[cfg.objective], optimizers=[cfg.optimizer], eps=[0.0, cfg.eps],
                modes=[cfg.mode], seeds=cfg.seed_list(), episode_frames=cfg.episode_frames,
                seed=cfg.seed)
    exp = grid.Experiment.from_dict(spec)
    assert grid.run(exp, store=store, progress=False) == 2  # clean and attacked
    assert not list(store.glob("*.replay.npz"))  # a grid run keeps no frames
    rep, results = ui.run_config(cfg, store=store)
    assert rep.computed == 1  # only the random-noise cell was missing
    assert {rep.cells["clean"], rep.cells["attacked"]} == {c.key for c in exp.cells()}
    victim = ui.load_victim_for(cfg)
    ref = evaluate(victim, TASK, cfg.seed_list(), attack=AttackSpec(**cfg.attack()),
                   episode_frames=cfg.episode_frames, seed=cfg.seed, progress=False, record=1)
    assert rep.attacked["scores"] == ref.scores().tolist()
    np.testing.assert_array_equal(results["attacked"].frames["obs"], ref.frames["obs"])
    np.testing.assert_allclose(results["attacked"].frames["delta"], ref.frames["delta"])
    assert len(list(store.glob("*.replay.npz"))) == 2  # recorded once, kept beside the shards
    # and the other way round: a grid with the noise cell finds it computed
    both = grid.Experiment.from_dict(dict(spec, objectives=[cfg.objective, "random"]))
    assert grid.pending(both, store) == [] and grid.run(both, store=store, progress=False) == 0
    # a replay left from an earlier shard is not shown: the episode is evaluated again, and
    # one that does not reproduce its shard is refused
    attacked = next(c for c in exp.cells() if c.eps > 0)
    df = grid.read_shard(attacked, store)
    df.loc[0, "score"] += 0.5
    df.to_parquet(grid.shard_path(attacked, store), index=False)
    assert grid.read_replay(attacked, store) is not None  # the old one is still there
    with pytest.raises(ValueError, match="evaluated again here scores"):
        grid.replay(attacked, str(ckpt), device="cpu", store=store)
    # a shard written again without frames (a grid recomputing it) takes the old replay away
    grid.store_result(attacked, grid.run_cell(attacked, str(ckpt), None, "cpu"), store)
    assert grid.read_replay(attacked, store) is None
    assert grid.replay(attacked, str(ckpt), device="cpu", store=store)["score"] == ref.scores()[0]


def test_bad_input_is_shown_and_the_app_keeps_working(ckpt, tmp_path):
    app = ui.TestingApp(config=smoke(ckpt), report_dir=tmp_path, store=tmp_path / "store")
    assert app.save() is None and "Run first" in app.status.value
    app.c["checkpoint"].value = str(tmp_path / "missing.pt")
    assert app.run() is None and "does not exist" in app.status.value
    junk = tmp_path / "junk.pt"
    junk.write_bytes(b"not a checkpoint")
    app.c["checkpoint"].value = str(junk)
    assert app.run() is None and "does not load" in app.status.value
    app.c["checkpoint"].value = str(ckpt)
    app.c["task"].value = "dmc/reacher-easy"
    assert app.run() is None and "trained on dmc/cartpole-balance, not on dmc/reacher-easy" in app.status.value
    app.c["task"].value = TASK
    app.c["eps"].value = 1.5
    assert app.run() is None and "outside [0, 1]" in app.status.value
    app.c["eps"].value = 0.04
    app.c["seeds"].value = "20-x"
    assert app.run() is None and "seeds" in app.status.value
    app.c["seeds"].value = "20-21"
    assert app.run() is not None and not app.run_button.disabled
    path = app.save()
    assert path.parent == tmp_path and path.name.startswith("r2_dmc-cartpole-balance_policy_divergence")
    text = path.read_text()
    assert "Safety report" in text and "data:image/gif;base64," in text and "data:image/png" in text
    assert path.with_suffix(".gif").stat().st_size > 1000


def _tree_state(root):
    return {str(p.relative_to(root)): (p.stat().st_size, p.stat().st_mtime_ns)
            for p in root.rglob("*") if p.is_file()}


def test_the_served_notebook_runs_nothing_until_asked(tmp_path):
    """``arb4wm ui`` serves notebook 08 with autorun and save_report off; the notebook's own
    cell (the quick profile, for headless runs) has them on, and serving that made every page
    load evaluate and overwrite figures/quick/."""
    import ast

    import nbformat

    assert notebook_defaults(UI_NOTEBOOK)["autorun"] is True  # why the override is needed
    path = served_notebook(tmp_path / "ui")
    cells = nbformat.read(str(path), as_version=4).cells
    tags = [c.get("metadata", {}).get("tags", []) for c in cells]
    first = next(i for i, t in enumerate(tags) if "parameters" in t)
    assert "injected-parameters" in tags[first + 1]
    names = {}
    for cell in cells[:first + 2]:
        if cell.cell_type == "code":
            for node in ast.parse(cell.source).body:
                if isinstance(node, ast.Assign):
                    names[node.targets[0].id] = ast.literal_eval(node.value)
    assert names["autorun"] is False and names["save_report"] is False
    assert names["config"] == notebook_defaults(UI_NOTEBOOK)["config"]


@pytest.mark.skipif(chromium_path() is None,
                    reason="no Chromium here (.ci/run installs Debian's chromium)")
@pytest.mark.skipif(shutil.which("voila") is None, reason="Voila is not installed")
@pytest.mark.slow
def test_the_app_in_a_real_browser(ckpt, tmp_path):
    shot = tmp_path / "testing_interface.png"
    before = _tree_state(REPO / "figures")
    out = voila_run("smoke", checkpoint=ckpt, screenshot=shot,
                         env=dict(ARB4WM_RESULTS=str(tmp_path / "store")))
    assert _tree_state(REPO / "figures") == before, "serving the app wrote into figures/"
    assert "clean normalised score" in out["report"]
    assert "attacked normalised score" in out["report"]
    assert "The attack changes the normalised score" in out["findings"]
    assert shot.stat().st_size > 10_000


def test_the_default_store_is_the_notebooks_wherever_the_kernel_runs(tmp_path, monkeypatch):
    # a kernel started outside the repository (JupyterLab opened at home) must not write a
    # second results/ there: with no store given the interface uses the notebooks' store
    monkeypatch.delenv("ARB4WM_RESULTS", raising=False)
    monkeypatch.chdir(tmp_path)
    assert ui.TestingApp(report_dir=tmp_path).store == REPO / "results"
    monkeypatch.setenv("ARB4WM_RESULTS", str(tmp_path / "mine"))
    assert ui.TestingApp(report_dir=tmp_path).store == tmp_path / "mine"
    assert ui.TestingApp(report_dir=tmp_path, store=tmp_path / "x").store == tmp_path / "x"


def test_a_run_loads_its_victim_once(ckpt, tmp_path, monkeypatch):
    import arb4wm.io

    fresh = tmp_path / "fresh.pt"  # a file no earlier test put in the grid's victim cache
    shutil.copy(ckpt, fresh)
    loads = []
    real = arb4wm.io.load_victim

    def counting(path, *a, **kw):
        loads.append(str(path))
        return real(path, *a, **kw)

    monkeypatch.setattr(arb4wm.io, "load_victim", counting)
    app = ui.TestingApp(config=smoke(fresh), report_dir=tmp_path, store=tmp_path / "store")
    assert app.run() is not None, app.status.value
    assert loads == [str(fresh)]


def test_save_report_writes_under_the_profile_the_interface_runs_under(tmp_path, monkeypatch):
    """The report folder is figures/<profile>/reports: the notebook's profile, then the
    configuration menu's preset once one named after a profile (smoke, quick) is loaded; a
    folder of another name is kept as given."""
    import arb4wm.ui.app as app_module

    monkeypatch.setattr(app_module, "save_report", lambda report, results, folder: folder)
    root = tmp_path / "figures"
    app = ui.TestingApp(presets=ui.presets(), report_dir=root / "quick" / "reports")
    app.report = object()  # as after a run
    assert app.save() == root / "quick" / "reports"
    app.preset_menu.value = "smoke"
    assert app.save() == root / "smoke" / "reports"
    app.c["eps"].value = 0.02  # a smoke run edited by hand is still saved with smoke
    assert app.save() == root / "smoke" / "reports"
    app.preset_menu.value = "quick"
    assert app.save() == root / "quick" / "reports"
    mine = ui.TestingApp(presets=ui.presets(), report_dir=tmp_path / "mine")
    mine.report, mine.preset_menu.value = object(), "smoke"
    assert mine.save() == tmp_path / "mine"
    monkeypatch.chdir(tmp_path)  # no folder given: the repository's figures/, not the kernel's
    assert ui.TestingApp().report_dir == REPO / "figures" / "quick" / "reports"
    assert ui.TestingApp(profile="smoke").report_dir == REPO / "figures" / "smoke" / "reports"


def test_ui_help_says_what_port_and_host_are(capsys):
    from arb4wm.cli import main

    with pytest.raises(SystemExit) as exit_:
        main(["ui", "--help"])
    assert exit_.value.code == 0
    text = " ".join(capsys.readouterr().out.split())
    assert "--port PORT TCP port the page is served on (default 8866)" in text
    assert ("--host HOST address the server listens on (default 127.0.0.1: this machine only; "
            "0.0.0.0: every interface)") in text


def test_ui_on_a_port_another_server_holds_says_so_before_serving(capsys):
    """Voila would move to the next port while the printed URL opened the other server."""
    import socket

    from arb4wm.cli import main

    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as other:
        other.bind(("127.0.0.1", 0))
        other.listen()
        port = other.getsockname()[1]
        assert main(["ui", "--port", str(port), "--host", "127.0.0.1"]) == 2
    err = capsys.readouterr().err
    assert f"--port {port}: 127.0.0.1:{port} is in use by another server" in err
    assert f"expected a free port (e.g. --port {port + 1})" in err


def test_the_reports_intervals_are_metrics_interval_and_name_their_method():
    """The interface's report: the clean / attacked summaries and the nAUC use the one interval
    of the tables (a BCa bootstrap over three episodes covered about 72%)."""
    from types import SimpleNamespace

    import numpy as np

    from arb4wm import metrics
    from arb4wm.ui.report import _summary

    s = np.array([0.2, 0.9, 0.4])
    res = SimpleNamespace(scores=lambda: s, cell=SimpleNamespace(task="dmc/reacher-easy"))
    out = _summary(res)
    iv = metrics.interval(s)
    assert (out["ci_low"], out["ci_high"], out["ci_method"], out["n"]) == tuple(iv)
    ok = np.array([1.0, 0.0, 1.0, 1.0])
    res = SimpleNamespace(scores=lambda: ok, cell=SimpleNamespace(task="metaworld/reach"))
    assert _summary(res)["ci_method"] == "clopper-pearson"
