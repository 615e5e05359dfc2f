"""`benchmarks/bench_rx.py` runs: it times both receive paths and prints a figure for each, and its
bad arguments are one line. Its figures are not checked (a benchmark)."""
from __future__ import annotations

import re
import subprocess

from hil_tests.support.processes import run_benchmark


def _run(*args: str) -> subprocess.CompletedProcess:
    return run_benchmark("bench_rx.py", *args, timeout_s=120)


def test_it_times_both_paths_and_prints_each_figure():
    r = _run("--vehicles", "4", "--datagrams", "50", "--rounds", "2")
    assert r.returncode == 0, r.stderr
    assert "(3 NBR + state)" in r.stdout
    rounds = re.findall(r"round \d: firmware datagram \+ handlers ([\d.]+) → ([\d.]+) µs .*"
                        r"answer datagram ([\d.]+) → ([\d.]+) µs", r.stdout)
    assert len(rounds) == 2 and all(float(x) > 0 for row in rounds for x in row), r.stdout


def test_bad_arguments_are_one_line():
    r = _run("--vehicles", "1")
    assert r.returncode == 2
    assert "--vehicles ≥ 2" in r.stderr and len(r.stderr.strip().splitlines()) == 1, r.stderr
