"""The counter registry: declared once, every report reads it (text, JSON, SYS_STATUS, NVF)."""
from __future__ import annotations

import pytest

from firmware_py.runtime.app import perf_dict
from firmware_py.runtime.counters import LOOP_COUNTERS, CounterRegistry, LoopCounters
from hil_tests.support.runtime_fakes import feed_tick, make_loop, scenario, state


def test_a_counter_is_registered_once():
    reg = CounterRegistry()
    reg.register("x", lambda: 1, "one")
    with pytest.raises(ValueError, match="'x' registered twice"):
        reg.register("x", lambda: 2, "two")


def test_every_loop_counter_starts_at_zero_and_is_in_every_report():
    loop, clock, sim, law, (gcs,) = make_loop(gcs=True)
    assert all(getattr(LoopCounters(), n) == 0 for n, _ in LOOP_COUNTERS)
    bad = state(1, 2000)
    bad.z_m = float("nan")
    feed_tick(loop, sim, clock, 0)
    feed_tick(loop, sim, clock, 1, st=bad)  # one rejected state
    values = loop.counters.values()
    assert values["rejected_states"] == 1 == loop.count.rejected_states
    assert values["states"] == 2
    report = perf_dict(loop)
    text = "\n".join(loop.perf_report_lines())
    for name, _ in LOOP_COUNTERS:  # the JSON and the text report name every counter
        assert report[name] == values[name]
        assert f" {name} {values[name]}" in text


def test_sys_status_error_count_is_the_registry_total_of_refused_inputs():
    loop, clock, sim, law, (gcs,) = make_loop(gcs=True)
    bad = state(1, 0)
    bad.airspeed_m_s = float("inf")
    feed_tick(loop, sim, clock, 0, st=bad)
    for k in range(1, 1200):  # > 1 s of ticks: a SYS_STATUS goes out
        feed_tick(loop, sim, clock, k)
    sent = gcs.of("sys_status")
    assert sent and sent[-1][2] == loop.counters.total(("rejected_states", "neighbours_rejected"))
    assert sent[-1][2] == 1
    nvf = dict(gcs.of("named_value_float"))
    assert nvf["T_MISS"] == loop.counters.value("misses")


def test_the_laws_cross_coupling_cap_count_is_in_the_report():
    """The law's count of ticks whose (13) cross-coupling gain was capped (core/backstepping.py)
    reaches the firmware's report; a stand-in law that keeps none reports 0."""
    from firmware_py.runtime.clock import FakeClock
    from firmware_py.runtime.vehicle import VehicleLoop
    from hil_tests.support.runtime_fakes import FakePort

    loop = VehicleLoop(scenario(), 1, FakeClock(), sim_port=FakePort(), gc_mode="never",
                       log=lambda text: None)
    loop.controller.bs.cross_capped = 7
    assert loop.counters.value("law_cross_capped") == 7
    assert perf_dict(loop)["law_cross_capped"] == 7
    stand_in, *_ = make_loop()
    assert stand_in.counters.value("law_cross_capped") == 0
