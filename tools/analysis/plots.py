"""PNG plots of a closed-loop reproduction: what the paper's Figs. 7–12 show.

matplotlib with the Agg backend (no display). Every function takes ClosedLoopResult objects and a
folder and returns the paths it wrote:
- `trajectories_3d` (Fig. 7): the vehicles' 3D paths with the leader path p0(θ);
- `states` (Fig. 8): V, γ, ψ, x, y, z per UAV;
- `tracking_errors` (Fig. 9): e_x, e_y, e_z per UAV;
- `control_signals` (Fig. 10): u1, u2, µ with the learned feedforward part, for one UAV;
- `learning` (Fig. 11 and more): Γ over time, ‖Ŵ3‖, e_H and the feedforward share per UAV;
- `comparison` (Fig. 12): one UAV's errors under the three controllers, side by side;
- `shape_error` (not a paper figure): the formation's shape error s_i(t)
  (tools/analysis/shape.py) beside each UAV's |e_i|, and θ_i − mean θ: what Table III's e_i does
  not show;
- `replay_outputs` (not a paper figure): a re-execution's actuator outputs, logged vs new, per
  channel (`formation replay`'s outputs.png, from the arrays of its outputs.npz).
"""
from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from tools.analysis.shape import shape_error_m

AXES = ("x", "y", "z")


def _save(fig, path: Path) -> Path:
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def _title(res, what: str) -> str:
    t = f"{res.scenario_name} · {res.kind} · {what}"
    if res.diverged:
        t += f"  (DIVERGED at {res.diverged_at_s:.3f} s: {res.first_nonfinite})"
    return t


def trajectories_3d(res, leader_path, folder: Path) -> Path:
    fig = plt.figure(figsize=(8, 6.5))
    ax = fig.add_subplot(111, projection="3d")
    st = res.series["state"]
    th = res.series["theta_rad"]
    if np.isfinite(th).any():
        grid = np.linspace(np.nanmin(th), np.nanmax(th), 400)
        p0 = np.array([leader_path.position(float(t)) for t in grid])
        ax.plot(p0[:, 0], p0[:, 1], p0[:, 2], "k--", lw=1.2, label="leader path p0(θ)")
    for i, sysid in enumerate(res.sysids):
        ax.plot(st[:, i, 0], st[:, i, 1], st[:, i, 2], lw=1.2, label=f"UAV{sysid}")
        ax.scatter(st[:1, i, 0], st[:1, i, 1], st[:1, i, 2], marker="o", s=12)
    ax.set_xlabel("x north (m)")
    ax.set_ylabel("y east (m)")
    ax.set_zlabel("z up (m)")
    ax.legend(loc="best", fontsize=8)
    ax.set_title(_title(res, "3D trajectories"), fontsize=9)
    return _save(fig, folder / f"fig07_trajectories_{res.kind}.png")


def states(res, folder: Path) -> Path:
    fig, axs = plt.subplots(3, 2, figsize=(11, 8), sharex=True)
    st = res.series["state"]
    t = res.t_s
    panels = [(5, "V (m/s)"), (4, "γ (rad)"), (3, "ψ (rad)"), (0, "x (m)"), (1, "y (m)"),
              (2, "z (m)")]
    for ax, (k, label) in zip(axs.flat, panels):
        for i, sysid in enumerate(res.sysids):
            ax.plot(t, st[:, i, k], lw=1, label=f"UAV{sysid}")
        ax.set_ylabel(label)
        ax.grid(alpha=0.3)
    axs[0, 0].legend(fontsize=8)
    for ax in axs[-1]:
        ax.set_xlabel("t (s)")
    fig.suptitle(_title(res, "states"), fontsize=10)
    return _save(fig, folder / f"fig08_states_{res.kind}.png")


def tracking_errors(res, folder: Path) -> Path:
    n = len(res.sysids)
    fig, axs = plt.subplots(n, 1, figsize=(10, 2.6 * n), sharex=True, squeeze=False)
    e = res.series["e_m"]
    for i, sysid in enumerate(res.sysids):
        ax = axs[i, 0]
        for k, a in enumerate(AXES):
            ax.plot(res.t_s, e[:, i, k], lw=1, label=f"e_{a}")
        ax.set_ylabel(f"UAV{sysid} e (m)")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8, ncol=3)
    axs[-1, 0].set_xlabel("t (s)")
    fig.suptitle(_title(res, "tracking errors"), fontsize=10)
    return _save(fig, folder / f"fig09_errors_{res.kind}.png")


def control_signals(res, folder: Path, vehicle: int = 0) -> Path:
    """u1, u2, µ (total and learned part, before saturation) and the applied φ_c, γ_c."""
    fig, axs = plt.subplots(4, 1, figsize=(10, 10), sharex=True)
    u = res.series["u"]
    uff = res.series["u_ff"]
    labels = ("u1 = g tanφ_c/V (rad/s)", "u2 = κ(γ_c − γ) (rad/s)", "u3 = µ (rad/s²)")
    for k in range(3):
        ax = axs[k]
        ax.plot(res.t_s, u[:, vehicle, k], lw=1, label="u (total, before limits)")
        ax.plot(res.t_s, uff[:, vehicle, k], lw=1, label="u* (learned feedforward)")
        ax.set_ylabel(labels[k], fontsize=8)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    ax = axs[3]
    ax.plot(res.t_s, res.series["phi_c_rad"][:, vehicle], lw=0.8, label="φ_c applied (rad)")
    ax.plot(res.t_s, res.series["gamma_c_rad"][:, vehicle], lw=0.8, label="γ_c applied (rad)")
    ax.set_ylabel("commands (rad)", fontsize=8)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    axs[-1].set_xlabel("t (s)")
    fig.suptitle(_title(res, f"control signals, UAV{res.sysids[vehicle]}"), fontsize=10)
    return _save(fig, folder / f"fig10_controls_{res.kind}.png")


def learning(res, folder: Path) -> Path:
    fig, axs = plt.subplots(4, 1, figsize=(10, 10), sharex=True)
    names = [("gamma_op", "Γ (39)"), ("w3_norm", "‖Ŵ3‖_F"), ("e_h", "e_H (34)"),
             ("ff_share", "feedforward share")]
    for ax, (name, label) in zip(axs, names):
        y = res.series[name]
        for i, sysid in enumerate(res.sysids):
            ax.plot(res.t_s, y[:, i], lw=0.9, label=f"UAV{sysid}")
        ax.set_ylabel(label)
        ax.grid(alpha=0.3)
        if name == "e_h" and np.isfinite(y).any() and np.nanmax(np.abs(y)) > 0:
            ax.set_yscale("symlog", linthresh=1e-3)
    axs[0].legend(fontsize=8, ncol=3)
    axs[-1].set_xlabel("t (s)")
    fig.suptitle(_title(res, "learning: Γ, ‖Ŵ3‖, e_H, feedforward share"), fontsize=10)
    return _save(fig, folder / f"fig11_learning_{res.kind}.png")


def comparison(results: dict, folder: Path, vehicle: int = 0) -> Path:
    fig, axs = plt.subplots(3, 1, figsize=(10, 8), sharex=True)
    any_res = next(iter(results.values()))
    for kind, res in results.items():
        e = res.series["e_m"]
        tag = kind + (" (diverged)" if res.diverged else "")
        for k, ax in enumerate(axs):
            ax.plot(res.t_s, e[:, vehicle, k], lw=1, label=tag)
    for k, ax in enumerate(axs):
        ax.set_ylabel(f"e_{AXES[k]}{any_res.sysids[vehicle]} (m)")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    axs[-1].set_xlabel("t (s)")
    fig.suptitle(f"{any_res.scenario_name} · UAV{any_res.sysids[vehicle]} tracking errors, "
                 "three controllers", fontsize=10)
    return _save(fig, folder / "fig12_comparison.png")


def shape_error(res, scenario, folder: Path) -> Path:
    t = res.t_s
    s = shape_error_m(scenario, t, res.series["state"][:, :, :3])
    e = np.linalg.norm(res.series["e_m"], axis=2)
    th = res.series["theta_rad"]
    th_mean = th.mean(axis=1)  # NaN where a UAV's θ is unknown (a firmware not yet ticking)
    fig, axs = plt.subplots(2, 1, figsize=(10, 6.5), sharex=True)
    for i, sysid in enumerate(res.sysids):
        line, = axs[0].plot(t, s[:, i], lw=1.2, label=f"UAV{sysid} shape error s_i")
        axs[0].plot(t, e[:, i], lw=0.8, ls="--", color=line.get_color(),
                    label=f"UAV{sysid} |e_i| (Table III's error)")
        axs[1].plot(t, th[:, i] - th_mean, lw=1.2, label=f"UAV{sysid}")
    axs[0].set_ylabel("m")
    axs[0].legend(fontsize=7, ncol=2)
    axs[1].set_ylabel("θ_i − mean θ (rad)")
    axs[1].legend(fontsize=7)
    for ax in axs:
        ax.grid(alpha=0.3)
    axs[-1].set_xlabel("t (s)")
    axs[0].set_title(_title(res, "formation shape error |(p_i − Δp_i) − mean_j(p_j − Δp_j)| "
                                 "vs |e_i|"), fontsize=9)
    return _save(fig, folder / f"shape_error_{res.kind}.png")


def all_plots(results: dict, leader_path, folder: Path, scenario=None) -> list[Path]:
    """Every figure of every result; with `scenario` (its formation offsets) the shape error too."""
    out: list[Path] = []
    for res in results.values():
        out += controller_plots(res, leader_path, folder, scenario)
    out += comparison_plots(results, folder)
    return out


def controller_plots(res, leader_path, folder: Path, scenario=None) -> list[Path]:
    """The figures of one controller's result (none for a result without a sample)."""
    folder = Path(folder)
    if len(res.t_s) == 0:
        return []
    out = [trajectories_3d(res, leader_path, folder), states(res, folder),
           tracking_errors(res, folder), control_signals(res, folder)]
    if scenario is not None:
        out.append(shape_error(res, scenario, folder))
    if res.kind == "proposed":
        out.append(learning(res, folder))
    return out


def comparison_plots(results: dict, folder: Path) -> list[Path]:
    """The figure that sets the controllers side by side (none without a sample)."""
    nonempty = {k: r for k, r in results.items() if len(r.t_s)}
    return [comparison(nonempty, Path(folder))] if nonempty else []


def replay_outputs(series: dict, folder: Path, title: str) -> Path:
    """Logged vs re-executed actuator outputs, one panel per channel, against the tick's time.

    `series` is `tools.flight.replay.output_series` (the arrays of outputs.npz)."""
    names = [str(n) for n in series["channels"]]
    fig, axs = plt.subplots(len(names), 1, figsize=(10, 1.8 * len(names)), sharex=True,
                            squeeze=False)
    t_lg = series["time_usec"] * 1e-6
    t_nw = series["replayed_time_usec"] * 1e-6
    for k, (ax, name) in enumerate(zip(axs[:, 0], names)):
        ax.plot(t_lg, series["logged"][:, k], lw=1.6, color="0.6", label="logged")
        # Dashed on top: where the replay reproduces the log the two lines coincide.
        ax.plot(t_nw, series["replayed"][:, k], lw=0.9, ls="--", color="C0", label="replayed")
        ax.set_ylabel(name, fontsize=8)
        ax.grid(alpha=0.3)
    axs[0, 0].legend(fontsize=8, loc="upper right")
    axs[-1, 0].set_xlabel("t (s, the tick each output answers)")
    fig.suptitle(title, fontsize=10)
    return _save(fig, folder / "outputs.png")
