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
from collections.abc import Callable, Sequence
from concurrent.futures import FIRST_EXCEPTION, ProcessPoolExecutor, wait
from pathlib import Path

from tools.flight.procs import pool_worker_dies_with_parent, terminate_pool_workers

POLL_S = 0.2  # how often the caller folds the workers' tick counts into `on_ticks`

_ticks = None  # this worker's view of the shared counters (set by _init_worker)


def _init_worker(counters) -> None:
    global _ticks
    _ticks = counters
    # A caller stopped by `kill PID` (SIGTERM's default action) cannot stop its workers: without
    # this they would fly on to their end for nothing.
    pool_worker_dies_with_parent()


def _fly_one(scenario, kind: str, slot: int, plot_dir: str | None):
    """In a worker: `_fly_and_plot`, its ticks counted in the shared counter `slot`."""
    def progress(n: int) -> None:
        _ticks[slot] += n

    return _fly_and_plot(scenario, kind, plot_dir, progress)


def _fly_and_plot(scenario, kind: str, plot_dir, progress) -> tuple:
    """The closed loop of one controller, then (with `plot_dir`) its own figures."""
    from firmware_py.core.paths import make_path
    from tools.analysis.plots import controller_plots
    from tools.flight.closed_loop import run_closed_loop

    res = run_closed_loop(scenario, kind, progress=progress)
    if plot_dir is None:
        return res, []
    path = make_path(scenario.leader.path, scenario.leader.params)
    return res, controller_plots(res, path, Path(plot_dir), scenario=scenario)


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
        terminate_pool_workers(pool)  # a worker still flying another controller: no need
        pool.shutdown(wait=False, cancel_futures=True)
        raise
    finally:
        pool.shutdown(wait=True)


def _fly_here(scenario, kinds, plot_dir, on_ticks) -> tuple[dict, list[Path]]:
    results, plots = {}, []
    for kind in kinds:
        results[kind], written = _fly_and_plot(scenario, kind, plot_dir, on_ticks)
        plots += written
    return results, plots
