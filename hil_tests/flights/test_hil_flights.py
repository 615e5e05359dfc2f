"""End-to-end flights over real processes and loopback sockets, in lockstep.

What is proved:
- each scenario (paper A and B on the kinematic backend, their JSBSim variants) flies through the
  full stack (simulator process, one firmware process per UAV, MAVLink over UDP) with each of the
  three controllers, and its Table III metrics stay within the bounds below;
- on the kinematic backend the full stack agrees with the in-process closed loop
  (`tools.flight.closed_loop`), which flies the same law on the same model without MAVLink;
- Scenario A's reconfiguration and switching topology: the offsets change when the scenario says,
  the graph switches at the scheduled times and no faster than its dwell time (a switch inside the
  dwell is refused), and the formation re-forms;
- determinism: the same scenario and seed in lockstep gives bit-identical .tlog payloads.

Flights are short (a few simulated seconds, set by the overrides below). The bounds are the worst
value over UAVs and axes of each metric, from the measured run named beside them, times a margin
(MARGIN); they are stated here and in hil_tests/README.md and must not be loosened to make a
change pass: a change that needs looser bounds is a change of behaviour, to be argued for.
"""
from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from hil_tests.support.stack import ManualFlight, read_tlog_messages, worst

CONTROLLERS = ("proposed", "backstepping", "dob")

# Short flights: simulated seconds and the metrics' transient window for each scenario.
FLIGHT = {
    "paper-a": {"scenario.duration_s": 3.0, "scenario.transient_s": 1.5},
    "paper-b": {"scenario.duration_s": 3.0, "scenario.transient_s": 1.5},
    "jsbsim-a": {"scenario.duration_s": 4.0, "scenario.transient_s": 2.0},
    "jsbsim-b": {"scenario.duration_s": 4.0, "scenario.transient_s": 2.0},
}

MARGIN = 1.5  # bound = MARGIN × measured worst value (+ ABS_SLACK_M for the near-zero ones)
ABS_SLACK_M = 0.05

# Measured worst values {(scenario, controller): {metric: value}} of the full-stack flights above;
# the run each comes from is named in MEASURED_FROM. A (scenario, controller) without one fails.
MEASURED: dict[tuple[str, str], dict[str, float]] = {
    ("paper-a", "proposed"): {"iae": 25.2, "max_fluctuation": 12.39, "offset": 9.595},
    ("paper-a", "backstepping"): {"iae": 25.21, "max_fluctuation": 12.59, "offset": 9.637},
    ("paper-a", "dob"): {"iae": 25.2, "max_fluctuation": 12.39, "offset": 9.598},
    ("paper-b", "proposed"): {"iae": 21.47, "max_fluctuation": 10.14, "offset": 8.65},
    ("paper-b", "backstepping"): {"iae": 21.45, "max_fluctuation": 10.11, "offset": 8.606},
    ("paper-b", "dob"): {"iae": 21.34, "max_fluctuation": 10.04, "offset": 8.533},
    ("jsbsim-a", "proposed"): {"iae": 11.5, "max_fluctuation": 3.851, "offset": 2.906},
    ("jsbsim-a", "backstepping"): {"iae": 11.51, "max_fluctuation": 3.839, "offset": 2.908},
    ("jsbsim-a", "dob"): {"iae": 11.42, "max_fluctuation": 3.657, "offset": 1.903},
    # jsbsim-b re-measured 2026-12-13 15:26-15:34 UTC (pytest -m slow -k "jsbsim-b and full_stack",
    # same FLIGHT overrides) after the scenario's path (ax 1000 -> 2000 m) and its mu/theta_dot
    # limits (10 -> 0.003 rad/s^2, 10 -> 0.05 rad/s) changed; each also passed the old bound.
    # Before: proposed 52.97/19.94/16.3, backstepping 28.91/12.43/7.389, dob 29.18/8.154/4.827.
    ("jsbsim-b", "proposed"): {"iae": 36.76, "max_fluctuation": 14.17, "offset": 9.293},
    ("jsbsim-b", "backstepping"): {"iae": 30.04, "max_fluctuation": 13.49, "offset": 8.108},
    ("jsbsim-b", "dob"): {"iae": 29.22, "max_fluctuation": 10.69, "offset": 6.922},
}
MEASURED_FROM = ("lockstep full-stack flights of 2026-12-13 14:00 UTC "
                 "(tools.flight.fly.fly_scenario with the "
                 "FLIGHT overrides; hil_tests/README.md lists them)")


def bound(scenario: str, controller: str) -> dict[str, float]:
    m = MEASURED[(scenario, controller)]
    return {k: MARGIN * v + ABS_SLACK_M for k, v in m.items()}


def _fly_module():
    import tools.flight.fly as fly

    return fly


def _get(result, name, default=None):
    if isinstance(result, dict):
        return result.get(name, default)
    return getattr(result, name, default)


def fly(name: str, controller: str, run_dir: Path, extra: dict | None = None):
    """Fly scenario `name` (shortened) through `tools.flight.fly.fly_scenario` in lockstep."""
    from firmware_py.scenario import load_scenario

    fly_mod = _fly_module()
    overrides = dict(FLIGHT[name])
    overrides["controller.kind"] = controller
    overrides.update(extra or {})
    sc = load_scenario(name, overrides)
    # By name plus overrides (fly_scenario checks them like a file), the way `formation fly` does.
    result = fly_mod.fly_scenario(name, controller, run_dir, lockstep=True, progress=False,
                                  overrides=overrides)
    assert _get(result, "ok", True), f"{name}/{controller}: {_get(result, 'reason')}"
    return sc, result


def _params(names, default_ci: tuple[str, str]):
    out = []
    for s in names:
        for c in CONTROLLERS:
            marks = [] if (s, c) == default_ci else [pytest.mark.slow]
            out.append(pytest.param(s, c, marks=marks, id=f"{s}-{c}"))
    return out


@pytest.mark.timeout(600)
@pytest.mark.parametrize("scenario,controller",
                         _params(FLIGHT, default_ci=("paper-b", "proposed")))
def test_flight_through_the_full_stack_stays_within_bounds(scenario, controller, run_dir):
    sc, res = fly(scenario, controller, run_dir)
    assert not _get(res, "diverged", False), (
        f"{scenario}/{controller} diverged at {_get(res, 'diverged_at_s')} s "
        f"({_get(res, 'first_nonfinite')})")
    metrics = _get(res, "metrics")
    assert metrics and len(metrics) == sc.n_vehicles, metrics
    w = worst(metrics)
    assert all(math.isfinite(v) for v in w.values()), w
    print(f"\nMEASURED {scenario} {controller}: " + ", ".join(f"{k}={v:.4g}" for k, v in w.items()))
    b = bound(scenario, controller)
    for k, v in w.items():
        assert v <= b[k], f"{scenario}/{controller}: worst {k} {v:.4g} > bound {b[k]:.4g}"
    # The run folder holds what `formation fly` promises.
    assert list(Path(run_dir).rglob("*.tlog")), "no .tlog in the run folder"
    assert list(Path(run_dir).rglob("metrics.json")), "no metrics.json in the run folder"


# Agreement of the full stack with the in-process loop. The two fly the same law on the same
# model; the in-process reference rounds to float32 what crosses MAVLink as float32 (own state,
# neighbour rows, commands: `run_closed_loop(..., wire_float32=True)`), so the comparison is like
# for like: the proposed law amplifies that rounding (µ saturates on ~97 % of ticks and a 1e-12 m
# change of one initial position moves UAV 1's along-track max fluctuation from 1.18 to 0.59 m;
# docs/reproduction.md, "Sensitivity to float32 rounding"). What is left is how the run's error is
# rebuilt from the float64 ground truth and the logged θ_i. Measured (paper-b/proposed, 3 s,
# 2026-12-13 15:00 UTC): θ_i bit-identical on every tick, metrics within 3e-5 m (all-float64
# reference: x and z within 0.003, along-track y max fluctuation off by up to 0.74 m). Bounds: 2 %
# relative plus AGREE_ABS_M (metres) or AGREE_ABS_M × duration (IAE, m·s).
AGREE_REL = 0.02
AGREE_ABS_M = 0.25


@pytest.mark.timeout(600)
@pytest.mark.parametrize("scenario,controller", [
    pytest.param("paper-b", "proposed", id="paper-b-proposed"),
    pytest.param("paper-a", "backstepping", marks=pytest.mark.slow, id="paper-a-backstepping"),
    pytest.param("paper-a", "dob", marks=pytest.mark.slow, id="paper-a-dob"),
])
def test_kinematic_flight_agrees_with_the_in_process_closed_loop(scenario, controller, run_dir):
    from tools.flight.closed_loop import run_closed_loop

    sc, res = fly(scenario, controller, run_dir)
    ref = run_closed_loop(sc, controller, wire_float32=True)
    got, want = _get(res, "metrics"), ref.metrics
    for uav in want:
        for ax in "xyz":
            for k in ("iae", "max_fluctuation", "offset"):
                a = got[str(uav)][ax][k]
                b = want[uav][ax][k]
                slack = AGREE_ABS_M * (sc.scenario.duration_s if k == "iae" else 1.0)
                assert abs(a - b) <= AGREE_REL * abs(b) + slack, (
                    f"UAV {uav} {ax} {k}: full stack {a:.5g}, in-process {b:.5g}")


# ------------------------------------------------------------------------------------------
# Scenario A: reconfiguration and switching topology, on a compressed timeline
# ------------------------------------------------------------------------------------------
# Switches at 1.0 s (to chain), 1.5 s (back to star: inside the 1 s dwell, must be refused) and
# 2.5 s (to complete); offsets change from the loose to the tight V at 1.0 s over the scenario's
# own 3 s ramp (a shorter ramp asks for more lateral speed than a 30 m/s aircraft has: 20 m in 1 s
# peaks at 37.5 m/s).
RECONF = {
    "scenario.duration_s": 5.5, "scenario.transient_s": 1.0,
    "graph.dwell_s": 1.0, "graph.switch_t_s": [1.0, 1.5, 2.5], "graph.switch_to": [1, 0, 2],
    "formation.change_t_s": [1.0], "formation.change_ramp_s": 3.0,
}
T_BEFORE_S = (0.5, 1.0)  # on the loose V
T_AFTER_S = 4.5  # the ramp ends at 4.0 s
# Bound on max |e_i| after the ramp. MEASURED: see MEASURED_FROM; bound = MARGIN × measured.
REFORM_MAX_E_M = MARGIN * 40.2  # measured: 34.8, 36.3, 40.2 m (UAV 1, 2, 3)


@pytest.mark.timeout(600)
def test_scenario_a_reconfigures_and_switches_no_faster_than_its_dwell(procs, tmp_path):
    from firmware_py.core.offsets import FormationOffsets
    from firmware_py.scenario import load_scenario

    sc = load_scenario("paper-a", RECONF)
    flight = ManualFlight(procs, tmp_path / "flight", sc).start()
    try:
        rc = flight.wait_sim(300)
        assert rc == 0, flight.describe()
        nbr = flight.nbr()
    finally:
        flight.stop_firmwares()
        flight.close()
    tick = sc.scenario.tick_us
    dwell_us = int(sc.graph.dwell_s * 1e6)
    for s in flight.sysids:
        t, topo = nbr.t_us[s], nbr.topology[s]
        assert len(t) > 0.9 * sc.n_ticks, f"UAV {s}: only {len(t)} of {sc.n_ticks} ticks seen"
        changes = np.flatnonzero(np.diff(topo)) + 1
        seq = [int(topo[0])] + [int(topo[k]) for k in changes]
        at_us = [int(t[k]) for k in changes]
        # initial star, chain at 1.0 s, the 1.5 s switch refused, complete at 2.5 s
        assert seq == [0, 1, 2], f"UAV {s}: topology sequence {seq} at {at_us} µs"
        assert abs(at_us[0] - 1_000_000) <= tick and abs(at_us[1] - 2_500_000) <= tick, at_us
        assert all(b - a >= dwell_us for a, b in zip(at_us, at_us[1:])), at_us
    # All vehicles agree on the topology at every tick they all reported.
    common = set(nbr.t_us[flight.sysids[0]].tolist())
    for s in flight.sysids[1:]:
        common &= set(nbr.t_us[s].tolist())
    for tt in sorted(common)[::50]:
        vals = {int(nbr.topology[s][np.searchsorted(nbr.t_us[s], tt)]) for s in flight.sysids}
        assert len(vals) == 1, f"vehicles disagree on the topology at {tt} µs: {vals}"

    # Offsets, from the simulator's ground truth: the relative positions p_i − p_1 sit on the
    # loose V before change_t_s and on the tight V once the ramp is over (20 m apart in x and y,
    # far more than REFORM_TOL_M), and each firmware's own error e_i (against the offsets it
    # currently commands) is small again after the ramp: the formation re-formed.
    off = FormationOffsets(sc.formation, sc.n_vehicles)
    dp, v, a = np.zeros(3), np.zeros(3), np.zeros(3)
    loose = np.asarray(sc.formation.offsets_m)
    tight = np.asarray(sc.formation.change_offsets_m[0])
    for i in range(sc.n_vehicles):
        off.eval_into(T_BEFORE_S[1], i, dp, v, a)
        assert np.allclose(dp, loose[i]), "before the change the offsets are the initial ones"
        off.eval_into(T_AFTER_S, i, dp, v, a)
        assert np.allclose(dp, tight[i]), "after change_t_s + ramp the offsets are the new ones"
    truth = flight.truth()
    t_s = truth["time_usec"] * 1e-6
    pos = truth["state"][:, :, 0:3]
    before = (t_s >= T_BEFORE_S[0]) & (t_s <= T_BEFORE_S[1])
    after = t_s >= T_AFTER_S
    assert before.any() and after.any(), "the truth file does not cover the flight"
    for i in range(1, sc.n_vehicles):
        rel = pos[:, i] - pos[:, 0]
        want_loose, want_tight = loose[i] - loose[0], tight[i] - tight[0]
        d_before = (np.linalg.norm(rel[before] - want_loose, axis=1).mean(),
                    np.linalg.norm(rel[before] - want_tight, axis=1).mean())
        d_after = (np.linalg.norm(rel[after] - want_loose, axis=1).mean(),
                   np.linalg.norm(rel[after] - want_tight, axis=1).mean())
        print(f"\nvehicle index {i}: mean distance of p_i - p_1 to the (loose, tight) V: "
              f"before {d_before[0]:.3g}, {d_before[1]:.3g} m; after {d_after[0]:.3g}, "
              f"{d_after[1]:.3g} m")
        assert d_before[0] < d_before[1], f"vehicle {i}: not on the loose V before the change"
        assert d_after[1] < d_after[0], f"vehicle {i}: not on the tight V after the change"
    # Re-formed: each firmware's own error against the offsets it now commands is back within
    # the bound (measured, see REFORM_MAX_E_M).
    for s in flight.sysids:
        settled = nbr.t_us[s] >= int(T_AFTER_S * 1e6)
        worst_e = float(np.abs(nbr.e_m[s][settled]).max())
        print(f"UAV {s}: max |e| after the ramp {worst_e:.3g} m")
        assert worst_e < REFORM_MAX_E_M, f"UAV {s}: not re-formed: max |e| {worst_e:.3g} m"


# ------------------------------------------------------------------------------------------
# Determinism
# ------------------------------------------------------------------------------------------
# The flight's own messages; HEARTBEAT, SYS_STATUS, STATUSTEXT and other GCS messages are paced
# by the firmware's wall clock for the ground station and are not part of the lockstep exchange.
FLIGHT_MESSAGES = ("HIL_STATE_QUATERNION", "LOCAL_POSITION_NED_COV", "HIL_ACTUATOR_CONTROLS",
                   "SERVO_OUTPUT_RAW", "DEBUG_FLOAT_ARRAY")


def _payloads(run_dir: Path) -> dict[tuple, list[bytes]]:
    """Per tlog and per sender stream (system, component, message id), the payloads in order.

    Streams, not the interleaving: messages of different senders reach a link in an order the
    operating system picks (two firmwares' neighbour states of one tick race each other), and
    lockstep promises only that all of tick k arrive before the state of tick k + 1. Only ticks
    before the last state of the flight count: the last tick's exchange races the simulator's
    exit, and after it a firmware ticks on its own clock (timer ticks carry the last state's
    time_usec, so `< last` leaves them out)."""
    out = {}
    for p in sorted(Path(run_dir).rglob("*.tlog")):
        msgs = [m for _, m in read_tlog_messages(p)
                if m.get_type() in FLIGHT_MESSAGES and not (
                    # FORM telemetry is rate-limited on the wall clock, like HEARTBEAT
                    m.get_type() == "DEBUG_FLOAT_ARRAY" and m.name.rstrip("\x00") == "FORM")]
        last = max((int(m.time_usec) for m in msgs if m.get_type() == "HIL_STATE_QUATERNION"),
                   default=None)
        assert last is not None, f"{p.name}: no simulator state in the log"
        for m in msgs:
            if int(m.time_usec) >= (last if m.get_type() != "SERVO_OUTPUT_RAW"
                                    else last & 0xFFFFFFFF):
                continue
            key = (p.name, m.get_srcSystem(), m.get_srcComponent(), m.get_type())
            payload = bytes(m.get_payload())
            stream = out.setdefault(key, [])
            # A lockstep retransmission (the simulator re-sends a tick's state after 15 ms without
            # an answer; the firmware re-sends its cached answer) repeats the previous payload
            # byte for byte; how many there are depends on scheduling, not on the flight.
            if stream and stream[-1] == payload:
                continue
            stream.append(payload)
    return out


def _assert_same_streams(pa: dict, pb: dict, differ: str) -> None:
    """The two flights' `_payloads`: the same streams, each > 500 messages and equal."""
    assert pa and sorted(pa) == sorted(pb), (sorted(pa), sorted(pb))
    for key in pa:
        assert len(pa[key]) > 500, f"{key}: only {len(pa[key])} messages"
        assert pa[key] == pb[key], f"{key}: {differ}"


@pytest.mark.timeout(600)
@pytest.mark.parametrize("scenario", ["paper-a", pytest.param("jsbsim-b", marks=pytest.mark.slow)])
def test_lockstep_flight_is_bit_identical_twice(scenario, tmp_path):
    a, b = tmp_path / "a", tmp_path / "b"
    a.mkdir()
    b.mkdir()
    fly(scenario, "proposed", a, {"scenario.duration_s": 2.0})
    fly(scenario, "proposed", b, {"scenario.duration_s": 2.0})
    pa, pb = _payloads(a), _payloads(b)
    assert pa and sorted(pa) == sorted(pb), (sorted(pa), sorted(pb))
    types = {k[3] for k in pa}
    assert {"HIL_STATE_QUATERNION", "HIL_ACTUATOR_CONTROLS", "DEBUG_FLOAT_ARRAY"} <= types, types
    for key in pa:
        assert len(pa[key]) > 500, f"{key}: only {len(pa[key])} messages"
        assert len(pa[key]) == len(pb[key]), f"{key}: {len(pa[key])} vs {len(pb[key])} messages"
        for k, (x, y) in enumerate(zip(pa[key], pb[key])):
            assert x == y, f"{key}: message {k} differs"
    print(f"\nDETERMINISM: {len(pa)} streams, {sum(map(len, pa.values()))} payloads identical")


@pytest.mark.timeout(600)
def test_stepping_each_vehicle_on_its_answer_flies_the_same_flight(tmp_path):
    """The lockstep simulator steps a JSBSim vehicle as soon as its answer is in
    (`sitl.early_step`, default); the flight is the one stepping every vehicle when the tick is
    complete, message for message and bit for bit in the ground truth."""
    a, b = tmp_path / "on-answer", tmp_path / "when-complete"
    a.mkdir()
    b.mkdir()
    fly("jsbsim-b", "proposed", a, {"scenario.duration_s": 2.0})
    fly("jsbsim-b", "proposed", b, {"scenario.duration_s": 2.0, "sitl.early_step": False})
    assert "early_step = false" in next(b.rglob("scenario.toml")).read_text()
    _assert_same_streams(_payloads(a), _payloads(b), "the messages differ")
    ta, tb = np.load(next(a.rglob("truth.npz"))), np.load(next(b.rglob("truth.npz")))
    assert sorted(ta.files) == sorted(tb.files)
    arrays = [f for f in ta.files if f != "meta"]  # meta: the run's paths and wall-clock counters
    assert "state" in arrays and len(ta["time_usec"]) >= 1000, ta.files
    for f in arrays:
        assert np.array_equal(ta[f], tb[f]), f


@pytest.mark.timeout(600)
def test_firmware_processes_hosting_several_vehicles_fly_the_same_flight(tmp_path):
    """`formation fly --firmware-processes 2`: vehicles 1 and 2 in one firmware process (`--sysid
    1,2 --sim-ports-file`), vehicle 3 in another; the same lockstep flight as one process per
    vehicle, message for message; only the layout of the processes differs."""
    a, c = tmp_path / "per-vehicle", tmp_path / "hosted"
    a.mkdir()
    c.mkdir()
    fly("paper-a", "proposed", a, {"scenario.duration_s": 2.0})
    fly_mod = _fly_module()
    overrides = {**FLIGHT["paper-a"], "controller.kind": "proposed", "scenario.duration_s": 2.0}
    res = fly_mod.fly_scenario("paper-a", "proposed", c, lockstep=True, progress=False,
                               overrides=overrides, firmware_processes=2)
    assert _get(res, "ok", True), _get(res, "reason")
    assert sorted(p.name for p in c.glob("firmware-*.json")) == ["firmware-1+2.json",
                                                                 "firmware-3.json"]
    status = json.loads((c / "status.json").read_text())
    assert status["firmware_processes"] == 2
    _assert_same_streams(_payloads(a), _payloads(c), "the hosted flight's messages differ")
    ma, mc = (json.loads((d / "metrics.json").read_text()) for d in (a, c))
    assert mc["proposed"] == ma["proposed"]  # Table III
    for sysid in ("1", "2", "3"):  # each vehicle's report found in its process's file
        fw = mc["_fly"]["vehicles"][sysid]["firmware"]
        assert fw is not None and fw["ticks"] > 500, (sysid, fw)
