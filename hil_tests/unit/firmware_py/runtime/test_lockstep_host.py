"""The lockstep host polls a loop's ports before it ticks it: that receive path is the tick's own
rx stage, in the tick's time, as it is in real time, where the tick polls (`polled_ns`); the tick
does not poll again, and the simulator's socket is read once, when it is readable. Its timer tick
waits for the simulator to have been quiet (LOCKSTEP_QUIET_US)."""
from __future__ import annotations

import selectors
import time

import pytest

from firmware_py.runtime.app import Host
from firmware_py.runtime.mav_port import MavPort
from firmware_py.runtime.vehicle import VehicleLoop
from hil_tests.support.runtime_fakes import (
    FakeClock,
    FakePort,
    StandInLaw,
    StandInOutput,
    scenario,
    state,
)
from mavlink_bridge import open_link

RX_COST_US = 300  # what the fake receive path costs on the fake clock
TICKS = 5


class CostlyStatePort(FakePort):
    """A lockstep simulator: state k = 0, 1, … once state k − 1 is answered, spending RX_COST_US
    of the clock on the poll that receives it, as a real receive path spends CPU; a poll that
    finds nothing costs nothing."""

    def __init__(self, clock, sysid: int) -> None:
        super().__init__()
        self.clock, self.sysid, self.k = clock, sysid, 0

    def poll(self, loop, max_datagrams=None) -> None:
        if self.k < TICKS and len(self.of("actuator")) == self.k:
            self.push_state(state(self.sysid, self.k * 2000))
            self.k += 1
            self.clock.advance_us(RX_COST_US)
        super().poll(loop)


def test_the_hosts_poll_is_in_the_ticks_rx_stage_and_its_time():
    clock = FakeClock()
    sim = CostlyStatePort(clock, 1)
    loop = VehicleLoop(scenario(), 1, clock, sim_port=sim, pacing="lockstep", gc_mode="never",
                       controller=StandInLaw(clock), controller_out=StandInOutput(),
                       log=lambda text: None)
    Host([loop], clock, "lockstep").run(duration_s=(TICKS - 1) * 0.002, idle_exit_s=None)
    assert loop.ticks == TICKS
    rx = loop.perf["rx"]
    assert rx.events == TICKS and rx.min_ns >= RX_COST_US * 1000, rx.line()
    assert loop.perf_tick.min_ns >= RX_COST_US * 1000, loop.perf_tick.line()


POLL_COST_US = 1000  # the fake clock's step per poll of QuietingStatePort


class QuietingStatePort(FakePort):
    """A lockstep simulator that answers-and-steps for TICKS states, then falls silent (stalled
    or gone); every poll moves the fake clock on by POLL_COST_US, so that waiting makes time."""

    def __init__(self, clock, sysid: int) -> None:
        super().__init__()
        self.clock, self.sysid, self.k = clock, sysid, 0

    def poll(self, loop, max_datagrams=None) -> None:
        self.clock.advance_us(POLL_COST_US)
        if self.k < TICKS and len(self.of("actuator")) == self.k:
            self.push_state(state(self.sysid, self.k * 2000))
            self.k += 1
        super().poll(loop)


@pytest.mark.parametrize("failsafe_timeout_us", [None, 5000])
def test_a_lockstep_timer_tick_comes_only_once_the_simulator_has_been_quiet(failsafe_timeout_us):
    """The host's timer tick (failsafe clock, GCS stage) is for a simulator gone quiet: none in
    the LOCKSTEP_QUIET_US after a tick on a state (or the failsafe's timeout, when shorter), then
    one per tick; the failsafe still starts."""
    from firmware_py.runtime.app import LOCKSTEP_QUIET_US

    clock = FakeClock()
    sim = QuietingStatePort(clock, 1)
    loop = VehicleLoop(scenario(), 1, clock, sim_port=sim, pacing="lockstep", gc_mode="never",
                       controller=StandInLaw(clock), controller_out=StandInOutput(),
                       log=lambda text: None)
    ticks = []  # (fake µs at the tick's start, a timer tick?)
    tick = loop.tick

    def recorded(time_usec=None, timer=False, polled_ns=None):
        ticks.append((clock.now_ns() // 1000, timer))
        return tick(time_usec, timer=timer, polled_ns=polled_ns)

    loop.tick = recorded
    if failsafe_timeout_us is not None:
        loop.failsafe.timeout_us = failsafe_timeout_us  # as FW_FS_TMO_MS would set it
    timeout_us = loop.failsafe.timeout_us
    quiet_us = min(LOCKSTEP_QUIET_US, timeout_us)
    Host([loop], clock, "lockstep").run(idle_exit_s=(timeout_us + 20_000) / 1e6)
    on_state = [t for t, timer in ticks if not timer]
    assert len(on_state) == TICKS, ticks
    last = on_state[-1]
    timers = [t for t, timer in ticks if timer and t > last]
    assert timers, ticks
    assert timers[0] - last >= quiet_us, (last, timers[:3])
    assert timers[0] - last <= quiet_us + 2 * POLL_COST_US, (last, timers[:3])
    gaps = {b - a for a, b in zip(timers, timers[1:])}
    assert gaps == {loop.tick_us}, gaps  # then one per tick
    # the silence is long enough for the failsafe, and it starts once
    assert loop.failsafe.entries == 1
    between_states = [t for t, timer in ticks if timer and on_state[0] < t < last]
    assert between_states == [], between_states


class _CountingSocket:
    """A UDP socket whose reads are counted (a socket's own methods cannot be replaced)."""

    def __init__(self, sock) -> None:
        self.sock, self.reads, self.empty = sock, 0, 0

    def recvfrom_into(self, buf):
        self.reads += 1
        try:
            return self.sock.recvfrom_into(buf)
        except BlockingIOError:
            self.empty += 1
            raise

    def __getattr__(self, name):
        return getattr(self.sock, name)


def test_the_lockstep_poll_reads_the_simulators_socket_once_and_only_when_readable():
    """Over real loopback UDP: `poll_lockstep` reads nothing of a simulator port the selector
    did not find readable, and one datagram of one it did (no read that finds it empty); a
    second queued datagram waits for the next pass, which the selector starts at once."""
    clock = FakeClock()
    sim = open_link("udpin:127.0.0.1:0", sysid=250, compid=51)
    fw = open_link(f"udpout:127.0.0.1:{sim.local_port}", sysid=1, compid=1)
    sel = selectors.DefaultSelector()
    try:
        loop = VehicleLoop(scenario(), 1, clock, sim_port=MavPort(fw, 1, "sim"),
                           pacing="lockstep", gc_mode="never", controller=StandInLaw(clock),
                           controller_out=StandInOutput(), log=lambda text: None)
        sock = _CountingSocket(fw._transport.sock)
        fw._transport.sock = sock
        sel.register(sock.fileno(), selectors.EVENT_READ)
        fw.send_heartbeat()  # the simulator's udpin link answers the peer it heard
        deadline = time.monotonic() + 5.0
        while sim.poll(lambda m, s: None) == 0 and time.monotonic() < deadline:
            sim.wait(0.05)
        sim.send_state(state(1, 0))
        sim.send_state(state(1, 2000))
        while len(sel.select(0.05)) == 0 and time.monotonic() < deadline:
            pass
        time.sleep(0.05)  # the second datagram is in too (loopback: microseconds)
        loop.poll_lockstep(False)
        assert sock.reads == 0 and not loop.intake.have_new_state
        loop.poll_lockstep(True)
        assert (sock.reads, sock.empty) == (1, 0)
        assert loop.intake.have_new_state and loop.intake.pending.time_usec == 0
        assert sel.select(0.0), "the second datagram keeps the socket readable"
        loop.lockstep_step(timer_due=False, polled_ns=clock.now_ns())  # the tick does not read
        assert loop.ticks == 1 and sock.reads == 1
        loop.poll_lockstep(True)
        assert (sock.reads, sock.empty) == (2, 0) and loop.intake.pending.time_usec == 2000
        assert sel.select(0.0) == []
        loop.poll()  # the real-time tick's drain: reads until the socket is empty
        assert (sock.reads, sock.empty) == (3, 1)
    finally:
        sel.close()
        fw.close()
        sim.close()


def test_the_host_watches_the_simulator_port_by_its_loop():
    """The host's selector knows each UDP simulator port's fd by its loop's index (the GCS
    ports' as -1); a fake port without an fd, and a stream simulator port (whose connections
    come after the selector's registration), are read on every pass."""
    sims = [open_link("udpin:127.0.0.1:0", sysid=250, compid=51) for _ in range(2)]
    links = [open_link(f"udpout:127.0.0.1:{s.local_port}", sysid=k + 1, compid=1)
             for k, s in enumerate(sims)]
    gcs = open_link("udpin:127.0.0.1:0", sysid=1, compid=1)
    stream = open_link("tcpin:127.0.0.1:0", sysid=2, compid=1)
    try:
        clock = FakeClock()
        loops = [VehicleLoop(scenario(), k + 1, clock, sim_port=MavPort(l, k + 1, "sim"),
                             gcs_ports=[MavPort(gcs, 1, "gcs")] if k == 0 else [],
                             pacing="lockstep", gc_mode="never", controller=StandInLaw(clock),
                             controller_out=StandInOutput(), log=lambda text: None)
                 for k, l in enumerate(links)]
        fake = VehicleLoop(scenario(), 3, clock, sim_port=FakePort(), pacing="lockstep",
                           gc_mode="never", controller=StandInLaw(clock),
                           controller_out=StandInOutput(), log=lambda text: None)
        tcp = VehicleLoop(scenario(), 2, clock, sim_port=MavPort(stream, 2, "sim"),
                          pacing="lockstep", gc_mode="never", controller=StandInLaw(clock),
                          controller_out=StandInOutput(), log=lambda text: None)
        host = Host(loops + [fake, tcp], clock, "lockstep")
        data = {key.fd: key.data for key in host.sel.get_map().values()}
        assert data == {links[0].fds()[0]: 0, links[1].fds()[0]: 1, gcs.fds()[0]: -1,
                        stream.fds()[0]: -1}
        assert host._sim_watched == [True, True, False, False]
        assert [MavPort(l, 1).datagram_link for l in (links[0], sims[0], gcs, stream)] == [
            True, True, True, False]
    finally:
        for l in [*links, *sims, gcs, stream]:
            l.close()
