"""Executors: a local process pool or a Dask cluster, each yielding (task, row) as runs finish."""
from __future__ import annotations

import multiprocessing as mp
import os
from collections import deque
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from concurrent.futures.process import BrokenProcessPool
from typing import Any, Iterable

from firmware_py.base.errors import UserError
from tools.campaign.run import RunTask, _one_line, execute_run, failed_row
from tools.flight.procs import SignalInterrupt, pool_worker_dies_with_parent, terminate_pool_workers

DASK_CONNECT_TIMEOUT_S = 10.0  # how long to try reaching --scheduler before giving up
# Numerical libraries must not spread one run over several threads: the runs already fill the
# cores, and the thread count could change the order of floating-point sums between a pool and a
# cluster. Dask's nanny sets the same variables for its workers.
_ONE_THREAD_ENV = {"OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1"}


def _worker_init() -> None:
    """Pool worker start-up: die with the campaign. A campaign killed with SIGKILL cannot stop
    its workers, and an orphaned worker would fly on (and hold a core) for nothing; on Linux the
    kernel sends the worker SIGKILL when its parent goes (prctl PR_SET_PDEATHSIG)."""
    pool_worker_dies_with_parent()


def _run_local(tasks: list[RunTask], workers: int) -> Iterable[tuple[RunTask, dict]]:
    """A process pool (spawned workers: no state inherited from the parent, one BLAS thread).

    At most `workers` runs are in flight, so when a worker dies (a crash in native code, the OOM
    killer) and breaks the pool, the suspects are only the runs that were in flight. They are
    rerun one at a time in a fresh pool: a run that breaks the pool again alone is recorded as
    failed ("worker process died"), the others go on as usual."""

    ctx = mp.get_context("spawn")
    saved = {k: os.environ.get(k) for k in _ONE_THREAD_ENV}
    os.environ.update(_ONE_THREAD_ENV)  # inherited by the spawned workers
    queue = deque(tasks)
    suspects: deque[RunTask] = deque()
    try:
        while queue or suspects:
            life = _PoolLife(ctx, workers, queue, suspects)
            try:
                yield from life.rows()
            except KeyboardInterrupt as exc:
                _stop_workers_on_signal(life.pool, exc)
                raise
            finally:
                life.pool.shutdown(wait=not life.broken, cancel_futures=True)
    finally:
        for k, v in saved.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v


class _PoolLife:
    """One process pool, from its start until the queue is done or a dead worker breaks it:
    runs submitted from `queue` (up to `workers` at once) or from `suspects` (one alone), and
    their rows as they finish. After a break, the runs it took down are put in `suspects`."""

    def __init__(self, ctx, workers: int, queue: deque, suspects: deque) -> None:
        self.pool = ProcessPoolExecutor(max_workers=workers, mp_context=ctx,
                                        initializer=_worker_init)
        self.workers, self.queue, self.suspects = workers, queue, suspects
        self.inflight: dict[Any, tuple[RunTask, bool]] = {}  # future -> (task, run alone?)
        self.broken = False

    def rows(self) -> Iterable[tuple[RunTask, dict]]:
        while not self.broken and (self.queue or self.suspects or self.inflight):
            self._fill()
            if self.broken and not self.inflight:
                break
            yield from self._finished()
        if self.broken:
            yield from self._after_break()

    def _fill(self) -> None:
        """A suspect runs alone; otherwise up to `workers` runs at once."""
        inflight = self.inflight
        while True:
            if self.suspects:
                if inflight:
                    return
                source, alone = self.suspects, True
            elif self.queue and len(inflight) < self.workers:
                source, alone = self.queue, False
            else:
                return
            t = source.popleft()
            try:
                inflight[self.pool.submit(execute_run, t)] = (t, alone)
            except (BrokenProcessPool, OSError, RuntimeError):
                # The pool broke before a future told us (CPython may then fail while spawning
                # a replacement worker with OSError).
                source.appendleft(t)
                self.broken = True
                return
            if alone:
                return

    def _finished(self) -> Iterable[tuple[RunTask, dict]]:
        """The rows of the runs that finish next (a wait for the first)."""
        done, _ = wait(list(self.inflight), return_when=FIRST_COMPLETED)
        for fut in done:
            task, alone = self.inflight.pop(fut)
            try:
                row = fut.result()
            except BrokenProcessPool:
                self.broken = True
                if alone:
                    yield task, failed_row(task, "worker process died")
                else:
                    self.suspects.append(task)
                continue
            except Exception as exc:  # pickling errors and the like
                row = failed_row(task, _one_line(exc))
            yield task, row

    def _after_break(self) -> Iterable[tuple[RunTask, dict]]:
        """The pool fails every run still in flight at once; those that finished before the
        break keep their rows, the others are suspects."""
        for fut in list(self.inflight):
            task, _ = self.inflight.pop(fut)
            try:
                row = fut.result(timeout=60)
            except BrokenProcessPool:
                self.suspects.append(task)
                continue
            except Exception as exc:
                row = failed_row(task, _one_line(exc))
            yield task, row


def _stop_workers_on_signal(pool: ProcessPoolExecutor, exc: KeyboardInterrupt) -> None:
    """A terminal's Ctrl-C reaches the workers too (one process group): each stops its run the
    Ctrl-C way. `kill PID` and SIGHUP (tools.flight.procs.signals_as_interrupt: SignalInterrupt)
    reach only this process, and the shutdown would wait for every run in flight to fly to its
    end, minutes for a SITL flight. So the workers are terminated: a run cut short has no row
    and runs again on --resume; a SITL run's processes die with their worker (PDEATHSIG)."""
    if isinstance(exc, SignalInterrupt):
        terminate_pool_workers(pool)


def _run_dask(tasks: list[RunTask], address: str) -> Iterable[tuple[RunTask, dict]]:
    """An existing Dask distributed cluster; its workers must have this project installed."""
    try:
        from distributed import Client, as_completed
    except ImportError:
        raise UserError("--scheduler needs dask[distributed] (pip install -e '.[dask]')") from None
    try:
        client = Client(address, timeout=f"{DASK_CONNECT_TIMEOUT_S}s", set_as_default=False)
    except (OSError, TimeoutError, ValueError) as exc:
        raise UserError(f"cannot reach the Dask scheduler at {address}: {_one_line(exc)}") from None
    try:
        futs = {}
        for t in tasks:
            # pure=False: never reuse another client's result under the same key.
            futs[client.submit(execute_run, t, pure=False, key=f"campaign-run-{t.run.run_id}-"
                               f"{os.getpid()}-{t.run.index}")] = t
        for fut in as_completed(list(futs), loop=client.loop):
            task = futs[fut]
            try:
                row = fut.result()
            except Exception as exc:  # a worker lost (KilledWorker), a pickling error, ...
                row = failed_row(task, _one_line(exc))
            yield task, row
            fut.release()
    finally:
        client.close()


