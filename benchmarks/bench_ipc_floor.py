"""The lockstep floor of the stack's process layout: how fast it can tick with a given CPU per tick.

    python3 benchmarks/bench_ipc_floor.py [--vehicles 3] [--seconds 5] [--rounds 2]
                                          [--layouts n,1,2] [--work SIM_US/FW_US,...]

`formation fly` in lockstep is one simulator process and N firmware processes (or N vehicles in K
processes) on loopback UDP: per tick the simulator sends each vehicle one datagram of its state
(338 bytes in the default flight: LOCAL_POSITION_NED_COV, HIL_STATE_QUATERNION and the two
neighbours' NBR), waits in epoll for every answer (≈ 230 bytes: NBR, SERVO_OUTPUT_RAW,
HIL_ACTUATOR_CONTROLS), steps, and sends again. This bench flies that exchange with the same
sockets, sizes and waits, and no MAVLink, JSBSim or law at all: each side busy-waits a given CPU
time per vehicle per tick instead (`--work SIM_US/FW_US`). So it prints the real-time factor
(2 ms ticks flown per wall second, ×0.002) that the layout allows for that work, and the CPU
each side spent per vehicle and tick (the busy-wait plus the socket calls):
  0/0      the transport floor: sockets, wake-ups and the two scheduling hops of each tick;
  180/270  today's work: the simulator's and a firmware's CPU (utime + stime in /proc) per
           vehicle and tick in the default lockstep flight, 2026-12-18 (it flew at 2.17×, and
           this row gives 2.3×: the model is that close);
  15/30    a compiled tick's: JSBSim's own step (12.9 µs per aircraft-step, issue 11) and a
           whole firmware tick compiled (the compiled law alone costs 5–14 µs,
           benchmarks/bench_cold_tick.py).
A layout that misses ≥ 10× at 0/0 cannot reach it with any code; the rows between say what
per-vehicle budget each side must meet. Asserts nothing.
"""
from __future__ import annotations

import argparse
import os
import platform
import select
import socket
import subprocess
import sys
import time

TICK_S = 0.002
STATE_BYTES = 338
ANSWER_BYTES = 230
BYE = b"bye"
HELLO_TIMEOUT_S = 10.0
ANSWER_TIMEOUT_S = 2.0


def _spin_us(us: float) -> None:
    """Busy-wait `us` of wall time (the stand-in for a stage's CPU; 0: nothing)."""
    if us <= 0:
        return
    end = time.perf_counter_ns() + int(us * 1000)
    while time.perf_counter_ns() < end:
        pass


def firmware(sim_ports: list[int], work_us: float) -> None:
    """One firmware process hosting len(sim_ports) vehicles: answer each state after `work_us`."""
    socks = []
    for port in sim_ports:
        s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        s.bind(("127.0.0.1", 0))
        s.connect(("127.0.0.1", port))
        s.send(b"hello")
        socks.append(s)
    answer = bytes(ANSWER_BYTES)
    ep = select.epoll()
    by_fd = {}
    for s in socks:
        ep.register(s.fileno(), select.EPOLLIN)
        by_fd[s.fileno()] = s
    buf = bytearray(65536)
    live = len(socks)
    states = 0
    cpu0 = None
    while live:
        events = ep.poll(HELLO_TIMEOUT_S + ANSWER_TIMEOUT_S)
        if not events:
            return  # the simulator is gone: do not outlive it
        for fd, _ in events:
            s = by_fd[fd]
            n = s.recv_into(buf)
            if buf[:n] == BYE:
                ep.unregister(fd)
                live -= 1
                continue
            if cpu0 is None:
                cpu0 = time.process_time()
            _spin_us(work_us)
            s.send(answer)
            states += 1
    # what this process spent per state answered, start-up excluded (the parent's figure)
    print(f"{time.process_time() - (cpu0 or 0.0)} {states}", flush=True)


def _wait_hellos(ep, index: dict, socks: list) -> list:
    """Each vehicle socket's firmware address, from its first datagram."""
    peers = [None] * len(socks)
    deadline = time.monotonic() + HELLO_TIMEOUT_S
    while None in peers:
        if time.monotonic() > deadline:
            raise SystemExit(f"error: {peers.count(None)} firmware socket(s) did not say "
                             f"hello within {HELLO_TIMEOUT_S:g} s")
        for fd, _ in ep.poll(0.1):
            i = index[fd]
            _, peers[i] = socks[i].recvfrom(64)
    return peers


def _lockstep(ep, index: dict, socks: list, peers: list, seconds: float,
              sim_us: float) -> tuple[float, int]:
    """The simulator's side: send every state, take every answer (stepping each vehicle as its
    answer comes, as the simulator's early step does), again, for `seconds`; the real-time
    factor and the ticks flown."""
    n = len(socks)
    state = bytes(STATE_BYTES)
    buf = bytearray(65536)
    ticks = 0
    t0 = time.perf_counter()
    t_end = t0 + seconds
    while True:
        for i in range(n):
            socks[i].sendto(state, peers[i])
        answered = [False] * n
        left = n
        while left:
            events = ep.poll(ANSWER_TIMEOUT_S)
            if not events:
                raise SystemExit(f"error: no answer within {ANSWER_TIMEOUT_S:g} s")
            for fd, _ in events:
                i = index[fd]
                socks[i].recv_into(buf)
                if not answered[i]:
                    answered[i] = True
                    left -= 1
                    _spin_us(sim_us)
        ticks += 1
        now = time.perf_counter()
        if now >= t_end:
            return ticks * TICK_S / (now - t0), ticks


def fly(n: int, processes: int, seconds: float, sim_us: float,
        fw_us: float) -> tuple[float, float, float]:
    """N vehicles' lockstep exchange, their firmwares in `processes` processes, for `seconds`
    of wall time: the real-time factor, and the CPU per vehicle and tick (µs) of the simulator's
    side and of the firmwares'. Every process it starts is stopped."""
    socks = []
    for _ in range(n):
        s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        s.bind(("127.0.0.1", 0))
        s.setblocking(False)
        socks.append(s)
    ports = [s.getsockname()[1] for s in socks]
    groups = [ports[k::processes] for k in range(processes)]
    procs = [subprocess.Popen([sys.executable, __file__, "--firmware", ",".join(map(str, g)),
                               "--fw-us", str(fw_us)], stdout=subprocess.PIPE, text=True)
             for g in groups]
    try:
        ep = select.epoll()
        index = {s.fileno(): i for i, s in enumerate(socks)}
        for s in socks:
            ep.register(s.fileno(), select.EPOLLIN)
        peers = _wait_hellos(ep, index, socks)
        cpu0 = time.process_time()
        rtf, ticks = _lockstep(ep, index, socks, peers, seconds, sim_us)
        sim_cpu_us = (time.process_time() - cpu0) / (ticks * n) * 1e6
        for i in range(n):
            socks[i].sendto(BYE, peers[i])
        fw_cpu_s = fw_states = 0
        for p in procs:
            out, _ = p.communicate(timeout=5)
            cpu, states = out.split()
            fw_cpu_s += float(cpu)
            fw_states += int(states)
        return rtf, sim_cpu_us, fw_cpu_s / max(fw_states, 1) * 1e6
    finally:
        for p in procs:
            if p.poll() is None:
                p.kill()
                p.wait()
        for s in socks:
            s.close()


def _work(text: str) -> list[tuple[float, float]]:
    out = []
    for item in text.split(","):
        sim, sep, fw = item.partition("/")
        try:
            if not sep:
                raise ValueError
            out.append((float(sim), float(fw)))
        except ValueError:
            raise SystemExit(f"error: --work {item!r}: expected SIM_US/FW_US") from None
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--vehicles", type=int, default=3)
    ap.add_argument("--seconds", type=float, default=5.0, help="wall seconds per measurement")
    ap.add_argument("--rounds", type=int, default=2)
    ap.add_argument("--layouts", default="n,1,2",
                    help="firmware processes per measurement: n (one per vehicle) or a number")
    ap.add_argument("--work", default="0/0,180/270,15/30",
                    help="SIM_US/FW_US: CPU per vehicle and tick on each side")
    ap.add_argument("--firmware", help=argparse.SUPPRESS)  # the firmware role: its sim ports
    ap.add_argument("--fw-us", type=float, default=0.0, help=argparse.SUPPRESS)
    a = ap.parse_args()
    if a.firmware:
        firmware([int(p) for p in a.firmware.split(",")], a.fw_us)
        return
    if a.vehicles < 1 or a.seconds <= 0 or a.rounds < 1:
        raise SystemExit("error: --vehicles and --rounds must be ≥ 1 and --seconds > 0")
    layouts = []
    for item in a.layouts.split(","):
        k = a.vehicles if item == "n" else int(item) if item.isdigit() else 0
        if not 1 <= k <= a.vehicles:
            raise SystemExit(f"error: --layouts {item!r}: n or 1..{a.vehicles} processes")
        layouts.append(k)
    works = _work(a.work)
    print(f"# {platform.machine()}, {os.cpu_count()} cores, Python {platform.python_version()}, "
          f"load {os.getloadavg()[0]:.2f}; N = {a.vehicles}, {a.seconds:g} s per figure, "
          f"state {STATE_BYTES} B, answer {ANSWER_BYTES} B")
    print("work sim/fw (µs per vehicle-tick) | firmware processes | real-time factor per round "
          "| CPU per vehicle-tick, simulator / firmware side (µs, mean of the rounds)")
    for sim_us, fw_us in works:
        for k in layouts:
            runs = [fly(a.vehicles, k, a.seconds, sim_us, fw_us) for _ in range(a.rounds)]
            sim_cpu = sum(r[1] for r in runs) / len(runs)
            fw_cpu = sum(r[2] for r in runs) / len(runs)
            print(f"{sim_us:g}/{fw_us:g} | {k} | " + " / ".join(f"{r[0]:.2f}×" for r in runs)
                  + f" | {sim_cpu:.0f} / {fw_cpu:.0f}")
    print(f"# load {os.getloadavg()[0]:.2f} at the end")


if __name__ == "__main__":
    main()
