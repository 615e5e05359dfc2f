"""tools.analysis.metrics: Table III's IAE, maximum fluctuation and offset, per UAV and axis."""
import math

import numpy as np
import pytest

from tools.analysis.metrics import TrackingMetrics, format_table, metrics_from_series

DT = 0.002


def _series(fn, seconds, n=2):
    t = np.arange(int(round(seconds / DT))) * DT
    e = np.zeros((len(t), n, 3))
    for k, tk in enumerate(t):
        e[k] = fn(tk)
    return t, e


def test_constant_error():
    t, e = _series(lambda tk: [[1.0, -2.0, 0.5], [0.0, 3.0, -4.0]], 10.0)
    m = metrics_from_series(t, e, DT, 2.0, [1, 2])
    assert m["1"]["x"] == pytest.approx({"iae": 10.0, "max_fluctuation": 1.0, "offset": 1.0})
    assert m["1"]["y"] == pytest.approx({"iae": 20.0, "max_fluctuation": 2.0, "offset": 2.0})
    assert m["2"]["z"] == pytest.approx({"iae": 40.0, "max_fluctuation": 4.0, "offset": 4.0})
    assert m["2"]["x"] == {"iae": 0.0, "max_fluctuation": 0.0, "offset": 0.0}


def test_sinusoid_has_no_offset_and_iae_two_over_pi():
    a, w = 3.0, 2 * math.pi  # 1 Hz, 20 whole periods after a 1 s transient
    t, e = _series(lambda tk: [[a * math.sin(w * tk) + 0.25, 0, 0]], 21.0, n=1)
    m = metrics_from_series(t, e, DT, 1.0, [7])["7"]["x"]
    assert m["offset"] == pytest.approx(0.25, abs=1e-6)
    assert m["max_fluctuation"] == pytest.approx(a + 0.25, abs=1e-3)
    # reference: the same left Riemann sum computed directly
    ref = np.abs(a * np.sin(w * t) + 0.25).sum() * DT
    assert m["iae"] == pytest.approx(ref, rel=1e-12)
    assert m["iae"] == pytest.approx(2 * a / math.pi * 21.0, rel=0.02)


def test_transient_counts_in_iae_but_not_in_fluctuation_or_offset():
    t, e = _series(lambda tk: [[50.0 if tk < 1.0 else 1.0, 0, 0]], 5.0, n=1)
    m = metrics_from_series(t, e, DT, 1.0, [1])["1"]["x"]
    assert m["max_fluctuation"] == pytest.approx(1.0)
    assert m["offset"] == pytest.approx(1.0)
    assert m["iae"] == pytest.approx(50.0 * 1.0 + 1.0 * 4.0)


def test_offset_is_absolute_value_of_the_mean_not_mean_of_absolute_value():
    t, e = _series(lambda tk: [[1.0 if int(tk / DT) % 2 else -1.0, 0, 0]], 2.0, n=1)
    m = metrics_from_series(t, e, DT, 0.0, [1])["1"]["x"]
    assert m["offset"] == pytest.approx(0.0, abs=1e-12)
    assert m["max_fluctuation"] == 1.0


def test_run_shorter_than_transient_has_no_steady_state_figures():
    m = TrackingMetrics(1, 10.0)
    m.update(0.0, np.ones((1, 3)), DT)
    arr = m.arrays()
    assert math.isnan(arr["max_fluctuation"][0, 0]) and math.isnan(arr["offset"][0, 0])
    assert arr["iae"][0, 0] == pytest.approx(DT)


def test_bad_construction_is_refused():
    with pytest.raises(ValueError):
        TrackingMetrics(0, 1.0)
    with pytest.raises(ValueError):
        TrackingMetrics(1, -1.0)
    with pytest.raises(ValueError):
        TrackingMetrics(1, float("nan"))


def test_table_names_every_controller_and_marks_a_diverged_one():
    t, e = _series(lambda tk: [[1.0, 2.0, 3.0]], 1.0, n=1)
    m = metrics_from_series(t, e, DT, 0.0, [1])
    text = format_table({"proposed": None, "backstepping": m, "dob": m}, title="T")
    assert "diverged" in text and "backstepping" in text and "dob" in text
    assert "IAE" in text and "offset" in text and "max fluctuation" in text


def test_update_ticks_is_a_loop_of_update_bit_for_bit():
    """`update_ticks` (one compiled call over a recorded series) adds the same terms in the same
    order as `update` tick by tick: the same sums to the last bit, over any chosen ticks, with a
    NaN kept where `update` keeps it."""
    rng = np.random.default_rng(7)
    t = np.arange(3000) * DT
    e = rng.normal(0.0, 2.0, (len(t), 3, 3))
    e[1200, 1, 2] = np.nan
    for ticks in (np.arange(len(t)), np.flatnonzero(rng.random(len(t)) < 0.6),
                  np.arange(0, 1000), np.arange(0)):
        loop, once = TrackingMetrics(3, 1.5), TrackingMetrics(3, 1.5)
        for k in ticks:
            loop.update(float(t[k]), e[k], DT)
        once.update_ticks(t, e, ticks, DT)
        assert (loop.n_ticks, loop.n_steady) == (once.n_ticks, once.n_steady)
        for name, a in loop.arrays().items():
            b = once.arrays()[name]
            assert np.array_equal(a, b, equal_nan=True), name
            assert a.tobytes() == b.tobytes(), name
    # one UAV's column as a view (the per-UAV table of `formation fly`)
    col, full = TrackingMetrics(1, 1.5), TrackingMetrics(3, 1.5)
    col.update_ticks(t, e[:, 2:3, :], np.arange(len(t)), DT)
    full.update_ticks(t, e, np.arange(len(t)), DT)
    assert col.arrays()["iae"].tobytes() == full.arrays()["iae"][2:3].tobytes()
