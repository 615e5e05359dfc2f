"""`benchmarks/bench_socket_wait.py` runs: it times both ways of waiting and prints a figure for
each, and its bad arguments are one line. Its figures are not checked (a benchmark)."""
from __future__ import annotations

import re

from hil_tests.support.processes import run_benchmark


def test_it_times_both_ways_and_prints_each_figure():
    r = run_benchmark("bench_socket_wait.py", "--round-trips", "200", "--rounds", "2",
                      timeout_s=60)
    assert r.returncode == 0, r.stderr
    rows = re.findall(r"round (\d), +(epoll|blocking read): answering side +([\d.]+) µs of CPU, "
                      r"+([\d.]+) µs of wall", r.stdout)
    assert [(k, way) for k, way, _, _ in rows] == [("1", "epoll"), ("1", "blocking read"),
                                                   ("2", "epoll"), ("2", "blocking read")]
    assert all(float(cpu) >= 0 and float(wall) > 0 for _, _, cpu, wall in rows), r.stdout


def test_bad_arguments_are_one_line():
    r = run_benchmark("bench_socket_wait.py", "--rounds", "0", timeout_s=30)
    assert r.returncode == 2
    assert "--rounds must be ≥ 1" in r.stderr and len(r.stderr.strip().splitlines()) == 1
