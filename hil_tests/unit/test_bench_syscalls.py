"""`benchmarks/bench_syscalls.py` runs: its hook reaches every process of a real (short) flight
and counts what a lockstep tick does (each firmware reads one state datagram and sends one answer
per tick; the simulator sends three states), times the tick's pieces in each firmware and in the
replay of firmware 1's log, and its bad arguments are one line. The times themselves are not
checked (a benchmark)."""
from __future__ import annotations

import re
import subprocess

from hil_tests.support.processes import run_benchmark


def _run(*args: str) -> subprocess.CompletedProcess:
    return run_benchmark("bench_syscalls.py", *args, timeout_s=240)


def _per_tick(block: str, call: str) -> float:
    m = re.search(rf"^  {call}\s+([\d.]+)/tick", block, re.M)
    assert m, (call, block)
    return float(m.group(1))


def test_the_hook_counts_the_calls_of_every_process_of_the_flight():
    r = _run("--seconds", "2")
    assert r.returncode == 0, r.stderr
    blocks = dict(re.findall(r"^(simulator|firmware \d):\n((?:  .*\n)+)", r.stdout, re.M))
    assert sorted(blocks) == ["firmware 1", "firmware 2", "firmware 3", "simulator"], r.stdout
    for k in (1, 2, 3):
        fw = blocks[f"firmware {k}"]
        # one state datagram in and one answer out per tick (the start-up's few besides)
        assert 0.98 <= _per_tick(fw, "recv_data") <= 1.1, fw
        assert 0.98 <= _per_tick(fw, "answers") <= 1.02, fw  # the firmware's own count
        # Each send the hook counts is a datagram of the firmware's links: beside the answers,
        # the telemetry its GCS stage sends on its wall clock, so more a tick the slower the
        # flight (1.11-1.15 a tick at 0.7-0.85x real time on a slow hour of 2026-12-25, where
        # this test's bound of 1.1 on the sends themselves failed)
        assert abs(_per_tick(fw, "send") - _per_tick(fw, "datagrams")) <= 0.02, fw
        assert _per_tick(fw, "epoll_wait") >= 0.98, fw
    sim = blocks["simulator"]
    assert 2.9 <= _per_tick(sim, "sendto") <= 3.3, sim  # three states a tick
    assert re.search(r"real-time factor [\d.]+×", r.stdout), r.stdout
    # the tick's pieces, in each firmware and hot in the replay of firmware 1's log
    pieces = re.findall(r"^    (\S+)\s+([\d.]+)\s+([\d.]+)\s+\((\d+) timed\)$", r.stdout, re.M)
    timed = {}
    for name, median, p90, n in pieces:
        assert float(median) > 0 and float(p90) >= float(median) and int(n) > 0, (name, r.stdout)
        timed[name] = timed.get(name, 0) + 1
    assert timed["FormationController.update"] == 4, r.stdout  # three firmwares and the replay
    assert timed["Link.send_answer"] == 3, r.stdout  # the replay's answer is not sent
    assert "replay of firmware 1's log" in r.stdout, r.stdout


def test_bad_arguments_are_one_line():
    r = _run("--seconds", "0.5")
    assert r.returncode == 2
    assert r.stderr.strip() == "bench_syscalls.py: --seconds must be 1..600, got 0.5", r.stderr
    r = _run("--vehicles", "1")
    assert r.returncode == 2
    assert r.stderr.strip() == "bench_syscalls.py: --vehicles must be 2..30, got 1", r.stderr


def test_other_fleet_sizes_fly_the_n_vehicle_formation():
    r = _run("--seconds", "1", "--vehicles", "4")
    assert r.returncode == 0, r.stderr
    roles = re.findall(r"^(simulator|firmware \d):$", r.stdout, re.M)
    assert sorted(roles) == ["firmware 1", "firmware 2", "firmware 3", "firmware 4", "simulator"]
    sim = dict(re.findall(r"^(simulator|firmware \d):\n((?:  .*\n)+)", r.stdout, re.M))["simulator"]
    assert 3.9 <= _per_tick(sim, "sendto") <= 4.4, sim  # four states a tick
