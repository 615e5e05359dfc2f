"""sitl.sim pacing and ground truth, driven by a fake clock: real-time deadlines, lockstep gate."""
import json

import numpy as np
import pytest

from firmware_py.base.errors import UserError
from sitl.backend import TRUTH_FIELDS
from sitl.sim import LockstepGate, RealtimePacer, TruthRecorder


class FakeClock:
    def __init__(self, t_ns=1_000_000_000):
        self.t = t_ns

    def __call__(self):
        return self.t


def test_realtime_deadlines_are_absolute_and_late_ticks_counted():
    clk = FakeClock()
    p = RealtimePacer(2000, clock_ns=clk, late_threshold_us=100)
    p.start()
    t0 = clk.t
    assert p.deadline_ns(5) == t0 + 5 * 2_000_000  # absolute, not relative to the last wake-up
    clk.t = t0 + 2_000_000 + 50_000  # tick 1, 50 µs late: on time
    assert p.mark(1) == 50_000
    clk.t = t0 + 4_000_000 + 150_000  # tick 2, 150 µs late: late
    p.mark(2)
    clk.t = t0 + 6_000_000 - 10_000  # tick 3 early (woke before its deadline): lateness 0
    assert p.mark(3) == 0
    # a late tick does not shift the following deadlines
    assert p.remaining_ns(4) == t0 + 8_000_000 - clk.t
    s = p.summary()
    assert s["ticks"] == 3 and s["late_ticks"] == 1
    assert s["worst_late_us"] == pytest.approx(150.0)
    assert s["late_share"] == pytest.approx(1 / 3)


def test_lockstep_gate_waits_for_every_vehicle_of_the_current_tick():
    clk = FakeClock()
    g = LockstepGate(3, timeout_ms=100, clock_ns=clk)
    g.begin(4000)
    assert not g.complete
    assert g.answer(0, 4000)
    assert not g.answer(1, 2000)  # an answer to an older state does not count
    assert g.stale[1] == 1
    # a repeat (a re-answer of a re-sent state) is counted and not used: the first answer stands
    assert g.answer(1, 4000) and not g.answer(1, 4000)
    assert g.duplicates[1] == 1 and g.stale[1] == 1
    assert not g.complete
    assert g.overdue() == []  # before the timeout nobody is overdue
    clk.t += 100_000_000
    assert g.overdue() == [2]
    g.answer(2, 4000)
    assert g.complete


def test_lockstep_gate_does_not_wait_for_a_lost_vehicle_until_it_answers_again():
    clk = FakeClock()
    g = LockstepGate(2, timeout_ms=10, clock_ns=clk)
    g.begin(0)
    g.answer(0, 0)
    clk.t += 20_000_000
    assert g.overdue() == [1]
    g.mark_lost(1)
    assert g.complete
    g.begin(2000)  # the lost vehicle counts as answered (its command held)
    g.answer(0, 2000)
    assert g.complete
    g.begin(4000)
    g.answer(1, 4000)  # it answers the current tick again: waited for from the next tick on
    assert not g.lost[1]
    g.begin(6000)
    g.answer(0, 6000)
    assert not g.complete


def test_accept_held_counts_a_rejected_answer_as_answered():
    g = LockstepGate(1, timeout_ms=10, clock_ns=FakeClock())
    g.begin(0)
    g.accept_held(0)
    assert g.complete
    # a good answer after the rejected one is still the vehicle's first: it is used
    assert g.answer(0, 0) and g.duplicates[0] == 0
    g.begin(2000)  # every tick starts with nobody's answer in
    assert g.answer(0, 2000) and not g.answer(0, 2000) and g.duplicates[0] == 1


def test_truth_recorder_decimates_and_saves_npz(tmp_path):
    rec = TruthRecorder(2, max_ticks=10, every=3)
    for k in range(11):
        truth = np.full((2, len(TRUTH_FIELDS)), float(k))
        rec.record(k, k * 2000, truth)
    assert rec.count == 4  # ticks 0, 3, 6, 9
    path = tmp_path / "t.npz"
    rec.save(path, [1, 2], {"scenario": "x"})
    d = np.load(path)
    assert list(d["time_usec"]) == [0, 6000, 12000, 18000]
    assert d["state"].shape == (4, 2, len(TRUTH_FIELDS))
    assert d["state"][2, 1, 0] == 6.0
    assert list(d["fields"]) == list(TRUTH_FIELDS)
    assert list(d["sysids"]) == [1, 2]
    assert json.loads(str(d["meta"]))["scenario"] == "x"


def test_truth_recorder_refuses_a_bad_decimation():
    with pytest.raises(UserError):
        TruthRecorder(1, 10, every=0)
