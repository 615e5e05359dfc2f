"""firmware_py.base.geo: the scenario origin, local NED and the paper frame (x north, y east,
z up)."""
import math

import pytest

from firmware_py.base.geo import LocalFrame, ned_from_paper, paper_from_ned


def test_origin_maps_to_zero():
    f = LocalFrame(47.397742, 8.545594, 100.0)
    assert f.paper_from_geodetic(47.397742, 8.545594, 100.0) == pytest.approx((0.0, 0.0, 0.0))


def test_paper_frame_is_ned_with_z_up():
    f = LocalFrame(47.0, 8.0, 10.0)
    lat, lon, alt = f.geodetic_from_paper(0.0, 0.0, 500.0)
    assert alt == pytest.approx(510.0)  # z up = altitude above the origin
    n, e, d = f.ned_from_geodetic(lat, lon, alt)
    assert d == pytest.approx(-500.0)
    assert paper_from_ned(1.0, 2.0, 3.0) == (1.0, 2.0, -3.0)
    assert ned_from_paper(*paper_from_ned(1.0, 2.0, 3.0)) == (1.0, 2.0, 3.0)


def test_north_and_east_scale_like_the_earth():
    f = LocalFrame(47.0, 8.0, 0.0)
    lat, lon, _ = f.geodetic_from_paper(1000.0, 0.0, 0.0)
    assert lon == pytest.approx(8.0)
    # one degree of latitude is ~111.2 km at 47°N
    assert (lat - 47.0) * 111_200 == pytest.approx(1000.0, rel=3e-3)
    lat, lon, _ = f.geodetic_from_paper(0.0, 1000.0, 0.0)
    assert lat == pytest.approx(47.0)
    assert (lon - 8.0) * 111_320 * math.cos(math.radians(47.0)) == pytest.approx(1000.0, rel=3e-3)


@pytest.mark.parametrize("xyz", [(0.0, 0.0, 0.0), (3000.0, -2500.0, 1000.0), (-10.5, 7.25, -3.0)])
def test_round_trip_is_exact_to_rounding(xyz):
    f = LocalFrame(-33.9, 151.2, 20.0)
    back = f.paper_from_geodetic(*f.geodetic_from_paper(*xyz))
    assert back == pytest.approx(xyz, abs=1e-6)


def test_the_array_form_is_the_scalar_one_element_by_element():
    """`geodetic_from_paper_arrays` (the ACMI export's) gives `geodetic_from_paper` of each
    element to the bit, NaN where a coordinate is NaN."""
    import numpy as np

    f = LocalFrame(47.397742, 8.545594, 488.0)
    rng = np.random.default_rng(2)
    x, y, z = rng.normal(0.0, 3000.0, (3, 500))
    x[7] = np.nan
    lat, lon, alt = f.geodetic_from_paper_arrays(x, y, z)
    for k in range(500):
        want = f.geodetic_from_paper(float(x[k]), float(y[k]), float(z[k]))
        got = (float(lat[k]), float(lon[k]), float(alt[k]))
        assert got == want or (k == 7 and np.isnan(got[0]) and got[1:] == want[1:]), k
