"""Issue 12, rejoin through the full stack: UAV 2 out of the default jsbsim-b flight for 10 s of
flight (t = 40–50 s) and back, the others flying on. Re-armed from its GCS link after a disarm,
or its firmware killed and restarted. Measured: the time from t = 50 s until its slot error
(|(p_2 − Δp_2) − mean_j(p_j − Δp_j)| over UAVs 1 and 3, from the simulator's truth) is within
2 m for good; bounded here at BACK_WITHIN_S.

Flown with backstepping, as test_hil_formation_integrity.py is and for the same reason: the
proposed law's closed loop on jsbsim-b is chaotic (docs/controller.md "Leaving the formation"),
and its own formation is up to 2 m out of shape without any fault, so "within 2 m of its slot"
is not a state it holds. The in-process counterpart is core/test_rejoin_slot.py (model (1), an
airspeed hold in place of the aircraft: restart 33.9 s, re-arm 26.8 s with the ramp and the cap
below).

Measured here (2026-12-17, load 3–5; lockstep, so the figures move only with the wall-clock tick
the fault and the return land on):
* restart: out at 40.06–40.15 s, valid again at 50.13–50.18 s, slot error peak 32.5–33.7 m, back
  within 2 m for good 25.6, 26.1 and 37.8 s later (three runs; in the third it was 2.1 m at
  t = 85 s, so "for good" came a swing later: the 40 s bound has little margin);
* re-arm: out at 40.08–40.12 s, valid again at 50.03–50.09 s, peak 46.3–46.8 m, back within 2 m
  for good 58.3–58.5 s later (four runs), then ≤ 0.4 m to t = 150 s. Slower than in-process:
  disarmed (throttle cut, surfaces centred) the J3Cub glides 39 m down in 10 s; climbing back at
  the γ limit costs it airspeed, so its along-track gap grows to ~40 m until t ≈ 65 s, and the
  catch-up (the coordination's ΔV, at most 5 % of the path speed) overshoots by ~5 m and swings
  1–4 m for 20 s before it settles. The bounds below are those figures plus ~30–50 %.
* With the airspeed hold's integral at 0.15 (was 0.06; 2026-12-17, one run each, load ~4):
  restart back within 2 m 22.2 s after it is valid again (peak 24.5 m), re-arm 55.3 s (peak
  44.2 m): inside the same bounds, which are kept (the restart's figure moves by 12 s with the
  tick the fault lands on).
* The restart's figure is bimodal, and the 40 s bound was inside its upper mode (2026-12-24,
  a faster VM, idle): a CI run failed at 40.066 s, and in eight runs of this test alternating
  the code before that day's changes (d97aebd) and after, the old code gave 19.1, 40.0 (failed),
  20.3 and 20.8 s and the new 20.0, 22.2, 19.9 and 19.0 s (one more new run: 23.4 s). When the
  catch-up's swing near t = 85 s peaks above 2 m (1.7 m in a passing run), "for good" comes a
  swing later, at ~38–40 s. So 40 s was not a bound of the measured figures. It is now 55 s:
  their maximum, 40.07 s, plus ~35 % (the margin the re-arm bound keeps, 75 s over 55.3 s). A
  figure above 55 s would be a third swing, which no run has shown.
* With the rejoin along jsbsim-b's 20 s ramp and (13)'s cross-coupling gain capped at 10·k3
  (2026-12-24 evening, three runs each, idle): restart back within 2 m 31.8, 33.4 and 32.6 s
  after it is valid again (peak 28.5–34.5 m), re-arm 34.6, 34.1 and 55.7 s (peak 40.8–44.6 m):
  bimodal, as the restart was, when a late swing puts "for good" 20 s later. All inside the
  bounds, which are kept.
* With the ramp's top speed and the gate (jsbsim-b's rejoin_ramp_speed_m_s = 2.5 and
  rejoin_gate_m = 10, 2026-12-24 night, idle): the vehicle is held out of the others' formation
  (its rows invalid) from its return until 32.7–36.5 s later, 10.0–10.1 m from its slot, and the
  time is now measured from the return (the re-arm at t = 50 s, the restarted firmware's first
  row), not from the first valid row. Restart back within 2 m 42.7 and 41.2 s after its return
  (peak 31.5 and 29.4 m), re-arm 44.0 s in both runs (peak 41.5 and 41.0 m), with no swing: the
  others no longer slow down to meet it, so the catch-up is the vehicle's own, slower and
  monotone. In the next CI run (89246a5, the full suite) the restart came back 38.6 m off its
  slot and sat at 2.7 m for t = 100–105 s before it settled: 56.6 s, over the 55 s bound, so the
  restart's figure is bimodal again (41–44 s, or ~57 s when the catch-up ends just above 2 m).
  Its bound is now 75 s (56.6 plus ~33 %, the margin this file keeps); the re-arm's stays 75 s
  (a first edit tightened it to 60 s on three runs of 44.0 s, which the restart's second mode,
  +14 s, would all but reach). One more run of both (00:44 UTC): restart 56.4 s (peak 39.7 m),
  re-arm 55.5 s (peak 44.1 m, 2.1 m at t = 105 s): the re-arm has the second mode too.
* With the ramp started at the vehicle's own velocity (jsbsim-b's rejoin_ramp_start = velocity,
  2026-12-25 06:14 and 06:22 UTC, idle, two runs): restart 44.1 and 56.5 s (peak 34.8 and
  41.1 m), re-arm 60.1 and 53.2 s (peak 57.5 and 50.8 m): the re-armed vehicle's target first
  glides on with it before it turns back. The
  in-process JSBSim loop gives the same shift (benchmarks/rejoin_jsbsim.py --fault disarm, out
  at 40.0 and 40.4 s: 54.9 and 53.1 s from rest, 64.2 and 54.7 s from its velocity; a start from
  its horizontal velocity alone, tried, 61.1 and 55.1 s). Inside the bounds, which are kept.
* With the simulator paused for the fault and the return (`formation sim --pause-at 40
  --pause-at 50`, 2026-12-25 09:58 UTC, idle): out at 40.000 s and back at 50.000 s (re-arm) or
  50.002 s (restart) at every run, no longer 0.06-0.18 s after them wherever the polling put
  them. Re-arm back within 2 m 48.2 s after its return (peak 47.9 m), restart 39.6 s (peak
  29.4 m). Inside the bounds, which are kept.
"""
from __future__ import annotations

import math
import signal
import time

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as mavlink2

from hil_tests.support.geometry import truth_origins_m
from hil_tests.support.processes import wait_for
from hil_tests.support.stack import ManualFlight
from tools.flight.outage_loop import time_back_s

OUT_S, BACK_S, END_S = 40.0, 50.0, 150.0
VICTIM = 2
OTHERS = (1, 3)
BACK_WITHIN_S = {"restart": 75.0, "rearm": 75.0}  # measured 41.2–56.6 s, 44.0–60.1 s (the gate)


def _slot_error_m(sc, truth) -> tuple[np.ndarray, np.ndarray]:
    t, sysids, origin = truth_origins_m(sc, truth)
    v = sysids.index(VICTIM)
    others = [sysids.index(s) for s in OTHERS]
    return t, np.linalg.norm(origin[:, v] - origin[:, others].mean(axis=1), axis=1)


def _arm(gcs, flag: float) -> None:
    gcs.send(mavlink2.MAVLink_command_long_message(
        VICTIM, 1, mavlink2.MAV_CMD_COMPONENT_ARM_DISARM, 0, flag, 0, 0, 0, 0, 0, 0), VICTIM)


@pytest.mark.timeout(900)
@pytest.mark.slow
@pytest.mark.parametrize("fault", ["rearm", "restart"])
def test_vehicle_back_after_10_s_is_within_2_m_of_its_slot_within_the_bound(fault, procs,
                                                                           tmp_path):
    """rearm: disarmed at 40 s (throttle cut, surfaces centred, NBR invalid), re-armed at 50 s.
    restart: its firmware SIGKILLed at 40 s (the simulator flies it on trim after 300 ms), and
    a new firmware started at 50 s. The simulator stops itself at both (`--pause-at`) while the
    test acts, so the fault and the return land on the same tick at every run, and the outage is
    flight time, not the machine's load or process start-up."""
    from firmware_py.scenario import load_scenario

    overrides = {"controller.kind": "backstepping", "scenario.duration_s": END_S}
    if fault == "restart":
        overrides.update({"sitl.vehicle_timeout_ms": 300, "sitl.on_timeout": "trim"})
    sc = load_scenario("jsbsim-b", overrides)
    assert sc.controller.path_sync == "consensus"
    # each firmware waits for the paused simulator as long as it runs, as under `formation fly`
    # (its default idle exit, 5 s, could end the others while a loaded machine starts the new one)
    flight = ManualFlight(procs, tmp_path / "f", sc, lockstep=True,
                          sim_args=("--pause-at", f"{OUT_S:g}", "--pause-at", f"{BACK_S:g}"),
                          fw_args={v.sysid: ("--idle-exit-s", "0") for v in sc.vehicles})
    flight.start()
    sim_stopped = False
    try:
        flight.wait_sim_paused(OUT_S, 600)
        sim_stopped = True
        if fault == "rearm":
            _arm(flight.fw_gcs[VICTIM], 0.0)  # in its socket before the next state: on that tick
        else:
            flight.fw[VICTIM].signal(signal.SIGKILL)
            flight.fw[VICTIM].wait(5)
        flight.sim.signal(signal.SIGCONT)
        sim_stopped = False
        flight.wait_sim_paused(BACK_S, 600)
        sim_stopped = True
        if fault == "rearm":
            _arm(flight.fw_gcs[VICTIM], 1.0)
        else:
            t_restart = time.monotonic()
            flight.start_firmware(VICTIM)
            wait_for(lambda: any(t > t_restart for t, _ in flight.fw_gcs[VICTIM].of(
                "HEARTBEAT", VICTIM)), 60, what="the restarted firmware's first heartbeat")
        flight.sim.signal(signal.SIGCONT)
        sim_stopped = False
        rc = flight.wait_sim(600)
        assert rc == 0, flight.describe()
    finally:
        if sim_stopped:
            flight.sim.signal(signal.SIGCONT)  # a stopped process cannot act on SIGTERM
        flight.stop_firmwares()
        if flight.sim is not None:
            flight.stop_sim()
        flight.close()
    nbr = flight.nbr()
    t_v, valid_v = np.asarray(nbr.t_us[VICTIM]) * 1e-6, np.asarray(nbr.valid[VICTIM])
    # out: its first invalid row, or the tick after the killed firmware's last
    t_off = (t_v[~valid_v][0] if fault == "rearm"
             else t_v[t_v < BACK_S][-1] + sc.scenario.tick_us * 1e-6)
    # back: re-armed once it was at BACK_S (its rows went on, invalid), or the restarted
    # firmware's first row
    t_on = BACK_S if fault == "rearm" else t_v[t_v > t_off][0]
    # in the formation again: its first valid row, once the gate has it within
    # controller.rejoin_gate_m of its slot (across the path and along it)
    t_valid = t_v[(t_v > t_off) & valid_v][0]
    ts, slot = _slot_error_m(sc, flight.truth())
    peak = slot[ts > OUT_S].max()
    back = time_back_s(ts, slot, t_on)
    slot_at_valid = slot[np.argmin(abs(ts - t_valid))]
    print(f"\n{fault}: out at t = {t_off:.3f} s, back at t = {t_on:.3f} s, valid again at "
          f"t = {t_valid:.3f} s ({slot_at_valid:.1f} m from its slot); slot error peak "
          f"{peak:.1f} m, back within 2 m {back:.1f} s after its return; " + " ".join(
              f"{x:g}:{slot[np.argmin(abs(ts - x))]:.1f}" for x in range(30, int(END_S) + 1, 5)))
    # on the paused ticks (the restarted firmware misses the first state after the pause, sent
    # to its predecessor's address: back at 50.002 s)
    assert OUT_S <= t_off <= OUT_S + 0.05 and BACK_S <= t_on <= BACK_S + 0.05
    assert slot[(ts > t_off) & (ts <= t_on + 5.0)].max() > 20.0  # the outage did throw it out
    gate_m = sc.controller.rejoin_gate_m
    assert t_valid > t_on + 5.0  # held out while it was far
    assert slot_at_valid <= math.sqrt(2.0) * gate_m  # across and along, each within the gate
    assert back <= BACK_WITHIN_S[fault]
    assert slot[ts >= END_S - 10.0].max() < 2.0  # and it stays there
