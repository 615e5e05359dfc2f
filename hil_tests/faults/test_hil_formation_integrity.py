"""Issue 12 through the full stack: one of the three UAVs leaves 40 s into the default jsbsim-b
flight (lockstep, coordination on): disarmed from its GCS link (it says `valid = False` from that
tick on), its firmware killed, or put into its loss-of-state failsafe by cutting the simulator's
datagrams to it (in the last two it falls silent, and its neighbours drop it at their neighbour
timeout). The other two drop it from their consensus and coordination, and keep their no-fault
max |e| (each axis) and the shape error between themselves within 10 % (the issue's target).

Flown with both the backstepping law and the scenario's own proposed one (the bounded-policy
variant of issue 13). The proposed law of 2026-12-16 (the paper's quadratic policy) was chaotic on
jsbsim-b: 1 mm of UAV 1's initial error moved the fleet by 1.31 m at t = 70 s, and the disarm's
wall-clock-dependent tick moved the pair's shape error from 1.214 m to 1.18–2.57 m, so the test
then flew backstepping only. Today's variant keeps that 1 mm to 5.6 cm at 70 s (backstepping:
1.2–1.9 mm), and its six runs of 2026-12-24 were within 10 % (docs/controller.md, "Leaving the
formation").

The others' max |e| is taken over the ticks on which *their* θ is known: metrics.json's per-UAV
table (`_own_ticks`). Table III's own sums need every vehicle's, and a killed or silent vehicle's
θ is unknown from the fault on: the fleet's Table III ends at the fault, and until 2026-12-24 the
kill and failsafe cases checked the max |e| of 213 and 23 ticks after it.

Before issue 12 the disarmed UAV kept publishing valid neighbour states and dragged the others to
a max |e| of 256 m, 15× their no-fault 17 m (the issue's lockstep measurement, proposed law).

The no-fault figures are those of `formation fly jsbsim-b --controller backstepping` and of the
default `formation fly` (proposed) at this commit (lockstep, so deterministic; backstepping's run
2026-12-16, again 2026-12-17 with the same figures, and re-flown after `inner_loop.speed_ki`
went from 0.06 to 0.15; proposed's 2026-12-24):
Table III max fluctuation per axis of UAVs 1 and 3, and the max of the distance between their
formation origins |(p_1 − Δp_1) − (p_3 − Δp_3)| over t ≥ transient and over t ≥ 40 s
(backstepping's first is at t = 30 s, before any fault, so only the second can see what the
fault does; proposed's are one, at 68.8 s).
"""
from __future__ import annotations

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as mavlink2

from hil_tests.support.geometry import truth_origins_m
from hil_tests.support.lossy_proxy import DOWN, LossyProxyProcess
from hil_tests.support.processes import wait_for
from hil_tests.support.stack import ManualFlight

DISARM_AT_S = 40.0
VICTIM = 2
OTHERS = (1, 3)
# no-fault, backstepping, jsbsim-b (x, y, z max fluctuation, m)
# (re-flown 2026-12-17 with the airspeed hold's integral at 0.15; with 0.06 they were
# (3.995, 2.855, 2.689), (3.955, 2.838, 2.641), 0.968 and 0.629 m)
# per controller: {sysid: (x, y, z) max fluctuation}, the pair's shape error max for t ≥ transient
# (30 s) and for t ≥ DISARM_AT_S (the window the fault can change)
NO_FAULT = {
    "backstepping": ({1: (3.958, 2.871, 2.627), 3: (3.935, 2.857, 2.579)},
                     0.750, 0.594),  # both at t = 30.0 s
    # jsbsim-b's own law (the bounded-policy variant), from the default `formation fly`
    # (2026-12-24): the pair's maximum is at t = 68.8 s, so it is both windows'
    "proposed": ({1: (3.325, 2.116, 2.312), 3: (3.236, 2.138, 2.128)}, 1.415, 1.415),
}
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


def _others_max_e_m(doc: dict, controller: str, sc) -> dict[int, tuple[float, float, float]]:
    """Each of OTHERS' max |e| per axis over t ≥ transient, from metrics.json's per-UAV table
    (`_own_ticks`: each UAV over the ticks where *its own* θ is known; the fleet's Table III sums
    over the ticks where every vehicle's is, and after a kill or in the failsafe the victim's θ
    is unknown, so the fleet's table ends at the fault and its max fluctuation cannot see what
    the fault does). Asserts that those ticks cover the flight after the fault: at most 1 % of
    its ticks missing, and the last second there."""
    run = doc["_runs"][controller]
    flown_s, tick_s = run["sim_s_run"], sc.scenario.tick_us * 1e-6
    n_ticks = round(flown_s / tick_s) + 1
    n_after = round((flown_s - DISARM_AT_S) / tick_s)
    out = {}
    for s in OTHERS:
        own = run["own_ticks"][str(s)]
        print(f"UAV {s}: error known on {own['ticks_used']} of {n_ticks} ticks, to t = "
              f"{own['until_s']:g} s (the whole fleet's on {run['ticks_used']})")
        assert n_ticks - own["ticks_used"] <= 0.01 * n_after and own["until_s"] >= flown_s - 1.0
        rows = doc["_own_ticks"][controller][str(s)]
        out[s] = tuple(rows[axis]["max_fluctuation"] for axis in "xyz")
    return out


def _check_tables(flight, fault: str, controller: str, sc) -> dict:
    """table.txt and metrics.json after the fault: Table III of the fleet to the end after a
    disarm (the disarmed law still steps, its θ is known), to the fault after a kill or in the
    failsafe, and table.txt then says so and adds each UAV's own table. Returns OTHERS' max |e|
    (`_others_max_e_m`)."""
    from tools.flight.fly import analyse_run
    doc = analyse_run(flight.folder, plots=False)
    run = doc["_runs"][controller]
    table = (flight.folder / "table.txt").read_text()
    title = table.splitlines()[0]
    print(f"Table III until t = {run['table_until_s']} s of {run['sim_s_run']} s: {title}")
    if fault == "disarm":
        assert run["table_until_s"] >= run["sim_s_run"] - 0.02 and "only:" not in title
        assert "each UAV over the ticks its own error is known" not in table
    else:
        assert DISARM_AT_S <= run["table_until_s"] < DISARM_AT_S + 2.0
        assert f"over t <= {run['table_until_s']:g} s only:" in title, title
        assert "Table III, each UAV over the ticks its own error is known (UAV1 t <= " in table
    # the shape error: the fleet's grows with the UAV that left, the others' stays a formation's
    shape = doc["_shape"][controller]
    print(f"shape error after the transient: the fleet's {shape['max_m']:.3f} m, among the UAVs "
          f"still flying the formation {shape['flying_max_m']:.3f} m")
    assert shape["left"] and shape["flying_max_m"] < shape["max_m"]
    assert "among the UAVs still flying the formation max" in table
    return _others_max_e_m(doc, controller, sc)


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
        route = proxy.listen_ports.index(flight.fw_ports[VICTIM])
        proxy.block(DOWN, route=route)


@pytest.mark.timeout(900)
@pytest.mark.slow
@pytest.mark.parametrize("controller", ["backstepping", "proposed"])
@pytest.mark.parametrize("fault", ["disarm", "kill", "failsafe"])
def test_uav_leaving_at_40_s_the_others_keep_the_formation(fault, controller, procs, tmp_path):
    """disarm: MAV_CMD_COMPONENT_ARM_DISARM from its GCS link, it says valid = False; kill: its
    firmware is SIGKILLed; failsafe: the simulator's datagrams to it are cut in a LossyProxy
    (no loss otherwise) and it enters its loss-of-state failsafe. After a kill or in the
    failsafe it sends no NBR (in lockstep a firmware without states answers nothing), so the
    others drop it at their neighbour timeout, and the simulator flies it on trim after 300 ms
    (`sitl.on_timeout = "trim"`; these two sitl fields do not change a flight without a fault)."""
    from firmware_py.scenario import load_scenario
    no_fault_max_e, no_fault_pair_m, no_fault_pair_after_m = NO_FAULT[controller]
    overrides = {"controller.kind": controller}
    if fault != "disarm":
        overrides.update({"sitl.vehicle_timeout_ms": 300, "sitl.on_timeout": "trim"})
    sc = load_scenario("jsbsim-b", overrides)
    assert sc.controller.path_sync == "consensus" and sc.controller.kind == controller
    # The proxy in a process of its own: as a thread of this process, a 300 ms stall of it (a
    # CI run of 2026-12-25) cut every link at once, and the others went into failsafe.
    proxy = LossyProxyProcess().start() if fault == "failsafe" else None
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
            flight.stop_sim()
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
    max_e = _check_tables(flight, fault, controller, sc)
    for s in OTHERS:
        got = max_e[s]
        print(f"UAV {s}: max |e| x/y/z " + " / ".join(f"{g:.3f}" for g in got) + " m (no fault "
              + " / ".join(f"{r:.3f}" for r in no_fault_max_e[s]) + ")")
        for g, r in zip(got, no_fault_max_e[s]):
            assert g <= WITHIN * r, (s, got, no_fault_max_e[s])
    truth = flight.truth()
    for from_s, ref in ((sc.scenario.transient_s, no_fault_pair_m),
                        (DISARM_AT_S, no_fault_pair_after_m)):
        pair = _pair_shape_m(sc, truth, from_s)
        print(f"UAVs {OTHERS}: shape error between them for t >= {from_s:g} s {pair:.3f} m "
              f"(no fault {ref:.3f})")
        assert pair <= WITHIN * ref, (from_s, pair, ref)
