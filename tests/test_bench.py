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
