"""The in-process kinematic closed loop (tools.flight.closed_loop) and `formation reproduce`, on
SHORT scenarios: paper-b cut to a few seconds (CI time), reservoir 100 where the ESN is not the
subject.

Error bounds: measured with this code on these exact short scenarios (deterministic: fixed noise
and reservoir seeds), then given a margin of ×1.5 on the measured figure, so that a change that
makes tracking markedly worse fails while harmless round-off does not. The measured figures are
written next to each bound (BOUNDS below); re-measure with
`python3 -m pytest hil_tests/flights/test_closed_loop.py -s -k measure` after a deliberate change
of the controller and update them in the same commit, with the reason.
"""
import json
import math
import subprocess
import sys

import numpy as np
import pytest

from firmware_py.core.formation import FormationController
from firmware_py.scenario import load_scenario
from tools.flight.closed_loop import _tick_ok, run_closed_loop

SHORT = {"scenario.duration_s": 4.0, "scenario.transient_s": 2.0, "esn.reservoir": 100}
MARGIN = 1.5

# kind -> axis -> (measured worst-UAV max_fluctuation after 2 s (m), measured worst-UAV IAE (m·s)),
# measured on 2026-12-13 with the code of that day; `pytest … -s -k measure` prints them.
# proposed re-measured on 2026-12-13 after scenarios/paper-b.toml got esn.substeps = 10 (was 1:
# x (10.0915, 25.1608), y (1.5662, 1.2464), z (2.4133, 14.8709)); the baselines do not use it.
MEASURED = {
    "backstepping": {"x": (10.1098, 25.1624), "y": (2.9085, 7.0977), "z": (2.4133, 14.8745)},
    "dob": {"x": (10.0407, 25.0533), "y": (2.8321, 7.0357), "z": (2.4645, 14.9209)},
    "proposed": {"x": (10.0991, 25.1628), "y": (0.6922, 1.0478), "z": (2.4133, 14.8751)},
}


def _short(**extra):
    return load_scenario("paper-b", {**SHORT, **extra})


_FLOWN: dict = {}


def _flown(kind):
    """The SHORT flight of `kind`, flown once per test session (CI time)."""
    if kind not in _FLOWN:
        _FLOWN[kind] = run_closed_loop(_short(), kind)
    return _FLOWN[kind]


@pytest.mark.parametrize("kind", ["backstepping", "dob", "proposed"])
def test_closed_loop_tracks_within_measured_bounds(kind):
    res = _flown(kind)
    assert not res.diverged, res.summary()
    assert res.n_ticks_run == res.n_ticks_planned == 2000
    assert res.rejected_inputs == [0, 0, 0]
    # Metrics on every tick, series decimated by 10 (plus tick 0).
    assert len(res.t_s) == 200 and res.series["e_m"].shape == (200, 3, 3)
    assert np.isfinite(res.series["e_m"]).all()
    for axis in "xyz":
        maxf = max(res.metrics[u][axis]["max_fluctuation"] for u in res.metrics)
        iae = max(res.metrics[u][axis]["iae"] for u in res.metrics)
        meas_maxf, meas_iae = MEASURED[kind][axis]
        print(f"\nmeasure {kind} {axis}: max_fluctuation {maxf:.4f} m, iae {iae:.4f} m·s")
        assert maxf <= MARGIN * meas_maxf, (axis, maxf, meas_maxf)
        assert iae <= MARGIN * meas_iae, (axis, iae, meas_iae)
    # The error ends well below the initial one (‖e(0)‖ = 15 m for UAV 1 and 2).
    e0 = np.abs(res.series["e_m"][0]).max()
    assert np.abs(res.series["e_m"][-20:]).max() < e0


def test_the_learned_feedforward_is_active_in_the_proposed_controller():
    res = _flown("proposed")
    assert not res.diverged
    assert np.nanmax(res.series["w3_norm"]) > 0.0          # Ŵ3 learns from 0
    assert np.nanmax(np.abs(res.series["u_ff"])) > 0.0      # and reaches the control signal
    assert set(np.unique(res.series["gamma_op"])) <= {0.0, 1.0}


def test_baselines_carry_no_learned_feedforward():
    for kind in ("backstepping", "dob"):
        res = _flown(kind)
        assert not np.abs(res.series["u_ff"]).any()


def test_runs_are_deterministic():
    sc = _short(**{"scenario.duration_s": 1.0, "scenario.transient_s": 0.5})
    a = run_closed_loop(sc, "proposed")
    b = run_closed_loop(sc, "proposed")
    assert a.metrics == b.metrics
    np.testing.assert_array_equal(a.series["state"], b.series["state"])


def test_literal_mode_divergence_is_detected_and_reported_with_its_time():
    # (42) as printed, explicit Euler at 2 ms, Scenario B's numbers (equations.md §5: diverges
    # within tens of milliseconds). The loop must stop and say when and what, not carry on.
    sc = load_scenario("paper-b", {"scenario.duration_s": 1.0, "esn.mode": "literal"})
    res = run_closed_loop(sc, "proposed")
    assert res.diverged
    assert 0.0 < res.diverged_at_s < 1.0
    assert res.first_nonfinite                      # names the quantity
    assert res.diverged_vehicle in (1, 2, 3)
    assert res.n_ticks_run < res.n_ticks_planned
    assert res.n_ticks_run == pytest.approx(res.diverged_at_s / 0.002, abs=1)
    # The series stop where the run stopped, and hold no values recorded after it.
    assert res.t_s[-1] <= res.diverged_at_s
    s = res.summary()
    assert s["diverged"] and s["diverged_at_s"] == res.diverged_at_s
    assert s["first_nonfinite"] == res.first_nonfinite


def test_reproduce_writes_the_run_folder_and_reports_a_divergence(tmp_path):
    cmd = [sys.executable, "-m", "tools", "reproduce", "paper-b", "--out", str(tmp_path),
           "--duration", "0.5", "--set", "esn.reservoir=100", "--set", "esn.mode=literal",
           "--no-progress"]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=240, cwd=tmp_path)
    assert "Traceback" not in proc.stderr, proc.stderr
    folders = list(tmp_path.iterdir())
    assert len(folders) == 1 and folders[0].name.endswith("-paper-b")
    run = folders[0]
    doc = json.loads((run / "metrics.json").read_text())
    scenario = json.loads((run / "scenario.json").read_text())
    assert scenario["esn"]["mode"] == "literal" and scenario["scenario"]["duration_s"] == 0.5
    for kind in ("backstepping", "dob"):
        assert set(doc[kind]) == {"1", "2", "3"}
        assert set(doc[kind]["1"]) == {"x", "y", "z"}
        assert set(doc[kind]["1"]["x"]) == {"iae", "max_fluctuation", "offset"}
        assert not doc["_runs"][kind]["diverged"]
        # beside Table III (tools/analysis/shape.py)
        assert math.isfinite(doc["_shape"][kind]["final_m"])
        assert f"{kind}: formation shape error" in proc.stdout
    if doc["_runs"]["proposed"]["diverged"]:
        assert doc["proposed"] is None
        assert doc["_runs"]["proposed"]["diverged_at_s"] < 0.5
        assert "DIVERGED at t =" in proc.stdout
        assert proc.returncode == 1
    pngs = sorted(p.name for p in run.glob("*.png"))
    assert "fig12_comparison.png" in pngs and "fig07_trajectories_backstepping.png" in pngs
    assert "shape_error_backstepping.png" in pngs
    assert (run / "table.txt").read_text().startswith("Table III")
    # issue 13: what the proposed controller's learning is, where the figures are
    law = doc["_runs"]["proposed"]["learning_law"]
    assert law == "the paper's law ((32), quadratic policy, literal mode)"
    proposed_line = next(ln for ln in (run / "table.txt").read_text().splitlines()
                         if ln.startswith("proposed: "))
    assert f"; learning: {law}" in proposed_line
    assert "learning_law" not in doc["_runs"]["backstepping"]


def test_learned_virtual_control_feedforward_vanishes_when_r_tau_e_block_equals_r_d():
    # docs/reproduction.md, "Why …", point 1: every term of (42) is a multiple of P̄ = P_τ − P_d
    # (or of M), whose e-block is R_τ,e⁻¹ − R_d⁻¹. With the paper's R_τ = I6, R_d = I3 it is 0,
    # so the first rows of Ŵ3 never move and f_id* ≡ 0; with R_τ ≠ R_d they do.
    for r_tau, r_d, zero in ((1.0, 1.0, True), (2.0, 1.0, False)):
        sc = _short(**{"scenario.duration_s": 1.0, "esn.r_tau": r_tau, "esn.r_d": r_d})
        res = run_closed_loop(sc, "proposed")
        assert not res.diverged
        peak = np.abs(res.series["fid_ff"]).max()
        assert (peak == 0.0) == zero, (r_tau, r_d, peak)


class _Recording:
    """A real FormationController that also records what the loop hands it (no behaviour change
    unless `nan_from_tick` is set, which then corrupts its roll command from that tick on)."""

    def __init__(self, log, nan_from_tick=None):
        self.log = log
        self.nan_from_tick = nan_from_tick

    def __call__(self, scenario, index, kind):
        from firmware_py.core.formation import FormationController

        log, nan_from = self.log, self.nan_from_tick

        class Rec(FormationController):
            def update(self, time_usec, own, nbr, nbr_valid, adjacency_row, out):
                rc = super().update(time_usec, own, nbr, nbr_valid, adjacency_row, out)
                pub = np.zeros((4, 3))
                self.publish_into(pub)
                log.append((self.index, time_usec, nbr.copy(), nbr_valid.copy(),
                            adjacency_row.copy(), pub, own.copy()))
                if nan_from is not None and time_usec >= nan_from * 2000 and self.index == 1:
                    out.phi_c_rad = float("nan")
                return rc

        return Rec(scenario, index, kind)


def test_neighbours_see_each_others_rows_one_tick_old_and_nobody_at_tick_zero():
    log = []
    sc = _short(**{"scenario.duration_s": 0.05})
    res = run_closed_loop(sc, "backstepping", controller_factory=_Recording(log))
    assert not res.diverged
    by = {(i, t): (nbr, valid, adj, pub, own) for i, t, nbr, valid, adj, pub, own in log}
    n_ticks = sc.n_ticks
    for k in range(n_ticks):
        t = k * 2000
        for i in range(3):
            nbr, valid, adj, _, own = by[(i, t)]
            assert adj[i] == 0.0
            if k == 0:
                assert not valid.any() and not adj.any()  # nobody has published yet
                continue
            assert valid.all()
            assert (adj[[j for j in range(3) if j != i]] == 1.0).all()  # complete graph
            for j in range(3):
                if j != i:  # row j = what j published at tick k−1, not at tick k
                    np.testing.assert_array_equal(nbr[j], by[(j, t - 2000)][3])
    # The state a controller gets at tick k is the fleet's after k steps (not a later one).
    np.testing.assert_array_equal(by[(0, 0)][4][:3], sc.vehicles[0].position_m)


def test_a_non_finite_command_is_caught_by_the_loop_with_vehicle_time_and_quantity():
    res = run_closed_loop(_short(**{"scenario.duration_s": 0.5}), "backstepping",
                          controller_factory=_Recording([], nan_from_tick=100))
    assert res.diverged
    assert res.diverged_at_s == pytest.approx(0.2)
    assert res.diverged_vehicle == 2
    assert res.first_nonfinite == "phi_c_rad"
    assert res.divergence_reason == "non-finite command"
    assert res.n_ticks_run == 100
    assert res.metrics["1"]["x"]["iae"] > 0.0  # the ticks flown are kept, and marked diverged


class _ThroughMethods(FormationController):
    """A FormationController whose own update and publish_into run: the loop's Python path."""

    def update(self, *args, **kwargs):
        return super().update(*args, **kwargs)

    def publish_into(self, nbr_row):
        super().publish_into(nbr_row)


def _same_flight(a, b):
    assert json.dumps(a.summary() | {"wall_s": 0}) == json.dumps(b.summary() | {"wall_s": 0})
    assert json.dumps(a.metrics) == json.dumps(b.metrics)  # NaN-safe, bit for bit via repr
    assert a.series.keys() == b.series.keys()
    for name in a.series:
        np.testing.assert_array_equal(a.series[name], b.series[name], err_msg=name)


@pytest.mark.parametrize("name,over,f32,blowup", [
    ("paper-b", {**SHORT, "scenario.duration_s": 3.0}, False, None),
    # topology switches and the reconfiguration
    ("paper-a", {"scenario.duration_s": 9.0, "esn.reservoir": 100}, True, None),
    # coordination with the airspeed hold, the wire's rounding, the bounded policy
    ("paper-b", {**SHORT, "controller.path_sync": "consensus",
                 "sitl.kinematic_airspeed_tau_s": 3.0, "esn.policy": "bounded",
                 "esn.drift": "backstepping"}, True, None),
    # the literal law's divergence on its first ticks
    ("paper-b", {**SHORT, "scenario.duration_s": 0.2, "esn.mode": "literal"}, False, None),
    # the loop's own check: an error beyond blowup_m ends the run
    ("paper-b", {**SHORT, "scenario.duration_s": 0.5}, False, 10.2),
])
@pytest.mark.parametrize("kind", ["proposed", "backstepping", "dob"])
def test_the_compiled_tick_flies_the_python_loops_flight_bit_for_bit(name, over, f32, blowup,
                                                                      kind):
    """run_closed_loop runs the controllers' tick as one kernel (_laws_tick) when they are plain
    FormationControllers, and through their methods otherwise: the same flight either way."""
    sc = load_scenario(name, over)
    kw = {"record_every": 1, "wire_float32": f32}
    if blowup is not None:
        kw["blowup_m"] = blowup
    compiled = run_closed_loop(sc, kind, **kw)
    python = run_closed_loop(sc, kind, controller_factory=_ThroughMethods, **kw)
    _same_flight(compiled, python)
    if blowup is not None:
        assert compiled.diverged and "beyond" in compiled.divergence_reason


def test_the_compiled_tick_check_catches_a_non_finite_command_or_error():
    e = np.zeros((3, 3))
    cmd = np.zeros(3)
    assert _tick_ok(cmd, cmd, e, 1.0)
    for bad in (float("nan"), float("inf")):
        c = cmd.copy()
        c[2] = bad
        assert not _tick_ok(c, cmd, e, 1.0) and not _tick_ok(cmd, c, e, 1.0)
        b = e.copy()
        b[1, 2] = bad
        assert not _tick_ok(cmd, cmd, b, 1.0)
    b = e.copy()
    b[0, 0] = -1.5
    assert not _tick_ok(cmd, cmd, b, 1.0) and _tick_ok(cmd, cmd, b, 1.5)
