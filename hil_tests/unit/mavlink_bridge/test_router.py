"""The router over real loopback links: right peers, GCS sees every vehicle, targeted messages."""
import time

import pytest

from firmware_py.base.structs import NeighbourState
from hil_tests.support.bridge_helpers import drain
from hil_tests.support.processes import wait_for
from mavlink_bridge import VEHICLE_BROADCAST_MSGIDS, Router, open_link


def _pump(router, timeout_s=0.5):
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        router.poll(timeout_s=0.01)


@pytest.fixture
def fleet():
    """Simulator side: one udpin per vehicle + a GCS output; firmware side: one udpout each."""
    n = 3
    sim_links = [open_link("udpin:127.0.0.1:0", sysid=250, compid=1) for _ in range(n)]
    gcs = open_link("udpin:127.0.0.1:0", sysid=255, compid=190)  # the ground station itself
    gcs_out = open_link(f"udpout:127.0.0.1:{gcs.local_port}", sysid=250, compid=1)
    fws = [open_link(f"udpout:127.0.0.1:{sl.local_port}", sysid=i + 1, compid=1)
           for i, sl in enumerate(sim_links)]
    router = Router()
    for i, sl in enumerate(sim_links):
        router.add_link(sl, name=f"vehicle{i + 1}", broadcast_msgids=VEHICLE_BROADCAST_MSGIDS)
    router.add_link(gcs_out, name="gcs")
    yield sim_links, fws, gcs, gcs_out, router
    router.close()
    for ln in sim_links + fws + [gcs, gcs_out]:
        ln.close()


def test_gcs_sees_every_vehicles_heartbeat_and_vehicles_do_not(fleet):
    sim_links, fws, gcs, gcs_out, router = fleet
    for fw in fws:
        fw.send_heartbeat()
    _pump(router, 0.3)
    got = drain(gcs, lambda o: len(o) >= 3)
    assert sorted(m.get_srcSystem() for m in got if m.get_type() == "HEARTBEAT") == [1, 2, 3]
    for fw in fws:  # heartbeats are not in the vehicles' broadcast filter
        assert fw.recv_all() == []


def test_neighbour_states_reach_every_other_vehicle_and_the_gcs(fleet):
    sim_links, fws, gcs, gcs_out, router = fleet
    for i, fw in enumerate(fws):
        n = NeighbourState(i + 1)
        n.time_usec = 1000 + i
        fw.send_neighbour(n)
    _pump(router, 0.3)
    for i, fw in enumerate(fws):
        got = drain(fw, lambda o: len(o) >= 2)
        assert sorted(m.get_srcSystem() for m in got) == sorted({1, 2, 3} - {i + 1})
    got = drain(gcs, lambda o: len(o) >= 3)
    assert sorted(m.get_srcSystem() for m in got) == [1, 2, 3]
    assert router.forwarded == 3 * 3


def test_targeted_message_goes_only_to_its_system(fleet):
    sim_links, fws, gcs, gcs_out, router = fleet
    for fw in fws:
        fw.send_heartbeat()
    _pump(router, 0.3)
    drain(gcs, lambda o: len(o) >= 3)
    # the GCS asks vehicle 2 for its parameters: only firmware 2 gets it
    gcs.send(gcs.mav.param_request_list_encode(2, 1))
    _pump(router, 0.3)
    assert [m.get_type() for m in drain(fws[1], lambda o: len(o) >= 1)] == ["PARAM_REQUEST_LIST"]
    assert fws[0].recv_all() == [] and fws[2].recv_all() == []
    # a target nobody has been heard from goes nowhere and is counted
    gcs.send(gcs.mav.param_request_list_encode(42, 1))
    _pump(router, 0.3)
    assert router.no_route == 1
    assert all(fw.recv_all() == [] for fw in fws)


def test_message_addressed_to_all_systems_reaches_every_vehicle_through_its_filter(fleet):
    """target_system 0 of a message type that has a target = every system (MAVProxy sends its
    first FTP open, GET_HOME_POSITION and stream requests so): past the vehicles' broadcast
    filter, which is for untargeted per-tick traffic."""
    sim_links, fws, gcs, gcs_out, router = fleet
    for fw in fws:
        fw.send_heartbeat()
    _pump(router, 0.3)
    drain(gcs, lambda o: len(o) >= 3)
    gcs.send(gcs.mav.command_long_encode(0, 0, 410, 0, 0, 0, 0, 0, 0, 0, 0))
    _pump(router, 0.3)
    for fw in fws:
        assert [m.get_type() for m in drain(fw, lambda o: len(o) >= 1)] == ["COMMAND_LONG"]
    gcs.send(gcs.mav.heartbeat_encode(6, 8, 0, 0, 4))  # untargeted: still filtered
    _pump(router, 0.3)
    assert all(fw.recv_all() == [] for fw in fws)


def test_route_does_not_send_back_to_the_source(fleet):
    sim_links, fws, gcs, gcs_out, router = fleet
    n = NeighbourState(1)
    fws[0].send_neighbour(n)
    _pump(router, 0.3)
    assert fws[0].recv_all() == []
    assert sim_links[0].counters.msgs_out == 0


def test_broadcast_from_limits_a_link_to_its_neighbours():
    sims = [open_link("udpin:127.0.0.1:0", sysid=250, compid=1) for _ in range(3)]
    fws = [open_link(f"udpout:127.0.0.1:{s.local_port}", sysid=i + 1, compid=1)
           for i, s in enumerate(sims)]
    router = Router()
    try:
        # a chain 1 – 2 – 3: vehicle 1 hears only 2, vehicle 3 only 2, vehicle 2 both
        for s, nbrs in zip(sims, ({2}, {1, 3}, {2})):
            router.add_link(s, broadcast_msgids=VEHICLE_BROADCAST_MSGIDS, broadcast_from=nbrs)
        for i, fw in enumerate(fws):
            fw.send_neighbour(NeighbourState(i + 1))
        _pump(router, 0.3)
        heard = [sorted(m.get_srcSystem() for m in drain(fw, lambda o: False, 0.2)) for fw in fws]
        assert heard == [[2], [1, 3], [2]]
    finally:
        router.close()
        for ln in sims + fws:
            ln.close()


def _poll_until(router, pred, timeout_s=3.0, step_s=0.05):
    deadline = time.monotonic() + timeout_s
    while not pred() and time.monotonic() < deadline:
        router.poll(timeout_s=step_s)
    return pred()


def _fd_open(fd) -> bool:
    import os

    try:
        os.fstat(fd)
        return True
    except OSError:
        return False


def test_tcpin_endpoint_routes_both_ways_across_client_reconnects():
    """A GCS on a `tcpin` router endpoint (its fds change as clients come and go) and a vehicle
    on a udp one: frames cross both ways, a client leaving and another coming still works, a
    waiting poll wakes for the TCP side, and nothing is left open."""
    sim = open_link("udpin:127.0.0.1:0", sysid=250, compid=1)
    fw = open_link(f"udpout:127.0.0.1:{sim.local_port}", sysid=1, compid=1)
    server = open_link("tcpin:127.0.0.1:0", sysid=250, compid=1)
    router = Router()
    router.add_link(sim, name="vehicle1", broadcast_msgids=VEHICLE_BROADCAST_MSGIDS)
    router.add_link(server, name="gcs-tcp")
    clients = []
    fds = set(sim.fds()) | set(fw.fds()) | set(server.fds())
    try:
        for k in range(2):  # the first client leaves, a second one comes
            gcs = open_link(f"tcp:127.0.0.1:{server.local_port}", sysid=255, compid=190)
            clients.append(gcs)
            fds |= set(gcs.fds())
            assert _poll_until(router, lambda: len(server.fds()) == 2), server.fds()
            fds |= set(server.fds())
            # vehicle → GCS over TCP: its heartbeat and neighbour state, in order
            fw.send_heartbeat()
            nbr = NeighbourState(1)
            nbr.time_usec = 1000 + k
            fw.send_neighbour(nbr)
            got = []

            def gcs_got_two(gcs=gcs, got=got):
                gcs.poll(lambda msg, st: got.append((msg, st)))
                return len(got) >= 2

            assert _poll_until(router, gcs_got_two), got
            assert [m.get_type() for m, _ in got] == ["HEARTBEAT", "DEBUG_FLOAT_ARRAY"]
            assert got[1][1].time_usec == 1000 + k and got[1][0].get_srcSystem() == 1
            # GCS → vehicle: a request targeted at system 1 and a broadcast neighbour state;
            # a router waiting in poll wakes for the TCP client's bytes (not after its timeout)
            gcs.send(gcs.mav.param_request_list_encode(1, 1))
            gcs.send_neighbour(NeighbourState(255))
            t0 = time.monotonic()
            router.poll(timeout_s=2.0)
            woke_s = time.monotonic() - t0
            got_fw = drain(fw, lambda o: len(o) >= 2)
            assert [m.get_type() for m in got_fw] == ["PARAM_REQUEST_LIST", "DEBUG_FLOAT_ARRAY"]
            assert all(m.get_srcSystem() == 255 for m in got_fw)
            assert woke_s < 1.0, f"poll slept {woke_s:.2f} s with TCP input waiting"
            gcs.close()
            # the server side notices the client left and closes its end
            assert _poll_until(router, lambda: len(server.fds()) == 1), server.fds()
        assert server.counters.msgs_in == 4 and server.counters.msgs_out == 4
        assert server.counters.truncated == 0 and server.counters.rejected() == 0
        # with no client, frames for the TCP side are counted, not an error
        fw.send_heartbeat()
        assert _poll_until(router, lambda: server.counters.tx_dropped["no_peer"] >= 1)
    finally:
        router.close()
        for ln in [sim, fw, server, *clients]:
            ln.close()
    assert not any(_fd_open(fd) for fd in fds), sorted(fd for fd in fds if _fd_open(fd))


def test_filtered_forwarding_is_not_counted_as_loss_but_real_loss_is():
    """As in the simulator: vehicle links (udpin, speaking as the vehicle, compid 51) receive
    only the other vehicle's DEBUG_FLOAT_ARRAY, with its original sequence numbers. Each
    firmware sends HEARTBEAT, NBR and its answer (SERVO_OUTPUT_RAW, HIL_ACTUATOR_CONTROLS) per
    tick, so the NBR forwarded skip three numbers each time: `seq_gaps_forwarded`, not loss.
    A state datagram to firmware 1 really lost (a proxy drops it) is `seq_gaps` of its direct
    peer, the simulator."""
    from firmware_py.base.structs import ActuatorCommand, VehicleState
    from hil_tests.support.lossy_proxy import DOWN, LossyProxy

    ticks, lost_tick = 20, 10
    sims = [open_link("udpin:127.0.0.1:0", sysid=v, compid=51, allowed_sysids=(v,))
            for v in (1, 2)]
    links = list(sims)
    router = Router()
    with LossyProxy() as proxy:
        try:
            port1 = proxy.add_route(sims[0].local_port)
            fws = [open_link(f"udpout:127.0.0.1:{port}", sysid=v, compid=1, peer_sysids=(v,))
                   for v, port in ((1, port1), (2, sims[1].local_port))]
            links += fws
            for s in sims:
                router.add_link(s, broadcast_msgids=VEHICLE_BROADCAST_MSGIDS)
            states = [VehicleState(v) for v in (1, 2)]
            for fw in fws:  # as the simulator does: no forwarding before it heard every firmware
                fw.send_heartbeat()
            assert _poll_until(router, lambda: all(s.peer is not None for s in sims))
            nbr_in = [0, 0]
            for k in range(ticks):
                for v, fw in ((1, fws[0]), (2, fws[1])):
                    with fw.hold():  # one datagram: heartbeat, neighbour state, answer
                        fw.send_heartbeat()
                        nbr = NeighbourState(v)
                        nbr.time_usec = k
                        fw.send_neighbour(nbr)
                        cmd = ActuatorCommand(v)
                        cmd.time_usec = k
                        fw.send_actuator(cmd)
                want = 1 + 4 * (k + 1)
                assert _poll_until(router, lambda want=want: all(
                    s.counters.msgs_in == want for s in sims)), [s.counters.msgs_in for s in sims]
                lost = k == lost_tick
                if lost:
                    # The NBR the router just forwarded to firmware 1 must be through the proxy
                    # before the cut, or a loaded machine drops it too: the cut is for the state
                    # datagram alone. Received is not enough: a datagram read but still in the
                    # proxy's send heap is dropped by the cut as well (a CI run counted 2).
                    wait_for(lambda: (proxy.counters()["routes"][0][DOWN]["forwarded"]
                                      == sims[0].counters.datagrams_out), 3.0, 0.005,
                             what="the proxy passing on every datagram sent to firmware 1")
                    proxy.block(DOWN)
                for s, st in zip(sims, states):
                    st.time_usec = k
                    s.send_state(st)  # the forwarded NBR leave ahead of it, in one datagram
                if lost:
                    deadline = time.monotonic() + 3.0
                    while (proxy.counters()["total"]["down"]["dropped"] < 1
                           and time.monotonic() < deadline):
                        time.sleep(0.005)
                    assert proxy.counters()["total"]["down"]["dropped"] == 1
                    proxy.block(DOWN, on=False)
                for i, fw in enumerate(fws):
                    if not (lost and i == 0):
                        got = drain(fw, lambda o: any(m.get_type() == "HIL_STATE_QUATERNION"
                                                      for m in o))
                        types = [m.get_type() for m in got]
                        assert types[-2:] == ["LOCAL_POSITION_NED_COV", "HIL_STATE_QUATERNION"]
                        assert got[-1].time_usec == k, (k, i, types)
                        nbr_in[i] += types.count("DEBUG_FLOAT_ARRAY")
            # Router.poll flushes the forwarded NBR as soon as it routed them: the lost datagram
            # held only firmware 1's state; every NBR arrived.
            assert nbr_in == [ticks, ticks]
            c1, c2 = fws[0].counters, fws[1].counters
            # Firmware 2 lost nothing: its simulator's sequence is whole; the other firmware's
            # NBR skip its HEARTBEAT and answer (3 numbers) on every tick after the first:
            # filtering, counted apart.
            assert c2.seq_gaps == 0
            assert c2.seq_gaps_forwarded == 3 * (ticks - 1)
            # Firmware 1 lost one datagram, its simulator's 2 state frames: real loss on the link
            assert c1.seq_gaps == 2
            assert c1.seq_gaps_forwarded == 3 * (ticks - 1)
            # the simulator side hears each firmware directly and whole
            assert all(s.counters.seq_gaps == s.counters.seq_gaps_forwarded == 0 for s in sims)
        finally:
            router.close()
            for ln in links:
                ln.close()
