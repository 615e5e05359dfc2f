"""A minimal firmware stand-in for the simulator's tests and benchmark: one process, many vehicles.

For each vehicle it opens `udpout:127.0.0.1:PORT` (from the simulator's ports file), sends
HEARTBEAT (1 Hz) and answers every state with one ActuatorCommand of fixed trim values whose
`time_usec` is the state's (the lockstep token). No control law: it is the cheapest answer, so
the simulator's own cost is what a benchmark measures.

Faults on demand (for the tests):
  --bad-sysid S --bad-kind nan|range|clamp --bad-from-s T   vehicle S answers with NaN aileron,
        aileron = 5 (outside even the link's ±1.05) or aileron = 1.03 (inside the link's margin,
        clamped by the simulator) from sim time T on
  --silent-sysid S --silent-from-s T                        vehicle S stops answering at T
  --nbr                                                      also send a neighbour state per tick
  --stall-at-s T --stall-s W     the whole process stops for W s of wall time at the first state
        of sim time T or later (every vehicle silent at once: a stalled machine or link), then
        answers on, the states that waited in its sockets first
Exits when no state has come for --idle-exit-s seconds after the first one (the simulator ended).

    python3 -m hil_tests.support.sim_responder --ports-file PORTS.json [--throttle 0.57] [...]
"""
from __future__ import annotations

import argparse
import json
import math
import selectors
import sys
import time
from pathlib import Path


def main(argv=None) -> int:  # noqa: C901, PLR0915 -- the fake simulator's whole loop; not split yet
    ap = argparse.ArgumentParser()
    ap.add_argument("--ports-file", type=Path, required=True)
    ap.add_argument("--wait-s", type=float, default=30.0, help="wait for the ports file")
    ap.add_argument("--throttle", type=float, default=0.57)
    ap.add_argument("--elevator", type=float, default=0.0)
    ap.add_argument("--bad-sysid", type=int, default=0)
    ap.add_argument("--bad-kind", choices=("nan", "range", "clamp"), default="nan")
    ap.add_argument("--bad-from-s", type=float, default=0.0)
    ap.add_argument("--silent-sysid", type=int, default=0)
    ap.add_argument("--silent-from-s", type=float, default=0.0)
    ap.add_argument("--nbr", action="store_true")
    ap.add_argument("--stall-at-s", type=float, default=-1.0)
    ap.add_argument("--stall-s", type=float, default=0.0)
    ap.add_argument("--idle-exit-s", type=float, default=3.0)
    ap.add_argument("--max-wall-s", type=float, default=600.0)
    args = ap.parse_args(argv)

    from firmware_py.base.structs import ActuatorCommand, NeighbourState
    from mavlink_bridge import open_link, rx_kernel

    # as a firmware's Host.prepare: the receive path's compiled scan loaded before the first
    # state (loaded on it, it held the first answers ~0.5 s, past the simulator's retransmission)
    rx_kernel.warm_up_once()

    t_end = time.monotonic() + args.wait_s
    while True:
        try:
            doc = json.loads(args.ports_file.read_text())
            break
        except (OSError, ValueError):
            if time.monotonic() > t_end:
                print("responder: no ports file", file=sys.stderr)
                return 2
            time.sleep(0.02)
    vehicles = sorted((int(s), int(p)) for s, p in doc["vehicles"].items())
    links, cmds, nbrs = [], [], []
    sel = selectors.DefaultSelector()
    for k, (sysid, port) in enumerate(vehicles):
        ln = open_link(f"udpout:127.0.0.1:{port}", sysid=sysid, compid=1)
        links.append(ln)
        c = ActuatorCommand(sysid)
        c.throttle = args.throttle
        c.elevator = args.elevator
        cmds.append(c)
        nbrs.append(NeighbourState(sysid))
        sel.register(ln.fileno(), selectors.EVENT_READ, k)
    bad_us = int(args.bad_from_s * 1e6)
    silent_us = int(args.silent_from_s * 1e6)
    stall_us = int(args.stall_at_s * 1e6) if args.stall_at_s >= 0 else None
    answered = [0] * len(links)
    nbr_in = [0] * len(links)  # neighbour states of the other vehicles, forwarded by the sim
    got_state = [False] * len(links)
    last_hb = 0.0
    last_state = None
    t_stop = time.monotonic() + args.max_wall_s

    def make_handler(k):
        ln, c, nb = links[k], cmds[k], nbrs[k]
        sysid = vehicles[k][0]
        bad = sysid == args.bad_sysid
        silent = sysid == args.silent_sysid

        def on_msg(msg, obj):
            nonlocal last_state, stall_us
            mid = msg.get_msgId()
            if mid == 350 and msg.get_srcSystem() != sysid:
                nbr_in[k] += 1
                return
            if mid != 115 or obj is None:  # HIL_STATE_QUATERNION completes a state
                return
            got_state[k] = True
            last_state = time.monotonic()
            t = obj.time_usec
            if stall_us is not None and t >= stall_us:
                stall_us = None
                time.sleep(args.stall_s)
            if silent and t >= silent_us:
                return
            if args.nbr:
                nb.time_usec = t
                ln.send_neighbour(nb, flush=False)
            c.time_usec = t
            if bad and t >= bad_us:
                value = {"nan": math.nan, "range": 5.0, "clamp": 1.03}[args.bad_kind]
                if args.bad_kind == "clamp":
                    c.aileron = value
                    ln.send_actuator(c)
                    c.aileron = 0.0
                else:  # the link refuses to send these: build the raw message ourselves
                    ctl = [0.0] * 16
                    ctl[0], ctl[2] = value, args.throttle
                    ln.send(ln.mav.hil_actuator_controls_encode(t, ctl, 0, 1))
            else:
                ln.send_actuator(c)
            answered[k] += 1

        return on_msg

    handlers = [make_handler(k) for k in range(len(links))]
    try:
        while True:
            now = time.monotonic()
            if now > t_stop:
                break
            if now - last_hb > 1.0:
                for ln in links:
                    ln.send_heartbeat()
                last_hb = now
            if last_state is not None and now - last_state > args.idle_exit_s:
                break
            for key, _ in sel.select(0.2):
                k = key.data
                links[k].poll(handlers[k])
    except KeyboardInterrupt:
        pass
    finally:
        for ln in links:
            ln.close()
    print(f"responder: answered {answered} nbr_in {nbr_in}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
