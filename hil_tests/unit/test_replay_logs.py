"""`formation replay` on logs it did not write or that are damaged: read what can be read, replay
what can be replayed, then one line naming the byte offset and the reason; never a traceback."""
from __future__ import annotations

import socket
import struct
import time
from pathlib import Path

import pytest

from hil_tests.conftest import formation_cmd, run_formation

pytestmark = pytest.mark.timeout(300)

FOREIGN = Path("/work/shared/logs/ardupilot-pixhawk-2018-09-25.tlog")
needs_foreign = pytest.mark.skipif(not FOREIGN.exists(), reason="the ArduPilot log is not here")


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


def one_line_error(cp) -> str:
    assert "Traceback" not in cp.stderr, cp.stderr
    lines = [ln for ln in cp.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1, cp.stderr
    return lines[0]


@pytest.fixture(scope="module")
def flown(tmp_path_factory) -> Path:
    """A real one-second flight (three JSBSim UAVs in lockstep): its folder."""
    from tools.fly import fly_scenario

    run = tmp_path_factory.mktemp("replay") / "run"
    res = fly_scenario("jsbsim-b", "proposed", run, overrides={"scenario.duration_s": 1.0},
                       progress=False, analyse=False)
    assert res.ok, res.reason
    return run


@needs_foreign
def test_foreign_log_is_read_to_the_end() -> None:
    from tools.replay import read_log

    log = read_log(FOREIGN)
    data = FOREIGN.read_bytes()
    assert log.records == len(record_offsets(data))
    assert log.error_line() is None and log.stop_reason is None
    assert log.decoded + sum(log.undecoded.values()) == log.records
    assert log.undecoded  # ardupilotmega messages: counted, not failed on
    assert log.vehicles == {}


@needs_foreign
def test_foreign_log_has_nothing_to_reexecute_and_says_so() -> None:
    cp = run_formation(["replay", str(FOREIGN)], timeout_s=120)
    assert cp.returncode == 2
    line = one_line_error(cp)
    assert "holds no simulator-to-firmware messages of this project's vehicles" in line


@needs_foreign
def test_playback_of_the_foreign_log_keeps_its_spacing(procs) -> None:
    from tools.replay import read_log

    speed, span_s = 4.0, 8.0
    log = read_log(FOREIGN)
    frames = list(log.all_frames())
    t0 = frames[0][0]
    expected = [(ts - t0) * 1e-6 / speed for ts, _, _ in frames if (ts - t0) * 1e-6 <= span_s]
    wire = [f for ts, f, _ in frames if (ts - t0) * 1e-6 <= span_s]
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as rx:
        rx.bind(("127.0.0.1", 0))
        rx.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 22)
        rx.settimeout(0.2)
        port = rx.getsockname()[1]
        p = procs.start(formation_cmd("replay", str(FOREIGN), "--to", f"udpout:127.0.0.1:{port}",
                                      "--speed", str(speed), "--seconds", str(span_s)),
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
    cp = run_formation(["replay", str(bad), "--scenario", str(flown / "scenario.toml"),
                        "--no-progress"], timeout_s=120)
    assert cp.returncode == 1
    line = one_line_error(cp)
    assert f"truncated record at byte {cut_record}" in line
    assert "reproduced exactly" in cp.stdout  # the part before the cut is still re-executed


def test_log_corrupt_in_the_middle_is_replayed_around_the_damage(flown, tmp_path) -> None:
    src = bytearray((flown / "firmware1_sim.tlog").read_bytes())
    offs = record_offsets(bytes(src))
    # Start the damage on a state record (LOCAL_POSITION_NED_COV, id 64, the first of a state's
    # pair) past the middle, so the damage must cost at least that state.
    k = next(j for j in range(len(offs) // 2, len(offs))
             if src[offs[j] + 8] == 0xFD and int.from_bytes(src[offs[j] + 15:offs[j] + 18], "little") == 64)
    start = offs[k]
    src[start:start + 200] = b"\x55" * 200  # one stretch of garbage over a few records
    bad = tmp_path / "corrupt.tlog"
    bad.write_bytes(bytes(src))
    cp = run_formation(["replay", str(bad), "--scenario", str(flown / "scenario.toml"),
                        "--no-progress"], timeout_s=120)
    assert cp.returncode == 1
    line = one_line_error(cp)
    assert f"at byte {start}: corrupt" in line
    fed = int(cp.stdout.split("replay: ", 1)[1].split()[0])
    full = run_formation(["replay", str(flown / "firmware1_sim.tlog")], timeout_s=120)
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
    ("FORM_K1=1e9", "FORM_K1 must be within"),
    ("controller.k1=-1", "field 'controller.k1'"),
    ("FORM_K1", "expected NAME=VALUE"),
])
def test_bad_param_is_one_line(flown, param: str, says: str) -> None:
    cp = run_formation(["replay", str(flown / "firmware1_sim.tlog"), "--param", param],
                       timeout_s=60)
    assert cp.returncode == 2
    assert says in one_line_error(cp)


def test_log_without_its_run_folder_needs_the_scenario(flown, tmp_path) -> None:
    import shutil

    lone = tmp_path / "lone.tlog"
    shutil.copy(flown / "firmware2_sim.tlog", lone)
    cp = run_formation(["replay", str(lone)], timeout_s=60)
    assert cp.returncode == 2 and "give --scenario" in one_line_error(cp)
    cp = run_formation(["replay", str(lone), "--scenario", str(flown / "scenario.toml")],
                       timeout_s=120)
    assert cp.returncode == 0, cp.stderr
    assert "vehicle 2: all" in cp.stdout and "reproduced exactly" in cp.stdout


def _msgid(data: bytes, off: int) -> int | None:
    """The message id of the MAVLink 2 frame of the tlog record at `off` (None for MAVLink 1)."""
    if data[off + 8] != 0xFD:
        return None
    return int.from_bytes(data[off + 15:off + 18], "little")


def test_replay_reproduces_a_retransmitted_state_and_its_re_answer(flown, tmp_path) -> None:
    """A lockstep flight under load has the simulator re-send a state whose answer was late; the
    firmware then re-sends its cached answer (NBR, SERVO_OUTPUT_RAW, HIL_ACTUATOR_CONTROLS).
    Splice exactly that into a real firmware-side log, after the answer of a mid-flight tick:
    re-execution must reproduce every actuator message, the re-answer included."""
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
    cp = run_formation(["replay", str(log), "--scenario", str(flown / "scenario.toml")],
                       timeout_s=120)
    assert "Traceback" not in cp.stderr, cp.stderr
    assert cp.returncode == 0, cp.stdout + cp.stderr
    assert "reproduced exactly" in cp.stdout
    assert "1 re-answers" in cp.stdout


# ----------------------------------------------------------------------------------------------
# the progress bar (stderr only) and --no-progress
# ----------------------------------------------------------------------------------------------

def _without_wall_times(stdout: str) -> str:
    """stdout with the wall-clock figures (which differ between any two runs) masked."""
    import re

    out = re.sub(r"in \d+\.\d+ s", "in _ s", stdout)
    return re.sub(r"worst lateness \d+\.\d+ ms", "worst lateness _ ms", out)


def test_replay_has_a_no_progress_option() -> None:
    from hil_tests.faults.test_hil_bad_input import _has_option, _subparser

    assert _has_option(_subparser("replay"), "--no-progress")


def test_reexecution_progress_bar_is_on_stderr_only(flown) -> None:
    log = str(flown / "firmware1_sim.tlog")
    with_bar = run_formation(["replay", log], timeout_s=120)
    without = run_formation(["replay", log, "--no-progress"], timeout_s=120)
    assert with_bar.returncode == 0 and without.returncode == 0, with_bar.stderr + without.stderr
    assert "Traceback" not in with_bar.stderr
    assert "replay vehicle 1:" in with_bar.stderr and "%|" in with_bar.stderr, with_bar.stderr
    assert without.stderr == ""  # no bar, nothing else either
    assert "reproduced exactly" in without.stdout
    assert _without_wall_times(with_bar.stdout) == _without_wall_times(without.stdout)


def test_playback_progress_bar_is_on_stderr_only(flown) -> None:
    log = str(flown / "firmware1_sim.tlog")
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as rx:  # bound, so sends are accepted
        rx.bind(("127.0.0.1", 0))
        url = f"udpout:127.0.0.1:{rx.getsockname()[1]}"
        runs = [run_formation(["replay", log, "--to", url, "--speed", "8", *extra], timeout_s=60)
                for extra in ([], ["--no-progress"])]
    with_bar, without = runs
    assert with_bar.returncode == 0 and without.returncode == 0, with_bar.stderr + without.stderr
    assert "playback 8x:" in with_bar.stderr and "%|" in with_bar.stderr, with_bar.stderr
    assert without.stderr == ""
    assert "formation replay: sent" in without.stdout
    assert _without_wall_times(with_bar.stdout) == _without_wall_times(without.stdout)


def test_progress_callbacks_count_the_whole_log(flown) -> None:
    from tools.replay import find_scenario, playback, read_log, reexecute

    log = read_log(flown / "firmware1_sim.tlog")
    calls: list[tuple[int, int]] = []
    rep = reexecute(log, 1, find_scenario(log.path, None),
                    progress=lambda d, t: calls.append((d, t)), progress_every=100)
    assert rep.exact
    assert calls[-1] == (len(log.entries), len(log.entries))
    assert len(calls) >= len(log.entries) // 100  # called along the way, not only at the end
    assert [d for d, _ in calls] == sorted(d for d, _ in calls)
    # Playback of the first half second at 4x: the total is what --seconds lets through.
    t0 = log.entries[0][0]
    n_half = sum(1 for ts, _, _ in log.all_frames() if (ts - t0) * 1e-6 <= 0.5)
    seen: list[tuple[int, int]] = []
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as rx:
        rx.bind(("127.0.0.1", 0))
        res = playback(log, f"udpout:127.0.0.1:{rx.getsockname()[1]}", 4.0, max_s=0.5,
                       progress=lambda d, t: seen.append((d, t)), progress_every_s=0.02)
    assert res.sent == n_half < len(list(log.all_frames()))
    assert seen[0] == (0, n_half) and seen[-1] == (n_half, n_half)
    assert len(seen) > 2  # moved while it played (0.125 s of wall time, every 20 ms)


def test_scenario_is_refused_for_a_playback(flown) -> None:
    cp = run_formation(["replay", str(flown / "firmware1_sim.tlog"), "--to", "udpout:127.0.0.1:9",
                        "--scenario", str(flown / "scenario.toml")], timeout_s=60)
    assert cp.returncode == 2
    assert "--scenario is for re-execution" in one_line_error(cp)
