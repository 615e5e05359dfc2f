"""Neighbour table: timeout drops a neighbour out of the graph, hearing it again brings it back."""
from __future__ import annotations

import math

import numpy as np

from firmware_py.runtime.neighbours import NeighbourGraph
from hil_tests.support.runtime_fakes import feed_tick, make_loop, neighbour


def _fill(g, now_us, adjacency):
    nbr = np.zeros((3, 4, 3))
    valid = np.zeros(3, dtype=bool)
    row = np.zeros(3)
    g.fill(now_us, adjacency, nbr, valid, row)
    return nbr, valid, row


A = np.array([[0.0, 1.0, 2.0], [1.0, 0.0, 1.0], [2.0, 1.0, 0.0]])


def test_silent_neighbour_drops_out_and_returns():
    g = NeighbourGraph([1, 2, 3], own_index=0, timeout_us=100_000)
    _, valid, row = _fill(g, 0, A)
    assert not valid.any() and (row == 0).all()  # never heard: not in the graph
    g.on_neighbour(neighbour(2, 1.0), 1_000)
    g.on_neighbour(neighbour(3, 2.0), 1_000)
    nbr, valid, row = _fill(g, 50_000, A)
    assert valid.tolist() == [False, True, True] and row.tolist() == [0.0, 1.0, 2.0]
    assert nbr[2, 0, 0] == 2.0
    g.on_neighbour(neighbour(2, 1.5), 90_000)  # 2 keeps talking, 3 goes silent
    _, valid, row = _fill(g, 101_000, A)  # 3 was last heard 100 ms ago: still in
    assert row.tolist() == [0.0, 1.0, 2.0]
    _, valid, row = _fill(g, 101_001, A)
    assert valid.tolist() == [False, True, False] and row.tolist() == [0.0, 1.0, 0.0]
    assert g.dropouts == 1
    g.on_neighbour(neighbour(3, 3.0), 150_000)
    nbr, valid, row = _fill(g, 150_000, A)
    assert row.tolist() == [0.0, 1.0, 2.0] and nbr[2, 0, 0] == 3.0
    assert g.returns == 3  # 2 and 3 joining, 3 coming back


def test_neighbour_in_failsafe_is_not_used():
    g = NeighbourGraph([1, 2, 3], own_index=1, timeout_us=100_000)
    g.on_neighbour(neighbour(1, 1.0, valid=False), 0)
    g.on_neighbour(neighbour(3, 1.0), 0)
    _, valid, row = _fill(g, 10, A)
    assert valid.tolist() == [False, False, True] and row.tolist() == [0.0, 0.0, 1.0]


def test_non_finite_or_stranger_neighbour_rejected_and_counted():
    g = NeighbourGraph([1, 2, 3], own_index=0, timeout_us=100_000)
    bad = neighbour(2, 1.0)
    bad.ftilde_m_s = [0.0, math.nan, 0.0]
    assert g.on_neighbour(bad, 0) is False and g.rejected == 1
    assert g.on_neighbour(neighbour(9), 0) is False and g.unknown_sender == 1
    assert g.on_neighbour(neighbour(1), 0) is False  # its own echo
    _, valid, _ = _fill(g, 1, A)
    assert not valid.any()


def test_a_row_is_judged_by_its_twelve_values_not_its_theta():
    """`on_row` (the receive path's values): a non-finite θ is kept for the coordination to
    drop, a non-finite value among the twelve rejects the row, finite values whose sum
    overflows are kept; `on_neighbour` is the same call."""
    g = NeighbourGraph([1, 2, 3], own_index=0, timeout_us=100_000)
    row = [0.1] * 12 + [math.nan]
    assert g.on_row(2, 0, row, True) is True
    big = [1e308] * 12 + [0.0]
    assert g.on_row(3, 0, big, True) is True and g.rejected == 0
    assert g.on_row(3, 1, [0.0] * 11 + [math.inf, 0.0], True) is False and g.rejected == 1
    nbr, valid, _ = _fill(g, 10, A)
    theta = np.zeros(3)
    g.fill(10, A, nbr, valid, np.zeros(3), theta)
    assert valid.tolist() == [False, True, True] and math.isnan(theta[1])
    assert nbr[2].ravel().tolist() == big[:12]


def test_loop_zeroes_adjacency_of_a_silent_neighbour():
    loop, clock, sim, law, _ = make_loop()  # UAV 1 of jsbsim-a: star about 1, a_12 = a_13 = 1
    timeout_ticks = loop.params.FW_NBR_TMO_MS * 1000 // 2000
    def nb(sysid, k):
        ns = neighbour(sysid, 0.5)
        ns.time_usec = k * 2000  # lockstep: a neighbour's age is simulator time
        return ns

    for k in range(5):
        sim.push_neighbour(nb(2, k))
        sim.push_neighbour(nb(3, k))
        feed_tick(loop, sim, clock, k)
    assert law.last_adj.tolist() == [0.0, 1.0, 1.0]
    assert law.last_nbr[1, 0, 0] == 0.5
    for k in range(5, 5 + timeout_ticks + 2):
        sim.push_neighbour(nb(2, k))
        feed_tick(loop, sim, clock, k)
    assert law.last_adj.tolist() == [0.0, 1.0, 0.0]
    assert law.last_valid.tolist() == [False, True, False]
    sim.push_neighbour(nb(3, 99))  # heard again (its tick-99 sample), used at tick 100
    feed_tick(loop, sim, clock, 100)
    assert law.last_adj.tolist() == [0.0, 1.0, 1.0]


def test_a_sample_of_the_current_tick_waits_for_the_next_tick():
    g = NeighbourGraph([1, 2, 3], own_index=0, timeout_us=100_000, strict=True)
    g.on_neighbour(neighbour(2, 1.0), 2000)  # tick 1 sample
    g.on_neighbour(neighbour(2, 2.0), 4000)  # tick 2 sample, same drain
    nbr, valid, _ = _fill(g, 4000, A)  # tick 2 uses tick 1's sample
    assert valid[1] and nbr[1, 0, 0] == 1.0
    nbr, valid, _ = _fill(g, 6000, A)
    assert nbr[1, 0, 0] == 2.0
    # a lone sample of the current tick: not heard yet
    g2 = NeighbourGraph([1, 2, 3], own_index=0, timeout_us=100_000, strict=True)
    g2.on_neighbour(neighbour(3, 1.0), 2000)
    _, valid, _ = _fill(g2, 2000, A)
    assert not valid.any()


def test_a_time_beyond_int64_is_refused_in_lockstep_and_unused_in_real_time():
    """MAVLink's time_usec is uint64; the table's stamps are int64. In lockstep the row's time is
    its stamp, so one of 2^63 or more is refused (counted as rejected): held, it would have made
    every later sample of that neighbour stale. In real time the stamp is the arrival."""
    def rows(t):  # the receive path's int64 of the uint64's bits
        return (1, np.array([2], np.int64), np.array([t], np.uint64).view(np.int64),
                np.ones(1, np.uint8), np.zeros((1, 13)))

    g = NeighbourGraph([1, 2, 3], own_index=0, timeout_us=100_000, strict=True)
    assert g.on_rows(*rows(2**63)) == 0 and g.rejected == 1
    assert g.on_rows(*rows(2**64 - 1)) == 0 and g.rejected == 2
    assert g.on_rows(*rows(2**63 - 1)) == 1 and g.received == 1
    assert g.on_row(2, 2**63, [0.0] * 13, True) is False and g.rejected == 3
    rt = NeighbourGraph([1, 2, 3], own_index=0, timeout_us=100_000)
    assert rt.on_rows(*rows(2**64 - 1), now_us=5_000) == 1
    _, valid, _ = _fill(rt, 6_000, A)
    assert valid.tolist() == [False, True, False]
