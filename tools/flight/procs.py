"""A process supervisor: start child processes, wait for them to be ready, never leave one running.

`formation fly` and `formation timing` run the simulator and one firmware per UAV as separate
processes. This module is the one place that starts and stops them:

- every child runs in its own process group (so a terminal's Ctrl-C reaches only the supervisor,
  which then decides how to stop the children) and, on Linux, with a parent-death signal, so that
  even a supervisor killed by SIGKILL does not leave children behind;
- its stdout and stderr go to a log file (no pipes that could fill up and block it);
- readiness is either a file that appears and parses as JSON (the simulator's ports file) or the
  first complete line of the child's output;
- `Supervisor.stop_all()` sends SIGINT (so a child can flush its logs), then SIGTERM, then SIGKILL
  to each process group, each after a deadline, and waits for every child: nothing is left running;
- `Supervisor` is a context manager and an `atexit` hook, and `signals_as_interrupt()` turns
  SIGTERM into the same KeyboardInterrupt as Ctrl-C, so every way out goes through `stop_all()`.
"""
from __future__ import annotations

import atexit
import contextlib
import ctypes
import json
import os
import signal
import subprocess
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Iterator, Sequence

from firmware_py.base.errors import UserError

_PR_SET_PDEATHSIG = 1  # linux/prctl.h


def die_with_parent(signum: int = signal.SIGTERM) -> None:
    """Linux: have the kernel send this process `signum` when its parent dies (prctl
    PR_SET_PDEATHSIG); elsewhere nothing (the process group still lets a parent stop it)."""
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        libc.prctl(_PR_SET_PDEATHSIG, signum, 0, 0, 0)
    except (OSError, AttributeError):
        pass


def pool_worker_dies_with_parent() -> None:
    """A process-pool worker's initializer: SIGKILL when the parent goes (an orphaned worker
    would run its task on for nothing, holding a core), and exit at once if the parent went
    before prctl took effect."""
    die_with_parent(signal.SIGKILL)
    if os.getppid() == 1:
        os._exit(1)


def terminate_pool_workers(pool) -> None:
    """SIGTERM every worker process of a ProcessPoolExecutor, so that its shutdown does not wait
    for the tasks in flight. Python 3.14 has this as `terminate_workers()`; before it, the only
    way is the pool's private `_processes` (behind a getattr: a Python that has neither gets the
    plain, waiting shutdown)."""
    public = getattr(pool, "terminate_workers", None)
    if callable(public):
        public()
        return
    for proc in list((getattr(pool, "_processes", None) or {}).values()):
        proc.terminate()


def _child_preexec() -> None:
    """Runs in the child between fork and exec: die with SIGTERM when the supervisor dies, and
    take SIGINT again. A command started in the background by a shell script inherits SIGINT
    ignored; its children would then ignore the SIGINT that `stop` begins with (their chance to
    flush their logs) and each stop would wait out the deadline for SIGTERM. The child has its
    own process group, so a terminal's Ctrl-C does not reach it either way."""
    signal.signal(signal.SIGINT, signal.SIG_DFL)
    die_with_parent(signal.SIGTERM)


class ChildFailed(UserError):
    """A child exited on its own with a non-zero status (or before it was ready)."""


@dataclass
class Ready:
    """How to know a child is ready: a JSON file it writes (`path`), or its first output line."""

    path: Path | None = None  # wait until this file exists and holds valid JSON
    first_line: bool = False  # wait until the child's log holds one complete line
    timeout_s: float = 30.0


@dataclass
class Child:
    name: str
    argv: list[str]
    popen: subprocess.Popen
    log_path: Path
    ready: Ready | None = None
    expected_exit: bool = False  # set when the supervisor asked it to stop, or its exit is normal
    ready_value: object = None  # the parsed ready file, or the first line
    started_at: float = field(default_factory=time.monotonic)

    @property
    def pid(self) -> int:
        return self.popen.pid

    @property
    def returncode(self) -> int | None:
        return self.popen.poll()

    def log_tail(self, n_chars: int = 400) -> str:
        try:
            data = self.log_path.read_bytes()[-n_chars:]
        except OSError:
            return ""
        return data.decode("utf-8", "replace").strip()

    def last_line(self) -> str:
        tail = self.log_tail(2000).splitlines()
        return tail[-1] if tail else ""


def exit_words(rc: int) -> str:
    """How a child ended, in words: "exited with status 7", "was killed by SIGKILL (signal 9)"."""
    if rc >= 0:
        return f"exited with status {rc}"
    try:
        name = signal.Signals(-rc).name
    except ValueError:
        return f"was killed by signal {-rc}"
    return f"was killed by {name} (signal {-rc})"


class Supervisor:
    """Owns a set of child processes; `stop_all()` (also run on exit) ends every one of them."""

    def __init__(self, log_dir: Path | str, *, stop_deadline_s: float = 5.0,
                 env: dict[str, str] | None = None) -> None:
        self.log_dir = Path(log_dir)
        self.log_dir.mkdir(parents=True, exist_ok=True)
        self.stop_deadline_s = stop_deadline_s
        self.env = dict(os.environ if env is None else env)
        self.children: list[Child] = []
        self._stopped = False
        atexit.register(self.stop_all)

    # -- starting ---------------------------------------------------------------------------
    def start(self, name: str, argv: Sequence[str], *, ready: Ready | None = None,
              env: dict[str, str] | None = None, cwd: Path | str | None = None) -> Child:
        """Start `argv` in its own process group, output to `<log_dir>/<name>.log`."""
        if self._stopped:
            raise RuntimeError("supervisor already stopped")
        log_path = self.log_dir / f"{name}.log"
        child_env = dict(self.env)
        if env:
            child_env.update(env)
        # first-line readiness needs unbuffered output
        child_env.setdefault("PYTHONUNBUFFERED", "1")
        if ready is not None and ready.path is not None:
            with contextlib.suppress(FileNotFoundError):
                Path(ready.path).unlink()  # a stale file from an earlier run is not readiness
        with open(log_path, "wb") as log:
            try:
                popen = subprocess.Popen(
                    list(argv), stdin=subprocess.DEVNULL, stdout=log, stderr=subprocess.STDOUT,
                    env=child_env, cwd=cwd, process_group=0,
                    preexec_fn=_child_preexec)
            except OSError as exc:
                raise UserError(f"cannot start {name}: {exc}") from None
        child = Child(name, list(argv), popen, log_path, ready)
        self.children.append(child)
        return child

    def wait_ready(self, child: Child, *, poll_s: float = 0.01) -> object:
        """Block until `child` is ready; a child that exits or takes too long raises ChildFailed.

        Any other child's crash while waiting also raises, so nothing waits on a dead partner."""
        spec = child.ready
        if spec is None:
            return None
        deadline = time.monotonic() + spec.timeout_s
        while True:
            value = self._ready_value(child)
            if value is not None:
                child.ready_value = value
                return value
            self.check()
            if child.returncode is not None:
                raise ChildFailed(f"{child.name} exited with status {child.returncode} before it "
                                  f"was ready: {child.last_line() or 'no output'}")
            if time.monotonic() > deadline:
                raise ChildFailed(f"{child.name} was not ready after {spec.timeout_s:g} s: "
                                  f"{child.last_line() or 'no output'}")
            time.sleep(poll_s)

    @staticmethod
    def _ready_value(child: Child) -> object:
        spec = child.ready
        if spec.path is not None:
            try:
                text = Path(spec.path).read_text(encoding="utf-8")
                return json.loads(text)
            except (OSError, ValueError):
                return None  # not there yet, or half written
        if spec.first_line:
            try:
                data = child.log_path.read_bytes()
            except OSError:
                return None
            if b"\n" in data:
                return data.split(b"\n", 1)[0].decode("utf-8", "replace")
        return None

    # -- watching ---------------------------------------------------------------------------
    def check(self) -> None:
        """Raise ChildFailed if a child exited with a non-zero status that nobody asked for."""
        for c in self.children:
            rc = c.returncode
            if rc is not None and rc != 0 and not c.expected_exit:
                c.expected_exit = True  # report each crash once
                raise ChildFailed(f"{c.name} (pid {c.pid}) {exit_words(rc)}; its last output: "
                                  f"{c.last_line() or 'none'}")

    def wait_for(self, child: Child, *, timeout_s: float | None = None, poll_s: float = 0.02,
                 on_poll: Callable[[], None] | None = None) -> int:
        """Wait until `child` exits (any status), checking the others for crashes meanwhile.

        Returns its exit status; raises ChildFailed when another child crashed, TimeoutError on
        timeout. `on_poll` runs before the crash check, so it may take a child's exit as
        expected (`expected_exit = True`) and keep the wait going."""
        deadline = None if timeout_s is None else time.monotonic() + timeout_s
        while True:
            rc = child.returncode
            if rc is not None:
                child.expected_exit = True
                return rc
            if on_poll is not None:
                on_poll()
            self.check()
            if deadline is not None and time.monotonic() > deadline:
                raise TimeoutError(f"{child.name} still running after {timeout_s:g} s")
            time.sleep(poll_s)

    def running(self) -> list[Child]:
        return [c for c in self.children if c.returncode is None]

    # -- stopping ---------------------------------------------------------------------------
    @staticmethod
    def _signal_group(child: Child, sig: int) -> None:
        with contextlib.suppress(ProcessLookupError, PermissionError):
            os.killpg(child.pid, sig)  # the group id is the child's pid (process_group=0)

    def stop(self, child: Child, deadline_s: float | None = None) -> int:
        """Stop one child: SIGINT, then SIGTERM, then SIGKILL, each after `deadline_s`."""
        return self._stop([child], deadline_s)[0]

    def stop_all(self, deadline_s: float | None = None) -> list[int]:
        """Stop every child still running and reap all of them. Safe to call more than once."""
        codes = self._stop(self.children, deadline_s)
        self._stopped = True
        return codes

    def _stop(self, children: list[Child], deadline_s: float | None) -> list[int]:
        # A second Ctrl-C while stopping must not abandon the children half stopped.
        with _signals_deferred():
            return self._stop_now(children, deadline_s)

    def _stop_now(self, children: list[Child], deadline_s: float | None) -> list[int]:
        per_step = self.stop_deadline_s if deadline_s is None else deadline_s
        for c in children:
            c.expected_exit = True
        for sig in (signal.SIGINT, signal.SIGTERM, signal.SIGKILL):
            alive = [c for c in children if c.returncode is None]
            if not alive:
                break
            for c in alive:
                self._signal_group(c, sig)
            end = time.monotonic() + (per_step if sig != signal.SIGKILL else 30.0)
            while time.monotonic() < end and any(c.returncode is None for c in alive):
                time.sleep(0.01)
        for c in children:
            # A child may have left grandchildren in its group: make sure the group is gone too.
            self._signal_group(c, signal.SIGKILL)
            with contextlib.suppress(subprocess.TimeoutExpired):
                c.popen.wait(timeout=5.0)
        return [c.popen.returncode for c in children]

    def __enter__(self) -> "Supervisor":
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop_all()
        atexit.unregister(self.stop_all)


@contextlib.contextmanager
def _signals_deferred() -> Iterator[None]:
    """Ignore SIGINT/SIGTERM/SIGHUP within the block (main thread only); restore them after."""
    previous = {}
    try:
        for sig in (signal.SIGINT, signal.SIGTERM, signal.SIGHUP):
            try:
                previous[sig] = signal.signal(sig, signal.SIG_IGN)
            except ValueError:  # not the main thread: nothing to defer
                pass
        yield
    finally:
        for sig, old in previous.items():
            if old is not None:  # None: a handler not set from Python, which we cannot restore
                signal.signal(sig, old)


class SignalInterrupt(KeyboardInterrupt):
    """The KeyboardInterrupt of a SIGTERM or SIGHUP (`signals_as_interrupt`): unlike a terminal's
    Ctrl-C, it reached this process only, not its process group."""


@contextlib.contextmanager
def signals_as_interrupt() -> Iterator[None]:
    """Within the block, SIGTERM (and SIGHUP) raise KeyboardInterrupt like Ctrl-C does.

    So `kill PID` of `formation fly` goes through the same path as Ctrl-C: children stopped, run
    folder marked incomplete. Outside the main thread this does nothing."""
    def handler(signum: int, frame: object) -> None:
        raise SignalInterrupt(f"signal {signum}")

    previous = {}
    try:
        for sig in (signal.SIGTERM, signal.SIGHUP):
            try:
                previous[sig] = signal.signal(sig, handler)
            except ValueError:  # not the main thread
                pass
        yield
    finally:
        for sig, old in previous.items():
            if old is not None:  # None: a handler not set from Python, which we cannot restore
                signal.signal(sig, old)
