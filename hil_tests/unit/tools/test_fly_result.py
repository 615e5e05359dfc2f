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
    for until_s, note in ((40.216, "Table III covers t <= 40.216 s of 120 s: after it some "
                                   "UAV's θ is unknown"),
                          (119.98, None), (119.998, None)):
        doc = {**_doc({"1": 60000}, metrics),
               "_runs": {"proposed": {"table_until_s": until_s, "sim_s_run": 120.0}},
               "_scenario": {"tick_us": 2000}}
        monkeypatch.setattr(fly, "analyse_run", lambda folder, status_hint=None, d=doc: d)
        res = _result()
        fly._analyse_into(res, Path("run"), "proposed")
        assert res.status == "complete" and res.table_until_s == until_s
        if note is None:
            assert res.table_note is None
        else:
            assert res.table_note.startswith(note), res.table_note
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
