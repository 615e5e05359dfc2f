"""Neighbour table of one firmware: the newest NeighbourState per vehicle and its age.

`fill(time_usec, adjacency, own_index, nbr, nbr_valid, adjacency_row)` writes what the formation
law takes: the neighbours' published rows `nbr[N,4,3]`, `nbr_valid[N]` and the adjacency row of
the current topology with the entries of silent neighbours zeroed. A neighbour is silent when it
has not been heard for longer than `timeout_us` (`firmware.neighbour_timeout_ms`, 100 ms by
default) on the firmware's own clock, or has never been heard, or says it is invalid (in
failsafe); it drops out of the graph and comes back the tick it is heard again. Drop-outs and
returns are counted.
"""
from __future__ import annotations

import numpy as np


class NeighbourGraph:
    def __init__(self, sysids: list[int], own_index: int, timeout_us: int) -> None:
        self.n = len(sysids)
        self.index_of = {s: i for i, s in enumerate(sysids)}
        self.own_index = own_index
        self.timeout_us = int(timeout_us)
        self.rows = np.zeros((self.n, 4, 3))
        self.heard_us = np.zeros(self.n, dtype=np.int64)
        self.ever_heard = np.zeros(self.n, dtype=bool)
        self.sender_valid = np.zeros(self.n, dtype=bool)
        self.present = np.zeros(self.n, dtype=bool)  # in the graph as of the last fill
        self.received = 0
        self.unknown_sender = 0
        self.rejected = 0
        self.dropouts = 0
        self.returns = 0

    def on_neighbour(self, ns, now_us: int) -> bool:
        """Store a NeighbourState heard at `now_us`. False (and counted) for a stranger, itself,
        or a non-finite sample."""
        i = self.index_of.get(ns.sysid)
        if i is None or i == self.own_index:
            self.unknown_sender += 1
            return False
        r = self.rows[i]
        e, f, ed, fd = ns.e_m, ns.ftilde_m_s, ns.edot_m_s, ns.ftilde_dot_m_s2
        for k in range(3):
            a, b, c, d = e[k], f[k], ed[k], fd[k]
            # x - x == 0 only for finite x: a cheap finiteness test on plain floats.
            if a - a != 0.0 or b - b != 0.0 or c - c != 0.0 or d - d != 0.0:
                self.rejected += 1
                return False
        for k in range(3):
            r[0, k] = e[k]
            r[1, k] = f[k]
            r[2, k] = ed[k]
            r[3, k] = fd[k]
        self.heard_us[i] = now_us
        self.ever_heard[i] = True
        self.sender_valid[i] = bool(ns.valid)
        self.received += 1
        return True

    def fill(self, now_us: int, adjacency, nbr: np.ndarray, nbr_valid: np.ndarray,
             adjacency_row: np.ndarray) -> int:
        """Fill the law's inputs; returns how many neighbours are in the graph."""
        own = self.own_index
        nbr[...] = self.rows
        count = 0
        for j in range(self.n):
            if j == own:
                nbr_valid[j] = False
                adjacency_row[j] = 0.0
                continue
            ok = (self.ever_heard[j] and self.sender_valid[j]
                  and now_us - self.heard_us[j] <= self.timeout_us)
            if ok != self.present[j]:
                if ok:
                    self.returns += 1
                else:
                    self.dropouts += 1
                self.present[j] = ok
            nbr_valid[j] = ok
            adjacency_row[j] = adjacency[own, j] if ok else 0.0
            count += ok
        return count
