"""Measurement hook of `benchmarks/bench_syscalls.py`, not part of the product.

Put on a flight's PYTHONPATH with BENCH_SYSCALLS_OUT set, it counts every UDP socket call of the
transport (`recvfrom_into` with data or finding the socket empty, `sendto`, `send`) and every
epoll wait, and times one in SAMPLE_EVERY, at random, in wall time (perf_counter_ns) and in the
calling thread's CPU time (thread_time_ns: the scheduler's exact accounting, not the
tick-sampled utime/stime of /proc). In a process that runs a firmware's loop (a firmware, the
replay) it also times pieces of the tick in wall time, sampled the same way (_TICK_PIECES). The
sums and samples go to BENCH_SYSCALLS_OUT/calls-<pid>.json when the process exits."""
from __future__ import annotations

import atexit
import json
import os
import random
import sys
import time

_wall, _cpu = time.perf_counter_ns, time.thread_time_ns
# A call is timed with probability 1 / SAMPLE_EVERY: a thread_time_ns read is a system call here
# (~1 µs), and timing every call slowed the flight itself by ~15 %. Random, not every k-th call:
# a tick's calls come in a fixed pattern that a fixed stride would alias with. All are counted.
SAMPLE_EVERY = 8
_sums: dict[str, list[int]] = {}  # call → [calls, calls timed, wall ns, CPU ns] (timed ones)
_rand = random.Random(os.getpid()).random


def _sums_of(call: str) -> list[int]:
    s = _sums.get(call)
    if s is None:
        s = _sums[call] = [0, 0, 0, 0]
    return s


def _count(call: str) -> None:
    _sums_of(call)[0] += 1


def _timed(call: str, wall0: int, cpu0: int) -> None:
    cpu, wall = _cpu(), _wall()
    s = _sums_of(call)
    s[0] += 1
    s[1] += 1
    s[2] += wall - wall0
    s[3] += cpu - cpu0


def _sample() -> bool:
    return _rand() * SAMPLE_EVERY < 1.0


def _sampled(call: str, fn, args):
    """`fn(*args)`, counted under `call`, and timed when it is sampled."""
    if not _sample():
        _count(call)
        return fn(*args)
    w, c = _wall(), _cpu()
    result = fn(*args)
    _timed(call, w, c)
    return result


class _TimedSocket:
    """The transport's socket, its three hot calls counted and sampled; anything else passed
    through."""

    def __init__(self, sock) -> None:
        self._sock = sock

    def recvfrom_into(self, *args):
        if not _sample():
            try:
                got = self._sock.recvfrom_into(*args)
            except BlockingIOError:
                _count("recv_empty")
                raise
            _count("recv_data")
            return got
        w, c = _wall(), _cpu()
        try:
            got = self._sock.recvfrom_into(*args)
        except BlockingIOError:
            _timed("recv_empty", w, c)
            raise
        _timed("recv_data", w, c)
        return got

    def sendto(self, *args):
        return _sampled("sendto", self._sock.sendto, args)

    def send(self, *args):
        return _sampled("send", self._sock.send, args)

    def __getattr__(self, name):
        return getattr(self._sock, name)


class _TimedEpoll:
    """An epoll object whose `poll` (the wait of the selectors module and of the simulator's
    own loop) is counted and sampled; anything else passed through."""

    def __init__(self, ep) -> None:
        self._ep = ep

    def poll(self, *args):
        return _sampled("epoll_wait", self._ep.poll, args)

    def __getattr__(self, name):
        return getattr(self._ep, name)


# Pieces of a firmware's tick, timed in wall time the same way (a firmware is rarely descheduled
# inside its tick: its wall there is its CPU within a few per cent, docs/firmware.md): the law
# stage's Python, the neighbour table's fill, the compiled law's call, and the answer's send
# (NBR and actuator frames in one call since 2026-12-25).
_TICK_PIECES = (("firmware_py.runtime.vehicle", "VehicleLoop", "_run_law"),
                ("firmware_py.runtime.neighbours", "NeighbourGraph", "fill"),
                ("firmware_py.core.formation", "FormationController", "update"),
                ("mavlink_bridge.link", "Link", "send_answer"))
_pieces_done = [False]
_pieces: dict[str, list[int]] = {}  # piece → its sampled wall durations (ns)


def _time_tick_pieces() -> None:
    """Wrap the tick's pieces once, in a firmware process only (its first link is opened after
    the loop's modules are imported; the simulator never imports them)."""
    if _pieces_done[0] or "firmware_py.runtime.vehicle" not in sys.modules:
        return
    _pieces_done[0] = True
    for module, cls_name, name in _TICK_PIECES:
        __import__(module)
        cls = getattr(sys.modules[module], cls_name)
        setattr(cls, name, _timed_method(getattr(cls, name), f"{cls_name}.{name}"))


def _timed_method(fn, label: str):
    def timed(self, *args, **kwargs):
        if not _sample():
            return fn(self, *args, **kwargs)
        w = _wall()
        try:
            return fn(self, *args, **kwargs)
        finally:
            # every sampled duration is kept: a median is not moved by the few calls during
            # which the process was descheduled, as a mean of wall times is
            _pieces.setdefault(label, []).append(_wall() - w)
    return timed


def _install() -> None:
    import select
    import selectors

    from mavlink_bridge import transport

    udp_init = transport._Udp.__init__

    def timed_init(self, *args, **kwargs):
        udp_init(self, *args, **kwargs)
        self.sock = _TimedSocket(self.sock)
        _time_tick_pieces()

    transport._Udp.__init__ = timed_init
    epoll = select.epoll

    def timed_epoll(*args, **kwargs):
        return _TimedEpoll(epoll(*args, **kwargs))

    select.epoll = timed_epoll  # the simulator's own loop
    # the selectors module bound select.epoll when it was imported (the firmware's Host)
    selectors.EpollSelector._selector_cls = staticmethod(timed_epoll)


def _write(out_dir: str) -> None:
    with open(os.path.join(out_dir, f"calls-{os.getpid()}.json"), "w") as f:
        json.dump({"argv": sys.argv, "sums": _sums, "pieces": _pieces}, f)


_OUT = os.environ.get("BENCH_SYSCALLS_OUT")
if _OUT:
    _install()
    atexit.register(_write, _OUT)
