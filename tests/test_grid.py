"""Experiment specs, the results store, executors and the evaluate CLI."""
from __future__ import annotations

import os
import re
import signal
import subprocess
import sys
import time

import numpy as np
import pytest
import yaml

from arb4wm import grid
from helpers import NARROW, ray_cluster, save_untrained

TASK = "dmc/reacher-easy"
PRESET = NARROW


@pytest.fixture(scope="module")
def ckpts(tmp_path_factory):
    return save_untrained(tmp_path_factory.mktemp("ckpts"), ("r2dreamer", "infonce"), TASK)


def spec(ckpts, **kw):
    d = dict(name="t", victims=["r2dreamer"], tasks=[TASK], checkpoints=ckpts,
             objectives=["policy_entropy", "random"], optimizers=["fgsm", "pgd"],
             eps=[0.0, 0.02, 0.04], seeds=[20, 21], episode_frames=8, device="cpu")
    d.update(kw)
    return d


def write_spec(path, d):
    path.write_text(yaml.safe_dump(d))
    return path


def test_spec_validation_names_the_problem(tmp_path, ckpts):
    p = write_spec(tmp_path / "bad.yaml", dict(spec(ckpts), epsilons=[0, 1]))
    with pytest.raises(ValueError, match=r"bad.yaml: unknown key\(s\) \['epsilons'\]; valid keys: "
                                         r"name, victims"):
        grid.Experiment.from_yaml(p)
    with pytest.raises(ValueError, match="must start at 0"):
        grid.Experiment.from_dict(spec(ckpts, eps=[0.02, 0.04]))
    with pytest.raises(ValueError, match="not strictly increasing"):
        grid.Experiment.from_dict(spec(ckpts, eps=[0.0, 0.04, 0.02]))
    with pytest.raises(ValueError, match="unknown objective 'confuse'"):
        grid.Experiment.from_dict(spec(ckpts, objectives=["confuse"]))
    with pytest.raises(ValueError, match="sparse:N"):
        grid.Experiment.from_dict(spec(ckpts, modes=["sparse"]))
    exp = grid.Experiment.from_dict(spec(ckpts, checkpoints=str(tmp_path / "{agent}.pt")))
    with pytest.raises(FileNotFoundError, match=r"r2dreamer.pt does not exist"):
        grid.run(exp, store=tmp_path / "store", progress=False)


def test_cells_are_canonical_and_deduplicated(ckpts):
    exp = grid.Experiment.from_dict(spec(ckpts, defenses=[None, "jpeg"], adaptive=[False, True]))
    cells = exp.cells()
    keys = [c.key for c in cells]
    assert len(set(keys)) == len(keys)
    # eps = 0: one clean cell per defense; random: no optimizer; adaptive only with a defense
    clean = [c for c in cells if c.eps == 0]
    assert sorted(str(c.defense) for c in clean) == ["None", "jpeg"]
    assert all(c.optimizer == "none" for c in cells if c.objective == "random")
    assert not any(c.adaptive for c in cells if c.defense is None)
    # 2 defenses x [clean + 2 eps x (random + entropy x 2 optimizers x adaptive-if-defended)]
    assert len(cells) == (1 + 2 * (1 + 2)) + (1 + 2 * (1 + 2 * 2))
    assert grid.parse_mode("sparse:4") == ("sparse", 4)


def test_pairs_available_leaves_out_only_the_pairs_without_a_checkpoint(ckpts):
    # the fixture holds r2dreamer and infonce on reacher-easy; nothing on cartpole-balance
    d = spec(ckpts, victims=["r2dreamer", "dreamer", "infonce"],
             tasks=[TASK, "dmc/cartpole-balance"], sources=[None, "infonce", "dreamer"],
             objectives=["policy_entropy"], optimizers=["fgsm"], eps=[0.0, 0.04])
    every = grid.Experiment.from_dict(d)
    assert len(every.victim_tasks()) == 6
    exp = grid.Experiment.from_dict(dict(d, pairs="available"))
    assert exp.victim_tasks() == [("r2dreamer", TASK), ("infonce", TASK)]
    assert sorted(exp.left_out()) == sorted([("dreamer", TASK), ("r2dreamer", "dmc/cartpole-balance"),
                                             ("dreamer", "dmc/cartpole-balance"),
                                             ("infonce", "dmc/cartpole-balance")])
    cells = exp.cells()
    assert {(c.victim, c.task) for c in cells} == {("r2dreamer", TASK), ("infonce", TASK)}
    # transfer from infonce to r2dreamer stays; from dreamer (no checkpoint) is left out
    assert {c.source for c in cells if c.victim == "r2dreamer"} == {None, "infonce"}
    assert {c.source for c in cells if c.victim == "infonce"} == {None}
    assert all(c.victim_sha for c in cells)
    # the same cells as a grid that names only the held pairs: shards are shared
    held = grid.Experiment.from_dict(dict(d, victims=["r2dreamer", "infonce"], tasks=[TASK],
                                          sources=[None, "infonce"]))
    assert sorted(c.key for c in held.cells()) == sorted(c.key for c in cells)
    with pytest.raises(ValueError, match=r"none of the victims \['dreamer'\] has a checkpoint"):
        grid.Experiment.from_dict(dict(d, pairs="available", victims=["dreamer"])).cells()
    with pytest.raises(ValueError, match=r"unknown pairs 'some'; valid: all, available"):
        grid.Experiment.from_dict(dict(d, pairs="some"))


@pytest.mark.slow
def test_run_load_skip_and_recompute_corrupt(tmp_path, ckpts, capsys):
    exp = grid.Experiment.from_dict(spec(ckpts))
    store = tmp_path / "store"
    n_cells = len(exp.cells())
    assert grid.run(exp, store=store, progress=False) == n_cells
    df = grid.load(exp, store=store)
    assert len(df) == 2 * n_cells and set(df.episode_seed) == {20, 21}
    assert {"victim", "task", "objective", "optimizer", "eps", "score", "success", "max_linf",
            "mean_policy_kl"} <= set(df.columns)
    assert (df.max_linf <= df.eps + 1e-6).all()
    assert grid.run(exp, store=store, progress=False) == 0  # finished cells are skipped
    steps = grid.load_steps(exp.cells()[1], store)
    assert steps["policy_kl"].shape == (2, 4)
    victim_cell = exp.cells()[1]
    grid.shard_path(victim_cell, store).write_bytes(b"not parquet")
    assert grid.run(exp, store=store, progress=False) == 1
    assert "corrupt results shard" in capsys.readouterr().out
    df2 = grid.load(exp, store=store)
    key = ["cell_key", "episode_seed"]
    np.testing.assert_array_equal(df.sort_values(key).score, df2.sort_values(key).score)
    with pytest.raises(ValueError, match="have no results yet"):
        grid.load(grid.Experiment.from_dict(spec(ckpts, eps=[0.0, 0.1])), store=store)


@pytest.mark.slow
def test_convergence_cells_rerun_sampled_iterative_curves_apart_from_the_tables(tmp_path, ckpts):
    import dataclasses

    objectives = ["policy_entropy", "value_suppression", "random"]
    exp = grid.Experiment.from_dict(spec(ckpts, objectives=objectives, convergence=1))
    conv = exp.convergence_cells()
    # one curve of the iterative optimizer at each eps > 0, with twice PGD's 10 iterations
    assert [(c.optimizer, c.eps, c.iterations) for c in conv] == [("pgd", 0.02, 20),
                                                                  ("pgd", 0.04, 20)]
    assert len({c.objective for c in conv}) == 1 and conv[0].objective != "random"
    main = {c.key for c in exp.cells()}
    assert not main & {c.key for c in conv}
    # the same cells at the default iterations are the grid's own, whose keys did not change
    assert all(dataclasses.replace(c, iterations=None).key in main for c in conv)
    assert "iterations" not in exp.cells()[0].to_dict()
    # the draw is the grid seed's; asking for more curves than there are takes them all
    again = grid.Experiment.from_dict(spec(ckpts, objectives=objectives, convergence=1))
    assert [c.key for c in again.convergence_cells()] == [c.key for c in conv]
    every = grid.Experiment.from_dict(spec(ckpts, objectives=objectives, convergence=9))
    assert len(every.convergence_cells()) == 4
    with pytest.raises(ValueError, match="'convergence'"):
        grid.Experiment.from_dict(spec(ckpts, convergence=-1))
    # run computes them beside the grid; load keeps them out of the tables' episodes
    est = grid.dry_run(exp, store=tmp_path / "empty", measure=False)
    assert est["cells"] == len(exp.cells()) + 2
    # batched passes: 4 steps per cell; 4 FGSM cells x 1, 4 PGD cells x 10, 2 of them x 20
    assert est["gradient_passes"] == 4 * (4 * 1 + 4 * 10 + 2 * 20)
    store = tmp_path / "store"
    assert grid.run(exp, store=store, progress=False) == len(exp.cells()) + 2
    df = grid.load(exp, store=store)
    assert len(df) == 2 * len(exp.cells()) and "iterations" not in df
    doubled = grid.load(exp, store=store, convergence=True)
    assert len(doubled) == 4 and (doubled.iterations == 20).all()
    assert (doubled.max_linf <= doubled.eps + 1e-6).all()


def test_dry_run_counts_and_estimates(tmp_path, ckpts, capsys):
    from arb4wm.cli import main

    p = write_spec(tmp_path / "s.yaml", spec(ckpts))
    assert main(["evaluate", str(p), "--dry-run", "--store", str(tmp_path / "st")]) == 0
    out = capsys.readouterr().out
    n = len(grid.Experiment.from_yaml(p).cells())
    assert f"{n} cells ({n} to compute), {2 * n} episodes" in out and "estimated" in out


def test_evaluate_prints_each_cells_mean_score_and_each_curves_nauc(tmp_path, ckpts, capsys):
    """`arb4wm evaluate SPEC` ends with a table of its cells (episodes, mean score), the nAUC
    of each curve over the eps grid and where the store is; with every cell already stored
    too."""
    from arb4wm.cli import main

    d = spec(ckpts, optimizers=["fgsm"], eps=[0.0, 0.04], episode_frames=4)
    p = write_spec(tmp_path / "s.yaml", d)
    store = tmp_path / "st"
    df = None
    for computed in (3, 0):
        assert main(["evaluate", str(p), "--store", str(store)]) == 0
        out, err = capsys.readouterr()
        assert f"t: computed {computed} cells" in err
        lines = out.splitlines()
        assert lines[0] == "t: 3 cells, 6 episodes; results in " + str(store)
        assert lines[1].split() == ["victim", "task", "objective", "optimizer", "mode",
                                    "defense", "eps", "episodes", "mean_score"]
        df = grid.load(grid.Experiment.from_yaml(p), store=store)
        mean = df[df.objective == "policy_entropy"].score.mean()
        assert (f"r2dreamer {TASK} policy_entropy fgsm full none 0.04 2 {mean:.3f}"
                in [" ".join(line.split()) for line in lines])
        nauc = [i for i, line in enumerate(lines) if line.split()[-2:] == ["nAUC", "nAUC/R0"]]
        assert len(nauc) == 1 and len(lines) == nauc[0] + 3  # a curve per attack
        assert lines[nauc[0] + 1].split()[:5] == ["r2dreamer", TASK, "policy_entropy", "fgsm",
                                                  "full"]


@pytest.mark.slow
def test_the_estimate_is_measured_with_the_other_workers_alongside(tmp_path, ckpts, monkeypatch):
    # measured one process at a time, the costs left out what a run's second worker does to the
    # first: the quick profile ran 1.25x slower than its estimate on 2 workers
    from arb4wm.grid import executors

    monkeypatch.setattr(executors, "_COSTS", {})
    monkeypatch.setattr(executors, "_MEASURED", set())
    exp = grid.Experiment.from_yaml(write_spec(tmp_path / "s.yaml", spec(ckpts)))
    info = grid.dry_run(exp, tmp_path / "st", workers=2)
    assert info["measured_alongside"] == 1 and info["estimate_s"] > 0
    assert "1 more process(es) measuring alongside" in info["estimate_note"]
    monkeypatch.setattr(executors, "_COSTS", {})
    monkeypatch.setattr(executors, "_MEASURED", set())
    alone = grid.dry_run(exp, tmp_path / "st", workers=1)
    assert alone["measured_alongside"] == 0 and "alongside" not in alone["estimate_note"]
    assert set(executors._MEASURED) == {executors.cost_key(exp, c) for c in exp.cells()}


def _shards(store):
    return sorted(p.name for p in store.glob("*.parquet")) if store.exists() else []


DIE_AT = """\
import os, signal, sys
import arb4wm.grid.store as store
from arb4wm.io import atomic_write

AT, WHERE, calls = int(sys.argv[1]), sys.argv[2], [0]


def dying(path, write):  # the AT-th atomic write of the store kills this process
    calls[0] += 1
    if calls[0] != AT:
        return atomic_write(path, write)
    if WHERE == "before":  # between two writes: no temporary file on disk
        os.kill(os.getpid(), signal.SIGKILL)

    def write_then_die(tmp):  # inside the atomic write: its temporary file is on disk
        write(tmp)
        os.kill(os.getpid(), signal.SIGKILL)

    return atomic_write(path, write_then_die)


store.atomic_write = dying
from arb4wm.cli import main  # noqa: E402
sys.exit(main(sys.argv[3:]))
"""


@pytest.mark.parametrize("at, where", [(3, "inside"), (4, "inside"), (3, "before")])
@pytest.mark.slow
def test_killed_evaluate_resumes_without_loss_or_duplicates(tmp_path, ckpts, at, where):
    """``arb4wm evaluate`` killed at a chosen point of its writes (each cell writes its
    per-step sidecar, then its shard: write 3 is the second cell's sidecar, 4 its shard), in
    the middle of an atomic write or between two: run again, it computes what is missing,
    sweeps the killed writer's temporary file and ends with the store of an unkilled run."""
    d = spec(ckpts, objectives=["policy_entropy", "value_suppression", "random"])
    p = write_spec(tmp_path / "s.yaml", d)
    exp = grid.Experiment.from_yaml(p)
    n = len(exp.cells())
    killed, clean = tmp_path / "killed", tmp_path / "clean"
    (tmp_path / "die.py").write_text(DIE_AT)
    args = ["evaluate", str(p), "--batch-rows", "4", "--store", str(killed)]
    proc = subprocess.run([sys.executable, str(tmp_path / "die.py"), str(at), where] + args,
                          capture_output=True, text=True)
    assert proc.returncode == -signal.SIGKILL, proc.stderr[-2000:]
    temps = [q.name for q in killed.glob(".*.tmp*")]
    assert len(temps) == (1 if where == "inside" else 0), temps
    assert len(_shards(killed)) == 1, "the first cell's shard was written before the kill"
    subprocess.run([sys.executable, "-m", "arb4wm.cli"] + args, check=True, capture_output=True)
    grid.run(exp, store=clean, progress=False)
    assert _shards(killed) == _shards(clean) and len(_shards(clean)) == n
    assert not list(killed.glob(".*.tmp*")), "the killed writer's temporary file is swept"
    a = grid.load(exp, store=killed).sort_values(["cell_key", "episode_seed"])
    b = grid.load(exp, store=clean).sort_values(["cell_key", "episode_seed"])
    assert len(a) == 2 * n and not a.duplicated(["cell_key", "episode_seed"]).any()
    np.testing.assert_array_equal(a.score.to_numpy(), b.score.to_numpy())
    np.testing.assert_array_equal(a.mean_policy_kl.to_numpy(), b.mean_policy_kl.to_numpy())


@pytest.mark.slow
def test_two_evaluate_runs_on_one_store_compute_each_cell_once(tmp_path, ckpts):
    """Two ``arb4wm evaluate`` of one spec on one store at once: every cell is claimed by one
    of them (an OS lock), the other waits for it, so together they compute each cell once."""
    d = spec(ckpts, objectives=["policy_entropy", "value_suppression", "random"])
    p = write_spec(tmp_path / "s.yaml", d)
    n = len(grid.Experiment.from_yaml(p).cells())
    store = tmp_path / "store"
    cmd = [sys.executable, "-m", "arb4wm.cli", "evaluate", str(p), "--batch-rows", "4",
           "--store", str(store)]
    procs = [subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
             for _ in range(2)]
    errs = [q.communicate()[1] for q in procs]
    assert [q.returncode for q in procs] == [0, 0], errs
    counts = [int(re.search(r"computed (\d+) cells", e).group(1)) for e in errs]
    assert sum(counts) == n, (counts, n)
    assert len(_shards(store)) == n


@pytest.mark.slow
def test_process_workers_match_the_in_process_executor(tmp_path, ckpts):
    """(The Ray executor's numbers against in-process: the lost-node test below, on a real
    multi-node cluster.)"""
    exp = grid.Experiment.from_dict(spec(ckpts, objectives=["policy_entropy"], eps=[0.0, 0.04]))
    grid.run(exp, store=tmp_path / "local", progress=False)
    grid.run(exp, store=tmp_path / "procs", workers=2, progress=False)
    ref = grid.load(exp, store=tmp_path / "local").sort_values(["cell_key", "episode_seed"])
    got = grid.load(exp, store=tmp_path / "procs").sort_values(["cell_key", "episode_seed"])
    np.testing.assert_array_equal(ref.score.to_numpy(), got.score.to_numpy())
    np.testing.assert_array_equal(ref.mean_policy_kl.to_numpy(), got.mean_policy_kl.to_numpy())


@pytest.mark.slow
def test_a_grid_on_a_ray_cluster_survives_losing_a_node(tmp_path, ckpts, capfd):
    """A real multi-node Ray cluster on this machine (a head and two one-CPU worker nodes): a
    worker node is killed while it runs a cell; Ray runs that cell again on the other node, and
    the store ends with every cell once and the numbers of an in-process run."""
    import threading

    exp = grid.Experiment.from_dict(spec(ckpts, objectives=["policy_entropy", "random"],
                                         eps=[0.0, 0.02, 0.04, 0.08], episode_frames=40))
    grid.run(exp, store=tmp_path / "local", progress=False)
    store, failed = tmp_path / "ray", []

    def drive():
        try:
            grid.run(exp, executor="ray", store=store, progress=False)
        except Exception as err:  # noqa: BLE001 (re-raised below, in the test's thread)
            failed.append(err)

    with ray_cluster(workers=2) as rc:
        thread = threading.Thread(target=drive)
        thread.start()
        victim_node = None
        deadline = time.time() + 300
        while victim_node is None and thread.is_alive() and time.time() < deadline:
            try:
                running = rc.ray.get(rc.ray.get_actor(grid.executors.LEDGER).running.remote())
            except ValueError:  # the ledger is not up yet
                running = {}
            ids = {w.node_id: w for w in rc.workers}
            busy = [ids[n] for n in running.values() if n in ids]
            if busy and grid.shard_path(exp.cells()[0], store).parent.exists():
                victim_node = busy[0]
            time.sleep(0.2)
        assert victim_node is not None, "no cell was seen running on a worker node"
        rc.cluster.remove_node(victim_node, allow_graceful=False)  # the node dies mid-cell
        thread.join(600)
        assert not thread.is_alive() and not failed, failed
    restarted = grid.executors.last_restarts
    print(f"cells restarted after the lost node: {len(restarted)}")
    assert len(restarted) >= 1 and "started again by Ray" in capfd.readouterr().err
    assert len(list(store.glob("*.parquet"))) == len(exp.cells())
    a = grid.load(exp, store=tmp_path / "local").sort_values(["cell_key", "episode_seed"])
    b = grid.load(exp, store=store).sort_values(["cell_key", "episode_seed"])
    np.testing.assert_array_equal(a.score.to_numpy(), b.score.to_numpy())
    np.testing.assert_array_equal(a.mean_policy_kl.to_numpy(), b.mean_policy_kl.to_numpy())


def test_a_named_attack_setting_stands_for_its_optimizers(ckpts):
    exp = grid.Experiment.from_dict(spec(ckpts, optimizers=["paper", "strong", "pgd"]))
    assert exp.optimizers == ["fgsm", "pgd", "apgd"]
    with pytest.raises(ValueError, match="unknown optimizer or attack setting 'fast'; valid: "
                                         "fgsm, pgd, mifgsm, pgd_madry, apgd, paper, strong"):
        grid.Experiment.from_dict(spec(ckpts, optimizers=["fast"]))


def test_a_checkpoint_replaced_under_its_name_is_loaded_again(tmp_path):
    """A process that keeps victims between cells (the testing interface, a worker) must not
    evaluate a retrained victim's new cells (new key, from the new file's digest) with the old
    weights it has cached."""
    import shutil

    import torch

    from arb4wm.grid import cached_victim

    first = tmp_path / "first"
    second = tmp_path / "second"
    save_untrained(first, ("r2dreamer",), TASK)
    save_untrained(second, ("infonce", "r2dreamer"), TASK)  # r2dreamer with seed 1 this time
    path, name = tmp_path / "victim.pt", f"r2dreamer-{TASK.replace('/', '-')}.pt"
    shutil.copy(first / name, path)
    os.utime(path, ns=(1, 1))
    st = os.stat(path)
    old = [p.detach().clone() for p in cached_victim(str(path), "cpu").parameters()]
    shutil.copyfile(second / name, path)  # same name, same size (same architecture) ...
    os.utime(path, ns=(1, 1))  # ... and the old time stamps kept, as cp -p or rsync -a do
    assert os.stat(path).st_size == st.st_size and os.stat(path).st_mtime_ns == st.st_mtime_ns
    new = list(cached_victim(str(path), "cpu").parameters())
    assert any(not torch.equal(a, b) for a, b in zip(old, new))
    # a cell planned for the first file refuses the second
    import dataclasses

    exp = grid.Experiment.from_dict(spec(str(path), objectives=["random"], eps=[0.0]))
    cell = dataclasses.replace(exp.cells()[0], victim_sha="0" * 16)
    with pytest.raises(ValueError, match="not the file the cell was planned for"):
        grid.run_cell(cell, str(path), None, device="cpu")


def test_cell_work_counts_attacked_steps_and_their_passes():
    """The dry run's units: a clean cell only steps; a temporal mode attacks its schedule's steps
    (first half: T/2; sparse:4: ceil(T/4); timed: every step a candidate); PGD does 10 passes per
    attacked step, APGD (10 + 1) x 2 restarts; an adaptive attack on the random defense averages
    8 EOT draws per pass; random noise takes no gradient."""
    from arb4wm.grid.executors import cell_work

    def cell(**kw):
        base = dict(victim="dreamer", task="dmc/cartpole-balance", objective="policy_divergence",
                    optimizer="pgd", eps=0.08, mode="full", n=None, defense=None, adaptive=False,
                    source=None, seeds=(20, 21, 22), episode_frames=100, seed=0)
        return grid.Cell(**dict(base, **kw)).canonical()

    assert cell_work(cell(eps=0.0)) == (50, 0, 0)
    assert cell_work(cell()) == (50, 50, 500)
    assert cell_work(cell(objective="random")) == (50, 0, 0)
    assert cell_work(cell(mode="first_half")) == (50, 25, 250)
    assert cell_work(cell(mode="sparse", n=4, optimizer="fgsm")) == (50, 13, 13)
    assert cell_work(cell(mode="timed", n=4, optimizer="fgsm")) == (50, 50, 50)
    assert cell_work(cell(optimizer="apgd")) == (50, 50, 50 * 22)
    assert cell_work(cell(optimizer="fgsm", defense="noise", adaptive=True)) == (50, 50, 400)
    assert cell_work(cell(optimizer="fgsm", defense="jpeg", adaptive=True)) == (50, 50, 50)
    assert cell_work(cell(optimizer="fgsm", defense="noise")) == (50, 50, 50)


def test_the_command_line_and_the_notebooks_share_one_store_wherever_they_start(tmp_path,
                                                                               monkeypatch):
    # `arb4wm evaluate` used to write results/ into the working directory while the notebooks
    # and the testing interface read results/ at the repository root: a grid evaluated from
    # another folder was computed again by the notebooks
    from pathlib import Path

    import arb4wm.grid.store as store

    repo = Path(store.__file__).resolve().parents[2]
    monkeypatch.delenv("ARB4WM_RESULTS", raising=False)
    monkeypatch.chdir(tmp_path)
    assert grid.store_dir() == grid.default_store() == repo / "results"
    assert grid.store_dir(tmp_path / "x") == tmp_path / "x"
    monkeypatch.setenv("ARB4WM_RESULTS", str(tmp_path / "mine"))
    assert grid.store_dir() == grid.default_store() == tmp_path / "mine"
    # an installed copy, with no checkout around it: the working directory's results/
    monkeypatch.delenv("ARB4WM_RESULTS")
    monkeypatch.setattr(store, "_checkout", lambda: None)
    assert grid.store_dir() == tmp_path / "results"


@pytest.mark.slow
def test_cells_are_batched_by_victim_task_and_defense_and_give_the_numbers_of_one_at_a_time(
        tmp_path, ckpts):
    """A local run computes the cells that differ only in their attack together
    (evaluate_many, at most ``batch_rows`` episodes a batch); its store holds the same shards,
    number for number, as one cell at a time (``batch_rows=0``)."""
    from arb4wm.grid.executors import _paths, batch_jobs

    exp = grid.Experiment.from_dict(spec(ckpts, objectives=["policy_entropy", "value_suppression",
                                                     "random"],
                                         optimizers=["pgd"], eps=[0.0, 0.04],
                                         defenses=[None, "median"], modes=["full", "first_half"]))
    jobs = [(c, *_paths(exp, c)) for c in exp.cells()]
    batches = batch_jobs(jobs)
    assert sorted(c.key for b in batches for c, _, _ in b) == sorted(c.key for c in exp.cells())
    for b in batches:
        cells = [c for c, _, _ in b]
        assert len({(c.victim, c.defense) for c in cells}) == 1
        assert len({c.mode for c in cells if c.eps > 0}) <= 1
    # per defense: (clean + 3 objectives) in full mode, 3 objectives in first_half (random
    # noise has a mode too); the clean cell joins one of them
    assert sorted(len(b) for b in batches) == [3, 3, 4, 4]
    assert max(len(b) for b in batch_jobs(jobs, rows=4)) == 2  # 2 seeds a cell
    assert {len(b) for b in batch_jobs(jobs, rows=0)} == {1}
    stores = {}
    for rows in (0, 48):
        stores[rows] = tmp_path / f"rows{rows}"
        assert grid.run(exp, store=stores[rows], progress=False, batch_rows=rows) == len(jobs)
    key = ["cell_key", "episode_seed"]
    one, batched = (grid.load(exp, store=stores[r]).sort_values(key) for r in (0, 48))
    for col in ("score", "mean_policy_kl", "mean_value", "max_linf"):
        np.testing.assert_array_equal(one[col].to_numpy(), batched[col].to_numpy(), err_msg=col)
    assert one.mean_policy_kl.nunique() > 10  # the attacks do differ


def test_batches_come_task_by_task_metaworld_first():
    from arb4wm.grid.executors import batch_jobs
    from arb4wm.grid.spec import Cell

    def cell(task, objective):
        return Cell(victim="dreamer", task=task, objective=objective, optimizer="pgd", eps=0.04,
                    mode="full", n=None, defense=None, adaptive=False, source=None, seeds=(20,),
                    episode_frames=8, seed=0)

    jobs = [(cell(t, o), f"{t}.pt", None) for t in ("dmc/cartpole-balance", "metaworld/reach",
                                                    "dmc/reacher-easy") for o in ("a", "b")]
    assert [b[0][0].task for b in batch_jobs(jobs)] == ["metaworld/reach",
                                                       "dmc/cartpole-balance", "dmc/reacher-easy"]


def test_the_estimate_follows_the_batches_the_run_computes(ckpts):
    """A batch pays its cells' env steps, one forward pass on all its rows and, per optimizer
    loop, the passes on that loop's rows (costs interpolated between the row counts measured);
    one cell at a time pays a forward and the passes per cell."""
    from arb4wm.grid import executors

    exp = grid.Experiment.from_dict(spec(ckpts, objectives=["policy_entropy", "value_suppression",
                                                            "random"], optimizers=["pgd"],
                                         eps=[0.0, 0.04]))
    cells = exp.cells()
    costs = executors.Costs({executors.cost_key(exp, c): dict(
        env_s=1.0, fwd_s=0.1, src_fwd_s=0.01, grad_s=0.001, fwd_rows={2: 0.1, 8: 0.2},
        src_fwd_rows={2: 0.01, 8: 0.02}, grad_rows={2: 0.001, 8: 0.002}) for c in cells})
    # one batch: clean, PEA, VSA, random (8 rows, 4 steps); one loop, PEA + VSA on 4 rows
    batched = 4 * (4 * 1.0 + 0.2) + 4 * (0.01 + 2 * 0.01 / 6) + 40 * (0.001 + 2 * 0.001 / 6)
    assert executors.estimate_seconds(exp, cells, costs) == pytest.approx(batched)
    alone = 4 * 4 * (1.0 + 0.1) + 2 * (4 * 0.01 + 40 * 0.001)
    assert executors.estimate_seconds(exp, cells, costs, batch_rows=0) == pytest.approx(alone)


def test_a_spec_can_name_exactly_its_pairs_one_per_task():
    """``pairs: [agent@task, ...]`` keeps exactly those pairs (a pilot's one per task); a pair
    outside the grid, a repeated one or an empty list is an error naming the key."""
    d = dict(name="pilot", victims=["dreamer", "r2dreamer"],
             tasks=["dmc/cartpole-balance", "dmc/reacher-easy"], objectives=["random"],
             optimizers=["fgsm"], eps=[0.0], seeds=[120, 121], episode_frames=4,
             pairs=["r2dreamer@dmc/cartpole-balance", "dreamer@dmc/reacher-easy"])
    exp = grid.Experiment.from_dict(d)
    assert exp.victim_tasks() == [("r2dreamer", "dmc/cartpole-balance"),
                                  ("dreamer", "dmc/reacher-easy")]
    assert {(c.victim, c.task) for c in exp.cells()} == set(exp.victim_tasks())
    assert exp.left_out() == []
    for bad, match in ((["infonce@dmc/reacher-easy"], "'infonce@dmc/reacher-easy' is not agent@task"),
                       (["dreamer@dmc/reacher-easy"] * 2, "names a pair twice"),
                       ([], "empty list"), ("some", "unknown pairs 'some'")):
        with pytest.raises(ValueError, match=match):
            grid.Experiment.from_dict(dict(d, pairs=bad), source="spec.yaml")


@pytest.mark.slow
def test_verify_finds_every_kind_of_damage_to_a_store(tmp_path, ckpts):
    from arb4wm.grid import store as st

    exp = grid.Experiment.from_dict(spec(ckpts, objectives=["policy_entropy"], eps=[0.0, 0.02]))
    store = tmp_path / "store"
    grid.run(exp, store=store, progress=False)
    cells = exp.cells()
    assert st.verify(store) == []  # a store the grid wrote is sound
    shas = {f"{c.victim}@{c.task}": c.victim_sha for c in cells}
    assert st.verify(store, shas=shas) == []
    a, b = (st.shard_path(c, store) for c in cells[:2])
    # a shard renamed onto another cell's name, a sidecar left alone, a temporary file, a stray
    b.with_suffix(".steps.npz").unlink()
    os.replace(a, b)
    (store / f".{a.stem}.parquet.tmp123").write_bytes(b"x")
    (store / "notes.txt").write_text("x")
    problems = st.verify(store)
    text = "\n".join(problems)
    assert f"{b.name}: its rows name cell ['{a.stem}']" in text
    assert f"{b.name}: its configuration gives the key {a.stem}" in text
    assert f"{a.stem}.steps.npz: a sidecar without its shard (an orphan)" in text
    assert "a temporary file left by a killed write" in text
    assert "notes.txt: not a file a results store holds" in text
    # an edited configuration (the eps of a stored row changed by hand) and another victim file
    import pandas as pd

    os.replace(b, a)
    (store / f".{a.stem}.parquet.tmp123").unlink()
    (store / "notes.txt").unlink()
    df = pd.read_parquet(a)
    df.assign(eps=0.5).to_parquet(a, index=False)
    problems = st.verify(store, shas={k: "0" * 64 for k in shas})
    assert any(p.startswith(f"{a.name}: its configuration gives the key") for p in problems)
    assert any("the zoo ships 000000000000" in p for p in problems)


# Cells whose keys are frozen: a stored shard is found by its key, so a change of how keys are
# made orphans every committed result. tests/data/cell_keys.json holds the keys as they are; a
# deliberate change bumps PROTOCOL_VERSION and replaces that file with the keys the failure
# prints.
GOLDEN_BASE = dict(victim="r2dreamer", task="dmc/reacher-easy", objective="policy_divergence",
                   optimizer="pgd", eps=0.08, mode="full", n=None, defense=None, adaptive=False,
                   source=None, seeds=(300, 301, 302), episode_frames=None, seed=0,
                   victim_sha="a" * 16)
GOLDEN_VARIANTS = {
    "clean": dict(eps=0.0),
    "pgd": {},
    "fgsm, 100 frames": dict(optimizer="fgsm", episode_frames=100),
    "random noise": dict(objective="random", optimizer="none"),
    "apgd, twice the iterations": dict(optimizer="apgd", iterations=20),
    "pgd, a step size": dict(alpha=0.01),
    "sparse:2": dict(mode="sparse", n=2),
    "jpeg, adaptive": dict(defense="jpeg", adaptive=True),
    "transfer from dreamer": dict(optimizer="mifgsm", source="dreamer", source_sha="b" * 16),
    "metaworld": dict(task="metaworld/reach", objective="value_suppression"),
}


def test_cell_keys_are_frozen_by_a_golden_file():
    import json
    from pathlib import Path

    golden = json.loads((Path(__file__).parent / "data" / "cell_keys.json").read_text())
    keys = {name: grid.Cell(**dict(GOLDEN_BASE, **v)).canonical().key
            for name, v in GOLDEN_VARIANTS.items()}
    assert grid.PROTOCOL_VERSION == golden["protocol"] and keys == golden["keys"], (
        f"cell keys changed (protocol {grid.PROTOCOL_VERSION}): every stored result is orphaned. "
        f"If deliberate, bump PROTOCOL_VERSION and write these keys to tests/data/cell_keys.json: "
        f"{json.dumps(dict(protocol=grid.PROTOCOL_VERSION, keys=keys))}")
    # the experiment builds the same cells: a sparse mode and a clean cell from a spec
    exp = grid.Experiment(name="g", victims=["r2dreamer"], tasks=["dmc/reacher-easy"],
                          objectives=["policy_divergence"], optimizers=["pgd"], eps=[0.0, 0.08],
                          modes=["sparse:2"], seeds=[300, 301, 302], checkpoints="zoo")
    made = {(c.eps, c.mode, c.n) for c in exp.cells()}
    assert made == {(0.0, "full", None), (0.08, "sparse", 2)}


STANDARD_STORE = __import__("pathlib").Path(__file__).resolve().parent.parent / "results" / \
    "standard"


def _standard_shards():
    import pandas as pd

    from arb4wm.grid import store as st

    return [(st.cell_of_shard(df), df) for df in
            (pd.read_parquet(p) for p in sorted(STANDARD_STORE.glob("*.parquet")))]


def test_the_committed_standard_store_is_sound():
    """results/standard/ (the standard profile's store, committed): every shard is named by its
    cell's key and unedited, no duplicate, orphan or temporary file, every victim the file the
    zoo ships, every shard of this protocol with the device, torch and CPU instruction set it
    ran on; STATUS.json, where present, names only notebooks."""
    import json

    from arb4wm import zoo
    from arb4wm.grid import store as st
    from arb4wm.reproduce import STATUS, notebooks

    assert STANDARD_STORE.is_dir(), "results/standard/ is the standard profile's store"
    shas = {f"{e['agent']}@{e['task']}": e["sha256"][:16] for e in zoo.entries()}
    assert st.verify(STANDARD_STORE, shas=shas) == []
    shards = _standard_shards()
    assert shards, "the committed store holds no shard"
    for cell, df in shards:
        assert df[["device", "torch", "cpu_capability"]].notna().all().all(), cell.key
        assert cell.episode_frames is None  # full length, always
    status = STANDARD_STORE / STATUS
    if status.exists():
        assert set(json.loads(status.read_text())["complete"]) <= set(notebooks())


@pytest.mark.slow
def test_two_committed_episodes_are_recomputed_bitwise():
    """One seed of two committed cells (the cheapest clean and attacked ones) computed again
    here gives the stored numbers exactly: an episode depends on its seed and cell only, not
    on its batch, on any CPU with AVX2 (the evaluator pins the instruction set)."""
    from arb4wm import _runtime, zoo
    from arb4wm.grid.executors import run_cell

    shards = _standard_shards()
    clean = [(c, d) for c, d in shards if c.eps == 0]
    attacked = [(c, d) for c, d in shards if c.eps > 0 and c.optimizer == "pgd"]
    assert clean and attacked, "the committed store has no clean or no PGD cell"
    cost = {"dmc": 0, "metaworld": 1}  # MetaWorld renders about 5x slower
    for cell, df in (min(clean, key=lambda x: cost[x[0].task.split("/")[0]]),
                     min(attacked, key=lambda x: (cost[x[0].task.split("/")[0]], x[0].eps))):
        seed = int(df.episode_seed.iloc[0])
        res = run_cell(cell, str(zoo.path(cell.victim, cell.task)), None, device="cpu",
                       seeds=[seed])
        ep = res.episodes[0]
        stored = df[df.episode_seed == seed].iloc[0]
        assert (ep["score"], ep["ret"]) == (stored.score, stored.ret), (
            f"{cell.victim} on {cell.task} {cell.objective}/{cell.optimizer} eps {cell.eps} seed "
            f"{seed}: recomputed {ep['score']!r}, stored {stored.score!r}, on "
            f"{_runtime.SETTINGS} (stored on {stored.cpu_capability})")


def test_a_store_may_keep_only_the_temporal_cells_sidecars_in_half_precision(tmp_path, ckpts):
    import json

    from arb4wm.grid import store as st

    store = tmp_path / "store"
    store.mkdir()
    (store / st.FORMAT).write_text(json.dumps(dict(steps="temporal", steps_dtype="float16")))
    exp = grid.Experiment.from_dict(spec(ckpts, objectives=["policy_entropy"], optimizers=["pgd"],
                                         eps=[0.0, 0.02], modes=["full", "first_half"]))
    grid.run(exp, store=store, progress=False)
    full = [c for c in exp.cells() if c.mode == "full" and c.eps > 0][0]
    half = [c for c in exp.cells() if c.mode == "first_half"][0]
    assert not st.shard_path(full, store).with_suffix(".steps.npz").exists()
    steps = grid.load_steps(half, store)
    assert steps["policy_kl"].dtype == np.float16 and steps["policy_kl"].shape[0] == 2
    assert grid.pending(exp, store) == [] and st.verify(store) == []  # nothing missing
    with pytest.raises(ValueError, match="its FORMAT.json keeps steps='temporal'"):
        grid.load_steps(full, store)
    # a kept sidecar that goes missing is still a damaged shard
    st.shard_path(half, store).with_suffix(".steps.npz").unlink()
    assert grid.pending(exp, store, report=lambda m: None) == [half]
    assert any("no per-step sidecar, which this store keeps" in p for p in st.verify(store))
    (store / st.FORMAT).write_text(json.dumps(dict(steps="some")))
    with pytest.raises(ValueError, match="steps 'some'; valid: all, temporal, none"):
        st.store_format(store)


def test_the_standard_stores_data_card_documents_every_column_and_array():
    """results/standard/README.md (read without arb4wm) names every column of the committed
    shards and every array of their sidecars, so a schema change cannot leave it behind."""
    import re

    card = (STANDARD_STORE / "README.md").read_text()
    documented = set(re.findall(r"`([a-z_0-9]+)`", card))
    shards = _standard_shards()
    assert shards
    for cell, df in shards:
        missing = set(df.columns) - documented
        assert not missing, f"{cell.key}: columns {sorted(missing)} are not in the data card"
    for side in sorted(STANDARD_STORE.glob("*.steps.npz"))[:3]:
        with np.load(side) as d:
            assert set(d.files) <= documented, sorted(set(d.files) - documented)
