"""Compile (or load from numba's cache) every kernel of the compiled core once.

A process whose cache is cold compiles the core on its first update() (11–19 s measured on the
2-core development machine, docs/controller.md); N firmware processes started together would each
do it. Run this once first, so that they load the cached kernels (< 0.1 s each):

    python3 -m firmware_py.core.warmup

The test suite does it once per session before it starts a process (hil_tests/conftest.py). The
kernels are compiled for the argument types the firmware and the tools pass: float64 own[6],
nbr[N, 4, 3], adjacency_row[N], bool nbr_valid[N], int time in µs.
"""
from __future__ import annotations

import time


def _scenario():
    from firmware_py.scenario import scenario_from_dict

    doc = {
        "scenario": {"name": "warmup", "duration_s": 1.0, "transient_s": 0.5},
        "leader": {"path": "paper_b_lissajous", "theta0_rad": 0.0, "theta_dot0_rad_s": 0.01,
                   "params": {"ax_m": 1000.0, "ay_m": 1500.0, "z_m": 1000.0}},
        "controller": {"kind": "proposed", "k1": 1.0, "k2": 0.1, "k3": 1.0},
        "esn": {"reservoir": 20, "density": 0.1},
        "graph": {"topologies": [[[0, 1], [1, 0]]]},
        "formation": {"offsets_m": [[0.0, 0.0, 0.0], [-20.0, -20.0, 0.0]],
                      "change_t_s": [0.01], "change_offsets_m": [[[0.0, 0.0, 0.0],
                                                                 [-10.0, -10.0, 0.0]]]},
        "vehicle": [{"sysid": 1, "psi_rad": 1.5708}, {"sysid": 2, "psi_rad": 1.5708}],
    }
    return scenario_from_dict(doc, "<warmup>")


def warm_up() -> float:
    """Run every compiled path once; return the seconds it took."""
    import numpy as np

    from .formation import ControlOutput, FormationController
    from .inner_loop import InnerLoop, InnerLoopOutput

    t0 = time.perf_counter()
    sc = _scenario()
    own = np.array([*sc.vehicles[0].position_m, sc.vehicles[0].psi_rad, 0.0, 30.0])
    nbr = np.zeros((2, 4, 3))
    valid = np.array([False, True])
    adj = np.array([0.0, 1.0])
    for kind in ("proposed", "backstepping", "dob"):
        c, out = FormationController(sc, 0, kind), ControlOutput()
        for k in range(3):
            c.update(k * 2000, own, nbr, valid, adj, out)
        c.reset()
        c.update(500_000, own, nbr, valid, adj, out)  # a start in flight: rejoin
    il, iout = InnerLoop(sc.inner_loop, 30.0), InnerLoopOutput()

    class _St:
        roll_rad = pitch_rad = gamma_rad = 0.0
        rollspeed_rad_s = pitchspeed_rad_s = yawspeed_rad_s = 0.0
        airspeed_m_s = 30.0
        vx_m_s, vy_m_s, vz_m_s, yaw_rad = 30.0, 0.0, 0.0, 0.0

    il.update(2000, 0.1, 0.0, _St(), iout)
    il.hold_altitude_gamma(1000.0, 990.0)
    from .offsets import FormationOffsets
    from .paths import make_path

    # the analyses' series (formation fly, replay, the shape error)
    FormationOffsets(sc.formation, 2).positions_m(np.array([0.0, 0.02]))
    make_path(sc.leader.path, sc.leader.params).tangents(np.array([0.0, np.nan]))
    return time.perf_counter() - t0


_warm = False


def warm_up_once() -> float:
    """`warm_up()` the first time in this process (a firmware loads the kernels before its
    schedule starts: Host.prepare); 0.0 after that."""
    global _warm
    if _warm:
        return 0.0
    _warm = True
    return warm_up()


if __name__ == "__main__":
    print(f"compiled core ready in {warm_up():.2f} s")
