"""What the sleep between two real-time ticks costs the next one: the same work timed warm (back
to back) and after each of the waits a real-time loop makes.

Run: PYTHONPATH=. python3 benchmarks/bench_cold_tick.py [--calls N]

A real-time firmware works ~0.2 ms of every 2 ms and sleeps the rest, while three other loops use
the two cores. Its tick is then slower than the same work run back to back: caches, TLBs and
branch predictors were used by someone else, and on a virtual machine the idle vCPU is given back
to the host. Two pieces of a tick are timed, each in four conditions, interleaved call by call:
* the receive path: `FrameScanner.feed` of the datagram a firmware gets from the simulator every
  tick (its LOCAL_POSITION_NED_COV and HIL_STATE_QUATERNION, two neighbours' forwarded NBR),
  built by real links; interpreted Python around C unpacks and a C CRC;
* the law: the compiled core's `FormationController.update` (proposed, reservoir 100).
Conditions: "back to back" (a loop of nothing but this call, first, not interleaved: the
figure other benchmarks give), "warm" (the call right after the same call, inside the
interleaved rounds), "after an 8 MB sweep" (this process's
caches evicted by itself: no sleep), "after a 1.5 ms sleep" (the slack of a tick), "after the
sleep and a 200 µs spin" (awake again before the work). Wall time by perf_counter_ns, medians and
p90 in µs. Prints the figures; asserts nothing.
"""
from __future__ import annotations

import argparse
import socket
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO))
sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_core import Case  # noqa: E402  (benchmarks/bench_core.py: one controller's update)

from firmware_py.base.structs import NeighbourState, VehicleState  # noqa: E402
from firmware_py.core.formation import FormationController  # noqa: E402
from mavlink_bridge import open_link  # noqa: E402
from mavlink_bridge.counters import Counters  # noqa: E402
from mavlink_bridge.scanner import FrameScanner  # noqa: E402
from sitl.sim import SIM_COMPID  # noqa: E402

SLEEP_S = 0.0015
SPIN_S = 0.0002


def tick_datagram() -> bytes:
    """The simulator's datagram to vehicle 1: its state, then vehicles 2 and 3's NBR, each frame
    packed by a real link (sent over loopback and read back)."""
    rx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    rx.bind(("127.0.0.1", 0))
    rx.settimeout(2.0)
    url = f"udpout:127.0.0.1:{rx.getsockname()[1]}"
    st = VehicleState(1)
    st.time_usec, st.x_m, st.y_m, st.z_m, st.airspeed_m_s = 2_000_000, 120.0, -40.0, 100.0, 28.0
    parts = []
    sim = open_link(url, sysid=1, compid=SIM_COMPID)
    sim.send_state(st)
    parts.append(rx.recv(65536))
    for sysid in (2, 3):
        fw = open_link(url, sysid=sysid, compid=1)
        ns = NeighbourState(sysid)
        ns.time_usec, ns.theta_rad, ns.valid = 2_000_000, 0.25 * sysid, True
        fw.send_neighbour(ns)
        parts.append(rx.recv(65536))
        fw.close()
    sim.close()
    rx.close()
    return b"".join(parts)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--calls", type=int, default=3000, help="calls per piece and condition")
    args = ap.parse_args()
    dg = tick_datagram()
    scanner = FrameScanner(Counters())
    delivered = scanner.feed(dg)
    law = Case(FormationController, 100, "proposed")
    pieces = {"receive (FrameScanner.feed)": lambda k: scanner.feed(dg),
              "law (compiled update)": law.tick}
    sweep = np.ones(1_000_000)  # 8 MB, beyond this machine's caches

    def wait(cond: str) -> None:
        if cond == "after an 8 MB sweep":
            sweep.__iadd__(1.0)
        elif cond != "warm":
            time.sleep(SLEEP_S)
            if cond == "after the sleep and a 200 us spin":
                end = time.perf_counter() + SPIN_S
                while time.perf_counter() < end:
                    pass

    hot = {p: [] for p in pieces}
    for p, fn in pieces.items():
        for k in range(5 * args.calls):
            t0 = time.perf_counter_ns()
            fn(k)
            hot[p].append(time.perf_counter_ns() - t0)
    conds = ["warm", "after an 8 MB sweep", "after a 1.5 ms sleep",
             "after the sleep and a 200 us spin"]
    samples = {(p, c): [] for p in pieces for c in conds}
    for k in range(args.calls):
        for c in conds:
            for p, fn in pieces.items():
                if c == "warm":
                    fn(k)  # the call before is the same call
                wait(c)
                t0 = time.perf_counter_ns()
                fn(k)
                samples[p, c].append(time.perf_counter_ns() - t0)
    print(f"{len(dg)}-byte datagram, {delivered} messages delivered per feed; {args.calls} calls "
          "per piece and condition, interleaved")
    for p in pieces:
        print(p)
        b2b = float(np.median(hot[p])) / 1e3
        print(f"  {'back to back':<36} median {b2b:7.1f} us  p90 "
              f"{np.percentile(hot[p], 90) / 1e3:7.1f} us")
        for c in conds:
            a = np.asarray(samples[p, c]) / 1e3
            med = float(np.median(a))
            print(f"  {c:<36} median {med:7.1f} us  p90 {np.percentile(a, 90):7.1f} us  "
                  f"({med / b2b:.1f}x back to back)")


if __name__ == "__main__":
    main()
