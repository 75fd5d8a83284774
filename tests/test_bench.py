"""The benchmarks' guard against timing beside other busy processes."""
import os

import pytest

from arb4wm.bench import busy_warning, cpu_busy

pytestmark = pytest.mark.skipif(not os.path.exists("/proc/stat"), reason="reads /proc/stat (Linux)")


def test_a_process_spinning_on_a_core_is_seen_and_warned_about(spinner):
    busy = cpu_busy(1.0)
    assert busy is not None and 0.8 <= busy <= (os.cpu_count() or 1) + 0.05
    line = busy_warning(1.0)
    assert line is not None and "WARNING" in line and f"of {os.cpu_count()} cores" in line


def test_busy_cores_from_two_snapshots(monkeypatch):
    import arb4wm.bench as bench

    ncpu = os.cpu_count() or 1
    # (total jiffies, idle + iowait jiffies) before and after: 3/4 of the time idle
    snaps = iter([(1000, 400), (1400, 700)])
    monkeypatch.setattr(bench, "_cpu_times", lambda: next(snaps))
    assert cpu_busy(0.0) == pytest.approx(0.25 * ncpu)
    snaps = iter([(1000, 400), (1400, 400 + 400 - int(0.4 * 400 / ncpu))])  # 0.4 cores busy
    monkeypatch.setattr(bench, "_cpu_times", lambda: next(snaps))
    assert busy_warning(0.0) is None
    monkeypatch.setattr(bench, "_cpu_times", lambda: None)
    assert cpu_busy(0.0) is None and busy_warning(0.0) is None


@pytest.mark.parametrize("threads, busy, warned", [
    (None, 1.0, True),   # every core, beside a busy one
    (2, 1.0, True),      # an explicit --threads 2 beside a busy core (1.26 s/step measured)
    (1, 1.0, False),     # one thread beside one busy core: what the README advises
    (2, None, False),    # nothing else running
])
def test_train_warns_when_its_threads_and_the_busy_cores_exceed_the_machine(
        monkeypatch, threads, busy, warned):
    import warnings

    import arb4wm.bench as bench
    from arb4wm import cli

    monkeypatch.setattr(os, "cpu_count", lambda: 2)
    monkeypatch.setattr(bench, "busy_cores", lambda seconds=1.0: busy)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        cli._warn_if_oversubscribed("cpu", threads)
    lines = [str(w.message) for w in caught]
    assert bool(lines) == warned, lines
    if warned:
        assert "--threads 1" in lines[0] and ("no --threads" if threads is None
                                              else f"--threads {threads}") in lines[0]


@pytest.mark.slow
def test_bench_envs_compares_each_look_with_the_default_in_one_run():
    from arb4wm.bench import bench_envs

    rows = bench_envs(["dmc/walker-stand"], steps=3, envs=2, looks=("zoo", "shadow512", "flat"),
                      pool=False)
    # zoo resolves to the task's look (shadow512), deduplicated; the default is added to compare
    assert [r["render"] for r in rows] == ["default", "shadow512", "flat"]
    d, s, f = rows
    assert (d["speedup"], d["changed"], d["max_change"]) == (1.0, 0.0, 0)
    assert 0 < s["changed"] < f["changed"] and s["max_change"] > 0
    assert s["speedup"] > 0 and s["render_ms"] > 0
