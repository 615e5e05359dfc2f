"""sitl.disturbance.Disturbance: (64) plus Gaussian noise, deterministic per (seed, sample)."""
import math

import numpy as np
import pytest

from firmware_py.scenario import load_scenario
from sitl.disturbance import Disturbance

TICK_US = 2000


def _section(**over):
    sc = load_scenario("paper-b", {f"disturbance.{k}": v for k, v in over.items()})
    return sc.disturbance


def _wind(d, ticks, n=3):
    out = np.zeros((n, 3))
    rows = []
    for k in ticks:
        d.eval_into(k * TICK_US, out)
        rows.append(out.copy())
    return np.array(rows)


def test_deterministic_part_is_equation_64():
    d = Disturbance(_section(noise_std_m_s=[0.0, 0.0, 0.0]), 2)
    out = np.zeros((2, 3))
    for t_s in (0.0, 1.234, 17.5, 300.002):
        d.eval_into(int(round(t_s * 1e6)), out)
        expect = [5 * math.sin(0.1 * t_s), 3 * math.cos(0.1 * t_s), 3 * math.cos(0.5 * t_s)]
        np.testing.assert_allclose(out, [expect, expect], atol=1e-12)


def test_scale_amplitude_frequency_and_phase_come_from_the_section():
    d = Disturbance(_section(noise_std_m_s=[0.0, 0.0, 0.0], scale=2.0,
                             amplitude_m_s=[1.0, 2.0, 4.0], omega_rad_s=[1.0, 2.0, 3.0],
                             phase=["cos", "sin", "sin"]), 1)
    out = np.zeros((1, 3))
    d.eval_into(500_000, out)
    np.testing.assert_allclose(out[0], [2 * math.cos(0.5), 4 * math.sin(1.0), 8 * math.sin(1.5)],
                               atol=1e-12)


def test_noise_depends_only_on_seed_and_sample_not_on_call_order():
    ticks = list(range(0, 5000, 7))
    forward = _wind(Disturbance(_section(), 3), ticks)
    rng = np.random.default_rng(0)
    order = rng.permutation(len(ticks))
    d = Disturbance(_section(), 3)
    shuffled = np.zeros_like(forward)
    out = np.zeros((3, 3))
    for j in order:
        d.eval_into(ticks[j] * TICK_US, out)
        shuffled[j] = out
    np.testing.assert_array_equal(forward, shuffled)


def test_noise_is_held_over_its_sample_period():
    d = Disturbance(_section(), 3, sample_us=TICK_US)
    a = np.zeros((3, 3))
    b = np.zeros((3, 3))
    d.eval_into(10 * TICK_US, a)
    d.eval_into(10 * TICK_US + 1000, b)  # a 1 kHz physics loop, mid-sample
    det = np.zeros(3)
    np.testing.assert_allclose(a - d.deterministic_into(10 * TICK_US, det),
                               b - d.deterministic_into(10 * TICK_US + 1000, det), atol=1e-12)


def test_another_seed_gives_other_noise():
    a = _wind(Disturbance(_section(noise_seed=1), 3), range(100))
    b = _wind(Disturbance(_section(noise_seed=2), 3), range(100))
    assert np.abs(a - b).max() > 0.1


def test_noise_is_gaussian_with_the_configured_std_and_independent_per_vehicle_and_axis():
    std = np.array([0.5, 1.0, 2.0])
    d = Disturbance(_section(noise_std_m_s=list(std), scale=0.0), 3)
    w = _wind(d, range(20000))  # 40 s of 2 ms samples
    assert np.abs(w.mean(axis=0)).max() < 0.05
    np.testing.assert_allclose(w.std(axis=0), np.tile(std, (3, 1)), rtol=0.03)
    flat = (w / std).reshape(len(w), 9)
    corr = np.corrcoef(flat.T)
    assert np.abs(corr - np.eye(9)).max() < 0.05


def test_model_none_is_calm_air():
    d = Disturbance(_section(model="none"), 2)
    out = np.ones((2, 3))
    d.eval_into(123456, out)
    assert not out.any()


def test_negative_time_is_refused():
    d = Disturbance(_section(), 1)
    with pytest.raises(ValueError, match="time_usec"):
        d.eval_into(-1, np.zeros((1, 3)))


def test_plain_dict_section_is_accepted():
    sec = _section().as_dict()
    a = _wind(Disturbance(sec, 2), range(10), n=2)
    b = _wind(Disturbance(_section(), 2), range(10), n=2)
    np.testing.assert_array_equal(a, b)


def test_construction_loads_the_compiled_kernels_so_the_first_step_does_not_stall():
    """In a fresh process the first call of a cached numba kernel takes 1-1.6 s (its typing
    registry); in a lockstep flight's first step that put every firmware in failsafe at t = 0.
    Constructing the wind of (64) and model (1) loads their kernels, once; a reset and the
    flight's own calls then add no signature (an added one would be a second load, or a
    compile, in the flight)."""
    import subprocess
    import sys
    import textwrap

    from hil_tests.support.processes import REPO_ROOT

    code = textwrap.dedent("""
        import numpy as np
        from firmware_py.scenario import load_scenario
        from sitl import disturbance as dist, kinematic as kin
        from sitl.kinematic_backend import KinematicBackend
        from firmware_py.base.structs import ActuatorCommand
        assert not dist.wind_into.signatures and not kin.kinematic_step.signatures
        d = dist.Disturbance(load_scenario("jsbsim-b").disturbance, 3)
        loaded = list(dist.wind_into.signatures)
        assert loaded, "the constructor did not load the wind kernel"
        d.reset()
        d.eval_into(2000, np.zeros((3, 3)))
        assert list(dist.wind_into.signatures) == loaded
        b = KinematicBackend(load_scenario("paper-b"))
        loaded = list(kin.kinematic_step.signatures)
        assert loaded, "the constructor did not load model (1)'s step"
        b.reset()
        b.step(2000, [ActuatorCommand(s) for s in b.sysids])
        assert list(kin.kinematic_step.signatures) == loaded
        print("ok")
    """)
    out = subprocess.run([sys.executable, "-c", code], cwd=REPO_ROOT, capture_output=True,
                         text=True, timeout=300)
    assert out.returncode == 0 and out.stdout.strip() == "ok", out.stderr
