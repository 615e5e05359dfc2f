"""A firmware restarted in flight, on the JSBSim airframe, in one process: where does it come back?

    python3 benchmarks/rejoin_jsbsim.py [--kind KIND] [--out-s 10.5 10.8 11.1] [--trim-s 7]
                                        [--fault restart|disarm] [--end-s 90]
                                        [--set SECTION.FIELD=VALUE ...] [--trace-every-s S]

The full stack's kill-and-restart (hil_tests/faults/test_hil_faults.py) flies one kill time
(10.5 s, the simulator paused for it); until 2026-12-25 the kill landed wherever the wall clock
put it, and each flight came back from somewhere else (22–159 m off its path, docs/controller.md
"From further off"). This flies the same fault at any kill times, in seconds each, without
MAVLink or processes (tools/flight/outage_loop.py on its JSBSim airframe): the jsbsim-b
scenario's three J3Cubs in `JSBSimBackend`, each with its own `FormationController` and
`InnerLoop` (the firmware's law and inner loop, the NBR rows and θ_j one tick old, as in
lockstep), the victim (UAV 3) on trim from `out_s` for `trim_s` (a dead
firmware: the simulator flies its trim command, its neighbours drop it), then a fresh controller
and inner loop (a restarted firmware: its first tick is after t = 0, so it rejoins). Not the stack
bit for bit (no float32 wire rounding, no failsafe stage); the same airframe, laws and gains.
`--fault disarm` flies a re-arm instead: throttle cut and surfaces centred while out (the law and
the inner loop running on, its NBR row invalid), then `request_rejoin` on the running law.

For each out_s it prints: how far from its slot the victim came back (its formation origin
against the others' mean, at its return), the time until it is within 2 m of its slot for good,
its max |e| over the last 10 s, the others' max |e| after the return (and over the flight before
the fault, past the transient), and the share of ticks after the return with the bank command at
its limit. Prints figures; asserts nothing.
"""
from __future__ import annotations

import argparse
import math
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from firmware_py.scenario import load_scenario  # noqa: E402
from tools.flight.outage_loop import FlightFailed, JSBSimAirframe, fly, time_back_s  # noqa: E402


def summary(sc, kind: str, victim: int, out_s: float, trim_s: float, end_s: float,
            fault: str = "restart") -> dict:
    """The module docstring's figures of one flight (tools/flight/outage_loop.py on the JSBSim
    airframe); raises FlightFailed."""
    back_s = out_s + trim_s
    r = fly(sc, kind, victim, out_s, back_s, end_s, airframe=JSBSimAirframe(sc), fault=fault)
    ts, slot, err = r.t_s, r.slot_m, r.e_m
    after = ts >= back_s
    others = [j for j in range(sc.n_vehicles) if j != victim]
    before = (ts > sc.scenario.transient_s) & (ts < out_s)
    return {"out_s": out_s, "back_e_m": float(slot[after][0]),
            # within 2 m for good, as the slot tests measure it
            "in_slot_after_s": time_back_s(ts, slot, back_s),
            "victim_last10_max_e_m": float(err[ts >= end_s - 10, victim].max()),
            "others_after_max_e_m": float(err[after][:, others].max()),
            "others_before_max_e_m": float(err[before][:, others].max()) if before.any()
            else math.nan,
            "bank_saturated_share": r.bank_at_limit_share,
            "series": (ts, slot, err[:, victim], r.victim_phi_c_rad)}


def _bad(text: str) -> int:
    print(f"rejoin_jsbsim.py: {text}", file=sys.stderr)
    return 2


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenario", default="jsbsim-b")
    ap.add_argument("--kind", default=None, help="controller (default: the scenario's)")
    ap.add_argument("--out-s", type=float, nargs="+", default=[10.5, 10.8, 11.1])
    ap.add_argument("--trim-s", type=float, default=7.0,
                    help="how long the victim is out (on trim, or gliding when disarmed)")
    ap.add_argument("--fault", choices=("restart", "disarm"), default="restart",
                    help="restart: its firmware dead, the simulator flies its trim, then a fresh "
                         "firmware; disarm: throttle cut and surfaces centred, then re-armed")
    ap.add_argument("--end-s", type=float, default=90.0)
    ap.add_argument("--trace-every-s", type=float, default=0.0,
                    help="also print the victim's slot error, |e| and bank command this often")
    ap.add_argument("--set", action="append", default=[], metavar="SECTION.FIELD=VALUE")
    a = ap.parse_args()
    from firmware_py.base.errors import UserError
    from tools.flight.replay import param_overrides
    from tools.flight.scenario_toml import rebuild
    try:
        sc = load_scenario(a.scenario)
        if a.set:
            sc = rebuild(sc, param_overrides(a.set))
    except UserError as exc:  # a ScenarioError too: one line naming what was wrong
        return _bad(str(exc))
    late = [t for t in a.out_s if t < 0.0 or t + a.trim_s + 10.0 > a.end_s]
    if late or a.trim_s <= 0.0:
        return _bad(f"--out-s {late[0] if late else a.out_s[0]:g}: out at t >= 0 for --trim-s "
                    f"{a.trim_s:g} s > 0, leaving at least 10 s of flight before --end-s "
                    f"{a.end_s:g}")
    kind = a.kind or sc.controller.kind
    what = "on trim" if a.fault == "restart" else "disarmed"
    print(f"{a.scenario}, {kind}, UAV 3 {what} for {a.trim_s} s from each out_s, flown to "
          f"{a.end_s} s; set: {a.set or '-'}")
    for out_s in a.out_s:
        c0 = time.process_time()
        try:
            r = summary(sc, kind, sc.n_vehicles - 1, out_s, a.trim_s, a.end_s, a.fault)
        except FlightFailed as exc:
            print(f"rejoin_jsbsim.py: out {out_s:g} s: {exc}", file=sys.stderr)
            return 1
        print(f"out {out_s:5.2f} s: back {r['back_e_m']:6.1f} m from its slot, in its slot "
              f"{r['in_slot_after_s']:5.1f} s after, its max |e| over the last 10 s "
              f"{r['victim_last10_max_e_m']:6.1f} m, the others' after its return "
              f"{r['others_after_max_e_m']:5.2f} m (before {r['others_before_max_e_m']:.2f}), "
              f"bank at its limit {100 * r['bank_saturated_share']:4.1f} % "
              f"({time.process_time() - c0:.0f} s CPU)", flush=True)
        if a.trace_every_s > 0:
            ts, slot, e, phi = r["series"]
            step = max(1, int(round(a.trace_every_s / (ts[1] - ts[0]))))
            for j in range(0, ts.size, step):
                print(f"    t {ts[j]:6.1f} s  slot {slot[j]:6.1f} m  |e| {e[j]:6.1f} m  "
                      f"phi_c {math.degrees(phi[j]):6.1f} deg")
    return 0


if __name__ == "__main__":
    sys.exit(main())
