"""`arb4wm zoo train`: a set of victims trained as Ray tasks on a real multi-node Ray cluster
that loses a node, the exclusive hold on a run folder, the export into a user zoo that grids
and notebooks read, and the paper-scale dry run."""
from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time

import pytest

from arb4wm import grid
from arb4wm.io import LockHeld, hold, load_checkpoint
from arb4wm.zoo import cluster
from helpers import ray_cluster

TASK = "dmc/cartpole-balance"
# four tiny jobs of a few hundred agent steps each: small nets, short episodes, few updates
OPTIONS = dict(eval_every=80, eval_episodes=1, eval_frames=20, episode_frames=100, prefill=40,
               checkpoint_every=1.0, train_ratio=4.0, keep_candidates=2,
               overrides=dict(deter=64, hidden=32, units=32, cnn_depth=4, batch=4, seq_len=8,
                              imag_starts=8, horizon=4))
STEPS = 240
EXPORT = dict(seeds=[20, 21], episode_frames=20, validation_seeds=[40])


def _holder(folder):
    """A separate process that holds ``folder`` until killed."""
    code = ("import sys, time; from arb4wm.io import hold\n"
            f"with hold({str(folder)!r}):\n    print('held', flush=True); time.sleep(600)")
    proc = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, text=True)
    assert proc.stdout.readline().strip() == "held"
    return proc


@pytest.mark.slow
def test_a_run_folder_is_held_by_one_live_process_at_a_time(tmp_path):
    """Two trainings of one run folder never overlap: a second one fails naming the holder (or
    waits, as a job Ray started again does), and a holder killed with SIGKILL (a lost node)
    leaves no stale hold behind."""
    from arb4wm.train import train

    run = tmp_path / "run"
    proc = _holder(run)
    try:
        with pytest.raises(LockHeld, match=rf"held by pid {proc.pid} on "):
            train("dreamer", TASK, steps=8, out=run, progress=False, **OPTIONS)
        assert not (run / "checkpoint.pt").exists()
        r = subprocess.run([sys.executable, "-m", "arb4wm.cli", "train", "--agent", "dreamer",
                            "--task", TASK, "--steps", "8", "--out", str(run)],
                           capture_output=True, text=True, timeout=300)
        assert r.returncode == 3 and f"is held by pid {proc.pid}" in r.stderr, r.stderr
    finally:
        proc.send_signal(signal.SIGKILL)
        proc.wait()
    with hold(run):  # the kernel dropped the killed process's hold
        pass
    ck = train("dreamer", TASK, steps=8, out=run, progress=False, **OPTIONS)
    assert ck.config["steps"] == 8


@pytest.mark.slow
def test_a_waiting_hold_starts_when_the_holder_dies(tmp_path):
    proc = _holder(tmp_path)
    t0 = time.time()
    killer = subprocess.Popen([sys.executable, "-c",
                               f"import os, time; time.sleep(1); os.kill({proc.pid}, 9)"])
    with hold(tmp_path, wait=True):
        waited = time.time() - t0
    killer.wait()
    proc.wait()
    assert proc.returncode == -9 and waited > 0.5


@pytest.mark.slow
def test_a_paper_scale_dry_run_lists_80_jobs_with_their_resources():
    r = subprocess.run([sys.executable, "-m", "arb4wm.cli", "zoo", "train", "--preset", "paper",
                        "--dry-run", "--no-measure"], capture_output=True, text=True,
                       timeout=300)
    assert r.returncode == 0, r.stderr
    rows = [line for line in r.stdout.splitlines() if line.startswith("| ") and "-seed0 |" in line]
    assert len(rows) == 80
    assert all(line.endswith("| paper | 1000000 | 250000 | 8 | 1 |") for line in rows)
    assert "80 jobs, 20000000 updates in all" in r.stdout and "80 GPUs" in r.stdout
    jobs = cluster.plan(["dreamer", "r2dreamer", "infonce", "dreamerpro"],
                        __import__("arb4wm").tasks(), preset="paper")
    assert len({j.name for j in jobs}) == 80 and {j.task for j in jobs} == set(
        __import__("arb4wm").tasks())
    with pytest.raises(ValueError, match="unknown agent 'dreamerv9'; valid: dreamer"):
        cluster.plan(["dreamerv9"], [TASK])
    with pytest.raises(ValueError, match="unknown preset 'huge'; valid: tiny, paper"):
        cluster.plan(["dreamer"], [TASK], preset="huge")


@pytest.mark.slow
def test_a_measured_dry_run_estimates_each_job_from_a_timed_update():
    jobs = cluster.plan(["dreamer"], [TASK], seeds=[0, 1], steps=1000)
    info = cluster.dry_run(jobs, device="cpu")
    a, b = info["jobs"]
    assert a["updates"] == 1000 * 32 // (8 * 32) and a["num_cpus"] == 1 and a["num_gpus"] == 0
    assert a["estimate_h"] == pytest.approx(1000 / a["train_sps"] / 3600)
    assert a["s_per_update"] == b["s_per_update"]  # one measurement per agent and preset
    assert info["estimate_h"] == pytest.approx(a["estimate_h"] + b["estimate_h"])


def _log_is_unbroken(path, steps):
    recs = [json.loads(line) for line in path.read_text().splitlines()]
    evals = [r["step"] for r in recs if r["kind"] == "eval"]
    assert evals == sorted(set(evals)) and evals[0] == 0 and evals[-1] == steps, evals
    assert all(b - a <= OPTIONS["eval_every"] for a, b in zip(evals, evals[1:])), evals
    losses = [r["updates"] for r in recs if r["kind"] == "loss"]
    assert losses == sorted(set(losses))


@pytest.mark.slow
def test_zoo_train_on_a_ray_cluster_survives_losing_a_node(tmp_path, capfd):
    """A head and two one-CPU worker nodes train four tiny victims; the worker running a job
    that has saved a checkpoint is killed. Ray starts that job again on a new node, where it
    resumes from its checkpoint (not from step 0). Every job ends with an intact checkpoint at
    its full step count and an unbroken metrics log, every victim is exported into the zoo
    directory, a grid reads it as its checkpoints, and a second invocation does nothing."""
    import threading

    from arb4wm.notebook import resolve_zoo

    jobs = cluster.plan(["dreamer", "r2dreamer", "infonce", "dreamerpro"], [TASK], steps=STEPS)
    runs, zoo_dir = tmp_path / "runs", tmp_path / "zoo"
    out, failed, reports = {}, [], []

    def drive():
        try:
            out.update(cluster.train_set(jobs, runs, zoo_dir, options=OPTIONS, export=EXPORT,
                                         report=reports.append, report_every=5.0))
        except Exception as err:  # noqa: BLE001 (re-raised below, in the test's thread)
            failed.append(err)

    with ray_cluster(workers=2) as rc:
        thread = threading.Thread(target=drive)
        thread.start()
        lost = None
        deadline = time.time() + 600
        while lost is None and thread.is_alive() and time.time() < deadline:
            try:
                running = rc.ray.get(rc.ray.get_actor(cluster.LEDGER).running.remote())
            except ValueError:  # the ledger is not up yet
                running = {}
            ids = {w.node_id: w for w in rc.workers}
            for name, node in running.items():
                run = runs / name
                if (node in ids and (run / "checkpoint.pt").exists()
                        and not (run / cluster.FINISHED).exists()):
                    lost, chosen = ids[node], name
                    break
            time.sleep(0.2)
        assert lost is not None, "no job was seen running on a worker node after a checkpoint"
        saved = load_checkpoint(runs / chosen / "checkpoint.pt", device="cpu").config["steps"]
        rc.cluster.remove_node(lost, allow_graceful=False)  # the node dies mid-training
        rc.add_worker()  # and a replacement joins
        thread.join(900)
        assert not thread.is_alive() and not failed, failed
        # a second invocation of the same set finds everything finished and exported
        again = cluster.train_set(jobs, runs, zoo_dir, options=OPTIONS, export=EXPORT,
                                  report=reports.append)
        assert again["trained"] == [] and again["exported"] == []
    restarted = out["restarts"]
    print(f"jobs restarted after the lost node: {len(restarted)} {restarted}")
    # the job killed after a checkpoint resumed from it (or a later one), not from step 0
    assert len(restarted[chosen]) == 1 and restarted[chosen][0] >= saved > 0, (restarted, saved)
    assert sorted(out["trained"]) == sorted(j.name for j in jobs)
    assert sorted(out["exported"]) == sorted(j.name for j in jobs)
    assert any("started again by Ray" in r for r in reports)
    for job in jobs:
        ck = load_checkpoint(runs / job.name / "checkpoint.pt", device="cpu")
        assert ck.config["steps"] == STEPS and ck.trainer["env_steps"] == STEPS
        _log_is_unbroken(runs / job.name / "metrics.jsonl", STEPS)
    rows = cluster.status(jobs, runs, zoo_dir)
    assert [r["state"] for r in rows] == ["exported"] * 4
    assert "exported" in cluster.format_status(rows)
    # the zoo directory serves grids and notebooks like the shipped zoo
    manifest = json.loads((zoo_dir / "manifest.json").read_text())
    assert sorted(e["agent"] for e in manifest["victims"]) == sorted(j.agent for j in jobs)
    assert all(e["selected"]["by"] for e in manifest["victims"])
    exp = grid.Experiment.from_dict(dict(name="userzoo", victims=[j.agent for j in jobs],
                                         tasks=[TASK], checkpoints=str(zoo_dir), seeds=[20],
                                         episode_frames=8))
    paths = {a: grid.spec.checkpoint_path(exp, a, TASK) for a in exp.victims}
    assert all(p.parent == zoo_dir and p.exists() for p in paths.values())
    resolved = resolve_zoo(dict(victims="zoo", tasks="zoo", checkpoints=str(zoo_dir)))
    assert resolved["victims"] == ["dreamer", "r2dreamer", "infonce", "dreamerpro"]
    assert resolved["tasks"] == [TASK]
    os.environ.pop("RAY_ADDRESS", None)


def test_zoo_train_set_keys_split_into_trainer_settings_and_preset_values():
    """--set keys that name a Trainer parameter go to every job's trainer; the rest are preset
    values. What a job fixes itself (its run folder, seed, the zoo's look) is no setting."""
    settings = cluster.trainer_settings()
    assert {"eval_every", "train_ratio", "prefill", "keep_candidates", "device"} <= set(settings)
    assert not {"render", "seed", "out", "steps", "overrides", "agent_name"} & set(settings)
