"""The ``arb4wm`` command line."""
from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path


def _cmd_tasks(args) -> int:
    from .bench import format_table
    from .envs import TASKS

    rows = [dict(id=t.id, name=t.name, suite=t.suite, frames=t.max_frames,
                 steps=t.max_frames // 2, camera=str(t.camera)) for t in TASKS.values()]
    print(format_table(rows, [("id", "task id", "s"), ("name", "paper name", "s"),
                              ("frames", "frames", "d"), ("steps", "agent steps", "d"),
                              ("camera", "camera", "s")]))
    return 0


def _warn_if_busy() -> None:
    from .bench import busy_warning

    line = busy_warning()
    if line:
        print(line, flush=True)


def _cmd_bench_envs(args) -> int:
    from . import _runtime
    from .bench import bench_envs, format_table

    task_ids = args.tasks or ["dmc/reacher-easy", "dmc/walker-walk", "metaworld/reach",
                              "metaworld/plate-slide-back"]
    _warn_if_busy()
    looks = [x for x in args.render.split(",") if x]
    print(f"# arb4wm bench envs: {args.steps} agent steps, pool of {args.envs}, "
          f"{os.cpu_count()} cores, {_runtime.SETTINGS}, render looks {','.join(looks)}")
    rows = bench_envs(task_ids, steps=args.steps, envs=args.envs, workers=args.workers,
                      looks=looks, pool=not args.no_pool)
    cols = [("task", "task", "s"), ("render", "render", "s"),
            ("render_ms", "render ms/frame", ".1f"), ("single_fps", "one env (steps/s)", ".1f")]
    cols += [("naive_render_ms", "library's render ms/frame", ".1f"),
             ("camera_ratio", "ours: speed-up", ".2f"),
             ("setup_own_s", f"{args.envs} envs' first frames, own contexts (s)", ".2f"),
             ("setup_shared_s", "one shared context (s)", ".2f"),
             ("setup_ratio", "shared: speed-up", ".2f")]
    if not args.no_pool:
        cols += [("pool_fps", "pool (steps/s)", ".1f"), ("workers", "workers", "d"),
                 ("ratio", "pool / one", ".2f")]
    if any(r["render"] != "default" for r in rows):
        cols += [("speedup", "render speed-up vs default", ".2f"),
                 ("changed", "pixels changed", ".2%"), ("max_change", "max change", "d")]
    print(format_table(rows, cols))
    for family in sorted({r["family"] for r in rows}):
        for look in dict.fromkeys(r["render"] for r in rows if r["family"] == family):
            fam = [r for r in rows if r["family"] == family and r["render"] == look]
            single = sum(r["single_fps"] for r in fam) / len(fam)
            line = f"{family} ({look}): one env {single:.1f} steps/s"
            if not args.no_pool:
                pooled = sum(r["pool_fps"] for r in fam) / len(fam)
                line += f", pool {pooled:.1f} steps/s, ratio {pooled / single:.2f}"
            print(line)
    return 0


def _parse_seeds(text: str) -> list[int]:
    """``"40-45,48"`` -> [40, ..., 45, 48]; a bad item is named."""
    seeds = []
    for item in str(text).split(","):
        lo, dash, hi = str(item).strip().partition("-")
        try:
            a, b = int(lo), int(hi if dash else lo)
        except ValueError:
            raise SystemExit(f"seeds {item!r}: expected an integer or a range A-B") from None
        if b < a:
            raise SystemExit(f"seeds {item!r}: the range is empty")
        seeds += range(a, b + 1)
    return seeds


def _cmd_zoo_train(args) -> int:
    from .envs import tasks as all_tasks
    from .zoo import EVAL_SEEDS, VALIDATION_SEEDS
    from .zoo import cluster

    agents = args.agents.split(",") if args.agents else None
    if agents is None:
        from .agents import AGENTS

        agents = list(AGENTS)
    tasks = (all_tasks() if args.tasks == "paper" else
             all_tasks(args.tasks.split(":", 1)[1]) if args.tasks.startswith("paper:") else
             args.tasks.split(","))
    jobs = cluster.plan(agents, tasks, _parse_seeds(args.seeds), args.preset, args.steps)
    from .notebook import REPO

    args.runs = args.runs or str(REPO / "runs" / args.preset)
    args.zoo = args.zoo or str(Path(args.runs) / "zoo")
    options = _parse_overrides(args.set)
    overrides = {k: options.pop(k) for k in list(options)
                 if k not in cluster.trainer_settings()}  # the rest are preset values
    if overrides:
        options["overrides"] = overrides
    if args.dry_run:
        info = cluster.dry_run(jobs, measure=not args.no_measure, device=args.device,
                               options=options)
        from .bench import format_table

        cols = [("job", "job", "s"), ("preset", "preset", "s"), ("frames", "frames", "d"),
                ("updates", "updates", "d"), ("num_cpus", "CPUs", "d"), ("num_gpus", "GPUs", "d")]
        if "estimate_h" in info:
            cols += [("s_per_update", "s/update", ".2f"), ("train_sps", "steps/s", ".3f"),
                     ("estimate_h", "est. h", ".1f")]
        print(format_table(info["jobs"], cols))
        t = info["total"]
        line = (f"{t['jobs']} jobs, {t['updates']} updates in all; each job asks for its row's "
                f"CPUs and GPUs ({t['num_cpus']} CPUs and {t['num_gpus']} GPUs to run all at "
                f"once)")
        if "estimate_h" in info:
            line += (f"; estimated {info['estimate_h']:.0f} h of job time in all, measured "
                     f"{info['measured']}")
        print(line)
        return 0
    if args.status:
        rows = cluster.status(jobs, args.runs, args.zoo)
        print(cluster.format_status(rows))
        return 0
    export = dict(seeds=list(EVAL_SEEDS), episode_frames=args.export_frames,
                  validation_seeds=list(VALIDATION_SEEDS))
    out = cluster.train_set(jobs, args.runs, args.zoo, address=args.address, options=options,
                            export=export, report_every=args.report_every)
    print(f"arb4wm zoo train: {len(out['trained'])} jobs trained, {len(out['exported'])} "
          f"victims exported into {args.zoo}; {len(out['restarts'])} jobs restarted after a "
          f"lost node", file=sys.stderr)
    return 0


def _gate_rows(entries, frames):
    from . import zoo

    rows = []
    for e in entries:
        g = zoo.gate_result(e, frames)
        rows.append(dict(agent=e["agent"], task=e["task"],
                         **({} if g is None else dict(
                             mean=g["mean"], lower=g["lower"], baseline=g["baseline"],
                             bar=g["bar"], method=g["method"],
                             ok="pass" if g["passed"] else "FAIL",
                             clears="yes" if g["clears_baseline"] else "no"))))
    return rows


GATE_COLUMNS = [("agent", "agent", "s"), ("task", "task", "s"), ("mean", "clean", ".3f"),
                ("lower", "95% lower bound", ".3f"), ("method", "bound", "s"),
                ("baseline", "better baseline", ".3f"), ("bar", "bar", ".3f"),
                ("ok", "gate", "s"), ("clears", "bound > baseline", "s")]


def _cmd_zoo_gate(args) -> int:
    """Judge the shipped victims on the gate block, one at a time, each recorded as it is
    measured (a killed run resumes where it stopped: judged victims are skipped)."""
    from . import seeds as blocks
    from . import zoo
    from .bench import format_table

    frames = args.frames
    todo = [e for e in zoo.entries(args.zoo)
            if (not args.agents or e["agent"] in args.agents.split(","))
            and (not args.tasks or e["task"] in args.tasks.split(","))]
    if not todo:
        raise SystemExit(f"arb4wm zoo gate: no victim of the zoo matches --agents {args.agents} "
                         f"--tasks {args.tasks}")
    for i, e in enumerate(todo):
        if zoo.gate_result(e, frames) is not None and not args.again:
            continue
        rec = zoo.gate(e["agent"], e["task"], zoo_dir=args.zoo, episode_frames=frames,
                       progress=True)
        print(f"[{i + 1}/{len(todo)}] {e['agent']} on {e['task']}: clean {rec['mean']:.3f}, "
              f"lower bound {rec['lower']:.3f} ({rec['method']}) against the bar {rec['bar']:.3f}"
              f": {'pass' if rec['passed'] else 'FAIL'}", flush=True)
    keys = {(t["agent"], t["task"]) for t in todo}
    entries = [e for e in zoo.entries(args.zoo) if (e["agent"], e["task"]) in keys]
    print(f"# the gate block {blocks.GATE}: {len(blocks.GATE_SEEDS)} episodes of "
          f"{'full length' if frames is None else f'{frames} frames'}, policy mean; a victim "
          f"passes when the one-sided {zoo.GATE_CONFIDENCE:.0%} lower bound of its clean score "
          f"clears the bar (the better blind baseline on the same seeds + the task's margin)")
    print(format_table(_gate_rows(entries, frames), GATE_COLUMNS))
    return 0


def _cmd_zoo(args) -> int:
    import numpy as np

    from . import zoo
    from .bench import format_table

    if args.zoo_cmd == "train":
        return _cmd_zoo_train(args)
    if args.zoo_cmd == "baselines":
        recs = [zoo.record_baselines(t, zoo_dir=args.zoo, seeds=_parse_seeds(args.seeds),
                                     progress=True) for t in args.tasks]
        print(f"# baselines on seeds {args.seeds}, full-length episodes, recorded in "
              f"{args.zoo or zoo.ZOO_DIR}/manifest.json")
        print(format_table([dict(task=r["task"], random=float(np.mean(r["random"])),
                                 zero=float(np.mean(r["zero"])), bar=r["bar"]) for r in recs],
                           [("task", "task", "s"), ("random", "random", ".3f"),
                            ("zero", "do-nothing", ".3f"), ("bar", "competence bar", ".3f")]))
        return 0
    if args.zoo_cmd == "gate":
        return _cmd_zoo_gate(args)
    if args.zoo_cmd == "add":
        if args.best and args.select not in (None, "best"):
            raise SystemExit(f"arb4wm zoo add: --best and --select {args.select} disagree")
        checkpoint = {"latest": "checkpoint.pt", "best": "best.pt", "validation": "validation",
                      None: "best.pt" if args.best else "checkpoint.pt"}[args.select]
        if args.validation_seeds is not None and checkpoint != "validation":
            raise SystemExit("arb4wm zoo add: --validation-seeds needs --select validation")
        seeds = (zoo.VALIDATION_SEEDS if args.validation_seeds is None
                 else _parse_seeds(args.validation_seeds))
        refused = []
        for run in args.runs:
            try:
                e, installed = zoo.add(run, checkpoint=checkpoint, progress=True,
                                       validation_seeds=seeds, zoo_dir=args.zoo,
                                       competent_only=args.competent_only,
                                       allow_overlap=args.allow_overlap), True
            except zoo.NotCompetent as err:
                e, installed = err.record, False
                refused.append(str(err))
            if checkpoint == "validation":
                for c in e["selected"]["candidates"]:
                    print(f"  candidate {c['file']} (step {c['step']}): periodic "
                          + ("-" if c["periodic_score"] is None else f"{c['periodic_score']:.3f}")
                          + f", validation {c['validation_score']:.3f}"
                          + ("  <- chosen" if c["step"] == e["selected"]["step"] else ""))
            unsel = (f"{e['clean_score_unselected']:.3f} on the seeds that did not choose it, "
                     f"competent: {'yes' if e['competent'] else 'no'}")
            if not installed:
                print(f"refused {e['agent']} on {e['task']}: clean {e['clean_score']:.3f}, {unsel}")
                continue
            print(f"added {e['agent']} on {e['task']}: clean {e['clean_score']:.3f} over seeds "
                  f"{e['eval_seeds'][0]}-{e['eval_seeds'][-1]} (random {e['baseline_random']:.3f}, "
                  f"zero {e['baseline_zero']:.3f}; {unsel}); {e['bytes'] / 1e6:.1f} MB -> "
                  f"{e['file']}")
        if refused:
            raise SystemExit("arb4wm zoo add: " + "; ".join(refused))
        return 0
    # unselected: the score over the seeds that did not select the checkpoint (older entries:
    # no selection, so the same as clean)
    from .analysis import published_at

    def dv3(e):  # the published Dreamer score at the same training frames (V3 DMC, V2 MetaWorld)
        ref = published_at(e["task"], e["frames"])
        return "-" if ref is None else f"{ref[1]:.3f} ({ref[0].replace('Dreamer', '')})"

    from .analysis import FLOOR_FRACTION, convergence_floor
    from .seeds import GATE_SEEDS

    def gated(e):  # the competence gate on the gate block and the convergence floor
        g, fl = zoo.gate_result(e, None), convergence_floor(e["task"])
        out = dict(floor=fl[1] if fl else float("nan"), plateau=fl[0] if fl else float("nan"))
        if g is None:
            return dict(out, gate_verdict="-", floor_ok="-", gate_mean=float("nan"),
                        gate_lower=float("nan"))
        return dict(out, gate_verdict="pass" if g["passed"] else "FAIL", gate_mean=g["mean"],
                    gate_lower=g["lower"],
                    floor_ok="-" if fl is None else ("yes" if g["mean"] >= fl[1] else "no"))

    rows = [dict({"clean_score_unselected": e["clean_score"], "render": "default"},
                 **{k: v for k, v in e.items() if k != "gate"}, **gated(e),
                 mb=e["bytes"] / 1e6, hours=e["wall_s"] / 3600,
                 ok="yes" if e["competent"] else "NO", dv3=dv3(e),
                 flag="yes" if zoo.selection_overlap(e) else "no",
                 # how many competence gates (each a look at seeds 20-39) it took; entries
                 # exported before refusals were recorded: not known ("-")
                 tries=str(e["gate_attempts"]) if "gate_attempts" in e else "-",
                 upgraded=(f"from {e['init']['frames']} frames"
                           if e.get("init") else "no"),
                 cpu_h="-" if e.get("cpu_s") is None else f"{e['cpu_s'] / 3600:.2f}")
            for e in zoo.entries()]
    if not rows:
        print("the zoo is empty")
        return 0
    print(f"# arb4wm zoo: {len(rows)} victims in {zoo.ZOO_DIR}; clean normalised score over "
          f"seeds 20-39, full-length episodes; competent = beats the better baseline by "
          f">= {zoo.COMPETENCE_MARGIN} (MetaWorld: success rate, by >= {zoo.METAWORLD_MARGIN}); "
          f"gate: the one-sided {zoo.GATE_CONFIDENCE:.0%} lower bound of the clean score on "
          f"the gate block (seeds {GATE_SEEDS[0]}-{GATE_SEEDS[-1]}, full length) against the "
          f"bar on the same seeds (arb4wm zoo gate; '-': not judged yet); floor: "
          f"{FLOOR_FRACTION} x the published plateau, against the gate block's clean score")
    print(format_table(rows, [("agent", "agent", "s"), ("task", "task", "s"),
                              ("preset", "preset", "s"), ("steps", "steps", "d"),
                              ("hours", "train h", ".2f"), ("clean_score", "clean", ".3f"),
                              ("clean_score_unselected", "unselected", ".3f"),
                              ("baseline_random", "random", ".3f"),
                              ("baseline_zero", "zero", ".3f"), ("ok", "competent", "s"),
                              ("dv3", "published Dreamer same frames", "s"),
                              ("gate_mean", "gate clean", ".3f"),
                              ("gate_lower", "gate 95% lower", ".3f"), ("gate_verdict", "gate", "s"),
                              ("plateau", "published plateau", ".3f"),
                              ("floor", "floor", ".3f"), ("floor_ok", ">= floor", "s"),
                              ("frames", "frames", "d"), ("upgraded", "upgraded", "s"),
                              ("cpu_h", "CPU h (run)", "s"),
                              ("flag", "chosen on reported seeds", "s"),
                              ("tries", "gate tries", "s"), ("render", "render", "s"),
                              ("mb", "MB", ".1f")]))
    history = zoo.history()
    if history:
        print(f"\nreplaced by an upgrade (not shipped): " + "; ".join(
            f"{h['agent']}@{h['task']} at {h.get('frames')} frames, clean "
            f"{h.get('clean_score', float('nan')):.3f} ({h.get('replaced_at', '?')})"
            for h in history))
    return 0


def _cmd_reproduce(args) -> int:
    from .reproduce import NotebookFailed, plan, run

    overrides = {k: v for k, v in (("checkpoints", args.checkpoints), ("store", args.store))
                 if v is not None} or None
    if not args.dry_run and (args.estimate or args.fresh):
        print("arb4wm reproduce: --estimate and --fresh plan a run; add --dry-run (a real run "
              "always uses the notebooks' store)", file=sys.stderr)
        return 2
    if args.cells_only:
        from . import grid as _grid
        from .reproduce import compute, status

        try:
            done = compute(args.profile, only=args.only, workers=args.workers,
                           overrides=overrides)
        except _grid.CellsFailed as err:
            print(f"arb4wm reproduce: {err}", file=sys.stderr)
            return 1
        st = status(args.profile, overrides)
        for name, n in done.items():
            row = st["notebooks"][name]
            print(f"{name}: {n} cells computed; {row['pending']} of {row['cells']} missing")
        return 0
    if args.dry_run:
        import tempfile

        from .bench import busy_warning, format_table

        extra = dict(overrides or {}, **{k: v for k, v in (("executor", args.executor),
                                                           ("workers", args.workers))
                                         if v is not None})
        with tempfile.TemporaryDirectory(prefix="arb4wm-empty-store-") as empty:
            if args.fresh:
                extra["store"] = empty
            warn = busy_warning() if args.estimate else None
            rows = plan(args.profile, only=args.only, overrides=extra, measure=args.estimate)
        grids = [r for r in rows if r["grid"]]
        print(f"# arb4wm reproduce --profile {args.profile} --dry-run: the grid notebooks' cells "
              f"and the work the missing ones take (nothing is computed"
              f"{'; as from an empty results store' if args.fresh else ''})")
        columns = [("notebook", "notebook", "s"), ("pairs", "victim-task pairs", "d"),
                   ("cells", "cells", "d"), ("pending", "to compute", "d"),
                   ("episodes", "episodes", "d"), ("agent_steps", "agent steps to run", "d"),
                   ("gradient_passes", "batched gradient passes to run", "d")]
        if args.estimate:
            for r in grids:
                r.setdefault("estimate_s", 0.0)
            columns += [("estimate_s", "grid s, one worker", ".0f")]
            if all("wall_s" in r or not r["pending"] for r in grids):
                for r in grids:
                    r.setdefault("wall_s", 0.0)
                columns += [("wall_s", "grid s, wall", ".0f")]
        print(format_table(grids, columns))
        for r in grids:
            if "why" in r:
                print(f"{r['notebook']}: no cells yet: {r['why']}")
        others = [r["notebook"] for r in rows if not r["grid"]]
        if others:
            print(f"without a grid of their own: {', '.join(others)}")
        if args.estimate:
            wall = sum(r.get("wall_s", 0.0) for r in grids)
            print(f"estimated grid time {wall / 60:.1f} min wall (the cells only: not the kernels, "
                  f"bootstrap, plots or the notebooks without a grid; from costs measured here, "
                  f"each on one core, as many processes measuring side by side as a notebook "
                  f"has workers)")
            if warn:
                print(warn)
        return 0
    t0 = __import__("time").time()
    try:
        if args.address:  # the notebooks' kernels join this cluster (Ray reads RAY_ADDRESS)
            os.environ["RAY_ADDRESS"] = args.address
        records = run(args.profile, only=args.only, executor=args.executor, workers=args.workers,
                      overrides=overrides)
    except NotebookFailed as err:
        print(f"arb4wm reproduce: {err}", file=sys.stderr)
        return 1
    total = __import__("time").time() - t0
    for r in records:
        print(f"{r['notebook']:<28} {r['seconds']:>7.0f} s  {r['output']}")
    print(f"{len(records)} notebooks in {total / 60:.1f} min; figures in figures/{args.profile}/ "
          f"(wall times per notebook in figures/{args.profile}/timings.json)")
    return 0


def _cmd_ui(args) -> int:
    import shutil
    import subprocess
    import tempfile

    from .notebook import REPO, served_notebook

    if not 1 <= args.port <= 65535:
        raise ValueError(f"--port {args.port}: expected a TCP port in 1-65535")
    import socket

    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as probe:  # served there, or nowhere
        try:
            probe.bind((args.host, args.port))
        except OSError as err:
            raise ValueError(f"--port {args.port}: {args.host}:{args.port} is in use by another "
                             f"server ({err.strerror}); expected a free port (e.g. --port "
                             f"{args.port + 1})") from None
    voila = shutil.which("voila")
    if voila is None:
        raise ValueError("arb4wm ui needs Voila: pip install voila ipywidgets")
    url = f"http://{args.host}:{args.port}/"
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join([str(REPO), *filter(None, [env.get("PYTHONPATH")])])
    with tempfile.TemporaryDirectory(prefix="arb4wm-ui-") as folder:
        nb = served_notebook(folder)
        cmd = [voila, str(nb), "--no-browser", f"--port={args.port}", f"--Voila.ip={args.host}",
               "--Voila.port_retries=0",  # the printed URL is where it serves, or it stops
               "--show_tracebacks=True"]
        print(f"ARB4WM testing interface: {url}  (Ctrl-C stops it)", flush=True)
        try:
            return subprocess.call(cmd, env=env)
        except KeyboardInterrupt:
            return 0


def _parse_overrides(items) -> dict:
    """``--set key=value`` pairs; values parsed as YAML scalars (numbers, strings, lists)."""
    import yaml

    out = {}
    for item in items or []:
        key, sep, value = item.partition("=")
        if not sep or not key:
            raise SystemExit(f"--set / --retune expect key=value, got {item!r}")
        out[key.strip()] = yaml.safe_load(value)
    return out


def oversubscription(ncpu: int, threads: int | None, busy: float | None) -> str | None:
    """The warning ``arb4wm train`` prints when its torch threads (``threads``; None: every
    core) and the cores other processes keep busy (``busy``, None: none measured) add up to more
    than the machine's ``ncpu``; None when they fit, or when there is nothing better to suggest
    than what was asked for (an explicit count at or below the suggestion). Pure: the caller
    measures the machine, the tests give the numbers."""
    want = threads or ncpu
    if ncpu < 2 or busy is None or want + busy <= ncpu + 0.5:
        return None
    suggest = max(1, ncpu - round(busy))
    if threads is not None and threads <= suggest:
        return None
    asked = f"--threads {threads}" if threads else "no --threads"
    return (f"other processes keep {busy:.1f} of {ncpu} cores busy and this run takes {want} "
            f"({asked}): oversubscribed torch threads slow both down many times over (17x "
            f"measured, docs/guide.md); pass --threads {suggest}")


def _warn_if_oversubscribed(device: str, threads: int | None, busy=None) -> None:
    """Warn (see :func:`oversubscription`) on a CPU device; ``busy``: the machine's reading
    (default: :func:`arb4wm.bench.busy_cores` over one second)."""
    import warnings

    from .agents import resolve_device

    ncpu = os.cpu_count() or 1
    if ncpu < 2 or resolve_device(device).type != "cpu":
        return
    if busy is None:
        from .bench import busy_cores

        busy = busy_cores(1.0)
    line = oversubscription(ncpu, threads, busy)
    if line:
        warnings.warn(line, stacklevel=2)


def _parse_stop_flat(text):
    if text is None:
        return None
    try:
        frames, delta = text.split(":")
        return int(frames), float(delta)
    except ValueError:
        raise ValueError(f"--stop-flat {text!r}: expected FRAMES:DELTA, e.g. 50000:0.05") from None


def _cmd_train(args) -> int:
    from .train import train

    if args.threads is not None and args.threads < 1:
        raise ValueError(f"--threads {args.threads}: expected an integer >= 1 (leave it out for "
                         f"every core)")
    _warn_if_oversubscribed(args.device, args.threads)
    try:
        ck = train(args.agent, args.task, preset=args.preset, steps=args.steps, out=args.out,
               resume=args.resume, seed=args.seed, device=args.device,
               train_ratio=args.train_ratio, eval_every=args.eval_every,
               eval_episodes=args.eval_episodes, eval_frames=args.eval_frames,
               episode_frames=args.episode_frames, prefill=args.prefill,
               checkpoint_every=args.checkpoint_every, threads=args.threads,
               compile=args.compile, keep_candidates=args.keep_candidates, render=args.render,
               overrides=_parse_overrides(args.set), retune=_parse_overrides(args.retune),
               init=args.init, workers=args.workers,
               stop_flat=_parse_stop_flat(args.stop_flat))
    except KeyboardInterrupt:
        print(f"stopped; progress saved in {args.out} (continue with --resume)", file=sys.stderr)
        return 130
    last = ck.curve[-1] if ck.curve else {}
    print(f"trained {args.agent} on {args.task}: {ck.config['steps']} agent steps, "
          f"{last.get('updates', 0)} updates, eval score {last.get('score', float('nan')):.3f}; "
          f"checkpoint {args.out}/checkpoint.pt")
    return 0


def _cmd_bench_train(args) -> int:
    from .bench import bench_train, format_table

    _warn_if_busy()
    print(f"# arb4wm bench train: {args.agent} on {args.task}, {args.updates} timed updates, "
          f"{args.steps} collection steps, {os.cpu_count()} cores")
    rows = bench_train(args.presets, args.agent, args.task, args.updates, args.steps, args.device,
                       compile=args.compile)
    if args.compile:
        print(format_table(rows, [
            ("preset", "preset", "s"), ("device", "device", "s"),
            ("s_per_update", "eager s / update", ".3f"),
            ("compiled_s_per_update", "compiled s / update", ".3f"),
            ("compile_speedup", "speed-up", ".2f"), ("compile_s", "compile (s, once)", ".0f")]))
        print()
    print(format_table(rows, [
        ("preset", "preset", "s"), ("device", "device", "s"), ("params", "params (M)", ".2f"),
        ("batch", "batch", "s"), ("s_per_update", "s / update", ".3f"),
        ("updates_per_s", "updates/s", ".2f"), ("collect_sps", "collect (env steps/s)", ".1f"),
        ("floor_sps", "env-only floor", ".1f"), ("collect_ratio", "collect / floor", ".2f"),
        ("train_ratio", "train ratio", ".0f"), ("train_sps", "training (env steps/s)", ".1f")]))
    return 0


def _cmd_bench_attack(args) -> int:
    from .bench import bench_attack

    _warn_if_busy()
    r = bench_attack(args.episodes, args.episode_frames, args.task, device=args.device)
    print(f"# arb4wm bench attack: PGD-10, tiny r2dreamer, {args.task}, {r['steps']} agent "
          f"steps per episode, device {r['device']}, {os.cpu_count()} cores")
    print(f"lockstep E={r['episodes']}: {r['lockstep_sps']:.2f} attacked steps/s")
    print(f"the same without row padding (nets.ROW_BLOCK = 1, batch-size-dependent rounding): "
          f"{r['unpadded_sps']:.2f} steps/s; padding costs {r['padding_cost']:.2f}x")
    print(f"APGD, 10 iterations, one start, lockstep E={r['episodes']}: {r['apgd_sps']:.2f} "
          f"attacked steps/s ({r['apgd_ratio']:.2f}x PGD-10's speed)")
    print(f"E=1 (one episode at a time, the naive way): {r['naive_sps']:.2f} attacked steps/s")
    print(f"speed-up lockstep / naive: {r['speedup']:.2f}x")
    print(f"floor (env step {r['env_ms']:.0f} ms + 10 x fwd/bwd {r['grad_ms']:.0f} ms, per "
          f"batch of {r['episodes']}): {r['floor_sps']:.2f} steps/s; ours is "
          f"{r['overhead']:.2f}x the floor")
    return 0


def _cmd_bench_grid(args) -> int:
    from .bench import bench_grid

    _warn_if_busy()
    r = bench_grid(workers=args.workers, agent_name=args.agent, task_id=args.task)
    print(f"# arb4wm bench grid: zoo {args.agent} on {args.task}, {r['cells']} cells, "
          f"{r['episodes']} episodes of {r['episode_frames']} frames, fresh stores, {os.cpu_count()} cores")
    print(f"in this process (workers=0): {r['in_process_s']:.1f} s")
    print(f"workers={r['workers']}: {r['workers_s']:.1f} s (start-up included)")
    print(f"speed-up: {r['speedup']:.2f}x; identical episodes: {r['identical']}")
    return 0 if r["identical"] else 1


def _cmd_bench_cells(args) -> int:
    from .bench import bench_cells, format_table

    _warn_if_busy()
    tasks = args.task or ["dmc/reacher-easy", "metaworld/reach"]
    rows = [bench_cells(args.agent, task, rows=args.batch_rows) for task in tasks]
    print(f"# arb4wm bench cells: zoo {args.agent}, notebook 02's quick cells per task (clean, "
          f"5 objectives and random noise, PGD, eps 0.08, {rows[0]['episodes'] // rows[0]['cells']} "
          f"seeds, {rows[0]['episode_frames']} frames), fresh stores, one core")
    print(format_table(rows, [("task", "task", "s"), ("cells", "cells", "d"),
                              ("batches", "batches", "d"),
                              ("one_at_a_time_s", "one cell at a time (s)", ".1f"),
                              ("batched_s", "batched (s)", ".1f"), ("speedup", "speed-up", ".2f"),
                              ("identical", "identical episodes", "")]))
    return 0 if all(r["identical"] for r in rows) else 1


def _cmd_strength(args) -> int:
    from . import zoo
    from .bench import format_table
    from .io import load_victim
    from .strength import attained_summary, objective_attained

    victim = (load_victim(args.checkpoint, device=args.device) if args.checkpoint
              else zoo.load(args.agent, args.task, device=args.device))
    seeds = _parse_seeds(args.seeds)
    variants = {o: dict(optimizer=o) for o in args.optimizers}
    for k in args.latent_samples or []:  # the same optimizers with EOT over z_t (k draws)
        if k < 2:
            raise SystemExit(f"arb4wm strength: --latent-samples {k}: give counts >= 2 (1 is "
                             "each optimizer as it is)")
        variants.update({f"{o}-z{k}": dict(optimizer=o, latent_samples=k)
                         for o in args.optimizers})
    rows = objective_attained(victim, args.task, args.objective, args.eps,
                              optimizers=variants, seeds=seeds,
                              episode_frames=args.episode_frames, samples=args.samples,
                              seed=args.seed, progress=True)
    against = "pgd" if "pgd" in args.optimizers else args.optimizers[0]
    s = attained_summary(rows, against=against).to_dict("records")
    print(f"# arb4wm strength: {args.checkpoint or args.agent} on {args.task}, "
          f"{args.objective}, eps {args.eps:g}: the objective's expected value "
          f"({args.samples} fresh latent draws) on the states of clean play, seeds "
          f"{args.seeds}, {len(set(zip(rows.episode_seed, rows.t)))} states")
    print(format_table(s, [("optimizer", "optimizer", "s"), ("mean", "mean objective", ".4f"),
                           ("gain", "gain over the clean frame", ".4f"),
                           (f"share_ge_{against}", f"share of states >= {against}", ".2f")]))
    return 0


def _cmd_indicators(args) -> int:
    from . import zoo
    from .indicators import INDICATORS, failing, indicators, indicators_markdown
    from .io import load_victim

    victim = (load_victim(args.checkpoint, device=args.device) if args.checkpoint
              else zoo.load(args.agent, args.task, device=args.device))
    checks = args.checks or list(INDICATORS)
    df = indicators(victim, args.task, args.objective, args.eps, optimizer=args.optimizer,
                    steps=args.steps, seeds=_parse_seeds(args.seeds),
                    episode_frames=args.episode_frames, samples=args.samples, seed=args.seed,
                    every=args.every, checks=checks, unbounded_steps=args.unbounded_steps,
                    progress=True)
    print(f"# arb4wm indicators: {args.checkpoint or args.agent} on {args.task}, "
          f"{args.objective}, {args.optimizer} eps {args.eps:g}, seeds {args.seeds}")
    print(indicators_markdown(df), end="")
    return 1 if args.strict and failing(df) else 0


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="arb4wm", description=__doc__)
    sub = p.add_subparsers(dest="command", required=True)

    t = sub.add_parser("tasks", help="list the 20 benchmark tasks")
    t.set_defaults(func=_cmd_tasks)

    tr = sub.add_parser("train", help="train a victim (resumable)")
    tr.add_argument("--agent", required=True, help="dreamer | r2dreamer | infonce | dreamerpro")
    tr.add_argument("--task", required=True, help="a task id (arb4wm tasks)")
    tr.add_argument("--preset", default="tiny", help="tiny | paper")
    tr.add_argument("--steps", type=int, required=True, help="agent steps (2 frames each)")
    tr.add_argument("--out", required=True, help="run directory")
    tr.add_argument("--resume", action="store_true", help="continue the run in --out")
    tr.add_argument("--seed", type=int, default=0)
    tr.add_argument("--device", default="auto", help="auto | cpu | cuda")
    tr.add_argument("--train-ratio", type=float, default=None, help="replayed steps per env step")
    tr.add_argument("--eval-every", type=int, default=None, help="agent steps between evals")
    tr.add_argument("--eval-episodes", type=int, default=None)
    tr.add_argument("--eval-frames", type=int, default=None, help="eval episode length")
    tr.add_argument("--episode-frames", type=int, default=None, help="training episode length")
    tr.add_argument("--prefill", type=int, default=None, help="random steps before updates")
    tr.add_argument("--checkpoint-every", type=float, default=600.0, help="seconds")
    tr.add_argument("--threads", type=int, default=None, help="torch CPU threads (default: all cores)")
    tr.add_argument("--compile", action="store_true",
                    help="torch.compile the RSSM transition (arb4wm bench train --compile "
                         "measures whether it pays)")
    tr.add_argument("--keep-candidates", type=int, default=5, metavar="K",
                    help="keep the weights of the K best periodic evaluations in "
                         "OUT/candidates/ for `arb4wm zoo add --select validation` (0: none)")
    tr.add_argument("--render", default="zoo", metavar="LOOK",
                    help="render look (zoo: the zoo's look for the task; default: the task's "
                         "own; or a look of arb4wm.envs.RENDER_LOOKS), recorded in the victim")
    tr.add_argument("--set", action="append", metavar="KEY=VALUE",
                    help="override a preset field (repeatable), e.g. --set lr=1e-3")
    tr.add_argument("--retune", action="append", metavar="KEY=VALUE",
                    help="with --resume: change lr or entropy from now on (recorded), "
                         "e.g. --retune lr=1e-4")
    tr.add_argument("--workers", type=int, default=None,
                    help="env worker processes (default: one per core, at most one per env; "
                         "0: in this process, as a one-core background job wants)")
    tr.add_argument("--stop-flat", default=None, metavar="FRAMES:DELTA",
                    help="stop early when the periodic evaluation has not risen by DELTA over "
                         "the last FRAMES frames, e.g. 50000:0.05 (recorded in the run)")
    tr.add_argument("--init", default=None, metavar="CHECKPOINT",
                    help="start a fresh run from this victim's weights (e.g. the zoo's .pt): "
                         "fresh optimizer and prefill, steps counting on from the victim's, "
                         "recorded in the run; with --resume, an existing run resumes instead")
    tr.set_defaults(func=_cmd_train)

    ev = sub.add_parser("evaluate", help="compute the missing cells of an experiment spec")
    ev.add_argument("spec", help="a YAML experiment spec (see params/)")
    ev.add_argument("--executor", default="local", help="local | ray")
    ev.add_argument("--workers", type=int, default=0, help="local worker processes (0: here)")
    ev.add_argument("--address", default=None, help="Ray cluster address (default: local)")
    ev.add_argument("--store", default=None, help="results folder (default: $ARB4WM_RESULTS "
                    "or results/)")
    ev.add_argument("--dry-run", action="store_true", help="print cells, episodes and cost")
    ev.add_argument("--batch-rows", type=int, default=None, metavar="N",
                    help="local executor: cells that differ only in their attack run together, "
                         "at most N episodes a batch (default 48; 0: one cell at a time; the "
                         "numbers are the same)")
    ev.set_defaults(func=lambda a: __import__("arb4wm.grid", fromlist=["x"]).main_evaluate(a))

    im = sub.add_parser("import", help="import an agent trained elsewhere as a victim")
    im.add_argument("format", help="r2dreamer (a latest.pt of NM512/r2dreamer)")
    im.add_argument("checkpoint", help="the file to import (e.g. logdir/latest.pt)")
    im.add_argument("--config", required=True, help="the run's resolved config.yaml")
    im.add_argument("--task", required=True, help="the task id it was trained on (arb4wm tasks)")
    im.add_argument("--out", required=True, help="the victim file to write (a checkpoint every "
                    "notebook, grid spec and the testing interface takes)")
    im.set_defaults(func=lambda a: __import__("arb4wm.importers", fromlist=["x"]).main_import(a))

    rp = sub.add_parser("reproduce", help="run the notebooks through papermill (the main job)")
    rp.add_argument("--profile", default="quick", help="smoke | quick | standard | paper")
    rp.add_argument("--cells-only", action="store_true",
                    help="compute the grid notebooks' missing cells in run order and update the "
                         "store's STATUS.json, without running the notebooks (a background job "
                         "fills a profile's store this way)")
    rp.add_argument("--only", nargs="+", default=None, help="notebook names or number prefixes")
    rp.add_argument("--executor", default=None, help="local | ray (default: the YAML's)")
    rp.add_argument("--workers", type=int, default=None, help="local worker processes")
    rp.add_argument("--address", default=None,
                    help="the Ray cluster of --executor ray (default: RAY_ADDRESS, or a local "
                         "Ray instance)")
    rp.add_argument("--checkpoints", default=None,
                    help="the victims: zoo, a zoo directory (arb4wm zoo train's --zoo) or a path "
                         "template (default: the profile's)")
    rp.add_argument("--store", default=None,
                    help="the results store of every notebook (default: the profile's; a "
                         "background job run from a worktree of its own writes into the "
                         "checkout's store this way)")
    rp.add_argument("--dry-run", action="store_true",
                    help="print each grid notebook's cells and the work the missing ones take "
                         "(episodes, agent steps, gradient passes); compute nothing")
    rp.add_argument("--estimate", action="store_true",
                    help="with --dry-run: also measure the per-step costs here (about a minute) "
                         "and estimate each notebook's grid time")
    rp.add_argument("--fresh", action="store_true",
                    help="with --dry-run: plan as from an empty results store")
    rp.set_defaults(func=_cmd_reproduce)

    ui = sub.add_parser("ui", help="serve the testing interface (Voila) on localhost")
    ui.add_argument("--port", type=int, default=8866,
                    help="TCP port the page is served on (default 8866)")
    ui.add_argument("--host", default="127.0.0.1",
                    help="address the server listens on (default 127.0.0.1: this machine only; "
                         "0.0.0.0: every interface)")
    ui.set_defaults(func=_cmd_ui)

    z = sub.add_parser("zoo", help="list the shipped victims (or add a finished run)")
    zsub = z.add_subparsers(dest="zoo_cmd")
    za = zsub.add_parser("add", help="export finished training runs into arb4wm/zoo/")
    za.add_argument("runs", nargs="+", help="run directories written by arb4wm train")
    za.add_argument("--zoo", default=None, metavar="DIR",
                    help="a zoo directory to export into (default: the shipped zoo, "
                         "arb4wm/zoo/); grids and notebooks read it with checkpoints: DIR")
    za.add_argument("--best", action="store_true",
                    help="export best.pt (the best periodic evaluation) instead of checkpoint.pt "
                         "(= --select best)")
    za.add_argument("--select", choices=("latest", "best", "validation"), default=None,
                    help="which weights: latest (checkpoint.pt, the default), best (best.pt) or "
                         "validation (the run's candidates/, best.pt and checkpoint.pt, chosen "
                         "on --validation-seeds)")
    za.add_argument("--allow-overlap", action="store_true",
                    help="export even when seeds that judge or choose the victim lie in a "
                         "reporting block (arb4wm.seeds.REPORTING); the manifest records them")
    za.add_argument("--competent-only", action="store_true",
                    help="install a victim only if it is competent (the zoo's bar on the "
                         "reported seeds and on those that did not choose it); else print its "
                         "scores, leave the zoo as it was and exit 1")
    za.add_argument("--validation-seeds", default=None, metavar="SEEDS",
                    help="seeds for --select validation, outside 20-39: ranges and seeds "
                         "separated by commas, e.g. 40-59 or 40-45,48 (default: 40-49)")
    zb = zsub.add_parser("baselines", help="measure and record tasks' random and do-nothing "
                         "baselines (the competence bar of their future victims)")
    zb.add_argument("tasks", nargs="+", help="task ids")
    zb.add_argument("--seeds", default="20-39", help="the reported seeds (default 20-39)")
    zb.add_argument("--zoo", default=None, help="a zoo directory (default: the shipped zoo)")
    zb.set_defaults(zoo_cmd="baselines")
    zg = zsub.add_parser("gate", help="judge the shipped victims on the gate seed block "
                         "(one-sided lower bound against the bar) and record it in the manifest")
    zg.add_argument("--agents", default=None, help="comma-separated agents (default: all)")
    zg.add_argument("--tasks", default=None, help="comma-separated task ids (default: all)")
    zg.add_argument("--frames", type=int, default=None,
                    help="episode frames (default: full length, the gate itself; e.g. 100 for "
                         "the quick profile's eligibility)")
    zg.add_argument("--again", action="store_true",
                    help="judge victims that already have a record at this horizon again")
    zg.add_argument("--zoo", default=None, help="a zoo directory (default: the shipped zoo)")
    zg.set_defaults(zoo_cmd="gate")
    zt = zsub.add_parser("train", help="train a set of victims as Ray tasks and export them "
                                       "into a zoo directory (resumable; --dry-run plans it)")
    zt.add_argument("--agents", default=None,
                    help="comma-separated agents (default: the four of the paper)")
    zt.add_argument("--tasks", default="paper",
                    help="comma-separated task ids, or paper (the 20 tasks), paper:dmc, "
                         "paper:metaworld (default: paper)")
    zt.add_argument("--seeds", default="0", help="training seeds, e.g. 0 or 0-2 (default: 0)")
    zt.add_argument("--preset", default="tiny", choices=("tiny", "paper"))
    zt.add_argument("--steps", type=int, default=None,
                    help="agent steps per victim (default: tiny 100000, paper 500000)")
    zt.add_argument("--runs", default=None,
                    help="shared folder of the run folders (default: runs/<preset>)")
    zt.add_argument("--zoo", default=None,
                    help="the zoo directory the victims are exported into, which notebooks read "
                         "with checkpoints: <dir> (default: runs/<preset>/zoo, what the paper "
                         "profile reads)")
    zt.add_argument("--address", default=None, help="Ray cluster address (default: local)")
    zt.add_argument("--set", action="append", metavar="KEY=VALUE",
                    help="a trainer setting (eval_every, eval_frames, episode_frames, ...) or a "
                         "preset field, for every job")
    zt.add_argument("--export-frames", type=int, default=None,
                    help="episode frames of the export's evaluation (default: full length)")
    zt.add_argument("--report-every", type=float, default=60.0,
                    help="seconds between status tables (default: 60)")
    zt.add_argument("--status", action="store_true", help="print each job's progress and exit")
    zt.add_argument("--dry-run", action="store_true",
                    help="list the jobs, their resources and the estimated cost; train nothing")
    zt.add_argument("--no-measure", action="store_true",
                    help="with --dry-run: do not measure a training update here")
    zt.add_argument("--device", default="auto", help="device of the --dry-run measurement")
    z.set_defaults(func=_cmd_zoo, zoo_cmd="list")

    st = sub.add_parser("strength", help="the objective each optimizer attains on the same "
                        "states (clean play), apart from the damage it does")
    st.add_argument("--agent", default="dreamer", help="a zoo victim's agent")
    st.add_argument("--task", default="dmc/cartpole-balance")
    st.add_argument("--checkpoint", default=None, help="a checkpoint instead of the zoo")
    st.add_argument("--objective", default="value_suppression")
    st.add_argument("--eps", type=float, default=0.08)
    st.add_argument("--optimizers", nargs="*", default=["fgsm", "pgd", "pgd_madry", "apgd"])
    st.add_argument("--seeds", default="20-24", help="episode seeds, e.g. 20-24")
    st.add_argument("--episode-frames", type=int, default=100)
    st.add_argument("--samples", type=int, default=16, help="latent draws per measurement")
    st.add_argument("--latent-samples", type=int, nargs="*", metavar="K",
                    help="also each optimizer with EOT over the sampled latent, K draws "
                         "averaged per iteration (rows OPT-zK)")
    st.add_argument("--seed", type=int, default=0, help="the attacks' seed (as a grid cell's)")
    st.add_argument("--device", default="auto")
    st.set_defaults(func=_cmd_strength)

    ic = sub.add_parser("indicators", help="indicators of attack failure (masked gradients, "
                        "an unstable objective, incomplete optimization, an unbounded attack "
                        "above blind play) on the states of clean play")
    ic.add_argument("--agent", default="dreamer", help="a zoo victim's agent")
    ic.add_argument("--task", default="dmc/cartpole-balance")
    ic.add_argument("--checkpoint", default=None, help="a checkpoint instead of the zoo")
    ic.add_argument("--objective", default="value_suppression")
    ic.add_argument("--eps", type=float, default=0.08)
    ic.add_argument("--optimizer", default="pgd")
    ic.add_argument("--steps", type=int, default=None, help="iterations (default: the "
                    "optimizer's)")
    ic.add_argument("--seeds", default="60-64", help="episode seeds (the probes block)")
    ic.add_argument("--episode-frames", type=int, default=100)
    ic.add_argument("--samples", type=int, default=8, help="latent draws per measurement")
    ic.add_argument("--every", type=int, default=5, help="probe every k-th step")
    ic.add_argument("--checks", nargs="*", default=None, help="a subset of the indicators "
                    "(default all)")
    ic.add_argument("--unbounded-steps", type=int, default=50)
    ic.add_argument("--seed", type=int, default=0, help="the attacks' seed (as a grid cell's)")
    ic.add_argument("--strict", action="store_true", help="exit 1 when an indicator fails")
    ic.add_argument("--device", default="auto")
    ic.set_defaults(func=_cmd_indicators)

    b = sub.add_parser("bench", help="benchmarks that print measured ratios")
    bsub = b.add_subparsers(dest="bench", required=True)
    be = bsub.add_parser("envs", help="frames per second: one env vs the lockstep pool")
    be.add_argument("--tasks", nargs="*", help="task ids (default: two per family)")
    be.add_argument("--steps", type=int, default=50)
    be.add_argument("--envs", type=int, default=8, help="episodes in the pool")
    be.add_argument("--workers", type=int, default=None, help="pool processes (default: cores)")
    be.add_argument("--render", default="default", metavar="LOOKS",
                    help="comma-separated render looks to time, e.g. default,zoo,shadow512 "
                         "(zoo: the zoo's look per task; a non-default look is compared with "
                         "the default in the same run: speed-up and pixels changed)")
    be.add_argument("--no-pool", action="store_true", help="time one env only (no pool)")
    be.set_defaults(func=_cmd_bench_envs)
    bt = bsub.add_parser("train", help="seconds per update and env steps/s per preset")
    bt.add_argument("--presets", nargs="*", default=["tiny", "paper"])
    bt.add_argument("--agent", default="r2dreamer")
    bt.add_argument("--task", default="dmc/reacher-easy")
    bt.add_argument("--updates", type=int, default=3)
    bt.add_argument("--steps", type=int, default=30)
    bt.add_argument("--device", default="auto")
    bt.add_argument("--compile", action="store_true",
                    help="also time the same updates with the RSSM transition torch.compile'd")
    bt.set_defaults(func=_cmd_bench_train)
    ba = bsub.add_parser("attack", help="PGD-10 attacked steps/s: lockstep vs naive vs floor")
    ba.add_argument("--episodes", type=int, default=20)
    ba.add_argument("--episode-frames", type=int, default=40)
    ba.add_argument("--task", default="dmc/reacher-easy")
    ba.add_argument("--device", default="auto")
    ba.set_defaults(func=_cmd_bench_attack)
    bg = bsub.add_parser("grid", help="a small zoo grid: in-process vs --workers, same numbers")
    bg.add_argument("--workers", type=int, default=2)
    bg.add_argument("--agent", default="dreamerpro")
    bg.add_argument("--task", default="dmc/cartpole-balance")
    bg.set_defaults(func=_cmd_bench_grid)
    bc = bsub.add_parser("cells", help="a victim-task's cells one at a time vs batched "
                                       "(evaluate_many), same numbers")
    bc.add_argument("--agent", default="dreamerpro")
    bc.add_argument("--task", action="append", default=None, metavar="TASK",
                    help="repeatable (default: dmc/reacher-easy and metaworld/reach)")
    bc.add_argument("--batch-rows", type=int, default=None, metavar="N")
    bc.set_defaults(func=_cmd_bench_cells)
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return args.func(args)
    except (ValueError, FileNotFoundError) as err:  # bad input: one clear line, no traceback
        print(f"arb4wm: error: {err}", file=sys.stderr)
        return 2
    except RuntimeError as err:
        from .io import LockHeld  # here, not at the top: io imports torch, --help needs none

        if not isinstance(err, LockHeld):
            raise
        print(f"arb4wm: error: {err}", file=sys.stderr)  # a run folder another process trains
        return 3
    except OSError as err:  # a full disk (io.DiskFull, or a write outside atomic_write)
        import errno

        if err.errno not in (errno.ENOSPC, getattr(errno, "EDQUOT", errno.ENOSPC)):
            raise
        print(f"arb4wm: error: {err.strerror if err.strerror else err}", file=sys.stderr)
        return 4


if __name__ == "__main__":
    sys.exit(main())
