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

Samples come in as the receive path's values, a datagram's rows at a time (`on_rows`: the
link's neighbour sink hands them over as arrays, docs/mavlink.md), or one by one (`on_row`, or
`on_neighbour` of a NeighbourState): the same compiled checks (`_stage`). The table is arrays
(one row of each per neighbour) that `_stage` and `_fill` read and write: the per-row and
per-tick work is one compiled call each.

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
from numba import njit

# the table's arrays: R[2, N, 12] rows (e, f̃, ė, f̃̇), T[2, N] their θ, U[2, N] their stamps (µs),
# in use ([IN_USE]) and staged (the newest sample, not yet old enough: [STAGED]); F[4, N] flags
IN_USE, STAGED = 0, 1
F_HAS_STAGED, F_EVER_HEARD, F_SENDER_VALID, F_STAGED_VALID = range(4)
N_FLAGS = 4
# counters (C): samples staged, from strangers or itself, with a non-finite value, older than the
# one held, and neighbours timed out and back
C_RECEIVED, C_UNKNOWN_SENDER, C_REJECTED, C_STALE, C_DROPOUTS, C_RETURNS = range(6)
N_COUNTERS = 6
ROW = 12  # an NBR row's values before its θ (rows given to _stage are ROW + 1 long)


@njit(cache=True)
def _promote(i, R, T, U, F) -> None:
    """Neighbour i's staged sample becomes the one in use."""
    for j in range(ROW):
        R[IN_USE, i, j] = R[STAGED, i, j]
    T[IN_USE, i] = T[STAGED, i]
    U[IN_USE, i] = U[STAGED, i]
    F[F_SENDER_VALID, i] = F[F_STAGED_VALID, i]
    F[F_EVER_HEARD, i] = 1
    F[F_HAS_STAGED, i] = 0


@njit(cache=True)
def _stage(k, sysids, stamps_us, valid, rows, index, own, R, T, U, F, C) -> int:
    """Stage rows[:k] (e, f̃, ė, f̃̇, θ) of senders sysids[:k], heard at stamps_us[:k], in order;
    returns how many were taken. Refused and counted: a stranger or this vehicle
    (unknown_sender); a non-finite value among the twelve (θ is the coordination's to judge)
    or a negative stamp, i.e. a time_usec of 2^63 or more read as int64 (rejected); a sample
    older than the one held (stale: in lockstep a duplicate of an earlier tick arriving late
    must not replace a newer one)."""
    taken = 0
    for r in range(k):
        s = sysids[r]
        i = index[s] if 0 <= s < index.shape[0] else -1
        if i < 0 or i == own:
            C[C_UNKNOWN_SENDER] += 1
            continue
        finite = True
        for j in range(ROW):
            x = rows[r, j]
            if x - x != 0.0:  # x - x == 0 only for finite x
                finite = False
        now = stamps_us[r]
        if not finite or now < 0:  # a stamp beyond int64 (MAVLink's time_usec is uint64)
            C[C_REJECTED] += 1
            continue
        has = F[F_HAS_STAGED, i] != 0
        if (has and now < U[STAGED, i]) or (F[F_EVER_HEARD, i] != 0 and now < U[IN_USE, i]):
            C[C_STALE] += 1
            continue
        if has and U[STAGED, i] < now:
            _promote(i, R, T, U, F)  # the staged sample is older than this one: it is in use
        for j in range(ROW):
            R[STAGED, i, j] = rows[r, j]
        T[STAGED, i] = rows[r, ROW]
        U[STAGED, i] = now
        F[F_STAGED_VALID, i] = 1 if valid[r] else 0
        F[F_HAS_STAGED, i] = 1
        C[C_RECEIVED] += 1
        taken += 1
    return taken


@njit(cache=True)
def _fill(now_us, strict, own, timeout_us, arow_in, R, T, U, F, C, present, nbr, nbr_valid,
          adjacency_row, nbr_theta) -> int:
    """NeighbourGraph.fill's work (its docstring); returns how many neighbours are in the
    graph."""
    n = R.shape[1]
    for j in range(n):
        su = U[STAGED, j]
        if F[F_HAS_STAGED, j] != 0 and (su < now_us or (not strict and su == now_us)):
            _promote(j, R, T, U, F)
    for j in range(n):
        for a in range(4):
            for b in range(3):
                nbr[j, a, b] = R[IN_USE, j, 3 * a + b]
        nbr_theta[j] = T[IN_USE, j]
    count = 0
    for j in range(n):
        if j == own:
            nbr_valid[j] = False
            adjacency_row[j] = 0.0
            continue
        ok = (F[F_EVER_HEARD, j] != 0 and F[F_SENDER_VALID, j] != 0
              and now_us - U[IN_USE, j] <= timeout_us)
        if ok != present[j]:
            if ok:
                C[C_RETURNS] += 1
            else:
                C[C_DROPOUTS] += 1
            present[j] = ok
        nbr_valid[j] = ok
        adjacency_row[j] = arow_in[j] if ok else 0.0
        if ok:
            count += 1
    return count


_warm = False


def warm_up_once() -> None:
    """Load `_stage` and `_fill` from numba's cache (their first call) before a loop's first
    tick (Host.prepare): 0.1–0.5 s that must not land in one."""
    global _warm
    if _warm:
        return
    _warm = True
    g = NeighbourGraph([1, 2], 0, 100_000, strict=True)
    g.on_rows(1, np.array([2], np.int64), np.array([0], np.int64), np.ones(1, np.uint8),
              np.zeros((1, ROW + 1)))
    g.fill(2000, np.ones((2, 2)), np.zeros((2, 4, 3)), np.zeros(2, bool), np.zeros(2),
           np.zeros(2))


class _Counter:
    """An int property over one of the table's counters."""

    def __init__(self, k: int) -> None:
        self.k = k

    def __get__(self, obj, owner=None):
        return self if obj is None else int(obj.C[self.k])

    def __set__(self, obj, value) -> None:
        obj.C[self.k] = value


class NeighbourGraph:
    """The table itself: arrays allocated once (module docstring), the compiled `_stage` and
    `_fill` over them. `present` (who was in the graph at the last fill) is a bool array:
    split_groups and the tests read it."""

    received = _Counter(C_RECEIVED)
    unknown_sender = _Counter(C_UNKNOWN_SENDER)
    rejected = _Counter(C_REJECTED)
    stale = _Counter(C_STALE)
    dropouts = _Counter(C_DROPOUTS)
    returns = _Counter(C_RETURNS)

    def __init__(self, sysids: list[int], own_index: int, timeout_us: int,
                 strict: bool = False) -> None:
        n = self.n = len(sysids)
        # sysid → index (−1: a stranger), as the compiled staging reads it
        self._index = np.full(256, -1, dtype=np.int64)
        for i, s in enumerate(sysids):
            if 0 <= s < 256:
                self._index[s] = i
        self.own_index = own_index
        self.timeout_us = int(timeout_us)
        # strict (lockstep, stamps are tick times): only samples stamped before `now` are used;
        # else (real time, stamps are arrival times) samples stamped up to `now`.
        self.strict = bool(strict)
        self.R = np.zeros((2, n, ROW))
        self.T = np.zeros((2, n))
        self.U = np.zeros((2, n), dtype=np.int64)
        self.F = np.zeros((N_FLAGS, n), dtype=np.uint8)
        self.C = np.zeros(N_COUNTERS, dtype=np.int64)
        self.present = np.zeros(n, dtype=bool)  # in the graph as of the last fill
        self._alive = np.zeros(n, dtype=bool)  # split_groups: vertices, and visited marks
        self._seen = np.zeros(n, dtype=bool)
        self._stack = np.zeros(n, dtype=np.int64)
        # one row's scratch (on_row), and the θ a fill without nbr_theta writes into
        self._one_sysid = np.zeros(1, dtype=np.int64)
        self._one_stamp = np.zeros(1, dtype=np.int64)
        self._one_valid = np.zeros(1, dtype=np.uint8)
        self._one_row = np.zeros((1, ROW + 1))
        self._stamps = np.zeros(256, dtype=np.int64)  # on_rows' arrival stamps (real time)
        self._theta_scratch = np.zeros(n)

    def on_rows(self, count: int, sysids, times_us, valid, rows, now_us: int | None = None) -> int:
        """Stage a datagram's rows (arrays of at least `count`: int64 sysids, int64 time_usec,
        uint8 valid, float64 rows of e, f̃, ė, f̃̇, θ), heard at their own times (`now_us` None:
        the senders' tick times, lockstep; a uint64 time_usec of 2^63 or more, read as int64, is
        negative and refused) or all at `now_us` (real time: arrival). Returns how many were
        taken; the rest are counted."""
        if now_us is not None:
            stamps = self._stamps if count <= self._stamps.shape[0] else np.empty(count, np.int64)
            stamps[:count] = now_us
            times_us = stamps
        return _stage(count, sysids, times_us, valid, rows, self._index, self.own_index, self.R,
                      self.T, self.U, self.F, self.C)

    def on_row(self, sysid: int, now_us: int, row, valid) -> bool:
        """Stage one row (e, f̃, ė, f̃̇, θ) of `sysid` heard at `now_us`: `on_rows` of one."""
        if not 0 <= sysid < 256:  # no MAVLink system: a stranger
            self.unknown_sender += 1
            return False
        if not -(1 << 63) <= now_us < (1 << 63):
            self.rejected += 1
            return False
        self._one_sysid[0] = sysid
        self._one_stamp[0] = now_us
        self._one_valid[0] = 1 if valid else 0
        self._one_row[0] = row
        return _stage(1, self._one_sysid, self._one_stamp, self._one_valid, self._one_row,
                      self._index, self.own_index, self.R, self.T, self.U, self.F, self.C) == 1

    def on_neighbour(self, ns, now_us: int) -> bool:
        """Store a NeighbourState heard at `now_us`: `on_row` of its fields."""
        return self.on_row(ns.sysid, now_us, [*ns.e_m, *ns.ftilde_m_s, *ns.edot_m_s,
                                              *ns.ftilde_dot_m_s2, ns.theta_rad], ns.valid)

    def fill(self, now_us: int, adjacency, nbr: np.ndarray, nbr_valid: np.ndarray,
             adjacency_row: np.ndarray, nbr_theta: np.ndarray | None = None) -> int:
        """Fill the law's inputs (and the neighbours' θ_j into `nbr_theta`, if given); returns how
        many neighbours are in the graph."""
        return _fill(now_us, self.strict, self.own_index, self.timeout_us,
                     adjacency[self.own_index], self.R, self.T, self.U, self.F, self.C,
                     self.present, nbr, nbr_valid, adjacency_row,
                     self._theta_scratch if nbr_theta is None else nbr_theta)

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
