"""Issue 12's first target, through the full stack: the default `formation fly` (jsbsim-b, the
proposed controller with the path-parameter coordination, three firmware processes and the
JSBSim simulator in lockstep, 120 s) holds the formation's shape error after the transient within
2 m, and reports it beside Table III (metrics.json `_shape`, table.txt).

Measured 2026-12-17: 1.11 m under the paper's law; 1.108 m under the bounded-policy variant,
jsbsim-b's learning since that day (issue 13). With the J3Cub's airspeed integral at 0.06, as
until that day, the paper's law gave 2.04 m and this test failed (docs/controller.md, "The
airspeed hold's integral"). The closed loop on jsbsim-b is chaotic (a 1 mm change moves its
maxima by up to 8 %), but lockstep makes this one flight the same every time.
"""
from __future__ import annotations

import json

import pytest

from hil_tests.support.processes import run_formation

SHAPE_TARGET_M = 2.0  # the target, not a measured figure


@pytest.mark.slow
@pytest.mark.timeout(900)
def test_the_default_flight_keeps_the_formation_within_2_m(tmp_path):
    run = tmp_path / "run"
    cp = run_formation(["fly", "--run-dir", str(run), "--no-progress"], timeout_s=840)
    assert cp.returncode == 0, cp.stdout[-2000:] + cp.stderr[-2000:]
    doc = json.loads((run / "metrics.json").read_text())
    assert doc["_scenario"]["name"] == "jsbsim-b" and doc["_scenario"]["duration_s"] == 120.0
    assert doc["_runs"]["proposed"]["status"] == "complete"
    shape = doc["_shape"]["proposed"]
    print(f"\nshape error after the transient {shape['max_m']:.3f} m, at the end "
          f"{shape['final_m']:.3f} m")
    assert shape["max_m"] <= SHAPE_TARGET_M
    assert "formation shape error" in (run / "table.txt").read_text()
