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



def test_lockstep_gate_takes_back_a_lost_vehicle_on_an_answer_to_any_state_sent_since():
    """Every vehicle lost at once (a stall of the whole link): the ticks are complete as they
    open, the simulator flies ahead of the answers, and each answer comes several ticks behind.
    One to a state sent after the vehicle was lost shows it alive: it is waited for again."""
    clk = FakeClock()
    g = LockstepGate(2, timeout_ms=10, clock_ns=clk)
    g.begin(0)
    clk.t += 20_000_000
    assert g.overdue() == [0, 1]
    g.mark_lost(0)
    g.mark_lost(1)
    assert g.complete and not g.all_lost  # this tick was waited for
    for t in (2000, 4000, 6000, 8000):
        g.begin(t)
        assert g.complete and g.all_lost
    assert not g.answer(0, 0)  # its answer to the tick it was lost in: stale, still lost
    assert g.lost[0]
    assert not g.answer(0, 4000)  # three ticks behind, but sent after it was lost: back
    assert not g.lost[0] and g.lost[1]
    g.begin(10_000)
    assert not g.all_lost and g.waiting == 1  # it is waited for again; the other one is not
    assert g.answer(0, 10_000) and g.complete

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


def _recorded(n_samples: int) -> TruthRecorder:
    rec = TruthRecorder(1, max_ticks=10)
    for k in range(n_samples):
        rec.record(k, k * 2000, np.full((1, len(TRUTH_FIELDS)), float(k)))
    return rec


def test_truth_that_cannot_be_written_is_one_user_error(tmp_path):
    blocker = tmp_path / "a-file"
    blocker.write_text("")  # a file where the truth's folder would be
    with pytest.raises(UserError, match=rf"--truth {blocker / 't.npz'}: could not write the "
                                        r"ground truth \(3 samples\): "):
        _recorded(3).save(blocker / "t.npz", [1], {})


def test_truth_on_a_full_disk_is_one_user_error_and_leaves_no_partial_file(tmp_path, monkeypatch):
    import errno

    def full_disk(file, **arrays):
        with open(file, "wb") as f:
            f.write(b"PK\x03\x04 half an archive")  # what a write cut short leaves
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(np, "savez", full_disk)
    with pytest.raises(UserError, match="could not write the ground truth .*No space left"):
        _recorded(2).save(tmp_path / "t.npz", [1], {})
    assert list(tmp_path.iterdir()) == []  # neither the truth nor its temporary file


def test_a_flight_that_ends_on_an_error_still_writes_the_truth_it_recorded(tmp_path, monkeypatch):
    """run_sim: an exception out of the loop goes on up, but the ground truth recorded until
    then is written (marked as a broken flight), not lost with it."""
    from firmware_py.scenario import load_scenario
    from sitl.sim import Simulator, run_sim

    def two_ticks_then_fail(self):
        self._record(0)
        self._record(1)
        raise RuntimeError("the backend broke")

    monkeypatch.setattr(Simulator, "wait_heartbeats", lambda self, timeout_s=0.0: None)
    monkeypatch.setattr(Simulator, "run", two_ticks_then_fail)
    truth = tmp_path / "truth.npz"
    with pytest.raises(RuntimeError, match="the backend broke"):
        run_sim(load_scenario("paper-b"), backend_name="kinematic", base_port=0,
                truth_path=truth, duration_s=1.0)
    d = np.load(truth)
    assert d["state"].shape[0] == 2 and list(d["time_usec"]) == [0, 0]
    meta = json.loads(str(d["meta"]))
    assert meta["status"] == 1 and meta["reason"] == "the simulator stopped on an error"


def test_the_signal_handlers_stay_until_the_files_are_written(tmp_path, monkeypatch):
    """A SIGTERM (the next step of a stop after SIGINT) that comes while the simulator writes its
    ground truth and summary is caught, not the default handler's end of the process."""
    import signal

    from firmware_py.scenario import load_scenario
    from sitl.sim import SimResult, Simulator, run_sim

    handlers_while_writing = []
    real_save = TruthRecorder.save

    def save(self, path, sysids, meta):
        handlers_while_writing.append(signal.getsignal(signal.SIGTERM))
        real_save(self, path, sysids, meta)

    monkeypatch.setattr(Simulator, "wait_heartbeats", lambda self, timeout_s=0.0: None)
    monkeypatch.setattr(Simulator, "run", lambda self: SimResult(130, "stopped by SIGINT"))
    monkeypatch.setattr(TruthRecorder, "save", save)
    before = signal.getsignal(signal.SIGTERM)
    run_sim(load_scenario("paper-b"), backend_name="kinematic", base_port=0,
            truth_path=tmp_path / "truth.npz", summary_path=tmp_path / "sim.json", duration_s=1.0)
    assert handlers_while_writing and handlers_while_writing[0] not in (before, signal.SIG_DFL)
    assert signal.getsignal(signal.SIGTERM) == before  # and put back once they are
    assert (tmp_path / "truth.npz").exists() and (tmp_path / "sim.json").exists()
