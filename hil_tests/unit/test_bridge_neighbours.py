"""NeighbourTable: newest sample per sender by time_usec, ages, fills the controller inputs."""
import numpy as np

from mavlink_bridge import NeighbourState, NeighbourTable


def _ns(sysid, t, e0=0.0, valid=True):
    n = NeighbourState(sysid)
    n.time_usec = t
    n.e_m = [e0, 0.0, 0.0]
    n.valid = valid
    return n


def test_newest_by_time_wins_and_late_samples_are_counted_stale():
    tab = NeighbourTable([1, 2, 3])
    assert tab.get(2) is None and tab.age_usec(2, 0) is None
    assert tab.update(_ns(2, 4000, e0=1.0))
    assert not tab.update(_ns(2, 2000, e0=9.0))  # reordered datagram: older
    assert not tab.update(_ns(2, 4000, e0=9.0))  # duplicate
    assert tab.get(2).e_m[0] == 1.0 and tab.stale == 2
    assert tab.update(_ns(2, 6000, e0=2.0)) and tab.get(2).e_m[0] == 2.0
    assert tab.age_usec(2, 10000) == 4000
    assert not tab.update(_ns(9, 1)) and tab.unknown == 1


def test_table_copies_so_the_links_buffer_can_be_reused():
    tab = NeighbourTable([1])
    n = _ns(1, 10, e0=3.0)
    tab.update(n)
    n.e_m[0] = 99.0
    assert tab.get(1).e_m[0] == 3.0


def test_fill_into_respects_age_and_valid():
    tab = NeighbourTable([1, 2, 3])
    tab.update(_ns(1, 1000, e0=1.0))
    tab.update(_ns(2, 9000, e0=2.0))
    tab.update(_ns(3, 9000, e0=3.0, valid=False))
    nbr = np.zeros((3, 4, 3))
    valid = np.zeros(3, dtype=bool)
    k = tab.fill_into(10000, 4000, nbr, valid)
    assert k == 1 and valid.tolist() == [False, True, False] and nbr[1, 0, 0] == 2.0
    tab.reset()
    assert tab.get(1) is None
