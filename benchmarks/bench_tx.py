"""CPU of the send path for the stack's per-tick messages: a firmware's answer (NBR, then
SERVO_OUTPUT_RAW and HIL_ACTUATOR_CONTROLS: `Link.send_answer`, or in a tree without it the
two sends it stands for) and the simulator's state (LOCAL_POSITION_NED_COV and
HIL_STATE_QUATERNION), each framed, counted and written to the link's tlog as in a flight; the
datagram is handed to a stand-in for the socket (the sendto syscall is not in the figure).

    python3 benchmarks/bench_tx.py [--sends 20000] [--rounds 3]
    python3 benchmarks/bench_tx.py --ab OLD_TREE [--rounds 5]

With `--ab OLD_TREE` (e.g. `git archive HEAD~1 | tar -x -C /tmp/old`) each round is measured in a
fresh process of that tree's code and of this one's, alternately (old, new, old, …), and each new
figure is printed against the mean of the two old ones beside it. Asserts nothing.
"""
from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

from ab_rounds import alternate, run_in_tree  # benchmarks/ab_rounds.py, beside this script

ROOT = Path(__file__).resolve().parents[1]

# One measurement, against the API both trees have; prints one JSON line.
_ONE = r"""
import json, os, sys, tempfile, time
from firmware_py.base.structs import ActuatorCommand, NeighbourState, VehicleState
from mavlink_bridge.link import Link
sends = int(sys.argv[1])
with tempfile.TemporaryDirectory() as tmp:
    link = Link("udpin:127.0.0.1:0", sysid=1, compid=1, tlog_path=os.path.join(tmp, "a.tlog"))
    link._transport.write = lambda data, counters: True  # no syscall: the encode alone
    a = ActuatorCommand(1)
    a.aileron, a.elevator, a.throttle, a.rudder = 0.1, -0.2, 0.6, 0.01
    a.phi_c_rad, a.gamma_c_rad, a.airspeed_c_m_s = 0.3, 0.02, 20.0
    a.pwm_us[:] = [1550, 1400, 1600, 1505, 1500, 1500, 1500, 1500]  # the inner loop's ints
    n = NeighbourState(1)
    n.e_m[:], n.theta_rad, n.valid = (0.1, 0.2, 0.3), 12.345, True
    s = VehicleState(1)
    s.x_m, s.y_m, s.z_m, s.airspeed_m_s, s.yaw_rad, s.lat_deg = 10.0, 20.0, 100.0, 20.0, 0.5, 47.0
    send_answer = getattr(link, "send_answer", None)  # since 2026-12-25 (the compiled answer)

    def answers():
        for k in range(sends):
            a.time_usec = n.time_usec = 2000 * k
            if send_answer is not None:
                send_answer(n, a)
            else:
                link.send_neighbour(n, flush=False)
                link.send_actuator(a)

    def states():
        for k in range(sends):
            s.time_usec = 2000 * k
            link.send_state(s)

    def best(fn):  # the least of five passes: the machine's noise only ever adds
        out = []
        for _ in range(5):
            t0 = time.process_time()
            fn()
            out.append(time.process_time() - t0)
        return min(out) / sends * 1e6

    answer_us, state_us = best(answers), best(states)
    link.close()
print(json.dumps({"answer_us": answer_us, "state_us": state_us}))
"""


def measure(tree: Path, sends: int) -> dict:
    return run_in_tree(tree, _ONE, sends, timeout_s=600)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sends", type=int, default=20_000)
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--ab", type=Path, default=None, metavar="OLD_TREE")
    args = ap.parse_args()
    if args.sends < 1 or args.rounds < 1:
        print("bench_tx.py: --sends and --rounds ≥ 1", file=sys.stderr)
        return 2
    if args.ab is not None and not (args.ab / "mavlink_bridge" / "link.py").is_file():
        print(f"bench_tx.py: --ab {args.ab}: not a checkout of this project (no "
              f"mavlink_bridge/link.py)", file=sys.stderr)
        return 2
    print(f"machine: {os.cpu_count()} cores, load {os.getloadavg()[0]:.2f}, "
          f"{time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())}; µs of CPU per send, "
          f"the least of five passes of {args.sends} sends")

    def fmt(r: dict) -> str:
        return f"answer (NBR + SOR + HAC) {r['answer_us']:.1f} µs, state {r['state_us']:.1f} µs"

    if args.ab is None:
        for k in range(args.rounds):
            print(f"round {k + 1}: {fmt(measure(ROOT, args.sends))}")
        return 0
    rounds = alternate(lambda: measure(args.ab, args.sends), lambda: measure(ROOT, args.sends),
                       args.rounds, lambda tag, r: print(f"{tag}: {fmt(r)}"))
    for k, (new, before, after) in enumerate(rounds, 1):
        ratios = {key: (before[key] + after[key]) / 2 / new[key] for key in new}
        print(f"round {k}: old/new answer {ratios['answer_us']:.2f}×, "
              f"state {ratios['state_us']:.2f}×")
    return 0


if __name__ == "__main__":
    sys.exit(main())
