"""The lossy proxy on its own, over real loopback sockets: loss share, seeding, delay, order,
cuts."""
from __future__ import annotations

import json
import math
import os
import socket
import struct
import threading
import time

import pytest

from hil_tests.support.lossy_proxy import DOWN, UP, LossyProxy, LossyProxyProcess


def _udp() -> socket.socket:
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    return s


def _pair():
    """A simulator-side and a firmware-side socket, each received by a Sink."""
    return Sink(_udp()), Sink(_udp())


class Sink:
    """Receives on a socket in a thread (so its buffer never overflows), with arrival times."""

    def __init__(self, sock: socket.socket):
        self.sock = sock
        self.got: list[tuple[bytes, float]] = []
        self.last_addr = None  # whom the last datagram came from (a proxy's upstream socket)
        self._stop = threading.Event()
        sock.settimeout(0.05)
        self._t = threading.Thread(target=self._run, daemon=True)
        self._t.start()

    def _run(self):
        while not self._stop.is_set():
            try:
                data, addr = self.sock.recvfrom(65536)
            except socket.timeout:
                continue
            except OSError:
                return
            self.last_addr = addr
            self.got.append((data, time.monotonic()))

    def take(self, quiet_s: float = 0.3, deadline_s: float = 20.0,
             expect: int | None = None) -> list[bytes]:
        """Wait until `expect` datagrams arrived (when given) and then nothing new for `quiet_s`;
        return and forget what arrived. Waiting for the count first matters on a loaded machine,
        where the proxy's thread can pause for longer than `quiet_s`."""
        end = time.monotonic() + deadline_s
        while expect is not None and len(self.got) < expect and time.monotonic() < end:
            time.sleep(0.01)
        n = -1
        while time.monotonic() < end and n != len(self.got):
            n = len(self.got)
            time.sleep(quiet_s)
        out, self.got = self.got, []
        return [d for d, _ in out]

    def close(self):
        self._stop.set()
        self._t.join(2.0)
        self.sock.close()


def _send_numbered(sock, addr, n, pace_every=20):
    for k in range(n):
        sock.sendto(struct.pack("<Id", k, time.monotonic()), addr)
        if k % pace_every == pace_every - 1:
            time.sleep(0.001)  # keep the socket buffers far from full: loss must be the proxy's


def _port(sink: Sink) -> int:
    return sink.sock.getsockname()[1]


@pytest.mark.timeout(60)
def test_clean_proxy_forwards_every_datagram_both_ways_in_order():
    sim, fw = _pair()
    try:
        with LossyProxy() as proxy:
            port = proxy.add_route(_port(sim))
            _send_numbered(fw.sock, ("127.0.0.1", port), 1000)
            up = sim.take(expect=1000)
            assert [struct.unpack("<Id", d)[0] for d in up] == list(range(1000))
            # The simulator answers the address it heard from (the proxy's upstream socket).
            upstream = proxy.routes[0].upstream.getsockname()
            _send_numbered(sim.sock, upstream, 500)
            down = fw.take(expect=500)
            assert [struct.unpack("<Id", d)[0] for d in down] == list(range(500))
            c = proxy.counters()["total"]
    finally:
        sim.close()
        fw.close()
    assert c[UP]["dropped"] == 0 and c[DOWN]["dropped"] == 0
    assert c[UP]["forwarded"] == 1000 and c[DOWN]["forwarded"] == 500


def _dropped_ids(seed: int, loss: float, n: int) -> tuple[set[int], dict]:
    sim, fw = _pair()
    try:
        with LossyProxy(loss=loss, seed=seed) as proxy:
            port = proxy.add_route(_port(sim))
            _send_numbered(fw.sock, ("127.0.0.1", port), n)
            # Let the proxy decide every datagram first, then wait for all it forwarded.
            end = time.monotonic() + 20.0
            while time.monotonic() < end:
                counters = proxy.counters()["total"][UP]
                if counters["forwarded"] + counters["dropped"] >= n:
                    break
                time.sleep(0.01)
            got = {struct.unpack("<Id", d)[0] for d in sim.take(expect=counters["forwarded"])}
            counters = proxy.counters()["total"][UP]
    finally:
        sim.close()
        fw.close()
    return set(range(n)) - got, counters


@pytest.mark.timeout(60)
@pytest.mark.parametrize("loss", [0.01, 0.05, 0.20])
def test_drops_the_given_share_reproducibly_for_a_seed(loss):
    n = 3000
    dropped, counters = _dropped_ids(seed=3, loss=loss, n=n)
    # Binomial: the share lies within 4.5 standard deviations of `loss` (fails ~1 in 10^5 seeds;
    # the seed is fixed, so this is a check of the mechanism, not a flaky draw).
    sd = math.sqrt(loss * (1 - loss) / n)
    assert abs(len(dropped) / n - loss) < 4.5 * sd + 1e-9, (len(dropped), n)
    assert counters["dropped"] == len(dropped)
    assert counters["forwarded"] == n - len(dropped)
    again, _ = _dropped_ids(seed=3, loss=loss, n=n)
    assert again == dropped, "same seed, same traffic: the same datagrams must be dropped"
    other, _ = _dropped_ids(seed=4, loss=loss, n=n)
    assert other != dropped


@pytest.mark.timeout(60)
def test_delay_lies_in_the_given_range_and_keeps_order():
    sim, fw = _pair()
    try:
        with LossyProxy(delay_min_ms=5.0, delay_max_ms=20.0, seed=1) as proxy:
            port = proxy.add_route(_port(sim))
            for k in range(200):
                fw.sock.sendto(struct.pack("<Id", k, time.monotonic()), ("127.0.0.1", port))
                time.sleep(0.002)
            deadline = time.monotonic() + 5
            while len(sim.got) < 200 and time.monotonic() < deadline:
                time.sleep(0.02)
            arrivals = list(sim.got)
            c = proxy.counters()["total"][UP]
    finally:
        sim.close()
        fw.close()
    order = [struct.unpack("<Id", d)[0] for d, _ in arrivals]
    delays_ms = [(t - struct.unpack("<Id", d)[1]) * 1e3 for d, t in arrivals]
    assert order == list(range(200)), "without reorder=True a direction stays in order"
    # The delays the proxy scheduled are exact; in order, a datagram may also wait behind an
    # earlier one that drew a longer delay, which still keeps it within the 20 ms maximum.
    assert 5.0 <= c["delay_ms_min"] and c["delay_ms_max"] <= 20.0
    mean_ms = c["delay_ms_sum"] / c["forwarded"]
    assert 8.0 < mean_ms < 20.0, "delays must spread over the range, not sit at one end"
    # On the wire: never early. Late only by the scheduling slack of a loaded 2-core machine, so
    # the upper check is loose (it catches a proxy that waits far too long, not jitter).
    assert min(delays_ms) >= 5.0
    assert sorted(delays_ms)[len(delays_ms) // 2] < 20.0 + 20.0


@pytest.mark.timeout(60)
def test_reorder_lets_delays_reorder_datagrams():
    sim, fw = _pair()
    try:
        with LossyProxy(delay_min_ms=0.0, delay_max_ms=20.0, seed=1, reorder=True) as proxy:
            port = proxy.add_route(_port(sim))
            _send_numbered(fw.sock, ("127.0.0.1", port), 200)
            order = [struct.unpack("<Id", d)[0] for d in sim.take()]
    finally:
        sim.close()
        fw.close()
    assert sorted(order) == list(range(200))
    assert order != list(range(200))


@pytest.mark.timeout(60)
def test_block_cuts_one_direction_until_restored():
    sim, fw = _pair()
    try:
        with LossyProxy() as proxy:
            port = proxy.add_route(_port(sim))
            fw.sock.sendto(b"hello", ("127.0.0.1", port))
            assert sim.take() == [b"hello"]
            upstream = proxy.routes[0].upstream.getsockname()
            proxy.block(DOWN)
            for _ in range(20):
                sim.sock.sendto(b"state", upstream)
            fw.sock.sendto(b"still-up", ("127.0.0.1", port))
            assert fw.take() == []
            assert sim.take() == [b"still-up"], "blocking DOWN leaves UP open"
            t_restore = proxy.block(DOWN, on=False)
            sim.sock.sendto(b"back", upstream)
            assert fw.take() == [b"back"]
            assert proxy.last_forwarded_at(DOWN)[0] >= t_restore
            assert proxy.counters()["total"][DOWN]["dropped"] == 20
    finally:
        sim.close()
        fw.close()


@pytest.mark.timeout(60)
def test_block_of_one_route_leaves_the_others_open():
    sims, fws = zip(*(_pair() for _ in range(2)))
    try:
        with LossyProxy() as proxy:
            ports = [proxy.add_route(_port(s)) for s in sims]
            for fw, port, sim in zip(fws, ports, sims):
                fw.sock.sendto(b"hello", ("127.0.0.1", port))
                assert sim.take() == [b"hello"]
            ups = [r.upstream.getsockname() for r in proxy.routes]
            proxy.block(DOWN, route=1)
            for sim, up in zip(sims, ups):
                sim.sock.sendto(b"state", up)
            assert fws[0].take() == [b"state"], "route 0 is not cut"
            assert fws[1].take() == [], "route 1's DOWN is cut"
            fws[1].sock.sendto(b"still-up", ("127.0.0.1", ports[1]))
            assert sims[1].take() == [b"still-up"], "cutting DOWN leaves UP open"
            proxy.block(DOWN, on=False, route=1)
            sims[1].sock.sendto(b"back", ups[1])
            assert fws[1].take() == [b"back"]
            routes = proxy.counters()["routes"]
            assert routes[1][DOWN]["dropped"] == 1 and routes[0][DOWN]["dropped"] == 0
    finally:
        for s in (*sims, *fws):
            s.close()


@pytest.mark.timeout(60)
def test_the_proxy_in_a_process_of_its_own_forwards_cuts_one_route_and_ends_with_stop():
    """LossyProxyProcess: the same routes and cuts, served by a process of its own (a stall of
    the test's process is then no stall of the links); stop() leaves no process."""
    sims, fws = zip(*(_pair() for _ in range(2)))
    proxy = LossyProxyProcess()
    try:
        with proxy:
            pid = proxy._proc.pid
            ports = [proxy.add_route(_port(s)) for s in sims]
            assert proxy.listen_ports == ports
            ups = []
            for fw, port, sim in zip(fws, ports, sims):
                fw.sock.sendto(b"hello", ("127.0.0.1", port))
                assert sim.take() == [b"hello"]
                ups.append(sim.last_addr)
            t_cut = proxy.block(DOWN, route=1)
            assert abs(t_cut - time.monotonic()) < 5.0  # CLOCK_MONOTONIC: one per machine
            for sim, up in zip(sims, ups):
                sim.sock.sendto(b"state", up)
            assert fws[0].take() == [b"state"], "route 0 is not cut"
            assert fws[1].take() == [], "route 1's DOWN is cut"
            routes = proxy.counters()["routes"]
            assert routes[1][DOWN]["dropped"] == 1 and routes[0][DOWN]["forwarded"] == 1
            assert routes[0][UP]["forwarded"] == routes[1][UP]["forwarded"] == 1
    finally:
        for s in (*sims, *fws):
            s.close()
    assert proxy._proc is None
    with pytest.raises(ProcessLookupError):
        os.kill(pid, 0)  # ended and reaped


def test_bad_settings_are_refused():
    with pytest.raises(ValueError):
        LossyProxy(loss=1.5)
    with pytest.raises(ValueError):
        LossyProxy(delay_min_ms=10, delay_max_ms=5)


@pytest.mark.timeout(60)
def test_proxy_runs_as_a_process(procs):
    import sys

    sim, fw = _pair()
    try:
        p = procs.start([sys.executable, "-m", "hil_tests.support.lossy_proxy", "--to",
                         f"127.0.0.1:{_port(sim)}", "--loss", "0", "--seed", "1"], name="proxy")
        deadline = time.monotonic() + 20
        while not p.stdout().strip() and time.monotonic() < deadline:
            time.sleep(0.05)
        port = json.loads(p.stdout().splitlines()[0])["listen_ports"][0]
        fw.sock.sendto(b"through", ("127.0.0.1", port))
        assert sim.take() == [b"through"]
        rc, how = p.stop()
    finally:
        sim.close()
        fw.close()
    assert how == "sigint" and rc == 0
    assert json.loads(p.stdout().splitlines()[-1])["up"]["forwarded"] == 1
