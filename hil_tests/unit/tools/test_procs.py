"""The process supervisor, with real child processes: readiness, crashes, stopping, no orphans."""
from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest

from hil_tests.support.processes import REPO_ROOT, wait_for
from tools.flight.procs import ChildFailed, Ready, Supervisor

PY = sys.executable
pytestmark = pytest.mark.timeout(60)


def alive(pid: int) -> bool:
    """True while `pid` exists and is not a zombie."""
    try:
        with open(f"/proc/{pid}/stat") as f:
            state = f.read().rsplit(")", 1)[1].split()[0]
    except FileNotFoundError:
        return False
    return state != "Z"


def wait_gone(pid: int, timeout_s: float = 10.0) -> bool:
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        if not alive(pid):
            return True
        time.sleep(0.02)
    return False


def py(code: str) -> list[str]:
    return [PY, "-c", textwrap.dedent(code)]


SLEEPER = py("import time\nprint('up', flush=True)\ntime.sleep(600)")


def test_ready_file_is_waited_for_and_parsed(tmp_path: Path) -> None:
    ports = tmp_path / "ports.json"
    code = f"""
        import json, time, os
        time.sleep(0.3)
        tmp = {str(ports)!r} + '.tmp'
        open(tmp, 'w').write(json.dumps({{'vehicles': {{'1': 4242}}}}))
        os.replace(tmp, {str(ports)!r})
        time.sleep(600)
    """
    with Supervisor(tmp_path / "logs") as sup:
        child = sup.start("sim", py(code), ready=Ready(path=ports, timeout_s=20))
        value = sup.wait_ready(child)
        assert value == {"vehicles": {"1": 4242}}
        pid = child.pid
    assert wait_gone(pid)


def test_stale_ready_file_is_removed_before_start(tmp_path: Path) -> None:
    ports = tmp_path / "ports.json"
    ports.write_text(json.dumps({"vehicles": {"1": 1}}))
    with Supervisor(tmp_path / "logs") as sup:
        child = sup.start("sim", SLEEPER, ready=Ready(path=ports, timeout_s=0.5))
        with pytest.raises(ChildFailed, match="not ready after 0.5 s"):
            sup.wait_ready(child)


def test_first_line_readiness(tmp_path: Path) -> None:
    with Supervisor(tmp_path) as sup:
        child = sup.start("fw", SLEEPER, ready=Ready(first_line=True, timeout_s=20))
        assert sup.wait_ready(child) == "up"


def test_child_exiting_before_ready_is_a_one_line_error(tmp_path: Path) -> None:
    with Supervisor(tmp_path) as sup:
        child = sup.start("fw", py("import sys; print('bad port'); sys.exit(3)"),
                          ready=Ready(path=tmp_path / "never.json", timeout_s=20))
        with pytest.raises(ChildFailed) as info:
            sup.wait_ready(child)
    msg = str(info.value)
    assert "\n" not in msg and "status 3" in msg and "bad port" in msg


def test_crash_of_one_child_is_reported_and_every_other_child_stopped(tmp_path: Path) -> None:
    sup = Supervisor(tmp_path)
    a = sup.start("a", SLEEPER)
    b = sup.start("b", SLEEPER)
    crasher = sup.start("crasher", py("import time, sys; time.sleep(0.3); sys.exit(7)"))
    with pytest.raises(ChildFailed, match="crasher .* exited with status 7"):
        sup.wait_for(a, timeout_s=20)
    sup.stop_all(deadline_s=2.0)
    for c in (a, b, crasher):
        assert wait_gone(c.pid), c.name
    assert not sup.running()


def test_killed_child_is_a_crash(tmp_path: Path) -> None:
    with Supervisor(tmp_path) as sup:
        a = sup.start("a", SLEEPER)
        b = sup.start("b", SLEEPER)
        os.kill(b.pid, signal.SIGKILL)
        with pytest.raises(ChildFailed, match=r"b \(pid \d+\) was killed by SIGKILL \(signal 9\); "
                                              "its last output: "):
            sup.wait_for(a, timeout_s=20)


def test_normal_exit_is_returned_not_raised(tmp_path: Path) -> None:
    with Supervisor(tmp_path) as sup:
        c = sup.start("ok", py("print('done')"))
        assert sup.wait_for(c, timeout_s=20) == 0
        sup.check()  # a zero exit is no crash
        assert c.last_line() == "done"


def test_stop_sends_sigint_first_so_children_can_flush(tmp_path: Path) -> None:
    flag = tmp_path / "flushed"
    code = f"""
        import time
        print('up', flush=True)
        try:
            time.sleep(600)
        except KeyboardInterrupt:
            open({str(flag)!r}, 'w').write('flushed')
    """
    with Supervisor(tmp_path / "logs") as sup:
        c = sup.start("fw", py(code), ready=Ready(first_line=True))
        sup.wait_ready(c)
        assert sup.stop(c, deadline_s=5.0) == 0
    assert flag.read_text() == "flushed"


def test_child_ignoring_sigint_and_sigterm_is_killed_after_the_deadline(tmp_path: Path) -> None:
    code = """
        import signal, time
        signal.signal(signal.SIGINT, signal.SIG_IGN)
        signal.signal(signal.SIGTERM, signal.SIG_IGN)
        print('up', flush=True)
        time.sleep(600)
    """
    sup = Supervisor(tmp_path)
    c = sup.start("stubborn", py(code), ready=Ready(first_line=True))
    sup.wait_ready(c)
    t0 = time.monotonic()
    codes = sup.stop_all(deadline_s=0.3)
    assert codes == [-signal.SIGKILL]
    assert time.monotonic() - t0 >= 0.6  # SIGINT and SIGTERM were each given their deadline
    assert wait_gone(c.pid)


def test_grandchildren_in_the_group_are_stopped_too(tmp_path: Path) -> None:
    pidfile = tmp_path / "grandchild.pid"
    code = f"""
        import subprocess, sys, time
        g = subprocess.Popen([sys.executable, '-c', 'import time; time.sleep(600)'])
        open({str(pidfile)!r}, 'w').write(str(g.pid))
        print('up', flush=True)
        time.sleep(600)
    """
    with Supervisor(tmp_path / "logs") as sup:
        c = sup.start("parent", py(code), ready=Ready(first_line=True))
        sup.wait_ready(c)
        grandchild = int(pidfile.read_text())
        assert alive(grandchild)
    assert wait_gone(c.pid) and wait_gone(grandchild)


def supervising_script(tmp_path: Path, n: int) -> Path:
    """A supervisor process that starts `n` sleepers, writes their pids, then waits on them."""
    script = tmp_path / "supervise.py"
    script.write_text(textwrap.dedent(f"""
        import json, sys, time
        from tools.flight.procs import Ready, Supervisor, signals_as_interrupt
        with signals_as_interrupt(), Supervisor({str(tmp_path / 'logs')!r},
                                                stop_deadline_s=1.0) as sup:
            kids = [sup.start(f"k{{i}}", {SLEEPER!r}, ready=Ready(first_line=True))
                    for i in range({n})]
            for k in kids:
                sup.wait_ready(k)
            open({str(tmp_path / 'pids.json')!r}, 'w').write(json.dumps([k.pid for k in kids]))
            try:  # 'ready' inside the try: the test may signal as soon as it reads the line
                print('ready', flush=True)
                sup.wait_for(kids[0])
            except KeyboardInterrupt:
                print('interrupted', flush=True)
                sys.exit(130)
    """))
    return script


def run_supervisor(tmp_path: Path, n: int) -> tuple[subprocess.Popen, list[int]]:
    script = supervising_script(tmp_path, n)
    # SIGINT at its default, as in a terminal (a pytest started in the background has it ignored)
    proc = subprocess.Popen([PY, str(script)], stdout=subprocess.PIPE, text=True,
                            cwd=REPO_ROOT,
                            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    assert proc.stdout.readline().strip() == "ready"
    pids = json.loads((tmp_path / "pids.json").read_text())
    assert all(alive(p) for p in pids)
    return proc, pids


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM])
def test_signal_to_the_supervisor_stops_every_child(tmp_path: Path, sig: int) -> None:
    proc, pids = run_supervisor(tmp_path, 3)
    try:
        proc.send_signal(sig)
        assert proc.wait(timeout=30) == 130
        assert proc.stdout.read().strip() == "interrupted"
        for p in pids:
            assert wait_gone(p), p
    finally:
        proc.kill()
        proc.wait()


def test_supervisor_killed_outright_leaves_no_child(tmp_path: Path) -> None:
    proc, pids = run_supervisor(tmp_path, 2)
    proc.kill()  # SIGKILL: no handler runs; the parent-death signal must end the children
    proc.wait()
    for p in pids:
        assert wait_gone(p), p


def test_missing_executable_is_a_user_error(tmp_path: Path) -> None:
    from firmware_py.base.errors import UserError

    with Supervisor(tmp_path) as sup:
        with pytest.raises(UserError, match="cannot start x"):
            sup.start("x", [str(tmp_path / "no-such-program")])


def _sleep_s(seconds: float) -> float:
    time.sleep(seconds)
    return seconds


def test_terminate_pool_workers_stops_a_task_in_flight() -> None:
    # A real ProcessPoolExecutor with a task that would run 60 s: after terminate_pool_workers the
    # shutdown returns at once, the worker is gone and the task's future fails (the pool is broken).
    from concurrent.futures import ProcessPoolExecutor
    from concurrent.futures.process import BrokenProcessPool

    from tools.flight.procs import terminate_pool_workers

    pool = ProcessPoolExecutor(max_workers=1)
    fut = pool.submit(_sleep_s, 60.0)
    wait_for(fut.running, 20.0, what="the 60 s task to start")
    (pid,) = [p.pid for p in pool._processes.values()]  # the test may look inside; the code not
    t0 = time.monotonic()
    terminate_pool_workers(pool)
    pool.shutdown(wait=True)
    assert time.monotonic() - t0 < 10.0
    with pytest.raises(BrokenProcessPool):
        fut.result(timeout=10.0)
    assert wait_gone(pid)


def test_terminate_pool_workers_takes_the_public_method_where_python_has_it() -> None:
    # Python 3.14's ProcessPoolExecutor.terminate_workers(); only that is called then.
    from tools.flight.procs import terminate_pool_workers

    class Pool:
        calls: list[str] = []

        def terminate_workers(self) -> None:
            self.calls.append("terminate_workers")

        @property
        def _processes(self):  # must not be reached
            raise AssertionError("reached the private attribute")

    pool = Pool()
    terminate_pool_workers(pool)
    assert pool.calls == ["terminate_workers"]
