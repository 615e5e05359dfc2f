"""The empty 2 ms loop of `formation timing --floor`: its count of misses on a fake clock, and
its command line (bad arguments, the start on SIGUSR1) as a real process."""
from __future__ import annotations

import json
import signal
import subprocess
import sys
import time

import pytest

from firmware_py.runtime.clock import FakeClock
from tools.flight.empty_loop import run_empty_loop


class _OversleepingClock(FakeClock):
    """Wakes on time but for one sleep, which ends `late_us` after its deadline."""

    def __init__(self, late_at: int, late_us: int) -> None:
        super().__init__()
        self.late_at, self.late_us = late_at, late_us

    def sleep_until_ns(self, deadline_ns: int) -> None:
        super().sleep_until_ns(deadline_ns)
        if self.sleeps == self.late_at:
            self.advance_us(self.late_us)


def test_an_empty_loop_on_time_misses_nothing() -> None:
    fig = run_empty_loop(1.0, FakeClock())
    assert (fig["ticks"], fig["deadline_misses"], fig["skipped_ticks"]) == (500, 0, 0)
    assert fig["late_us"] == {"p50": 0.0, "p99.9": 0.0, "max": 0.0}


def test_the_loop_runs_on_the_tick_it_is_given() -> None:
    fig = run_empty_loop(1.0, FakeClock(), tick_us=4000)  # a scenario's 4 ms tick
    assert (fig["ticks"], fig["tick_us"], fig["deadline_misses"]) == (250, 4000, 0)


def test_one_sleep_5_ms_late_is_one_miss_and_its_skipped_ticks() -> None:
    fig = run_empty_loop(1.0, _OversleepingClock(late_at=100, late_us=5000))
    # woken 5 ms late: that tick ends 3 ms after the next deadline (a miss), and the windows it
    # slept through are skipped; the tick after starts 1 ms into its window
    assert fig["deadline_misses"] == 1 and fig["skipped_ticks"] == 1
    assert fig["late_us"]["max"] == 5000.0 and fig["late_over_1ms"] == 1


def _run(*args: str, timeout_s: float = 60.0) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "tools.flight.empty_loop", *args],
                          capture_output=True, text=True, timeout=timeout_s)


@pytest.mark.parametrize(("args", "says"), [
    ([], "usage: python3 -m tools.flight.empty_loop SECONDS OUT.json"),
    (["x", "out.json"], "SECONDS 'x': expected a number of seconds in (0, 3600]"),
    (["0", "out.json"], "SECONDS '0': expected"),
    (["nan", "out.json"], "SECONDS 'nan': expected"),
    (["1", "/no/such/folder/out.json"], "its folder does not exist"),
    (["1", "out.json", "0"], "TICK_US '0': expected a whole number of µs, 1 or more"),
    (["1", "out.json", "2.5"], "TICK_US '2.5': expected"),
    (["1", "out.json", "2000", "9"], "usage: python3 -m tools.flight.empty_loop"),
    (["1", "out.json", "--on-signal", "--on-signal"], "usage: python3 -m tools.flight.empty_loop"),
])
def test_bad_arguments_are_one_line(args, says) -> None:
    cp = _run(*args)
    assert cp.returncode == 2
    assert says in cp.stderr and len(cp.stderr.strip().splitlines()) == 1, cp.stderr


@pytest.mark.timeout(120)
def test_it_starts_on_sigusr1_and_writes_its_figures(tmp_path) -> None:
    out = tmp_path / "empty.json"
    proc = subprocess.Popen([sys.executable, "-m", "tools.flight.empty_loop", "0.2", str(out),
                             "--on-signal"], stdout=subprocess.PIPE, text=True)
    try:
        assert proc.stdout.readline().strip() == "ready"
        time.sleep(0.3)
        assert not out.exists()  # nothing runs before the signal
        proc.send_signal(signal.SIGUSR1)
        assert proc.wait(timeout=60) == 0
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    fig = json.loads(out.read_text())
    assert fig["ticks"] == 100 and fig["tick_us"] == 2000
    assert 0 <= fig["deadline_misses"] <= fig["ticks"]


class _FakeSup:
    """The supervisor calls `formation timing` makes for the empty loop."""

    def __init__(self, wait_raises: bool = False) -> None:
        self.argv, self.wait_raises = None, wait_raises

    def start(self, name, argv, ready=None):
        self.argv = argv
        return object()

    def wait_ready(self, child):
        return "ready"

    def wait_for(self, child, timeout_s=None):
        if self.wait_raises:
            raise TimeoutError("empty-loop still running")
        return 0


def test_timing_removes_a_stale_empty_loop_file_before_it_starts_one(tmp_path) -> None:
    from tools.cli.cmd_timing import EMPTY_LOOP_FILE, _read_empty_loop, _start_empty_loop

    stale = tmp_path / EMPTY_LOOP_FILE
    stale.write_text('{"ticks": 1, "deadline_misses": 0}\n')  # an earlier run's, same folder
    sup = _FakeSup()
    _start_empty_loop(sup, 5.0, 4000, tmp_path)
    assert not stale.exists() and _read_empty_loop(stale) is None
    # on the scenario's tick, not the default one
    assert sup.argv[-5:] == ["tools.flight.empty_loop", "5.0", str(stale), "4000", "--on-signal"]


def test_an_empty_loop_that_does_not_end_is_left_to_the_stop(tmp_path) -> None:
    from tools.cli.cmd_timing import _finish_empty_loop

    _finish_empty_loop(_FakeSup(wait_raises=True), object())  # no exception: figures missing
