"""Issue 12, the formation is a contract (docs/design.md): a vehicle that is disarmed, in
failsafe, diverged, whose law failed, or that was told to leave publishes its neighbour state
invalid on that tick; receivers drop it at once (and on its timeout), from the consensus and the
path-parameter coordination, and take it back when it is valid again; a formation that falls
apart is reported to the GCS once."""
from __future__ import annotations

import numpy as np

from firmware_py.core.formation import ControlOutput, FormationController
from firmware_py.runtime import ports as P
from firmware_py.runtime.gcs_protocol import MODE_LEAVE as FORM_LEAVE_MODE
from firmware_py.runtime.neighbours import NeighbourGraph
from hil_tests.support.runtime_fakes import feed_tick, make_loop, neighbour, scenario, state


def _last_valid(sim):
    return sim.of("neighbour")[-1][2]


def _fly(loop, sim, clock, k0, k1, nbrs=()):
    for k in range(k0, k1):
        for sysid, valid in nbrs:
            ns = neighbour(sysid, 0.5, valid=valid)
            ns.time_usec = k * 2000
            ns.theta_rad = 0.001 * sysid
            sim.push_neighbour(ns)
        feed_tick(loop, sim, clock, k)


def test_disarmed_vehicle_publishes_invalid_and_valid_again_when_armed():
    loop, clock, sim, law, _ = make_loop()
    _fly(loop, sim, clock, 0, 3)
    assert _last_valid(sim) is True
    loop.on_command_long(sim, P.MAV_CMD_COMPONENT_ARM_DISARM, [0.0] + [0.0] * 6)
    _fly(loop, sim, clock, 3, 4)
    assert _last_valid(sim) is False  # the tick it is disarmed
    loop.on_command_long(sim, P.MAV_CMD_COMPONENT_ARM_DISARM, [1.0] + [0.0] * 6)
    _fly(loop, sim, clock, 4, 5)
    assert _last_valid(sim) is True


def test_a_rejoining_vehicle_publishes_invalid_until_its_law_has_it_in_its_slot():
    """controller.rejoin_gate_m: re-armed, the law is asked once to rejoin and says `joining`
    (as the core does); the NBR rows say invalid from that tick until it is not, the GCS is told
    both, once each, slot_joins counts the join, and the gate's opening is no second rejoin."""
    loop, clock, sim, law, _ = make_loop(gcs=True)
    law.joining = False
    plain_rejoin = law.request_rejoin

    def rejoin_with_gate():
        plain_rejoin()
        law.joining = True

    law.request_rejoin = rejoin_with_gate
    _fly(loop, sim, clock, 0, 3)
    loop.on_command_long(sim, P.MAV_CMD_COMPONENT_ARM_DISARM, [0.0] + [0.0] * 6)
    _fly(loop, sim, clock, 3, 5)
    loop.on_command_long(sim, P.MAV_CMD_COMPONENT_ARM_DISARM, [1.0] + [0.0] * 6)
    _fly(loop, sim, clock, 5, 6)
    assert law.rejoin_requests == 1 and law.joining
    assert _last_valid(sim) is False  # armed, flying the law, but not yet in its slot
    _fly(loop, sim, clock, 6, 10)
    assert _last_valid(sim) is False
    texts = [t for _, t in sim.of("statustext")]
    assert sum(t.startswith("joining ") and "m off: out until within 10 m" in t
               for t in texts) == 1
    assert loop.count.slot_joins == 0
    law.joining = False  # the law has it in its slot
    _fly(loop, sim, clock, 10, 13)
    assert _last_valid(sim) is True
    assert law.rejoin_requests == 1
    texts = [t for _, t in sim.of("statustext")]
    assert sum(t.startswith("in its slot at t=") for t in texts) == 1
    assert loop.count.slot_joins == 1


def test_the_joining_text_names_the_gate_in_effect_not_the_scenarios():
    """FORM_RJ_GATE set from a GCS (here the snapshot the loop reads) is the gate the law
    applies, so it is the one the GCS is told."""
    loop, clock, sim, law, _ = make_loop(gcs=True)
    assert loop.scenario.controller.rejoin_gate_m == 10.0
    loop.params.FORM_RJ_GATE = 25.0
    law.joining = False
    _fly(loop, sim, clock, 0, 2)
    law.joining = True
    _fly(loop, sim, clock, 2, 3)
    texts = [t for _, t in sim.of("statustext") if t.startswith("joining ")]
    assert len(texts) == 1 and texts[0].endswith("out until within 25 m")


def test_failsafe_vehicle_publishes_invalid():
    loop, clock, sim, law, _ = make_loop(pacing="realtime")
    for k in range(3):
        sim.push_state(state(1, k * 2000))
        loop.tick(None)
        clock.advance_us(2000)
    assert _last_valid(sim) is True
    clock.advance_us(loop.failsafe.timeout_us + 2000)  # no state for longer than the timeout
    loop.tick(None)
    assert loop.failsafe.active
    assert _last_valid(sim) is False


def test_diverged_law_publishes_invalid():
    loop, clock, sim, law, _ = make_loop()
    _fly(loop, sim, clock, 0, 2)
    assert _last_valid(sim) is True
    loop.cout.diverged = True  # the law latched a divergence (it holds wings level from now on)
    _fly(loop, sim, clock, 2, 3)
    assert _last_valid(sim) is False


def test_failed_law_publishes_invalid():
    loop, clock, sim, law, _ = make_loop()
    _fly(loop, sim, clock, 0, 2)
    law.raise_next = True
    _fly(loop, sim, clock, 2, 3)
    assert loop.count.errors == 1 and _last_valid(sim) is False
    law.raise_next = False
    _fly(loop, sim, clock, 3, 4)
    assert _last_valid(sim) is True


def test_leave_formation_mode_publishes_invalid_and_a_controller_mode_rejoins():
    loop, clock, sim, law, _ = make_loop(gcs=True)
    rejoins = []
    law.request_rejoin = lambda: rejoins.append(loop.ticks)
    loop._sync_on = True  # as for a law with controller.path_sync = consensus
    plain_update = law.update
    law.update = lambda *a, nbr_theta=None: plain_update(*a)
    _fly(loop, sim, clock, 0, 2)
    flag = P.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
    loop.on_command_long(sim, P.MAV_CMD_DO_SET_MODE,
                         [float(flag), float(FORM_LEAVE_MODE)] + [0.0] * 5)
    assert sim.of("command_ack")[-1][1] == P.MAV_RESULT_ACCEPTED
    assert loop.in_formation is False
    _fly(loop, sim, clock, 2, 3)
    assert _last_valid(sim) is False
    assert any("left formation" in t for _, t in sim.of("statustext"))  # gcs_protocol's words
    assert rejoins == []
    loop.on_command_long(sim, P.MAV_CMD_DO_SET_MODE, [float(flag), 1.0] + [0.0] * 5)  # backstepping
    assert loop.in_formation is True
    _fly(loop, sim, clock, 3, 4)
    assert _last_valid(sim) is True
    assert len(rejoins) == 1  # the law is asked once to rejoin where the vehicle is


def test_leave_formation_mode_is_reported_in_the_heartbeat():
    loop, clock, sim, law, gports = make_loop(gcs=True)
    loop.set_in_formation(False)
    _fly(loop, sim, clock, 0, 1)
    assert gports[0].of("heartbeat")[-1][1] == FORM_LEAVE_MODE


def test_receiver_drops_an_invalid_neighbour_at_once_and_takes_it_back():
    g = NeighbourGraph([1, 2, 3], own_index=0, timeout_us=100_000, strict=True)
    A = np.array([[0.0, 1.0, 1.0], [1.0, 0.0, 1.0], [1.0, 1.0, 0.0]])
    nbr, valid, row, th = np.zeros((3, 4, 3)), np.zeros(3, bool), np.zeros(3), np.zeros(3)
    for sysid in (2, 3):
        ns = neighbour(sysid, 1.0)
        ns.theta_rad = 0.1 * sysid
        g.on_neighbour(ns, 2000)
    g.fill(4000, A, nbr, valid, row, th)
    assert valid.tolist() == [False, True, True] and th.tolist() == [0.0, 0.2, 0.30000000000000004]
    bad = neighbour(2, 1.0, valid=False)
    bad.theta_rad = 5.0
    g.on_neighbour(bad, 4000)
    g.fill(6000, A, nbr, valid, row, th)  # the first tick that uses its tick-2 sample
    assert valid.tolist() == [False, False, True] and row.tolist() == [0.0, 0.0, 1.0]
    # the law drops it from the consensus and from the coordination: with a_12 = 0 its θ is unused
    sc = scenario("jsbsim-b")
    v = sc.vehicles[0]
    own = np.array([*v.position_m, v.psi_rad, v.gamma_rad, v.airspeed_m_s])
    outs = []
    for theta_1 in (th[1], th[1] + 99.0):  # the dropped neighbour's θ, and any other value
        c = FormationController(sc, 0, "backstepping")
        out = ControlOutput()
        th_in = th.copy()
        th_in[1] = theta_1
        c.update(2_000_000, own, nbr, valid, row, out, nbr_theta=th_in)
        outs.append(out.O.copy())
    assert out.theta_sync_rad_s != 0.0  # the coordination ran (neighbour 2)
    assert np.array_equal(outs[0], outs[1])  # and did not read neighbour 1's θ
    good = neighbour(2, 1.0)
    good.theta_rad = 0.2
    g.on_neighbour(good, 6000)
    g.fill(8000, A, nbr, valid, row, th)
    assert valid.tolist() == [False, True, True] and th[1] == 0.2


def test_split_formation_is_reported_once_and_when_whole_again():
    # jsbsim-a starts on a star about UAV 1: UAV 1 leaving splits 2 from 3
    loop, clock, sim, law, _ = make_loop(sysid=2)
    _fly(loop, sim, clock, 0, 5, nbrs=[(1, True), (3, True)])
    assert loop.formation_groups == 1
    _fly(loop, sim, clock, 5, 40, nbrs=[(1, False), (3, True)])
    assert loop.formation_groups == 2
    texts = [t for _, t in sim.of("statustext")]
    assert texts.count("formation split into 2 groups") == 1
    assert law.last_adj.tolist() == [0.0, 0.0, 0.0]  # the star's only edge of UAV 2 is to UAV 1
    _fly(loop, sim, clock, 40, 60, nbrs=[(1, True), (3, True)])
    texts = [t for _, t in sim.of("statustext")]
    assert texts.count("formation split into 2 groups") == 1
    assert texts.count("formation whole again") == 1
    assert loop.formation_groups == 1 and law.last_adj.tolist() == [1.0, 0.0, 0.0]


def test_split_groups_counts_components_without_allocating():
    g = NeighbourGraph([1, 2, 3, 4], own_index=0, timeout_us=100_000)
    chain = np.array([[0, 1, 0, 0], [1, 0, 1, 0], [0, 1, 0, 1], [0, 0, 1, 0]], dtype=float)
    g.present[:] = [False, True, True, True]
    assert g.split_groups(chain, True) == 1
    g.present[:] = [False, False, True, True]  # 2 gone: {1}, {3, 4}
    assert g.split_groups(chain, True) == 2
    assert g.split_groups(chain, False) == 1  # this one out too: only {3, 4}
    g.present[:] = [False, False, False, False]
    assert g.split_groups(chain, False) == 0


def test_a_gap_longer_than_the_failsafe_timeout_rejoins_instead_of_sub_stepping():
    loop, clock, sim, law, _ = make_loop()
    rejoins = []
    law.request_rejoin = lambda: rejoins.append(loop.ticks)
    _fly(loop, sim, clock, 0, 3)
    calls = law.calls
    gap_ticks = loop.failsafe.timeout_us // 2000 + 50  # a state stop longer than the failsafe's
    _fly(loop, sim, clock, 3 + gap_ticks, 4 + gap_ticks)
    assert rejoins == [loop.ticks - 1]  # asked once, on the tick the states came back
    assert law.calls == calls + 1 and loop.count.gap_substeps == 0  # no coarse catch-up
    _fly(loop, sim, clock, 4 + gap_ticks, 4 + gap_ticks + 20)  # a short gap (20 ms) still
    _fly(loop, sim, clock, 4 + gap_ticks + 30, 4 + gap_ticks + 31)  # sub-steps
    assert len(rejoins) == 1 and loop.count.gap_substeps == 10  # 11 ticks: 10 extra sub-steps


def test_a_restarted_simulator_is_refused_in_one_clear_line():
    loop, clock, sim, law, _ = make_loop()
    _fly(loop, sim, clock, 1000, 1010)  # flying at t ≈ 2 s
    for k in range(5):  # a new simulator: its time starts again at 0
        sim.push_state(state(1, k * 2000))
        loop.poll()
    assert not loop.have_new_state  # refused: nothing for the law to step on
    texts = [t for _, t in sim.of("statustext") if t.startswith("state time ")]
    assert texts == ["state time 2->0 s: sim restarted? refused"], texts
    assert loop.count.stale_states == 5


def test_a_joining_hub_counts_the_groups_its_neighbours_see():
    """jsbsim-a's star about UAV 1: while UAV 1 is back but not yet in its slot its NBR rows say
    invalid, so 2 and 3 are apart; UAV 1 counts itself out as they do, and whole again once in."""
    loop, clock, sim, law, _ = make_loop(sysid=1)
    law.joining = False
    _fly(loop, sim, clock, 0, 5, nbrs=[(2, True), (3, True)])
    assert loop.formation_groups == 1
    law.joining = True
    _fly(loop, sim, clock, 5, 10, nbrs=[(2, True), (3, True)])
    assert loop.formation_groups == 2
    assert [t for _, t in sim.of("statustext")].count("formation split into 2 groups") == 1
    law.joining = False
    _fly(loop, sim, clock, 10, 15, nbrs=[(2, True), (3, True)])
    assert loop.formation_groups == 1
    assert [t for _, t in sim.of("statustext")].count("formation whole again") == 1
