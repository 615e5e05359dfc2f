"""Fly one scenario's in-process closed loop for several controllers at once, one process each.

`formation reproduce` flies three independent, deterministic loops (one per controller) and
plots each: on a 2-core machine, one after the other, half the machine waits. Here each
controller's loop and its own figures run in a worker process (at most `workers` at a time);
the caller gets the same `ClosedLoopResult`s it would have flown itself, bit for bit (each loop
depends only on the scenario and the controller kind; checked by
hil_tests/unit/tools/test_parallel_flights.py).

Progress crosses the process boundary through one shared tick counter per controller, which
only that controller's worker writes; `on_ticks(n)` is called in the caller with the ticks done
since its last call (tqdm's `update`). A worker's exception is raised in the caller; Ctrl-C
stops the workers (they are in the caller's process group and get the SIGINT too) and is
re-raised.
"""
from __future__ import annotations

import multiprocessing as mp
import os
import signal
from collections.abc import Callable, Sequence
from concurrent.futures import FIRST_EXCEPTION, ProcessPoolExecutor, wait
from pathlib import Path

POLL_S = 0.2  # how often the caller folds the workers' tick counts into `on_ticks`

_ticks = None  # this worker's view of the shared counters (set by _init_worker)


def _init_worker(counters) -> None:
    global _ticks
    _ticks = counters
    # A caller stopped by `kill PID` (SIGTERM's default action) cannot stop its workers: without
    # this they would fly on to their end for nothing.
    from tools.flight.procs import die_with_parent
    die_with_parent(signal.SIGKILL)
    if os.getppid() == 1:  # the caller went before prctl took effect
        os._exit(1)


def _fly_one(scenario, kind: str, slot: int, plot_dir: str | None):
    """In a worker: the closed loop of one controller, then its own figures."""
    from tools.flight.closed_loop import run_closed_loop

    def progress(n: int) -> None:
        _ticks[slot] += n

    res = run_closed_loop(scenario, kind, progress=progress)
    plots: list[Path] = []
    if plot_dir is not None:
        plots = _controller_plots(scenario, res, plot_dir)
    return res, plots


def _controller_plots(scenario, res, plot_dir) -> list[Path]:
    from firmware_py.core.paths import make_path
    from tools.analysis.plots import controller_plots

    path = make_path(scenario.leader.path, scenario.leader.params)
    return controller_plots(res, path, Path(plot_dir), scenario=scenario)


def fly_controllers(scenario, kinds: Sequence[str], *, workers: int,
                    plot_dir: Path | None = None,
                    on_ticks: Callable[[int], None] | None = None) -> tuple[dict, list[Path]]:
    """({kind: ClosedLoopResult} in the order of `kinds`, the per-controller figures written in
    `plot_dir`, if given). `workers` ≥ 2 and more than one kind: in worker processes; else here,
    one after the other."""
    if workers < 2 or len(kinds) < 2:
        return _fly_here(scenario, kinds, plot_dir, on_ticks)
    ctx = mp.get_context()  # fork on Linux: the workers start with everything imported
    counters = ctx.RawArray("q", len(kinds))
    pool = ProcessPoolExecutor(max_workers=min(workers, len(kinds)), mp_context=ctx,
                               initializer=_init_worker, initargs=(counters,))
    try:
        futures = [pool.submit(_fly_one, scenario, kind, slot,
                               None if plot_dir is None else str(plot_dir))
                   for slot, kind in enumerate(kinds)]
        reported = 0
        pending = set(futures)
        while pending:
            _, pending = wait(pending, timeout=POLL_S, return_when=FIRST_EXCEPTION)
            done_ticks = sum(counters)
            if on_ticks is not None and done_ticks > reported:
                on_ticks(done_ticks - reported)
            reported = done_ticks
            for f in futures:
                if f.done() and f.exception() is not None:
                    raise f.exception()
        results, plots = {}, []
        for kind, f in zip(kinds, futures):
            res, written = f.result()
            results[kind] = res
            plots += written
        return results, plots
    except BaseException:
        procs = list((getattr(pool, "_processes", None) or {}).values())
        pool.shutdown(wait=False, cancel_futures=True)
        for p in procs:  # a worker still flying another controller: no need to finish it
            p.terminate()
        raise
    finally:
        pool.shutdown(wait=True)


def _fly_here(scenario, kinds, plot_dir, on_ticks) -> tuple[dict, list[Path]]:
    from tools.flight.closed_loop import run_closed_loop

    results, plots = {}, []
    for kind in kinds:
        results[kind] = run_closed_loop(scenario, kind, progress=on_ticks)
        if plot_dir is not None:
            plots += _controller_plots(scenario, results[kind], plot_dir)
    return results, plots
