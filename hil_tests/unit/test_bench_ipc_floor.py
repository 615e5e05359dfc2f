"""`benchmarks/bench_ipc_floor.py` runs: it flies its lockstep exchange and prints a factor for
each row, and its bad arguments are one line. Its figures are not checked (a benchmark)."""
from __future__ import annotations

import re
import subprocess

from hil_tests.support.processes import run_benchmark


def _run(*args: str) -> subprocess.CompletedProcess:
    return run_benchmark("bench_ipc_floor.py", *args, timeout_s=60)


def test_it_flies_each_layout_and_work_and_prints_a_factor():
    r = _run("--vehicles", "2", "--seconds", "0.3", "--rounds", "1", "--layouts", "n,1",
             "--work", "0/0,20/10")
    assert r.returncode == 0, r.stderr
    rows = [ln for ln in r.stdout.splitlines() if re.match(r"^\d", ln)]
    assert [ln.split(" | ")[:2] for ln in rows] == [["0/0", "2"], ["0/0", "1"], ["20/10", "2"],
                                                     ["20/10", "1"]]
    for ln in rows:
        _, _, rtf, cpu = ln.split(" | ")
        assert float(rtf.rstrip("×")) > 0
        sim_us, fw_us = (float(x) for x in cpu.split(" / "))
        assert sim_us > 0 and fw_us > 0
    # the work is spent: 20 µs of simulator busy-wait per vehicle shows in its CPU (at least
    # 15 µs of it: a busy-wait descheduled in part counts less CPU than wall time)
    assert float(rows[2].split(" | ")[3].split(" / ")[0]) >= 15


def test_bad_arguments_are_one_line():
    for args, what in ((("--work", "5"), "--work '5'"), (("--layouts", "4"), "--layouts '4'"),
                       (("--seconds", "0"), "--seconds > 0")):
        r = _run(*args)
        assert r.returncode != 0
        assert what in r.stderr and len(r.stderr.strip().splitlines()) == 1, r.stderr
