"""Issue 12 through the full stack: one of the three UAVs leaves 40 s into the default jsbsim-b
flight (lockstep, coordination on): disarmed from its GCS link (it says `valid = False` from that
tick on), its firmware killed, or put into its loss-of-state failsafe by cutting the simulator's
datagrams to it (in the last two it falls silent, and its neighbours drop it at their neighbour
timeout). The other two drop it from their consensus and coordination, and keep their no-fault
max |e| (each axis) and the shape error between themselves within 10 % (the issue's target).

Flown with the backstepping law, not the scenario's proposed one: the mechanism under test (the
NBR valid flag, the drop, the coordination over what is left) is the same for every law, and the
backstepping closed loop is deterministic enough for a 10 % bound to mean something. The proposed
law's is not: on jsbsim-b it is chaotic. Measured 2026-12-16 with `formation fly` (lockstep, no
fault): moving UAV 1's initial error by 1 mm moved the fleet's positions by 0.41 m at t = 10 s and
1.31 m at t = 70 s with the proposed law, and by 1.2–1.9 mm all flight long with backstepping.
The proposed law's no-fault maxima themselves moved by up to 8 % (UAV 3 z: 2.687 → 2.903 m),
and the disarm landing at a wall-clock-dependent tick (40.05–40.12 s) is a larger perturbation
than that: in six proposed-law disarm/kill runs the pair's shape error was 1.18, 1.21, 1.21,
2.07, 2.17 and 2.57 m against 1.214 m without the fault, a ~5 s excursion in the turn in the last
three. So the target is not met with the proposed law (hil_tests/README.md, known failures).

Before issue 12 the disarmed UAV kept publishing valid neighbour states and dragged the others to
a max |e| of 256 m, 15× their no-fault 17 m (the issue's lockstep measurement, proposed law).

The no-fault figures are those of `formation fly jsbsim-b --controller backstepping` at this
commit (lockstep, so deterministic; run 2026-12-16, again 2026-12-17 with the same figures, and
re-flown after `inner_loop.speed_ki` went from 0.06 to 0.15):
Table III max fluctuation per axis of UAVs 1 and 3, and the max of the distance between their
formation origins |(p_1 − Δp_1) − (p_3 − Δp_3)| over t ≥ transient and over t ≥ 40 s (the
first is at t = 30 s, before any fault, so only the second can see what the fault does).
"""
from __future__ import annotations

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as mavlink2

from hil_tests.support.geometry import truth_origins_m
from hil_tests.support.lossy_proxy import DOWN, LossyProxy
from hil_tests.support.processes import wait_for
from hil_tests.support.stack import ManualFlight

DISARM_AT_S = 40.0
VICTIM = 2
OTHERS = (1, 3)
CONTROLLER = "backstepping"
# no-fault, backstepping, jsbsim-b (x, y, z max fluctuation, m)
# (re-flown 2026-12-17 with the airspeed hold's integral at 0.15; with 0.06 they were
# (3.995, 2.855, 2.689), (3.955, 2.838, 2.641), 0.968 and 0.629 m)
NO_FAULT_MAX_E = {1: (3.958, 2.871, 2.627), 3: (3.935, 2.857, 2.579)}
NO_FAULT_PAIR_SHAPE_M = 0.750        # max for t >= transient (30 s): it is at 30.0 s
NO_FAULT_PAIR_SHAPE_AFTER_M = 0.594  # max for t >= DISARM_AT_S, the window the fault can change
WITHIN = 1.10


def _pair_shape_m(sc, truth, from_s: float) -> float:
    """max over t ≥ from_s of |(p_1 − Δp_1) − (p_3 − Δp_3)| (m), printed with a few samples."""
    t, sysids, o = truth_origins_m(sc, truth)
    a, b = sysids.index(OTHERS[0]), sysids.index(OTHERS[1])
    d = np.linalg.norm(o[:, a] - o[:, b], axis=1)
    after = t >= from_s
    k = int(np.flatnonzero(after)[np.argmax(d[after])])
    samples = " ".join(f"{tt:g}:{d[np.argmin(abs(t - tt))]:.2f}" for tt in range(30, 121, 5))
    print(f"pair shape error max for t >= {from_s:g} s: {d[k]:.3f} m at t = {t[k]:.2f} s; "
          f"{samples}")
    return float(d[k])


def _start_fault(fault, flight, proxy) -> None:
    """Put UAV VICTIM out of the formation, the `fault` way (the test's docstring)."""
    import signal

    if fault == "disarm":
        flight.fw_gcs[VICTIM].send(mavlink2.MAVLink_command_long_message(
            VICTIM, 1, mavlink2.MAV_CMD_COMPONENT_ARM_DISARM, 0, 0, 0, 0, 0, 0, 0, 0), VICTIM)
    elif fault == "kill":
        flight.fw[VICTIM].signal(signal.SIGKILL)
        flight.fw[VICTIM].wait(5)
    else:  # failsafe: its states (and the neighbours' states forwarded with them) stop
        route = [r.listen_port for r in proxy.routes].index(flight.fw_ports[VICTIM])
        proxy.block(DOWN, route=route)


@pytest.mark.timeout(900)
@pytest.mark.slow
@pytest.mark.parametrize("fault", ["disarm", "kill", "failsafe"])
def test_uav_leaving_at_40_s_the_others_keep_the_formation(fault, procs, tmp_path):
    """disarm: MAV_CMD_COMPONENT_ARM_DISARM from its GCS link, it says valid = False; kill: its
    firmware is SIGKILLed; failsafe: the simulator's datagrams to it are cut in a LossyProxy
    (no loss otherwise) and it enters its loss-of-state failsafe. After a kill or in the
    failsafe it sends no NBR (in lockstep a firmware without states answers nothing), so the
    others drop it at their neighbour timeout, and the simulator flies it on trim after 300 ms
    (`sitl.on_timeout = "trim"`; these two sitl fields do not change a flight without a fault)."""
    from firmware_py.scenario import load_scenario
    overrides = {"controller.kind": CONTROLLER}
    if fault != "disarm":
        overrides.update({"sitl.vehicle_timeout_ms": 300, "sitl.on_timeout": "trim"})
    sc = load_scenario("jsbsim-b", overrides)
    assert sc.controller.path_sync == "consensus" and sc.controller.kind == CONTROLLER
    proxy = LossyProxy().start() if fault == "failsafe" else None
    flight = ManualFlight(procs, tmp_path / "f", sc, lockstep=True, proxy=proxy)
    try:
        flight.start()
        wait_for(lambda: flight.form_time_s(VICTIM) >= DISARM_AT_S, 600, interval_s=0.01,
                 what=f"UAV {VICTIM} at t = {DISARM_AT_S:g} s")
        _start_fault(fault, flight, proxy)
        rc = flight.wait_sim(600)
        assert rc == 0, flight.describe()
    finally:
        flight.stop_firmwares()
        if flight.sim is not None:
            flight.sim.stop()
        flight.close()
        if proxy is not None:
            proxy.stop()
    if fault == "failsafe":
        said = [m.text for _, m in flight.fw_gcs[VICTIM].of("STATUSTEXT", src=VICTIM)]
        assert any(t.startswith("failsafe: no state for") for t in said), said
        assert flight.report(VICTIM)["failsafe_entries"] >= 1
    nbr = flight.nbr()
    t_v, valid_v = np.asarray(nbr.t_us[VICTIM]), np.asarray(nbr.valid[VICTIM])
    if fault == "disarm":
        t_off = int(t_v[~valid_v][0])  # its first invalid neighbour state
        print(f"\nUAV {VICTIM} disarmed: first invalid NBR at t = {t_off / 1e6:.3f} s")
        assert not valid_v[t_v >= t_off].any(), "the disarmed UAV said valid again"
    else:
        t_off = int(t_v[-1])  # its last neighbour state
        print(f"\nUAV {VICTIM} {fault}: last NBR at t = {t_off / 1e6:.3f} s")
    assert DISARM_AT_S <= t_off / 1e6 < DISARM_AT_S + 2.0
    for s in OTHERS:
        r = flight.report(s)
        print(f"UAV {s}: " + ", ".join(f"{k} {r[k]}" for k in sorted(r)
                                       if isinstance(r[k], (int, float)) and not
                                       isinstance(r[k], bool))[:600])
        assert r["neighbour_dropouts"] >= 1
    m = flight.metrics()
    for s in OTHERS:
        got = tuple(m[str(s)][a]["max_fluctuation"] for a in "xyz")
        print(f"UAV {s}: max |e| x/y/z " + " / ".join(f"{g:.3f}" for g in got) + " m (no fault "
              + " / ".join(f"{r:.3f}" for r in NO_FAULT_MAX_E[s]) + ")")
        for g, r in zip(got, NO_FAULT_MAX_E[s]):
            assert g <= WITHIN * r, (s, got, NO_FAULT_MAX_E[s])
    truth = flight.truth()
    for from_s, ref in ((sc.scenario.transient_s, NO_FAULT_PAIR_SHAPE_M),
                        (DISARM_AT_S, NO_FAULT_PAIR_SHAPE_AFTER_M)):
        pair = _pair_shape_m(sc, truth, from_s)
        print(f"UAVs {OTHERS}: shape error between them for t >= {from_s:g} s {pair:.3f} m "
              f"(no fault {ref:.3f})")
        assert pair <= WITHIN * ref, (from_s, pair, ref)
