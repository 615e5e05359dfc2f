"""`formation replay` on logs it did not write or that are damaged: read what can be read, replay
what can be replayed, then one line naming the byte offset and the reason; never a traceback.
And the run folder every replay leaves (replay.json, table.txt, outputs.npz, outputs.png,
status.json): consistent with the log, complete or marked incomplete; none for refused input."""
from __future__ import annotations

import json
import re
import socket
import struct
import time
from pathlib import Path

import numpy as np
import pytest

from hil_tests.support.processes import formation_cmd, run_formation

pytestmark = pytest.mark.timeout(300)



def record_offsets(data: bytes) -> list[int]:
    """Byte offsets of the records of a clean tlog (8-byte time + one MAVLink 1/2 frame), walked
    independently of the project's reader."""
    out, o = [], 0
    while o + 8 < len(data):
        magic = data[o + 8]
        if magic == 0xFD:
            plen, incompat = data[o + 9], data[o + 10]
            flen = 10 + plen + 2 + (13 if incompat & 1 else 0)
        elif magic == 0xFE:
            flen = 6 + data[o + 9] + 2
        else:
            raise AssertionError(f"not a clean tlog at {o}")
        out.append(o)
        o += 8 + flen
    return out


def run_folder_of(cp) -> Path:
    """The run folder a replay printed as its last stdout line."""
    last = cp.stdout.strip().splitlines()[-1]
    assert last.startswith("run folder: "), cp.stdout
    return Path(last[len("run folder: "):])


def logged_actuators(log_path: Path, sysid: int) -> tuple[np.ndarray, np.ndarray]:
    """(time_usec, controls[:, :7]) of the HIL_ACTUATOR_CONTROLS vehicle `sysid`'s firmware sent
    (the surfaces, throttle, φ_c, γ_c and the kinematic airspeed command), read from the log with
    pymavlink's own decoding, independently of the replay."""
    from tools.flight.replay import SIM_COMPID, read_log

    rows = [(m.time_usec, list(m.controls[:7])) for _, m in read_log(log_path).entries
            if m.get_msgId() == 93 and m.get_srcSystem() == sysid
            and m.get_srcComponent() != SIM_COMPID]
    return (np.array([t for t, _ in rows], dtype=np.int64),
            np.array([c for _, c in rows], dtype=np.float64).reshape(len(rows), 7))


def one_line_error(cp) -> str:
    assert "Traceback" not in cp.stderr, cp.stderr
    lines = [ln for ln in cp.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1, cp.stderr
    return lines[0]


@pytest.fixture(scope="module")
def flown(tmp_path_factory) -> Path:
    """A real one-second flight (three JSBSim UAVs in lockstep): its folder."""
    from tools.flight.fly import fly_scenario

    run = tmp_path_factory.mktemp("replay") / "run"
    res = fly_scenario("jsbsim-b", "proposed", run, overrides={"scenario.duration_s": 1.0},
                       progress=False, analyse=False)
    assert res.ok, res.reason
    return run


def test_foreign_log_is_read_to_the_end(foreign_tlog) -> None:
    from tools.flight.replay import read_log

    log = read_log(foreign_tlog)
    data = foreign_tlog.read_bytes()
    assert log.records == len(record_offsets(data))
    assert log.error_line() is None and log.stop_reason is None
    assert log.decoded + sum(log.undecoded.values()) == log.records
    assert log.undecoded  # ardupilotmega messages: counted, not failed on
    assert log.vehicles == {}


def test_foreign_log_has_nothing_to_reexecute_and_says_so(foreign_tlog) -> None:
    cp = run_formation(["replay", str(foreign_tlog)], timeout_s=120)
    assert cp.returncode == 2
    line = one_line_error(cp)
    assert "holds no simulator-to-firmware messages of this project's vehicles" in line


def test_playback_of_the_foreign_log_keeps_its_spacing(procs, tmp_path, foreign_tlog) -> None:
    from tools.flight.replay import read_log

    speed, span_s = 4.0, 8.0
    log = read_log(foreign_tlog)
    frames = list(log.all_frames())
    t0 = frames[0][0]
    expected = [(ts - t0) * 1e-6 / speed for ts, _, _ in frames if (ts - t0) * 1e-6 <= span_s]
    wire = [f for ts, f, _ in frames if (ts - t0) * 1e-6 <= span_s]
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as rx:
        rx.bind(("127.0.0.1", 0))
        rx.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 22)
        rx.settimeout(0.2)
        port = rx.getsockname()[1]
        p = procs.start(formation_cmd("replay", str(foreign_tlog), "--to",
                                      f"udpout:127.0.0.1:{port}", "--speed", str(speed),
                                      "--seconds", str(span_s), "--out", str(tmp_path)),
                        name="playback")
        got: list[tuple[float, bytes]] = []
        deadline = time.monotonic() + 120
        quiet = 0
        while time.monotonic() < deadline and quiet < 3:
            try:
                data = rx.recv(65536)
            except socket.timeout:
                quiet = quiet + 1 if p.poll() is not None else 0  # done, and nothing in flight
                continue
            got.append((time.monotonic(), data))  # the arrival time, after recv returned
    assert p.wait(10) == 0, p.stderr()
    # Each frame leaves in its own datagram, unchanged, in order.
    assert [d for _, d in got] == wire
    arrivals = [t - got[0][0] for t, _ in got]
    lateness = sorted(abs(a - e) for a, e in zip(arrivals, expected))
    assert lateness[len(lateness) // 2] < 0.005  # median: the spacing is kept
    assert lateness[int(0.95 * len(lateness))] < 0.05
    assert abs(arrivals[-1] - expected[-1]) < 0.1


def test_truncated_log_replays_its_part_then_names_the_offset(flown, tmp_path) -> None:
    src = (flown / "firmware1_sim.tlog").read_bytes()
    offs = record_offsets(src)
    cut_record = offs[len(offs) * 2 // 3]
    bad = tmp_path / "truncated.tlog"
    bad.write_bytes(src[:cut_record + 11])  # the timestamp and 3 bytes of the frame
    out = tmp_path / "r"
    cp = run_formation(["replay", str(bad), "--scenario", str(flown / "scenario.toml"),
                        "--no-progress", "--run-dir", str(out)], timeout_s=120)
    assert cp.returncode == 1
    line = one_line_error(cp)
    assert f"truncated record at byte {cut_record}" in line
    assert "reproduced exactly" in cp.stdout  # the part before the cut is still re-executed
    # The folder keeps what was replayed and says it is partial, and why.
    assert run_folder_of(cp) == out
    status = json.loads((out / "status.json").read_text())
    assert status["status"] == "incomplete"
    assert status["reason"] == line.removeprefix("formation replay: ")
    t_cut, c_cut = logged_actuators(bad, 1)
    t_full, _ = logged_actuators(flown / "firmware1_sim.tlog", 1)
    with np.load(out / "outputs.npz") as z:
        assert 0 < len(z["time_usec"]) == len(t_cut) < len(t_full)
        assert np.array_equal(z["time_usec"], t_cut) and np.array_equal(z["logged"], c_cut)
    doc = json.loads((out / "replay.json").read_text())
    assert doc["log_error"] == status["reason"] and doc["logged"] == len(t_cut)
    assert (out / "outputs.png").stat().st_size > 0


def test_log_corrupt_in_the_middle_is_replayed_around_the_damage(flown, tmp_path) -> None:
    src = bytearray((flown / "firmware1_sim.tlog").read_bytes())
    offs = record_offsets(bytes(src))
    # Start the damage on a state record (LOCAL_POSITION_NED_COV, id 64, the first of a state's
    # pair) past the middle, so the damage must cost at least that state.
    k = next(j for j in range(len(offs) // 2, len(offs))
             if src[offs[j] + 8] == 0xFD
             and int.from_bytes(src[offs[j] + 15:offs[j] + 18], "little") == 64)
    start = offs[k]
    src[start:start + 200] = b"\x55" * 200  # one stretch of garbage over a few records
    bad = tmp_path / "corrupt.tlog"
    bad.write_bytes(bytes(src))
    cp = run_formation(["replay", str(bad), "--scenario", str(flown / "scenario.toml"),
                        "--no-progress", "--out", str(tmp_path)], timeout_s=120)
    assert cp.returncode == 1
    line = one_line_error(cp)
    assert f"at byte {start}: corrupt" in line
    fed = int(cp.stdout.split("replay: ", 1)[1].split()[0])
    full = run_formation(["replay", str(flown / "firmware1_sim.tlog"), "--out", str(tmp_path)],
                         timeout_s=120)
    fed_full = int(full.stdout.split("replay: ", 1)[1].split()[0])
    assert fed_full - 10 < fed < fed_full  # read on after the damage, only its states lost


def test_log_of_another_vehicle(flown) -> None:
    cp = run_formation(["replay", str(flown / "firmware1_sim.tlog"), "--sysid", "2"],
                       timeout_s=60)
    assert cp.returncode == 2
    line = one_line_error(cp)
    assert "no simulator-to-firmware messages of vehicle 2" in line
    assert "log of vehicle 1" in line


@pytest.mark.parametrize("content, reason", [
    (b"this is a text file, not a telemetry log\n" * 20, "not a tlog: no MAVLink record at byte 0"),
    (b"", "empty file"),
    (struct.pack(">Q", 1) + b"\xfd\x09", "not a tlog"),
])
def test_not_a_tlog(tmp_path, content: bytes, reason: str) -> None:
    p = tmp_path / "x.tlog"
    p.write_bytes(content)
    cp = run_formation(["replay", str(p)], timeout_s=60)
    assert cp.returncode == 2
    assert reason in one_line_error(cp)


def test_missing_log_and_folder(tmp_path) -> None:
    cp = run_formation(["replay", str(tmp_path / "none.tlog")], timeout_s=60)
    assert cp.returncode == 2 and "cannot read tlog" in one_line_error(cp)
    cp = run_formation(["replay", str(tmp_path)], timeout_s=60)
    assert cp.returncode == 2 and "is a folder" in one_line_error(cp)


@pytest.mark.parametrize("param, says", [
    ("NO_SUCH=1", "unknown parameter 'NO_SUCH'"),
    ("FORM_K1=1e9", "FORM_K1: 1e+09 outside [1e-06, 1e+06]"),
    ("FW_NBR_TMO_MS=1.5", "FW_NBR_TMO_MS: expected an integer"),  # the store's INT32 check too
    ("SYSID_THISMAV=3", "SYSID_THISMAV is the logged vehicle's own"),
    ("controller.k1=-1", "field 'controller.k1'"),
    ("FORM_K1", "expected NAME=VALUE"),
])
def test_bad_param_is_one_line(flown, tmp_path, param: str, says: str) -> None:
    cp = run_formation(["replay", str(flown / "firmware1_sim.tlog"), "--param", param,
                        "--out", str(tmp_path / "runs")], timeout_s=60)
    assert cp.returncode == 2
    assert says in one_line_error(cp)
    assert not (tmp_path / "runs").exists()  # refused input leaves no run folder


def test_log_without_its_run_folder_needs_the_scenario(flown, tmp_path) -> None:
    import shutil

    lone = tmp_path / "lone.tlog"
    shutil.copy(flown / "firmware2_sim.tlog", lone)
    cp = run_formation(["replay", str(lone)], timeout_s=60)
    assert cp.returncode == 2 and "give --scenario" in one_line_error(cp)
    cp = run_formation(["replay", str(lone), "--scenario", str(flown / "scenario.toml"),
                        "--out", str(tmp_path)], timeout_s=120)
    assert cp.returncode == 0, cp.stderr
    assert "vehicle 2: all" in cp.stdout and "reproduced exactly" in cp.stdout


def _msgid(data: bytes, off: int) -> int | None:
    """The message id of the MAVLink 2 frame of the tlog record at `off` (None for MAVLink 1)."""
    if data[off + 8] != 0xFD:
        return None
    return int.from_bytes(data[off + 15:off + 18], "little")


def _re_answers(stdout: str) -> int:
    """The re-answer count of replay's summary line ("... (0 timer ticks, 2 re-answers) ...")."""
    m = re.search(r"(\d+) re-answers", stdout)
    assert m, stdout
    return int(m.group(1))


def test_replay_reproduces_a_retransmitted_state_and_its_re_answer(flown, tmp_path) -> None:
    """A lockstep flight under load has the simulator re-send a state whose answer was late; the
    firmware then re-sends its cached answer (NBR, SERVO_OUTPUT_RAW, HIL_ACTUATOR_CONTROLS).
    Splice exactly that into a real firmware-side log, after the answer of a mid-flight tick:
    re-execution must reproduce every actuator message, the re-answer included."""
    # The flown log may hold retransmits of its own (the simulator re-sends after 15 ms, which a
    # loaded machine reaches): count them first, so the splice is judged as exactly one more.
    cp = run_formation(["replay", str(flown / "firmware1_sim.tlog"), "--scenario",
                        str(flown / "scenario.toml"), "--out", str(tmp_path / "as_flown")],
                       timeout_s=120)
    assert cp.returncode == 0, cp.stdout + cp.stderr
    re_answers_as_flown = _re_answers(cp.stdout)
    src = (flown / "firmware1_sim.tlog").read_bytes()
    offs = record_offsets(src)
    ends = offs[1:] + [len(src)]
    ids = [_msgid(src, o) for o in offs]
    # The first state pair (LOCAL_POSITION_NED_COV 64, HIL_STATE_QUATERNION 115) past the middle,
    # and the firmware's answer to it: NBR (350), SERVO_OUTPUT_RAW (36), HIL_ACTUATOR_CONTROLS (93).
    k = next(j for j in range(len(offs) // 2, len(offs) - 1) if ids[j] == 64 and ids[j + 1] == 115)
    state = [k, k + 1]
    hac = next(j for j in range(k + 2, len(offs)) if ids[j] == 93)
    answer = [j for j in range(k + 2, hac + 1) if ids[j] in (350, 36, 93)]
    assert [ids[j] for j in answer][-2:] == [36, 93]

    def record(j: int, dt_us: int) -> bytes:
        ts = int.from_bytes(src[offs[j]:offs[j] + 8], "big") + dt_us
        return ts.to_bytes(8, "big") + src[offs[j] + 8:ends[j]]

    splice = b"".join(record(j, 100) for j in state) + b"".join(record(j, 150) for j in answer)
    spliced = src[:ends[hac]] + splice + src[ends[hac]:]
    log = tmp_path / "retransmit.tlog"
    log.write_bytes(spliced)
    cp = run_formation(["replay", str(log), "--scenario", str(flown / "scenario.toml"),
                        "--out", str(tmp_path)], timeout_s=120)
    assert "Traceback" not in cp.stderr, cp.stderr
    assert cp.returncode == 0, cp.stdout + cp.stderr
    assert "reproduced exactly" in cp.stdout
    assert _re_answers(cp.stdout) == re_answers_as_flown + 1


# ----------------------------------------------------------------------------------------------
# the progress bar (stderr only) and --no-progress
# ----------------------------------------------------------------------------------------------

def _without_wall_times(stdout: str) -> str:
    """stdout with the wall-clock and CPU figures and the run folder (which differ between any
    two runs) masked."""
    import re

    out = re.sub(r"in \d+\.\d+ s", "in _ s", stdout)
    out = re.sub(r"real-time factor \d+\.\d+×", "real-time factor _×", out)
    out = re.sub(r"\(\d+\.\d+ s CPU, \d+ µs per state\)", "(_ s CPU, _ µs per state)", out)
    out = re.sub(r"(?m)^run folder: .*$", "run folder: _", out)
    return re.sub(r"worst lateness \d+\.\d+ ms", "worst lateness _ ms", out)


def test_replay_has_a_no_progress_option() -> None:
    from hil_tests.faults.test_hil_bad_input import _has_option, _subparser

    assert _has_option(_subparser("replay"), "--no-progress")


def test_reexecution_progress_bar_is_on_stderr_only(flown, tmp_path) -> None:
    log = str(flown / "firmware1_sim.tlog")
    with_bar = run_formation(["replay", log, "--out", str(tmp_path)], timeout_s=120)
    without = run_formation(["replay", log, "--no-progress", "--out", str(tmp_path)],
                            timeout_s=120)
    assert with_bar.returncode == 0 and without.returncode == 0, with_bar.stderr + without.stderr
    assert "Traceback" not in with_bar.stderr
    assert "replay vehicle 1:" in with_bar.stderr and "%|" in with_bar.stderr, with_bar.stderr
    assert without.stderr == ""  # no bar, nothing else either
    assert "reproduced exactly" in without.stdout
    assert _without_wall_times(with_bar.stdout) == _without_wall_times(without.stdout)


def test_playback_progress_bar_is_on_stderr_only(flown, tmp_path) -> None:
    log = str(flown / "firmware1_sim.tlog")
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as rx:  # bound, so sends are accepted
        rx.bind(("127.0.0.1", 0))
        url = f"udpout:127.0.0.1:{rx.getsockname()[1]}"
        runs = [run_formation(["replay", log, "--to", url, "--speed", "8", "--out",
                               str(tmp_path), *extra], timeout_s=60)
                for extra in ([], ["--no-progress"])]
    with_bar, without = runs
    assert with_bar.returncode == 0 and without.returncode == 0, with_bar.stderr + without.stderr
    assert "playback 8x:" in with_bar.stderr and "%|" in with_bar.stderr, with_bar.stderr
    assert without.stderr == ""
    assert "formation replay: sent" in without.stdout
    assert _without_wall_times(with_bar.stdout) == _without_wall_times(without.stdout)
    # Each playback left its own folder, complete, with what it printed and sent.
    folders = {run_folder_of(cp) for cp in runs}
    assert len(folders) == 2 and all(f.parent == tmp_path for f in folders)
    for cp in runs:
        folder = run_folder_of(cp)
        assert json.loads((folder / "status.json").read_text())["status"] == "complete"
        sent = int(cp.stdout.split("sent ", 1)[1].split()[0])
        assert json.loads((folder / "replay.json").read_text())["playback"]["sent"] == sent
        assert (folder / "table.txt").read_text() == cp.stdout.split("run folder:")[0]
        assert not (folder / "outputs.npz").exists()  # a playback re-executes nothing


def test_progress_callbacks_count_the_whole_log(flown) -> None:
    from tools.flight.replay import find_scenario, playback, read_log, reexecute

    log = read_log(flown / "firmware1_sim.tlog")
    calls: list[tuple[int, int]] = []
    rep = reexecute(log, 1, find_scenario(log.path, None),
                    progress=lambda d, t: calls.append((d, t)), progress_every=100)
    assert rep.exact
    assert calls[-1] == (len(log.entries), len(log.entries))
    assert len(calls) >= len(log.entries) // 100  # called along the way, not only at the end
    assert [d for d, _ in calls] == sorted(d for d, _ in calls)
    # Playback of the log up to its middle frame, at 1x: the total is what --seconds lets
    # through. (A span taken from the frames, not fixed: a fixed 0.5 s was the whole log once the
    # compiled core flew this 1 s flight faster than real time; and half the log's wall-clock
    # span held only its first 10 frames when a loaded machine started the simulator late: the
    # firmware's start-up frames, then a gap.)
    t0 = log.entries[0][0]
    frames = list(log.all_frames())
    half_s = (frames[len(frames) // 2][0] - t0) * 1e-6
    quarter_s = (frames[len(frames) // 4][0] - t0) * 1e-6
    n_half = sum(1 for ts, _, _ in frames if (ts - t0) * 1e-6 <= half_s)
    seen: list[tuple[int, int]] = []
    # a progress period inside the span of the window's second half of frames (the flight's,
    # whatever start-up gap comes before them): the frames sent in it cross it several times
    every_s = min(0.02, (half_s - quarter_s) / 4)
    assert every_s > 0
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as rx:
        rx.bind(("127.0.0.1", 0))
        res = playback(log, f"udpout:127.0.0.1:{rx.getsockname()[1]}", 1.0, max_s=half_s,
                       progress=lambda d, t: seen.append((d, t)), progress_every_s=every_s)
    assert res.sent == n_half < len(frames)
    assert seen[0] == (0, n_half) and seen[-1] == (n_half, n_half)
    assert len(seen) > 2  # moved while it played (half_s of wall time, every every_s)


def test_scenario_is_refused_for_a_playback(flown) -> None:
    cp = run_formation(["replay", str(flown / "firmware1_sim.tlog"), "--to", "udpout:127.0.0.1:9",
                        "--scenario", str(flown / "scenario.toml")], timeout_s=60)
    assert cp.returncode == 2
    assert "--scenario is for re-execution" in one_line_error(cp)


# ----------------------------------------------------------------------------------------------
# the run folder
# ----------------------------------------------------------------------------------------------

def test_reexecution_run_folder_holds_the_logged_and_new_outputs(flown, tmp_path) -> None:
    import re

    log = flown / "firmware1_sim.tlog"
    cp = run_formation(["replay", str(log), "--no-progress", "--out", str(tmp_path / "runs"),
                        "--json", str(tmp_path / "r.json")], timeout_s=120)
    assert cp.returncode == 0, cp.stdout + cp.stderr
    folder = run_folder_of(cp)
    assert folder.parent == tmp_path / "runs"
    assert re.fullmatch(r"\d{8}-\d{6}-replay-firmware1_sim", folder.name), folder.name
    status = json.loads((folder / "status.json").read_text())
    assert status["status"] == "complete" and status["reason"] is None
    assert status["mode"] == "re-execution" and status["sysid"] == 1 and status["exact"] is True
    doc = json.loads((folder / "replay.json").read_text())
    assert (tmp_path / "r.json").read_bytes() == (folder / "replay.json").read_bytes()
    assert doc["exact"] and doc["verdict"] in cp.stdout
    # the replay's speed: the states' span over the wall time, printed and in replay.json
    t_states = [t for t in logged_actuators(log, 1)[0]]
    assert doc["flown_s"] == pytest.approx((t_states[-1] - t_states[0]) / 1e6, abs=0.01)
    # both figures are rounded to 3 decimals (wall_s to 1 ms): on a fast machine this replay
    # takes ~40 ms, where 0.5 ms of rounding is 1 % of the factor, so the check is the interval
    # the rounding leaves, not a relative tolerance
    w, f = doc["wall_s"], doc["flown_s"]
    assert w > 0.0005
    assert f / (w + 0.0005) - 0.0005 <= doc["real_time_factor"] <= f / (w - 0.0005) + 0.0005
    assert f"real-time factor {doc['real_time_factor']:.1f}×" in cp.stdout
    # and its CPU, which the machine's load does not change as it does the factor
    assert 0 < doc["cpu_s"] <= doc["wall_s"] * 1.05 + 0.01
    per_state_us = doc["cpu_s"] / doc["states_fed"] * 1e6
    rounding_us = 0.0005 / doc["states_fed"] * 1e6 + 0.05  # cpu_s to 1 ms, the figure to 0.1
    assert doc["cpu_us_per_state"] == pytest.approx(per_state_us, abs=rounding_us)
    printed = re.search(r"\(([\d.]+) s CPU, (\d+) µs per state\)", cp.stdout)
    assert printed, cp.stdout
    assert float(printed[1]) == pytest.approx(doc["cpu_s"], abs=0.006)
    assert float(printed[2]) == pytest.approx(doc["cpu_us_per_state"], abs=0.6)
    table = (folder / "table.txt").read_text()
    assert table.startswith(cp.stdout.split("run folder:")[0])  # what was printed, then
    assert "logged mean" in table and "IAE" in table  # the comparison
    t_log, c_log = logged_actuators(log, 1)
    with np.load(folder / "outputs.npz") as z:
        assert list(z["channels"]) == ["aileron", "elevator", "throttle", "rudder", "phi_c_rad",
                                       "gamma_c_rad", "airspeed_c_m_s"]
        assert len(t_log) == doc["logged"] > 0
        assert np.array_equal(z["time_usec"], t_log) and np.array_equal(z["logged"], c_log)
        # No parameter changed: the re-executed series is the logged one, to the bit.
        n = len(t_log)
        assert np.array_equal(z["replayed_time_usec"][:n], t_log)
        assert np.array_equal(z["replayed"][:n], z["logged"])
        assert np.array_equal(z["replayed_pwm"][:n], z["logged_pwm"])
    for d in doc["output_differences"].values():
        assert d["max_abs"] == 0.0 and d["logged_mean"] == d["new_mean"]
    assert (folder / "outputs.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_changed_parameter_run_folder_shows_the_new_outputs(flown, tmp_path) -> None:
    log = flown / "firmware1_sim.tlog"
    out = tmp_path / "k2"
    cp = run_formation(["replay", str(log), "--no-progress", "--param", "FORM_K2=0.5",
                        "--run-dir", str(out)], timeout_s=120)
    assert cp.returncode == 0, cp.stdout + cp.stderr
    assert run_folder_of(cp) == out
    assert json.loads((out / "status.json").read_text())["overrides"] == {"controller.k2": 0.5}
    doc = json.loads((out / "replay.json").read_text())
    t_log, c_log = logged_actuators(log, 1)
    with np.load(out / "outputs.npz") as z:
        assert np.array_equal(z["time_usec"], t_log) and np.array_equal(z["logged"], c_log)
        n = min(len(z["time_usec"]), len(z["replayed_time_usec"]))
        same = z["replayed_time_usec"][:n] == z["time_usec"][:n]
        new, old = z["replayed"][:n][same], z["logged"][:n][same]
    assert len(new) > 0 and not np.array_equal(new, old)  # the change changed the outputs
    # The figures printed and kept agree with the arrays.
    for k, name in enumerate(["aileron", "elevator", "throttle", "rudder"]):
        d = doc["output_differences"][name]
        assert d["n"] == len(new)
        assert d["max_abs"] == pytest.approx(float(np.max(np.abs(new[:, k] - old[:, k]))))
        assert d["new_mean"] == pytest.approx(float(np.mean(new[:, k])))
        assert d["logged_mean"] == pytest.approx(float(np.mean(old[:, k])))
    table = (out / "table.txt").read_text()
    assert "controller.k2=0.5" in table and "new mean" in table and "new mean" in cp.stdout


@pytest.mark.parametrize("option, says", [
    ("--out", "cannot create a run folder under"),
    ("--run-dir", "cannot create the run folder"),
])
def test_bad_run_folder_is_one_line(flown, tmp_path, option: str, says: str) -> None:
    a_file = tmp_path / "a-file"
    a_file.write_text("not a folder\n")
    for where in (a_file, a_file / "below"):
        cp = run_formation(["replay", str(flown / "firmware1_sim.tlog"), "--no-progress",
                            option, str(where)], timeout_s=60)
        assert cp.returncode == 2, cp.stdout + cp.stderr
        line = one_line_error(cp)
        assert says in line and str(a_file) in line, line


def test_unwritable_json_path_is_one_line(flown, tmp_path) -> None:
    cp = run_formation(["replay", str(flown / "firmware1_sim.tlog"), "--no-progress", "--out",
                        str(tmp_path / "runs"), "--json", str(tmp_path / "no" / "such" / "r.json")],
                       timeout_s=120)
    assert cp.returncode == 2
    assert "--json" in one_line_error(cp) and "cannot write" in one_line_error(cp)


@pytest.mark.parametrize("exc, reason", [
    (KeyboardInterrupt(), "interrupted"),
    (RuntimeError("the replay broke\nsecond line"), "the replay broke"),
])
def test_run_status_marks_a_run_that_raised_incomplete(tmp_path, exc, reason: str) -> None:
    """The status every replay and timing folder keeps: an error or Ctrl-C part way through
    leaves `incomplete` with the reason's first line, and the error goes on."""
    from tools.flight.runfolder import RunFolder, RunStatus

    folder = RunFolder.open(None, "replay-x", tmp_path)
    with pytest.raises(type(exc)):
        with RunStatus(folder, command="replay"):
            assert json.loads(folder.file("status.json").read_text())["status"] == "running"
            raise exc
    status = json.loads(folder.file("status.json").read_text())
    assert status["status"] == "incomplete" and status["reason"] == reason
    assert status["command"] == "replay" and "ended_utc" in status


@pytest.mark.parametrize("enabled", [True, False])
def test_reading_a_log_leaves_the_collector_as_it_found_it(foreign_tlog, enabled) -> None:
    """read_log pauses the cyclic collector while it builds the log's messages (a growing list
    of 10⁵–10⁶ live objects that each collection would walk) and leaves it as it was."""
    import gc

    from tools.flight.replay import read_log

    was = gc.isenabled()
    try:
        (gc.enable if enabled else gc.disable)()
        log = read_log(foreign_tlog)
        assert gc.isenabled() == enabled and log.records > 0
    finally:
        (gc.enable if was else gc.disable)()


def test_inputs_logged_with_one_stamp_are_fed_as_their_datagram(flown, monkeypatch) -> None:
    """The compiled receive path logs a datagram's per-tick frames with one stamp: the replay
    feeds each such run of inputs as that one datagram (through the same compiled path), and a
    log whose frames were stamped one by one is fed frame by frame. Exact both ways."""
    from mavlink_bridge.link import Link
    from tools.flight import replay as rp

    log = rp.read_log(flown / "firmware1_sim.tlog")
    sysid = 1
    inputs = [(ts, m) for ts, m in log.entries
              if not (m.get_srcSystem() == sysid and m.get_srcComponent() != rp.SIM_COMPID)]
    runs = 1 + sum(1 for (a, _), (b, _) in zip(inputs, inputs[1:]) if a != b)
    assert runs < len(inputs) // 2  # the flight's log: state and NBR frames share stamps
    fed: list = []
    feed = Link.feed
    monkeypatch.setattr(Link, "feed", lambda self, data, handler=None: fed.append(data)
                        or feed(self, data, handler))
    rep = rp.reexecute(log, sysid, rp.find_scenario(log.path, None))
    assert rep.exact and rep.states_fed > 0
    grouped = len(fed)
    assert 0 < grouped <= runs
    # the same log with every record stamped apart: no datagram is rebuilt, the same outputs
    apart = rp.LogContents(**{**log.__dict__, "entries": [(ts + k, m) for k, (ts, m)
                                                         in enumerate(log.entries)]})
    fed.clear()
    rep2 = rp.reexecute(apart, sysid, rp.find_scenario(log.path, None))
    assert rep2.exact and not fed and rep2.replayed == rep.replayed
