"""Faults injected into a running flight of real processes, each with its stated expectation.

- Packet loss of 1, 5 and 20 % with 0–20 ms latency (lossy_proxy) on every firmware's simulator
  link, which also carries its neighbour traffic (the simulator's router forwards it), in
  lockstep with the simulator's retransmission and the firmware's idempotent re-answer: the
  flight completes, every process is alive to the end, no vehicle times out, every tick has
  every vehicle's θ, and each worst metric stays within LOSS_METRIC_LIMIT × the clean flight's;
  the growth is printed (and recorded in hil_tests/README.md).
- The simulator's state stops for 0.5 s (the simulator process is stopped with SIGSTOP and
  resumed with SIGCONT): every firmware enters its failsafe at its 200 ms timeout (not before,
  and within FAILSAFE_SLACK_MS after) and leaves it within EXIT_AFTER_STATE_MS of the first state.
- One firmware is stopped for 1 s (SIGSTOP), under the simulator's vehicle timeout: the fleet waits
  for it, and the simulator's keepalive keeps the other two out of their failsafe.
- One firmware is killed mid-flight (jsbsim-b, 10 s in; its command goes to trim while it is
  dead, for 1 s, 7 s (opt-in, also under backstepping) or 14 s of the others' flight): the
  simulator reports it (by system id) and flies on, the others drop it from the graph (counted)
  and keep formation; restarted, it answers again ("answers again"), reports its rejoin, places
  its virtual target at the nearest point of its path, is held out of the others' formation (its
  NBR invalid) for at least its ramp, and leaves the others at their error. After 1 s and 7 s it
  comes back to the others' error; after 14 s (80-159 m off) it need not.
- The simulator is killed: every firmware enters failsafe and exits cleanly when told to (SIGINT,
  within a deadline, status 130, no traceback); nothing hangs.
"""
from __future__ import annotations

import math
import signal
import time

import numpy as np
import pytest

from hil_tests.support.geometry import nearest_on_path
from hil_tests.support.lossy_proxy import LossyProxy
from hil_tests.support.processes import wait_for, wall_minus_monotonic_s
from hil_tests.support.stack import ManualFlight, read_tlog_messages, worst

SCENARIO = "paper-b"
BASE = {"scenario.duration_s": 3.0, "scenario.transient_s": 1.5}

# Failsafe timing: the firmware's timeout is firmware.failsafe_timeout_ms (200 ms). Detection is on
# its own tick, and the STATUSTEXT crosses one UDP hop into this process; SLACK_MS covers that and
# the scheduling of 5 busy processes on 2 cores. Entry must not come before the timeout either.
FAILSAFE_SLACK_MS = 60.0
EXIT_AFTER_STATE_MS = 100.0  # failsafe must clear within this of the state coming back


def _scenario(extra: dict | None = None):
    from firmware_py.scenario import load_scenario

    ov = dict(BASE)
    ov.update(extra or {})
    return load_scenario(SCENARIO, ov)


def _statustexts(listener):
    out = []
    for t, m in listener.of("STATUSTEXT"):
        text = m.text if isinstance(m.text, str) else m.text.decode(errors="replace")
        out.append((t, text.rstrip("\x00")))
    return out


def _first_text(listener, prefix: str, after: float = 0.0):
    for t, text in _statustexts(listener):
        if t >= after and text.lower().startswith(prefix):
            return t
    return None


def _wait_flying(flight, timeout_s=60.0, min_ticks=50):
    """Until every vehicle's neighbour states reach the simulator's GCS output."""
    def flying():
        nbr = flight.nbr()
        return all(len(nbr.t_us[s]) >= min_ticks for s in flight.sysids)

    wait_for(flying, timeout_s, what="every vehicle flying")


# ------------------------------------------------------------------------------------------
# Packet loss and latency
# ------------------------------------------------------------------------------------------

# Lockstep through the proxy. The loss and delay start once every vehicle flies. A lost state or
# answer is repaired by the simulator's retransmission (sitl.retransmit_ms, 15 ms of wall
# time without an answer: it re-sends the tick's state to the vehicles that have not answered)
# and the firmware's idempotent re-answer (a state it has already answered gets its cached
# NeighbourState and ActuatorCommand again, the law is not stepped twice), so nothing waits for
# the vehicle timeout (the scenario's 2000 ms: a timeout here is a failure) and no firmware
# waits 200 ms for a state. What loss still changes: a lost simulator → firmware datagram also
# carried the neighbours' forwarded states of the previous tick, which are not re-sent, so that
# firmware's law uses those neighbours' samples one tick older (still within the 100 ms
# neighbour timeout); the metrics therefore differ slightly from the clean flight's.
LOSS_FLIGHT = {"scenario.duration_s": 1.0, "scenario.transient_s": 0.5}
DELAY_MS = (0.0, 20.0)


def _fly_through_proxy(procs, folder, loss, seed=5, delay_ms=DELAY_MS):
    from tools.flight.fly import analyse_run

    sc = _scenario(LOSS_FLIGHT)
    with LossyProxy(loss=0.0, seed=seed) as proxy:
        flight = ManualFlight(procs, folder, sc, lockstep=True, proxy=proxy)
        try:
            flight.start()
            _wait_flying(flight, min_ticks=25)
            proxy.loss = loss
            proxy.delay_min_s, proxy.delay_max_s = delay_ms[0] / 1e3, delay_ms[1] / 1e3
            rc = flight.wait_sim(300)
            alive = {s: p.alive() for s, p in flight.fw.items()}
            counters = proxy.counters()["total"]
        finally:
            stopped = flight.stop_firmwares()
            flight.close()
        doc = analyse_run(flight.folder, plots=False)
        metrics = doc[sc.controller.kind]
        ticks_used = doc["_runs"][sc.controller.kind]["ticks_used"]
        per = {}
        for s, v in flight.summary()["counters"]["vehicles"].items():
            r = flight.report(int(s))
            per[s] = {"timeouts": v["timeouts"], "retransmits": v.get("retransmits", 0),
                      "stale_answers": v["stale_answers"], "reanswers": r.get("reanswers", 0),
                      "duplicate_states": r.get("duplicate_states", 0),
                      "failsafe_entries": r["failsafe_entries"],
                      "neighbour_dropouts": r["neighbour_dropouts"]}
    return sc, flight, rc, alive, metrics, counters, stopped, per, ticks_used


_LOSS_CLEAN: dict = {}


def _clean_flight(procs, tmp_path):
    """The same flight through the proxy with no loss and no delay (flown once per session)."""
    if "m" not in _LOSS_CLEAN:
        sc, flight, rc, alive, metrics, _, _, per, used = _fly_through_proxy(
            procs, tmp_path / "clean", 0.0, delay_ms=(0.0, 0.0))
        assert rc == 0, flight.describe()
        _LOSS_CLEAN["m"] = worst(metrics)
        _LOSS_CLEAN["ticks_used"] = used
    return _LOSS_CLEAN["m"], _LOSS_CLEAN["ticks_used"]


# How much loss may change the flight: each worst figure (IAE, max fluctuation, offset) stays
# within LOSS_METRIC_LIMIT × the clean flight's. Measured (hil_tests/README.md, "Last measured
# figures", 6 lossy flights: 1/5/20 % in two sessions at load 4 and 11): ×1.000 for every figure
# (retransmission makes the lossy flight the clean one, except for neighbour samples one tick
# older after a lost simulator → firmware datagram). The limit is that plus a 5 % margin.
LOSS_METRIC_LIMIT = 1.05
# A killed firmware: the others' error without it stays within this many times their error
# before the kill (plus a metre).
LOSS_GROWTH_LIMIT = 3.0


@pytest.mark.timeout(600)
@pytest.mark.parametrize("loss", [
    pytest.param(0.01, marks=pytest.mark.slow, id="loss1pc"),
    pytest.param(0.05, id="loss5pc"),  # CI: with retransmission it no longer depends on load
    pytest.param(0.20, marks=pytest.mark.slow, id="loss20pc"),
])
def test_flight_completes_under_packet_loss_and_latency(loss, procs, tmp_path):
    clean, clean_used = _clean_flight(procs, tmp_path)
    sc, flight, rc, alive, metrics, counters, stopped, per, used = _fly_through_proxy(
        procs, tmp_path / "lossy", loss)
    assert rc == 0, f"the flight did not complete under {loss:.0%} loss:\n{flight.describe()}"
    assert all(alive.values()), f"a firmware died under loss: {alive}\n{flight.describe()}"
    assert counters["up"]["dropped"] > 0 and counters["down"]["dropped"] > 0
    share = (counters["up"]["dropped"] + counters["down"]["dropped"]) / max(
        1, counters["up"]["received"] + counters["down"]["received"])
    m = worst(metrics)
    growth = {k: m[k] / clean[k] if clean[k] else math.inf for k in m}
    print(f"\nLOSS {loss:.0%} (measured {share:.1%}, delay 0-20 ms; ticks with every θ known "
          f"{used} (clean {clean_used}); per vehicle {per}): worst "
          + ", ".join(f"{k}={m[k]:.4g} (clean {clean[k]:.4g}, x{growth[k]:.5f})" for k in m))
    # Every loss was repaired by retransmission, none waited for the vehicle timeout.
    assert all(v["timeouts"] == 0 for v in per.values()), per
    assert sum(v["retransmits"] for v in per.values()) > 0, per
    assert sum(v["reanswers"] for v in per.values()) > 0, per  # lost answers were re-sent
    # The metrics are defined over the whole flight: every tick has every vehicle's θ.
    assert used == clean_used, (used, clean_used)
    assert all(math.isfinite(v) for v in m.values()), m
    for k in ("iae", "max_fluctuation", "offset"):
        assert m[k] <= LOSS_METRIC_LIMIT * clean[k], (
            f"{loss:.0%} loss: worst {k} {m[k]:.4g} vs clean {clean[k]:.4g} "
            f"(limit x{LOSS_METRIC_LIMIT:g})")
    for s, (_rc_fw, how) in stopped.items():
        assert how in ("exited", "sigint"), f"firmware {s} needed {how} to stop"


# ------------------------------------------------------------------------------------------
# Simulator state stops for 0.5 s
# ------------------------------------------------------------------------------------------

@pytest.mark.timeout(300)
def test_state_stop_puts_every_firmware_in_failsafe_and_back(procs, tmp_path):
    sc = _scenario({"scenario.duration_s": 30.0})  # long enough; the test stops it
    timeout_ms = sc.firmware.failsafe_timeout_ms
    flight = ManualFlight(procs, tmp_path / "f", sc, lockstep=True).start()
    try:
        _wait_flying(flight)
        flight.sim.signal(signal.SIGSTOP)
        t_stop = time.monotonic()
        time.sleep(0.5)
        flight.sim.signal(signal.SIGCONT)
        t_cont = time.monotonic()
        # Wait until every firmware has entered failsafe and left it again. The simulator is
        # stopped from before t_stop until after t_stop + 0.5 s (t_cont may be read much later if
        # this process is descheduled), so t_stop + 0.25 s is inside the stop whatever happens.
        t_mid = t_stop + 0.25
        for s in flight.sysids:
            wait_for(lambda s=s: _first_text(flight.fw_gcs[s], "failsafe cleared", t_mid), 10,
                     what=f"firmware {s} entering failsafe and leaving it")
        alive = {s: p.alive() for s, p in flight.fw.items()}
        wall_minus_mono = wall_minus_monotonic_s()
    finally:
        flight.sim.signal(signal.SIGCONT)
        flight.stop_sim()  # SIGINT: it writes its tlogs
        flight.stop_firmwares()
        flight.close()
    assert all(alive.values()), alive
    # The stop is the gap in the states the simulator sent each vehicle (its tlog stamps each
    # frame with the wall clock, µs, when it is queued): the last state before the gap and the
    # first after it. The test's own t_stop and t_cont do not bound it: they are read after the
    # kill() calls return, and on a loaded machine the simulator has resumed and sent a state
    # before this process reads t_cont (CI saw that: the state counted as "last" then came after
    # the entry). With retransmission the last state may be a re-sent copy, which is still the
    # last state the firmware got.
    t_last, t_back = {}, {}
    for s in flight.sysids:
        stamps = [ts * 1e-6 - wall_minus_mono
                  for ts, m in read_tlog_messages(flight.folder / f"sim-vehicle{s}.tlog")
                  if m.get_type() == "HIL_STATE_QUATERNION"]
        gaps = [(b - a, a, b) for a, b in zip(stamps, stamps[1:]) if a <= t_mid <= b]
        assert gaps, f"vehicle {s}: no gap in the simulator's states around the stop"
        _, t_last[s], t_back[s] = gaps[0]
    # The entry the stop caused is the first one after the vehicle's last state before the stop:
    # on a loaded machine an earlier stall may already have put a firmware in failsafe (and out
    # again) within the second before SIGSTOP, and that entry says nothing of this stop.
    entries, exits = {}, {}
    for s in flight.sysids:
        entries[s] = _first_text(flight.fw_gcs[s], "failsafe:", t_last[s])
        assert entries[s] is not None, f"firmware {s}: no failsafe entry after its last state"
        exits[s] = _first_text(flight.fw_gcs[s], "failsafe cleared", entries[s])
        assert exits[s] is not None, f"firmware {s}: no failsafe exit after its entry"
    lat = {s: (entries[s] - t_last[s]) * 1e3 for s in flight.sysids}
    back = {s: (exits[s] - t_back[s]) * 1e3 for s in flight.sysids}
    print("\nFAILSAFE entry after last state (ms): "
          + ", ".join(f"UAV{s} {v:.1f}" for s, v in lat.items())
          + "; exit after state returned (ms): "
          + ", ".join(f"UAV{s} {v:.1f}" for s, v in back.items())
          + "; the simulator's first state after SIGCONT came after (ms): "
          + ", ".join(f"UAV{s} {1e3 * (t_back[s] - t_cont):.1f}" for s in flight.sysids))
    for s in flight.sysids:
        assert lat[s] >= timeout_ms - 5, f"firmware {s} entered failsafe early: {lat[s]:.0f} ms"
        assert lat[s] <= timeout_ms + FAILSAFE_SLACK_MS, (
            f"firmware {s} entered failsafe {lat[s]:.0f} ms after the last state "
            f"(timeout {timeout_ms} ms + {FAILSAFE_SLACK_MS:g} ms slack)")
        assert -1.0 <= back[s] <= EXIT_AFTER_STATE_MS, (
            f"firmware {s} left failsafe after {back[s]:.0f} ms")


# ------------------------------------------------------------------------------------------
# One firmware stopped for 1 s: the simulator waits for it, the others wait with it
# ------------------------------------------------------------------------------------------

@pytest.mark.timeout(300)
def test_a_stopped_firmware_does_not_put_the_others_in_failsafe(procs, tmp_path):
    """Lockstep: firmware 3 is stopped (SIGSTOP) for 1 s, under the simulator's 2 s vehicle
    timeout, so the fleet waits for it. The simulator re-sends the waiting tick's state to the
    two that answered it at half their failsafe timeout (its keepalive): they re-answer and
    do not go to failsafe. Before 2026-12-17 each reported "failsafe: no state for 200 ms" (and
    HEARTBEAT CRITICAL) 200 ms into the wait, though nothing had failed."""
    sc = _scenario({"scenario.duration_s": 30.0})  # long enough; the test stops it
    folder = tmp_path / "f"
    keeper = 1  # a vehicle kept alive, whose firmware log is replayed
    flight = ManualFlight(procs, folder, sc, lockstep=True,
                          fw_args={keeper: ("--tlog-dir", str(folder))}).start()
    victim, others = flight.sysids[-1], flight.sysids[:-1]
    assert keeper in others
    try:
        _wait_flying(flight)
        flight.fw[victim].signal(signal.SIGSTOP)
        t_stop = time.monotonic()
        time.sleep(1.0)
        flight.fw[victim].signal(signal.SIGCONT)
        t_cont = time.monotonic()
        n_then = len(flight.nbr().t_us[victim])
        wait_for(lambda: len(flight.nbr().t_us[victim]) > n_then + 500, 60,
                 what="the fleet flying 1 s on after the stopped firmware resumed")
        alive = {s: p.alive() for s, p in flight.fw.items()}
    finally:
        flight.fw[victim].signal(signal.SIGCONT)
        t_sim_stop = time.monotonic()
        flight.stop_sim()
        flight.stop_firmwares()
        flight.close()
    assert all(alive.values()), alive
    v = flight.summary()["counters"]["vehicles"]
    print("\n" + ", ".join(f"UAV {s}: keepalives {v[str(s)]['keepalives']}, timeouts "
                           f"{v[str(s)]['timeouts']}" for s in flight.sysids))
    assert all(v[str(s)]["timeouts"] == 0 for s in flight.sysids), v
    for s in others:
        # the wait lasted from the stop to the victim's first answer after SIGCONT: ≥ 1 s,
        # at least 5 keepalives of 100 ms (fewer only if the simulator itself stalled)
        assert v[str(s)]["keepalives"] >= 5, (s, v[str(s)])
        # Up to half a second after the resume, and not past the simulator's stop: the firmwares
        # rightly report "no state for 200 ms" 200 ms after it. (On a VM where the fleet flies
        # the 500 ticks after the resume in 0.3 s, that report fell inside t_cont + 0.5.)
        until = min(t_cont + 0.5, t_sim_stop)
        entered = [(t, text) for t, text in _statustexts(flight.fw_gcs[s])
                   if text.startswith("failsafe:") and t_stop <= t <= until]
        assert not entered, f"firmware {s} went to failsafe while the fleet waited: {entered}"
    # (the victim itself may get one when another vehicle is late after it is back, at load:
    # that it gets none while it is silent is test_sim_process.py's, with a responder)
    # The keepalive copies and the re-answers are in the firmware's log: its replay re-answers
    # them unstepped too, as many times as the firmware did, and every logged actuator message
    # is reproduced exactly. The firmware may answer fewer copies than the simulator sent: the
    # last copy of the wait and the next tick's state can arrive in one drain, and the newer
    # state supersedes the re-answer (intake.take); so the bound is on the firmware's own count.
    from tools.flight.replay import read_log, reexecute

    fw_reanswers = flight.report(keeper)["reanswers"]
    rep = reexecute(read_log(folder / f"firmware{keeper}_sim.tlog"), keeper, sc)
    print(f"replay of firmware {keeper}: {rep.reanswers} re-answers (the firmware's: "
          f"{fw_reanswers}); {rep.verdict()}")
    assert 5 <= fw_reanswers <= v[str(keeper)]["keepalives"], (fw_reanswers, v[str(keeper)])
    assert rep.exact and rep.reanswers == fw_reanswers, (rep.verdict(), rep.reanswers)


# ------------------------------------------------------------------------------------------
# One firmware killed mid-flight, then restarted
# ------------------------------------------------------------------------------------------

# Flown on jsbsim-b (an aircraft with an inner loop, the main job's scenario): on paper-b the
# paper's gains saturate the commands and the held command of a dead firmware spirals the
# kinematic vehicle away, so its return says little about rejoining. The kill comes 10 s in, when
# θ0 is far behind the formation: a restarted firmware must place its virtual target where it is
# (firmware_py/core/formation.py, `_rejoin`). Restarted from θ0 instead, its max |e| was 432 m
# in its first second back (measured 2026-12-13). While it is dead the simulator sets its
# command to trim (`sitl.on_timeout = "trim"`, as a Pixhawk's IO failsafe outputs): with the
# last deflections held ("hold") a held aileron rolled the J3Cub over and it lost 130 m of height
# before the restart, which says nothing of the rejoin. Checked: the placement against geometry
# (its first error is its distance to the nearest point of its path) and the return against the
# others (over the last 2 s its error is of the formation's own level: the proposed controller's
# along-track error on jsbsim-b is 13–17 m in the turn for every UAV, docs/sitl.md).
REJOIN_SCENARIO = "jsbsim-b"
KILL_AFTER_S = 10.5  # the simulator pauses here for the kill: the middle of the 10.2-10.8 s the
# wall clock put it at before, where the returns were as far as below (killed at 10.0 s they
# came from 5.6 m, 14.4-18.9 m and 48 m, the milder end; at 10.5 s from 5.7, 30.1-35.7 and 144 m)
REJOIN_FLY_S = 45.0  # past the rejoin bound of faults/test_hil_rejoin_slot.py (40 s): 15 s was
# shorter than a rejoin takes (22-38 s measured there), and held only while the others were as far
# off as the paper's law keeps them (13-17 m); under the variant (1.7 m) a restart late in the turn
# swung 13-23 m for 15 s (2026-12-17, at load 4, backstepping alike)
PLACEMENT_TOL_M = 0.5  # its θ's point vs the nearest path point, and |e| of its first tick back vs
# the true distance to it
REJOIN_LIMIT = 1.5  # its max |e| over the last 2 s ≤ this × the others' max |e| over the same 2 s
# The outage is the flight from the simulator's pause for the kill (at KILL_AFTER_S) to the
# restarted firmware's first tick after the pause for its restart (on_trim_s later). Timed by
# polling the NBR log with the simulator running (before `formation sim --pause-at`), it was
# 1.7-2.1 s of flight longer than meant on an idle machine, 5.5-6.7 s when loaded (a CI run of
# 2026-12-24 failed so: from 35-40 m off its path the restarted vehicle orbits its target), and
# the kill landed at 10.2-10.8 s; now the kill is at 10.5 s and the outage what it is said to be.
REJOIN_OUTAGE_SLACK_S = 0.05  # of flight, kill to return, beyond the time it is left on trim:
# measured one tick (2026-12-25, the four cases; the first state after the second pause goes to
# the killed firmware's address, and the new one's heartbeat is read with the others' answers)
# How long the others fly on without it before the simulator is stopped for the restart, and
# with which law. 1 s: the short outage, back 5-9 m off its path. 7 s: the long one, 17-54 m off,
# from where the backstepping law orbited its target at up to 107 m, never back, and the proposed
# variant swung 8-48 m, until (13)'s cross-coupling gain was capped and the rejoin flown along
# jsbsim-b's 20 s ramp (docs/controller.md "Rejoin": either alone does not bring it back).
# Where the vehicle is after 7 s on trim depends on the wall-clock instant of the kill (t =
# 10.2-10.8 s, in the transient): 22-65 m off. From 65 m a CI run of the proposed variant swung
# 10-47 m to the end, never back, and these cases were taken out of CI; jsbsim-b's rejoin now
# stretches its ramp to keep within 2.5 m/s and holds the vehicle out of the others' formation
# until it is within 10 m of its slot (rejoin_ramp_speed_m_s, rejoin_gate_m; docs/controller.md
# "Rejoin"). It came back from 22-44 m (7 s, three flights), 80 m and 127 m (14 s: in its slot
# 66 and 95 s after its return), but not from 61 m (7 s, a CI run: 21-45 m off its ramp's target
# when the flight ended 48 s after its return) nor from 153-159 m (14 s): it came back heading
# ~33° off its path onto a ramp that started at rest, and its bank stayed at the limit. So the
# 7 s cases were taken out of CI. Since jsbsim-b's ramp starts at the vehicle's own velocity
# (rejoin_ramp_start = velocity, 2026-12-25) the in-process JSBSim loop brings every return
# from 25-69 m back within 26-51 s (benchmarks/rejoin_jsbsim.py, 12 flights), and through the
# stack the 7 s cases came back from 33-48 m with |e| <= 5.9 m on the way: they are in CI again.
# The 14 s case still checks only what the gate guarantees (its ramp, 1.875·95/2.5 = 71 s from
# the 95 m it came back from when the kill landed at 10.2-10.8 s, was longer than the 60 s
# flown; killed at 10.5 s, where the simulator pauses for it, it came back from 144 m, a ramp of
# 108 s): held out, the others unaffected.
REJOIN_LONG_FLY_S = 75.0  # from 65 m the ramp alone is 1.875·65/2.5 = 49 s
# (time on trim, law, seconds flown after the return, whether it must be back by then)
REJOIN_CASES = [pytest.param(1.0, None, REJOIN_FLY_S, True, id="1s-on-trim"),
                pytest.param(7.0, None, REJOIN_LONG_FLY_S, True, id="7s-on-trim"),
                pytest.param(7.0, "backstepping", REJOIN_LONG_FLY_S, True,
                             id="7s-on-trim-backstepping"),
                pytest.param(14.0, None, 60.0, False, id="14s-on-trim-held-out")]
NOT_DRAGGED = (1.1, 0.5)  # the others' max |e| after its return ≤ 1.1 × theirs while it was out
# (from 2 s after the kill to its return) + 0.5 m: the "within 10 %" of their flight
# without it. Without the gate, from 125 m off, it dragged them from 2-3 m to 13-14 m.
NOT_DRAGGED_MIN_OUT_S = 5.0  # on trim at least this long: the window while out is ≥ 3 s


def _placement_m(sc, index: int, t_s: float, pos_m, theta_placed: float) -> tuple[float, float]:
    """(distance, along): the distance min over θ of |pos − Δp_index(t) − p0(θ)| (a dense search
    near theta_placed), and how far p0(theta_placed) is from that nearest point."""
    from firmware_py.core.offsets import FormationOffsets
    from firmware_py.core.paths import make_path

    path = make_path(sc.leader.path, sc.leader.params)
    offs = FormationOffsets(sc.formation, sc.n_vehicles)
    dp, dpd, dpdd = np.zeros(3), np.zeros(3), np.zeros(3)
    offs.eval_into(t_s, index, dp, dpd, dpdd)
    r = np.asarray(pos_m, dtype=float) - dp
    th, dist = nearest_on_path(path, r, theta_placed, 0.2, 40_001)  # 1e-5 rad: ≤ 3 cm
    along = float(np.linalg.norm(path.derivatives(theta_placed)[0] - path.derivatives(th)[0]))
    return dist, along


@pytest.mark.timeout(300)
@pytest.mark.slow
@pytest.mark.parametrize(("on_trim_s", "kind", "fly_s", "back"), REJOIN_CASES)
def test_killed_firmware_is_reported_dropped_and_rejoins_when_restarted(on_trim_s, kind, fly_s,  # noqa: PLR0915, C901 -- one kill/restart scenario; not split yet
                                                                        back, procs, tmp_path):
    from firmware_py.scenario import load_scenario
    duration_s = KILL_AFTER_S + on_trim_s + REJOIN_OUTAGE_SLACK_S + fly_s + 5.0
    over = {"scenario.duration_s": duration_s, "sitl.vehicle_timeout_ms": 300,
            "sitl.on_timeout": "trim"}
    if kind is not None:
        over["controller.kind"] = kind
    sc = load_scenario(REJOIN_SCENARIO, over)
    ticks_per_s = 1_000_000 // sc.scenario.tick_us
    t_back_s = KILL_AFTER_S + on_trim_s
    t_end_s = t_back_s + fly_s
    # each firmware waits for the paused simulator as long as it runs, as under `formation fly`
    # (its default idle exit, 5 s, could end the others while a loaded machine starts the new one)
    flight = ManualFlight(procs, tmp_path / "f", sc, lockstep=True,
                          sim_args=("--pause-at", f"{KILL_AFTER_S:g}",
                                    "--pause-at", f"{t_back_s:g}", "--pause-at", f"{t_end_s:g}"),
                          fw_args={v.sysid: ("--idle-exit-s", "0") for v in sc.vehicles}).start()
    victim = flight.sysids[-1]
    others = flight.sysids[:-1]
    sim_stopped = False
    try:
        # The simulator stops itself at the kill and at the restart (--pause-at), so the time the
        # vehicle is gone is flight time, the same at every run, not the machine's load. The
        # others sit in their wall-clock failsafe meanwhile, which in lockstep sends nothing and
        # changes nothing. (The firmware restarting with the simulator running cost, under load,
        # 7 s of flight on trim instead of 3, the failed run of 2026-12-13; a kill timed by
        # polling the GCS log put the return 1.7-6.7 s later than meant, the failed run of
        # 2026-12-24.)
        flight.wait_sim_paused(KILL_AFTER_S)
        sim_stopped = True
        flight.fw[victim].signal(signal.SIGKILL)
        flight.fw[victim].wait(5)
        t_kill_us = int(round(KILL_AFTER_S * 1e6))  # the first state it did not answer
        flight.wait_rows_before(KILL_AFTER_S, [victim])
        flight.sim.signal(signal.SIGCONT)
        sim_stopped = False
        # The simulator reports the silent vehicle by system id, and flies on for the others.
        wait_for(lambda: f"vehicle {victim}" in flight.sim.stderr(), 20,
                 what="the simulator reporting the killed vehicle")
        flight.wait_sim_paused(t_back_s)
        sim_stopped = True
        flight.wait_rows_before(t_back_s, others)
        mid = flight.nbr()
        t_restart = time.monotonic()
        flight.start_firmware(victim)
        wait_for(lambda: any(t > t_restart for t, _ in flight.fw_gcs[victim].of("HEARTBEAT",
                                                                             victim)),
                 60, what="the restarted firmware's first heartbeat")
        flight.sim.signal(signal.SIGCONT)
        sim_stopped = False
        # and pauses a third time fly_s after the return, where the test stops it: stopped by
        # the polling, or at the flight's end, it could end on its own while the firmwares were
        # being stopped, and a SIGINT that came during its exit killed it (exit -2, a CI run of
        # 2026-12-25, uncapped, 5 s of flight short of its end)
        flight.wait_sim_paused(t_end_s, 60 + 2 * fly_s)
        sim_stopped = True
        flight.wait_rows_before(t_end_s, flight.sysids)
        end = flight.nbr()
        rejoin_text = _first_text(flight.fw_gcs[victim], "rejoined")
        joining_text = _first_text(flight.fw_gcs[victim], "joining ")
        in_slot_text = _first_text(flight.fw_gcs[victim], "in its slot")
        # SIGINT waits while it is stopped; resumed, it sends the states it paused before and
        # stops on it (its files written, exit 130) before the firmwares are stopped
        flight.sim.signal(signal.SIGINT)
        flight.sim.signal(signal.SIGCONT)
        sim_stopped = False
        flight.sim.wait(60)
    finally:
        if sim_stopped:
            flight.sim.signal(signal.SIGCONT)  # a stopped process cannot act on SIGTERM
        stopped = flight.stop_firmwares()
        sim_stop = flight.stop_sim()
        flight.close()
    # The simulator stopped on its SIGINT (exit 130) or at its end (0), and so wrote its ground
    # truth: not on a later signal, nor on an error (2: say, a disk too full for the truth).
    assert sim_stop[1] in ("sigint", "exited") and sim_stop[0] in (0, 130), \
        (sim_stop, flight.sim.describe())
    # The others dropped it from their graph and took it back (their neighbour tables count it).
    for s in others:
        r = flight.report(s)
        print(f"UAV {s}: neighbour drop-outs {r['neighbour_dropouts']}")
        assert r["neighbour_dropouts"] >= 1, f"UAV {s} never dropped UAV {victim} from its graph"
    assert "answers again" in flight.sim.stderr(), "the simulator did not take the vehicle back"
    # The others kept formation while it was gone: their error after the kill stays within the
    # growth limit of their error before it.
    before_kill = {}
    for s in others:
        t, e = mid.t_us[s], mid.e_m[s]
        before_kill[s] = np.abs(e[(t > t_kill_us - 2_000_000) & (t <= t_kill_us)]).max()
        during = np.abs(e[t > t_kill_us + 200_000]).max()
        print(f"\nUAV {s}: max |e| {before_kill[s]:.3g} m in the 2 s before the kill, "
              f"{during:.3g} m without UAV {victim}")
        assert during <= LOSS_GROWTH_LIMIT * before_kill[s] + 1.0, (s, before_kill[s], during)
    # The restarted one says it rejoined, is valid again, starts where it is and comes back.
    assert rejoin_text is not None, "the restarted firmware did not report its rejoin"
    v = end.valid[victim][len(mid.t_us[victim]):]
    t_new = end.t_us[victim][len(mid.t_us[victim]):]
    # held out of the others' formation until it is in its slot (controller.rejoin_gate_m), at
    # least for its ramp, and the GCS told
    assert sc.controller.rejoin_gate_m > 0 and joining_text is not None
    n_ramp = int(sc.controller.rejoin_ramp_s * ticks_per_s)
    assert not v[:n_ramp].any(), "valid before its ramp was flown"
    if back:
        assert v[-100:].all(), "the restarted firmware does not publish valid neighbour states"
        assert in_slot_text is not None
        t_in_us = int(t_new[np.flatnonzero(v)[0]])
        assert not v[t_new < t_in_us].any()
        print(f"UAV {victim}: in the formation again {(t_in_us - t_new[0]) / 1e6:.1f} s "
              "after its return")
    # the others flew on after its return as they did while it was out (NOT_DRAGGED), where it
    # was out long enough to say how they fly without it (the 1 s case is not)
    for s in others if on_trim_s >= NOT_DRAGGED_MIN_OUT_S else ():
        t, e = end.t_us[s], np.abs(end.e_m[s])
        out_max = e[(t > t_kill_us + 2_000_000) & (t < t_new[0])].max()
        after_max = e[t >= t_new[0]].max()
        print(f"UAV {s}: max |e| {out_max:.3g} m while UAV {victim} was out, {after_max:.3g} m "
              "after its return")
        assert after_max <= NOT_DRAGGED[0] * out_max + NOT_DRAGGED[1], (s, out_max, after_max)
    assert np.isfinite(end.e_m[victim]).all()
    from tools.flight.fly import load_record

    rec = load_record(flight.folder)
    i = rec.sysids.index(victim)
    t_back_us = int(end.t_us[victim][len(mid.t_us[victim])])
    outage_s = (t_back_us - t_kill_us) / 1e6
    outage_max_s = on_trim_s + REJOIN_OUTAGE_SLACK_S
    assert on_trim_s <= outage_s <= outage_max_s, (
        f"the outage was {outage_s:.3f} s of flight, not the {on_trim_s:g}-{outage_max_s:g} s "
        "this case is for (the restarted firmware missed more than the first state after the "
        "pause)")
    k = int(np.searchsorted(rec.time_usec, t_back_us))
    assert rec.time_usec[k] == t_back_us and np.isfinite(rec.theta_rad[k, i])
    f = rec.fields
    pos = [rec.truth[k, i, f.index(n)] for n in ("x_m", "y_m", "z_m")]
    # its θ is the nearest point's (the target placed where it is), and the law's first error is
    # that distance, or 0 with a rejoin ramp (controller.rejoin_ramp_s), which starts the target
    # where the vehicle is
    nearest, off_m = _placement_m(sc, i, t_back_us * 1e-6, pos, rec.theta_rad[k, i])
    placed = float(np.linalg.norm(rec.e_fw_m[k, i]))
    e_new = np.abs(end.e_m[victim][len(mid.t_us[victim]):]).max(axis=1)
    per_s = [e_new[j:j + ticks_per_s].max() for j in range(0, len(e_new), ticks_per_s)]
    last_2s = e_new[-2 * ticks_per_s:].max()
    t_end = end.t_us[victim][-1]
    # each other vehicle's max |e| over the same last 2 s
    others_late = {s: np.abs(end.e_m[s][(end.t_us[s] > t_end - 2_000_000)
                                        & (end.t_us[s] <= t_end)]).max()
                   for s in others}
    others_2s = max(others_late.values())
    print(f"UAV {victim} killed at t = {t_kill_us / 1e6:.3f} s, back at t = "
          f"{t_back_us / 1e6:.3f} s: |e| {placed:.2f} m on its first "
          f"tick, nearest point of its path {nearest:.2f} m (its θ {off_m:.2f} m from that "
          f"point's); max |e| per second "
          + ", ".join(f"{x:.3g}" for x in per_s) + f" m; over the last 2 s {last_2s:.3g} m, the "
          f"others {others_2s:.3g} m")
    assert off_m <= PLACEMENT_TOL_M, (
        f"the restarted firmware's θ is {off_m:.1f} m along its path from the point nearest to "
        "it: its virtual target was not placed where it is")
    expected_first = 0.0 if sc.controller.rejoin_ramp_s > 0 else nearest
    assert abs(placed - expected_first) <= PLACEMENT_TOL_M, (placed, expected_first, nearest)
    assert not back or last_2s <= REJOIN_LIMIT * others_2s, (
        f"the restarted vehicle is {last_2s:.3g} m off over its last 2 s, more than "
        f"{REJOIN_LIMIT:g} × the others' {others_2s:.3g} m")
    # and it did not take the others with it: at the end they are within the growth limit of
    # their error before the kill, as while it was gone
    for s, late in others_late.items():
        assert late <= LOSS_GROWTH_LIMIT * before_kill[s] + 1.0, (s, before_kill[s], late)
    for s, (_rc, how) in stopped.items():
        assert how in ("exited", "sigint"), f"firmware {s} needed {how}"


# ------------------------------------------------------------------------------------------
# The simulator killed
# ------------------------------------------------------------------------------------------

@pytest.mark.timeout(300)
def test_killed_simulator_sends_every_firmware_to_failsafe_and_they_exit_cleanly(procs, tmp_path):
    sc = _scenario({"scenario.duration_s": 30.0})
    flight = ManualFlight(procs, tmp_path / "f", sc, lockstep=True).start()
    try:
        _wait_flying(flight)
        flight.sim.signal(signal.SIGKILL)
        t_kill = time.monotonic()
        assert flight.sim.wait(5) is not None
        for s in flight.sysids:
            wait_for(lambda s=s: _first_text(flight.fw_gcs[s], "failsafe:", t_kill - 1), 10,
                     what=f"firmware {s} entering failsafe after the simulator died")
        t0 = time.monotonic()
        stopped = flight.stop_firmwares(grace_s=5.0)
        took = time.monotonic() - t0
    finally:
        flight.close()
    print(f"\nSIM KILLED: firmwares stopped by SIGINT in {took:.2f} s: {stopped}")
    for s, (rc, how) in stopped.items():
        assert how == "sigint", f"firmware {s} did not exit on SIGINT ({how})"
        assert rc in (0, 130, -signal.SIGINT), f"firmware {s} exit status {rc}"
        assert "Traceback" not in flight.fw[s].stderr(), flight.fw[s].stderr()
