"""What a lockstep firmware's wait for its state costs: an epoll wait then a read, against a read
that blocks by itself (a blocking socket whose SO_RCVTIMEO stands in for the timer).

    python3 benchmarks/bench_socket_wait.py [--round-trips 20000] [--rounds 2]

Two processes on loopback UDP play the lockstep exchange with the flight's sizes and nothing else:
the parent (the simulator) sends a 338-byte state and waits for the 230-byte answer; the child
(the firmware) waits for the state one way or the other and answers at once. Prints, per way and
round (the two ways alternate), the child's CPU per round trip (user + system, `getrusage`) and
the wall time per round trip. Asserts nothing.
"""
from __future__ import annotations

import argparse
import os
import resource
import select
import socket
import struct
import sys
import time

STATE_BYTES = 338
ANSWER_BYTES = 230
RCVTIMEO_US = 1000  # the blocking read's timeout: wakes an idle firmware once a millisecond
GIVE_UP_S = 5.0  # either side: no datagram for this long, the other side is gone


def _answer(port: int, way: str, n: int, out_fd: int) -> None:
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    s.connect(("127.0.0.1", port))
    s.send(b"hello")
    buf, answer = bytearray(2048), bytes(ANSWER_BYTES)
    if way == "epoll":
        s.setblocking(False)
        ep = select.epoll()
        ep.register(s.fileno(), select.EPOLLIN)
    else:
        s.setblocking(True)
        s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVTIMEO, struct.pack("ll", 0, RCVTIMEO_US))
    r0 = resource.getrusage(resource.RUSAGE_SELF)
    quiet_max = int(GIVE_UP_S * 1e6 / RCVTIMEO_US)
    for _ in range(n):
        if way == "epoll":
            if not ep.poll(GIVE_UP_S):
                return  # the simulator side is gone
            s.recv_into(buf)
        else:
            for _quiet in range(quiet_max):
                try:
                    s.recv_into(buf)
                    break
                except BlockingIOError:  # the timeout: a timer tick would run here
                    pass
            else:
                return  # the simulator side is gone
        s.send(answer)
    r1 = resource.getrusage(resource.RUSAGE_SELF)
    cpu_s = r1.ru_utime - r0.ru_utime + r1.ru_stime - r0.ru_stime
    os.write(out_fd, f"{cpu_s}\n".encode())


def one_round(way: str, n: int) -> tuple[float, float]:
    """(the answering side's CPU µs, wall µs) per round trip."""
    sim = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sim.bind(("127.0.0.1", 0))
    port = sim.getsockname()[1]
    r, w = os.pipe()
    pid = os.fork()
    if pid == 0:
        try:
            sim.close()
            _answer(port, way, n, w)
        finally:
            os._exit(0)
    os.close(w)
    try:
        buf = bytearray(2048)
        sim.settimeout(GIVE_UP_S)
        _, peer = sim.recvfrom_into(buf)
        sim.connect(peer)
        state = bytes(STATE_BYTES)
        t0 = time.perf_counter()
        for _ in range(n):
            sim.send(state)
            sim.recv_into(buf)
        wall_s = time.perf_counter() - t0
        _, status = os.waitpid(pid, 0)
        pid = 0
        cpu_s = float(os.read(r, 64).decode())
    finally:
        if pid:  # the exchange failed: the answering side is not left behind
            os.kill(pid, 9)
            os.waitpid(pid, 0)
        os.close(r)
        sim.close()
    return cpu_s / n * 1e6, wall_s / n * 1e6


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--round-trips", type=int, default=20000)
    ap.add_argument("--rounds", type=int, default=2)
    a = ap.parse_args()
    if a.round_trips < 1 or a.rounds < 1:
        print("bench_socket_wait.py: --round-trips and --rounds must be ≥ 1", file=sys.stderr)
        sys.exit(2)
    print(f"load {os.getloadavg()[0]:.2f}; {a.round_trips} round trips per figure")
    for k in range(1, a.rounds + 1):
        for way in ("epoll", "blocking read"):
            cpu_us, wall_us = one_round(way, a.round_trips)
            print(f"round {k}, {way:>13}: answering side {cpu_us:5.1f} µs of CPU, "
                  f"{wall_us:5.1f} µs of wall per round trip")


if __name__ == "__main__":
    main()
