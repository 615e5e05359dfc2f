"""A lossy UDP proxy for fault tests: drops a seeded share of datagrams and delays the rest.

It sits between a firmware and the simulator. Each route has a listening socket (the firmware's
`--sim udpout:127.0.0.1:LISTEN` points at it) and an upstream socket that sends to the
simulator's `udpin` port; what the simulator sends back (its state, and the neighbours' states its
router forwards over the same link, see docs/contracts.md "Processes and ports") goes to the
address the firmware last sent from. So one route per vehicle degrades both the simulator-firmware
link and the neighbour links.

Per datagram and per direction: dropped with probability `loss` (a `random.Random(seed)` per route
and direction, so the same traffic gives the same drops), otherwise sent after a delay drawn
uniformly from [delay_min_ms, delay_max_ms]. By default a direction stays in order (a datagram
never leaves before the one ahead of it, like one network path with jitter); `reorder=True` lets
the delays reorder them.

All routes are served by one thread with a selector and a heap of timed sends. Counters per route
and direction: received, dropped, forwarded, bytes.

As a process:
`python3 -m hil_tests.support.lossy_proxy --to 127.0.0.1:4560 --loss 0.05 --delay-ms 0 20`
prints the listening port on its first line and runs until SIGINT/SIGTERM. With `--control` it
takes its routes and cuts as JSON lines on stdin and answers each on stdout: that is
`LossyProxyProcess`, the same proxy out of the test's process, so that a stall of the test
process (its other threads, its garbage collector, the scheduler) is not a stall of every link.
"""
from __future__ import annotations

import argparse
import heapq
import itertools
import json
import random
import selectors
import signal
import socket
import subprocess
import sys
import threading
import time
from dataclasses import dataclass, field

UP = "up"  # firmware -> simulator
DOWN = "down"  # simulator -> firmware


@dataclass
class DirectionCounters:
    received: int = 0
    dropped: int = 0
    forwarded: int = 0
    bytes_forwarded: int = 0
    send_errors: int = 0
    delay_ms_min: float = 0.0  # of the delays scheduled (due - received), over forwarded ones
    delay_ms_max: float = 0.0
    delay_ms_sum: float = 0.0

    def as_dict(self) -> dict:
        return dict(self.__dict__)


@dataclass
class Route:
    listen: socket.socket
    upstream: socket.socket
    target: tuple[str, int]
    rng: dict[str, random.Random]
    counters: dict[str, DirectionCounters] = field(default_factory=lambda: {
        UP: DirectionCounters(), DOWN: DirectionCounters()})
    client: tuple[str, int] | None = None  # the firmware's address, learned from its datagrams
    last_forwarded_at: dict[str, float] = field(default_factory=lambda: {UP: 0.0, DOWN: 0.0})
    last_due: dict[str, float] = field(default_factory=lambda: {UP: 0.0, DOWN: 0.0})
    # this route's own cut per direction (LossyProxy.block with route=k), beside the proxy's
    blocked: dict[str, bool] = field(default_factory=lambda: {UP: False, DOWN: False})

    @property
    def listen_port(self) -> int:
        return self.listen.getsockname()[1]


CONTROL_TIMEOUT_S = 10.0  # for one answer of the proxy process (it answers in microseconds)


class LossyProxy:
    """UDP proxy routes with seeded loss and uniform delay; a context manager."""

    def __init__(self, *, loss: float = 0.0, delay_min_ms: float = 0.0, delay_max_ms: float = 0.0,
                 seed: int = 0, reorder: bool = False, host: str = "127.0.0.1"):
        if not 0.0 <= loss <= 1.0:
            raise ValueError(f"loss must be in [0, 1], got {loss!r}")
        if not 0.0 <= delay_min_ms <= delay_max_ms:
            raise ValueError(f"need 0 <= delay_min_ms <= delay_max_ms, got "
                             f"{delay_min_ms!r}, {delay_max_ms!r}")
        self.loss = float(loss)
        self.delay_min_s = delay_min_ms / 1000.0
        self.delay_max_s = delay_max_ms / 1000.0
        self.seed = int(seed)
        self.reorder = reorder
        self.host = host
        self.routes: list[Route] = []
        self._sel = selectors.DefaultSelector()
        self._heap: list = []  # (due_monotonic, seq, sock, data, addr, counters)
        self._seq = itertools.count()
        self._lock = threading.Lock()
        self._wake_r, self._wake_w = socket.socketpair()
        self._wake_r.setblocking(False)
        self._sel.register(self._wake_r, selectors.EVENT_READ, None)
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        # A set event cuts that direction of every route: each datagram is dropped (counted),
        # also those already waiting in the delay heap. Used to stop the simulator's state
        # (Route.blocked does the same for one route).
        self.blocked = {UP: threading.Event(), DOWN: threading.Event()}

    # -- set-up -----------------------------------------------------------------------------
    def add_route(self, target_port: int, target_host: str = "127.0.0.1",
                  listen_port: int = 0) -> int:
        """Proxy datagrams sent to the returned port to (target_host, target_port) and back."""
        listen = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        listen.bind((self.host, listen_port))
        listen.setblocking(False)
        upstream = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        upstream.bind((self.host, 0))
        upstream.setblocking(False)
        k = len(self.routes)
        # Distinct, reproducible streams per route and direction (not hash(): that is salted).
        rng = {UP: random.Random(self.seed * 1000 + 2 * k),
               DOWN: random.Random(self.seed * 1000 + 2 * k + 1)}
        route = Route(listen, upstream, (target_host, int(target_port)), rng)
        with self._lock:
            self.routes.append(route)
            self._sel.register(listen, selectors.EVENT_READ, (route, UP))
            self._sel.register(upstream, selectors.EVENT_READ, (route, DOWN))
        return route.listen_port

    def start(self) -> "LossyProxy":
        self._thread = threading.Thread(target=self._run, name="lossy-proxy", daemon=True)
        self._thread.start()
        return self

    def stop(self) -> None:
        self._stop.set()
        try:
            self._wake_w.send(b"x")
        except OSError:
            pass
        if self._thread is not None:
            self._thread.join(timeout=5.0)
        for r in self.routes:
            r.listen.close()
            r.upstream.close()
        self._sel.close()
        self._wake_r.close()
        self._wake_w.close()

    def __enter__(self) -> "LossyProxy":
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()

    def block(self, direction: str, on: bool = True, route: int | None = None) -> float:
        """Cut (or restore) one direction of every route, or of route number `route` only (in
        add_route order: one vehicle's link); returns the monotonic time it took effect."""
        with self._lock:
            if route is not None:
                self.routes[route].blocked[direction] = bool(on)
            elif on:
                self.blocked[direction].set()
            else:
                self.blocked[direction].clear()
            return time.monotonic()

    @property
    def listen_ports(self) -> list[int]:
        """Each route's listening port, in add_route order (the `route` number of block())."""
        with self._lock:
            return [r.listen_port for r in self.routes]

    def _cut(self, route: Route, direction: str) -> bool:
        return route.blocked[direction] or self.blocked[direction].is_set()

    def last_forwarded_at(self, direction: str) -> list[float]:
        """Per route, the monotonic time of the last datagram forwarded in `direction` (0: none)."""
        with self._lock:
            return [r.last_forwarded_at[direction] for r in self.routes]

    # -- figures ----------------------------------------------------------------------------
    def counters(self) -> dict:
        """{'routes': [{'up': {...}, 'down': {...}}, ...], 'total': {'up': ..., 'down': ...}}"""
        with self._lock:
            routes = [{d: r.counters[d].as_dict() for d in (UP, DOWN)} for r in self.routes]
        total = {}
        for d in (UP, DOWN):
            total[d] = {k: sum(r[d][k] for r in routes) for k in DirectionCounters().as_dict()}
            busy = [r[d] for r in routes if r[d]["received"] > r[d]["dropped"]]
            total[d]["delay_ms_min"] = min((r["delay_ms_min"] for r in busy), default=0.0)
            total[d]["delay_ms_max"] = max((r["delay_ms_max"] for r in busy), default=0.0)
        return {"routes": routes, "total": total}

    # -- the loop ---------------------------------------------------------------------------
    def _schedule(self, route: Route, direction: str, data: bytes, now: float) -> None:
        c = route.counters[direction]
        c.received += 1
        rng = route.rng[direction]
        # Draw both numbers for every datagram so a drop does not shift the next delays.
        drop = rng.random() < self.loss
        delay = rng.uniform(self.delay_min_s, self.delay_max_s)
        if drop or self._cut(route, direction):
            c.dropped += 1
            return
        due = now + delay
        if not self.reorder:
            due = max(due, route.last_due[direction])
            route.last_due[direction] = due
        scheduled_ms = (due - now) * 1e3
        n = c.received - c.dropped
        c.delay_ms_min = scheduled_ms if n == 1 else min(c.delay_ms_min, scheduled_ms)
        c.delay_ms_max = max(c.delay_ms_max, scheduled_ms)
        c.delay_ms_sum += scheduled_ms
        if direction == UP:
            sock, addr = route.upstream, route.target
        else:
            if route.client is None:  # nobody to answer yet
                c.dropped += 1
                return
            sock, addr = route.listen, route.client
        heapq.heappush(self._heap, (due, next(self._seq), sock, data, addr, c, route, direction))

    def _flush(self, now: float) -> None:
        with self._lock:
            self._flush_locked(now)

    def _flush_locked(self, now: float) -> None:
        heap = self._heap
        while heap and heap[0][0] <= now:
            _, _, sock, data, addr, c, route, direction = heapq.heappop(heap)
            if self._cut(route, direction):
                c.dropped += 1
                continue
            try:
                sock.sendto(data, addr)
                c.forwarded += 1
                c.bytes_forwarded += len(data)
                route.last_forwarded_at[direction] = time.monotonic()
            except OSError:
                # The far end is gone (ICMP port unreachable): a lost datagram, as on a network.
                c.send_errors += 1

    def _run(self) -> None:
        while not self._stop.is_set():
            now = time.monotonic()
            self._flush(now)
            timeout = None
            if self._heap:
                timeout = max(0.0, self._heap[0][0] - time.monotonic())
            for key, _ in self._sel.select(timeout if timeout is not None else 0.5):
                if key.data is None:
                    try:
                        self._wake_r.recv(64)
                    except OSError:
                        pass
                    continue
                route, direction = key.data
                sock = key.fileobj
                while True:  # drain what is waiting on this socket
                    try:
                        data, addr = sock.recvfrom(65536)
                    except (BlockingIOError, InterruptedError):
                        break
                    except OSError:
                        break  # e.g. ECONNREFUSED reported for an earlier send
                    with self._lock:
                        if direction == UP:
                            route.client = addr
                        self._schedule(route, direction, data, time.monotonic())


class LossyProxyProcess:
    """A LossyProxy in a process of its own (`--control`), driven over its stdin and stdout:
    add_route, listen_ports, block and counters as LossyProxy's; a context manager. Every call
    has a deadline, and stop() ends the process (SIGKILL after 5 s)."""

    def __init__(self, *, loss: float = 0.0, delay_min_ms: float = 0.0,
                 delay_max_ms: float = 0.0, seed: int = 0, reorder: bool = False):
        self._argv = [sys.executable, "-m", "hil_tests.support.lossy_proxy", "--control",
                      "--loss", repr(float(loss)), "--delay-ms", repr(float(delay_min_ms)),
                      repr(float(delay_max_ms)), "--seed", str(int(seed))]
        if reorder:
            self._argv.append("--reorder")
        self._proc: subprocess.Popen | None = None
        self.listen_ports: list[int] = []

    def start(self) -> "LossyProxyProcess":
        self._proc = subprocess.Popen(self._argv, stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                                      text=True, bufsize=1)
        self._read()  # {"ready": true}: its loop runs
        return self

    def _read(self) -> dict:
        sel = selectors.DefaultSelector()
        sel.register(self._proc.stdout, selectors.EVENT_READ)
        try:
            if not sel.select(CONTROL_TIMEOUT_S):
                raise RuntimeError(f"lossy proxy process: no answer within {CONTROL_TIMEOUT_S} s")
        finally:
            sel.close()
        line = self._proc.stdout.readline()
        if not line:
            raise RuntimeError(f"lossy proxy process ended (status {self._proc.poll()})")
        return json.loads(line)

    def _call(self, **command) -> dict:
        self._proc.stdin.write(json.dumps(command) + "\n")
        self._proc.stdin.flush()
        return self._read()

    def add_route(self, target_port: int, target_host: str = "127.0.0.1") -> int:
        port = int(self._call(op="route", port=int(target_port), host=target_host)["port"])
        self.listen_ports.append(port)
        return port

    def block(self, direction: str, on: bool = True, route: int | None = None) -> float:
        return float(self._call(op="block", direction=direction, on=bool(on), route=route)["t"])

    def counters(self) -> dict:
        return self._call(op="counters")

    def stop(self) -> None:
        if self._proc is None:
            return
        try:
            self._proc.stdin.close()  # end of its commands: it stops its loop and exits
            self._proc.wait(5.0)
        except (OSError, subprocess.TimeoutExpired):
            self._proc.kill()
            self._proc.wait(5.0)
        self._proc.stdout.close()
        self._proc = None

    def __enter__(self) -> "LossyProxyProcess":
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()


def _serve_control(proxy: LossyProxy) -> None:
    """`--control`: one JSON command per stdin line, one JSON answer per stdout line, until
    stdin ends (LossyProxyProcess)."""
    print(json.dumps({"ready": True}), flush=True)
    for line in sys.stdin:
        cmd = json.loads(line)
        op = cmd["op"]
        if op == "route":
            answer = {"port": proxy.add_route(cmd["port"], cmd["host"])}
        elif op == "block":
            answer = {"t": proxy.block(cmd["direction"], cmd["on"], cmd["route"])}
        elif op == "counters":
            answer = proxy.counters()
        else:
            answer = {"error": f"unknown op {op!r}"}
        print(json.dumps(answer), flush=True)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="lossy_proxy", description=__doc__.splitlines()[0])
    p.add_argument("--to", action="append", default=[], metavar="HOST:PORT",
                   help="the simulator port of one route (repeat for several)")
    p.add_argument("--control", action="store_true",
                   help="routes and cuts from JSON lines on stdin (LossyProxyProcess)")
    p.add_argument("--loss", type=float, default=0.0)
    p.add_argument("--delay-ms", type=float, nargs=2, default=(0.0, 0.0), metavar=("MIN", "MAX"))
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--reorder", action="store_true")
    args = p.parse_args(argv)
    if not args.to and not args.control:
        p.error("give --to HOST:PORT (one or more), or --control")
    proxy = LossyProxy(loss=args.loss, delay_min_ms=args.delay_ms[0],
                       delay_max_ms=args.delay_ms[1], seed=args.seed, reorder=args.reorder)
    ports = []
    for target in args.to:
        host, _, port = target.rpartition(":")
        ports.append(proxy.add_route(int(port), host or "127.0.0.1"))
    proxy.start()
    if args.control:  # it ends with its stdin (its parent's stop(), or its parent gone)
        _serve_control(proxy)
        proxy.stop()
        return 0
    done = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: done.set())
    signal.signal(signal.SIGINT, lambda *_: done.set())
    print(json.dumps({"listen_ports": ports}), flush=True)
    done.wait()
    proxy.stop()
    print(json.dumps(proxy.counters()["total"]), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
