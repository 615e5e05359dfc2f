"""The GCS stage's cost at the highest stream rate: the CPU a tick spends on the ground station
when ATTITUDE, GLOBAL_POSITION_INT and FORM are each asked for at 100 Hz, against the default
FW_TELEM_HZ (10 Hz), in one run.

    python3 benchmarks/bench_gcs_stage.py [--ticks 2000] [--rounds 5]

One firmware loop (jsbsim-b, UAV 1, the scenario's own controller) on a fake clock advanced 2 ms
per tick (the streams are due on the loop's own clock, so every run sends exactly its rate's
messages, whatever the load), with a real GCS port: a MAVLink link to a UDP socket on 127.0.0.1
that this script drains. The states are handed to the loop as its port would (`on_state`); it
has no simulator port, so the tick sends no answer. Per tick, the CPU time of this thread
(`time.thread_time_ns`: preemption by other processes excluded) around `tick()`. The two rates
are run in alternating rounds (so both see the same load); printed: the median over rounds of
the per-tick CPU median and mean, each rate's messages received, and the extra CPU the streams
cost per tick against the GCS stage's budget (firmware_py/runtime/budgets.py).
The stage's wall time with preemption is `formation timing`'s figure, not this one.
Prints figures only; asserts nothing.
"""
from __future__ import annotations

import argparse
import os
import platform
import socket
import statistics
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))  # hil_tests is not installed

from firmware_py.runtime import gcs_protocol as G  # noqa: E402
from firmware_py.runtime.budgets import scaled_budgets  # noqa: E402
from firmware_py.runtime.clock import FakeClock  # noqa: E402
from firmware_py.runtime.mav_port import MavPort  # noqa: E402
from firmware_py.runtime.vehicle import VehicleLoop  # noqa: E402
from firmware_py.scenario import load_scenario  # noqa: E402
from hil_tests.support.bridge_helpers import count_waiting_datagrams  # noqa: E402
from hil_tests.support.runtime_fakes import state  # noqa: E402
from mavlink_bridge.link import Link  # noqa: E402

GCS_SYSID, GCS_COMPID = 255, 190


def run(sc, interval_us: int | None, n_ticks: int) -> tuple[list[int], dict[str, int]]:
    """Per-tick CPU ns of `n_ticks` ticks, and the messages the GCS socket received by name."""
    rx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    rx.bind(("127.0.0.1", 0))
    rx.setblocking(False)
    link = Link(f"udpout:127.0.0.1:{rx.getsockname()[1]}", sysid=1, compid=1)
    try:
        clock = FakeClock()
        gp = MavPort(link, 1, "gcs")
        loop = VehicleLoop(sc, 1, clock, gcs_ports=[gp], gc_mode="never", log=lambda t: None)
        loop.start()
        if interval_us is not None:
            for msgid in G.STREAM_BY_MSGID:
                loop.on_command_long(gp, G.MAV_CMD_SET_MESSAGE_INTERVAL,
                                     (msgid, interval_us, 0, 0, 0, 0, 0), 1, GCS_SYSID,
                                     GCS_COMPID)
        cpu_ns, counts, buf = [0] * n_ticks, {}, bytearray(65536)
        for k in range(n_ticks):
            loop.on_state(state(1, k * 2000))  # the GCS test's level state, 500 m up
            t0 = time.thread_time_ns()
            loop.tick(k * 2000)
            cpu_ns[k] = time.thread_time_ns() - t0
            clock.advance_us(2000)
            count_waiting_datagrams(rx, buf, counts)
        return cpu_ns, counts
    finally:
        link.close()
        rx.close()


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--ticks", type=int, default=2000)
    ap.add_argument("--rounds", type=int, default=5)
    a = ap.parse_args()
    print(f"{platform.node()}: {os.cpu_count()} cores, load {os.getloadavg()[0]:.2f} at start; "
          f"{a.rounds} rounds of {a.ticks} ticks per rate")
    sc = load_scenario("jsbsim-b")
    rates = {"default (FW_TELEM_HZ 10 Hz)": None, "3 streams at 100 Hz": G.INTERVAL_MIN_US}
    med, mean, got = {r: [] for r in rates}, {r: [] for r in rates}, {}
    run(sc, None, 200)  # warm-up: the compiled core's first calls
    for _ in range(a.rounds):
        for r, iv in rates.items():
            cpu, counts = run(sc, iv, a.ticks)
            med[r].append(statistics.median(cpu) / 1e3)
            mean[r].append(statistics.fmean(cpu) / 1e3)
            got[r] = counts
    for r in rates:
        streams = {k: v for k, v in sorted(got[r].items())
                   if k in ("ATTITUDE", "GLOBAL_POSITION_INT", "DEBUG_FLOAT_ARRAY")}
        print(f"  {r:28s} tick CPU median {statistics.median(med[r]):7.1f} us, mean "
              f"{statistics.median(mean[r]):7.1f} us; received (last round) {streams}")
    base, high = (statistics.median(mean[r]) for r in rates)
    budget_us = scaled_budgets(sc.scenario.tick_us)["gcs"]  # integer µs
    print(f"  the streams at 100 Hz cost {high - base:+.1f} us of CPU per tick on average "
          f"(the GCS stage's budget: {budget_us:.0f} us; load {os.getloadavg()[0]:.2f} at end)")


if __name__ == "__main__":
    main()
