"""The `formation` process's exit: a SIGINT or SIGTERM that lands once the command has returned
(a supervisor stopping a simulator that has just reached its scenario's end) does not turn a
finished command into a killed one (tools.cli.run_process)."""
from __future__ import annotations

import subprocess
import sys
import time
import tomllib

import pytest

from hil_tests.support.processes import REPO_ROOT

# A stand-in for the command: returns 3, and sends the process `SIGNUM` from an atexit callback,
# i.e. during the interpreter's shutdown, after `main` has returned. BEFORE says whether that
# callback is registered before run_process starts (it then runs after run_process's own last
# callback, where only the interpreter's finalisation is left) or by the command (it runs first).
SCRIPT = """
import atexit, os, signal, sys, time
import tools.cli as cli

def late_stop():
    os.kill(os.getpid(), signal.{signal})
    time.sleep({sleep_s})
    print("shutdown went on", flush=True)

def command():
    if not {before}:
        atexit.register(late_stop)
    return 3

if {before}:
    atexit.register(late_stop)
cli.main = command
cli.run_process()
"""


def _run(signame: str, before: bool, sleep_s: float) -> tuple[subprocess.CompletedProcess, float]:
    code = SCRIPT.format(signal=signame, before=before, sleep_s=sleep_s)
    t0 = time.monotonic()
    proc = subprocess.run([sys.executable, "-c", code], cwd=REPO_ROOT, capture_output=True,
                          text=True, timeout=60)
    return proc, time.monotonic() - t0


@pytest.mark.parametrize("signame", ["SIGINT", "SIGTERM"])
def test_a_stop_during_shutdown_ends_the_process_at_once_with_the_commands_status(signame):
    proc, wall_s = _run(signame, before=False, sleep_s=20.0)
    assert proc.returncode == 3, proc.stderr
    assert "Traceback" not in proc.stderr and "KeyboardInterrupt" not in proc.stderr
    assert "shutdown went on" not in proc.stdout
    assert wall_s < 15.0  # it did not sleep through the callback


@pytest.mark.parametrize("signame", ["SIGINT", "SIGTERM"])
def test_a_stop_in_the_last_moments_of_shutdown_is_ignored(signame):
    proc, _ = _run(signame, before=True, sleep_s=0.2)
    assert proc.returncode == 3, proc.stderr
    assert "Traceback" not in proc.stderr and "KeyboardInterrupt" not in proc.stderr
    assert "shutdown went on" in proc.stdout


def test_both_ways_of_starting_formation_go_through_run_process():
    scripts = tomllib.loads((REPO_ROOT / "pyproject.toml").read_text())["project"]["scripts"]
    assert scripts["formation"] == "tools.cli:run_process"
    assert "run_process()" in (REPO_ROOT / "tools" / "__main__.py").read_text()
