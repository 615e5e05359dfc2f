"""The tick with the real formation law: outputs, neighbour exchange, and no allocation (with a
null port, and with real MAVLink ports on loopback UDP)."""
from __future__ import annotations

import gc
import socket
import time
import tracemalloc

import numpy as np

from firmware_py.base.structs import VehicleState
from firmware_py.runtime.clock import FakeClock
from firmware_py.runtime.mav_port import MavPort
from firmware_py.runtime.vehicle import VehicleLoop
from firmware_py.scenario import load_scenario
from hil_tests.support.runtime_fakes import neighbour
from mavlink_bridge import codec
from mavlink_bridge.link import Link


class NullPort:
    """Accepts everything, records nothing (so the allocation check sees only the loop)."""

    def poll(self, loop, max_datagrams=None):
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
    from hil_tests.support.runtime_fakes import FakePort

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
    assert loop.count.errors == 0 and loop.count.law_rejections == 0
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


class _SimPeer:
    """The simulator's end of a real loopback MAVLink link, lockstep: it sends vehicle 1's state
    (and vehicle 2's neighbour frame, forwarded as the simulator's router does) for tick k and
    waits for the firmware's actuator answer of that tick."""

    def __init__(self, sc, fw_port):
        self.link = Link(f"udpout:127.0.0.1:{fw_port}", sysid=1, compid=1)
        self.nbr_src = Link("udpin:127.0.0.1:0", sysid=2, compid=1)  # never sends: frames only
        self.nbr_frame = [b""]

        def keep(data, counters):
            self.nbr_frame[0] = bytes(data)
            return True

        self.nbr_src._transport.write = keep
        self.st = _state(sc, 0, 0)
        self.nb = neighbour(2, 0.1)

    def send_tick(self, k):
        st, nb = self.st, self.nb
        st.time_usec = nb.time_usec = k * 2000
        st.y_m += 0.06
        self.nbr_src.send_neighbour(nb)
        self.link.send_raw(self.nbr_frame[0], codec.MSG_DEBUG_FLOAT_ARRAY, flush=False)
        self.link.send_state(st)  # one datagram: neighbour, state pair

    def await_answer(self, k):
        link = self.link
        deadline = time.monotonic() + 2.0
        while True:
            link.poll(_ignore)
            a = link.actuators.get(1)
            if a is not None and a.time_usec == k * 2000:
                return
            assert time.monotonic() < deadline, f"no answer to tick {k}"
            link.wait(0.01)

    def close(self):
        self.link.close()
        self.nbr_src.close()


def _ignore(msg, obj):
    pass


def real_port_net_bytes(port_cls=MavPort, n_ticks=500):
    """(net bytes over n_ticks, over 4·n_ticks, numpy blocks alive) of a lockstep flight on
    real MavPorts; checks on the way that every tick was answered and nothing was refused."""
    sc = load_scenario("jsbsim-a")
    clock = FakeClock()
    fw_link = Link("udpin:127.0.0.1:0", sysid=1, compid=1, peer_sysids=(1,))
    gcs_rx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    gcs_rx.bind(("127.0.0.1", 0))
    gcs_rx.setblocking(False)
    gcs_link = Link(f"udpout:127.0.0.1:{gcs_rx.getsockname()[1]}", sysid=1, compid=1)
    peer = _SimPeer(sc, fw_link.local_port)
    gcs_buf = bytearray(65536)
    try:
        loop = VehicleLoop(sc, 1, clock, sim_port=port_cls(fw_link, 1, "sim"),
                           gcs_ports=[MavPort(gcs_link, 1, "gcs")], gc_mode="never",
                           log=lambda t: None)
        loop.start()
        state = {"k": 0}

        def run(n):
            for _ in range(n):
                k = state["k"]
                peer.send_tick(k)
                fw_link.wait(2.0)  # loopback: normally readable at once
                loop.tick(k * 2000)
                clock.advance_us(2000)
                peer.await_answer(k)
                while True:  # the GCS end drains what the firmware sent it
                    try:
                        gcs_rx.recv_into(gcs_buf)
                    except BlockingIOError:
                        break
                state["k"] = k + 1

        def measure(n):
            gc.collect()
            tracemalloc.start(1)
            try:
                base, _ = tracemalloc.get_traced_memory()
                run(n)
                gc.collect()
                cur, _ = tracemalloc.get_traced_memory()
                snap = tracemalloc.take_snapshot()
            finally:
                tracemalloc.stop()
            return cur - base, [t for t in snap.traces if t.domain == np.lib.tracemalloc_domain]

        run(600)  # start-up: every message kind once (heartbeat, telemetry, perf values)
        net_n, live_n = measure(n_ticks)
        net_4n, live_4n = measure(4 * n_ticks)
        c = fw_link.counters
        assert c.rejected() == 0 and c.seq_gaps == 0
        assert loop.count.states == state["k"] and loop.count.errors == 0
        assert loop.neighbours.present.tolist() == [False, True, False]
        assert not loop.failsafe.active
        # 1 Hz on the own clock: the GCS messages were built and sent during the measured runs
        assert gcs_link.counters.out_by_type.get("HEARTBEAT", 0) >= (600 + 5 * n_ticks) // 500
        return net_n, net_4n, live_n + live_4n
    finally:
        peer.close()
        fw_link.close()
        gcs_link.close()
        gcs_rx.close()


SLACK_BYTES = 1024  # N vs 4N: a few objects alive at one end of the run and not at the other


def test_tick_path_with_real_mav_ports_does_not_grow_memory():
    """The NullPort test above with the real ports: the simulator and a GCS port are
    `MavPort`s on loopback UDP (the link's own state/neighbour decode and actuator/neighbour
    encode, pymavlink-built GCS messages, socket reads and writes), lockstep with an in-test
    simulator peer, 500 and 2000 ticks after start-up.

    Criterion: the core test's numpy one, plus the bridge test's for all Python objects. The
    core test's third detector (opcode-level transients) is not run here: it is the law's and is
    held there; the port code makes no numpy arrays.
    * no numpy block allocated during the measured ticks is still alive after them (so zero
      numpy growth);
    * all traced Python memory: the net change over N ticks and over 4N ticks is the same
      within SLACK_BYTES. It is not zero: the last field values, counters and the cached answer
      the loop keeps were allocated in the run, the ones they replaced before it. Per-tick
      temporaries (pymavlink GCS message objects, frame copies, tuples) are allowed: they are
      freed before the next tick."""
    net_n, net_4n, numpy_live = real_port_net_bytes()
    assert numpy_live == [], [str(t.traceback) for t in numpy_live[:3]]
    assert abs(net_4n - net_n) <= SLACK_BYTES, (net_n, net_4n)


class _KeepsStates(MavPort):
    """Keeps every state message it handles: one object per tick that stays alive."""

    def __init__(self, *a):
        super().__init__(*a)
        self.kept = []
        self._handler = self._keep

    def _keep(self, msg, obj):
        if obj is not None and msg.get_msgId() == codec.MSG_HIL_STATE_QUATERNION:
            self.kept.append(msg)
        self._handle(msg, obj)


def test_real_port_memory_check_catches_a_port_that_keeps_a_message_per_tick():
    net_n, net_4n, _ = real_port_net_bytes(_KeepsStates, n_ticks=100)
    assert abs(net_4n - net_n) > SLACK_BYTES and net_4n > 3 * net_n, (net_n, net_4n)
