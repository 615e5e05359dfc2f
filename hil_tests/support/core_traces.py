"""Back-to-back equivalence traces of the controller core (recorded model, replayed core).

As flight software tests generated code against its model (SIL against MIL): every case below
was flown once with the pure-Python core of 2026-12-16 (commit a4faddf, before the compiled core)
and every tick's inputs and outputs were stored in `hil_tests/fixtures/core_traces/<case>.npz`.
`hil_tests/unit/firmware_py/core/test_equivalence.py` feeds the stored inputs, tick by tick, to the
core of today and compares every output.

Re-record (only ever from a core that is known to be the reference):
    PYTHONPATH=. python3 hil_tests/support/core_traces.py [--out DIR]
The closed loops' Table III (table3.json) is recorded from the pure-Python core of commit
REFERENCE_COMMIT itself (`git archive` into a temporary package), whatever the working tree holds:
    PYTHONPATH=. python3 hil_tests/support/core_traces.py --table3

Per case (`FormationController.update`): the fully resolved scenario document (JSON, so that a
later edit of scenarios/*.toml cannot change a fixture), the vehicle index, the kind at every tick
(`set_kind` is called when it changes), and per tick the inputs time_usec, own[6],
nbr[N, 4, 3], nbr_valid[N], adjacency_row[N], and the outputs: the return code, every field of
ControlOutput, the published NeighbourState row, and the controller's counters (OUT_FIELDS).
The W3 and b of the last tick are stored too. `InnerLoop.update` has its own case (inner_loop).

The closed loops that produced the inputs are `tools.flight.closed_loop.run_closed_loop` (kinematic
fleet, (64) wind; `wire_float32` for the jsbsim-b case, as the full stack carries float32) and
`_MiniLoop` below (model (1) without wind, continuing after a divergence). Only the recorded
inputs matter for the replay; the loops are not re-run.
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

from hil_tests.support.core_scenarios import euler_fleet_step

REPO = Path(__file__).resolve().parents[2]
FIXTURE_DIR = REPO / "hil_tests" / "fixtures" / "core_traces"

# Layout of one tick's outputs (float64 row). Integers (counters, the return code, the time of
# divergence) are exact in float64.
OUT_FIELDS = (
    ["rc", "phi_c_rad", "gamma_c_rad", "mu_rad_s2", "theta_rad", "theta_dot_rad_s"]
    + [f"{n}[{k}]" for n in ("e_m", "ftilde_m_s", "u", "u_fb", "u_ff", "fid_ff") for k in range(3)]
    + ["w3_norm", "e_h", "gamma_op", "ff_share", "diverged", "diverged_at_usec"]
    + [f"pub[{r},{k}]" for r in range(4) for k in range(3)]
    + ["rejected_inputs", "rejected_neighbours", "sat_phi", "sat_gamma", "sat_mu",
       "guard_active", "theta_clipped", "projections", "ticks", "rejoined_at_usec"]
)
# first_nonfinite is a string; stored as an index into this tuple (formation.py's names)
NONFINITE_NAMES = ("", "theta", "theta_dot", "e", "ftilde", "u_fb", "esn_reservoir_b", "w3_hat",
                   "e_h", "u_ff", "u")
KIND_CODES = ("proposed", "backstepping", "dob")

INNER_FIELDS = (["rc", "aileron", "elevator", "throttle", "rudder", "phi_c_rad", "gamma_c_rad"]
                + [f"pwm_us[{k}]" for k in range(8)]
                + ["e_phi_rad", "e_gamma_rad", "e_airspeed_m_s", "roll_int", "pitch_int",
                   "speed_int", "yaw_lp_rad_s", "phi_f_rad", "gamma_f_rad", "rejected_inputs",
                   "hold_gamma"])


def output_row(c, rc: int, out, pub: np.ndarray, row: np.ndarray) -> int:
    """Fill `row` (len(OUT_FIELDS)) with one tick's outputs; return first_nonfinite's code."""
    vals = [rc, out.phi_c_rad, out.gamma_c_rad, out.mu_rad_s2, out.theta_rad, out.theta_dot_rad_s]
    for a in (out.e_m, out.ftilde_m_s, out.u, out.u_fb, out.u_ff, out.fid_ff):
        vals.extend(float(a[k]) for k in range(3))
    vals += [out.w3_norm, out.e_h, out.gamma_op, out.ff_share, float(out.diverged),
             out.diverged_at_usec]
    c.publish_into(pub)
    vals.extend(float(x) for x in pub.reshape(-1))
    vals += [c.rejected_inputs, c.rejected_neighbours, c.cmd.sat_phi, c.cmd.sat_gamma,
             c.cmd.sat_mu, c.bs.guard_active, c.theta.clipped, c.esn.projections, c.ticks,
             c.rejoined_at_usec]
    row[:] = vals
    return NONFINITE_NAMES.index(out.first_nonfinite)


def scenario_doc(name: str, overrides: dict | None = None) -> dict:
    """The fully resolved document of a scenario file plus overrides (what the fixture keeps)."""
    from firmware_py.scenario import load_scenario

    return frozen_doc(load_scenario(name, overrides))


def frozen_doc(sc) -> dict:
    """A checked scenario's resolved document, as JSON-able data (None fields left out: they
    are the schema's 'not given')."""
    doc = json.loads(json.dumps(sc.raw))
    doc["vehicle"] = [{k: v for k, v in vd.items() if v is not None} for vd in doc["vehicle"]]
    return doc


def unit_doc(reservoir: int = 100, **esn) -> dict:
    """The unit tests' in-memory Scenario-B document (hil_tests/support/core_scenarios.py)."""
    from hil_tests.support.core_scenarios import paper_b

    return frozen_doc(paper_b(reservoir, **esn))


def build(doc: dict):
    from firmware_py.scenario import scenario_from_dict

    return scenario_from_dict(doc, "<core-trace>")


class Recorder:
    """Wraps a FormationController: records inputs and outputs of every update() call."""

    def __init__(self, ctrl, n_max: int, kinds_at: dict[int, str] | None = None):
        self.c = ctrl
        n = ctrl.n
        self.kinds_at = kinds_at or {}
        self.t = np.zeros(n_max, dtype=np.int64)
        self.own = np.zeros((n_max, 6))
        self.nbr = np.zeros((n_max, n, 4, 3))
        self.valid = np.zeros((n_max, n), dtype=bool)
        self.adj = np.zeros((n_max, n))
        self.kind = np.zeros(n_max, dtype=np.int8)
        self.out = np.zeros((n_max, len(OUT_FIELDS)))
        self.nonfinite = np.zeros(n_max, dtype=np.int8)
        self._pub = np.zeros((4, 3))
        self.k = 0

    def __getattr__(self, name):  # everything else (publish_into, counters): the controller's
        return getattr(self.c, name)

    def update(self, time_usec, own, nbr, valid, adj, out):
        k = self.k
        if k in self.kinds_at:
            self.c.set_kind(self.kinds_at[k])
        if k < self.t.shape[0]:
            self.t[k] = time_usec
            self.own[k] = own
            self.nbr[k] = nbr
            self.valid[k] = valid
            self.adj[k] = adj
            self.kind[k] = KIND_CODES.index(self.c.kind)
        rc = self.c.update(time_usec, own, nbr, valid, adj, out)
        if k < self.t.shape[0]:
            self.nonfinite[k] = output_row(self.c, rc, out, self._pub, self.out[k])
        self.k += 1
        return rc

    def arrays(self, doc: dict, index: int, note: str) -> dict:
        m = min(self.k, self.t.shape[0])
        esn = self.c.esn
        return {"doc": np.array(json.dumps(doc)), "index": np.array(index), "note": np.array(note),
                "t": self.t[:m], "own": self.own[:m], "nbr": self.nbr[:m], "valid": self.valid[:m],
                "adj": self.adj[:m], "kind": self.kind[:m], "out": self.out[:m],
                "nonfinite": self.nonfinite[:m], "w3_last": np.array(esn.W3),
                "b_last": np.array(esn.b), "fields": np.array(OUT_FIELDS)}


def _closed_loop_case(doc: dict, kind: str, n_ticks: int, index: int = 0,
                      kinds_at: dict[int, str] | None = None, wire_float32: bool = False,
                      note: str = "") -> dict:
    from firmware_py.core.formation import FormationController
    from tools.flight.closed_loop import run_closed_loop

    doc = json.loads(json.dumps(doc))
    doc["scenario"]["duration_s"] = n_ticks * doc["scenario"]["tick_us"] * 1e-6
    sc = build(doc)
    recs = {}

    def factory(scenario, i, k):
        c = FormationController(scenario, i, k)
        if i != index:
            return c
        recs[i] = Recorder(c, n_ticks, kinds_at)
        return recs[i]

    run_closed_loop(sc, kind, controller_factory=factory, record_every=n_ticks,
                    wire_float32=wire_float32)
    return recs[index].arrays(doc, index, note)


class _MiniLoop:
    """Model (1) without wind, N controllers, neighbours one tick old; keeps stepping after a
    divergence (run_closed_loop stops there). `inject(k, i, own, nbr, valid, adj)` may corrupt
    the inputs of controller i at tick k (a copy: the true state is untouched)."""

    def __init__(self, sc, kind, index, n_ticks, t0_us=0, inject=None, kinds_at=None):
        from firmware_py.core.formation import ControlOutput, FormationController

        self.sc, self.n = sc, sc.n_vehicles
        self.ctrls = [FormationController(sc, i, kind) for i in range(self.n)]
        self.rec = Recorder(self.ctrls[index], n_ticks, kinds_at)
        self.index = index
        self.outs = [ControlOutput() for _ in range(self.n)]
        self.state = np.array([[*v.position_m, v.psi_rad, v.gamma_rad, v.airspeed_m_s]
                               for v in sc.vehicles])
        self.nbr = np.zeros((self.n, 4, 3))
        self.nbr_next = np.zeros((self.n, 4, 3))
        self.valid = np.zeros(self.n, dtype=bool)
        self.adj = np.asarray(sc.graph.topologies[0], dtype=float)
        self.tick_us = sc.scenario.tick_us
        self.t0_us = t0_us
        self.inject = inject
        self.n_ticks = n_ticks

    def run(self):
        for k in range(self.n_ticks):
            t = self.t0_us + k * self.tick_us
            for i in range(self.n):
                own = self.state[i].copy()
                nbr = self.nbr.copy()
                valid = self.valid.copy()
                adj = self.adj[i] * valid
                adj[i] = 0.0
                if self.inject is not None:
                    t = self.inject(k, i, t, own, nbr, valid, adj)
                c = self.rec if i == self.index else self.ctrls[i]
                c.update(t, own, nbr, valid, adj, self.outs[i])
                self.ctrls[i].publish_into(self.nbr_next[i])
            self.nbr[...] = self.nbr_next
            self.valid[:] = True
            euler_fleet_step(self.state, self.outs, self.tick_us * 1e-6,
                             self.sc.controller.kappa_1_s)
        return self.rec


def _reject_injector(k, i, t, own, nbr, valid, adj):
    """Bad inputs for vehicle 0 at chosen ticks (each guard of formation.update at least once)."""
    if i != 0:
        return t
    nan, inf = float("nan"), float("inf")
    plan = {
        20: lambda: own.__setitem__(0, nan),
        21: lambda: own.__setitem__(3, inf),
        22: lambda: own.__setitem__(5, -inf),
        30: lambda: own.__setitem__(5, 0.0),          # V <= 0
        31: lambda: own.__setitem__(5, -3.0),
        50: lambda: nbr.__setitem__((1, 0, 1), nan),  # a non-finite neighbour row: dropped
        51: lambda: nbr.__setitem__((2, 3, 2), inf),
        52: lambda: adj.__setitem__(1, inf),          # a non-finite weight
        53: lambda: adj.__setitem__(2, nan),
        54: lambda: (nbr.__setitem__((1, 2, 0), nan), nbr.__setitem__((2, 1, 0), -inf)),
        70: lambda: valid.__setitem__(1, False),      # a neighbour not valid: skipped, not counted
    }
    if k in plan:
        plan[k]()
    if k == 40:
        return t - 4000  # time going backwards
    if 80 <= k < 90:
        nbr[2, 0, 0] = nan  # a neighbour NaN for ten ticks while its weight is 0 (not counted)
        adj[2] = 0.0
    return t


def record_cases() -> dict[str, dict]:
    """Every case (name → arrays). Vehicle 0 unless said."""
    cases = {}
    # paper-a, proposed: a topology switch (1.5 s), a refused one (2.0 s: dwell 1 s), the
    # reconfiguration (2.5 s, 1.5 s ramp) and saturated commands from the start (paper-a's
    # gains of 90 saturate φ_c and γ_c); the file's own times (4 / 9 / 6 s) moved earlier so
    # that 2500 ticks cover them.
    a_over = {"graph.switch_t_s": [1.5, 2.0, 3.5], "graph.switch_to": [1, 2, 0],
              "formation.change_t_s": [2.5], "formation.change_ramp_s": 1.5}
    doc_a = scenario_doc("paper-a", a_over)
    cases["paper_a_proposed"] = _closed_loop_case(
        doc_a, "proposed", 2500, note="paper-a, proposed, switch/refused switch/reconfiguration")
    cases["paper_a_backstepping_v1"] = _closed_loop_case(
        doc_a, "backstepping", 1500, index=1, note="paper-a, backstepping, vehicle 1")
    # paper-b, the file (reservoir 1000, density 0.01, substeps 10), each kind
    doc_b = scenario_doc("paper-b")
    cases["paper_b_proposed"] = _closed_loop_case(doc_b, "proposed", 600,
                                                  note="paper-b file, proposed, reservoir 1000")
    cases["paper_b_backstepping"] = _closed_loop_case(doc_b, "backstepping", 600,
                                                      note="paper-b file, backstepping")
    cases["paper_b_dob_v2"] = _closed_loop_case(doc_b, "dob", 600, index=2,
                                                note="paper-b file, dob, vehicle 2")
    # jsbsim-b's controller (reservoir 100, its gains and limits) on the kinematic loop with the
    # float32 wire images, and a kind switch in flight: proposed → dob → backstepping → proposed
    doc_j = scenario_doc("jsbsim-b")
    cases["jsbsim_b_switching"] = _closed_loop_case(
        doc_j, "proposed", 900, kinds_at={300: "dob", 500: "backstepping", 650: "proposed"},
        wire_float32=True, note="jsbsim-b numbers, float32 wire, set_kind in flight")
    # the literal mode diverges (w3_hat) in a few ticks; the latch is kept for the rest
    sc_l = build(unit_doc(100, mode="literal"))
    rec = _MiniLoop(sc_l, "proposed", 0, 40).run()
    cases["literal_divergence"] = rec.arrays(frozen_doc(sc_l), 0,
                                             "unit paper-b, literal (42), diverges and latches")
    # rejected inputs: own state non-finite / V <= 0 / time backwards, neighbours dropped; the
    # first tick is at t = 0.5 s (a firmware started in flight: θ placed by _rejoin)
    sc_r = build(unit_doc(100))
    rec = _MiniLoop(sc_r, "proposed", 0, 120, t0_us=500_000, inject=_reject_injector).run()
    cases["rejected_inputs"] = rec.arrays(frozen_doc(sc_r), 0,
                                          "unit paper-b, proposed, bad inputs, rejoin at 0.5 s")
    sc_d = build(unit_doc(100))
    rec = _MiniLoop(sc_d, "dob", 0, 120, t0_us=0, inject=_reject_injector).run()
    cases["rejected_inputs_dob"] = rec.arrays(frozen_doc(sc_d), 0,
                                              "unit paper-b, dob, bad inputs")
    # the f̃ guard of (13) (‖f̃‖ < 0.05 m/s) and the θ̇ clip: small errors, soft gains, a θ̇ limit
    # just above θ̇0
    doc_g = unit_doc(100)
    for v in doc_g["vehicle"]:
        v["initial_error_m"] = [0.5, -0.3, 0.2]
    doc_g["controller"]["k1"] = 1.0
    doc_g["controller"]["k3"] = 1.0
    doc_g["limits"]["theta_dot_max_rad_s"] = 0.0100001
    sc_g = build(doc_g)
    rec = _MiniLoop(sc_g, "proposed", 0, 600).run()
    cases["guard_and_theta_clip"] = rec.arrays(frozen_doc(sc_g), 0,
                                               "unit paper-b, soft gains: f̃ guard and θ̇ clip")
    cases["inner_loop"] = record_inner_loop()
    return cases


# ---------------------------------------------------------------- inner loop
def inner_inputs(n: int, seed: int = 3) -> dict:
    """Jsbsim-like inner-loop inputs: commands and a noisy attitude, with bad samples, a
    frozen-integrator window and a gap in dt."""
    rng = np.random.default_rng(seed)
    t = np.arange(n) * 0.002
    phi_c = 0.5 * np.sin(0.7 * t) + 0.05 * rng.normal(size=n)
    gamma_c = 0.1 * np.sin(0.3 * t + 1.0) + 0.01 * rng.normal(size=n)
    st = np.zeros((n, 7))  # roll, pitch, gamma, p, q, r, airspeed
    st[:, 0] = 0.45 * np.sin(0.7 * t - 0.3) + 0.02 * rng.normal(size=n)
    st[:, 1] = 0.05 + 0.02 * rng.normal(size=n)
    st[:, 2] = 0.08 * np.sin(0.3 * t + 0.7) + 0.005 * rng.normal(size=n)
    st[:, 3:6] = 0.2 * rng.normal(size=(n, 3))
    st[:, 6] = 30.0 + 3.0 * np.sin(0.2 * t) + 0.5 * rng.normal(size=n)
    st[200:260, 0] += 1.4          # a big roll error: the aileron saturates (anti-windup)
    st[400:420, 6] = 10.0          # slow: throttle saturates
    st[600:650, 0] = 1.45          # cos φ < 0.2: the turn compensation's clamp
    dt_us = np.full(n, 2000, dtype=np.int64)
    dt_us[700] = 20_000            # a gap
    integrate = np.ones(n, dtype=bool)
    integrate[800:900] = False
    z_hold = 1000.0 + 50.0 * rng.normal(size=n)
    z = 1000.0 + 50.0 * rng.normal(size=n)
    for k, col in ((100, 0), (101, 6), (102, 3), (103, 5)):
        st[k, col] = float("nan")
    phi_c[150] = float("inf")
    gamma_c[151] = float("nan")
    return {"in_phi_c": phi_c, "in_gamma_c": gamma_c, "in_state": st, "in_dt_us": dt_us,
            "in_integrate": integrate, "in_z_hold": z_hold, "in_z": z}


class _State:
    __slots__ = ("roll_rad", "pitch_rad", "gamma_rad", "rollspeed_rad_s", "pitchspeed_rad_s",
                 "yawspeed_rad_s", "airspeed_m_s", "vx_m_s", "vy_m_s", "vz_m_s", "yaw_rad")

    def __init__(self) -> None:
        # The recorded traces carry no ground velocity (the energy hold, added after them, is
        # off in their scenario): a constant one, which no output of the PI hold reads.
        self.vx_m_s, self.vy_m_s, self.vz_m_s, self.yaw_rad = 30.0, 0.0, 0.0, 0.0


def run_inner(il, inp: dict, rows: np.ndarray) -> None:
    """Drive InnerLoop `il` through the inputs; one row of INNER_FIELDS per tick."""
    from firmware_py.core.inner_loop import InnerLoopOutput

    out = InnerLoopOutput()
    s = _State()
    names = _State.__slots__[:7]  # the recorded state's columns
    n = inp["in_dt_us"].shape[0]
    for k in range(n):
        for j, name in enumerate(names):
            setattr(s, name, float(inp["in_state"][k, j]))
        rc = il.update(int(inp["in_dt_us"][k]), float(inp["in_phi_c"][k]),
                       float(inp["in_gamma_c"][k]), s, out, bool(inp["in_integrate"][k]))
        hold = il.hold_altitude_gamma(float(inp["in_z_hold"][k]), float(inp["in_z"][k]))
        phi_f = il.phi_f_rad if il.phi_f_rad is not None else float("nan")
        rows[k] = ([rc, out.aileron, out.elevator, out.throttle, out.rudder, out.phi_c_rad,
                    out.gamma_c_rad] + [float(p) for p in out.pwm_us]
                   + [out.e_phi_rad, out.e_gamma_rad, out.e_airspeed_m_s, il.roll_int,
                      il.pitch_int, il.speed_int, il.yaw_lp_rad_s, phi_f, il.gamma_f_rad,
                      il.rejected_inputs, hold])


def make_inner(doc: dict, passthrough: bool = False):
    from firmware_py.core.inner_loop import InnerLoop

    sc = build(doc)
    return InnerLoop(sc.inner_loop, 30.0, passthrough=passthrough,
                     gamma_max_rad=float(sc.limits.gamma_max_rad), gamma_trim_rad=0.0)


def record_inner_loop(n: int = 1000) -> dict:
    doc = scenario_doc("jsbsim-b")
    inp = inner_inputs(n)
    rows = np.zeros((n, len(INNER_FIELDS)))
    run_inner(make_inner(doc), inp, rows)
    rows_p = np.zeros((50, len(INNER_FIELDS)))
    run_inner(make_inner(doc, passthrough=True), {k: v[:50] for k, v in inp.items()}, rows_p)
    return {"doc": np.array(json.dumps(doc)), "note": np.array("jsbsim-b inner loop"),
            "out": rows, "out_passthrough": rows_p, "fields": np.array(INNER_FIELDS), **inp}


# ---------------------------------------------------------------- replay
def replay(case: dict):
    """Feed a stored case's inputs to today's core; return (out rows, nonfinite codes, W3, b)."""
    from firmware_py.core.formation import ControlOutput, FormationController

    doc = json.loads(str(case["doc"]))
    # The reference core (REFERENCE_COMMIT) has (13)'s cross-coupling term uncapped; a fixture's
    # document predates controller.cross_gain_max_k3, whose schema default would cap it (and
    # does, in jsbsim_b_switching): replayed like with like.
    doc.setdefault("controller", {}).setdefault("cross_gain_max_k3", 0.0)
    sc = build(doc)
    kinds = case["kind"]
    c = FormationController(sc, int(case["index"]), KIND_CODES[int(kinds[0])])
    out = ControlOutput()
    pub = np.zeros((4, 3))
    m = case["t"].shape[0]
    rows = np.zeros((m, len(OUT_FIELDS)))
    codes = np.zeros(m, dtype=np.int8)
    own = np.zeros(6)
    nbr = np.zeros(case["nbr"].shape[1:])
    valid = np.zeros(case["valid"].shape[1], dtype=bool)
    adj = np.zeros(case["adj"].shape[1])
    for k in range(m):
        kind = KIND_CODES[int(kinds[k])]
        if kind != c.kind:
            c.set_kind(kind)
        own[:] = case["own"][k]; nbr[...] = case["nbr"][k]
        valid[:] = case["valid"][k]; adj[:] = case["adj"][k]
        rc = c.update(int(case["t"][k]), own, nbr, valid, adj, out)
        codes[k] = output_row(c, rc, out, pub, rows[k])
    return rows, codes, np.array(c.esn.W3), np.array(c.esn.b)


# ---------------------------------------------------------------- closed loops: Table III
# The closed loops compared by their Table III figures (not their trajectories: the proposed law
# amplifies rounding, docs/reproduction.md). (name, scenario, overrides, wire_float32, slow)
TABLE3_RUNS = (
    ("paper-a", "paper-a", {}, False, False),
    ("paper-b-6s", "paper-b", {"scenario.duration_s": 6.0, "scenario.transient_s": 3.0}, False,
     False),
    # jsbsim-b's numbers under the paper's law (its path_sync, its bounded-policy learning and the
    # cap on (13)'s cross-coupling gain are this project's additions, which the reference core of
    # a4faddf does not have: compared like with like)
    ("jsbsim-b-10s-f32", "jsbsim-b", {"scenario.duration_s": 10.0, "scenario.transient_s": 5.0,
                                      "controller.path_sync": "none", "esn.policy": "quadratic",
                                      "esn.drift": "none", "controller.cross_gain_max_k3": 0.0},
     True, False),
    ("paper-b", "paper-b", {}, False, True),
)
TABLE3_FILE = FIXTURE_DIR / "table3.json"
REFERENCE_COMMIT = "a4faddf"  # the last pure-Python core (before the compiled core)


def reference_core(commit: str = REFERENCE_COMMIT):
    """The core of `commit` (`git archive` of firmware_py/core) as a fresh package; its
    formation module (with .REF_DIR, the folder to put on sys.path), or None outside git."""
    import importlib
    import subprocess
    import tarfile
    import tempfile
    from io import BytesIO

    try:
        blob = subprocess.run(["git", "-C", str(REPO), "archive", commit, "firmware_py/core"],
                              check=True, capture_output=True).stdout
    except (OSError, subprocess.CalledProcessError):
        return None
    tmp = Path(tempfile.mkdtemp(prefix="refcore-"))
    with tarfile.open(fileobj=BytesIO(blob)) as tf:
        tf.extractall(tmp, filter="data")
    pkg = f"refcore_{commit}"
    (tmp / "firmware_py" / "core").rename(tmp / pkg)
    sys.path.insert(0, str(tmp))
    mod = importlib.import_module(f"{pkg}.formation")
    mod.REF_DIR = str(tmp)
    return mod


def table3(run, controller_cls=None) -> dict:
    """{kind: Table III metrics dict} of one TABLE3_RUNS entry (None: diverged)."""
    from firmware_py.scenario import load_scenario
    from tools.flight.closed_loop import run_closed_loop

    _, scen, over, f32, _ = run
    sc = load_scenario(scen, over)
    out = {}
    for kind in KIND_CODES:
        kw = {} if controller_cls is None else {"controller_factory": controller_cls}
        r = run_closed_loop(sc, kind, record_every=1000, wire_float32=f32, **kw)
        out[kind] = None if r.diverged else r.metrics
    return out


def record_table3() -> None:
    """Table III of every TABLE3_RUNS entry from the pure-Python core of REFERENCE_COMMIT."""
    ref = reference_core()
    if ref is None:
        raise SystemExit("the Table III reference needs a git checkout")
    res = {"reference_commit": REFERENCE_COMMIT}
    for run in TABLE3_RUNS:
        res[run[0]] = table3(run, ref.FormationController)
        print(f"table3 {run[0]}: done", flush=True)
    TABLE3_FILE.write_text(json.dumps(res, indent=1, sort_keys=True) + "\n")


def load(name: str, directory: Path = FIXTURE_DIR) -> dict:
    with np.load(directory / f"{name}.npz", allow_pickle=False) as z:
        return {k: z[k] for k in z.files}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=FIXTURE_DIR)
    ap.add_argument("--table3", action="store_true",
                    help=f"(only) record the closed loops' Table III with the core of "
                         f"{REFERENCE_COMMIT} (git archive), into {TABLE3_FILE.name}")
    args = ap.parse_args()
    if args.table3:
        record_table3()
        return
    args.out.mkdir(parents=True, exist_ok=True)
    for name, arrays in record_cases().items():
        path = args.out / f"{name}.npz"
        np.savez_compressed(path, **arrays)
        print(f"{path.relative_to(REPO) if path.is_relative_to(REPO) else path}: "
              f"{path.stat().st_size / 1024:.0f} kB, {arrays['out'].shape[0]} ticks")


if __name__ == "__main__":
    main()
