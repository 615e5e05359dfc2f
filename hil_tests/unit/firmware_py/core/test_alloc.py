"""update() allocates no numpy array memory: 10,000 ticks at reservoir 100 for each controller kind
(proposed, backstepping, dob; the baselines' long runs are slow-marked, 1,000 ticks by default),
a shorter run at reservoir 1000.

Three detectors, each shown to catch a deliberately allocating variant:
* live: after warm-up, no numpy data block (tracemalloc domain np.lib.tracemalloc_domain) that is
  still alive was allocated from inside update() (a buffer replaced each tick, a growing list);
* growth: the numpy-domain memory does not grow over the run;
* transient: for a few ticks, an opcode-level trace snapshots the numpy domain between every
  bytecode executed in firmware_py/core and records any moment where a numpy block exists that
  did not exist at the start of the tick (temporaries such as `buf[:] = a + b`).
"""
import sys
import tracemalloc
from pathlib import Path

import numpy as np
import pytest

from firmware_py.core.formation import ControlOutput, FormationController
from hil_tests.support.core_scenarios import fixed_neighbours, own_state, paper_b

DOMAIN = np.lib.tracemalloc_domain
CORE = "firmware_py/core/"


class _Rig:
    """One controller fed a slowly moving own state and fixed neighbours (no model needed)."""

    def __init__(self, ctrl_cls=FormationController, reservoir=100, kind="proposed"):
        sc = paper_b(reservoir)
        self.c = ctrl_cls(sc, 0, kind)
        self.out = ControlOutput()
        self.own = own_state(sc, 0)
        self.nbr, self.valid, self.adj = fixed_neighbours()
        self.k = 0

    def tick(self):
        self.own[1] += 0.06  # ~30 m/s east
        rc = self.c.update(self.k * 2000, self.own, self.nbr, self.valid, self.adj, self.out)
        self.k += 1
        assert rc == 0
        return rc


def _numpy_blocks(snapshot):
    return [t for t in snapshot.traces if t.domain == DOMAIN]


def _traced_file(filename):
    # the core, and this module (its rig and the allocating subclasses below)
    return CORE in filename or filename == __file__


def live_and_growth(rig, n_ticks):
    """Numpy blocks still alive that were allocated during the ticks, and the numpy growth.

    tracemalloc starts after a warm-up, so every traced block was allocated by a tick.
    """
    for _ in range(20):
        rig.tick()  # warm-up: lazily created objects (none expected) settle
    tracemalloc.start(1)
    try:
        for _ in range(n_ticks):
            rig.tick()
        snap = tracemalloc.take_snapshot()
    finally:
        tracemalloc.stop()
    live = _numpy_blocks(snap)
    return live, sum(b.size for b in live)


def transient_sites(rig, n_ticks=3):
    """(file, line) of every bytecode executed in the traced files at which a numpy block
    allocated during the tick was alive."""
    for _ in range(20):
        rig.tick()
    sites = set()
    tracemalloc.start(1)
    try:
        def local(frame, event, arg):
            if event == "opcode":
                snap = tracemalloc.take_snapshot()
                if any(t.domain == DOMAIN for t in snap.traces):
                    sites.add((frame.f_code.co_filename.split("/")[-1], frame.f_lineno))
            return local

        def glob(frame, event, arg):
            if _traced_file(frame.f_code.co_filename):
                frame.f_trace_opcodes = True
                return local
            return None

        for _ in range(n_ticks):
            tracemalloc.clear_traces()  # only blocks allocated during this tick are traced
            sys.settrace(glob)
            try:
                rig.tick()
            finally:
                sys.settrace(None)
    finally:
        tracemalloc.stop()
    return sites


# ---- deliberately allocating variants (the detectors must catch them)
class _ReplacesBuffer(FormationController):
    def update(self, *a):
        rc = super().update(*a)
        self.fid_star = self.fid_star * 1.0  # a new array each tick, the old one freed
        return rc


class _Temporary(FormationController):
    def update(self, *a):
        rc = super().update(*a)
        self.ff_filt[:] = self.ff_filt + 0.0  # a temporary each tick
        return rc


class _Grows(FormationController):
    hist: list

    def update(self, *a):
        rc = super().update(*a)
        self.__dict__.setdefault("hist", []).append(self.I.copy())
        return rc


def _holds_all_three(kind, n_ticks):
    """The full criterion on one rig: no live block and zero growth over `n_ticks`, then no
    transient block in 3 opcode-traced ticks from the state the long run reached (a branch that
    only opens late, e.g. once the integrators or the reservoir have moved, is covered too)."""
    rig = _Rig(reservoir=100, kind=kind)
    live, growth = live_and_growth(rig, n_ticks)
    assert live == [], [str(b.traceback) for b in live[:3]]
    assert growth == 0
    assert transient_sites(rig) == set()
    assert rig.k == 20 + n_ticks + 20 + 3  # every tick ran (warm-ups, the run, the traced ticks)


# Measured on the shared 2-core VM: 10,000 ticks take 13-16 s for "proposed" (the ESN) and
# 1.6-3.4 s each for "backstepping" and "dob"; the three together exceed the default set's
# budget (~15 s), so the baselines' 10,000-tick runs are slow-marked (`-m slow`) and the default
# set runs them for 1,000 ticks (~0.35 s each) under the same three detectors.
@pytest.mark.parametrize("kind", [
    "proposed",
    pytest.param("backstepping", marks=pytest.mark.slow),
    pytest.param("dob", marks=pytest.mark.slow),
])
def test_no_numpy_allocation_10000_ticks_reservoir_100(kind):
    _holds_all_three(kind, 10_000)


@pytest.mark.parametrize("kind", ["backstepping", "dob"])
def test_no_numpy_allocation_baselines_1000_ticks(kind):
    _holds_all_three(kind, 1_000)


def test_no_numpy_allocation_reservoir_1000():
    live, growth = live_and_growth(_Rig(reservoir=1000), 500)
    assert live == [] and growth == 0


@pytest.mark.parametrize("kind", ["proposed", "backstepping", "dob"])
def test_no_transient_numpy_blocks(kind):
    assert transient_sites(_Rig(reservoir=100, kind=kind)) == set()


def test_detectors_catch_allocating_variants():
    live, growth = live_and_growth(_Rig(_ReplacesBuffer), 200)
    assert live and growth == 3 * 8, "a buffer replaced every tick is a live block from a tick"
    live, growth = live_and_growth(_Rig(_Grows), 200)
    assert len(live) == 200 and growth == 200 * 6 * 8
    sites = transient_sites(_Rig(_Temporary), n_ticks=1)
    assert (Path(__file__).name, _Temporary.update.__code__.co_firstlineno + 2) in sites


# ---- the compiled step: no heap allocation by numba's runtime (NRT) either
# tracemalloc's numpy domain does not see numba's allocator, so the compiled core has its own
# detector: NUMBA_NRT_STATS=1 (read at import, hence a subprocess) counts every NRT allocation.
# Numba's call boundary itself makes one small NRT meminfo per array argument (measured: 10 per
# update(), the same for an empty kernel with the same arguments, freed at return); the step's
# body must add nothing to that. The same probe on a kernel that makes one array per call shows
# the detector works.
_NRT_PROBE = r"""
import sys
import numpy as np
from numba import njit
from numba.core.runtime import rtsys
from hil_tests.support.core_scenarios import fixed_neighbours, own_state, paper_b
from firmware_py.core.formation import ControlOutput, FormationController

@njit
def allocating(x):
    y = np.empty(3)
    y[0] = x
    return y[0]

@njit
def boundary(F, I, EF, EI, O, t, own, nbr, valid, adj, nbr_theta):
    return 0

def count(fn, n):
    fn(); fn()  # compiled / loaded, and lazily made objects settled
    a0 = rtsys.get_allocation_stats().alloc
    for _ in range(n):
        fn()
    return rtsys.get_allocation_stats().alloc - a0

def rig(reservoir, kind, **esn):
    sc = paper_b(reservoir, **esn)
    c = FormationController(sc, 0, kind)
    out = ControlOutput()
    own = own_state(sc, 0)
    nbr, valid, adj = fixed_neighbours()
    k = [0]
    def tick():
        own[1] += 0.06
        c.update(k[0] * 2000, own, nbr, valid, adj, out)
        k[0] += 1
    def empty():
        boundary(c.F, c.IB, c._EF, c._EI, out.O, k[0] * 2000, own, nbr, valid, adj, c._no_theta)
    return tick, empty

def body(reservoir, kind, n, **esn):
    tick, empty = rig(reservoir, kind, **esn)
    return count(tick, n) - count(empty, n)

res = {{"allocating": count(lambda: allocating(1.0), 100),
        "boundary_per_call": count(rig(100, "dob")[1], 100) / 100}}
for kind in ("proposed", "backstepping", "dob"):
    res[kind] = body(100, kind, 2000)
res["proposed_1000_substeps10"] = body(1000, "proposed", 200, substeps=10)
res["literal"] = body(100, "proposed", 200, mode="literal")

# the inner loop's step (3 array arguments at its call boundary)
from firmware_py.core.inner_loop import InnerLoop, inner_step
il = InnerLoop(paper_b(100).inner_loop, 30.0)
st = (0.1, 0.02, 0.01, 0.0, 0.02, 30.0, 30.0, 0.0, 0.0, 0.0)
@njit
def boundary3(P, S, O, dt, a, b, c, d, e, f, g, h, i, j, k, l, m):
    return 0
res["inner_loop"] = (count(lambda: inner_step(il.P, il.S, il.O, 2000, 0.2, 0.03, *st, True), 2000)
                     - count(lambda: boundary3(il.P, il.S, il.O, 2000, 0.2, 0.03, *st, True),
                             2000))
print(res)
"""


def test_compiled_step_makes_no_nrt_allocation():
    import ast
    import os
    import subprocess

    from hil_tests.support.processes import REPO_ROOT

    env = dict(os.environ, NUMBA_NRT_STATS="1")
    env["PYTHONPATH"] = str(REPO_ROOT) + os.pathsep + env.get("PYTHONPATH", "")
    r = subprocess.run([sys.executable, "-c", _NRT_PROBE.format()], env=env, cwd=str(REPO_ROOT),
                       capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr[-2000:]
    res = ast.literal_eval(r.stdout.strip().splitlines()[-1])
    assert res.pop("allocating") == 100  # the detector sees one array per call
    assert res.pop("boundary_per_call") == 10  # one meminfo per array argument of the step
    assert res == {k: 0 for k in res}, res


class _SyncRig(_Rig):
    """The rig with the path-parameter coordination on (controller.path_sync = consensus) and
    the neighbours' θ_j passed, as the firmware and the closed loop do."""

    def __init__(self, kind="backstepping"):
        sc = paper_b(100, overrides={"controller.path_sync": "consensus"})
        self.c = FormationController(sc, 0, kind)
        self.out = ControlOutput()
        self.own = own_state(sc, 0)
        self.nbr, self.valid, self.adj = fixed_neighbours()
        self.nbr_theta = np.array([0.0, 0.02, -0.01])
        self.k = 0

    def tick(self):
        self.own[1] += 0.06
        rc = self.c.update(self.k * 2000, self.own, self.nbr, self.valid, self.adj, self.out,
                           nbr_theta=self.nbr_theta)
        self.k += 1
        assert rc == 0 and self.out.theta_sync_rad_s != 0.0  # the coordination is working
        return rc


def test_no_numpy_allocation_with_path_sync():
    rig = _SyncRig()
    live, growth = live_and_growth(rig, 1_000)
    assert live == [] and growth == 0
    assert transient_sites(rig) == set()
