"""The formation's shape error: how far the UAVs are from the offsets of one common formation.

The paper's tracking error e_i = p_i − Δp_i − p0(θ_i) is measured against each UAV's own copy θ_i
of the path parameter (docs/equations: every UAV carries θ_i and µ_i is its third input). No term
of (9), (13) or the game ties the θ_i together. The consensus term Σ a_ij (e_i − e_j) equalises
errors, not path parameters. So a fleet can have every e_i near zero and still not be in
formation: its UAVs are on the path, but at different θ. Table III, built from e_i, cannot see
that. The shape error measures the formation from positions alone:

    s_i(t) = | (p_i − Δp_i(t)) − mean_j (p_j − Δp_j(t)) |

This is the distance of UAV i's formation origin (its position minus its offset) from the fleet's
mean one. It is 0 for a fleet exactly in formation, wherever that formation is, on the path or
not. It is a diagnostic beside Table III, not part of it.

When a UAV leaves the formation (disarmed, in failsafe, silent, told to LEAVE) the fleet's shape
error measures how far it went. `shape_error_among_m` measures the formation the others still
fly: the same s_i with the mean over the UAVs flying it on each sample (a flight's NBR `valid`),
and nothing for the ones that are not.
"""
from __future__ import annotations

import math

import numpy as np

from firmware_py.core.offsets import FormationOffsets


def formation_origins_m(scenario, t_s: np.ndarray, pos_m: np.ndarray) -> np.ndarray:
    """o[T, N, 3] = p_i − Δp_i(t): each UAV's formation origin (its position minus its offset)."""
    return pos_m - FormationOffsets(scenario.formation, pos_m.shape[1]).positions_m(t_s)


def shape_error_m(scenario, t_s: np.ndarray, pos_m: np.ndarray) -> np.ndarray:
    """s[T, N] (m) for positions pos_m[T, N, 3] (paper frame, z up) at times t_s[T] (s).

    A sample where any UAV's position is not finite gives NaN for every UAV (the fleet's mean
    origin is unknown there)."""

    t_s = np.asarray(t_s, dtype=float)
    pos_m = np.asarray(pos_m, dtype=float)
    if pos_m.ndim != 3 or pos_m.shape[0] != t_s.shape[0] or pos_m.shape[2] != 3:
        raise ValueError(f"positions: expected [T, N, 3] with T = {t_s.shape[0]}, "
                         f"got {list(pos_m.shape)}")
    origin = formation_origins_m(scenario, t_s, pos_m)
    mean = origin.mean(axis=1, keepdims=True)  # NaN where any UAV's position is NaN
    return np.linalg.norm(origin - mean, axis=2)


def shape_error_among_m(scenario, t_s: np.ndarray, pos_m: np.ndarray,
                        flying: np.ndarray) -> np.ndarray:
    """s[T, N] (m) as `shape_error_m`, with the mean origin over the UAVs flying the formation on
    each sample (flying[T, N], bool): NaN for a UAV not flying it, and for every UAV on a sample
    where fewer than two fly it. Where all fly it is `shape_error_m`, bit for bit."""

    t_s = np.asarray(t_s, dtype=float)
    flying = np.asarray(flying, dtype=bool)
    s = shape_error_m(scenario, t_s, pos_m)  # checks the shapes
    if flying.shape != s.shape:
        raise ValueError(f"flying: expected [T, N] = {list(s.shape)}, got {list(flying.shape)}")
    n_flying = flying.sum(axis=1)
    partly = np.flatnonzero((n_flying >= 2) & (n_flying < s.shape[1]))
    if partly.size:
        origin = formation_origins_m(scenario, t_s[partly], np.asarray(pos_m, float)[partly])
        w = flying[partly]
        mean = (origin * w[..., None]).sum(axis=1, keepdims=True) / n_flying[partly, None, None]
        s[partly] = np.linalg.norm(origin - mean, axis=2)
    s[~flying] = np.nan
    s[n_flying < 2] = np.nan
    return s


def shape_summary(scenario, sysids, t_s: np.ndarray, pos_m: np.ndarray,
                  theta_rad: np.ndarray | None = None, flying: np.ndarray | None = None) -> dict:
    """The shape error's figures for metrics.json ("_shape") and table.txt:

    max_m          max over UAVs and over the samples with t ≥ transient_s (NaN if none)
    final_m        max over UAVs at the last sample where every position is known
    per_uav_max_m  {sysid: its max over t ≥ transient_s}
    theta_spread_final_rad  max − min of the UAVs' θ_i at the last sample where all are known
                   (given theta_rad[T, N]): how far apart their virtual targets are on the path
    Given flying[T, N] (which UAVs fly the formation on each sample):
    left           whether, on some sample after the transient, a UAV did not fly it while at
                   least two others did
    flying_max_m, flying_final_m  `max_m` and `final_m` of `shape_error_among_m` (the last sample
                   with two UAVs flying it); NaN where there is none
    """
    t_s = np.asarray(t_s, dtype=float)
    s = shape_error_m(scenario, t_s, pos_m)
    known = np.isfinite(s).all(axis=1)
    steady = known & (t_s >= scenario.scenario.transient_s)

    def fmax(a) -> float:
        return float(np.max(a)) if np.size(a) else math.nan

    out = {"max_m": fmax(s[steady]),
           "final_m": fmax(s[np.flatnonzero(known)[-1]]) if known.any() else math.nan,
           "per_uav_max_m": {str(sid): fmax(s[steady, i]) for i, sid in enumerate(sysids)}}
    if flying is not None:
        sf = shape_error_among_m(scenario, t_s, pos_m, flying)
        flies = np.isfinite(sf)
        after = t_s >= scenario.scenario.transient_s
        n_flying = flies.sum(axis=1)
        out["left"] = bool(np.any(after & (n_flying >= 2) & (n_flying < sf.shape[1])))
        out["flying_max_m"] = fmax(sf[after][flies[after]])
        last = np.flatnonzero(n_flying)
        out["flying_final_m"] = fmax(sf[last[-1]][flies[last[-1]]]) if last.size else math.nan
    if theta_rad is not None:
        th = np.asarray(theta_rad, dtype=float)
        all_th = np.isfinite(th).all(axis=1)
        out["theta_spread_final_rad"] = (float(np.ptp(th[np.flatnonzero(all_th)[-1]]))
                                         if all_th.any() else math.nan)
    return out


def format_shape(kind: str, summary: dict, transient_s: float) -> str:
    """One line for table.txt."""
    mx = summary["max_m"]
    after = (f"max {mx:.3g} m for t ≥ {transient_s:g} s" if mx == mx  # NaN: nothing after it
             else f"no sample after the {transient_s:g} s transient")
    line = (f"{kind}: formation shape error |(p_i − Δp_i) − mean_j(p_j − Δp_j)| {after}, "
            f"{summary['final_m']:.3g} m at the end")
    if summary.get("left"):
        line += (f"; among the UAVs still flying the formation max {summary['flying_max_m']:.3g}"
                 f" m, {summary['flying_final_m']:.3g} m at the end")
    if "theta_spread_final_rad" in summary:
        line += f"; θ_i spread at the end {summary['theta_spread_final_rad']:.3g} rad"
    return line + " (not in Table III: e_i is per UAV's own θ_i, docs/reproduction.md)"
