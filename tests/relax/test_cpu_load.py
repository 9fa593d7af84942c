"""relax.cpu_load: other processes' runnable tasks, read from /proc, less this process's."""

from __future__ import annotations

import os
import subprocess
import sys
import time
from pathlib import Path

import pytest

from relax import cpu_load


@pytest.fixture(autouse=True)
def _fresh():
    cpu_load.forget()
    yield
    cpu_load.forget()


def _fake_proc(tmp_path: Path, running: int, states: list[str]) -> tuple[str, str]:
    tmp_path.mkdir(parents=True, exist_ok=True)
    loadavg = tmp_path / "loadavg"
    loadavg.write_text(f"0.52 0.58 0.59 {running}/467 12345\n")
    tasks = tmp_path / "task"
    for tid, state in enumerate(states, start=100):
        (tasks / str(tid)).mkdir(parents=True)
        # a comm with spaces and a parenthesis: the state follows the last ")"
        (tasks / str(tid) / "stat").write_text(f"{tid} (pt worker (1)) {state} 1 2 3\n")
    return str(loadavg), str(tasks)


def test_running_elsewhere_takes_off_this_process_running_threads(tmp_path):
    loadavg, tasks = _fake_proc(tmp_path, running=5, states=["R", "S", "R", "S"])
    assert cpu_load.running_elsewhere(loadavg, tasks) == 3
    # the caller always runs while it reads, even if its stat said otherwise
    loadavg, tasks = _fake_proc(tmp_path / "b", running=1, states=["S", "S"])
    assert cpu_load.running_elsewhere(loadavg, tasks) == 0


def test_running_elsewhere_is_none_without_proc(tmp_path):
    assert cpu_load.running_elsewhere(str(tmp_path / "none"), str(tmp_path)) is None
    (tmp_path / "loadavg").write_text("garbled\n")
    assert cpu_load.running_elsewhere(str(tmp_path / "loadavg"), str(tmp_path)) is None
    assert cpu_load.free_cores(str(tmp_path / "none"), str(tmp_path)) is None


def test_free_cores_scales_others_to_this_process_cpus(tmp_path, monkeypatch):
    monkeypatch.setattr(cpu_load, "_cores", lambda: (4, 16))  # 4 of 16 CPUs are ours
    loadavg, tasks = _fake_proc(tmp_path, running=9, states=["R"])  # 8 others
    assert cpu_load.free_cores(loadavg, tasks) == 4 - 2
    cpu_load.forget()
    monkeypatch.setattr(cpu_load, "_cores", lambda: (2, 2))
    loadavg, tasks = _fake_proc(tmp_path / "busy", running=6, states=["R"])
    assert cpu_load.free_cores(loadavg, tasks) == 1  # never below one


def test_free_cores_keeps_a_reading_until_forgotten(tmp_path, monkeypatch):
    monkeypatch.setattr(cpu_load, "_cores", lambda: (2, 2))
    monkeypatch.setattr(cpu_load, "FRESH_SECONDS", 3600.0)
    idle = _fake_proc(tmp_path / "idle", running=1, states=["R"])
    busy = _fake_proc(tmp_path / "busy", running=2, states=["R"])
    assert cpu_load.free_cores(*idle) == 2
    assert cpu_load.free_cores(*busy) == 2  # the kept reading
    cpu_load.forget()
    assert cpu_load.free_cores(*busy) == 1
    monkeypatch.setattr(cpu_load, "FRESH_SECONDS", 0.0)
    assert cpu_load.free_cores(*idle) == 2


@pytest.mark.skipif(not os.path.exists("/proc/loadavg") or (os.cpu_count() or 1) < 2,
                    reason="needs Linux /proc and two cores")
def test_a_busy_neighbour_is_seen():
    """A real process spinning in Python is counted, this one's own threads are not.

    Readings paired: the spinner paused, then running, 20 times. Other processes (a
    sibling test worker) come and go between pairs, not within one, so the median
    difference is the spinner alone."""
    import signal
    import statistics

    spinner = subprocess.Popen([sys.executable, "-c", "while True: pass"])
    differences = []
    try:
        time.sleep(0.3)  # started and spinning
        for _ in range(20):
            spinner.send_signal(signal.SIGSTOP)
            os.waitpid(spinner.pid, os.WUNTRACED)  # stopped, not merely signalled
            quiet = cpu_load.running_elsewhere()
            spinner.send_signal(signal.SIGCONT)
            time.sleep(0.02)  # running again
            differences.append(cpu_load.running_elsewhere() - quiet)
    finally:
        spinner.kill()
        spinner.wait()
    assert statistics.median(differences) >= 1
