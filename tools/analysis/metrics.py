"""Table III of the paper (section 8 of equations.md): tracking-error metrics per UAV and axis.

On the formation tracking error e_i = p_i − Δp_i − p0(θ_i), for each UAV and axis (x, y, z):
- `iae`: ∫|e| dt over the whole run (m·s), left Riemann sum over every tick (the error is the
  one the controller saw at the start of the tick, held over the tick as it acts on it);
- `max_fluctuation`: max |e| over the ticks with t ≥ transient_s (m);
- `offset`: |mean e| over the ticks with t ≥ transient_s (m).
A run shorter than the transient has no steady-state samples: those two are then NaN.

`TrackingMetrics` accumulates on every tick with no per-tick allocation; the closed loop feeds it
every tick even though it stores its time series decimated. Its sums are one compiled kernel,
`accumulate_tick`, which the in-process closed loop's compiled tick also calls; `update_ticks`
runs the same sums over a recorded series (the ticks chosen by index), in one compiled call, with
the same additions in the same order as a loop of `update`.
"""
from __future__ import annotations

import math

import numpy as np
from numba import njit

AXES = ("x", "y", "z")
METRIC_NAMES = ("iae", "max_fluctuation", "offset")


class TrackingMetrics:
    def __init__(self, n_vehicles: int, transient_s: float) -> None:
        if n_vehicles < 1:
            raise ValueError("n_vehicles must be >= 1")
        if not (transient_s >= 0.0 and math.isfinite(transient_s)):
            raise ValueError(f"transient_s must be finite and >= 0, got {transient_s}")
        self.n = int(n_vehicles)
        self.transient_s = float(transient_s)
        self.iae = np.zeros((self.n, 3))
        self.max_abs = np.zeros((self.n, 3))
        self.sum_e = np.zeros((self.n, 3))
        self.n_steady = 0
        self.n_ticks = 0

    def reset(self) -> None:
        self.iae[...] = 0.0
        self.max_abs[...] = 0.0
        self.sum_e[...] = 0.0
        self.n_steady = 0
        self.n_ticks = 0

    def update(self, t_s: float, e: np.ndarray, dt_s: float) -> None:
        """Add one tick: e[N, 3] at time t_s, held for dt_s."""
        steady = t_s >= self.transient_s
        accumulate_tick(self.iae, self.max_abs, self.sum_e, e, dt_s, steady)
        self.n_ticks += 1
        if steady:
            self.n_steady += 1

    def update_ticks(self, t_s: np.ndarray, e: np.ndarray, ticks: np.ndarray, dt_s: float) -> None:
        """Add the ticks `ticks` (indices, in order) of a series: e[T, N, 3] at times t_s[T],
        each held for dt_s; the same sums, bit for bit, as `update` on each of them."""
        n_steady = accumulate_ticks(self.iae, self.max_abs, self.sum_e, e, t_s,
                                    np.asarray(ticks, dtype=np.int64), dt_s, self.transient_s)
        self.n_ticks += len(ticks)
        self.n_steady += n_steady

    def arrays(self) -> dict[str, np.ndarray]:
        """{metric: float64[N, 3]}."""
        if self.n_steady:
            maxf = self.max_abs.copy()
            off = np.abs(self.sum_e / self.n_steady)
        else:
            maxf = np.full((self.n, 3), np.nan)
            off = np.full((self.n, 3), np.nan)
        return {"iae": self.iae.copy(), "max_fluctuation": maxf, "offset": off}

    def as_dict(self, sysids) -> dict[str, dict[str, dict[str, float]]]:
        """{str(sysid): {axis: {iae, max_fluctuation, offset}}} (JSON-ready floats)."""
        arr = self.arrays()
        out: dict[str, dict[str, dict[str, float]]] = {}
        for i, sysid in enumerate(sysids):
            out[str(sysid)] = {
                axis: {m: float(arr[m][i, k]) for m in METRIC_NAMES} for k, axis in enumerate(AXES)
            }
        return out


@njit(cache=True)
def accumulate_tick(iae, max_abs, sum_e, e, dt_s, steady):
    """One tick of the module docstring's sums on e[N, 3]: iae += |e|·dt; from the transient on
    (`steady`) also max_abs = max(max_abs, |e|) (NaN kept, as np.maximum keeps it) and
    sum_e += e."""
    for i in range(e.shape[0]):
        for k in range(3):
            a = abs(e[i, k])
            iae[i, k] += a * dt_s
            if steady:
                m = max_abs[i, k]
                if a > m or a != a:  # np.maximum: the larger, or the NaN
                    max_abs[i, k] = a
                sum_e[i, k] += e[i, k]


@njit(cache=True)
def accumulate_ticks(iae, max_abs, sum_e, e, t_s, ticks, dt_s, transient_s):
    """`accumulate_tick` on e[k] for each k of `ticks`, in order, steady from t_s[k] ≥
    transient_s on; returns how many of them were steady."""
    n_steady = 0
    for j in range(ticks.shape[0]):
        k = ticks[j]
        steady = t_s[k] >= transient_s
        accumulate_tick(iae, max_abs, sum_e, e[k], dt_s, steady)
        if steady:
            n_steady += 1
    return n_steady


def metrics_from_series(t_s: np.ndarray, e: np.ndarray, dt_s: float, transient_s: float,
                        sysids) -> dict:
    """The same metrics from a full-rate series e[T, N, 3] (for tests and offline
    re-computation)."""
    m = TrackingMetrics(e.shape[1], transient_s)
    for k in range(len(t_s)):
        m.update(float(t_s[k]), e[k], dt_s)
    return m.as_dict(sysids)


def format_table(metrics_by_controller: dict, title: str = "") -> str:
    """Plain-text Table III: one block per metric, rows UAV/axis, columns controllers.

    A controller whose value is None (diverged) shows "diverged" in its column.
    """
    ctrls = list(metrics_by_controller)
    units = {"iae": "IAE ∫|e|dt (m·s)", "max_fluctuation": "max fluctuation max|e| (m)",
             "offset": "offset |mean e| (m)"}
    lines = [title] if title else []
    first = next((m for m in metrics_by_controller.values() if m), None)
    if first is None:
        lines.append("(no controller finished)")
        return "\n".join(lines)
    w = max(13, *(len(c) + 1 for c in ctrls))
    for name in METRIC_NAMES:
        lines.append("")
        lines.append(units[name])
        head = f"{'UAV':>4} {'axis':>4}" + "".join(f"{c:>{w}}" for c in ctrls)
        lines.append(head)
        lines.append("-" * len(head))
        for uav in first:
            for axis in AXES:
                cells = []
                for c in ctrls:
                    mc = metrics_by_controller[c]
                    cells.append(f"{'diverged':>{w}}" if not mc
                                 else f"{mc[uav][axis][name]:>{w}.4g}")
                lines.append(f"{uav:>4} {axis:>4}" + "".join(cells))
    return "\n".join(lines)
