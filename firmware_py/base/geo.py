"""Frames: geodetic (lat, lon, alt) ↔ local NED ↔ the paper's frame (x north, y east, z up).

The scenario's `[origin]` (lat_deg, lon_deg, alt_m) is the common origin of every vehicle. The
mapping is flat-earth (a local tangent plane with the WGS-84 radii of curvature at the origin's
latitude): north = R_M Δlat, east = R_N cos(lat0) Δlon, up = alt − alt0. Why flat-earth: the
paper's flights stay within a few km of the origin, where its horizontal error grows like d²/R
(under 2 m at 5 km) and the same mapping is used both ways, so a round trip is exact to rounding.
Altitude is geodetic altitude (JSBSim's `position/h-sl-ft` over its sea-level ellipsoid), so "up"
follows the curved surface, not the tangent plane: that is the altitude a Pixhawk would hold.

The paper frame is local NED with z negated (docs/decisions.md, "Frames").
"""
from __future__ import annotations

import math

# WGS-84 ellipsoid.
WGS84_A_M = 6378137.0
WGS84_E2 = 6.69437999014e-3


class LocalFrame:
    """Flat-earth mapping about one origin. Pure arithmetic: no allocation per call."""

    __slots__ = ("lat0_deg", "lon0_deg", "alt0_m", "_m_per_rad_lat", "_m_per_rad_lon")

    def __init__(self, lat0_deg: float, lon0_deg: float, alt0_m: float) -> None:
        self.lat0_deg = float(lat0_deg)
        self.lon0_deg = float(lon0_deg)
        self.alt0_m = float(alt0_m)
        lat = math.radians(self.lat0_deg)
        s2 = math.sin(lat) ** 2
        # Meridional (R_M) and prime-vertical (R_N) radii of curvature at the origin.
        r_n = WGS84_A_M / math.sqrt(1.0 - WGS84_E2 * s2)
        r_m = WGS84_A_M * (1.0 - WGS84_E2) / (1.0 - WGS84_E2 * s2) ** 1.5
        self._m_per_rad_lat = r_m
        self._m_per_rad_lon = r_n * math.cos(lat)

    @classmethod
    def from_origin(cls, origin_section) -> "LocalFrame":
        return cls(origin_section.lat_deg, origin_section.lon_deg, origin_section.alt_m)

    # --- geodetic ↔ NED ----------------------------------------------------------------------
    def ned_from_geodetic(self, lat_deg: float, lon_deg: float,
                          alt_m: float) -> tuple[float, float, float]:
        n = math.radians(lat_deg - self.lat0_deg) * self._m_per_rad_lat
        e = math.radians(lon_deg - self.lon0_deg) * self._m_per_rad_lon
        return n, e, self.alt0_m - alt_m

    def geodetic_from_ned(self, n_m: float, e_m: float, d_m: float) -> tuple[float, float, float]:
        lat = self.lat0_deg + math.degrees(n_m / self._m_per_rad_lat)
        lon = self.lon0_deg + math.degrees(e_m / self._m_per_rad_lon)
        return lat, lon, self.alt0_m - d_m

    # --- geodetic ↔ paper frame (x north, y east, z up) ----------------------------------
    def paper_from_geodetic(self, lat_deg: float, lon_deg: float,
                            alt_m: float) -> tuple[float, float, float]:
        n, e, d = self.ned_from_geodetic(lat_deg, lon_deg, alt_m)
        return n, e, -d

    def geodetic_from_paper(self, x_m: float, y_m: float, z_m: float) -> tuple[float, float, float]:
        return self.geodetic_from_ned(x_m, y_m, -z_m)

    def geodetic_from_paper_arrays(self, x_m, y_m, z_m) -> tuple:
        """`geodetic_from_paper` on numpy arrays, element by element, to the same bits (the
        same operations in the same order; numpy's degrees is math's x·(180/π))."""
        import numpy as np

        lat = self.lat0_deg + np.degrees(x_m / self._m_per_rad_lat)
        lon = self.lon0_deg + np.degrees(y_m / self._m_per_rad_lon)
        return lat, lon, self.alt0_m - (-z_m)


def paper_from_ned(n: float, e: float, d: float) -> tuple[float, float, float]:
    """Vectors (positions, velocities, wind): the paper frame is NED with the third axis negated."""
    return n, e, -d


def ned_from_paper(x: float, y: float, z: float) -> tuple[float, float, float]:
    return x, y, -z
