"""Time one UAV's FormationController.update() (µs): the compiled core against the pure-Python
core it replaced, in one run.

Run: PYTHONPATH=. python3 benchmarks/bench_core.py [--ticks N] [--startup] [--no-reference]

Scenario-B numbers (in-memory scenario of the unit tests), stable mode, one controller per case
fed a moving own state and fixed neighbours. Rows:
* "compiled": today's core (firmware_py/core, numba);
* "python (REF)": the pure-Python core of commit REF (`git archive` of firmware_py/core into a
  temporary package; skipped with --no-reference or outside a git checkout), the "before";
* "bare reservoir maths, 1000": a compiled kernel doing only the CSR matvec W·z, M = Ŵ3·z and
  the rank-one Ŵ3 update on the same reservoir (the floor the issue compares reservoir 1000 to).

On a shared machine a wall-clock p99 mostly measures the other processes (the update is
preempted). So the cases are timed INTERLEAVED (tick k of every case runs back to back, so all
cases see the same load), with two clocks:
* wall: time.perf_counter_ns (what a firmware tick would see, preemption included);
* cpu: time.thread_time_ns (CPU time of this thread only: preemption by other processes excluded,
  the figure that stands for the update's own cost). It is a system call: the cost of one clock
  pair (median, measured the same way around nothing) is printed and is INCLUDED in every cpu
  figure; "cpu net" subtracts it.
Each group (compiled, then pure Python) is interleaved tick by tick in a new random order every
tick; ratios are to the compiled backstepping update of the same run.

--startup: the first-process compile time and the start of a process with a warm cache (each in
a fresh subprocess: import the core, build the three kinds and run one update() of each).
"""
from __future__ import annotations

import argparse
import importlib
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO))
from firmware_py.core.formation import ControlOutput, FormationController  # noqa: E402
from hil_tests.support.core_scenarios import fixed_neighbours, own_state, paper_b  # noqa: E402
from hil_tests.support.core_traces import REFERENCE_COMMIT, reference_core  # noqa: E402

CASES = [
    ("backstepping", 100, "backstepping", {}),
    ("dob", 100, "dob", {}),
    ("proposed, reservoir 100", 100, "proposed", {}),
    ("proposed, reservoir 1000", 1000, "proposed", {}),
    ("proposed, reservoir 1000, substeps 10", 1000, "proposed", {"substeps": 10}),
    ("proposed, reservoir 1000, density .1", 1000, "proposed", {"density": 0.1}),
    ("proposed, reservoir 1000, dens .1, substeps 10", 1000, "proposed",
     {"density": 0.1, "substeps": 10}),
]


class Case:
    def __init__(self, ctrl_cls, reservoir: int, kind: str, **esn):
        sc = paper_b(reservoir, **esn)
        self.c = ctrl_cls(sc, 0, kind)
        self.out = ControlOutput()
        self.own = own_state(sc, 0)
        self.nbr, self.valid, self.adj = fixed_neighbours()

    def tick(self, k: int) -> None:
        self.own[1] += 0.06
        self.c.update(k * 2000, self.own, self.nbr, self.valid, self.adj, self.out)


class InnerCase:
    """InnerLoop.update of jsbsim-b's gains on a moving attitude (the firmware's inner stage)."""

    def __init__(self, inner_mod):
        from firmware_py.scenario import load_scenario

        sc = load_scenario("jsbsim-b")
        self.il = inner_mod.InnerLoop(sc.inner_loop, 30.0,
                                      gamma_max_rad=float(sc.limits.gamma_max_rad))
        self.out = inner_mod.InnerLoopOutput()

        class St:
            roll_rad = 0.1; pitch_rad = 0.05; gamma_rad = 0.02; rollspeed_rad_s = 0.01
            pitchspeed_rad_s = 0.0; yawspeed_rad_s = 0.02; airspeed_m_s = 30.0
            vx_m_s = 30.0; vy_m_s = 0.0; vz_m_s = 0.6; yaw_rad = 0.0  # the energy hold's V̇

        self.st = St()

    def tick(self, k: int) -> None:
        self.st.roll_rad = 0.1 + 1e-4 * (k % 100)
        self.il.update(2000, 0.2, 0.03, self.st, self.out)


class BareReservoir:
    """The bare reservoir maths of one tick at the size of a compiled case's ESN."""

    def __init__(self, case: Case):
        from numba import njit

        from firmware_py.core.esn import csr_matvec, esn_views

        @njit(cache=True)
        def bare(EF, EI, a):
            n, W3, z, drive, data, indptr, indices = esn_views(EF, EI)
            csr_matvec(n, indptr, indices, data, z, drive)      # W1 ℑ + W2 b
            M = EF[0:6]                                         # scratch (a copy's header)
            np.dot(W3, z, M)                                    # M = Ŵ3 z
            for r in range(6):                                  # Ŵ3 += a zᵀ
                ar = a[r]
                for i in range(z.shape[0]):
                    W3[r, i] += z[i] * ar

        self.EF = case.c.esn.EF.copy()
        self.EI = case.c.esn.EI.copy()
        self.a = np.full(6, 1e-9)
        self.bare = bare
        bare(self.EF, self.EI, self.a)

    def tick(self, k: int) -> None:
        self.bare(self.EF, self.EI, self.a)


def startup(kind_runs: int = 2) -> None:
    """Compile time of a first process, then the start of processes with a warm cache; and, for
    comparison, the same start with the pure-Python core (no compile at all)."""
    code = ("import time; t0 = time.perf_counter(); import sys; sys.path.insert(0, %r); "
            "from hil_tests.support.core_scenarios import paper_b, own_state, fixed_neighbours; "
            "from {mod} import FormationController, ControlOutput; "
            "t1 = time.perf_counter(); "
            "[FormationController(paper_b(100), 0, k).update(0, own_state(paper_b(100), 0), "
            "*fixed_neighbours(), ControlOutput()) for k in ('proposed', 'backstepping', 'dob')];"
            " t2 = time.perf_counter(); print(f'{{t1 - t0:.2f}} {{t2 - t1:.2f}}')"
            % str(REPO))  # the repository: the unit helpers of today (scenario docs only)
    runs = [("first process (empty cache)", "firmware_py.core.formation", None)]
    runs += [("cached start", "firmware_py.core.formation", None)] * kind_runs
    ref_tree = None
    try:  # the whole tree of the reference commit, so that nothing of today's core is imported
        blob = subprocess.run(["git", "-C", str(REPO), "archive", REFERENCE_COMMIT], check=True,
                              capture_output=True).stdout
        ref_tree = tempfile.mkdtemp(prefix="reftree-")
        import tarfile
        from io import BytesIO
        with tarfile.open(fileobj=BytesIO(blob)) as tf:
            tf.extractall(ref_tree, filter="data")
        runs += [(f"python ({REFERENCE_COMMIT}) start", "firmware_py.core.formation", ref_tree)]
    except (OSError, subprocess.CalledProcessError):
        pass
    with tempfile.TemporaryDirectory(prefix="numba-cache-") as cache:
        for label, mod, tree in runs:
            env = dict(os.environ, NUMBA_CACHE_DIR=cache, PYTHONPATH=tree or str(REPO))
            t0 = time.perf_counter()
            r = subprocess.run([sys.executable, "-c", code.format(mod=mod)], env=env,
                               capture_output=True, text=True, check=True)
            wall = time.perf_counter() - t0
            imp, first = (float(x) for x in r.stdout.split())
            print(f"{label:30s} process {wall:6.2f} s  (import {imp:5.2f} s, "
                  f"build + first update() of 3 kinds {first:5.2f} s)", flush=True)


def main() -> None:  # noqa: PLR0915 -- one benchmark script, read top to bottom
    import gc

    ap = argparse.ArgumentParser()
    ap.add_argument("--ticks", type=int, default=5000)
    ap.add_argument("--no-reference", action="store_true", help="skip the pure-Python rows")
    ap.add_argument("--startup", action="store_true", help="also time compile and cached start")
    args = ap.parse_args()
    ref = None if args.no_reference else reference_core(REFERENCE_COMMIT)
    rows = []  # (label, ticker, esn bytes)
    for label, n, kind, esn in CASES:
        c = Case(FormationController, n, kind, **esn)
        rows.append((f"compiled  {label}", c, c.c.esn.storage_bytes() if kind == "proposed" else 0))
    from firmware_py.core import inner_loop
    rows.append(("compiled  InnerLoop.update (jsbsim-b gains)", InnerCase(inner_loop), 0))
    bare_idx = len(rows)
    rows.append(("compiled  bare reservoir maths, 1000", BareReservoir(rows[3][1]), 0))
    if ref is not None:
        for label, n, kind, esn in CASES:
            c = Case(ref.FormationController, n, kind, **esn)
            rows.append((f"python ({REFERENCE_COMMIT}) {label}", c,
                         c.c.esn.storage_bytes() if kind == "proposed" else 0))
        ref_inner = importlib.import_module(ref.__name__.rsplit(".", 1)[0] + ".inner_loop")
        rows.append((f"python ({REFERENCE_COMMIT}) InnerLoop.update (jsbsim-b gains)",
                     InnerCase(ref_inner), 0))
    gc.disable()  # the firmware loop would not collect garbage mid-tick either
    wall = np.empty((len(rows), args.ticks))
    cpu = np.empty((len(rows), args.ticks))
    clock_pair = np.empty(args.ticks)
    wclock, cclock = time.perf_counter_ns, time.thread_time_ns
    for k in range(200):  # warm-up
        for _, c, _ in rows:
            c.tick(k)
    # Two groups, timed one after the other in this run: the compiled rows (and the bare
    # maths), then the pure-Python rows. Within a group the cases are interleaved tick by tick
    # in a new random order every tick. A case is slower after one that swept the caches
    # (measured: the compiled backstepping update 2.6 µs net after the compiled bare reservoir
    # maths, 6.6 µs after the pure-Python density-0.1 case), so the groups are not mixed and
    # every case of a group sees the same mix of predecessors.
    rng = np.random.default_rng(0)
    groups = [list(range(bare_idx + 1)), list(range(bare_idx + 1, len(rows)))]
    for group in groups:
        if not group:
            continue
        orders = rng.permuted(np.tile(np.array(group), (args.ticks, 1)), axis=1)
        for j in range(args.ticks):
            k = 200 + j
            c0 = cclock(); c1 = cclock()
            clock_pair[j] = c1 - c0
            for i in orders[j].tolist():
                c = rows[i][1]
                w0 = wclock(); c0 = cclock()
                c.tick(k)
                c1 = cclock(); w1 = wclock()
                wall[i, j] = w1 - w0
                cpu[i, j] = c1 - c0
    gc.enable()
    wall *= 1e-3
    cpu *= 1e-3
    clk = float(np.median(clock_pair)) * 1e-3
    load = os.getloadavg() if hasattr(os, "getloadavg") else (float("nan"),) * 3
    print(f"FormationController.update(), one UAV, {args.ticks} interleaved ticks per case "
          "(µs; two groups, each interleaved in random order); "
          f"load average {load[0]:.2f} {load[1]:.2f} {load[2]:.2f}; {os.cpu_count()} CPUs; "
          f"thread_time_ns clock pair {clk:.2f} µs (in every cpu figure; 'net' without it)")
    print(f"{'case':58s} {'wall med':>8s} {'wall p99':>8s} {'cpu med':>8s} {'cpu p99':>8s} "
          f"{'cpu net':>7s} {'×B med':>6s} {'ESN bytes':>10s}")
    ref_med = float(np.median(cpu[0]))
    for i, (label, _, nbytes) in enumerate(rows):
        wm, wp = float(np.median(wall[i])), float(np.percentile(wall[i], 99))
        cm, cp = float(np.median(cpu[i])), float(np.percentile(cpu[i], 99))
        print(f"{label:58s} {wm:8.1f} {wp:8.1f} {cm:8.1f} {cp:8.1f} {cm - clk:7.1f} "
              f"{cm / ref_med:6.2f} {nbytes:10d}", flush=True)
    bare = float(np.median(cpu[bare_idx])) - clk
    r1000 = float(np.median(cpu[3])) - clk
    print(f"\nreservoir 1000 (density 0.01) update() / bare reservoir maths, net of the clock: "
          f"{r1000:.1f} / {bare:.1f} µs = {r1000 / bare:.2f}× (target ≤ 1.5×)")
    if ref is not None:
        print("speed-up, compiled vs python, cpu median (net of the clock):")
        pairs = [(label, i, bare_idx + 1 + i) for i, (label, _, _, _) in enumerate(CASES)]
        pairs.append(("InnerLoop.update (jsbsim-b gains)", bare_idx - 1, len(rows) - 1))
        for label, i, j in pairs:
            a = float(np.median(cpu[i])) - clk
            b = float(np.median(cpu[j])) - clk
            print(f"  {label:50s} {b:8.1f} → {a:6.1f} µs  ({b / a:5.1f}×)")
    if args.startup:
        print()
        startup()


if __name__ == "__main__":
    main()
