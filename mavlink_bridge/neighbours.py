"""The newest neighbour state per sender, with its age: what a firmware's formation law reads."""
from __future__ import annotations

from .structs import NeighbourState


class NeighbourTable:
    """Preallocated for the scenario's vehicles (`sysids` in scenario order: index i ↔ sysids[i]).

    `update(ns)` keeps a sample only if it is newer (by the sender's `time_usec`) than the one held,
    so a late, reordered datagram never overwrites fresher data (counted in `stale`). Samples of
    system ids outside the table are counted in `unknown` and ignored.
    """

    def __init__(self, sysids) -> None:
        self.sysids = tuple(int(s) for s in sysids)
        self.index = {s: i for i, s in enumerate(self.sysids)}
        self.samples = [NeighbourState(s) for s in self.sysids]
        self.have = [False] * len(self.sysids)
        self.stale = 0
        self.unknown = 0
        self.updates = 0

    def reset(self) -> None:
        for i in range(len(self.have)):
            self.have[i] = False
        self.stale = self.unknown = self.updates = 0

    def update(self, ns: NeighbourState) -> bool:
        i = self.index.get(ns.sysid)
        if i is None:
            self.unknown += 1
            return False
        if self.have[i] and ns.time_usec <= self.samples[i].time_usec:
            self.stale += 1
            return False
        s = self.samples[i]
        s.time_usec = ns.time_usec
        s.e_m[:] = ns.e_m
        s.ftilde_m_s[:] = ns.ftilde_m_s
        s.edot_m_s[:] = ns.edot_m_s
        s.ftilde_dot_m_s2[:] = ns.ftilde_dot_m_s2
        s.theta_rad = ns.theta_rad
        s.topology = ns.topology
        s.valid = ns.valid
        self.have[i] = True
        self.updates += 1
        return True

    def get(self, sysid: int):
        """The newest sample of `sysid`, or None before its first."""
        i = self.index.get(sysid)
        return self.samples[i] if i is not None and self.have[i] else None

    def age_usec(self, sysid: int, now_usec: int):
        """now − the newest sample's time_usec, or None when nothing has arrived from `sysid`."""
        i = self.index.get(sysid)
        if i is None or not self.have[i]:
            return None
        return now_usec - self.samples[i].time_usec

    def fill_into(self, now_usec: int, max_age_usec: int, nbr, nbr_valid) -> int:
        """Fill the controller's inputs in place: `nbr` float64[N,4,3], `nbr_valid` bool[N].

        A vehicle is valid when a sample exists, is at most `max_age_usec` old and its sender
        says valid. Returns the number of valid rows."""
        k = 0
        for i, s in enumerate(self.samples):
            ok = self.have[i] and s.valid and (now_usec - s.time_usec) <= max_age_usec
            nbr_valid[i] = ok
            if ok:
                row = nbr[i]
                row[0] = s.e_m
                row[1] = s.ftilde_m_s
                row[2] = s.edot_m_s
                row[3] = s.ftilde_dot_m_s2
                k += 1
        return k
