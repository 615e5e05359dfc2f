"""One run of a campaign, as a worker process or a Dask worker executes it: a pure function of
its task."""
from __future__ import annotations

import os
import socket
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Mapping

from tools.analysis.shape import shape_summary
from tools.campaign.plan import Run, _jsonable, build_scenario
from tools.flight.closed_loop import RunTimedOut, run_closed_loop
from tools.flight.fly import fly_scenario as fly


@dataclass(frozen=True)
class RunTask:
    """Everything a worker needs; no file access on the worker (a cluster may not share disks)."""
    run: Run
    scenario_doc: dict[str, Any]
    scenario_where: str
    stack: str
    run_dir: str | None  # stack = sitl: the run's folder (as `formation fly` makes them)
    # (scenario, controller, run_dir[, deadline_s=]) -> result; None = the stack's
    runner: Callable | None = None
    timeout_s: float | None = None  # wall-clock limit of the run (None: none)
    firmware_processes: int | None = None  # stack = sitl: processes hosting the vehicles
    keep_tlogs: str = "all"  # stack = sitl: which runs keep their *.tlog (plan.KEEP_TLOGS)


def kinematic_runner() -> Callable:
    def run(scenario, controller, run_dir, deadline_s=None):
        res = run_closed_loop(scenario, controller, deadline_s=deadline_s)
        # the formation's shape error, beside Table III (tools/analysis/shape.py)
        if not res.diverged:
            res.shape = shape_summary(scenario, res.sysids, res.t_s, res.state[:, :, :3],
                                      res.theta_rad)
            res.learning = learning_figures(scenario, res)
        return res

    return run


def learning_figures(scenario, res) -> dict[str, float]:
    """What issue 13 reports beside Table III, over the recorded samples (every
    `record_every`-th tick) with t ≥ transient_s, all UAVs: the mean feedforward share
    ‖u*‖/(‖u^a‖+‖u*‖) (NaN for a law without one), and the fractions of samples with φ_c and
    with γ_c on their limit. A full-stack run reads the same from its firmware logs
    (benchmarks/learn_summary.py)."""
    import numpy as np

    after = res.t_s >= float(scenario.scenario.transient_s)
    if not after.any():
        return {"ff_share": float("nan"), "phi_on_limit": float("nan"),
                "gamma_on_limit": float("nan")}
    ff = res.series["ff_share"][after]
    lim = scenario.limits
    phi = np.abs(res.series["phi_c_rad"][after])
    gam = np.abs(res.series["gamma_c_rad"][after])
    return {"ff_share": float(np.nanmean(ff)) if np.isfinite(ff).any() else float("nan"),
            "phi_on_limit": float((phi >= lim.phi_max_rad * (1 - 1e-6)).mean()),
            "gamma_on_limit": float((gam >= lim.gamma_max_rad * (1 - 1e-6)).mean())}


def sitl_runner(firmware_processes: int | None = None) -> Callable:
    """The full SITL stack in lockstep, one run folder per run, through `formation fly`'s
    `tools.flight.fly.fly_scenario(scenario, controller, run_dir, lockstep=True)`: simulator and one
    firmware process per vehicle (or `firmware_processes` processes hosting them) over real
    loopback sockets, stopped when the flight ends."""

    def run(scenario, controller, run_dir, deadline_s=None, _fly=fly):
        kw = {}
        if firmware_processes is not None:
            kw["firmware_processes"] = firmware_processes
        if deadline_s is not None:
            # What is left of the run's limit (fly counts from the simulator's start).
            kw["timeout_s"] = max(deadline_s - time.monotonic(), 1e-3)
        res = _fly(scenario, controller, run_dir, lockstep=True, progress=False, **kw)
        if getattr(res, "interrupted", False):
            # Stopped from outside: not a result. No row, so --resume flies it again.
            raise KeyboardInterrupt(f"SITL flight in {run_dir} interrupted")
        if getattr(res, "timed_out", False):
            raise RunTimedOut(f"SITL flight stopped ({run_dir})")
        if getattr(res, "status", "complete") != "complete":
            raise RuntimeError(f"SITL flight {getattr(res, 'status', '?')} ({run_dir}): "
                               f"{getattr(res, 'reason', None)}")
        return res

    return run


def _get(result: Any, name: str, default: Any = None) -> Any:
    if isinstance(result, Mapping):
        return result.get(name, default)
    return getattr(result, name, default)


def _one_line(exc: BaseException) -> str:
    text = f"{type(exc).__name__}: {exc}".strip().splitlines()
    line = text[0] if text else type(exc).__name__
    return line if len(line) <= 300 else line[:297] + "..."


def _timeout_reason(timeout_s: float | None, exc: BaseException) -> str:
    """"timed out after X s (wall)" and how far the run got, one line."""
    text = f"timed out after {timeout_s:g} s (wall)" if timeout_s else "timed out"
    run_s, planned_s = getattr(exc, "sim_s_run", None), getattr(exc, "sim_s_planned", None)
    if run_s is not None and planned_s is not None:
        text += f", at {run_s:g} of {planned_s:g} s simulated"
    elif str(exc):
        text += f": {str(exc).splitlines()[0]}"
    return text if len(text) <= 300 else text[:297] + "..."


def execute_run(task: RunTask) -> dict[str, Any]:
    """Run one combination and return its row; never raises (a failure is a row too).

    With `task.timeout_s` the runner gets `deadline_s` (a time.monotonic() instant, on this
    worker's clock, counted from here: time queued does not count) and must stop by raising
    tools.flight.closed_loop.RunTimedOut: the row's status is then "timeout"."""

    run = task.run
    row: dict[str, Any] = {
        "run_id": run.run_id, "index": run.index, "controller": run.controller,
        "point": _jsonable(run.point), "status": "failed", "reason": None,
        "diverged_at_s": None, "first_nonfinite": None, "metrics": None, "shape": None,
    }
    t0 = time.perf_counter()
    c0 = time.process_time()
    deadline_s = None if task.timeout_s is None else time.monotonic() + task.timeout_s
    try:
        scenario = build_scenario(task.scenario_doc, task.scenario_where, run.overrides,
                                  run.vehicle_overrides)
        runner = task.runner
        if runner is None:
            runner = (sitl_runner(task.firmware_processes) if task.stack == "sitl"
                      else kinematic_runner())
        if task.run_dir is not None:
            Path(task.run_dir).mkdir(parents=True, exist_ok=True)
        if deadline_s is None:
            result = runner(scenario, run.controller, task.run_dir)
        else:
            result = runner(scenario, run.controller, task.run_dir, deadline_s=deadline_s)
        row["metrics"] = _jsonable(_get(result, "metrics", None))
        row["shape"] = _jsonable(_get(result, "shape", None))
        learning = _get(result, "learning", None)
        if learning is not None:
            row["learning"] = _jsonable(learning)
        if _get(result, "diverged", False):
            row["status"] = "diverged"
            at = _get(result, "diverged_at_s")
            row["diverged_at_s"] = _jsonable(float(at)) if at is not None else None
            row["first_nonfinite"] = _jsonable(_get(result, "first_nonfinite"))
            reason = _get(result, "divergence_reason") or "diverged"
            row["reason"] = str(reason)
        else:
            row["status"] = "ok"
    except RunTimedOut as exc:
        row["status"] = "timeout"
        row["reason"] = _timeout_reason(task.timeout_s, exc)
    except BaseException as exc:  # noqa: BLE001 - a failed run is recorded, never raised
        if isinstance(exc, KeyboardInterrupt):
            raise
        row["status"] = "failed"
        row["reason"] = _one_line(exc)
    if task.run_dir is not None:
        row["tlogs"] = settle_tlogs(Path(task.run_dir), task.keep_tlogs, row["status"])
    row["wall_s"] = round(time.perf_counter() - t0, 4)
    row["cpu_s"] = round(time.process_time() - c0, 4)  # this process only (not SITL children)
    row["worker"] = f"{socket.gethostname()}:{os.getpid()}"
    return row


def settle_tlogs(run_dir: Path, keep: str, status: str) -> dict[str, Any]:
    """Keep or remove a finished run's MAVLink logs (run_dir/*.tlog) as `keep` says (plan.
    KEEP_TLOGS: "none" removes them from every run, "failed" from the runs whose status is ok).
    Runs on the worker, where the folder is. Never raises: what it did, or could not do, is the
    row's `tlogs` {"kept": n, "removed": n, "removed_bytes": b[, "error": one line]}."""
    logs = sorted(run_dir.glob("*.tlog"))
    remove = keep == "none" or (keep == "failed" and status == "ok")
    done: dict[str, Any] = {"kept": len(logs), "removed": 0, "removed_bytes": 0}
    if not remove:
        return done
    for log in logs:
        try:
            size = log.stat().st_size
            log.unlink()
        except OSError as exc:
            done["error"] = _one_line(exc)
            continue
        done["kept"] -= 1
        done["removed"] += 1
        done["removed_bytes"] += size
    return done


def failed_row(task: RunTask, reason: str) -> dict[str, Any]:
    run = task.run
    return {"run_id": run.run_id, "index": run.index, "controller": run.controller,
            "point": _jsonable(run.point), "status": "failed", "reason": reason,
            "diverged_at_s": None, "first_nonfinite": None, "metrics": None, "shape": None,
            "wall_s": None, "cpu_s": None, "worker": None}


