"""The tick with the real formation law: outputs, neighbour exchange, and no allocation."""
from __future__ import annotations

import gc
import tracemalloc

import numpy as np

from firmware_py.runtime.clock import FakeClock
from firmware_py.runtime.vehicle import VehicleLoop
from firmware_py.scenario import load_scenario
from mavlink_bridge.structs import VehicleState

from _runtime_fakes import neighbour


class NullPort:
    """Accepts everything, records nothing (so the allocation check sees only the loop)."""

    def poll(self, loop):
        pass

    def __getattr__(self, name):
        if name.startswith("send_"):
            return lambda *a, **k: None
        raise AttributeError(name)


def _state(sc, i, k):
    v = sc.vehicles[i]
    st = VehicleState(v.sysid)
    st.time_usec = k * 2000
    st.x_m, st.y_m, st.z_m = v.position_m
    st.y_m += 30.0 * k * 0.002
    st.yaw_rad = v.psi_rad
    st.gamma_rad = v.gamma_rad
    st.airspeed_m_s = v.airspeed_m_s
    return st


def test_real_law_tick_sends_neighbour_then_actuator_and_stays_finite():
    from firmware_py.runtime.ports import FakePort

    sc = load_scenario("jsbsim-a")
    clock = FakeClock()
    sim = FakePort()
    loop = VehicleLoop(sc, 1, clock, sim_port=sim, gc_mode="never", log=lambda t: None)
    loop.start()
    for k in range(200):
        sim.push_state(_state(sc, 0, k))
        nb = neighbour(2, 0.1)
        nb.time_usec = k * 2000
        sim.push_neighbour(nb)
        loop.tick(k * 2000)
        clock.advance_us(2000)
    kinds = [kd for kd, _ in sim.sent if kd in ("neighbour", "actuator")]
    assert kinds[:4] == ["neighbour", "actuator", "neighbour", "actuator"]
    acts = sim.of("actuator")
    assert len(acts) == 200 and [a[0] for a in acts[:3]] == [0, 2000, 4000]
    assert all(np.isfinite(a[1:7]).all() for a in acts)
    assert loop.errors == 0 and loop.law_rejections == 0
    assert abs(acts[-1][5]) <= sc.limits.phi_max_rad + 1e-9
    assert loop.neighbours.present.tolist() == [False, True, False]


def test_tick_path_allocates_nothing_after_start_up():
    sc = load_scenario("jsbsim-a")
    clock = FakeClock()
    port = NullPort()
    loop = VehicleLoop(sc, 1, clock, sim_port=port, gcs_ports=[NullPort()], gc_mode="never",
                       log=lambda t: None)
    loop.start()
    st = _state(sc, 0, 0)
    nb = neighbour(2, 0.1)

    def run(k0, n):
        for k in range(k0, k0 + n):
            st.time_usec = k * 2000
            st.y_m += 0.06
            loop.on_state(st)
            loop.on_neighbour(nb)
            loop.tick(k * 2000)
            clock.advance_us(2000)

    run(0, 600)  # start-up: every message kind once (heartbeat, telemetry, perf values)
    gc.collect()
    tracemalloc.start()
    run(600, 600)  # the objects the loop keeps (last values) are now traced ones
    gc.collect()
    s0 = tracemalloc.take_snapshot()
    run(1200, 3000)
    gc.collect()
    s1 = tracemalloc.take_snapshot()
    tracemalloc.stop()
    grown = [d for d in s1.compare_to(s0, "lineno") if d.size_diff > 0
             and ("firmware_py" in str(d.traceback) or "mavlink_bridge" in str(d.traceback))]
    total = sum(d.size_diff for d in grown)
    assert total < 1024, [str(d) for d in grown[:5]]
