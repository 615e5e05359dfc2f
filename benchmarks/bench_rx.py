"""CPU of the receive path for the stack's per-tick datagrams, the compiled scan against the Python
path (`FrameScanner.rx_kernel` on / off), alternating in one process.

    python3 benchmarks/bench_rx.py [--vehicles 3] [--datagrams 10000] [--rounds 3]

Datagrams, built with the project's own senders: a firmware's (N − 1 forwarded NBR, then the
state's LOCAL_POSITION_NED_COV and HIL_STATE_QUATERNION), fed to a jsbsim-b firmware's own
handlers (`MavPort` → `VehicleLoop.on_state`, and its neighbour sink → `on_neighbour_rows`),
and the simulator's (one
firmware's answer: NBR, SERVO_OUTPUT_RAW, HIL_ACTUATOR_CONTROLS), fed without a handler; both
links write their tlog, as in a flight. Prints
µs of CPU per datagram for each, per round, and the ratio off/on.
"""
from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))

from firmware_py.base.structs import ActuatorCommand, NeighbourState, VehicleState  # noqa: E402
from firmware_py.runtime.clock import FakeClock  # noqa: E402
from firmware_py.runtime.mav_port import MavPort  # noqa: E402
from firmware_py.runtime.vehicle import VehicleLoop  # noqa: E402
from firmware_py.scenario import load_scenario  # noqa: E402
from mavlink_bridge import rx_kernel  # noqa: E402
from mavlink_bridge.link import Link  # noqa: E402


def _capture(sysid: int, compid: int):
    out: list = []
    link = Link("udpin:127.0.0.1:0", sysid=sysid, compid=compid)
    link._transport.write = lambda data, counters: out.append(bytes(data)) or True
    return link, out


def firmware_datagrams(n_vehicles: int, count: int) -> list[bytes]:
    """State k of vehicle 1 with its neighbours' NBR of tick k − 1 ahead of it."""
    sim, s_out = _capture(1, 51)
    nbrs = [_capture(j, 1) for j in range(2, n_vehicles + 1)]
    st, ns = VehicleState(1), NeighbourState(1)
    st.z_m, st.airspeed_m_s, st.yaw_rad, st.lat_deg, st.lon_deg = 500.0, 30.0, 1.57, 47.4, 8.5
    out = []
    for k in range(count):
        parts = []
        for j, (link, sent) in enumerate(nbrs):
            ns.sysid, ns.time_usec, ns.theta_rad = j + 2, k * 2000, 0.01 * k
            ns.e_m[:] = [0.1 * j, -0.2, 0.3]
            link.send_neighbour(ns)
            parts.append(sent.pop())
        st.time_usec, st.x_m, st.y_m = (k + 1) * 2000, 0.06 * k, 30.0 * 0.002 * k
        sim.send_state(st)
        out.append(b"".join(parts) + s_out.pop())
    return out


def answer_datagrams(count: int) -> list[bytes]:
    link, sent = _capture(2, 1)
    ns, a = NeighbourState(2), ActuatorCommand(2)
    a.throttle, a.airspeed_c_m_s = 0.57, 30.0
    a.pwm_us[:4] = [1500, 1520, 1570, 1490]
    out = []
    for k in range(count):
        ns.time_usec = a.time_usec = k * 2000
        ns.theta_rad, a.aileron = 0.01 * k, 0.001 * (k % 100)
        link.send_neighbour(ns, flush=False)
        link.send_actuator(a)
        out.append(sent.pop())
    return out


def _time(link, datagrams, handler) -> float:
    t0 = time.process_time()
    for d in datagrams:
        link.feed(d, handler)
    return (time.process_time() - t0) / len(datagrams) * 1e6


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--vehicles", type=int, default=3)
    ap.add_argument("--datagrams", type=int, default=10000)
    ap.add_argument("--rounds", type=int, default=3)
    a = ap.parse_args()
    if a.vehicles < 2 or a.datagrams < 1 or a.rounds < 1:
        print("bench_rx.py: --vehicles ≥ 2, --datagrams ≥ 1 and --rounds ≥ 1", file=sys.stderr)
        return 2
    rx_kernel.warm_up()
    sc = load_scenario("jsbsim-b")
    fw_in = firmware_datagrams(a.vehicles, a.datagrams)
    answers = answer_datagrams(a.datagrams)
    print(f"load {os.getloadavg()[0]:.2f}; datagrams: firmware {len(fw_in[0])} bytes "
          f"({a.vehicles - 1} NBR + state), answer {len(answers[0])} bytes")
    tmp = tempfile.mkdtemp(prefix="bench_rx-")
    for r in range(1, a.rounds + 1):
        figures = {}
        for on in (True, False):
            loop = VehicleLoop(sc, 1, FakeClock(), sim_port=None, pacing="lockstep",
                               gc_mode="never", log=lambda text: None)
            loop.start()
            fw = Link("udpin:127.0.0.1:0", sysid=1, compid=1,
                      tlog_path=os.path.join(tmp, "firmware.tlog"))
            sim = Link("udpin:127.0.0.1:0", sysid=250, compid=51,
                       tlog_path=os.path.join(tmp, "sim.tlog"))
            fw.rx.rx_kernel = sim.rx.rx_kernel = on
            port = MavPort(fw, 1, "sim")
            port._loop = loop
            try:
                figures[on] = (_time(fw, fw_in, port._handler), _time(sim, answers, None))
            finally:
                fw.close()
                sim.close()
        (fw_on, ans_on), (fw_off, ans_off) = figures[True], figures[False]
        print(f"round {r}: firmware datagram + handlers {fw_off:.1f} → {fw_on:.1f} µs "
              f"({fw_off / fw_on:.2f}×); simulator's answer datagram {ans_off:.1f} → "
              f"{ans_on:.1f} µs ({ans_off / ans_on:.2f}×)")
    for name in os.listdir(tmp):
        os.unlink(os.path.join(tmp, name))
    os.rmdir(tmp)
    return 0


if __name__ == "__main__":
    sys.exit(main())
