"""The victim zoo: export into a zoo, manifest, checksums, loading; the shipped zoo's manifest."""
from __future__ import annotations

import json
import pickle

import numpy as np
import pandas as pd
import pytest
import torch

import arb4wm
from arb4wm import zoo
from arb4wm.agents import make_agent
from arb4wm.train import save_checkpoint
from helpers import NARROW

TASK = "dmc/cartpole-balance"
PRESET = NARROW


@pytest.fixture(scope="module")
def tmp_zoo(tmp_path_factory):
    root = tmp_path_factory.mktemp("zoo")
    run = root / "run"
    v = make_agent("r2dreamer", PRESET, TASK, device="cpu", seed=3)
    cfg = dict(agent="r2dreamer", preset="custom", preset_values=PRESET.to_dict(), task=TASK,
               action_dim=v.action_dim, seed=3, steps=100, frames=200, train_ratio=32.0,
               code_version="test")
    curve = [dict(kind="eval", step=0, frames=0, updates=0, wall=0.0, score=0.2, scores=[0.2])]
    save_checkpoint(run / "checkpoint.pt", v, cfg, curve, trainer=dict(updates=7, wall=12.5))
    zdir = root / "zoo"
    rec = zoo.add(run, seeds=[20, 21], zoo_dir=zdir, episode_frames=16)
    return zdir, rec, v


def test_add_writes_a_half_precision_victim_and_its_manifest(tmp_zoo, monkeypatch):
    zdir, rec, original = tmp_zoo
    manifest = json.loads((zdir / "manifest.json").read_text())
    assert manifest["victims"] == [rec]
    assert rec["file"] == "r2dreamer-dmc-cartpole-balance.pt"
    for key in ("agent", "task", "preset", "steps", "wall_s", "seed", "sha256", "curve",
                "clean_score", "baseline_random", "baseline_zero"):
        assert key in rec, key
    assert rec["updates"] == 7 and rec["wall_s"] == 12.5 and rec["steps"] == 100
    assert rec["source"] == "checkpoint.pt" and rec["selected"] == dict(by="latest state", step=100)
    assert rec["clean_score_unselected"] == pytest.approx(rec["clean_score"])  # nothing selected
    assert rec["run_steps"] == rec["steps"] and rec["run_wall_s"] == rec["wall_s"]
    assert zoo._unselected_mean([20, 21, 22], [0.1, 0.2, 0.6], dict(eval_seeds=[20])) == pytest.approx(0.4)
    with pytest.raises(ValueError, match="'last.pt'.*checkpoint.pt, best.pt"):
        zoo.add(zdir.parent / "run", checkpoint="last.pt", zoo_dir=zdir)
    assert rec["eval_seeds"] == [20, 21] and len(rec["clean_scores"]) == 2
    base = manifest["baselines"][TASK]
    assert base["seeds"] == [20, 21] and len(base["random"]) == 2 and len(base["zero"]) == 2
    assert rec["baseline_zero"] == pytest.approx(np.mean(base["zero"]))
    assert rec["margin"] == pytest.approx(
        rec["clean_score"] - max(rec["baseline_random"], rec["baseline_zero"]))
    assert rec["competent"] == (rec["margin"] >= zoo.competence_margin(TASK))
    payload = torch.load(zdir / rec["file"], weights_only=True)
    params = {n for n, _ in original.named_parameters()}
    model = payload["model"]
    assert all(model[n].dtype == torch.float16 for n in params)
    assert model["bins"].dtype == torch.float32  # symexp(20) overflows float16
    assert torch.isfinite(model["bins"]).all()
    assert payload["optimizer"] is None and payload["trainer"] is None
    # load: one call, float32 weights equal to the original rounded to float16
    monkeypatch.setattr(zoo, "ZOO_DIR", zdir)
    v = zoo.load("r2dreamer", TASK, device="cpu")
    p0 = dict(original.named_parameters())
    for name, p in v.named_parameters():
        assert p.dtype == torch.float32
        torch.testing.assert_close(p, p0[name].half().float(), rtol=0, atol=0)
    assert zoo.entry("r2dreamer", TASK)["sha256"] == zoo.sha256(zdir / rec["file"])
    out, _ = v.observe(torch.rand(2, 3, 64, 64), v.initial_state(2), torch.ones(2, dtype=torch.bool))
    assert torch.isfinite(out.value).all() and torch.isfinite(out.mean).all()


@pytest.mark.slow
def test_competent_only_installs_a_competent_victim_and_leaves_the_zoo_alone_otherwise(
        tmp_zoo, tmp_path, monkeypatch, capsys):
    import shutil

    import arb4wm.cli

    zdir, rec, _ = tmp_zoo
    run, mine = zdir.parent / "run", tmp_path / "zoo"
    shutil.copytree(zdir, mine)
    before = {p.name: p.read_bytes() for p in mine.iterdir()}
    manifest_before = json.loads((mine / "manifest.json").read_text())
    # a bar no victim can pass: refused, with the entry it would have had; no victim changes,
    # and the manifest records the refusal (a look at the reporting seeds)
    monkeypatch.setattr(zoo, "competence_margin", lambda task: 1.5)
    with pytest.raises(zoo.NotCompetent, match=r"not competent: .* against the bar \d\.\d{3} \(the "
                       r"better baseline \d\.\d{3} \+ 1\.5\); nothing was installed") as info:
        zoo.add(run, seeds=[20, 21], zoo_dir=mine, episode_frames=16, competent_only=True)
    after = {p.name: p.read_bytes() for p in mine.iterdir()}
    assert {k: v for k, v in after.items() if k != "manifest.json"} == {
        k: v for k, v in before.items() if k != "manifest.json"}
    manifest = json.loads((mine / "manifest.json").read_text())
    assert manifest["victims"] == manifest_before["victims"]
    assert manifest["baselines"] == manifest_before["baselines"]
    [refusal] = manifest["refused"]
    assert (refusal["agent"], refusal["task"], refusal["run"]) == (rec["agent"], rec["task"], "run")
    assert refusal["clean_score"] == pytest.approx(rec["clean_score"])
    assert refusal["eval_seeds"] == [20, 21] and refusal["step"] == rec["selected"]["step"]
    assert not info.value.record["competent"]
    assert info.value.record["clean_score"] == pytest.approx(rec["clean_score"])
    assert pickle.loads(pickle.dumps(info.value)).record == info.value.record  # from a worker
    # into a zoo without the task's baselines: refused, and the baselines it measured are kept
    empty = tmp_path / "empty"
    with pytest.raises(zoo.NotCompetent):
        zoo.add(run, seeds=[20, 21], zoo_dir=empty, episode_frames=16, competent_only=True)
    manifest = json.loads((empty / "manifest.json").read_text())
    assert manifest["victims"] == [] and manifest["baselines"][TASK]["seeds"] == [20, 21]
    assert not list(empty.glob("*.pt")) and not list(empty.glob(".*.new"))
    # a bar it passes: installed as without the flag
    monkeypatch.setattr(zoo, "competence_margin", lambda task: -1.5)
    got = zoo.add(run, seeds=[20, 21], zoo_dir=mine, episode_frames=16, competent_only=True)
    assert got["competent"] and json.loads((mine / "manifest.json").read_text())["victims"] == [got]
    assert got["gate_attempts"] == 2  # the refusal above, then this
    # the command line installs what passes, prints what it refused and exits non-zero
    def add_or_refuse(run, **kw):
        if run == "refuse-me":
            raise zoo.NotCompetent("r2dreamer on dmc/cartpole-balance is not competent", rec)
        assert kw["competent_only"]
        return rec
    monkeypatch.setattr(zoo, "add", add_or_refuse)
    with pytest.raises(SystemExit, match="not competent"):
        arb4wm.cli.main(["zoo", "add", "--competent-only", "refuse-me", "ok", "refuse-me"])
    out = capsys.readouterr().out.splitlines()
    assert [x.split(" ")[0] for x in out] == ["refused", "added", "refused"]


@pytest.mark.skipif(not zoo.entries(), reason="the victim zoo is not shipped yet")
def test_every_shipped_victim_is_competent():
    bad = [f"{e['agent']} on {e['task']}: {e['clean_score']:.3f}, unselected "
           f"{e.get('clean_score_unselected', e['clean_score']):.3f}" for e in zoo.entries()
           if not e["competent"]]
    assert not bad, bad


def test_unknown_victims_and_damaged_files_are_errors(tmp_zoo, monkeypatch, tmp_path):
    zdir, rec, _ = tmp_zoo
    monkeypatch.setattr(zoo, "ZOO_DIR", zdir)
    with pytest.raises(zoo.ZooError, match=r"no 'dreamer' victim for 'dmc/cartpole-balance'; it "
                                           r"holds: r2dreamer on dmc/cartpole-balance"):
        zoo.load("dreamer", TASK)
    damaged = tmp_path / "zoo"
    damaged.mkdir()
    (damaged / "manifest.json").write_text((zdir / "manifest.json").read_text())
    data = bytearray((zdir / rec["file"]).read_bytes())
    data[len(data) // 2] ^= 0xFF
    (damaged / rec["file"]).write_bytes(bytes(data))
    monkeypatch.setattr(zoo, "ZOO_DIR", damaged)
    with pytest.raises(zoo.ZooError, match="has sha256 .* the manifest says"):
        zoo.load("r2dreamer", TASK)
    # a ragged grid leaves out the victim the zoo does not hold, never a damaged one
    from arb4wm import grid

    exp = grid.Experiment(victims=["r2dreamer", "dreamer"], tasks=[TASK], pairs="available",
                          objectives=["random"], optimizers=["fgsm"], eps=[0.0], seeds=[20],
                          episode_frames=4)
    assert exp.victim_tasks() == [("r2dreamer", TASK)] and exp.left_out() == [("dreamer", TASK)]
    with pytest.raises(zoo.ZooError, match="has sha256 .* the manifest says"):
        grid.run(exp, store=tmp_path / "store", progress=False)


@pytest.mark.slow
def test_exporting_best_pt_keeps_the_selection_and_the_whole_runs_curve(tmp_path):
    from arb4wm import analysis, grid

    run = tmp_path / "run"
    v = make_agent("dreamer", PRESET, TASK, device="cpu", seed=1)
    curve = [dict(kind="eval", step=s, frames=2 * s, updates=s // 10, wall=float(s),
                  paused=s / 10, score=x, scores=[x]) for s, x in ((0, 0.2), (50, 0.7), (100, 0.4))]
    cfg = dict(agent="dreamer", preset="custom", preset_values=dict(PRESET.to_dict(), lr=1e-4),
               task=TASK, action_dim=v.action_dim, seed=1, steps=100, frames=200, train_ratio=32.0,
               code_version="test",
               retuned=[dict(step=40, updates=4, field="lr", old=3e-4, new=1e-4)])
    sel = dict(by="best periodic evaluation", step=50, score=0.7, eval_seeds=[20])
    # best.pt (step 50) knows the change at step 40; the later one (step 80) is only in the
    # run's checkpoint.pt
    cfg["retuned"].append(dict(step=80, updates=8, field="lr", old=1e-4, new=5e-5))
    cfg["preset_values"] = dict(cfg["preset_values"], lr=5e-5)
    save_checkpoint(run / "checkpoint.pt", v, cfg, curve, trainer=dict(updates=10, wall=100.0))
    best_cfg = dict(cfg, steps=50, frames=100, selected=sel, retuned=cfg["retuned"][:1])
    save_checkpoint(run / "best.pt", v, best_cfg, curve[:2])
    rec = zoo.add(run, seeds=[20, 21], zoo_dir=tmp_path / "zoo", episode_frames=16,
                  checkpoint="best.pt")
    assert rec["source"] == "best.pt" and rec["selected"] == sel
    assert (rec["steps"], rec["updates"], rec["wall_s"]) == (50, 5, 50.0)  # at the selection
    # best.pt holds no trainer state: the pauses come from its last evaluation (was: None)
    assert rec["paused_s"] == 5.0
    assert [c["step"] for c in rec["curve"]] == [0, 50, 100]  # the whole run
    assert rec["retuned"] == cfg["retuned"] and len(rec["retuned"]) == 2  # the run's, not best.pt's
    assert (rec["run_steps"], rec["run_wall_s"]) == (100, 100.0)
    # a checkpoint.pt older than best.pt (saved periodically): the curves are merged
    save_checkpoint(run / "checkpoint.pt", v, dict(cfg, steps=30, retuned=[]), curve[:1],
                    trainer=dict(updates=3, wall=30.0))
    rec = zoo.add(run, seeds=[20, 21], zoo_dir=tmp_path / "zoo2", episode_frames=16,
                  checkpoint="best.pt")
    assert [c["step"] for c in rec["curve"]] == [0, 50] and rec["run_steps"] == 50
    assert rec["retuned"] == cfg["retuned"][:1] and rec["run_wall_s"] == 50.0
    assert rec["clean_score_unselected"] == pytest.approx(rec["clean_scores"][1])
    # notebook 01's curves: the whole run, the shipped evaluation and the lr in force
    exp = grid.Experiment(tasks=[TASK], victims=["dreamer"],
                          checkpoints=str(tmp_path / "zoo" / "{agent}-{task_slug}.pt"))
    df = analysis.training_curves(exp)
    assert list(df.step) == [0, 50, 100] and list(df.shipped) == [False, True, False]
    assert list(df.lr) == [3e-4, 1e-4, 5e-5]
    assert df.attrs["lr_changes"] == [dict(victim="dreamer", task=TASK, step=40, lr=1e-4),
                                      dict(victim="dreamer", task=TASK, step=80, lr=5e-5)]
    # the plot marks each change at its step (40, 80), not at the next evaluation (50, 100)
    from arb4wm import plots

    fig = plots.training_curves(df)
    verticals = sorted(ln.get_xdata()[0] for ln in fig.axes[0].lines
                       if len(set(ln.get_xdata())) == 1 and ln.get_linestyle() == ":")
    assert verticals == pytest.approx([0.04, 0.08])
    # a victim keeps its colour in every panel, also beside a victim that lacks a task
    two = pd.concat([df.assign(victim="r2dreamer"), df.assign(victim="dreamerpro"),
                     df.assign(victim="dreamerpro", task="dmc/reacher-easy")])
    two.attrs = {}
    fig = plots.training_curves(two)
    colour = [{ln.get_label(): ln.get_color() for ln in ax.lines if ln.get_label()[0] != "_"}
              for ax in fig.axes[:2]]
    assert colour[1]["Dreamer-Pro"] == colour[0]["Dreamer-Pro"] != colour[0]["R2-Dreamer"]
    # the published curves under them: DreamerV3's in the DMC panel (its legend), DreamerV2's in
    # a MetaWorld panel, named there since the first panel's legend does not
    mixed = pd.concat([df, df.assign(task="metaworld/reach")])
    mixed.attrs = {}
    fig = plots.training_curves(mixed, reference=analysis.published_reference(
        [TASK, "metaworld/reach"]))
    legends = [[t.get_text() for t in ax.get_legend().get_texts()] if ax.get_legend() else []
               for ax in fig.axes[:2]]
    assert "DreamerV3 (published, mean ± std)" in legends[0]
    assert legends[1] == ["DreamerV2 (published, mean ± std)"]


@pytest.mark.slow
def test_a_latest_state_chosen_on_validation_gets_its_periodic_evaluation(tmp_path):
    """A run stopped between two periodic evaluations: its latest state has none. Chosen on
    validation, it is evaluated at export as the trainer would have (the run's periodic seeds,
    length and seed, the live weights), so the training curve holds the shipped weights."""
    from arb4wm.analysis import training_curves
    from arb4wm.grid import Experiment
    from arb4wm.train import evaluate_clean

    def val(a):  # the validation score as shipped (float16-rounded)
        r = make_agent("dreamer", PRESET, TASK, device="cpu")
        r.load_state_dict(a.state_dict())
        with torch.no_grad():
            for q in r.parameters():
                q.copy_(q.half().float())
        return float(evaluate_clean(r, TASK, [40, 41], episode_frames=16).mean())

    agents = [make_agent("dreamer", PRESET, TASK, device="cpu", seed=k) for k in (2, 3, 4, 5)]
    scored = sorted(agents, key=val)
    assert val(scored[0]) < val(scored[-1])
    old, latest = scored[0], scored[-1]  # the latest validates better: it is chosen
    cfg = dict(agent="dreamer", preset="custom", preset_values=PRESET.to_dict(), task=TASK,
               seed=7, train_ratio=32.0, code_version="test", action_dim=old.action_dim)
    run = tmp_path / "run"
    curve = [dict(kind="eval", step=30, frames=60, updates=3, wall=30.0, score=0.4, scores=[0.4])]
    sel = dict(by="periodic evaluation", step=30, score=0.4, eval_seeds=[50, 51], eval_frames=12)
    save_checkpoint(run / "candidates" / "step-0000030.pt", old,
                    dict(cfg, steps=30, frames=60, selected=sel), curve)
    save_checkpoint(run / "checkpoint.pt", latest, dict(cfg, steps=45, frames=90), curve,
                    trainer=dict(updates=4, wall=45.0))
    rec = zoo.add(run, seeds=[20, 21], zoo_dir=tmp_path / "zoo", episode_frames=16,
                  checkpoint="validation", validation_seeds=[40, 41])
    assert rec["steps"] == rec["selected"]["step"] == 45 and rec["source"] == "checkpoint.pt"
    assert "periodic" not in rec["selected"]
    want = evaluate_clean(latest, TASK, [50, 51], episode_frames=12, seed=7)
    assert [c["step"] for c in rec["curve"]] == [30, 45]
    assert rec["curve"][-1]["score"] == pytest.approx(float(want.mean()), abs=1e-12)
    assert rec["curve"][-1]["updates"] == 4 and rec["curve"][-1]["wall"] == 45.0
    assert rec["curve"][-1]["at"] == "export" and "at" not in rec["curve"][0]
    # notebook 01's curves star it
    exp = Experiment(name="t", victims=["dreamer"], tasks=[TASK], objectives=["random"],
                     optimizers=["fgsm"], eps=[0.0], seeds=[20],
                     checkpoints=str(tmp_path / "zoo" / rec["file"]))
    df = training_curves(exp)
    assert df[df.shipped].step.tolist() == [45]


@pytest.mark.slow
def test_validation_selection_chooses_on_held_out_seeds_and_records_every_candidate(tmp_path):
    from arb4wm.io import load_victim
    from arb4wm.cli import _parse_seeds
    from arb4wm.train import CheckpointError, evaluate_clean

    run = tmp_path / "run"
    cfg = dict(agent="dreamer", preset="custom", preset_values=PRESET.to_dict(), task=TASK,
               seed=1, train_ratio=32.0, code_version="test")
    agents = {s: make_agent("dreamer", PRESET, TASK, device="cpu", seed=seed)
              for s, seed in ((30, 2), (50, 3), (100, 4))}
    cfg["action_dim"] = agents[30].action_dim
    # each one's score on the validation seeds, measured here on its own (float16-rounded, as
    # shipped)
    val = {}
    for s, a in agents.items():
        r = make_agent("dreamer", PRESET, TASK, device="cpu")
        r.load_state_dict(a.state_dict())
        with torch.no_grad():
            for q in r.parameters():
                q.copy_(q.half().float())
        val[s] = float(evaluate_clean(r, TASK, [40, 41], episode_frames=16).mean())
    assert len(set(val.values())) == 3  # distinct, so the choice below is unambiguous
    # the periodic evaluation favours the candidate that validates worse, so a choice by
    # periodic score would ship the wrong one
    lo, hi = sorted((30, 50), key=lambda s: val[s])
    periodic = {lo: 0.7, hi: 0.5}
    chosen = max(val, key=val.get)
    assert chosen != lo
    curve = [dict(kind="eval", step=s, frames=2 * s, updates=s // 10, wall=float(s),
                  score=periodic.get(s, 0.2), scores=[periodic.get(s, 0.2)]) for s in (30, 50, 100)]
    sel = lambda s: dict(by="periodic evaluation", step=s, score=periodic[s], eval_seeds=[20])  # noqa: E731
    for s in (30, 50):
        upto = [c for c in curve if c["step"] <= s]
        save_checkpoint(run / "candidates" / f"step-{s:07d}.pt", agents[s],
                        dict(cfg, steps=s, frames=2 * s, selected=sel(s)), upto)
        if s == lo:  # best.pt: the same weights as a candidate, evaluated once
            save_checkpoint(run / "best.pt", agents[s],
                            dict(cfg, steps=s, frames=2 * s, selected=sel(s)), upto)
    save_checkpoint(run / "checkpoint.pt", agents[100], dict(cfg, steps=100, frames=200), curve,
                    trainer=dict(updates=10, wall=100.0))
    rec = zoo.add(run, seeds=[20, 21], zoo_dir=tmp_path / "zoo", episode_frames=16,
                  checkpoint="validation", validation_seeds=[40, 41])
    got = rec["selected"]
    assert got["by"] == "validation" and got["validation_seeds"] == [40, 41]
    assert [c["step"] for c in got["candidates"]] == [30, 50, 100]
    # checkpoint.pt's periodic score: its curve's evaluation at its step
    assert [c["periodic_score"] for c in got["candidates"]] == [periodic[30], periodic[50], 0.2]
    assert [c["validation_score"] for c in got["candidates"]] == pytest.approx(
        [val[30], val[50], val[100]])
    assert got["step"] == chosen and rec["steps"] == chosen
    assert got["score"] == pytest.approx(val[chosen])
    assert rec["source"] == ("checkpoint.pt" if chosen == 100 else f"candidates/step-{chosen:07d}.pt")
    # the periodic seed took part (the candidates were the best there): not "unselected"
    assert got["eval_seeds"] == [20, 40, 41]
    assert rec["clean_score_unselected"] == pytest.approx(rec["clean_scores"][1])
    shipped = load_victim(tmp_path / "zoo" / rec["file"], device="cpu")
    for (name, q), (_, q0) in zip(shipped.named_parameters(), agents[chosen].named_parameters()):
        torch.testing.assert_close(q, q0.detach().half().float(), rtol=0, atol=0, msg=name)
    # seeds that are not held out are refused, each named
    for bad, what in (([39, 40], r"\[39\] are the reported evaluation seeds"),
                      ([20, 40], r"\[20\] are the reported"),
                      ([1000], r"\[1000\] are training seeds")):
        with pytest.raises(ValueError, match=what):
            zoo.select_by_validation(run, bad)
    with pytest.raises(ValueError, match=r"\[20\] are the periodic evaluation's seeds"):
        zoo.select_by_validation(run, [20], test_seeds=[39])
    # equal validation scores (the same weights twice): the earlier step
    tie = tmp_path / "tie"
    for s in (10, 20):
        save_checkpoint(tie / "candidates" / f"step-{s:07d}.pt", agents[30],
                        dict(cfg, steps=s, frames=2 * s, selected=dict(sel(30), step=s)), [])
    path, record = zoo.select_by_validation(tie, [40], episode_frames=16)
    assert path.name == "step-0000010.pt" and record["step"] == 10
    # a file of another run (another seed) is refused, not shipped under this run's curve
    save_checkpoint(tie / "candidates" / "step-0000030.pt", agents[30],
                    dict(cfg, seed=9, steps=30, frames=60, selected=sel(30)), [])
    with pytest.raises(CheckpointError, match="step-0000030.pt is not from the same run.*seed"):
        zoo.select_by_validation(tie, [40], episode_frames=16)
    assert _parse_seeds("40-43,47") == [40, 41, 42, 43, 47]
    for text in ("40,4x", "40-"):
        with pytest.raises(SystemExit, match="expected an integer or a range"):
            _parse_seeds(text)


@pytest.mark.slow
def test_validation_ties_on_success_go_to_the_higher_return(tmp_path):
    """MetaWorld's validation score is a success rate, so candidates tie (all 0 here): the one
    whose episodes earned more reward wins, not the earliest or the latest."""
    from arb4wm.train import evaluate_clean

    task = "metaworld/reach"
    agents = [make_agent("dreamer", PRESET, task, device="cpu", seed=k) for k in (2, 3, 4)]

    def shipped(a):
        r = make_agent("dreamer", PRESET, task, device="cpu")
        r.load_state_dict(a.state_dict())
        with torch.no_grad():
            for q in r.parameters():
                q.copy_(q.half().float())
        return r

    got = [evaluate_clean(shipped(a), task, [40, 41], episode_frames=16, returns=True)
           for a in agents]
    assert all(float(sc.mean()) == 0.0 for sc, _ in got)  # a tie on success
    ret = [float(r.mean()) for _, r in got]
    assert len(set(ret)) == 3
    order = sorted(range(3), key=lambda i: ret[i])  # lowest, middle, highest return
    steps = {order[1]: 10, order[2]: 20, order[0]: 30}  # the best neither first nor last
    cfg = dict(agent="dreamer", preset="custom", preset_values=PRESET.to_dict(), task=task,
               seed=1, train_ratio=32.0, code_version="test", action_dim=agents[0].action_dim,
               render=zoo.render_look(task))
    run = tmp_path / "run"
    for i, s in steps.items():
        save_checkpoint(run / "candidates" / f"step-{s:07d}.pt", agents[i],
                        dict(cfg, steps=s, frames=2 * s, selected=dict(
                            by="periodic evaluation", step=s, score=0.0, eval_seeds=[50])), [])
    path, record = zoo.select_by_validation(run, [40, 41], episode_frames=16)
    assert path.name == "step-0000020.pt" and record["step"] == 20
    by_step = {c["step"]: c["validation_return"] for c in record["candidates"]}
    assert all(c["validation_score"] == 0.0 for c in record["candidates"])
    assert by_step[20] > by_step[10] > by_step[30]  # as measured above (rounding aside)


def test_baseline_policies_are_validated():
    with pytest.raises(ValueError, match="unknown baseline policy 'greedy'; valid: random, zero"):
        zoo.baseline_scores(TASK, [20], "greedy", episode_frames=4)


@pytest.mark.skipif(not zoo.entries(), reason="the victim zoo is not shipped yet")
@pytest.mark.slow
def test_the_shipped_zoo_is_consistent_and_compact():
    total = 0
    for e in zoo.entries():
        p = zoo.path(e["agent"], e["task"])  # checks the sha256
        total += p.stat().st_size
        assert e["preset"] == "tiny" and e["eval_seeds"] == list(range(20, 40))
        assert e["eval_episode_frames"] is None  # full-length episodes
        assert e["clean_score"] == pytest.approx(np.mean(e["clean_scores"]))
        best_base = max(e["baseline_random"], e["baseline_zero"])
        assert e["competent"] == (min(e["clean_score"], e.get("clean_score_unselected", 1.0))
                                  - best_base >= zoo.competence_margin(e["task"]))
        run_steps = e.get("run_steps", e["steps"])
        assert e["curve"] and e["curve"][-1]["step"] <= run_steps and e["steps"] <= run_steps
        assert e["steps"] in [c["step"] for c in e["curve"]] or "selected" not in e
        base = zoo.baselines()[e["task"]]
        assert base["seeds"] == e["eval_seeds"]
        v = zoo.load(e["agent"], e["task"], device="cpu")
        out, _ = v.observe(torch.rand(2, 3, 64, 64), v.initial_state(2),
                           torch.ones(2, dtype=torch.bool))
        assert torch.isfinite(out.value).all() and torch.isfinite(out.mean).all(), e["file"]
    assert total < 80e6  # 24 victims of ~2.9 MB: well under the 100 MB the zoo may take


@pytest.mark.skipif(not zoo.entries(), reason="the victim zoo is not shipped yet")
def test_no_shipped_victim_is_chosen_on_its_reporting_seeds_unless_flagged():
    """A victim chosen on seeds it is reported on scores itself partly on its own selection. The
    trainer's periodic evaluation now runs on 50+, validation on 40-49, the tables report 20-39;
    the first zoo's eight victims were chosen on 20-23 and stay flagged (notebook 01 shows
    their unselected-seed score beside the reported one)."""
    for e in zoo.entries():
        used = set(zoo.selection_seeds(e.get("selected")))
        assert e["selection_seeds"] == sorted(used), e["file"]
        overlap = sorted(used & set(e["eval_seeds"]))
        assert e["chosen_on_reported_seeds"] == overlap, e["file"]  # the flag tells the truth
        if overlap:  # flagged: then the unselected-seed score must be there to show
            assert set(e["eval_seeds"]) - used, e["file"]
            assert np.isfinite(e["clean_score_unselected"])
        if e.get("render") is not None:  # victims trained since selection moved off 20-39
            assert not overlap, f"{e['file']} was chosen on its reporting seeds {overlap}"


@pytest.mark.skipif(not zoo.entries(), reason="the victim zoo is not shipped yet")
def test_every_zoo_victim_carries_its_tasks_render_look():
    for e in zoo.entries():
        v = zoo.load(e["agent"], e["task"], device="cpu")
        assert v.render == e.get("render", "default") == zoo.render_look(e["task"]), e["file"]


def test_a_victim_is_evaluated_with_its_render_look():
    from arb4wm.agents import make_agent
    from arb4wm.evaluator import evaluate

    v = make_agent("dreamer", "tiny", "dmc/walker-stand", device="cpu")
    looks = {}
    for look in ("default", "shadow512"):
        v.render = look
        res = evaluate(v, "dmc/walker-stand", seeds=[20], episode_frames=4, workers=0,
                       progress=False, record=1)
        assert res.config["render"] == look
        env = arb4wm.make_env("dmc/walker-stand", 20, episode_frames=4, render=look)
        np.testing.assert_array_equal(res.frames["obs"][0, 0], env.reset())
        env.close()
        looks[look] = res.frames["obs"][0, 0]
    assert (looks["default"] != looks["shadow512"]).any()
    with arb4wm.EnvPool("dmc/walker-stand", [20], episode_frames=4, workers=0) as pool:
        with pytest.raises(ValueError, match="render 'default'.*render 'shadow512'"):
            evaluate(v, "dmc/walker-stand", seeds=[20], episode_frames=4, pool=pool,
                     progress=False)


@pytest.mark.slow
def test_add_refuses_a_run_trained_with_another_look_than_the_zoos(tmp_path):
    from arb4wm.train import train

    run = tmp_path / "run"
    train("dreamer", TASK, steps=8, out=run, episode_frames=8, eval_frames=4, eval_episodes=1,
          prefill=8, eval_every=8, train_ratio=1, progress=False, render="shadow512",
          overrides=dict(batch=2, seq_len=4, imag_starts=4, horizon=3, envs=2))
    with pytest.raises(zoo.ZooError, match="render look 'shadow512'.*use 'default'"):
        zoo.add(run, seeds=[20], zoo_dir=tmp_path / "zoo", episode_frames=4)


def test_dreamerv3_reference_is_shipped_and_read_at_the_same_frames():
    from arb4wm import analysis
    from arb4wm.envs import tasks

    ref = analysis.dreamerv3_reference()
    assert sorted(ref.task.unique()) == sorted(tasks("dmc"))
    r = ref[ref.task == "dmc/reacher-easy"].set_index("frames")
    assert analysis.dreamerv3_at("dmc/reacher-easy", 100_000) == (r.mean_score[100_000],
                                                                  r.std_score[100_000])
    # 85k frames lie in the bin ending at 100k; fewer than the first bin: the first
    assert analysis.dreamerv3_at("dmc/reacher-easy", 85_000)[0] == r.mean_score[100_000]
    assert analysis.dreamerv3_at("dmc/reacher-easy", 10)[0] == r.mean_score[20_000]
    assert analysis.dreamerv3_at("metaworld/reach", 100_000) is None


def test_metaworld_victims_get_dreamerv2s_published_curve():
    """DreamerV2's MetaWorld success rates from pixels (MWM's score file) are shipped for the
    paper's 10 MetaWorld tasks; published_at reads DreamerV3 on DMC and DreamerV2 on MetaWorld,
    at the first point at or after the victim's frames."""
    from arb4wm import analysis
    from arb4wm.envs import tasks

    mw = analysis.dreamerv2_metaworld_reference()
    assert sorted(mw.task.unique()) == sorted(tasks("metaworld"))
    assert ((mw.mean_score >= 0) & (mw.mean_score <= 1)).all() and (mw.seeds == 5).all()
    r = mw[mw.task == "metaworld/reach"].set_index("frames")
    assert list(r.index[:3]) == [10_000, 30_000, 50_000]
    assert analysis.published_at("metaworld/reach", 50_000) == ("DreamerV2", r.mean_score[50_000],
                                                                r.std_score[50_000])
    assert analysis.published_at("metaworld/reach", 50_001)[1] == r.mean_score[70_000]
    assert analysis.published_at("dmc/reacher-easy", 85_000)[:2] == (
        "DreamerV3", analysis.dreamerv3_at("dmc/reacher-easy", 85_000)[0])
    both = analysis.published_reference(["metaworld/reach", "dmc/reacher-easy"])
    assert set(zip(both.task, both.agent)) == {("metaworld/reach", "DreamerV2"),
                                               ("dmc/reacher-easy", "DreamerV3")}


@pytest.mark.skipif(not zoo.entries(), reason="the victim zoo is not shipped yet")
def test_zoo_selection_table_shows_the_unselected_score_of_flagged_victims():
    from arb4wm import analysis

    t = analysis.zoo_selection()
    assert len(t) == len(zoo.entries())
    for e, (_, row) in zip(zoo.entries(), t.iterrows()):
        assert row["unselected seeds"] == e["clean_score_unselected"]
        assert (row["chosen on reported seeds"] != "no") == bool(zoo.selection_overlap(e))
    assert analysis._seed_ranges([40, 20, 21, 22, 41, 45]) == "20-22, 40-41, 45"


@pytest.mark.slow
def test_baselines_are_recorded_before_a_victim_and_do_not_depend_on_the_look(tmp_path):
    """A blind policy's score is the same in the cheapest look as in the faithful one
    (rendering reads the simulation, never changes it), on DMC and MetaWorld; record_baselines
    writes a task's baselines into a zoo's manifest with its competence bar (MetaWorld: the
    better baseline's success rate + 0.3)."""
    from arb4wm.envs import EnvPool

    for task in ("dmc/walker-stand", "metaworld/reach"):
        rewards = {}
        for look in ("flat", "default"):  # the same actions: the same rewards, step by step
            rng = np.random.default_rng(0)
            with EnvPool(task, [20, 21], episode_frames=12, render=look, workers=0) as pool:
                pool.reset()
                got = []
                while pool.alive.any():
                    _, r, _, _ = pool.step(rng.uniform(-1, 1, (2, pool.action_dim)))
                    got.append(r.copy())
                rewards[look] = np.array(got)
        assert rewards["flat"].shape[0] == 6 and np.abs(rewards["flat"]).sum() > 0
        np.testing.assert_array_equal(rewards["flat"], rewards["default"])
    assert zoo.competence_margin("metaworld/reach") == 0.3
    assert zoo.competence_margin("dmc/walker-stand") == 0.15
    zdir = tmp_path / "zoo"
    zdir.mkdir()
    (zdir / "manifest.json").write_text('{"victims": [], "baselines": {}}')
    rec = zoo.record_baselines("metaworld/reach", zoo_dir=zdir, seeds=[20, 21], episode_frames=12)
    stored = zoo.baselines(zdir)["metaworld/reach"]
    assert stored["seeds"] == [20, 21] and stored["episode_frames"] == 12
    assert stored["random"] == rec["random"] and len(stored["zero"]) == 2
    assert rec["bar"] == pytest.approx(max(np.mean(rec["random"]), np.mean(rec["zero"])) + 0.3)
    # the shipped zoo's victims were judged on seeds 20-39: other seeds are refused
    with pytest.raises(ValueError, match="judged against its baselines"):
        zoo.record_baselines("dmc/cartpole-balance", seeds=[20, 21])


@pytest.mark.slow
def test_clean_scores_are_compared_with_baselines_at_their_own_seeds_and_length(monkeypatch):
    """analysis.baselines_at: the zoo's record where it measured that setting (seeds 20-39,
    full length), else measured now on those seeds and frames (a short episode's do-nothing
    score is not the full-length one)."""
    from arb4wm import analysis

    task = "dmc/cartpole-balance"
    rec = zoo.baselines()[task]
    real = zoo.measure_baselines

    def refuse(*a, **k):
        raise AssertionError("measured what the manifest holds")

    monkeypatch.setattr(zoo, "measure_baselines", refuse)
    got = analysis.baselines_at([task], zoo.EVAL_SEEDS, None)[task]
    assert got["measured"] == "zoo" and got["zero"] == pytest.approx(np.mean(rec["zero"]))
    monkeypatch.setattr(zoo, "measure_baselines", real)
    short = analysis.baselines_at([task], [20, 21], 20)[task]
    want = real(task, [20, 21], 20)
    assert short["measured"] == "here" and (short["seeds"], short["episode_frames"]) == ([20, 21], 20)
    assert short["random"] == pytest.approx(np.mean(want["random"]))
    assert short["zero"] == pytest.approx(np.mean(want["zero"]))
    assert short["zero"] != pytest.approx(np.mean(rec["zero"]))  # the pole has not fallen yet


@pytest.mark.slow
def test_add_refuses_judging_or_choosing_seeds_of_a_reporting_block_unless_allowed(
        tmp_zoo, tmp_path):
    """Seeds that judge (``seeds``) or choose (validation, periodic) a victim must lie outside
    the reporting blocks; before this check `zoo add` only flagged an overlap."""
    from arb4wm import seeds as blocks

    run = tmp_zoo[0].parent / "run"
    # refused before any episode is played: the run folder is not even read
    with pytest.raises(zoo.ZooError, match=r"seeds \[200, 201\] .* reporting block\(s\) quick"):
        zoo.add(tmp_path / "no-such-run", seeds=[200, 201], zoo_dir=tmp_path / "z0")
    with pytest.raises(zoo.ZooError, match=r"seeds \[300\] .*standard.*--allow-overlap"):
        zoo.add(run, seeds=[20], checkpoint="validation", validation_seeds=[40, 300],
                zoo_dir=tmp_path / "z1", episode_frames=16)
    assert not (tmp_path / "z1").exists()
    # a best.pt chosen by periodic evaluations on reporting seeds: found from its selection
    ck = torch.load(run / "checkpoint.pt", weights_only=False)
    ck["config"]["selected"] = dict(by="best periodic evaluation", step=100,
                                    eval_seeds=[150, 151])
    torch.save(ck, tmp_path / "best.pt")
    (tmp_path / "checkpoint.pt").write_bytes((run / "checkpoint.pt").read_bytes())
    with pytest.raises(zoo.ZooError, match=r"seeds \[150, 151\] .*smoke"):
        zoo.add(tmp_path, seeds=[20], checkpoint="best.pt", zoo_dir=tmp_path / "z2",
                episode_frames=16)
    rec = zoo.add(tmp_path, seeds=[20], checkpoint="best.pt", zoo_dir=tmp_path / "z2",
                  episode_frames=16, allow_overlap=True)
    assert rec["allowed_overlap"] == [150, 151]
    assert json.loads((tmp_path / "z2" / "manifest.json").read_text())["victims"][0][
        "allowed_overlap"] == [150, 151]
    assert blocks.reporting_seeds_in([20, 40, 119, 150, 299, 1000]) == [150, 299]


def test_the_zoo_listing_shows_each_victims_gate_and_convergence_floor(tmp_zoo, capsys):
    from arb4wm.analysis import FLOOR_FRACTION, convergence_floor, published_reference
    from arb4wm.cli import main

    ref = published_reference(["dmc/walker-stand"]).sort_values("frames")
    assert list(ref.frames.iloc[-5:]) == [920_000, 940_000, 960_000, 980_000, 1_000_000]
    plateau, floor = convergence_floor("dmc/walker-stand")
    assert plateau == pytest.approx(ref.mean_score.iloc[-5:].mean())
    assert floor == pytest.approx(FLOOR_FRACTION * plateau)
    mw = published_reference(["metaworld/reach"]).sort_values("frames")
    assert list(mw.frames.iloc[-5:]) == [410_000, 430_000, 450_000, 470_000, 490_000]
    assert main(["zoo"]) == 0
    out = capsys.readouterr().out
    header = next(line for line in out.splitlines() if line.startswith("| agent"))
    for col in ("gate 95% lower", "| gate |", "published plateau", "| floor |", ">= floor"):
        assert col in header
    judged = [e for e in zoo.entries() if zoo.gate_result(e) is not None]
    for e in judged:  # a judged victim's row names its verdict
        row = next(line for line in out.splitlines()
                   if line.startswith(f"| {e['agent']} | {e['task']} |"))
        assert ("| pass |" if zoo.gate_result(e)["passed"] else "| FAIL |") in row


@pytest.mark.slow
def test_gated_pairs_keep_the_victims_that_pass_the_gate_at_the_grids_horizon(tmp_path):
    from arb4wm import grid
    from arb4wm.analysis import convergence_floor

    src = tmp_path / "run"
    v = make_agent("r2dreamer", PRESET, TASK, device="cpu", seed=3)
    cfg = dict(agent="r2dreamer", preset="custom", preset_values=PRESET.to_dict(), task=TASK,
               action_dim=v.action_dim, seed=3, steps=100, frames=200, train_ratio=32.0,
               code_version="test")
    save_checkpoint(src / "checkpoint.pt", v, cfg, [], trainer=dict(updates=7, wall=12.5))
    zdir = tmp_path / "zoo"
    zoo.add(src, seeds=[20, 21], zoo_dir=zdir, episode_frames=16)
    spec = dict(name="g", victims=["r2dreamer"], tasks=[TASK], checkpoints=str(zdir),
                pairs="gated", objectives=["random"], optimizers=["fgsm"], eps=[0.0, 0.02],
                seeds=[300], episode_frames=16, device="cpu")
    exp = grid.Experiment.from_dict(spec)
    with pytest.raises(ValueError, match="passes the gate and meets the floor"):
        exp.victim_tasks()  # not judged yet: nothing to keep
    assert "not judged on the gate block at 16 frames yet" in exp._why_out("r2dreamer", TASK)
    rec = zoo.gate("r2dreamer", TASK, zoo_dir=zdir, episode_frames=16)  # the real gate
    ok, why = zoo.standing(zoo.entry("r2dreamer", TASK, zdir), 16)
    assert ok == rec["passed"]
    # both verdicts of the record, whichever the untrained victim earned
    manifest = json.loads((zdir / "manifest.json").read_text())
    for passed in (False, True):
        manifest["victims"][0]["gate"]["16"]["passed"] = passed
        (zdir / "manifest.json").write_text(json.dumps(manifest))
        exp = grid.Experiment.from_dict(spec)
        if passed:
            assert exp.victim_tasks() == [("r2dreamer", TASK)] and exp.left_out() == []
        else:
            assert exp.left_out() == [("r2dreamer", TASK)]
            assert exp._why_out("r2dreamer", TASK).startswith("fails the gate at 16 frames")
    # the floor applies at full length only (the published plateau is a full-length score)
    full = dict(manifest["victims"][0]["gate"]["16"], episode_frames=None, mean=0.0)
    manifest["victims"][0]["gate"]["full"] = full
    (zdir / "manifest.json").write_text(json.dumps(manifest))
    if convergence_floor(TASK) is not None:
        ok, why = zoo.standing(zoo.entry("r2dreamer", TASK, zdir))
        assert not ok and why.startswith("below the convergence floor")
    # a path template has no gate records
    with pytest.raises(ValueError, match="pairs 'gated' reads the gate records of a zoo"):
        grid.Experiment.from_dict(dict(spec, checkpoints=str(tmp_path / "{agent}.pt")))


def test_an_upgrade_records_where_it_started_its_cpu_time_and_keeps_the_old_entry_in_history(
        tmp_path, monkeypatch, capsys):
    """A victim continued from an earlier one (arb4wm train --init) replaces it in the zoo: the
    entry records the init (digest, frames) and the run's CPU seconds; the replaced entry's
    summary goes to the manifest's history (its file is no longer shipped); `arb4wm zoo` shows
    both."""
    v = make_agent("r2dreamer", PRESET, TASK, device="cpu", seed=3)
    base = dict(agent="r2dreamer", preset="custom", preset_values=PRESET.to_dict(), task=TASK,
                action_dim=v.action_dim, seed=3, train_ratio=32.0, code_version="test")
    curve = [dict(kind="eval", step=0, frames=0, updates=0, wall=0.0, score=0.2, scores=[0.2])]
    zdir = tmp_path / "zoo"
    save_checkpoint(tmp_path / "a" / "checkpoint.pt", v, dict(base, steps=100, frames=200),
                    curve, trainer=dict(updates=7, wall=12.5))
    first = zoo.add(tmp_path / "a", seeds=[20, 21], zoo_dir=zdir, episode_frames=16)
    assert "init" not in first and first["cpu_s"] is None and zoo.history(zdir) == []
    init = dict(file="x.pt", sha256=first["sha256"], steps=100, frames=200, wall_s=12.5,
                prefill=16, optimizer="fresh", replay="fresh")
    save_checkpoint(tmp_path / "b" / "checkpoint.pt", v,
                    dict(base, steps=300, frames=600, init=init), curve,
                    trainer=dict(updates=20, wall=40.0, cpu_s=3600.0))
    second = zoo.add(tmp_path / "b", seeds=[20, 21], zoo_dir=zdir, episode_frames=16)
    assert second["init"]["frames"] == 200 and second["init"]["sha256"] == first["sha256"]
    assert second["cpu_s"] == 3600.0
    assert [e["sha256"] for e in zoo.entries(zdir)] == [second["sha256"]]
    (h,) = zoo.history(zdir)
    assert h["sha256"] == first["sha256"] and h["replaced_by"] == second["sha256"]
    assert h["frames"] == 200 and h["clean_score"] == first["clean_score"]
    from arb4wm.cli import main

    monkeypatch.setattr(zoo, "ZOO_DIR", zdir)
    capsys.readouterr()
    assert main(["zoo"]) == 0
    out = capsys.readouterr().out
    assert "| from 200 frames | 1.00 |" in out
    assert f"replaced by an upgrade (not shipped): r2dreamer@{TASK} at 200 frames" in out
