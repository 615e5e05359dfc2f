"""`benchmarks/bench_tx.py` runs: it times both sends and prints a figure for each, and its bad
arguments are one line. Its figures are not checked (a benchmark)."""
from __future__ import annotations

import re
import subprocess

from hil_tests.support.processes import run_benchmark


def _run(*args: str) -> subprocess.CompletedProcess:
    return run_benchmark("bench_tx.py", *args, timeout_s=120)


def test_it_times_both_sends_and_prints_each_figure():
    r = _run("--sends", "50", "--rounds", "2")
    assert r.returncode == 0, r.stderr
    rounds = re.findall(r"round \d: answer \(NBR \+ SOR \+ HAC\) ([\d.]+) µs, state ([\d.]+) µs",
                        r.stdout)
    assert len(rounds) == 2 and all(float(x) > 0 for row in rounds for x in row), r.stdout


def test_bad_arguments_are_one_line(tmp_path):
    r = _run("--ab", str(tmp_path))
    assert r.returncode == 2
    assert "not a checkout of this project" in r.stderr, r.stderr
    assert len(r.stderr.strip().splitlines()) == 1, r.stderr
    r = _run("--sends", "0")
    assert r.returncode == 2 and r.stderr.strip() == "bench_tx.py: --sends and --rounds ≥ 1"
