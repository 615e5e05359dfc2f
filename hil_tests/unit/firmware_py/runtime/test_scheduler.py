"""The 2 ms scheduler, stage budgets and perf counters, on a fake clock."""
from __future__ import annotations

import numpy as np
import pytest

from firmware_py.runtime.app import Host
from firmware_py.runtime.budgets import (
    SLACK_US,
    STAGE_BUDGETS_US,
    TICK_US,
    check_budgets,
    scaled_budgets,
)
from firmware_py.runtime.clock import FakeClock
from firmware_py.runtime.perf import PerfCounter
from firmware_py.runtime.scheduler import Scheduler
from hil_tests.support.runtime_fakes import feed_tick, make_loop


def test_budgets_fit_in_the_tick():
    assert sum(STAGE_BUDGETS_US.values()) + SLACK_US == TICK_US
    assert SLACK_US >= 0
    assert sum(scaled_budgets(1000).values()) <= 1000
    with pytest.raises(ValueError, match="more than the 100 us tick"):
        check_budgets({"a": 60, "b": 60}, 100)


def test_deadlines_are_absolute_and_do_not_drift():
    clock = FakeClock(start_ns=5_000_000)
    s = Scheduler(clock, 2000)
    s.start()
    for k in range(1000):
        clock.advance_us(700 + (k % 7) * 100)  # work of varying length, always < tick
        assert s.end_tick() is False
    # after 1000 ticks the clock sits exactly on the 1000th deadline: no accumulated drift
    assert clock.t_ns == 5_000_000 + 1000 * 2_000_000
    assert s.misses == 0 and s.skipped == 0


def test_a_late_tick_is_a_miss_and_the_grid_is_kept():
    clock = FakeClock(start_ns=0)
    s = Scheduler(clock, 2000)
    s.start()
    clock.advance_us(500)
    s.end_tick()  # on time: sleeps to 2000 µs
    assert clock.t_ns == 2_000_000
    clock.advance_us(5_100)  # this tick ends at 7100 µs: its deadline was 4000
    assert s.end_tick() is True
    assert s.misses == 1
    assert s.skipped == 1  # the window 4000..6000 passed entirely
    # the next tick runs at once, in the window 6000..8000, and the grid stays on 2 ms
    assert s.next_deadline_ns == 8_000_000
    clock.advance_us(300)
    assert s.end_tick() is False
    assert clock.t_ns == 8_000_000


def test_perf_counter_statistics_are_exact():
    rng = np.random.default_rng(3)
    samples = rng.integers(10_000, 900_000, size=2000)
    c = PerfCounter("law", budget_us=500, keep_history=True)
    for v in samples:
        c.record(int(v))
    assert c.events == 2000
    assert c.elapsed_ns == int(samples.sum())
    assert c.min_ns == samples.min() and c.max_ns == samples.max()
    assert c.avg_ns == pytest.approx(samples.mean(), rel=1e-12)
    assert c.std_ns == pytest.approx(samples.std(ddof=1), rel=1e-9)
    assert c.overruns == int((samples > 500_000).sum())
    assert c.percentile_us(99) == pytest.approx(np.percentile(samples, 99) / 1e3)
    assert "overruns" in c.line()


def test_stage_budget_overruns_are_counted_per_stage():
    # the stand-in law costs 1.2 ms per update on the fake clock: over the 900 µs law budget,
    # under the 2 ms tick
    loop, clock, sim, law, _ = make_loop(law_cost_ns=1_200_000)
    for k in range(50):
        feed_tick(loop, sim, clock, k)
    assert loop.perf["law"].events == 50
    assert loop.perf["law"].overruns == 50
    assert loop.perf["rx"].overruns == 0
    assert loop.perf["inner"].overruns == 0
    assert loop.count.compute_misses == 0
    assert 1_200_000 <= loop.perf["law"].min_ns


def test_a_tick_longer_than_2ms_is_a_deadline_miss_in_lockstep():
    loop, clock, sim, law, _ = make_loop(law_cost_ns=2_500_000)
    for k in range(10):
        feed_tick(loop, sim, clock, k)
    assert loop.count.compute_misses == 10
    assert loop.misses == 10


def _run_realtime(loop, n_ticks: int) -> None:
    """The firmware process's real-time drive (runtime/app.py `Host`), for n ticks."""
    host = Host([loop], loop.clock, "realtime")
    host.start_realtime()
    host.run_ticks(n_ticks)


def test_realtime_loop_ticks_on_the_grid_and_answers_the_newest_state():
    loop, clock, sim, law, _ = make_loop(law_cost_ns=300_000, pacing="realtime")
    t_start = clock.t_ns
    from hil_tests.support.runtime_fakes import state

    sim.push_state(state(1, 4000))
    _run_realtime(loop, 100)
    assert loop.ticks == 100
    assert loop.scheduler.misses == 0
    assert clock.t_ns == t_start + 100 * 2_000_000
    acts = sim.of("actuator")
    assert len(acts) == 100  # real time: one actuator per tick
    assert all(a[0] == 4000 for a in acts)  # each names the state it was computed from


def test_realtime_loop_sends_no_actuator_before_the_first_state():
    loop, clock, sim, law, _ = make_loop(pacing="realtime")
    _run_realtime(loop, 20)
    assert not sim.of("actuator") and law.calls == 0
    assert sim.of("heartbeat")  # but it is heard


def test_the_real_clock_asks_for_a_1_us_timer_slack_and_never_wakes_before_the_deadline():
    """The real clock sleeps to each deadline with the thread's timer slack at 1 µs (the kernel's
    default 50 µs is a late wake-up on every tick); it never returns before the deadline. Run in
    a fresh process: the slack is the thread's (and inherited), and this one's is left alone."""
    import subprocess
    import sys
    import textwrap

    from hil_tests.support.processes import REPO_ROOT

    code = textwrap.dedent("""
        import time
        from pathlib import Path
        from firmware_py.base.timer_slack import set_timer_slack_ns
        from firmware_py.runtime.clock import TIMER_SLACK_NS, MonotonicClock
        slack = Path("/proc/self/timerslack_ns")
        assert set_timer_slack_ns(50_000)  # Linux's default (a child inherits its parent's)
        assert int(slack.read_text()) == 50_000
        clock = MonotonicClock()
        assert int(slack.read_text()) == TIMER_SLACK_NS
        for k in range(50):
            deadline = clock.now_ns() + (k % 5) * 400_000  # 0 to 1.6 ms ahead
            clock.sleep_until_ns(deadline)
            assert time.monotonic_ns() >= deadline
        clock.sleep_until_ns(clock.now_ns() - 1_000_000)  # a deadline passed: no sleep at all
        print("ok")
    """)
    out = subprocess.run([sys.executable, "-c", code], cwd=REPO_ROOT, capture_output=True,
                         text=True, timeout=60)
    assert out.returncode == 0 and out.stdout.strip() == "ok", out.stderr[-2000:]
