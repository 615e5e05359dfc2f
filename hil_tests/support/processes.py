"""Processes and waits for the HIL suite: the `formation` command as a child, free ports, deadlines.

`ProcessGroup` (the `procs` fixture of conftest.py) puts each process in its own session (so a
`formation fly` and the children it starts are one group), keeps its output in files, and stops
what is still running: SIGINT, then SIGTERM, then SIGKILL, each with a deadline. Sockets are bound
to 127.0.0.1 and port 0 (the kernel picks a free one).
"""
from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest

REPO_ROOT = Path(__file__).resolve().parents[2]


def formation_cmd(*args: str) -> list[str]:
    """The `formation` command as a child process of this interpreter (same venv, no PATH)."""
    return [sys.executable, "-m", "tools", *args]


def free_udp_port() -> int:
    """A UDP port on 127.0.0.1 that was free a moment ago (for a process that must be told one)."""
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def free_udp_ports(n: int) -> list[int]:
    """n distinct free UDP ports (all held open together while they are picked)."""
    socks = []
    try:
        for _ in range(n):
            s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            s.bind(("127.0.0.1", 0))
            socks.append(s)
        return [s.getsockname()[1] for s in socks]
    finally:
        for s in socks:
            s.close()


def wait_for(predicate, timeout_s: float, interval_s: float = 0.02, what: str = "condition"):
    """Poll `predicate()` until it returns something truthy; fail the test at the deadline."""
    deadline = time.monotonic() + timeout_s
    while True:
        value = predicate()
        if value:
            return value
        if time.monotonic() > deadline:
            pytest.fail(f"timed out after {timeout_s:g} s waiting for {what}")
        time.sleep(interval_s)


def wait_paused(sim, t_s: float, timeout_s: float) -> None:
    """Until the simulator process `sim` (a Proc) has stopped itself at flight time `t_s` (on a
    tick: `formation sim --pause-at`): stopped, and its stderr says where; SIGCONT resumes it."""
    said = f"paused at t = {t_s:.3f} s"
    wait_for(lambda: sim.stopped() and said in sim.stderr(), timeout_s,
             what=f"the simulator paused at t = {t_s:g} s")


def wall_minus_monotonic_s(samples: int = 50) -> float:
    """time.time() − time.monotonic(), s, to map another process's wall-clock stamps onto this
    process's monotonic clock. Read as the tightest of `samples` monotonic-wall-monotonic
    sandwiches: a single pair of reads, descheduled between them on a loaded machine, was off by
    5 ms (a failsafe exit then seemed to precede the state that caused it)."""
    best_width, best = float("inf"), 0.0
    for _ in range(samples):
        m0 = time.monotonic()
        w = time.time()
        m1 = time.monotonic()
        if m1 - m0 < best_width:
            best_width, best = m1 - m0, w - 0.5 * (m0 + m1)
    return best


def pids_mentioning(text: str) -> list[int]:
    """Live processes whose command line mentions `text` (a run folder: ours only), not zombies."""
    out = []
    for d in Path("/proc").iterdir():
        if not d.name.isdigit():
            continue
        try:
            cmd = (d / "cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace")
            state = (d / "stat").read_text().rsplit(")", 1)[1].split()[0]
        except OSError:
            continue
        if text in cmd and state != "Z":
            out.append(int(d.name))
    return out


def _die_with_parent() -> None:
    """In the child, before exec: SIGTERM it when the test process dies (Linux), so not even a
    killed pytest leaves a simulator or firmware running; and SIGINT back to its default, which
    the tests' Ctrl-C stands for (a pytest started in the background by a script inherits SIGINT
    ignored, and so would every process it starts)."""
    signal.signal(signal.SIGINT, signal.SIG_DFL)
    try:
        import ctypes

        ctypes.CDLL(None, use_errno=True).prctl(1, signal.SIGTERM, 0, 0, 0)  # PR_SET_PDEATHSIG
    except (OSError, AttributeError):
        pass


class Proc:
    """One child process started by `ProcessGroup.start`, with its output in files."""

    def __init__(self, name: str, popen: subprocess.Popen, out_path: Path, err_path: Path):
        self.name = name
        self.popen = popen
        self.out_path = out_path
        self.err_path = err_path

    @property
    def pid(self) -> int:
        return self.popen.pid

    def poll(self):
        return self.popen.poll()

    def alive(self) -> bool:
        return self.popen.poll() is None

    def stopped(self) -> bool:
        """Stopped by a signal (SIGSTOP, or one it sent itself): state T in /proc (Linux)."""
        try:
            stat = Path(f"/proc/{self.popen.pid}/stat").read_text()
        except OSError:
            return False
        return stat.rsplit(")", 1)[1].split()[0] == "T"  # the field after "(comm)"

    def stdout(self) -> str:
        return self.out_path.read_text(errors="replace") if self.out_path.exists() else ""

    def stderr(self) -> str:
        return self.err_path.read_text(errors="replace") if self.err_path.exists() else ""

    def signal(self, sig: int) -> None:
        """Signal the process's own session (it and the children it started), if still there."""
        if self.popen.poll() is None:
            try:
                os.killpg(self.popen.pid, sig)
            except ProcessLookupError:
                pass

    def wait(self, timeout_s: float) -> int | None:
        """Exit status, or None when it did not exit within the deadline."""
        try:
            return self.popen.wait(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            return None

    def stop(self, grace_s: float = 3.0) -> tuple[int | None, str]:
        """Stop it: SIGINT, then SIGTERM, then SIGKILL. Returns (exit status, how it ended)."""
        if self.popen.poll() is not None:
            return self.popen.returncode, "exited"
        for sig, how in ((signal.SIGINT, "sigint"), (signal.SIGTERM, "sigterm")):
            self.signal(sig)
            rc = self.wait(grace_s)
            if rc is not None:
                return rc, how
        self.signal(signal.SIGKILL)
        return self.wait(5.0), "sigkill"

    def describe(self) -> str:
        err = self.stderr().strip().splitlines()[-15:]
        return f"{self.name} (pid {self.pid}, rc {self.popen.poll()}):\n  " + "\n  ".join(err)


class ProcessGroup:
    """The processes a test started; `close()` stops every one of them with deadlines."""

    def __init__(self, log_dir: Path):
        self.log_dir = log_dir
        self.procs: list[Proc] = []
        self.stop_results: dict[str, tuple[int | None, str]] = {}

    def start(self, args: list[str], name: str | None = None, env: dict | None = None,
              cwd: Path | None = None) -> Proc:
        name = name or Path(args[0]).name
        k = len(self.procs)
        out_path = self.log_dir / f"{k:02d}-{name}.out"
        err_path = self.log_dir / f"{k:02d}-{name}.err"
        full_env = dict(os.environ)
        full_env["PYTHONUNBUFFERED"] = "1"
        full_env["PYTHONPATH"] = str(REPO_ROOT) + os.pathsep + full_env.get("PYTHONPATH", "")
        if env:
            full_env.update(env)
        with open(out_path, "wb") as out, open(err_path, "wb") as err:
            popen = subprocess.Popen(args, stdout=out, stderr=err, stdin=subprocess.DEVNULL,
                                     cwd=str(cwd or REPO_ROOT), env=full_env,
                                     start_new_session=True, preexec_fn=_die_with_parent)
        proc = Proc(name, popen, out_path, err_path)
        self.procs.append(proc)
        return proc

    def close(self) -> None:
        for proc in reversed(self.procs):
            self.stop_results[proc.name] = proc.stop()


def run_benchmark(script: str, *args, timeout_s: float = 60.0) -> subprocess.CompletedProcess:
    """Run `python3 benchmarks/SCRIPT ARGS` (each argument str()-ed) to completion with a
    deadline and no stdin; returns the CompletedProcess (the scripts put the repository on their
    own path)."""
    return subprocess.run([sys.executable, str(REPO_ROOT / "benchmarks" / script),
                           *map(str, args)], capture_output=True, text=True, timeout=timeout_s,
                          stdin=subprocess.DEVNULL)


def run_formation(args: list[str], timeout_s: float = 60.0, cwd: Path | None = None):
    """Run `formation ARGS` to completion with a deadline; returns the CompletedProcess."""
    env = dict(os.environ)
    env["PYTHONPATH"] = str(REPO_ROOT) + os.pathsep + env.get("PYTHONPATH", "")
    return subprocess.run(formation_cmd(*args), capture_output=True, text=True,
                          timeout=timeout_s, cwd=str(cwd or REPO_ROOT), env=env,
                          stdin=subprocess.DEVNULL)
