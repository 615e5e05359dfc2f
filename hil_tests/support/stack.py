"""Test-side helpers to fly the real stack: a GCS-like listener, a hand-started flight, tlog
reading.

`formation fly` (`tools.flight.fly.fly_scenario`) flies plain flights. Fault tests need to stand
between the processes, so `ManualFlight` starts `formation sim` and one `formation firmware` per
vehicle itself (optionally through a `LossyProxy`), with GCS outputs into `MavListener`s of the
test.

`MavListener` records raw datagrams with their arrival time in a thread (cheap, so it keeps up
with a lockstep flight) and parses them with pymavlink on demand. The flight's formation errors
are read from the neighbour messages (`DEBUG_FLOAT_ARRAY` "NBR": data[0..2] = e_m, data[13] =
topology, data[14] = valid; see mavlink_bridge/codec.py) that the simulator's router forwards
to its GCS output every tick.
"""
from __future__ import annotations

import json
import math
import socket
import threading
import time
from pathlib import Path

import numpy as np
from pymavlink.dialects.v20 import common as mavlink2

from hil_tests.support.processes import formation_cmd, wait_for, wait_paused

NBR = "NBR"
FORM = "FORM"


class MavListener:
    """A UDP endpoint on 127.0.0.1 (port 0) that records every datagram; parses on demand."""

    def __init__(self, sysid: int = 255, compid: int = 190):
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4 << 20)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.settimeout(0.05)
        self.port = self.sock.getsockname()[1]
        self.raw: list[tuple[float, bytes, tuple]] = []
        self._parsed: list[tuple[float, object]] = []
        self._n_parsed = 0
        self._mav = mavlink2.MAVLink(None)
        self._mav.robust_parsing = True
        self._enc = mavlink2.MAVLink(None, srcSystem=sysid, srcComponent=compid)
        self.peers: dict[int, tuple] = {}  # sysid -> the address it sends from
        self._stop = threading.Event()
        self._lock = threading.Lock()
        self._t = threading.Thread(target=self._run, daemon=True, name=f"listener-{self.port}")
        self._t.start()

    def _run(self):
        while not self._stop.is_set():
            try:
                data, addr = self.sock.recvfrom(65536)
            except socket.timeout:
                continue
            except OSError:
                return
            with self._lock:
                self.raw.append((time.monotonic(), data, addr))

    def parse(self) -> list[tuple[float, object]]:
        """Every decoded message so far: [(arrival monotonic s, pymavlink message)]."""
        with self._lock:
            new = self.raw[self._n_parsed:]
            self._n_parsed = len(self.raw)
        for t, data, addr in new:
            for m in self._mav.parse_buffer(data) or []:
                if m.get_type() == "BAD_DATA":
                    continue
                self.peers[m.get_srcSystem()] = addr
                self._parsed.append((t, m))
        return self._parsed

    def of(self, mtype: str, src: int | None = None, name: str | None = None) -> list:
        out = []
        for t, m in self.parse():
            if m.get_type() != mtype or (src is not None and m.get_srcSystem() != src):
                continue
            if name is not None and _name(m) != name:
                continue
            out.append((t, m))
        return out

    def send(self, msg, sysid: int, timeout_s: float = 10.0) -> None:
        """Send a message to the process whose system id is `sysid` (to where it sends from)."""
        wait_for(lambda: (self.parse() is not None and sysid in self.peers), timeout_s,
                 what=f"a message from system {sysid}")
        self.sock.sendto(bytes(msg.pack(self._enc)), self.peers[sysid])

    def send_signed(self, msg, sysid: int, key: bytes, timeout_s: float = 10.0) -> None:
        """Send `msg` MAVLink 2-signed with `key` (32 bytes), as a signing GCS would."""
        wait_for(lambda: (self.parse() is not None and sysid in self.peers), timeout_s,
                 what=f"a message from system {sysid}")
        enc = mavlink2.MAVLink(None, srcSystem=self._enc.srcSystem,
                               srcComponent=self._enc.srcComponent)
        enc.signing.secret_key = key
        enc.signing.sign_outgoing = True
        enc.signing.link_id = 1
        enc.signing.timestamp = int((time.time() - 1420070400) * 100_000)
        self.sock.sendto(bytes(msg.pack(enc)), self.peers[sysid])

    def close(self):
        self._stop.set()
        self._t.join(2.0)
        self.sock.close()


def _name(m) -> str:
    n = getattr(m, "name", "")
    if isinstance(n, bytes):
        n = n.decode(errors="replace")
    return n.rstrip("\x00")


class NbrSeries:
    """Per vehicle, the neighbour states seen: time_usec, e_m, topology, valid (numpy arrays)."""

    def __init__(self, messages, sysids):
        self.sysids = list(sysids)
        self.t_us: dict[int, np.ndarray] = {}
        self.e_m: dict[int, np.ndarray] = {}
        self.topology: dict[int, np.ndarray] = {}
        self.valid: dict[int, np.ndarray] = {}
        self.arrival: dict[int, np.ndarray] = {}
        rows: dict[int, dict[int, tuple]] = {s: {} for s in self.sysids}
        for t, m in messages:
            s = m.get_srcSystem()
            if s in rows and _name(m) == NBR:
                d = m.data
                rows[s][int(m.time_usec)] = (t, d[0], d[1], d[2], d[13], d[14])
        for s in self.sysids:
            keys = sorted(rows[s])
            arr = np.array([rows[s][k] for k in keys], dtype=np.float64).reshape(-1, 6)
            self.t_us[s] = np.array(keys, dtype=np.int64)
            self.arrival[s] = arr[:, 0]
            self.e_m[s] = arr[:, 1:4]
            self.topology[s] = arr[:, 4].astype(int)
            self.valid[s] = arr[:, 5] > 0.5

    def metrics(self, tick_us: int, transient_s: float, until_us: int | None = None) -> dict:
        """Table III metrics from the e_m stream (zero-order hold over ticks not seen)."""
        out = {}
        for s in self.sysids:
            t = self.t_us[s]
            e = self.e_m[s]
            if until_us is not None:
                keep = t <= until_us
                t, e = t[keep], e[keep]
            if len(t) == 0:
                out[str(s)] = None
                continue
            # Each sample holds until the next one (the last for one tick).
            dt = np.diff(np.append(t, t[-1] + tick_us)) * 1e-6
            iae = (np.abs(e) * dt[:, None]).sum(axis=0)
            steady = t * 1e-6 >= transient_s
            es = e[steady]
            out[str(s)] = {
                ax: {"iae": float(iae[k]),
                     "max_fluctuation": float(np.abs(es[:, k]).max()) if len(es) else math.nan,
                     "offset": float(abs(es[:, k].mean())) if len(es) else math.nan}
                for k, ax in enumerate("xyz")}
        return out


def worst(metrics: dict) -> dict[str, float]:
    """{metric: the largest value over vehicles and axes} (NaN counts as +inf: it fails bounds)."""
    out = {}
    for name in ("iae", "max_fluctuation", "offset"):
        vals = []
        for per_uav in metrics.values():
            if per_uav is None:
                vals.append(math.inf)
                continue
            for per_axis in per_uav.values():
                v = per_axis[name]
                vals.append(math.inf if v is None or not math.isfinite(v) else float(v))
        out[name] = max(vals) if vals else math.inf
    return out


def write_scenario(scenario, path: Path) -> Path:
    from tools.flight.scenario_toml import write_scenario_toml

    return write_scenario_toml(scenario, path)


class ManualFlight:
    """`formation sim` plus one `formation firmware` per vehicle, started by the test.

    The simulator gets a GCS output into `self.gcs` (it forwards every vehicle's neighbour and
    telemetry messages there); each firmware gets its own GCS output into `self.fw_gcs[sysid]`
    (heartbeats, STATUSTEXT, PARAM_VALUE, COMMAND_ACK, FORM telemetry). With `proxy`, each
    firmware's simulator link goes through a route of that LossyProxy.
    """

    def __init__(self, procs, folder: Path, scenario, *, lockstep: bool = True, proxy=None,
                 sim_args: tuple[str, ...] = (), fw_args: dict | None = None):
        self.procs = procs
        self.folder = Path(folder)
        self.folder.mkdir(parents=True, exist_ok=True)
        self.scenario = scenario
        self.sysids = [v.sysid for v in scenario.vehicles]
        self.lockstep = lockstep
        self.proxy = proxy
        self.sim_args = tuple(sim_args)
        self.fw_args = fw_args or {}
        self.scenario_path = write_scenario(scenario, self.folder / "scenario.toml")
        self.gcs = MavListener()
        self.fw_gcs = {s: MavListener() for s in self.sysids}
        self.sim = None
        self.fw: dict[int, object] = {}
        self.sim_ports: dict[int, int] = {}
        self.fw_ports: dict[int, int] = {}

    def start_sim(self, timeout_s: float = 60.0):
        ports_file = self.folder / "ports.json"
        self.truth_path = self.folder / "truth.npz"
        self.summary_path = self.folder / "sim-summary.json"
        self.tlog_dir = self.folder  # the layout of a `formation fly` run folder
        args = formation_cmd("sim", "--scenario", str(self.scenario_path),
                             "--lockstep" if self.lockstep else "--realtime",
                             "--base-port", "0", "--ports-file", str(ports_file),
                             "--gcs", f"udpout:127.0.0.1:{self.gcs.port}",
                             "--truth", str(self.truth_path), "--summary", str(self.summary_path),
                             "--tlog-dir", str(self.tlog_dir), *self.sim_args)
        self.sim = self.procs.start(args, name="sim")

        def ready():
            if self.sim.poll() is not None:
                raise AssertionError("formation sim exited before binding:\n" + self.sim.describe())
            try:
                return json.loads(ports_file.read_text())
            except (OSError, ValueError):
                return None

        doc = wait_for(ready, timeout_s, what="the simulator's ports file")
        self.sim_ports = {int(k): int(v) for k, v in doc["vehicles"].items()}
        return self.sim

    def start_firmware(self, sysid: int):
        port = self.sim_ports[sysid]
        if self.proxy is not None:
            if sysid not in self.fw_ports:
                self.fw_ports[sysid] = self.proxy.add_route(port)
            port = self.fw_ports[sysid]
        args = formation_cmd("firmware", "--sysid", str(sysid), "--scenario",
                             str(self.scenario_path), "--sim", f"udpout:127.0.0.1:{port}",
                             "--gcs", f"udpout:127.0.0.1:{self.fw_gcs[sysid].port}",
                             "--lockstep" if self.lockstep else "--realtime",
                             "--report", str(self.folder / f"firmware-{sysid}.json"),
                             *self.fw_args.get(sysid, ()))
        self.fw[sysid] = self.procs.start(args, name=f"fw{sysid}")
        return self.fw[sysid]

    def start(self):
        self.start_sim()
        for s in self.sysids:
            self.start_firmware(s)
        return self

    def wait_sim(self, timeout_s: float) -> int:
        rc = self.sim.wait(timeout_s)
        if rc is None:
            raise AssertionError(f"formation sim still running after {timeout_s:g} s:\n"
                                 + self.describe())
        return rc

    def wait_sim_paused(self, t_s: float, timeout_s: float = 120.0) -> None:
        """Until the simulator has stopped itself at flight time `t_s` (sim_args `--pause-at`)."""
        wait_paused(self.sim, t_s, timeout_s)

    def wait_rows_before(self, t_s: float, sysids, timeout_s: float = 10.0) -> None:
        """Until the GCS has each of `sysids`' NBR row of the tick before flight time `t_s`, as
        its last: what a simulator paused at `t_s` forwarded before it stopped."""
        t_us = int(round(t_s * 1e6)) - self.scenario.scenario.tick_us
        wait_for(lambda: all(self.nbr().t_us[s][-1] == t_us for s in sysids), timeout_s,
                 what=f"the rows of UAVs {list(sysids)} at t = {t_us / 1e6:.3f} s at the GCS")

    def stop_firmwares(self, grace_s: float = 5.0) -> dict[int, tuple]:
        return {s: p.stop(grace_s) for s, p in self.fw.items()}

    def stop_sim(self, grace_s: float = 15.0) -> tuple[int | None, str]:
        """SIGINT the simulator and give it time to close its tlogs and write its ground truth
        (tens of MB; seconds on a loaded machine) before the next signal; (exit status, how)."""
        return self.sim.stop(grace_s)

    def truth(self) -> dict:
        """The simulator's ground truth: time_usec[T], state[T, N, F], fields, sysids."""
        with np.load(self.truth_path) as z:
            return {k: z[k] for k in z.files}

    def summary(self) -> dict:
        return json.loads(self.summary_path.read_text())

    def report(self, sysid: int) -> dict:
        """The firmware's --report JSON (written when it stops)."""
        return json.loads((self.folder / f"firmware-{sysid}.json").read_text())[str(sysid)]

    def metrics(self) -> dict:
        """Table III of the flight from the recordings, as `formation fly` computes them."""
        from tools.flight.fly import analyse_run

        doc = analyse_run(self.folder, plots=False)
        return doc[self.scenario.controller.kind]

    def nbr(self) -> NbrSeries:
        return NbrSeries(self.gcs.of("DEBUG_FLOAT_ARRAY"), self.sysids)

    def form_time_s(self, sysid: int) -> float:
        """The flight time of vehicle `sysid`'s newest FORM telemetry on its own GCS link (a few
        per second: cheap to poll); -1 before the first."""
        form = self.fw_gcs[sysid].of("DEBUG_FLOAT_ARRAY", sysid, name="FORM")
        return form[-1][1].time_usec * 1e-6 if form else -1.0

    def describe(self) -> str:
        parts = [self.sim.describe()] if self.sim else []
        parts += [p.describe() for p in self.fw.values()]
        return "\n".join(parts)

    def close(self):
        for lst in [self.gcs, *self.fw_gcs.values()]:
            lst.close()


def read_tlog_messages(path: Path) -> list[tuple[int, object]]:
    """[(tlog timestamp µs, pymavlink message)] of a .tlog, read with pymavlink's own parser."""
    data = Path(path).read_bytes()
    mav = mavlink2.MAVLink(None)
    mav.robust_parsing = True
    out = []
    # A tlog is (8-byte big-endian µs timestamp, one MAVLink packet) repeated.
    i, n = 0, len(data)
    while i + 8 < n:
        ts = int.from_bytes(data[i:i + 8], "big")
        i += 8
        if data[i] == 0xFD:
            plen = data[i + 1]
            flen = 10 + plen + 2 + (13 if data[i + 2] & 1 else 0)
        elif data[i] == 0xFE:
            flen = 6 + data[i + 1] + 2
        else:
            raise ValueError(f"{path}: no MAVLink frame at offset {i}")
        frame = data[i:i + flen]
        i += flen
        for m in mav.parse_buffer(frame) or []:
            if m.get_type() != "BAD_DATA":
                out.append((ts, m))
    return out
