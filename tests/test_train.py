"""Trainer, replay and checkpoints: smoke runs, save/load, resume, bad files."""
from __future__ import annotations

import dataclasses
import json
import os
from types import SimpleNamespace

import numpy as np
import pytest
import torch

import arb4wm
from arb4wm.agents import AGENTS, get_preset, make_agent
from arb4wm.io import load_victim
from arb4wm.train import (CheckpointError, ReplayBuffer, load_checkpoint, save_checkpoint,
                          train)

TASK = "dmc/cartpole-balance"
# the tiny architecture, narrower, with a small batch, the envs in this process (no worker
# start-up per pool) and the shadowless look (a third of the frame cost), so a smoke run takes
# seconds
SMALL = dict(batch=2, seq_len=8, imag_starts=8, horizon=5, envs=2, deter=64, hidden=32, units=32)
SMOKE = dict(episode_frames=40, eval_frames=10, eval_episodes=1, prefill=16, eval_every=40,
             train_ratio=8, overrides=SMALL, progress=False, workers=0, render="flat")
ZOO_LOOK = {k: v for k, v in SMOKE.items() if k != "render"}  # the task's zoo look


def test_replay_sequences_respect_episode_starts():
    rb = ReplayBuffer(streams=2, capacity=20, action_dim=1)
    for t in range(15):  # 10-step episodes: starts at t = 0 and t = 10
        obs = np.full((2, 3, 64, 64), t, np.uint8)
        rb.add(obs, np.zeros((2, 1)), np.full(2, t), np.full(2, t % 10 == 0), np.zeros(2, bool))
    assert len(rb) == 20  # ring buffer of 10 per stream
    rng = np.random.default_rng(0)
    for _ in range(20):
        b = rb.sample(4, 4, rng)
        steps = b["obs"][:, :, 0, 0, 0].astype(int)  # (B, T) the step index written
        assert (np.diff(steps, axis=1) == 1).all(), "sequences are contiguous in time"
        assert steps.min() >= 5, "never reads overwritten steps"
        assert b["is_first"][:, 0].all()
        assert (b["is_first"][:, 1:] == (steps[:, 1:] % 10 == 0)).all()


@pytest.mark.parametrize("agent_name", AGENTS)
@pytest.mark.slow
def test_training_smoke_run(agent_name, tmp_path):
    ck = train(agent_name, TASK, steps=120, out=tmp_path / "run", **SMOKE)
    assert ck.config["steps"] == 120 and ck.config["agent"] == agent_name
    assert ck.curve and ck.curve[-1]["updates"] > 0
    assert all(np.isfinite(r["score"]) for r in ck.curve)
    lines = [json.loads(x) for x in (tmp_path / "run" / "metrics.jsonl").read_text().splitlines()]
    assert [r["step"] for r in lines if r["kind"] == "eval"] == [r["step"] for r in ck.curve]
    # every finished collection episode: each env's return, as the replay holds its rewards
    eps = [r for r in lines if r["kind"] == "episode"]
    assert [r["step"] for r in eps] == [40, 80, 120]  # 20 agent steps x 2 envs each
    z = np.load(tmp_path / "run" / "replay.npz")
    for k, r in enumerate(eps):  # episode k fills replay rows 21k..21k+20 (20 steps + its end)
        rewards = z["reward"][:, 21 * k + 1: 21 * (k + 1)].sum(1)  # reward arrives a step late
        if k < 2:
            np.testing.assert_allclose(r["returns"], rewards, atol=1e-3)
        else:  # the run stops at its last step, before the final frame reaches the replay
            assert (0 < np.asarray(r["returns"]) - rewards).all()
            assert (np.asarray(r["returns"]) - rewards <= 2).all()  # one step: 2 frames, <= 1 each
        assert len(r["scores"]) == 2
    # the same episodes, summarised: the prefill (16 steps) ended none of them
    rows = arb4wm.train.early_learning(tmp_path / "run", window=4)
    assert [(r["phase"], r["episodes"]) for r in rows] == [("learning", 4), ("learning", 2)]
    rets = [x for r in eps for x in r["returns"]]
    assert rows[0]["mean_return"] == pytest.approx(np.mean(rets[:4]))
    assert rows[1]["first_step"] == rows[1]["last_step"] == 120


def test_early_learning_splits_the_prefill_from_the_windows(tmp_path, capsys):
    from arb4wm.train import early_learning

    log = tmp_path / "metrics.jsonl"
    recs = [dict(kind="episode", step=s, returns=[s, s + 1.0], scores=[0.0, float(s > 1500)])
            for s in (500, 1000, 1500, 2000, 2500)]
    recs.insert(2, dict(kind="eval", step=1000, score=0.0))
    log.write_text("".join(json.dumps(r) + "\n" for r in recs) + '{"kind": "epi')  # torn
    rows = early_learning(tmp_path, window=3, prefill=1000)
    assert [(r["phase"], r["first_step"], r["last_step"], r["episodes"]) for r in rows] == [
        ("prefill", 500, 1000, 4), ("learning", 1500, 2000, 3), ("learning", 2000, 2500, 3)]
    assert rows[0]["mean_return"] == pytest.approx(750.5)
    assert [r["successes"] for r in rows] == [0, 0, 2]
    assert rows[2]["mean_score"] == pytest.approx(2 / 3)
    # tools/early_learning.py prints those rows
    import importlib.util
    from pathlib import Path

    path = Path(__file__).resolve().parent.parent / "tools" / "early_learning.py"
    spec = importlib.util.spec_from_file_location("early_learning_tool", path)
    tool = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(tool)
    assert tool.main([str(tmp_path), "--window", "3", "--prefill", "1000"]) == 0
    out = capsys.readouterr().out.splitlines()
    assert out[-3].split() == ["prefill", "500-1000", "4", "750.5", "0.000", "0"]
    assert out[-1].split()[:3] == ["learning", "2000-2500", "3"]
    with pytest.raises(ValueError, match="window 0"):
        early_learning(tmp_path, window=0, prefill=1000)
    with pytest.raises(ValueError, match="no checkpoint.pt"):
        early_learning(tmp_path)
    with pytest.raises(ValueError, match="no training episodes"):
        log.write_text(json.dumps(dict(kind="eval", step=0, score=0.0)) + "\n")
        early_learning(tmp_path, prefill=10)


@pytest.mark.slow
def test_default_threads_beside_a_busy_core_warn_and_an_explicit_count_does_not(
        tmp_path, monkeypatch):
    """The machine's reading is injected (the decision is tested, not this machine's load: a
    fresh-clone CI run once failed here on a machine busier than the test's own spinner)."""
    import os
    import warnings

    import arb4wm.bench as bench
    from arb4wm.cli import main

    monkeypatch.setattr(os, "cpu_count", lambda: 2)
    # the SMOKE run through the command line (the warning names a command-line flag)
    args = ["train", "--agent", "r2dreamer", "--task", TASK, "--steps", "8", "--prefill", "8",
            "--episode-frames", "40", "--eval-frames", "10", "--eval-episodes", "1",
            "--eval-every", "40", "--train-ratio", "8", "--device", "cpu"]
    args += [x for k, v in SMALL.items() for x in ("--set", f"{k}={v}")]
    before = torch.get_num_threads()
    try:
        monkeypatch.setattr(bench, "busy_cores", lambda seconds=1.0: 1.0)
        with pytest.warns(UserWarning, match=r"cores busy .* pass --threads 1"):
            assert main(args + ["--out", str(tmp_path / "a")]) == 0
        monkeypatch.setattr(bench, "busy_cores", lambda seconds=1.0: 2.0)  # both cores busy
        with warnings.catch_warnings():
            warnings.filterwarnings("error", message=".*cores busy.*")
            assert main(args + ["--out", str(tmp_path / "b"), "--threads", "1"]) == 0
    finally:
        torch.set_num_threads(before)


@pytest.mark.slow
def test_save_load_gives_identical_actions_and_resume_continues(tmp_path):
    out = tmp_path / "run"
    ck = train("r2dreamer", TASK, steps=80, out=out, seed=3, **SMOKE)
    victim = load_victim(out / "checkpoint.pt", device="cpu")
    assert victim.config["task"] == TASK and victim.config["seed"] == 3
    assert victim.config["code_version"].startswith(arb4wm.__version__)
    scores = [arb4wm.train.evaluate_clean(v, TASK, [20, 21], episode_frames=12, workers=0, seed=5)
              for v in (ck.agent, victim)]
    np.testing.assert_array_equal(scores[0], scores[1])
    image = torch.rand(3, 3, 64, 64)
    a = [v.observe(image, v.initial_state(3), True, generator=torch.Generator().manual_seed(1))[0]
         for v in (ck.agent, victim)]
    torch.testing.assert_close(a[0].action, a[1].action, rtol=0, atol=0)

    curve_before = list(ck.curve)
    ck2 = train("r2dreamer", TASK, steps=160, out=out, seed=3, resume=True, **SMOKE)
    assert ck2.config["steps"] == 160
    assert ck2.curve[: len(curve_before)] == curve_before, "resume continues the same curve"
    assert ck2.curve[-1]["step"] == 160 and ck2.curve[-1]["updates"] > curve_before[-1]["updates"]
    assert ck2.trainer["episodes"] > ck.trainer["episodes"]
    # the prefill is the run's: recorded, and kept by a resume that does not give one (the
    # preset's 1000 would otherwise be recorded, and acted on by a run still in its prefill)
    assert ck.config["prefill"] == ck2.config["prefill"] == SMOKE["prefill"] == 16
    rest = {k: v for k, v in SMOKE.items() if k != "prefill"}
    ck3 = train("r2dreamer", TASK, steps=200, out=out, seed=3, resume=True, **rest)
    assert ck3.config["prefill"] == 16 and ck3.trainer["updates"] > ck2.trainer["updates"]
    # starting a new run over an existing one without --resume is refused
    with pytest.raises(CheckpointError, match="--resume"):
        train("r2dreamer", TASK, steps=10, out=out, **SMOKE)


def test_a_tree_made_by_git_archive_records_its_commit(tmp_path):
    """Zoo victims are trained from frozen ``git archive`` trees, which have no ``.git``."""
    import subprocess
    import sys
    from pathlib import Path
    root = Path(arb4wm.__file__).parent.parent
    git = lambda *a, **kw: subprocess.run(["git", *a], cwd=root, check=True, capture_output=True,  # noqa: E731
                                          **kw).stdout
    if not (root / ".git").exists():
        pytest.skip("not a git checkout")
    head = git("rev-parse", "HEAD", text=True).strip()
    tar = git("archive", "HEAD", "arb4wm", ":(exclude)arb4wm/zoo/*.pt")
    subprocess.run(["tar", "-x", "-C", str(tmp_path)], input=tar, check=True)
    out = subprocess.run([sys.executable, "-c", "import arb4wm.train as t; print(t.code_version())"],
                         cwd=tmp_path, env={**os.environ, "PYTHONPATH": str(tmp_path)},
                         check=True, capture_output=True, text=True).stdout.strip()
    version, _, commit = out.partition("+")
    assert version == arb4wm.__version__ and len(commit) >= 7 and head.startswith(commit), out


def test_a_resumed_run_keeps_the_episodes_its_checkpoint_holds_once(tmp_path):
    """reconcile_log: training episodes that ended by the checkpoint's step stay (once each),
    those a killed run logged after it go (the resumed run plays them again)."""
    from arb4wm.train import reconcile_log

    log = tmp_path / "metrics.jsonl"
    recs = [dict(kind="episode", step=s, returns=[1.0], scores=[0.1]) for s in (40, 80, 80, 120)]
    recs.append(dict(kind="loss", step=60, updates=5))
    log.write_text("".join(json.dumps(r) + "\n" for r in recs) + '{"kind": "epis')  # torn
    curve = [dict(kind="eval", step=80, score=0.5)]
    reconcile_log(log, curve, updates=5, retuned=[], steps=80)
    kept = [json.loads(x) for x in log.read_text().splitlines()]
    assert [(r["kind"], r["step"]) for r in kept] == [
        ("episode", 40), ("loss", 60), ("episode", 80), ("eval", 80)]


@pytest.mark.slow
def test_best_checkpoint_holds_the_best_evaluation(tmp_path):
    out = tmp_path / "run"
    ck = train("r2dreamer", TASK, steps=160, out=out, seed=1, keep_candidates=2, **SMOKE)
    scores = [r["score"] for r in ck.curve]
    # each evaluation logs its episodes' raw returns beside their scores (DMC: return / frames)
    for r in ck.curve:
        np.testing.assert_allclose(np.array(r["returns"]) / 10, r["scores"], atol=1e-3)
        # and the run's pauses so far, for a victim exported from weights without trainer state
        assert r["paused"] >= 0.0, r
    best = load_checkpoint(out / "best.pt", device="cpu")
    sel = best.config["selected"]
    # ranked by score, then mean raw return, then the later step
    rank = lambda r: (r["score"], round(float(np.mean(r["returns"])), 3), r["step"])  # noqa: E731
    top = max(range(len(scores)), key=lambda i: rank(ck.curve[i]))
    assert sel["score"] == scores[top] and sel["step"] == ck.curve[top]["step"]
    assert sel["return"] == pytest.approx(np.mean(ck.curve[top]["returns"]), abs=1e-3)
    assert best.config["steps"] == sel["step"] and best.curve == ck.curve[: top + 1]
    assert best.optimizer is None and sel["eval_seeds"] == [50]
    # the weights are those that scored it: re-evaluating gives the same score
    again = arb4wm.train.evaluate_clean(best.agent, TASK, [50], episode_frames=10, seed=1)
    assert float(again.mean()) == pytest.approx(sel["score"])
    # candidates/: the keep_candidates=2 best evaluations by the same rank, each holding
    # the weights that scored it
    ranked = sorted(ck.curve, key=rank, reverse=True)[:2]
    held = arb4wm.train.candidate_scores(out / "candidates")
    assert sorted(held.values(), key=lambda v: v[1]) == sorted(
        [(r["score"], r["step"]) for r in ranked], key=lambda v: v[1])
    for path, (score, _) in held.items():
        cand = load_checkpoint(path, device="cpu")
        assert cand.optimizer is None and cand.config["selected"]["by"] == "periodic evaluation"
        again = arb4wm.train.evaluate_clean(cand.agent, TASK, [50], episode_frames=10, seed=1)
        assert float(again.mean()) == pytest.approx(score)


def test_keep_candidate_holds_the_k_best_and_replaces_a_rerun_step(tmp_path):
    from arb4wm.train import candidate_scores, keep_candidate, selected_return

    v = make_agent("dreamer", dataclasses.replace(get_preset("tiny"), **SMALL), TASK,
                   device="cpu")

    loadable = dict(agent="dreamer", task=TASK, action_dim=v.action_dim, preset="custom",
                    preset_values=v.preset.to_dict())  # what save_checkpoint requires

    def offer(step, score, ret=None):
        sel = dict(step=step, score=score, **({} if ret is None else {"return": ret}))
        return keep_candidate(tmp_path, v, dict(loadable, steps=step, selected=sel), [], keep=2)

    kept = [offer(s, x) for s, x in ((0, 0.2), (10, 0.5), (20, 0.5), (30, 0.1), (40, 0.9))]
    assert kept == [True, True, True, False, True]  # 0.5 at 20 displaced 0.2; 0.1 never entered
    assert sorted(candidate_scores(tmp_path).values()) == [(0.5, 20), (0.9, 40)]  # tie: later
    assert sorted(p.name for p in tmp_path.iterdir()) == ["step-0000020.pt", "step-0000040.pt"]
    assert offer(40, 0.3) and sorted(candidate_scores(tmp_path).values()) == [(0.3, 40), (0.5, 20)]
    # more files than kept (a resume with a smaller K): pruned even when the new one is not kept,
    # and a re-evaluated step that no longer qualifies goes
    cfg = dict(loadable, steps=40, selected=dict(step=40, score=0.0))
    assert not keep_candidate(tmp_path, v, cfg, [], keep=1)
    assert [p.name for p in tmp_path.iterdir()] == ["step-0000020.pt"]
    # equal scores (MetaWorld's long run of 0 successes): the higher mean return ranks first,
    # whatever the step; one without a return ranks below one with it
    for p in tmp_path.iterdir():
        p.unlink()
    kept = [offer(s, 0.0, r) for s, r in
            ((0, 900.0), (10, 2400.0), (20, 1500.0), (30, 1000.0), (40, None))]
    assert kept == [True, True, True, False, False]  # 1000 at 30: later, but nearer nothing
    assert sorted(candidate_scores(tmp_path).values()) == [(0.0, 10), (0.0, 20)]
    # weights saved before selections recorded a return: the one their evaluation logged
    old = dict(loadable, steps=50, selected=dict(step=50, score=0.0))
    save_checkpoint(tmp_path / "step-0000050.pt", v, old,
                    [dict(kind="eval", step=50, score=0.0, returns=[3000.0, 2000.0])])
    assert selected_return(old["selected"], [dict(kind="eval", step=50, returns=[3.0, 2.0])]) == 2.5
    assert selected_return(old["selected"], []) is None
    assert not offer(60, 0.0, 2000.0)  # below 2500 (step 50) and 2400 (step 10)
    assert sorted(candidate_scores(tmp_path).values()) == [(0.0, 10), (0.0, 50)]


@pytest.mark.slow
def test_a_fresh_run_drops_candidates_an_earlier_unsaved_run_left(tmp_path):
    out = tmp_path / "run"
    stale = out / "candidates" / "step-0000999.pt"
    v = make_agent("dreamer", dataclasses.replace(get_preset("tiny"), **SMALL), TASK, device="cpu")
    save_checkpoint(stale, v, dict(agent="dreamer", task=TASK, action_dim=v.action_dim,
                                   preset="custom", preset_values=v.preset.to_dict(),
                                   selected=dict(step=999, score=2.0)), [])
    train("r2dreamer", TASK, steps=40, out=out, seed=1, keep_candidates=3, **SMOKE)
    held = arb4wm.train.candidate_scores(out / "candidates")
    assert not stale.exists() and held and all(step <= 40 for _, step in held.values())


def test_resume_with_another_task_or_agent_names_the_field(tmp_path):
    out = tmp_path / "run"
    agent = make_agent("dreamer", "tiny", TASK, device="cpu")
    cfg = dict(agent="dreamer", preset="tiny", preset_values=agent.preset.to_dict(), task=TASK,
               action_dim=1, seed=0, steps=0)
    save_checkpoint(out / "checkpoint.pt", agent, cfg, [], None,
                    dict(env_steps=0, updates=0, episodes=0, wall=0.0, next_eval=0))
    with pytest.raises(CheckpointError, match="task='dmc/cartpole-balance'.*task='dmc/reacher-easy'"):
        train("dreamer", "dmc/reacher-easy", steps=10, out=out, resume=True, **SMOKE)
    with pytest.raises(CheckpointError, match="agent='dreamer'.*agent='infonce'"):
        train("infonce", TASK, steps=10, out=out, resume=True, **SMOKE)


def test_corrupt_checkpoints_are_reported_and_nothing_is_overwritten(tmp_path):
    agent = make_agent("r2dreamer", "tiny", TASK, device="cpu")
    cfg = dict(agent="r2dreamer", preset="tiny", preset_values=agent.preset.to_dict(), task=TASK,
               action_dim=1, seed=0, steps=0)
    good = tmp_path / "good.pt"
    save_checkpoint(good, agent, cfg, [])
    raw = good.read_bytes()
    bad = tmp_path / "bad.pt"
    bad.write_bytes(raw[: len(raw) // 2])
    with pytest.raises(CheckpointError, match="bad.pt.*corrupt or truncated"):
        load_checkpoint(bad)
    assert bad.read_bytes() == raw[: len(raw) // 2] and good.read_bytes() == raw
    junk = tmp_path / "junk.pt"
    torch.save({"hello": 1}, junk)
    with pytest.raises(CheckpointError, match="junk.pt is not an arb4wm checkpoint"):
        load_checkpoint(junk)
    with pytest.raises(CheckpointError, match="missing.pt does not exist"):
        load_checkpoint(tmp_path / "missing.pt")
    # a config whose action dimension disagrees with the weights
    wrong = dict(cfg, action_dim=3)
    save_checkpoint(tmp_path / "wrong.pt", agent, wrong, [])
    with pytest.raises(CheckpointError, match=r"wrong.pt does not match its config \(agent=r2dreamer, "
                       r"action_dim=3.*actor.* in the file"):
        load_checkpoint(tmp_path / "wrong.pt")
    # a resumed run on a corrupt checkpoint fails without touching it
    run = tmp_path / "run"
    run.mkdir()
    (run / "checkpoint.pt").write_bytes(raw[:100])
    with pytest.raises(CheckpointError, match="corrupt"):
        train("r2dreamer", TASK, steps=10, out=run, resume=True, **SMOKE)
    assert (run / "checkpoint.pt").read_bytes() == raw[:100]
    assert sorted(p.name for p in run.iterdir()) == [".lock", "checkpoint.pt"]  # the run's hold


def test_killed_save_leaves_the_previous_checkpoint(tmp_path, monkeypatch):
    agent = make_agent("r2dreamer", "tiny", TASK, device="cpu")
    cfg = dict(agent="r2dreamer", preset="tiny", preset_values=agent.preset.to_dict(), task=TASK,
               action_dim=1, seed=0, steps=0)
    path = tmp_path / "ck.pt"
    save_checkpoint(path, agent, cfg, [{"step": 1}])
    before = path.read_bytes()

    def dying_save(obj, f):
        open(f, "wb").write(b"partial")
        raise KeyboardInterrupt

    monkeypatch.setattr(torch, "save", dying_save)
    with pytest.raises(KeyboardInterrupt):
        save_checkpoint(path, agent, dict(cfg, steps=99), [{"step": 2}])
    assert path.read_bytes() == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["ck.pt"], "no temporary file left"
    assert load_checkpoint(path).curve == [{"step": 1}]


def test_resume_keeps_the_runs_preset_values_and_rejects_changes(tmp_path):
    out = tmp_path / "run"
    p = dataclasses.replace(get_preset("tiny"), lr=1e-3, cnn_depth=4)
    agent = make_agent("dreamer", p, TASK, device="cpu")
    cfg = dict(agent="dreamer", preset="tiny", preset_values=p.to_dict(), task=TASK,
               action_dim=1, seed=0, steps=0)
    save_checkpoint(out / "checkpoint.pt", agent, cfg, [], None,
                    dict(env_steps=0, updates=0, episodes=0, wall=0.0, next_eval=0))
    with pytest.raises(CheckpointError, match=r"started with lr=0.001; --resume cannot change"):
        train("dreamer", TASK, steps=10, out=out, resume=True,
              **dict(ZOO_LOOK, overrides={"lr": "3e-4"}))


@pytest.mark.slow
def test_retune_changes_the_learning_rate_of_a_resumed_run_and_records_it(tmp_path):
    out = tmp_path / "run"
    train("r2dreamer", TASK, steps=40, out=out, **SMOKE)
    with pytest.raises(ValueError, match=r"\['discount'\]: only lr, entropy"):
        train("r2dreamer", TASK, steps=80, out=out, resume=True, retune={"discount": 0.9}, **SMOKE)
    for bad, msg in (({"lr": 0}, "lr=0.0: expected a number > 0"), ({"entropy": -1}, "entropy.*>= 0"),
                     ({"lr": True}, "expected a number")):
        with pytest.raises(ValueError, match=msg):
            train("r2dreamer", TASK, steps=80, out=out, resume=True, retune=bad, **SMOKE)
    with pytest.raises(ValueError, match="does not exist"):
        train("r2dreamer", TASK, steps=80, out=tmp_path / "none", resume=True,
              retune={"lr": 1e-4}, **SMOKE)
    with pytest.raises(ValueError, match="pass --resume"):
        train("r2dreamer", TASK, steps=80, out=tmp_path / "new", retune={"lr": 1e-4}, **SMOKE)
    ck = train("r2dreamer", TASK, steps=80, out=out, resume=True, retune={"lr": "1e-4"}, **SMOKE)
    assert ck.config["preset_values"]["lr"] == 1e-4
    assert ck.config["retuned"] == [dict(step=40, updates=ck.curve[1]["updates"], field="lr",
                                         old=get_preset("tiny").lr, new=1e-4)]
    assert all(g["lr"] == 1e-4 for g in ck.optimizer["param_groups"])
    logged = [json.loads(x) for x in (out / "metrics.jsonl").read_text().splitlines()]
    assert [r["field"] for r in logged if r["kind"] == "retune"] == ["lr"]
    # a later resume without --retune keeps the retuned value and the record
    ck = train("r2dreamer", TASK, steps=100, out=out, resume=True, **SMOKE)
    assert ck.config["preset_values"]["lr"] == 1e-4 and len(ck.config["retuned"]) == 1


@pytest.mark.slow
def test_scheduled_lr_decay_applies_once_is_recorded_and_survives_resume(tmp_path):
    with pytest.raises(ValueError, match="lr_decay_to > 0"):
        dataclasses.replace(get_preset("tiny"), lr_decay_at=10, lr_decay_to=0.0)
    assert get_preset("paper").lr_decay_at == 0
    sched = dict(SMOKE, overrides={**SMALL, "lr": 6e-4, "lr_decay_at": 20, "lr_decay_to": 2e-4})
    lrs = lambda ck: {g["lr"] for g in ck.optimizer["param_groups"]}  # noqa: E731
    out = tmp_path / "run"
    ck = train("r2dreamer", TASK, steps=24, out=out, **sched)  # stops before the decay point
    assert 0 < ck.trainer["updates"] < 20 and lrs(ck) == {6e-4} and ck.config["retuned"] == []
    ck = train("r2dreamer", TASK, steps=48, out=out, resume=True, **SMOKE)  # passes it
    assert ck.trainer["updates"] > 20
    assert [(r["updates"], r["old"], r["new"], r["by"]) for r in ck.config["retuned"]] == \
        [(20, 6e-4, 2e-4, "lr_decay_at")]
    assert lrs(ck) == {2e-4}
    # a retune of another field keeps the decayed lr; an lr retune records the lr in force
    ck = train("r2dreamer", TASK, steps=56, out=out, resume=True, retune={"entropy": 1e-3}, **SMOKE)
    assert lrs(ck) == {2e-4}
    ck = train("r2dreamer", TASK, steps=64, out=out, resume=True, retune={"lr": 6e-4}, **SMOKE)
    assert [(r["field"], r["old"], r["new"]) for r in ck.config["retuned"]] == \
        [("lr", 6e-4, 2e-4), ("entropy", 3e-4, 1e-3), ("lr", 2e-4, 6e-4)]
    assert lrs(ck) == {6e-4}
    logged = [json.loads(x) for x in (out / "metrics.jsonl").read_text().splitlines()]
    assert [r.get("by") for r in logged if r["kind"] == "retune"] == ["lr_decay_at", None, None]
    # a hand retune before the decay point wins over the schedule
    out2 = tmp_path / "run2"
    train("r2dreamer", TASK, steps=24, out=out2, **sched)
    ck = train("r2dreamer", TASK, steps=48, out=out2, resume=True, retune={"lr": 1e-4}, **SMOKE)
    assert ck.trainer["updates"] > 20 and lrs(ck) == {1e-4}
    assert [r.get("by") for r in ck.config["retuned"]] == [None]


def _endless_tiny_run(out, eval_episodes: int, eval_frames: int) -> list:
    """The command line of a tiny training that runs until stopped (its one evaluation: step 0)."""
    import sys

    return [sys.executable, "-m", "arb4wm.cli", "train", "--agent", "dreamer", "--task", TASK,
            "--steps", "100000", "--out", str(out), "--episode-frames", "40", "--prefill", "16",
            "--eval-every", "100000", "--eval-episodes", str(eval_episodes),
            "--eval-frames", str(eval_frames), "--train-ratio", "2", "--threads", "1",
            "--set", "batch=2", "--set", "seq_len=4", "--set", "deter=64", "--set", "hidden=32",
            "--set", "units=32"]


@pytest.mark.slow
def test_sigterm_saves_the_progress_and_a_training_time_without_the_pauses(tmp_path):
    # a run paused with kill -STOP (as the zoo's runs are, to free the cores for the tests)
    # used to count the pause as training time
    import signal
    import subprocess
    import time

    out = tmp_path / "run"
    t0 = time.time()
    proc = subprocess.Popen(_endless_tiny_run(out, 1, 10), stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
    deadline = time.time() + 240
    while time.time() < deadline and not (out / "metrics.jsonl").exists():
        time.sleep(0.5)
    time.sleep(4)  # some steps and updates past the first evaluation
    proc.send_signal(signal.SIGSTOP)
    time.sleep(10)
    proc.send_signal(signal.SIGCONT)
    time.sleep(4)
    proc.send_signal(signal.SIGTERM)
    _, err = proc.communicate(timeout=120)
    elapsed = time.time() - t0
    assert proc.returncode == 130, err
    assert "progress saved" in err
    ck = load_checkpoint(out / "checkpoint.pt", device="cpu")
    assert ck.trainer["env_steps"] > 0 and ck.config["preset_values"]["deter"] == 64
    # all of the 10 s stop but a tick (0.5 s) is paused, and the training time leaves it out
    assert 9 <= ck.trainer["paused"] <= elapsed - ck.trainer["wall"], ck.trainer


@pytest.mark.slow
def test_ctrl_c_during_an_evaluation_saves_the_progress(tmp_path):
    # Ctrl-C in a terminal signals the trainer's whole process group, its env pool workers
    # included; stopped inside a periodic evaluation, the trainer used to crash with "closed its
    # pipe" and lose everything since its last save. Now it finishes that evaluation and saves.
    import os
    import signal
    import subprocess
    import time

    import psutil

    out = tmp_path / "run"
    proc = subprocess.Popen(_endless_tiny_run(out, 2, 400), stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, start_new_session=True)
    trainer = psutil.Process(proc.pid)
    collecting = min(2, os.cpu_count() or 1)  # the pool's workers: one per env, at most cores
    deadline = time.time() + 240
    # the first evaluation (step 0) runs beside the collection workers: wait for its workers
    while (time.time() < deadline and len(trainer.children()) <= collecting
           and proc.poll() is None):
        time.sleep(0.1)
    assert len(trainer.children()) > collecting, "the first evaluation's workers never started"
    time.sleep(1.0)
    os.killpg(proc.pid, signal.SIGINT)
    _, err = proc.communicate(timeout=180)
    assert proc.returncode == 130, err
    assert "progress saved" in err
    ck = load_checkpoint(out / "checkpoint.pt", device="cpu")
    assert [r["step"] for r in ck.curve] == [0]  # the evaluation it was in, finished and logged


@pytest.mark.slow
def test_a_corrupt_replay_buffer_is_named_on_resume_and_left_alone(tmp_path):
    out = tmp_path / "run"
    train("r2dreamer", TASK, steps=24, out=out, **SMOKE)
    (out / "replay.npz").write_bytes(b"junk")
    with pytest.raises(CheckpointError, match=r"replay.npz: cannot read the replay buffer"):
        train("r2dreamer", TASK, steps=48, out=out, resume=True, **SMOKE)
    assert (out / "replay.npz").read_bytes() == b"junk"


def test_train_names_a_bad_agent_preset_or_task_and_creates_nothing(tmp_path):
    out = tmp_path / "run"
    cases = ((dict(agent_name="dreamerx"), r"unknown agent 'dreamerx'; valid agents: dreamer, r2"),
             (dict(preset="huge"), r"unknown preset 'huge'; valid presets: paper, tiny"),
             (dict(task_id="dmc/nope"), r"unknown task id 'dmc/nope'; valid task ids: .*cartpole"),
             (dict(keep_candidates=-1), r"keep_candidates=-1: expected an integer >= 0"))
    for kwargs, msg in cases:
        args = dict(dict(agent_name="r2dreamer", task_id=TASK), **kwargs)
        with pytest.raises(ValueError, match=msg):
            train(args.pop("agent_name"), args.pop("task_id"), steps=10, out=out, **args,
                  **{k: v for k, v in SMOKE.items() if k != "overrides"})
    assert not out.exists()


@pytest.mark.slow
def test_reacher_targets_tool_maps_replayed_episodes_to_their_seeds(tmp_path):
    # tools/reacher_targets.py recomputes each replayed episode's target from the seed it infers:
    # that seed must draw the episode's recorded first frame (a neighbour's must not), and the
    # recorded actions from it must give back the recorded rewards
    import importlib.util
    from pathlib import Path

    path = Path(__file__).resolve().parent.parent / "tools" / "reacher_targets.py"
    spec = importlib.util.spec_from_file_location("reacher_targets", path)
    tool = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(tool)
    task, frames = "dmc/reacher-easy", 40
    out = tmp_path / "run"
    train("r2dreamer", task, steps=100, out=out, **dict(ZOO_LOOK, episode_frames=frames))
    with np.load(out / "replay.npz") as z:
        reward, first, action, obs = z["reward"], z["is_first"], z["action"], z["obs"]
    eps = tool.episode_slices(reward, first)
    assert [e[0] for e in eps] == list(range(1000, 1000 + len(eps))) and len(eps) >= 4
    env = arb4wm.make_env(task, seed=1000, episode_frames=frames)
    for seed, i, a, b in eps:
        # the first frame shows the seed's target and arm: its own seed draws it, a neighbour's not
        np.testing.assert_array_equal(env.reset(seed=seed + 1), env.reset(seed=seed + 1))
        assert not np.array_equal(env.reset(seed=seed + 1), obs[i, a])
        np.testing.assert_array_equal(env.reset(seed=seed), obs[i, a])
        got = [env.step(action[i, t])[1] for t in range(a, b - 1)]  # and the actions its rewards
        np.testing.assert_allclose(got, reward[i, a + 1:b], rtol=0, atol=1e-6)
        assert 0.05 <= tool.target_distance(env, seed) <= 0.2
    assert [r for _, r in tool.episodes(out)] == pytest.approx(
        [float(reward[i, a:b].sum()) for _, i, a, b in eps])


@pytest.mark.slow
def test_periodic_evaluation_seeds_are_apart_from_reported_and_validation_seeds(tmp_path):
    from arb4wm.zoo import EVAL_SEEDS, VALIDATION_SEEDS

    ck = train("dreamer", TASK, steps=40, out=tmp_path / "run", **dict(SMOKE, eval_episodes=3))
    seeds = [s for r in ck.curve for s in range(arb4wm.train.EVAL_SEED_BASE,
                                                 arb4wm.train.EVAL_SEED_BASE + len(r["scores"]))]
    best = load_checkpoint(tmp_path / "run" / "best.pt", device="cpu").config["selected"]
    assert best["eval_seeds"] == [50, 51, 52]
    assert not set(seeds) & (set(EVAL_SEEDS) | set(VALIDATION_SEEDS))


@pytest.mark.slow
def test_training_records_its_render_look_and_resume_keeps_it(tmp_path):
    out = tmp_path / "run"
    ck = train("r2dreamer", TASK, steps=40, out=out, render="shadow512", **ZOO_LOOK)
    assert ck.config["render"] == "shadow512" and ck.agent.render == "shadow512"
    assert load_victim(out / "best.pt", device="cpu").render == "shadow512"
    with pytest.raises(CheckpointError, match="render='shadow512'.*render='default'"):
        train("r2dreamer", TASK, steps=80, out=out, resume=True, render="default", **ZOO_LOOK)
    # the zoo's look for a task is the default where the zoo records none (cartpole-balance)
    ck = train("r2dreamer", TASK, steps=40, out=tmp_path / "zoo-look", **ZOO_LOOK)
    assert ck.config["render"] == "default"
    with pytest.raises(ValueError, match="unknown render look 'shiny'; valid: default"):
        train("r2dreamer", TASK, steps=40, out=tmp_path / "bad", render="shiny", **ZOO_LOOK)


def _decode_probe():
    import importlib.util
    from pathlib import Path

    path = Path(__file__).resolve().parent.parent / "tools" / "decode_probe.py"
    spec = importlib.util.spec_from_file_location("decode_probe", path)
    tool = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(tool)
    return tool


def test_decode_probe_scores_a_reconstruction_by_how_much_of_the_object_it_keeps():
    """tools/decode_probe.py's measure (docs/zoo.md, "Does Dreamer's decoder draw the object?"):
    1 for a reconstruction that is the frame, 0 for one without the object, in between for a
    faint one; the object's share of the squared error; None when no pixel shows it."""
    tool = _decode_probe()
    without = np.full((3, 8, 8), 0.5)
    shown = without.copy()
    shown[0, 2:4, 2:4] = 1.0  # a 4-pixel red object
    assert tool.object_scores(shown, shown, without)["kept"] == pytest.approx(1.0)
    gone = tool.object_scores(without, shown, without)
    assert gone["kept"] == pytest.approx(0.0) and gone["pixels"] == 4
    assert gone["share"] == pytest.approx(1.0) and gone["error_elsewhere"] == 0.0
    faint = without.copy()
    faint[0, 2:4, 2:4] = 0.75
    faint[1, 5, 5] = 0.6  # an error elsewhere
    sc = tool.object_scores(faint, shown, without)
    assert sc["kept"] == pytest.approx(0.5)
    assert sc["error_elsewhere"] == pytest.approx(0.1 / 3 / 60)
    assert sc["share"] == pytest.approx(4 * 0.25 ** 2 / (4 * 0.25 ** 2 + 0.1 ** 2))
    assert tool.object_scores(without, without, without) is None


def test_decode_probe_hides_one_element_and_leaves_the_env_as_it_was():
    from arb4wm import zoo
    from arb4wm.envs import make_env

    tool = _decode_probe()
    task = "dmc/ball-in-cup-catch"
    env = make_env(task, seed=60, render=zoo.render_look(task))
    try:
        shown = env.reset(60)
        without = tool.hidden_frame(env, "geom:ball")
        changed = int((np.abs(shown.astype(int) - without.astype(int)).max(0) > 20).sum())
        assert 5 <= changed <= 40, changed  # the ball, a few pixels at 64x64
        assert np.array_equal(np.moveaxis(env._backend.render(), -1, 0), shown)  # restored
        with pytest.raises(SystemExit, match="no geom named 'bal'"):
            tool.hidden_frame(env, "geom:bal")
        with pytest.raises(SystemExit, match="must be site or geom"):
            tool.hidden_frame(env, "body:ball")
    finally:
        env.close()


def test_decode_probe_on_a_shipped_dreamer_and_a_victim_without_a_decoder(capsys):
    """The shipped reacher Dreamer draws its target (about 95 pixels) at step 0 of seed 60;
    an agent with no decoder is refused by name."""
    tool = _decode_probe()
    assert tool.probe("dreamer@dmc/reacher-easy", None, [60], [0]) > 0.3
    assert "geom:target: mean kept" in capsys.readouterr().out
    with pytest.raises(SystemExit, match="r2dreamer run, which has no decoder"):
        tool.probe("r2dreamer@dmc/reacher-easy", None, [60], [0])


def test_decode_probe_ridge_r2_is_scored_on_held_out_seeds():
    """--carried's regression: a position that is a linear function of the feature scores near
    1 on held-out seeds, one unrelated to it at most about 0, and one that never moves NaN."""
    tool = _decode_probe()
    rng = np.random.default_rng(0)
    xs = [rng.normal(size=(50, 6)) for _ in range(5)]
    w = rng.normal(size=6)
    ys = [np.stack([x @ w, rng.normal(size=50), np.full(50, 0.3)], 1) for x in xs]
    r2 = tool.ridge_r2(xs, ys, alpha=1e-3)
    assert r2[0] > 0.99 and r2[1] < 0.05 and np.isnan(r2[2])


def test_decode_probe_random_actions_show_every_victim_the_same_frames():
    """--random-actions: the frames depend on the seed only, not on the victim's policy."""
    from arb4wm import zoo

    tool = _decode_probe()
    frames = []
    for agent in ("dreamer", "r2dreamer"):
        v = zoo.load(agent, "dmc/reacher-easy", device="cpu")
        v.eval()
        frames.append([obs.copy() for _, _, obs, _ in
                       tool.play(v, "dmc/reacher-easy", 60, 4, random_actions=True)])
    assert len(frames[0]) == 4
    assert all(np.array_equal(a, b) for a, b in zip(*frames))
    assert not np.array_equal(frames[0][0], frames[0][3])  # the arm moved


def test_reach_probe_std_reads_the_actors_spread_on_the_episodes_decode_probe_plays(
        monkeypatch, capsys, tmp_path):
    """tools/reach_probe.py std (docs/zoo.md, "Its policy mean hardly catches"): the actor's
    std and mean at each policy-mean step of ``decode_probe.play``, and the averages printed;
    a checkpoint trained at another look than the zoo's is refused by name."""
    import importlib
    from pathlib import Path

    from arb4wm import zoo

    monkeypatch.syspath_prepend(str(Path(__file__).resolve().parent.parent / "tools"))
    tool = importlib.import_module("reach_probe")
    task = "dmc/reacher-easy"
    v = zoo.load("dreamer", task, device="cpu")
    v.eval()
    stds, means = tool.spread(v, task, [60, 61], 3)
    want_std, want_mean = [], []
    for seed in (60, 61):  # the policy mean acts: each next frame follows from the mean action
        for _, _, _, out in tool.play(v, task, seed, 3, explore=False):
            want_std.append(out.std[0].numpy())
            want_mean.append(out.mean[0].numpy())
    np.testing.assert_array_equal(stds, np.array(want_std))
    np.testing.assert_array_equal(means, np.array(want_mean))
    assert stds.shape == (6, 2) and ((stds >= 0.1) & (stds <= 1.0)).all()
    tool.std(SimpleNamespace(checkpoints=[f"dreamer@{task}"], seeds="60-61", steps=3))
    line = capsys.readouterr().out.strip()
    assert line == (f"dreamer@{task} ({task}, seeds 60-61, 6 steps): std "
                    f"{np.round(stds.mean(0), 2)}, |mean| {np.round(np.abs(means).mean(0), 2)}, "
                    f"|mean| > 0.9: {(np.abs(means) > 0.9).mean():.0%}")
    # a run trained at the default look on a task whose zoo look is another
    other = "dmc/ball-in-cup-catch"
    assert zoo.render_look(other) != "default"
    tiny = get_preset("tiny")
    a = make_agent("dreamer", tiny, other, device="cpu", seed=0)
    save_checkpoint(tmp_path / "run.pt", a, dict(agent="dreamer", preset="tiny", task=other,
                                                 preset_values=tiny.to_dict(),
                                                 action_dim=a.action_dim, seed=0, steps=0,
                                                 frames=0, render="default"), [])
    with pytest.raises(SystemExit, match="trained at the 'default' look.*zoo's 'shadow512'"):
        tool._load(str(tmp_path / "run.pt"))


def test_decode_probe_refit_trains_a_copy_of_the_decoder_and_scores_held_out_seeds(capsys):
    """--refit: the copy's score is on the last two seeds, which it was not fitted on, and moves
    with its updates; too few seeds are refused by name."""
    tool = _decode_probe()
    before, after = tool.refit("dreamer@dmc/reacher-easy", None, [60, 61, 62], steps=3,
                               updates=2)
    assert np.isfinite(before) and np.isfinite(after) and before != after
    out = capsys.readouterr().out
    assert "fit on 3 frames of seeds 60-60, scored on seeds 61-62" in out
    with pytest.raises(SystemExit, match="at least 3 seeds"):
        tool.refit("dreamer@dmc/reacher-easy", None, [60, 61], steps=3, updates=1)


@pytest.mark.slow
def test_wm_screen_trains_a_fresh_victim_on_the_runs_replay_and_scores_as_carried_does(
        monkeypatch, capsys, tmp_path):
    """tools/wm_screen.py (docs/zoo.md, "An offline screen"): a fresh victim with the preset
    values the run started with (its --retune undone) and the --set changes, trained on the
    run's replay (partly filled or wrapped, sampled as the run sampled it) with the trainer's
    loss and lr schedule; its score is what decode_probe --carried --random-actions prints for
    the same weights saved as a checkpoint, and leaves the victim as it was; each --at count
    writes one line."""
    import importlib
    from pathlib import Path

    monkeypatch.syspath_prepend(str(Path(__file__).resolve().parent.parent / "tools"))
    tool = importlib.import_module("wm_screen")
    task = "dmc/reacher-easy"
    p = dataclasses.replace(get_preset("tiny"), batch=2, seq_len=4, lr_decay_at=2,
                            lr_decay_to=1e-4)
    a = make_agent("dreamer", p, task, device="cpu", seed=0)
    # a run retuned to entropy 0 after starting at the preset's value
    retuned = [dict(step=8, updates=1, field="entropy", old=p.entropy, new=0.0)]
    cfg = dict(agent="dreamer", preset="tiny", task=task,
               preset_values={**p.to_dict(), "entropy": 0.0}, action_dim=a.action_dim, seed=0,
               steps=0, frames=0, render="default", retuned=retuned)
    rng = np.random.default_rng(0)
    for adds in (8, 15):  # partly filled, and wrapped round its 12 steps per stream
        run = tmp_path / f"run{adds}"
        run.mkdir()
        save_checkpoint(run / "checkpoint.pt", a, cfg, [])
        rb = ReplayBuffer(2, 24, a.action_dim)
        for t in range(adds):
            rb.add(rng.integers(0, 255, (2, 3, 64, 64), dtype=np.uint8),
                   rng.uniform(-1, 1, (2, a.action_dim)).astype(np.float32),
                   rng.uniform(0, 1, 2).astype(np.float32), np.full(2, t % 6 == 0),
                   np.zeros(2, bool))
        np.savez(run / "replay.npz", **rb.state_dict())
        task_, v, opt, replay, p_, _ = tool.build(run, {"units": "64"}, seed=1)
        assert len(replay) == len(rb) == 2 * min(adds, 12)
        for k in range(3):
            want, got = rb.sample(3, 4, np.random.default_rng(k)), replay.sample(
                3, 4, np.random.default_rng(k))
            assert all(np.array_equal(want[x], got[x]) for x in ReplayBuffer.KEYS)
    assert task_ == task and p_.units == 64 and p_.batch == 2
    assert p_.entropy == p.entropy  # the retune undone: the run started at the preset's value
    assert v.reward_head.body[0][0].weight.shape[0] == 64  # the change reached the network

    stepped_at, step = [], opt.step
    monkeypatch.setattr(opt, "step", lambda: (stepped_at.append(opt.param_groups[0]["lr"]),
                                              step()))
    before = [q.detach().clone() for q in v.parameters()]
    gen = np.random.default_rng(0)
    for n in range(3):
        metrics = tool.update(v, opt, replay, p_, gen, n)
    assert stepped_at == [p.lr, p.lr, 1e-4]  # the drop after the second update, as the trainer
    assert "decoder" in metrics and np.isfinite(metrics["decoder"])
    assert any(not torch.equal(b, q) for b, q in zip(before, v.parameters()))

    saved = tmp_path / "screened.pt"
    save_checkpoint(saved, v, {**cfg, "preset_values": p_.to_dict()}, [])
    weights = [q.detach().clone() for q in v.parameters()]
    got = tool.score(task, v, "geom:target", [60, 61, 62], 3)
    assert all(torch.equal(w, q) for w, q in zip(weights, v.parameters()))  # scored on a copy
    want = _decode_probe().carried(str(saved), None, [60, 61, 62], 3, random_actions=True)
    np.testing.assert_array_equal(got, want)

    out = tmp_path / "screen.jsonl"
    tool.main([str(tmp_path / "run15"), "--set", "units=64", "--updates", "2", "--at", "0,2",
               "--seeds", "60-62", "--steps", "3", "--out", str(out)])
    lines = [json.loads(x) for x in out.read_text().splitlines()]
    assert [x["updates"] for x in lines] == [0, 2] and lines[0]["set"] == {"units": "64"}
    assert lines[0]["decoder"] is None and np.isfinite(lines[1]["decoder"])
    assert "units=64: 2 updates on 24 replayed steps" in capsys.readouterr().out
    with pytest.raises(SystemExit, match="every count must lie in 0..--updates"):
        tool.main([str(tmp_path / "run15"), "--updates", "2", "--at", "5"])


@pytest.mark.slow
def test_a_run_continued_from_a_victims_weights_counts_on_and_records_it(tmp_path):
    """``init``: a fresh run starts from a compact victim's weights (no optimizer or replay in
    it) with a fresh prefill; its steps, curve and training time count on from the victim's, its
    episodes never reuse the first run's seeds, and the config records where it started."""
    from arb4wm.io import file_digest
    from arb4wm.train import INIT_EPISODE_OFFSET, export_victim

    first = train("dreamer", TASK, steps=80, out=tmp_path / "first", seed=3, **SMOKE)
    compact = tmp_path / "victim.pt"
    export_victim(tmp_path / "first" / "checkpoint.pt", compact)
    seen = {}
    from arb4wm.train import Trainer
    t = Trainer("dreamer", TASK, steps=160, out=tmp_path / "more", seed=3, init=compact, **SMOKE)
    ck = t.run(on_start=lambda tr: seen.update(
        start=tr.resumed_from, weights={k: v.clone() for k, v in tr.agent.state_dict().items()}))
    assert seen["start"] == 80
    for k, v in first.agent.state_dict().items():  # it started from the victim's weights
        torch.testing.assert_close(seen["weights"][k], v, rtol=0, atol=0)
    init = ck.config["init"]
    assert init["steps"] == 80 and init["sha256"] == file_digest(compact, 64)
    assert init["optimizer"] == init["replay"] == "fresh" and init["prefill"] == 16
    # the updates count on from the victim's (no catch-up of every update since step 0)
    assert init["updates"] == first.curve[-1]["updates"]
    assert ck.trainer["updates"] - init["updates"] <= (160 - 80) * 8 // (2 * 8) + 1
    assert ck.config["steps"] == 160 and ck.curve[-1]["step"] == 160
    assert [r["step"] for r in ck.curve[: len(first.curve)]] == [r["step"] for r in first.curve]
    assert all(r.get("before_init") for r in ck.curve[: len(first.curve)])
    assert ck.trainer["episodes"] > INIT_EPISODE_OFFSET  # seeds apart from the first run's
    assert ck.trainer["wall"] >= first.trainer["wall"] and ck.trainer["cpu_s"] > 0
    # a missing init file is named before the run folder is touched
    compact.unlink()
    with pytest.raises(FileNotFoundError, match="init="):
        train("dreamer", TASK, steps=200, out=tmp_path / "more", seed=3, init=compact, **SMOKE)
    # a victim of another agent, or one already past --steps, is refused before training
    with pytest.raises(CheckpointError, match="agent"):
        train("r2dreamer", TASK, steps=200, out=tmp_path / "other", seed=3,
              init=tmp_path / "more" / "checkpoint.pt", **SMOKE)
    with pytest.raises(ValueError, match="already has 160"):
        train("dreamer", TASK, steps=100, out=tmp_path / "short", seed=3,
              init=tmp_path / "more" / "checkpoint.pt", **SMOKE)


def test_flat_curve_fires_only_when_the_window_rose_less_than_delta():
    from arb4wm.train import flat_curve

    ev = lambda f, s, **kw: dict(kind="eval", frames=f, score=s, **kw)  # noqa: E731
    rising = [ev(0, 0.1), ev(25_000, 0.2), ev(50_000, 0.3), ev(75_000, 0.4)]
    assert flat_curve(rising, 50_000, 0.05) is None
    flat = [ev(0, 0.1), ev(25_000, 0.40), ev(50_000, 0.42), ev(75_000, 0.43)]
    got = flat_curve(flat, 50_000, 0.05)
    assert got["best_before"] == 0.40 and got["best_within"] == 0.43 and got["frames"] == 75_000
    assert flat_curve(flat[:2], 50_000, 0.05) is None  # shorter than the window: no verdict
    # evaluations from before a continuation are not compared
    assert flat_curve([ev(0, 0.9, before_init=True)] + rising[1:], 50_000, 0.05) is None


def test_a_run_with_stop_flat_stops_early_and_records_why(tmp_path):
    """stop_flat=(160 frames, 10): no score can rise by 10, so the run stops at the first
    evaluation with one 160 frames before it (frames 0, 80, 160: at 160), short of --steps."""
    ck = train("dreamer", TASK, steps=400, out=tmp_path / "run", seed=1, stop_flat=(160, 10.0),
               **SMOKE)
    assert ck.config["stopped"]["by"] == "flat" and ck.config["stopped"]["frames"] == 160
    assert ck.trainer["env_steps"] == 80 < 400
    log = [json.loads(x) for x in (tmp_path / "run" / "metrics.jsonl").read_text().splitlines()]
    assert [r for r in log if r["kind"] == "stopped"][0]["window_frames"] == 160
    with pytest.raises(ValueError, match="stop_flat"):
        train("dreamer", TASK, steps=400, out=tmp_path / "bad", stop_flat=(0, 0.05), **SMOKE)
