"""`benchmarks/rejoin_jsbsim.py` runs: a short restart and a short re-arm on the JSBSim airframe
each print their result line; its bad arguments, and a law that diverges, are one line. Its
figures are not checked (a study script: docs/controller.md "The ramp from the vehicle's
velocity")."""
from __future__ import annotations

import re
import subprocess

import pytest

from hil_tests.support.processes import run_benchmark

RESULT = re.compile(r"out  2\.00 s: back +[\d.]+ m from its slot, in its slot +(nan|[\d.]+) s "
                    r"after, .* bank at its limit +[\d.]+ %")


def _run(*args: str) -> subprocess.CompletedProcess:
    return run_benchmark("rejoin_jsbsim.py", *args, timeout_s=180)


@pytest.mark.parametrize("fault", ["restart", "disarm"])
def test_a_short_fault_prints_its_result_and_trace(fault):
    r = _run("--out-s", "2", "--trim-s", "1", "--end-s", "14", "--fault", fault,
             "--kind", "backstepping", "--trace-every-s", "5")
    assert r.returncode == 0, r.stderr
    assert RESULT.search(r.stdout), r.stdout
    assert len(re.findall(r"^    t +[\d.]+ s  slot", r.stdout, re.M)) == 3, r.stdout  # 0, 5, 10 s


@pytest.mark.parametrize("args,says", [
    (("--out-s", "85"), "--out-s 85: out at t >= 0"),
    (("--out-s", "-1"), "--out-s -1: out at t >= 0"),
    (("--trim-s", "0"), "--trim-s 0 s > 0"),
    (("--set", "controller.rejoin_ramp_start=sideways"), "expected one of rest, velocity"),
])
def test_bad_arguments_are_one_line(args, says):
    r = _run(*args)
    assert r.returncode == 2
    assert says in r.stderr and len(r.stderr.strip().splitlines()) == 1, r.stderr


def test_a_diverging_law_ends_the_run_in_one_line():
    """(42) as printed diverges within a few ticks (docs/reproduction.md)."""
    r = _run("--out-s", "2", "--trim-s", "1", "--end-s", "14", "--kind", "proposed",
             "--set", "esn.mode=literal")
    assert r.returncode == 1
    line = r.stderr.strip()
    assert line.startswith("rejoin_jsbsim.py: out 2 s: UAV 1 diverged at t = 0.0"), r.stderr
    assert "(w3_hat)" in line and len(line.splitlines()) == 1, r.stderr
