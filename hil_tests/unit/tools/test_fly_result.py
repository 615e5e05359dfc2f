"""`formation fly`'s verdict on what its analysis found (tools/flight/fly.py `_analyse_into`).

Found in a campaign (2026-12-17): the core's kernels were recompiling in every firmware process
(a core edit flushes numba's cache) for longer than the simulator's vehicle timeout, so no
firmware ever answered; the simulator flew all three on its timeout action to the end and the
flight was reported "complete", the campaign row "ok" with no Table III. A flight with no tick
of every vehicle's error known now ends "incomplete", saying which firmware never answered.
"""
from __future__ import annotations

from pathlib import Path

import tools.flight.fly as fly


def _doc(answers: dict[str, int], metrics) -> dict:
    return {"proposed": metrics,
            "_fly": {"vehicles": {s: {"simulator_link": {"answers": n}}
                                  for s, n in answers.items()}},
            "_shape": {"proposed": {"max_m": float("nan")}}}


def _result() -> fly.FlyResult:
    return fly.FlyResult(Path("run"), "complete", None, "jsbsim-b", "proposed")


def test_a_flight_no_firmware_answered_is_incomplete_and_says_which(monkeypatch):
    monkeypatch.setattr(fly, "analyse_run",
                        lambda folder, status_hint=None: _doc({"1": 0, "2": 0, "3": 5}, None))
    res = _result()
    fly._analyse_into(res, Path("run"), "proposed")
    assert res.status == "incomplete" and not res.ok
    assert res.reason == ("no Table III: the firmware of vehicle 1, 2 never answered the "
                          "simulator, which flew it on its timeout action (sitl.on_timeout)")


def test_no_metrics_without_a_silent_vehicle_is_incomplete_too(monkeypatch):
    monkeypatch.setattr(fly, "analyse_run",
                        lambda folder, status_hint=None: _doc({"1": 9, "2": 9}, None))
    res = _result()
    fly._analyse_into(res, Path("run"), "proposed")
    assert res.status == "incomplete"
    assert res.reason == "no Table III: no tick with every vehicle's error known"


def test_a_flight_with_table_iii_stays_complete(monkeypatch):
    metrics = {"1": {"x": {"iae": 1.0, "max_fluctuation": 0.1, "offset": 0.0}}}
    monkeypatch.setattr(fly, "analyse_run",
                        lambda folder, status_hint=None: _doc({"1": 60000}, metrics))
    res = _result()
    fly._analyse_into(res, Path("run"), "proposed")
    assert res.status == "complete" and res.reason is None and res.metrics == metrics


def test_an_incomplete_flight_keeps_its_own_reason(monkeypatch):
    monkeypatch.setattr(fly, "analyse_run",
                        lambda folder, status_hint=None: _doc({"1": 0}, None))
    res = fly.FlyResult(Path("run"), "incomplete", "timed out after 6 s (wall)", "jsbsim-b",
                        "proposed")
    fly._analyse_into(res, Path("run"), "proposed")
    assert res.reason == "timed out after 6 s (wall)"


def test_a_table_that_ends_before_the_flight_says_where(monkeypatch):
    """Table III sums over the ticks where every UAV's θ is known: after a kill it ends at the
    kill, and the result says so; a table that ends on the flight's last ticks says nothing."""
    metrics = {"1": {"x": {"iae": 1.0, "max_fluctuation": 0.1, "offset": 0.0}}}
    own = {"1": {"x": {"iae": 3.0, "max_fluctuation": 0.2, "offset": 0.0}}}
    own_ticks = {"1": {"ticks_used": 60000, "until_s": 120.0},
                 "2": {"ticks_used": 20108, "until_s": 40.216}}
    for until_s, note in ((40.216, "Table III covers t <= 40.216 s of 120 s: after it some "
                                   "UAV's θ is unknown"),
                          (119.98, None), (119.998, None)):
        doc = {**_doc({"1": 60000}, metrics), "_own_ticks": {"proposed": own},
               "_runs": {"proposed": {"table_until_s": until_s, "sim_s_run": 120.0,
                                      "own_ticks": own_ticks}},
               "_scenario": {"tick_us": 2000}}
        monkeypatch.setattr(fly, "analyse_run", lambda folder, status_hint=None, d=doc: d)
        res = _result()
        fly._analyse_into(res, Path("run"), "proposed")
        assert res.status == "complete" and res.table_until_s == until_s
        if note is None:
            assert res.table_note is None and res.own_metrics is None
        else:
            assert res.table_note.startswith(note), res.table_note
            # and where each UAV's own rows end, which the result then carries
            assert res.table_note.endswith("each UAV over the ticks its own error is known "
                                           "(UAV1 t <= 120 s, UAV2 t <= 40.216 s)"), res.table_note
            assert res.own_metrics == own
    assert fly.table_ends_early(119.979, 120.0, 2000) and not fly.table_ends_early(None, 120.0,
                                                                                   2000)


def test_progress_is_the_ticks_time_and_ignores_other_clocks():
    """The progress watcher reads the tick time of the firmwares' DEBUG_FLOAT_ARRAY rows only,
    capped at the flight's duration: a HOME_POSITION stamped with the machine's uptime once
    moved the bar past its total, and tqdm's format then raised in the middle of the flight."""
    import time
    from types import SimpleNamespace

    from pymavlink import mavutil
    from pymavlink.dialects.v20 import common as mavlink2

    sc = SimpleNamespace(scenario=SimpleNamespace(duration_s=120.0))
    w = fly._ProgressWatcher(sc)
    out = mavutil.mavlink_connection(f"udpout:127.0.0.1:{w.link.local_port}", source_system=2,
                                     source_component=1)
    try:
        out.mav.send(mavlink2.MAVLink_home_position_message(
            0, 0, 0, 0, 0, 0, [1, 0, 0, 0], 0, 0, 0, 21_500_941_634))
        out.mav.send(mavlink2.MAVLink_debug_float_array_message(5_000_000, b"FORM", 1, [0.0] * 58))
        deadline = time.monotonic() + 10
        while w.poll() < 5.0 and time.monotonic() < deadline:
            time.sleep(0.01)
        assert w.poll() == 5.0
        out.mav.send(mavlink2.MAVLink_debug_float_array_message(10**12, b"NBR", 1, [0.0] * 58))
        while w.poll() == 5.0 and time.monotonic() < deadline:
            time.sleep(0.01)
        assert w.poll() == 120.0
    finally:
        out.close()
        w.close()


def test_each_uav_over_its_own_ticks(monkeypatch):
    """`_own_metrics`: a UAV whose error is known wherever the fleet's is has the fleet table's
    rows bit for bit; after UAV 2 falls silent the fleet's table ends there, and UAVs 1 and 3
    keep their rows over the whole flight (their max |e| after the fault included)."""
    from types import SimpleNamespace

    import numpy as np

    from tools.analysis.metrics import TrackingMetrics

    sc = SimpleNamespace(scenario=SimpleNamespace(transient_s=1.0, tick_us=2000))
    t_us = np.arange(2500) * 2000
    rec = SimpleNamespace(scenario=sc, sysids=[1, 2, 3], time_usec=t_us, t_s=t_us * 1e-6)
    e = np.random.default_rng(3).normal(0.0, 1.0, (len(t_us), 3, 3))
    fleet, used = fly._metrics(rec, e)
    own, ticks = fly._own_metrics(rec, e)
    assert own == fleet and len(used) == len(t_us)
    assert ticks["2"] == {"ticks_used": len(t_us), "until_s": float(rec.t_s[-1])}

    e[2000:, 1, :] = np.nan  # UAV 2 silent from t = 4 s
    e[2100, 0, :] = 9.0  # UAV 1's largest error, after it
    fleet, used = fly._metrics(rec, e)
    own, ticks = fly._own_metrics(rec, e)
    assert used[-1] == 1999 and ticks["2"] == {"ticks_used": 2000, "until_s": float(rec.t_s[1999])}
    assert ticks["1"]["until_s"] == ticks["3"]["until_s"] == float(rec.t_s[-1])
    assert own["1"]["x"]["max_fluctuation"] == 9.0 > fleet["1"]["x"]["max_fluctuation"]
    assert own["2"] == fleet["2"]  # its own ticks are the fleet's
    ref = TrackingMetrics(1, 1.0)
    ref.update_ticks(rec.t_s, e[:, 2:3, :], np.arange(len(t_us)), 0.002)
    assert own["3"] == ref.as_dict([3])["3"]


def test_the_command_prints_each_uav_own_rows_after_the_note(monkeypatch, capsys):
    """`formation fly`: when Table III ends early, the note and then each UAV's own rows."""
    from types import SimpleNamespace

    import tools.cli.cmd_fly as cmd_fly

    row = {a: {"iae": 1.5, "max_fluctuation": 0.25, "offset": 0.0} for a in "xyz"}
    res = _result()
    res.metrics = {"1": row, "2": row}
    res.table_note = "Table III covers t <= 40.2 s of 120 s: …; each UAV over …"
    res.own_metrics = {"1": {**row, "x": {"iae": 4.5, "max_fluctuation": 0.75, "offset": 0.0}},
                       "2": row}
    monkeypatch.setattr(fly, "fly_scenario", lambda *a, **k: res)
    args = SimpleNamespace(timeout=None, gcs=[], set=[], duration=None, scenario="jsbsim-b",
                           controller=None, run_dir=None, realtime=False, no_progress=True,
                           out="runs", firmware_processes=None, speed_factor=0.0)
    assert cmd_fly.run(args) == 0
    out = capsys.readouterr().out.splitlines()
    k = out.index("  Table III covers t <= 40.2 s of 120 s: …; each UAV over …:")
    assert out[k - 2:k] == ["  UAV1: IAE x/y/z 1.5 / 1.5 / 1.5 m·s, max |e| 0.25 / 0.25 / 0.25 m",
                            "  UAV2: IAE x/y/z 1.5 / 1.5 / 1.5 m·s, max |e| 0.25 / 0.25 / 0.25 m"]
    assert out[k + 1:k + 3] == [
        "    UAV1: IAE x/y/z 4.5 / 1.5 / 1.5 m·s, max |e| 0.75 / 0.25 / 0.25 m",
        "    UAV2: IAE x/y/z 1.5 / 1.5 / 1.5 m·s, max |e| 0.25 / 0.25 / 0.25 m"]


def test_the_acmi_poses_are_the_per_sample_computation(monkeypatch, tmp_path):
    """write_acmi computes its poses over whole arrays: the UAVs' and the virtual leader's (p0 at
    the mean of the θ known on each tick, a tick with none left out) are those of the per-sample
    scalar computation, to the bit."""
    import math

    import numpy as np

    from firmware_py.base.geo import LocalFrame
    from firmware_py.scenario import load_scenario

    sc = load_scenario("jsbsim-b")
    fields = ("x_m", "y_m", "z_m", "roll_rad", "pitch_rad", "psi_rad")
    rng = np.random.default_rng(6)
    n_t, n = 400, 3
    truth = rng.normal(0.0, 500.0, (n_t, n, len(fields)))
    theta = rng.uniform(0.0, 6.0, (n_t, n))
    theta[150:, 1] = np.nan  # UAV 2 silent
    theta[200:205, :] = np.nan  # no θ known at all
    rec = fly.FlightRecord(sc, (1, 2, 3), np.arange(n_t) * 2000, truth, fields, theta,
                           np.zeros((n_t, n, 3)), {}, np.ones((n_t, n), dtype=bool))
    tracks = {}
    monkeypatch.setattr(fly, "export_tracks", lambda path, t, tr, **k: tracks.update(tr) or 0)
    monkeypatch.setattr(fly, "read_status", lambda folder: {})
    fly.write_acmi(rec, tmp_path)
    frame = LocalFrame.from_origin(sc.origin)
    path = fly.make_path(sc.leader.path, sc.leader.params)
    p, dp, ddp = np.zeros(3), np.zeros(3), np.zeros(3)
    leader = np.full((n_t, 6), np.nan)
    for k in range(n_t):
        for i in range(n):
            x, y, z, r, q, s = truth[k, i]
            assert tuple(tracks[i + 1][1][k]) == (*frame.geodetic_from_paper(x, y, z), r, q, s)
        th = theta[k][np.isfinite(theta[k])]
        if th.size:
            path.eval_into(float(th.mean()), p, dp, ddp)
            leader[k] = (*frame.geodetic_from_paper(p[0], p[1], p[2]), 0.0,
                         math.atan2(dp[2], math.hypot(dp[0], dp[1])), math.atan2(dp[1], dp[0]))
    assert tracks[4][1].tobytes() == leader.tobytes()
