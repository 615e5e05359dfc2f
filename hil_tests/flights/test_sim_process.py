"""`formation sim` as a real process on real loopback sockets, answered by a minimal responder
(`hil_tests.support.sim_responder`, one process for all vehicles): lockstep and real-time flights,
the router, ground truth and tlogs, timeouts (hold and stop), signals, and bad input."""
from __future__ import annotations

import json
import signal
import socket
import sys
import time
import tomllib

import numpy as np
import pytest

from firmware_py.scenario import SCENARIO_DIR
from hil_tests.support.processes import formation_cmd, run_formation, wait_for, wait_paused
from sitl.backend import TRUTH_FIELDS

pytestmark = pytest.mark.timeout(120)


def _sim(procs, tmp_path, *args, scenario="jsbsim-b"):
    ports = tmp_path / "ports.json"
    summary = tmp_path / "summary.json"
    cmd = formation_cmd("sim", "--scenario", scenario, "--base-port", "0", "--ports-file",
                        str(ports), "--connect-timeout-s", "30", "--summary", str(summary), *args)
    return procs.start(cmd, name="sim"), ports, summary


def _responder(procs, ports, *args):
    return procs.start([sys.executable, "-m", "hil_tests.support.sim_responder", "--ports-file",
                        str(ports), *args], name="responder")


def _finish(proc, timeout_s=90.0) -> int:
    rc = proc.wait(timeout_s)
    assert rc is not None, f"{proc.name} did not exit within {timeout_s} s:\n{proc.describe()}"
    return rc


def _one_line_error(stderr: str) -> str:
    lines = [ln for ln in stderr.strip().splitlines() if ln.strip()]
    assert "Traceback" not in stderr, stderr
    assert len(lines) == 1, stderr
    return lines[0]


def test_lockstep_jsbsim_flight_runs_to_the_end_with_truth_tlogs_and_ports_file(procs, tmp_path):
    truth = tmp_path / "truth.npz"
    tlogs = tmp_path / "tlogs"
    sim, ports, summary = _sim(procs, tmp_path, "--lockstep", "--duration-s", "2",
                               "--truth", str(truth), "--tlog-dir", str(tlogs))
    resp = _responder(procs, ports, "--throttle", "0.58")
    assert _finish(sim) == 0, sim.describe()
    doc = json.loads(ports.read_text())
    assert sorted(doc["vehicles"]) == ["1", "2", "3"]
    assert len(set(doc["vehicles"].values())) == 3
    s = json.loads(summary.read_text())
    assert s["status"] == 0 and s["ticks"] == 1000 and s["time_usec"] == 2_000_000
    for v in s["counters"]["vehicles"].values():
        assert v["answers"] == 1000  # every tick answered exactly once: lockstep
        assert v["rejected_messages"] == v["clamped_values"] == v["timeouts"] == 0
    d = np.load(truth)
    assert d["state"].shape == (1001, 3, len(TRUTH_FIELDS))
    assert d["time_usec"][0] == 0 and d["time_usec"][-1] == 2_000_000
    assert np.all(np.diff(d["time_usec"]) == 2000)
    # trimmed J3Cubs flying east at ~30 m/s at 1000 m: 2 s later ~60 m further east
    y = d["state"][:, :, 1]
    assert np.all(np.abs(y[-1] - y[0] - 60.0) < 4.0), y[-1] - y[0]
    assert np.all(np.abs(d["state"][:, :, 2] - 1000.0) < 20.0)
    for sysid in (1, 2, 3):
        assert (tlogs / f"sim-vehicle{sysid}.tlog").stat().st_size > 1000
    assert _finish(resp, 20) == 0


def test_kinematic_backend_flies_behind_the_same_interface(procs, tmp_path):
    truth = tmp_path / "truth.npz"
    sim, ports, summary = _sim(procs, tmp_path, "--backend", "kinematic", "--duration-s", "1",
                               "--truth", str(truth), "--truth-every", "10", scenario="paper-b")
    _responder(procs, ports)
    assert _finish(sim) == 0, sim.describe()
    d = np.load(truth)
    assert d["state"].shape == (51, 3, len(TRUTH_FIELDS))
    assert json.loads(str(d["meta"]))["backend"] == "kinematic"
    # zero commands: φ_c = 0 and γ_c = 0 hold the heading; V = 30 m/s plus the wind
    assert np.allclose(d["state"][:, :, 3], np.pi / 2)


def test_router_forwards_neighbour_states_to_the_other_vehicles_and_to_the_gcs(procs, tmp_path):
    from mavlink_bridge import open_link

    with open_link("udpin:127.0.0.1:0", sysid=255, compid=190) as gcs:
        sim, ports, summary = _sim(procs, tmp_path, "--backend", "kinematic", "--duration-s",
                                   "0.5", "--gcs", f"udpout:127.0.0.1:{gcs.local_port}",
                                   scenario="paper-b")
        resp = _responder(procs, ports, "--nbr")
        got, ticks = {}, {}

        def on(msg, obj):
            if msg.get_msgId() == 350:
                src = msg.get_srcSystem()
                got[src] = got.get(src, 0) + 1
                ticks.setdefault(src, set()).add(msg.time_usec)

        while sim.alive():
            if gcs.wait(0.05):
                gcs.poll(on)
        gcs.poll(on)
        assert _finish(sim) == 0, sim.describe()
    assert _finish(resp, 20) == 0
    # 250 ticks, one neighbour state per vehicle per tick, every one forwarded to the GCS; a
    # tick the simulator re-sent (its 15 ms retransmission, when the responder was late on a
    # loaded machine) is answered again, and that stale answer's row is forwarded too: one
    # more row per stale answer, the same tick (CI, 2026-12-17: vehicle 3, 251 rows, 1 stale)
    assert {s: len(t) for s, t in ticks.items()} == {1: 250, 2: 250, 3: 250}
    stale = {int(k): v["stale_answers"]
             for k, v in json.loads(summary.read_text())["counters"]["vehicles"].items()}
    assert got == {s: 250 + stale[s] for s in (1, 2, 3)}, (got, stale)
    # and each vehicle received the other two vehicles' states: 2 × 250 (the last tick's
    # states ride with a next state that is never sent)
    nbr_in = resp.stderr().split("nbr_in")[1]
    counts = json.loads(nbr_in.strip())
    assert all(498 <= c <= 500 for c in counts), counts


@pytest.mark.parametrize("kind,counter", [("nan", "rejected_messages"),
                                          ("range", "rejected_messages"),
                                          ("clamp", "clamped_values")])
def test_bad_actuator_values_are_counted_and_the_flight_goes_on(procs, tmp_path, kind, counter):
    sim, ports, summary = _sim(procs, tmp_path, "--duration-s", "1.5")
    _responder(procs, ports, "--throttle", "0.58", "--bad-sysid", "2", "--bad-kind", kind,
               "--bad-from-s", "0.5")
    assert _finish(sim) == 0, sim.describe()
    v = json.loads(summary.read_text())["counters"]["vehicles"]
    assert v["2"][counter] == 500  # every tick from 0.5 s to 1.5 s
    assert v["1"][counter] == v["3"][counter] == 0
    assert json.loads(summary.read_text())["ticks"] == 750
    err = sim.stderr()
    assert "vehicle 2:" in err and ("rejected" in err or "clamped" in err)
    assert "Traceback" not in err


def test_a_silent_vehicle_is_reported_and_its_command_held(procs, tmp_path):
    sim, ports, summary = _sim(procs, tmp_path, "--backend", "kinematic", "--duration-s", "2",
                               "--param", "sitl.vehicle_timeout_ms=300",
                               "--param", "sitl.on_timeout=hold", scenario="paper-b")
    _responder(procs, ports, "--silent-sysid", "3", "--silent-from-s", "0.5")
    assert _finish(sim) == 0, sim.describe()
    s = json.loads(summary.read_text())
    assert s["ticks"] == 1000
    v = s["counters"]["vehicles"]
    assert v["3"]["timeouts"] == 1 and v["3"]["answers"] == 250
    assert v["1"]["answers"] == 1000 and v["1"]["timeouts"] == 0
    assert "vehicle 3 did not answer within 300 ms" in sim.stderr()


def test_every_vehicle_lost_at_once_is_taken_back_when_they_answer_again(procs, tmp_path):
    """The responder (all three vehicles) stalls for 0.8 s of wall time at t = 1 s: the simulator
    loses every vehicle at its 300 ms timeout and flies on, waiting for nobody; their answers,
    once they come, take each back and the flight is in lockstep again. Before, the simulator
    read no link while nobody was waited for: each vehicle flew to the end on its held command
    (a CI run of 2026-12-25, after a 300 ms stall of the test process's proxy)."""
    sim, ports, summary = _sim(procs, tmp_path, "--backend", "kinematic", "--duration-s", "4",
                               "--speed-factor", "1", "--param", "sitl.vehicle_timeout_ms=300",
                               "--param", "sitl.on_timeout=hold", scenario="paper-b")
    _responder(procs, ports, "--stall-at-s", "1", "--stall-s", "0.8")
    assert _finish(sim) == 0, sim.describe()
    v = json.loads(summary.read_text())["counters"]["vehicles"]
    err = sim.stderr()
    for s in ("1", "2", "3"):
        assert v[s]["timeouts"] == 1, v[s]
        assert f"vehicle {s} did not answer within 300 ms" in err
        assert f"vehicle {s} answers again" in err, err
        # back in lockstep at once: of the 2000 ticks it missed the ~250 flown (at 1x) between
        # the timeout and its return, and at most 50 (0.1 s) more (before: 1500 missed)
        assert v[s]["answers"] >= 2000 - 250 - 50, v[s]


def test_while_a_tick_waits_the_vehicles_that_answered_it_are_kept_alive(procs, tmp_path):
    """Vehicle 3 goes silent at 0.5 s and the simulator waits 1 s for it. Vehicles 1 and 2,
    which answered, are sent the tick's state again every half failsafe timeout (100 ms), so
    that their firmwares do not take the waiting simulator for a dead one; the responder answers
    each copy, and the repeats are counted, not used (each tick is answered once)."""
    sim, ports, summary = _sim(procs, tmp_path, "--backend", "kinematic", "--duration-s", "2",
                               "--param", "sitl.vehicle_timeout_ms=1000",
                               "--param", "sitl.on_timeout=hold", scenario="paper-b")
    _responder(procs, ports, "--silent-sysid", "3", "--silent-from-s", "0.5")
    assert _finish(sim) == 0, sim.describe()
    v = json.loads(summary.read_text())["counters"]["vehicles"]
    print("\n" + ", ".join(f"UAV {s}: keepalives {c['keepalives']}, duplicate answers "
                           f"{c['duplicate_answers']}, stale {c['stale_answers']}"
                           for s, c in v.items()))
    for s in ("1", "2"):
        # 1000 ms of waiting at one copy per 100 ms: 9 or 10, fewer only when the simulator
        # itself is descheduled; never more (it re-sends only once the interval has passed)
        assert 5 <= v[s]["keepalives"] <= 10, v[s]
        # every copy answered: the repeat of the waiting tick, or stale once the tick is gone
        assert v[s]["duplicate_answers"] + v[s]["stale_answers"] == v[s]["keepalives"], v[s]
        assert v[s]["answers"] == 1000 and v[s]["timeouts"] == 0, v[s]
    assert v["3"]["keepalives"] == 0 and v["3"]["timeouts"] == 1, v["3"]


def test_a_silent_vehicle_holds_its_command_or_goes_to_trim(procs, tmp_path):
    """Every vehicle is flown off trim (elevator −0.2 where the J3Cub trims near 0); vehicle 3
    goes silent at 0.5 s. With "hold" it keeps flying the off-trim command like the others; with
    "trim" its command goes to the trim at the timeout (0.8 s), and by the end its climb angle
    has left theirs. Measured 2026-12-13: |γ3 − γ1| at 4 s 0.019 rad (hold, the vehicles'
    different winds), 0.149 rad (trim)."""
    gap_rad = {}
    for action in ("hold", "trim"):
        folder = tmp_path / action
        folder.mkdir()
        truth = folder / "truth.npz"
        sim, ports, summary = _sim(procs, folder, "--duration-s", "4", "--truth", str(truth),
                                   "--param", "sitl.vehicle_timeout_ms=300",
                                   "--param", f"sitl.on_timeout={action}")
        _responder(procs, ports, "--elevator", "-0.2", "--silent-sysid", "3",
                   "--silent-from-s", "0.5")
        assert _finish(sim) == 0, sim.describe()
        v = json.loads(summary.read_text())["counters"]["vehicles"]
        assert v["3"]["timeouts"] == 1 and v["1"]["timeouts"] == 0
        said = {"hold": "holding its last command", "trim": "its command set to trim"}[action]
        assert "vehicle 3 did not answer within 300 ms" in sim.stderr() and said in sim.stderr()
        with np.load(truth) as z:
            fields = [str(f) for f in z["fields"]]
            gamma = z["state"][-1, :, fields.index("gamma_rad")]
        gap_rad[action] = abs(float(gamma[2] - gamma[0]))
        print(f"\n{action}: γ at 4 s UAV1 {gamma[0]:.3f}, UAV3 {gamma[2]:.3f} rad")
    assert gap_rad["trim"] > 4.0 * gap_rad["hold"], gap_rad


def test_a_silent_vehicle_stops_the_flight_when_asked(procs, tmp_path):
    sim, ports, summary = _sim(procs, tmp_path, "--backend", "kinematic", "--duration-s", "5",
                               "--param", "sitl.vehicle_timeout_ms=300",
                               "--param", "sitl.on_timeout=stop", scenario="paper-b")
    _responder(procs, ports, "--silent-sysid", "2", "--silent-from-s", "0.5")
    assert _finish(sim) == 1, sim.describe()
    s = json.loads(summary.read_text())
    assert s["status"] == 1 and "vehicle 2 did not answer within 300 ms" in s["reason"]
    assert s["ticks"] == 250
    assert "Traceback" not in sim.stderr()


def test_lockstep_retransmits_an_unanswered_state_after_the_scenario_interval(procs, tmp_path):
    """`sitl.retransmit_ms` = 80 (not the default 15): vehicle 1 leaves the state of t = 0
    unanswered twice; each copy arrives ~80 ms after the one before, then the flight goes on."""
    import time

    from firmware_py.base.structs import ActuatorCommand
    from mavlink_bridge import open_link

    retransmit_ms = 80
    sim, ports, summary = _sim(procs, tmp_path, "--backend", "kinematic", "--duration-s", "0.1",
                               "--param", f"sitl.retransmit_ms={retransmit_ms}",
                               scenario="paper-b")
    wait_for(ports.exists, 30, what="ports file")
    doc = json.loads(ports.read_text())["vehicles"]
    links = {int(s): open_link(f"udpout:127.0.0.1:{p}", sysid=int(s), compid=1)
             for s, p in doc.items()}
    t0_copies = []  # wall time of each copy of vehicle 1's state of t = 0

    def handler(sysid, ln):
        cmd = ActuatorCommand(sysid)

        def on(msg, obj):
            if msg.get_msgId() != 115:  # HIL_STATE_QUATERNION completes a state
                return
            if sysid == 1 and obj.time_usec == 0:
                t0_copies.append(time.monotonic())
                if len(t0_copies) <= 2:
                    return  # unanswered: the simulator must send it again
            cmd.time_usec = obj.time_usec
            ln.send_actuator(cmd)

        return on

    handlers = {s: handler(s, ln) for s, ln in links.items()}
    try:
        for ln in links.values():
            ln.send_heartbeat()
        deadline = time.monotonic() + 60.0
        while sim.alive() and time.monotonic() < deadline:
            for s, ln in links.items():
                if ln.wait(0.002):
                    ln.poll(handlers[s])
    finally:
        for ln in links.values():
            ln.close()
    assert _finish(sim) == 0, sim.describe()
    s = json.loads(summary.read_text())
    assert s["ticks"] == 50
    v = s["counters"]["vehicles"]
    # every copy the simulator counted arrived (loopback), the third one was answered
    assert len(t0_copies) >= 3 and v["1"]["retransmits"] == len(t0_copies) - 1, (t0_copies, v)
    gaps_ms = [(b - a) * 1e3 for a, b in zip(t0_copies, t0_copies[1:3])]
    # Never before the interval (the simulator re-sends only once it has passed; 15 ms of slack
    # for this process reading the first copy late); at most 200 ms late on a loaded 2-core VM.
    assert all(retransmit_ms - 15 <= g <= retransmit_ms + 200 for g in gaps_ms), gaps_ms
    assert v["1"]["answers"] == 50 and v["1"]["timeouts"] == 0


def test_realtime_flight_holds_wall_time_and_counts_late_ticks(procs, tmp_path):
    sim, ports, summary = _sim(procs, tmp_path, "--realtime", "--backend", "kinematic",
                               "--duration-s", "1", scenario="paper-b")
    _responder(procs, ports)
    assert _finish(sim) == 0, sim.describe()
    s = json.loads(summary.read_text())
    rt = s["counters"]["realtime"]
    assert s["ticks"] == 500 and rt["ticks"] == 501  # tick 0 and 500 deadlines
    assert s["wall_s"] >= 0.998  # never faster than real time: absolute deadlines
    assert 0 <= rt["late_ticks"] <= rt["ticks"] and rt["worst_late_us"] >= 0.0
    assert all(v["answers"] > 400 for v in s["counters"]["vehicles"].values())


def test_lockstep_speed_factor_caps_the_pace_and_changes_nothing_else(procs, tmp_path):
    # `--speed-factor 4`: 1 s of flight takes at least 0.25 s of wall (a loaded machine can only
    # make it slower, so the bound cannot fail for load), and it is the same flight as uncapped
    flights = {}
    for factor in ("0", "4"):
        folder = tmp_path / f"f{factor}"
        folder.mkdir()
        truth = folder / "truth.npz"
        sim, ports, summary = _sim(procs, folder, "--backend", "kinematic", "--duration-s", "1",
                                   "--truth", str(truth), "--speed-factor", factor,
                                   scenario="paper-b")
        _responder(procs, ports)
        assert _finish(sim) == 0, sim.describe()
        flights[factor] = (json.loads(summary.read_text()), np.load(truth))
    capped, _ = flights["4"]
    assert capped["ticks"] == 500
    assert capped["wall_s"] >= 0.25 and capped["real_time_factor"] <= 4.0 * 1.01, capped
    for name in ("time_usec", "state"):
        assert np.array_equal(flights["0"][1][name], flights["4"][1][name]), name


@pytest.mark.parametrize("args, words", [
    (["--speed-factor", "-1"], "--speed-factor -1.0: expected a number > 0"),
    (["--speed-factor", "inf"], "--speed-factor inf: expected a number > 0"),
    (["--speed-factor", "2", "--realtime"], "--speed-factor 2: lockstep only"),
])
def test_a_bad_speed_factor_is_one_line(args, words):
    r = run_formation(["sim", "--scenario", "paper-b", "--backend", "kinematic", "--base-port",
                       "0", *args], timeout_s=60)
    assert r.returncode == 2
    assert words in _one_line_error(r.stderr)


def test_lockstep_pause_at_stops_the_simulator_at_that_flight_time_and_changes_nothing_else(
        procs, tmp_path):
    # `--pause-at 0.4 --pause-at 0.7`: the process stops itself at each, stays stopped until
    # SIGCONT, and the flight is the one flown without pauses, to the bit
    flights = {}
    for paused in (False, True):
        folder = tmp_path / ("paused" if paused else "straight")
        folder.mkdir()
        truth = folder / "truth.npz"
        pauses = ("--pause-at", "0.4", "--pause-at", "0.7") if paused else ()
        sim, ports, summary = _sim(procs, folder, "--backend", "kinematic", "--duration-s", "1",
                                   "--truth", str(truth), *pauses, scenario="paper-b")
        _responder(procs, ports)
        for t_s in (0.4, 0.7) if paused else ():
            wait_paused(sim, t_s, 60)
            time.sleep(0.3)  # stopped it stays: nothing resumes it but SIGCONT
            assert sim.stopped() and sim.alive()
            sim.signal(signal.SIGCONT)
        assert _finish(sim) == 0, sim.describe()
        flights[paused] = (json.loads(summary.read_text()), np.load(truth))
    meta, _ = flights[True]
    assert meta["ticks"] == 500 and meta["counters"]["pauses"] == 2
    assert "resumed at t = 0.700 s" in sim.stderr()
    assert flights[False][0]["counters"]["pauses"] == 0
    for name in ("time_usec", "state"):
        assert np.array_equal(flights[False][1][name], flights[True][1][name]), name


@pytest.mark.parametrize("args, words", [
    (["--pause-at", "0"], "--pause-at 0.0: expected a flight time in seconds > 0"),
    (["--pause-at", "nan"], "--pause-at nan: expected a flight time in seconds > 0"),
    (["--pause-at", "1", "--realtime"], "--pause-at: lockstep only"),
    (["--pause-at", "2", "--duration-s", "1"], "--pause-at 2: not before the flight's end at 1 s"),
])
def test_a_bad_pause_time_is_one_line(args, words):
    r = run_formation(["sim", "--scenario", "paper-b", "--backend", "kinematic", "--base-port",
                       "0", *args], timeout_s=60)
    assert r.returncode == 2
    assert words in _one_line_error(r.stderr)


def test_sigterm_while_waiting_for_heartbeats_is_a_clean_exit(procs, tmp_path):
    sim, ports, summary = _sim(procs, tmp_path, "--backend", "kinematic", scenario="paper-b")
    wait_for(ports.exists, 30, what="ports file")
    sim.signal(signal.SIGTERM)
    assert _finish(sim, 20) == 143
    assert "Traceback" not in sim.stderr()
    assert "SIGTERM" in json.loads(summary.read_text())["reason"]


def test_sigint_during_a_flight_writes_the_truth_and_exits_130(procs, tmp_path):
    truth = tmp_path / "truth.npz"
    sim, ports, summary = _sim(procs, tmp_path, "--duration-s", "600", "--truth", str(truth))
    _responder(procs, ports, "--throttle", "0.58")
    wait_for(lambda: "waiting for heartbeats" in sim.stderr(), 30, what="sim start")
    import time

    time.sleep(1.5)
    sim.signal(signal.SIGINT)
    assert _finish(sim, 20) == 130
    d = np.load(truth)
    assert d["state"].shape[0] > 10 and d["state"].shape[0] == json.loads(
        summary.read_text())["ticks"] + 1
    assert "Traceback" not in sim.stderr()


def test_no_heartbeat_within_the_connect_timeout_is_one_line(tmp_path):
    r = run_formation(["sim", "--scenario", "paper-b", "--backend", "kinematic", "--base-port",
                       "0", "--connect-timeout-s", "0.5", "-q"], timeout_s=60)
    assert r.returncode == 2
    line = _one_line_error(r.stderr)
    assert "no HEARTBEAT from vehicle(s) 1, 2, 3 within 0.5 s" in line


def test_a_port_already_in_use_is_one_line(tmp_path):
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
        r = run_formation(["sim", "--scenario", "paper-b", "--backend", "kinematic",
                           "--base-port", str(port), "--connect-timeout-s", "1", "-q"],
                          timeout_s=60)
    assert r.returncode == 2
    line = _one_line_error(r.stderr)
    assert f"127.0.0.1:{port}" in line and "in use" in line and "vehicle 1" in line


def test_unknown_aircraft_is_one_line(tmp_path):
    r = run_formation(["sim", "--scenario", "jsbsim-b", "--param", "jsbsim.aircraft=Nope",
                       "--base-port", "0", "--connect-timeout-s", "1", "-q"], timeout_s=60)
    assert r.returncode == 2
    assert "unknown JSBSim aircraft 'Nope'" in _one_line_error(r.stderr)


def test_a_scenario_the_aircraft_cannot_fly_is_one_line(tmp_path):
    text = (SCENARIO_DIR / "jsbsim-a.toml").read_text()
    doc = tomllib.loads(text)
    bad = tmp_path / "steep.toml"
    # the paper's own descent, γ0 = −atan(2/3) = −33.7°: far beyond a J3Cub's glide
    bad.write_text(text.replace("gamma_rad = -0.04330636", "gamma_rad = -0.5880026035475675"))
    assert doc["vehicle"][0]["gamma_rad"] == pytest.approx(-0.04330636)
    r = run_formation(["sim", "--scenario", str(bad), "--base-port", "0",
                       "--connect-timeout-s", "1", "-q"], timeout_s=60)
    assert r.returncode == 2
    line = _one_line_error(r.stderr)
    assert "vehicle 1" in line and "trim failed" in line
    assert "Trim" not in r.stdout and "trimmable" not in r.stdout


def test_bad_physics_rate_is_refused_by_the_scenario_check(tmp_path):
    r = run_formation(["sim", "--scenario", "jsbsim-b", "--param", "jsbsim.physics_hz=700",
                       "--base-port", "0", "--connect-timeout-s", "1", "-q"], timeout_s=60)
    assert r.returncode == 2
    assert "whole multiple" in _one_line_error(r.stderr)


def test_a_crash_ends_the_flight_with_status_1(procs, tmp_path):
    text = (SCENARIO_DIR / "jsbsim-b.toml").read_text()
    for k in (1, 2, 3):  # 30 m above the terrain, 40 m apart
        text = text.replace(f"sysid = {k}\n",
                            f"sysid = {k}\nposition_m = [{40.0 * k}, 0.0, 30.0]\n")
    low = tmp_path / "low.toml"
    low.write_text(text)
    sim, ports, summary = _sim(procs, tmp_path, "--duration-s", "60", scenario=str(low))
    _responder(procs, ports, "--throttle", "0", "--elevator", "-0.5")
    assert _finish(sim) == 1, sim.describe()
    s = json.loads(summary.read_text())
    assert "hit the ground at t = " in s["reason"] and s["ticks"] < 5000
    assert "Traceback" not in sim.stderr()


def test_a_tcpin_gcs_output_wakes_the_simulator_and_serves_client_after_client():
    """In-process pieces of the simulator's loop (`poll_ready`, `flush_all`) with a `tcpin` GCS
    output, whose fds change as clients come and go: a client's request reaches the vehicle it
    targets without waiting out the poll timeout, for a first client and for a second one."""
    import time

    from firmware_py.scenario import load_scenario
    from mavlink_bridge import open_link
    from sitl.sim import Simulator, make_backend, open_links

    sc = load_scenario("paper-b")
    backend = make_backend(sc, "kinematic")
    backend.reset()
    links, gcs = open_links(sc, base_port=0, gcs_urls=["tcpin:127.0.0.1:0"])
    sim = Simulator(sc, backend, links, gcs_links=gcs)
    fws = [open_link(f"udpout:127.0.0.1:{ln.local_port}", sysid=s, compid=1)
           for s, ln in zip(sim.sysids, links)]
    clients = []
    try:
        for fw in fws:
            fw.send_heartbeat()
        deadline = time.monotonic() + 5.0
        while not all(sim.heard) and time.monotonic() < deadline:
            sim.poll_ready(0.05)
        assert all(sim.heard)
        for _ in range(2):
            client = open_link(f"tcp:127.0.0.1:{gcs[0].local_port}", sysid=255, compid=190)
            clients.append(client)
            t0 = time.monotonic()
            sim.poll_ready(2.0)  # the new client wakes it (the listener is waited on)
            assert time.monotonic() - t0 < 1.0
            client.send(client.mav.param_request_list_encode(2, 1))
            t0 = time.monotonic()
            deadline = t0 + 3.0
            got = []
            while not got and time.monotonic() < deadline:
                sim.poll_ready(2.0)
                sim.flush_all()
                fws[1].wait(0.05)
                got = [m.get_type() for m, _ in fws[1].recv_all()]
            woke_s = time.monotonic() - t0
            assert got == ["PARAM_REQUEST_LIST"], got
            assert woke_s < 1.5, f"the request waited {woke_s:.2f} s for a poll timeout"
            assert fws[0].recv_all() == [] and fws[2].recv_all() == []
            client.close()
            deadline = time.monotonic() + 3.0
            while len(gcs[0].fds()) > 1 and time.monotonic() < deadline:
                sim.poll_ready(0.05)
            assert len(gcs[0].fds()) == 1  # only the listener: the client's end was closed
    finally:
        sim.close()
        for ln in fws + clients:
            ln.close()


def test_a_stalled_simulator_reads_the_answers_waiting_before_timing_anyone_out(procs, tmp_path):
    """In-process lockstep loop, answered by the real responder process over loopback: at one
    tick the simulator "stalls" right after sending its states (its clock jumps past the vehicle
    timeout while the answers arrive, as when it is descheduled under load or SIGSTOPped). The
    answers are then in the socket buffers, so no vehicle is late and none may be timed out (before
    the fix every vehicle was marked lost and held for that tick)."""
    import time

    from firmware_py.scenario import load_scenario
    from sitl.sim import (
        EXIT_DONE,
        Simulator,
        make_backend,
        open_links,
        write_ports_file,
    )

    sc = load_scenario("paper-b", {"scenario.duration_s": 0.2})
    backend = make_backend(sc, "kinematic")
    backend.reset()
    links, gcs = open_links(sc, base_port=0)
    jump_ns = [0]
    sim = Simulator(sc, backend, links, gcs_links=gcs,
                    clock_ns=lambda: time.monotonic_ns() + jump_ns[0])
    opened = [0]
    begin = sim.gate.begin

    def begin_then_stall(time_usec: int) -> None:
        begin(time_usec)
        opened[0] += 1
        if opened[0] == 50:
            jump_ns[0] += 2 * sim.timeout_ms * 1_000_000  # the clock runs on while stalled
            deadline = time.monotonic() + 5.0
            while time.monotonic() < deadline and not all(
                    _datagram_waiting(ln) for ln in links):
                time.sleep(0.01)  # until every vehicle's answer is waiting in its buffer

    sim.gate.begin = begin_then_stall
    ports = tmp_path / "ports.json"
    try:
        write_ports_file(ports, sim.sysids, links)
        _responder(procs, ports)
        sim.wait_heartbeats(30.0)
        result = sim.run()
    finally:
        sim.close()
    assert opened[0] > 50 and result.status == EXIT_DONE, result
    assert sim.timeouts == [0] * sim.n, sim.timeouts
    assert sim.answers == [result.ticks] * sim.n, (sim.answers, result.ticks)


def _datagram_waiting(link) -> bool:
    """Whether a datagram is waiting on the link's socket (not read)."""
    import select

    return bool(select.select([link.fileno()], [], [], 0)[0])
