"""The router over real loopback links: right peers, GCS sees every vehicle, targeted messages."""
import time

import pytest

from mavlink_bridge import VEHICLE_BROADCAST_MSGIDS, NeighbourState, Router, open_link

from _bridge_helpers import drain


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
