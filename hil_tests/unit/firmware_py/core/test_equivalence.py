"""Back-to-back equivalence: the core of today against per-tick traces of the reference core.

The fixtures (hil_tests/fixtures/core_traces/*.npz, made by hil_tests/support/core_traces.py from
the pure-Python core of commit a4faddf, before the compiled core) hold every tick's inputs and
outputs of `FormationController.update` for every kind: paper-a with a topology switch, a refused
switch and the reconfiguration; paper-b's file at reservoir 1000 (proposed, backstepping, dob);
jsbsim-b's numbers on float32 wire images with `set_kind` in flight; the literal mode's
divergence and its latch; rejected inputs (own state non-finite, V ≤ 0, time backwards,
non-finite neighbour rows and weights, a first tick in flight); the f̃ guard and the θ̇ clip;
and `InnerLoop.update` (saturation, anti-windup, bad inputs, a dt gap, frozen integrators,
passthrough).

Every output of every tick must agree to REL relative (|a − b| ≤ REL·max(|a|, |b|); integers,
flags, return codes and first_nonfinite exactly). The inputs are replayed open loop, so a
difference cannot be amplified by a closed loop; it can only be carried by the controller's
own states (θ, Ŵ3, b, ζ).
"""

import numpy as np
import pytest

from hil_tests.support import core_traces as ct

REL = 1e-12
CASES = ["paper_a_proposed", "paper_a_backstepping_v1", "paper_b_proposed",
         "paper_b_backstepping", "paper_b_dob_v2", "jsbsim_b_switching", "literal_divergence",
         "rejected_inputs", "rejected_inputs_dob", "guard_and_theta_clip"]
EXACT = {"rc", "diverged", "diverged_at_usec", "rejected_inputs", "rejected_neighbours",
         "sat_phi", "sat_gamma", "sat_mu", "guard_active", "theta_clipped", "projections",
         "ticks", "rejoined_at_usec", "gamma_op"}


def _worst(ref: np.ndarray, got: np.ndarray, fields) -> tuple[float, str, int]:
    """Largest relative difference, the field and tick where it is (NaN == NaN, inf == inf)."""
    both_nan = np.isnan(ref) & np.isnan(got)
    scale = np.maximum(np.abs(ref), np.abs(got))
    with np.errstate(invalid="ignore"):  # inf − inf is NaN: taken as equal below (ref == got)
        diff = np.abs(ref - got)
    rel = np.where(both_nan | (ref == got), 0.0, diff / np.where(scale > 0, scale, 1.0))
    rel = np.where(np.isnan(rel), np.inf, rel)
    k, j = np.unravel_index(int(np.argmax(rel)), rel.shape)
    return float(rel[k, j]), str(fields[j]), int(k)


def test_fixtures_cover_what_they_claim():
    """The traces hold what the docstring says (a fixture cannot silently lose a case)."""
    F = list(ct.OUT_FIELDS)
    a = ct.load("paper_a_proposed")
    assert len({tuple(r) for r in a["adj"]}) >= 3                     # switches happened
    assert a["out"][-1, F.index("sat_phi")] > 0 and a["out"][-1, F.index("sat_mu")] > 0
    assert ct.load("paper_b_proposed")["w3_last"].shape == (6, 1006)  # reservoir 1000
    j = ct.load("jsbsim_b_switching")
    assert set(j["kind"].tolist()) == {0, 1, 2}
    lit = ct.load("literal_divergence")
    assert ct.NONFINITE_NAMES[int(lit["nonfinite"][-1])] == "w3_hat"
    assert (lit["out"][:, F.index("rc")] == 2).sum() > 30
    r = ct.load("rejected_inputs")
    assert (r["out"][:, F.index("rc")] == 1).sum() == 11
    assert r["out"][-1, F.index("rejected_neighbours")] == 6
    assert r["out"][-1, F.index("rejoined_at_usec")] == 500_000
    g = ct.load("guard_and_theta_clip")
    assert g["out"][-1, F.index("guard_active")] > 0 and g["out"][-1, F.index("theta_clipped")] > 0


@pytest.mark.parametrize("name", CASES)
def test_formation_update_reproduces_reference_trace(name):
    case = ct.load(name)
    rows, codes, w3, b = ct.replay(case)
    ref = case["out"]
    fields = ct.OUT_FIELDS
    exact = [j for j, f in enumerate(fields) if f in EXACT]
    np.testing.assert_array_equal(rows[:, exact], ref[:, exact])
    np.testing.assert_array_equal(codes, case["nonfinite"])
    rel, field, k = _worst(ref, rows, fields)
    assert rel <= REL, f"{name}: {field} at tick {k}: relative difference {rel:.3g}"
    rel_w, _, _ = _worst(case["w3_last"], w3, [f"W3[{i}]" for i in range(6)])
    rel_b, _, _ = _worst(case["b_last"][None, :], b[None, :], ["b"])
    assert rel_w <= REL and rel_b <= REL, (rel_w, rel_b)


def test_inner_loop_reproduces_reference_trace():
    case = ct.load("inner_loop")
    doc = __import__("json").loads(str(case["doc"]))
    inp = {k: v for k, v in case.items() if k.startswith("in_")}
    rows = np.zeros_like(case["out"])
    ct.run_inner(ct.make_inner(doc), inp, rows)
    rows_p = np.zeros_like(case["out_passthrough"])
    ct.run_inner(ct.make_inner(doc, passthrough=True), {k: v[:50] for k, v in inp.items()},
                 rows_p)
    for got, ref in ((rows, case["out"]), (rows_p, case["out_passthrough"])):
        rel, field, k = _worst(ref, got, ct.INNER_FIELDS)
        assert rel <= REL, f"inner loop: {field} at tick {k}: relative difference {rel:.3g}"
    assert (case["out"][:, 0] == 1).sum() == 6  # the six bad samples were rejected


def test_detector_catches_a_perturbed_core(monkeypatch):
    """A change of one part in 1e-10 in one gain is caught (the comparison can fail)."""
    from firmware_py.core.formation import FormationController

    init = FormationController.__init__

    def perturbed(self, *a, **kw):
        init(self, *a, **kw)
        self.bs.k3 *= 1.0 + 1e-10

    monkeypatch.setattr(FormationController, "__init__", perturbed)
    case = ct.load("paper_b_backstepping")
    rows, _, _, _ = ct.replay(case)
    rel, _, _ = _worst(case["out"], rows, ct.OUT_FIELDS)
    assert rel > REL


# ---------------------------------------------------------------- closed loops: Table III
# The proposed law amplifies rounding (docs/reproduction.md, "Sensitivity to float32 rounding":
# moving one initial position by 1e-12 m moves a 3-s along-track max fluctuation between 0.44
# and 4.69 m), so closed loops are compared by their Table III figures, not their trajectories.
# The reference figures (fixtures/core_traces/table3.json) are those of the pure-Python core of
# commit a4faddf itself (`core_traces.py --table3`). TABLE3_REL: on this platform the compiled
# step reproduces the reference's every tick bit for bit (the trace tests above), so the closed
# loops are identical and every figure agrees to 1e-9 relative or better. On a platform whose
# BLAS orders M = Ŵ3 z, ‖z‖² or ‖Ŵ3‖_F (esn_evaluate) differently the trace tests fail first
# and name the field; the proposed law's figures would then only agree to within the spread
# quoted above, and this bound would have to become that spread.
TABLE3_REL = 1e-9


def _table3_cases():
    out = []
    for run in ct.TABLE3_RUNS:
        marks = [pytest.mark.slow] if run[4] else []
        out.append(pytest.param(run, id=run[0], marks=marks))
    return out


@pytest.mark.parametrize("run", _table3_cases())
def test_closed_loop_table3_matches_reference(run):
    import json

    ref = json.loads(ct.TABLE3_FILE.read_text())[run[0]]
    got = ct.table3(run)
    worst = (0.0, "")
    for kind in ct.KIND_CODES:
        assert (got[kind] is None) == (ref[kind] is None), kind
        for uav, axes in ref[kind].items():
            for axis, figs in axes.items():
                for name, r in figs.items():
                    g = got[kind][uav][axis][name]
                    rel = abs(g - r) / max(abs(g), abs(r)) if g != r else 0.0
                    if rel > worst[0]:
                        worst = (rel, f"{kind} UAV {uav} {axis} {name}: {g!r} vs {r!r}")
    assert worst[0] <= TABLE3_REL, worst[1]
