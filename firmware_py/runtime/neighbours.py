"""Neighbour table of one firmware: the newest NeighbourState per vehicle and its age.

`fill(time_usec, adjacency, own_index, nbr, nbr_valid, adjacency_row)` writes what the formation
law takes: the neighbours' published rows `nbr[N,4,3]`, `nbr_valid[N]` and the adjacency row of
the current topology with the entries of silent neighbours zeroed. A neighbour is silent when it
has not been heard for longer than `timeout_us` (`firmware.neighbour_timeout_ms`, 100 ms by
default) on the firmware's own clock, or has never been heard, or says it is invalid (in
failsafe); it drops out of the graph and comes back the tick it is heard again. Drop-outs and
returns are counted.

A sample only counts from a later tick on: `fill(now)` uses, per neighbour, the newest sample
stamped before `now`. In lockstep (stamps = the senders' tick times) a neighbour that computes
tick k before this vehicle has processed its own state k may have its tick-k sample forwarded in
the same drain as its tick-(k−1) one; the law must still see the tick-(k−1) one, as in the
in-process loop, or the flight would depend on process scheduling. So each neighbour has the
row in use and one staged row (the newest sample, not yet old enough).

A sample comes in as the receive path's values (`on_row`: the link's neighbour sink hands each
accepted NBR straight to it, docs/mavlink.md) or as a NeighbourState (`on_neighbour`, the same
checks).

Each row's θ_j (the NBR `theta_rad`) is kept beside it and written to `nbr_theta[N]` when `fill`
is given one: the path-parameter coordination (core/coordination.py) uses it with the same
validity and weights as the consensus. A non-finite θ_j does not drop the row here (the paper's
law does not use θ_j); the coordination drops that neighbour and counts it.

The formation is a contract (docs/design.md): a sender that is disarmed, in failsafe, diverged or
told to leave publishes `valid = False` and is dropped from the graph on the tick its sample is
used, like one that times out. `split_groups(adjacency, own_in)` counts the connected groups of
the formation as this vehicle sees it (itself if it flies the formation, and every vehicle heard
valid and fresh at the last fill), over the current topology: more than one group means the
formation has fallen apart (vehicle.py tells the GCS once).
"""
from __future__ import annotations

import numpy as np


class NeighbourGraph:
    """The table itself. Per-neighbour state is plain Python (lists of ints, bools and floats,
    one preallocated 12-float list per row): the per-message and per-tick work reads and writes
    no numpy scalar; `fill` writes the law's arrays with one assignment each. `present` (who was
    in the graph at the last fill) stays a numpy array: split_groups and the tests read it."""

    def __init__(self, sysids: list[int], own_index: int, timeout_us: int,
                 strict: bool = False) -> None:
        n = self.n = len(sysids)
        self.index_of = {s: i for i, s in enumerate(sysids)}
        self.own_index = own_index
        self.timeout_us = int(timeout_us)
        # strict (lockstep, stamps are tick times): only samples stamped before `now` are used;
        # else (real time, stamps are arrival times) samples stamped up to `now`.
        self.strict = bool(strict)
        # rows as the law takes them, flat: e (3), f̃ (3), ė (3), f̃̇ (3)
        self.rows = [[0.0] * 12 for _ in range(n)]    # the row in use
        self.heard_us = [0] * n
        self.staged = [[0.0] * 12 for _ in range(n)]  # the newest sample, not yet in use
        self.staged_us = [0] * n
        self.staged_valid = [False] * n
        self.has_staged = [False] * n
        self.ever_heard = [False] * n
        self.sender_valid = [False] * n
        self.present = np.zeros(n, dtype=bool)  # in the graph as of the last fill
        self.theta = [0.0] * n         # θ_j of the row in use
        self.staged_theta = [0.0] * n  # θ_j of the staged row
        self._valid = [False] * n  # fill's scratch: nbr_valid and the adjacency row
        self._arow = [0.0] * n
        self._nbr = None  # the last `nbr` filled and its [N, 12] view (None: not viewable)
        self._nbr_flat = None
        self._alive = np.zeros(n, dtype=bool)  # split_groups: vertices, and visited marks
        self._seen = np.zeros(n, dtype=bool)
        self._stack = np.zeros(n, dtype=np.int64)
        self.received = 0
        self.unknown_sender = 0
        self.rejected = 0
        self.stale = 0  # older than the sample held: dropped
        self.dropouts = 0
        self.returns = 0

    def on_neighbour(self, ns, now_us: int) -> bool:
        """Store a NeighbourState heard at `now_us`: `on_row` of its fields."""
        return self.on_row(ns.sysid, now_us, [*ns.e_m, *ns.ftilde_m_s, *ns.edot_m_s,
                                              *ns.ftilde_dot_m_s2, ns.theta_rad], ns.valid)

    def on_row(self, sysid: int, now_us: int, row, valid) -> bool:
        """Store the NBR row of `sysid` heard at `now_us`: row = e (3), f̃ (3), ė (3), f̃̇ (3), θ
        (the receive path's values, rx_kernel's NBR layout). False (and counted) for a
        stranger, itself, or a non-finite value among the twelve (θ is the coordination's to
        judge)."""
        i = self.index_of.get(sysid)
        if i is None or i == self.own_index:
            self.unknown_sender += 1
            return False
        tot = sum(row)
        if tot - tot != 0.0:  # x - x == 0 only for finite x
            # a non-finite element, or finite ones whose sum overflows: decide element-wise
            for k in range(12):
                a = row[k]
                if a - a != 0.0:
                    self.rejected += 1
                    return False
        has = self.has_staged[i]
        if ((has and now_us < self.staged_us[i])
                or (self.ever_heard[i] and now_us < self.heard_us[i])):
            # Older than a sample already held (lockstep stamps: a duplicate of an earlier tick,
            # e.g. re-sent with a lost answer, arriving late): it must not replace a newer one.
            self.stale += 1
            return False
        if has and self.staged_us[i] < now_us:
            self._promote(i)  # the staged sample is older than this one: it becomes the row
        self.staged[i][:] = row[:12]
        self.staged_us[i] = now_us
        self.staged_theta[i] = row[12]
        self.staged_valid[i] = bool(valid)
        self.has_staged[i] = True
        self.received += 1
        return True

    def _promote(self, i: int) -> None:
        # the two preallocated rows change places: the staged one is in use, the old one is the
        # next stage (its content is dead until a sample is staged into it)
        self.rows[i], self.staged[i] = self.staged[i], self.rows[i]
        self.theta[i] = self.staged_theta[i]
        self.heard_us[i] = self.staged_us[i]
        self.sender_valid[i] = self.staged_valid[i]
        self.ever_heard[i] = True
        self.has_staged[i] = False

    def _write_rows(self, nbr: np.ndarray) -> None:
        """nbr[N, 4, 3] = the rows in use, in one assignment through a cached [N, 12] view."""
        if nbr is not self._nbr:
            self._nbr = nbr
            try:
                flat = nbr.view()
                flat.shape = (self.n, 12)  # raises rather than copy (a non-contiguous nbr)
            except (AttributeError, ValueError):
                flat = None
            self._nbr_flat = flat
        flat = self._nbr_flat
        if flat is not None:
            flat[...] = self.rows
        else:
            nbr[...] = np.reshape(self.rows, nbr.shape)

    def fill(self, now_us: int, adjacency, nbr: np.ndarray, nbr_valid: np.ndarray,
             adjacency_row: np.ndarray, nbr_theta: np.ndarray | None = None) -> int:
        """Fill the law's inputs (and the neighbours' θ_j into `nbr_theta`, if given); returns how
        many neighbours are in the graph."""
        own = self.own_index
        has, sus = self.has_staged, self.staged_us
        strict = self.strict
        for j in range(self.n):
            if has[j] and (sus[j] < now_us or (not strict and sus[j] == now_us)):
                self._promote(j)
        self._write_rows(nbr)
        if nbr_theta is not None:
            nbr_theta[...] = self.theta
        ever, sv, heard, tmo = self.ever_heard, self.sender_valid, self.heard_us, self.timeout_us
        present = self.present.tolist()  # one read (split_groups' input; tests may set it)
        arow_in = adjacency[own].tolist()
        valid, arow = self._valid, self._arow
        count = 0
        for j in range(self.n):
            if j == own:
                valid[j] = False
                arow[j] = 0.0
                continue
            ok = ever[j] and sv[j] and now_us - heard[j] <= tmo
            if ok != present[j]:
                if ok:
                    self.returns += 1
                else:
                    self.dropouts += 1
                self.present[j] = ok
            valid[j] = ok
            arow[j] = arow_in[j] if ok else 0.0
            count += ok
        nbr_valid[...] = valid
        adjacency_row[...] = arow
        return count

    def split_groups(self, adjacency, own_in: bool) -> int:
        """The number of connected groups among the vehicles flying the formation as of the last
        `fill` (this one if `own_in`, and every neighbour present), over `adjacency` (the current
        topology, a_ij ≠ 0 an edge). 0 or 1: the formation is whole. No allocation."""
        alive, seen, stack = self._alive, self._seen, self._stack
        n = self.n
        for j in range(n):
            alive[j] = self.present[j]
            seen[j] = False
        alive[self.own_index] = own_in
        groups = 0
        for s in range(n):
            if not alive[s] or seen[s]:
                continue
            groups += 1
            seen[s] = True
            top = 0
            stack[0] = s
            top = 1
            while top:
                top -= 1
                u = int(stack[top])
                for v in range(n):
                    if alive[v] and not seen[v] and v != u and adjacency[u, v] != 0.0:
                        seen[v] = True
                        stack[top] = v
                        top += 1
        return groups
