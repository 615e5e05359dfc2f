"""`formation fly` end to end over real processes and loopback sockets, then `formation replay`.

One short flight of the default scenario (jsbsim-b: three JSBSim UAVs, lockstep) is flown once for
the module with the real command; the tests read its run folder. A second flight is interrupted
with SIGINT to check that nothing is left running and the folder is marked incomplete.
"""
from __future__ import annotations

import json
import os
import signal
import time
from pathlib import Path

import numpy as np
import pytest

from hil_tests.support.processes import (
    formation_cmd,
    pids_mentioning,
    run_formation,
    wait_for,
)

pytestmark = pytest.mark.timeout(300)

FLY_S = 3.0  # simulated seconds of the short flight


@pytest.fixture(scope="module")
def flight(tmp_path_factory):
    run = tmp_path_factory.mktemp("fly") / "run"
    # With the progress bar, as a user runs it (it once crashed on a HOME_POSITION's time_usec).
    cp = run_formation(["fly", "--duration", str(FLY_S), "--set", "scenario.transient_s=1.0",
                        "--run-dir", str(run)], timeout_s=240)
    return run, cp


def test_short_flight_leaves_a_complete_run_folder(flight) -> None:
    run, cp = flight
    assert cp.returncode == 0, cp.stdout + cp.stderr
    assert "Traceback" not in cp.stderr
    status = json.loads((run / "status.json").read_text())
    assert status["status"] == "complete" and status["reason"] is None
    assert status["scenario"] == "jsbsim-b" and status["pacing"] == "lockstep"
    # issue 13: the default flight flies the bounded-policy variant and says so, in the console
    # and in status.json, so no one takes it for the paper's law
    assert status["learning_law"].startswith("the bounded-policy variant (esn.policy = bounded")
    assert f"  learning: {status['learning_law']}\n" in cp.stdout
    # the flight's speed where users look: status.json, table.txt and the console
    sim = json.loads((run / "sim-summary.json").read_text())
    rtf = status["real_time_factor"]
    assert rtf > 0 and rtf == sim["real_time_factor"]
    assert rtf == pytest.approx(sim["time_usec"] / 1e6 / sim["wall_s"], abs=1e-3)
    assert f"real-time factor {rtf:g}×" in cp.stdout
    assert f"real-time factor {rtf}×" in (run / "table.txt").read_text()
    # and its cost, load-independent: CPU per vehicle and tick of each side
    cpu = status["cpu_us_per_vehicle_tick"]
    ticks = sim["ticks"]
    assert cpu["simulator"] == pytest.approx(sim["cpu_s"] / (ticks * 3) * 1e6, abs=0.1)
    reports = [json.loads((run / f"firmware-{s}.json").read_text())[str(s)] for s in (1, 2, 3)]
    assert cpu["firmware"] == pytest.approx(
        sum(r["process_cpu_s"] for r in reports) / sum(r["ticks"] for r in reports) * 1e6,
        abs=0.1)
    assert 0 < cpu["simulator"] < 20_000 and 0 < cpu["firmware"] < 20_000
    assert (f"CPU per vehicle and tick: simulator {cpu['simulator']:.0f} µs, firmware "
            f"{cpu['firmware']:.0f} µs") in cp.stdout
    assert (f"CPU per vehicle and tick (µs): simulator {cpu['simulator']}, firmware "
            f"{cpu['firmware']}") in (run / "table.txt").read_text()
    for sysid in (1, 2, 3):
        assert (run / f"sim-vehicle{sysid}.tlog").stat().st_size > 0
        assert (run / f"firmware{sysid}_sim.tlog").stat().st_size > 0
    for name in ("truth.npz", "metrics.json", "table.txt", "flight.acmi", "scenario.toml",
                 "fig07_trajectories_proposed.png", "fig09_errors_proposed.png",
                 "shape_error_proposed.png"):
        assert (run / name).stat().st_size > 0, name
    with np.load(run / "truth.npz") as z:
        assert z["time_usec"][-1] == int(FLY_S * 1e6)
        assert len(z["time_usec"]) == int(FLY_S * 1e6) // 2000 + 1
    assert f"run folder: {run}" in cp.stdout


def test_metrics_per_uav_and_axis_with_counters(flight) -> None:
    run, _ = flight
    doc = json.loads((run / "metrics.json").read_text())
    m = doc["proposed"]
    assert set(m) == {"1", "2", "3"}
    for uav in m.values():
        for axis in "xyz":
            for name in ("iae", "max_fluctuation", "offset"):
                assert isinstance(uav[axis][name], float) and uav[axis][name] >= 0.0
            assert uav[axis]["max_fluctuation"] >= uav[axis]["offset"]
    fly = doc["_fly"]
    assert isinstance(fly["deadline_misses_total"], int)
    for sysid in ("1", "2", "3"):
        v = fly["vehicles"][sysid]
        assert v["simulator_link"]["answers"] >= int(FLY_S * 1e6) // 2000
        assert v["firmware"]["ticks"] > 0 and "misses" in v["firmware"]
    # The error from the ground truth and the error the firmware computed itself agree to the
    # float32 rounding of the state on the wire: the analysis pairs the right θ with each tick.
    gap = doc["_runs"]["proposed"]["max_gap_truth_vs_firmware_error_m"]
    assert gap is not None and gap < 1e-3


def test_shape_error_is_reported_beside_table_iii(flight) -> None:
    """metrics.json's "_shape" and its table.txt line, against a direct computation from the
    ground truth (jsbsim-b's offsets are constant)."""
    import tomllib

    run, cp = flight
    doc = json.loads((run / "metrics.json").read_text())
    shape = doc["_shape"]["proposed"]
    assert f"formation shape error max {shape['max_m']:.3g} m after the transient" in cp.stdout
    offsets = np.array(tomllib.loads((run / "scenario.toml").read_text())["formation"]["offsets_m"])
    with np.load(run / "truth.npz") as z:
        fields = list(z["fields"])
        pos = z["state"][-1][:, [fields.index(f) for f in ("x_m", "y_m", "z_m")]]
    origin = pos - offsets
    final = np.linalg.norm(origin - origin.mean(axis=0), axis=1).max()
    assert shape["final_m"] == pytest.approx(final, rel=1e-9)
    assert shape["max_m"] >= shape["final_m"] and set(shape["per_uav_max_m"]) == {"1", "2", "3"}
    assert 0.0 <= shape["theta_spread_final_rad"] < 0.1
    assert "proposed: formation shape error" in (run / "table.txt").read_text()


def test_acmi_parses_and_matches_the_ground_truth(flight) -> None:
    from firmware_py.base.geo import LocalFrame
    from tools.analysis.acmi import parse_acmi
    from tools.flight.fly import load_record

    run, _ = flight
    acmi = parse_acmi(run / "flight.acmi")
    assert acmi.globals["ReferenceTime"].endswith("Z")
    assert np.all(np.diff(acmi.frame_times) > 0)
    uavs = [o for o in acmi.objects.values() if o.props.get("Type") == "Air+FixedWing"]
    assert sorted(o.props["Name"] for o in uavs) == ["UAV 1", "UAV 2", "UAV 3"]
    assert [o.props["Name"] for o in acmi.objects.values()].count("virtual leader") == 1
    rec = load_record(run)
    frame = LocalFrame.from_origin(rec.scenario.origin)
    row_of = {round(t, 6): k for k, t in enumerate(rec.t_s)}
    checked = 0
    for oid in (1, 2, 3):
        i = rec.sysids.index(oid)
        for t, lon, lat, alt, roll, _pitch, _yaw in acmi.objects[oid].track:
            k = row_of[round(t, 6)]
            x, y, z = frame.paper_from_geodetic(lat, lon, alt)
            truth = rec.truth[k, i]
            # 1e-7 degree of latitude is 1.1 cm: the file's resolution.
            assert abs(x - truth[0]) < 0.02 and abs(y - truth[1]) < 0.02
            assert abs(z - truth[2]) < 0.01
            assert abs(roll - np.degrees(truth[rec.fields.index("roll_rad")])) <= 0.051
            checked += 1
    assert checked >= 3 * FLY_S * 10


@pytest.mark.parametrize("sysid", [1, 2, 3])
def test_replay_of_the_flight_reproduces_it_exactly(flight, sysid: int, tmp_path) -> None:
    run, _ = flight
    cp = run_formation(["replay", str(run / f"firmware{sysid}_sim.tlog"), "--run-dir",
                        str(tmp_path / "r")], timeout_s=120)
    assert cp.returncode == 0, cp.stdout + cp.stderr
    assert f"vehicle {sysid}: all " in cp.stdout and "reproduced exactly" in cp.stdout
    n_logged = int(cp.stdout.split("all ", 1)[1].split()[0])
    assert n_logged >= int(FLY_S * 1e6) // 2000
    assert cp.stdout.strip().splitlines()[-1] == f"run folder: {tmp_path / 'r'}"
    assert json.loads((tmp_path / "r" / "status.json").read_text())["status"] == "complete"
    with np.load(tmp_path / "r" / "outputs.npz") as z:
        assert len(z["logged"]) == n_logged
        assert np.array_equal(z["replayed"][:n_logged], z["logged"])


def test_replay_with_a_changed_parameter_shows_both(flight, tmp_path) -> None:
    run, _ = flight
    cp = run_formation(["replay", str(run / "firmware1_sim.tlog"), "--param", "FORM_K2=0.5",
                        "--run-dir", str(tmp_path / "r")], timeout_s=120)
    assert cp.returncode == 0, cp.stderr
    assert "controller.k2=0.5" in cp.stdout
    assert "logged" in cp.stdout and "replayed" in cp.stdout and "IAE" in cp.stdout
    assert "differs from actuator message" in cp.stdout  # the change changed the outputs
    assert "new mean" in cp.stdout  # the new outputs beside the logged ones
    with np.load(tmp_path / "r" / "outputs.npz") as z:
        n = min(len(z["logged"]), len(z["replayed"]))
        assert not np.array_equal(z["replayed"][:n], z["logged"][:n])
    assert (tmp_path / "r" / "outputs.png").stat().st_size > 0


def test_report_remakes_the_folder(flight, tmp_path) -> None:
    import shutil

    run, _ = flight
    copy = tmp_path / "copy"
    shutil.copytree(run, copy)
    for name in ("metrics.json", "flight.acmi", "table.txt"):
        (copy / name).unlink()
    cp = run_formation(["report", str(copy), "--no-plots"], timeout_s=120)
    assert cp.returncode == 0, cp.stderr
    assert json.loads((copy / "metrics.json").read_text())["proposed"] == \
        json.loads((run / "metrics.json").read_text())["proposed"]
    assert (copy / "flight.acmi").read_text() == (run / "flight.acmi").read_text()
    cp = run_formation(["compare", str(run), str(copy), "--out", str(tmp_path / "cmp")],
                       timeout_s=120)
    assert cp.returncode == 0, cp.stderr
    assert (tmp_path / "cmp" / "compare.png").stat().st_size > 0
    text = (tmp_path / "cmp" / "compare.txt").read_text()
    assert "run:proposed" in text
    # The shape error re-made by report equals the flight's, and compare lists both runs'.
    assert json.loads((copy / "metrics.json").read_text())["_shape"] == \
        json.loads((run / "metrics.json").read_text())["_shape"]
    assert "run:proposed: formation shape error" in text
    assert "copy:proposed: formation shape error" in text


def _start_flight(procs, run: Path, watch_sysid: int, duration_s: float = 120.0):
    """A `formation fly` of `duration_s` into `run`, once it is under way: the firmware of
    `watch_sysid` is answering the simulator (its simulator-side tlog has grown past 50 kB)."""
    fly = procs.start(formation_cmd("fly", "--duration", f"{duration_s:g}", "--run-dir",
                                    str(run), "--no-progress"), name="fly")
    tlog = run / f"sim-vehicle{watch_sysid}.tlog"
    wait_for(lambda: tlog.exists() and tlog.stat().st_size > 50_000, 120,
             what="the flight to start")
    return fly


def _pids_of(run: Path, wanted) -> list[int]:
    """The live processes of the flight in `run` whose argv (a list of bytes) `wanted` accepts."""
    out = []
    for pid in pids_mentioning(str(run)):
        try:
            cmd = Path(f"/proc/{pid}/cmdline").read_bytes().split(b"\0")
        except OSError:
            continue
        if wanted(cmd):
            out.append(pid)
    return out


def _assert_nothing_left_running(run: Path) -> None:
    """Within 10 s of the fly process's exit, no live process mentions the run folder."""
    deadline = time.monotonic() + 10
    while pids_mentioning(str(run)) and time.monotonic() < deadline:
        time.sleep(0.05)
    assert pids_mentioning(str(run)) == []


def test_ctrl_c_stops_everything_and_keeps_an_incomplete_folder(procs, tmp_path) -> None:
    run = tmp_path / "interrupted"
    fly = _start_flight(procs, run, watch_sysid=1)
    children = [p for p in pids_mentioning(str(run)) if p != fly.pid]
    assert len(children) >= 4  # the simulator and three firmwares
    fly.popen.send_signal(signal.SIGINT)  # to the fly process alone, as a terminal's Ctrl-C
    rc = fly.wait(60)
    assert rc == 130, fly.stderr()
    assert "Traceback" not in fly.stderr()
    _assert_nothing_left_running(run)
    status = json.loads((run / "status.json").read_text())
    assert status["status"] == "incomplete" and "interrupted" in status["reason"]
    # What was recorded is kept: the tlogs and the ground truth of the part that was flown.
    with np.load(run / "truth.npz") as z:
        assert 0 < z["time_usec"][-1] < 120_000_000
    for sysid in (1, 2, 3):
        assert (run / f"sim-vehicle{sysid}.tlog").stat().st_size > 0
    assert (run / "flight.acmi").exists() and (run / "metrics.json").exists()
    assert "incomplete" in fly.stdout()
    assert os.path.exists(run / "logs" / "sim.log")


def test_a_firmware_killed_mid_flight_is_named_and_the_others_fly_to_the_end(procs, tmp_path):
    """`formation fly` (the default scenario, 20 s) with firmware 2 SIGKILLed once the flight is
    under way: the command says so once on stderr, the simulator flies vehicle 2 on its timeout
    action and the flight runs to its end; exit 1 (incomplete), the reason and status.json name
    the firmware and its signal, the simulator kept its record, and nothing is left running.
    Until 2026-12-24 the kill ended the whole flight (this test was "the crash of a firmware
    stops the flight"); a firmware dead before the flight began still does
    (test_fly_firmware_death.py)."""
    run = tmp_path / "crashed"
    fly = _start_flight(procs, run, watch_sysid=2, duration_s=20.0)

    def firmware2(cmd) -> bool:
        return b"firmware" in cmd and b"--sysid" in cmd and cmd[cmd.index(b"--sysid") + 1] == b"2"

    assert (run / "sim-started.json").exists()  # the flight is under way
    victim = wait_for(lambda: _pids_of(run, firmware2), 10, what="firmware 2's process")[0]
    os.kill(victim, signal.SIGKILL)
    rc = fly.wait(120)
    assert rc == 1, fly.stderr()
    err = fly.stderr()
    assert "Traceback" not in err
    assert err.count(f"firmware-2 (pid {victim}) was killed by SIGKILL (signal 9) during the "
                     "flight") == 1, err
    _assert_nothing_left_running(run)
    status = json.loads((run / "status.json").read_text())
    assert status["status"] == "incomplete"
    assert status["reason"].endswith("the flight went on to its end without it"), status
    assert len(status["firmware_exits"]) == 1 and "firmware-2" in status["firmware_exits"][0]
    summary = json.loads((run / "sim-summary.json").read_text())
    assert summary["reason"] == "end of scenario" and summary["time_usec"] == 20_000_000
    assert (run / "truth.npz").exists()  # the simulator ended cleanly and kept its record


def test_a_simulator_stalled_past_the_firmwares_idle_exit_loses_no_vehicle(procs, tmp_path):
    """SIGSTOP the simulator for longer than a firmware's default idle exit (5 s), as a loaded
    machine once starved it for 5.5 s: two firmwares quit ("no simulator state for 5 s") and
    the flight went on with their commands held. Under `formation fly` a firmware waits for its
    simulator as long as it runs (PX4's lockstep SITL does the same), so the flight completes
    with every tick answered and no vehicle timed out."""
    run = tmp_path / "stalled"
    fly = _start_flight(procs, run, watch_sysid=1, duration_s=8.0)
    sim = wait_for(lambda: _pids_of(run, lambda cmd: b"sim" in cmd and b"--ports-file" in cmd),
                   10, what="the simulator's process")[0]
    os.kill(sim, signal.SIGSTOP)
    try:
        time.sleep(6.5)
    finally:
        os.kill(sim, signal.SIGCONT)
    rc = fly.wait(120)
    assert rc == 0, fly.stderr()
    status = json.loads((run / "status.json").read_text())
    assert status["status"] == "complete", status
    summary = json.loads((run / "sim-summary.json").read_text())
    for sysid, v in summary["counters"]["vehicles"].items():
        assert v["timeouts"] == 0, (sysid, v)
        assert v["answers"] >= summary["ticks"], (sysid, v["answers"], summary["ticks"])
    _assert_nothing_left_running(run)
