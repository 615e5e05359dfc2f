"""`formation fly` when a firmware dies: one vehicle out, not the whole flight.

What is proved, over real processes (`fly_scenario`, as the command runs it):
- a firmware killed once the flight has begun takes its vehicle out and no more: the simulator
  flies that vehicle on `sitl.on_timeout` and the flight runs to the scenario's end; the result
  is "incomplete" with a reason that names the firmware and how it died, status.json keeps it in
  `firmware_exits`, the other two UAVs have their own Table III to the end, and no process is left;
- a firmware that dies before the flight began (the simulator still waiting for its HEARTBEAT)
  still ends the flight at once with its exit in the reason, instead of leaving the simulator to
  wait out its connect timeout.
"""
from __future__ import annotations

import json
import os
import signal
import sys
import threading
import time
from pathlib import Path

import pytest

import tools.flight.fly as fly_mod

KILL_AFTER_WALL_S = 0.5  # after the simulator heard every firmware: well inside the flight
DURATION_S = 20.0


def _firmware_pid(folder: Path, sysid: int) -> int | None:
    """The pid of the firmware process of vehicle `sysid` flying into `folder` (from /proc)."""
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            argv = (entry / "cmdline").read_bytes().split(b"\0")
        except OSError:
            continue
        words = [a.decode("utf-8", "replace") for a in argv]
        if ("firmware" in words and "--sysid" in words
                and words[words.index("--sysid") + 1] == str(sysid)
                and any(str(folder) in w for w in words)):
            return int(entry.name)
    return None


def _kill_when_flying(folder: Path, sysid: int, done: dict, deadline_s: float = 120.0) -> None:
    t_end = time.monotonic() + deadline_s
    while time.monotonic() < t_end and not (folder / fly_mod.STARTED_FILE).exists():
        time.sleep(0.01)
    time.sleep(KILL_AFTER_WALL_S)
    pid = _firmware_pid(folder, sysid)
    if pid is not None:
        os.kill(pid, signal.SIGKILL)
        done["pid"] = pid


@pytest.mark.timeout(300)
def test_a_firmware_killed_mid_flight_takes_its_vehicle_out_not_the_flight(tmp_path, procs):
    folder = tmp_path / "run"
    folder.mkdir()
    killed: dict = {}
    killer = threading.Thread(target=_kill_when_flying, args=(folder, 2, killed), daemon=True)
    killer.start()
    res = fly_mod.fly_scenario("paper-b", "backstepping", folder, progress=False,
                               overrides={"scenario.duration_s": DURATION_S})
    killer.join(timeout=10)
    assert "pid" in killed, "the test found no firmware of vehicle 2 to kill"

    assert res.status == "incomplete"
    assert res.reason.startswith(f"firmware-2 (pid {killed['pid']}) was killed by SIGKILL "
                                 "(signal 9) during the flight"), res.reason
    assert res.reason.endswith("the flight went on to its end without it"), res.reason
    assert len(res.firmware_exits) == 1
    status = json.loads((folder / "status.json").read_text())
    assert status["firmware_exits"] == res.firmware_exits
    assert status["status"] == "incomplete"

    # The simulator flew the scenario to its end, vehicle 2 on its timeout action.
    summary = json.loads((folder / "sim-summary.json").read_text())
    assert (summary["status"], summary["reason"]) == (0, "end of scenario"), summary["reason"]
    assert summary["time_usec"] == int(DURATION_S * 1e6)
    assert summary["counters"]["vehicles"]["2"]["timeouts"] == 1
    # UAVs 1 and 3 flew on: their own θ is known to the end; UAV 2's and the fleet's table end
    # at the kill.
    own = json.loads((folder / "metrics.json").read_text())["_runs"]["backstepping"]["own_ticks"]
    last_s = DURATION_S - 0.002
    assert own["1"]["until_s"] >= last_s - 1e-9 and own["3"]["until_s"] >= last_s - 1e-9, own
    assert own["2"]["until_s"] < last_s - 1.0, own
    assert res.table_until_s == own["2"]["until_s"]
    assert res.own_metrics is not None and {"1", "3"} <= set(map(str, res.own_metrics))
    assert not [p for p in (_firmware_pid(folder, s) for s in (1, 2, 3)) if p is not None]


@pytest.mark.timeout(120)
def test_a_firmware_dead_before_the_flight_began_ends_it_at_once(tmp_path, procs, monkeypatch):
    real_argv = fly_mod.firmware_argv

    def argv(sysids, *rest, **kw):
        if tuple(sysids) == (2,):  # vehicle 2's firmware fails at its start, before a heartbeat
            return [sys.executable, "-c", "import sys; print('bad start'); sys.exit(3)"]
        return real_argv(sysids, *rest, **kw)

    monkeypatch.setattr(fly_mod, "firmware_argv", argv)
    folder = tmp_path / "run"
    t0 = time.monotonic()
    res = fly_mod.fly_scenario("paper-b", "backstepping", folder, progress=False,
                               overrides={"scenario.duration_s": 5.0}, ready_timeout_s=60.0)
    wall_s = time.monotonic() - t0
    assert res.status == "incomplete"
    assert "firmware-2 (pid" in res.reason and "exited with status 3" in res.reason, res.reason
    assert "bad start" in res.reason
    assert res.firmware_exits == []
    assert wall_s < 30.0, f"the flight waited {wall_s:.1f} s for a firmware that had died"


@pytest.mark.timeout(300)
def test_a_firmware_that_ends_on_its_own_mid_flight_is_a_death_too(tmp_path, procs, monkeypatch):
    # Vehicle 2's firmware is given a duration of its own (--duration-s 4) and exits with status
    # 0 after it, as a firmware may end for reasons of its own: the simulator still flies, so its
    # vehicle stopped answering. Before, status 0 went unreported and the flight said complete.
    real_argv = fly_mod.firmware_argv

    def argv(sysids, *rest, **kw):
        cmd = real_argv(sysids, *rest, **kw)
        return cmd + ["--duration-s", "4"] if tuple(sysids) == (2,) else cmd

    monkeypatch.setattr(fly_mod, "firmware_argv", argv)
    folder = tmp_path / "run"
    res = fly_mod.fly_scenario("paper-b", "backstepping", folder, progress=False,
                               overrides={"scenario.duration_s": 10.0})
    assert res.status == "incomplete"
    assert res.reason.startswith("firmware-2 (pid") and "exited with status 0 during the flight" \
        in res.reason, res.reason
    assert res.reason.endswith("the flight went on to its end without it"), res.reason
    summary = json.loads((folder / "sim-summary.json").read_text())
    assert (summary["status"], summary["reason"]) == (0, "end of scenario"), summary["reason"]
    assert summary["counters"]["vehicles"]["2"]["timeouts"] == 1
    assert len(res.firmware_exits) == 1


@pytest.mark.timeout(120)
def test_a_firmware_that_exits_0_before_the_flight_ends_it_at_once(tmp_path, procs, monkeypatch):
    real_argv = fly_mod.firmware_argv

    def argv(sysids, *rest, **kw):
        if tuple(sysids) == (2,):
            return [sys.executable, "-c", "print('nothing to fly')"]
        return real_argv(sysids, *rest, **kw)

    monkeypatch.setattr(fly_mod, "firmware_argv", argv)
    t0 = time.monotonic()
    res = fly_mod.fly_scenario("paper-b", "backstepping", tmp_path / "run", progress=False,
                               overrides={"scenario.duration_s": 5.0}, ready_timeout_s=60.0)
    wall_s = time.monotonic() - t0
    assert res.status == "incomplete"
    assert "firmware-2 (pid" in res.reason and "exited with status 0" in res.reason, res.reason
    assert "nothing to fly" in res.reason
    assert wall_s < 30.0, f"the flight waited {wall_s:.1f} s for a firmware that had ended"
