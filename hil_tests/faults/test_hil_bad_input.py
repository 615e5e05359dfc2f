"""Bad input: fuzzed MAVLink at a running flight, refused parameter sets and commands, unsigned
messages on a signed link, and malformed scenario files and corrupt logs for every `formation`
subcommand.

Expectations:
- fuzz: no process crashes, every rejected datagram shows up in a counter, the flight's metrics
  stay within the clean flight's bounds (the same bounds as `flights/test_hil_flights.py`);
- a GCS's bad requests get the answer a GCS expects: PARAM_SET out of range or of the wrong type
  → PARAM_VALUE with the old value; COMMAND_LONG with an unknown id → COMMAND_ACK UNSUPPORTED;
  refused (e.g. a bad controller index) → COMMAND_ACK DENIED; each counted;
- a bad file → one line on stderr naming it, a non-zero exit, no traceback, nothing left
  running; a malformed scenario, to every subcommand that takes one (by option or
  positionally) → exit 2.
"""
from __future__ import annotations

import io
import json
import os
import random
import struct
import time
import tomllib
from contextlib import redirect_stderr, redirect_stdout
from pathlib import Path

import pytest

from hil_tests.support.processes import REPO_ROOT, run_formation

PAPER_B = REPO_ROOT / "scenarios" / "paper-b.toml"


# ------------------------------------------------------------------------------------------
# Malformed scenario files and corrupt logs, for every subcommand
# ------------------------------------------------------------------------------------------

def _dump(doc: dict) -> str:
    from tools.flight.scenario_toml import dumps

    return dumps(doc)


def _bad_scenarios(folder: Path) -> dict[str, Path]:
    """One file per kind of malformation, each a small edit of paper-b.toml."""
    base = tomllib.loads(PAPER_B.read_text())
    out: dict[str, Path] = {}

    def write(name: str, text: str | bytes) -> None:
        p = folder / f"bad-{name}.toml"
        if isinstance(text, bytes):
            p.write_bytes(text)
        else:
            p.write_text(text)
        out[name] = p

    def edited(section: str, key: str, value) -> str:
        doc = json.loads(json.dumps(base))
        doc[section][key] = value
        return _dump(doc)

    write("not_toml", "[scenario\nname = 'x'\n")
    write("empty", "")
    write("binary", bytes(random.Random(1).getrandbits(8) for _ in range(400)) + b"\xff\xfe")
    write("wrong_type", edited("controller", "k1", "ninety"))
    write("out_of_range", edited("esn", "reservoir", 0))
    write("unknown_field", edited("controller", "k9", 1.0))
    write("bad_choice", edited("scenario", "backend", "xplane"))
    doc = json.loads(json.dumps(base))
    del doc["graph"]
    write("missing_section", _dump(doc))
    doc = json.loads(json.dumps(base))
    doc["vehicle"] = doc["vehicle"][:1] + doc["vehicle"][:1]  # two vehicles, one system id
    write("duplicate_sysid", _dump(doc))
    write("nan_gain", _dump(base).replace("k1 = ", "k1 = nan #", 1))
    out["no_such_file"] = folder / "does-not-exist.toml"
    return out


def _tlog_bytes(n: int = 200) -> bytes:
    """A well-formed .tlog (8-byte big-endian µs timestamp, then the raw MAVLink 2 packet)."""
    from hil_tests.support import mavfuzz

    rng = random.Random(11)
    frames = []
    for k in range(n):
        frames.append(mavfuzz.valid_frames(rng, sysid=1)[k % 9])
    return b"".join(struct.pack(">Q", 1_700_000_000_000_000 + 2000 * k) + f
                    for k, f in enumerate(frames))


def _bad_logs(folder: Path) -> dict[str, Path]:
    good = _tlog_bytes()
    out = {}

    def write(name: str, data: bytes) -> None:
        p = folder / f"bad-{name}.tlog"
        p.write_bytes(data)
        out[name] = p

    write("empty", b"")
    write("random_bytes", bytes(random.Random(2).getrandbits(8) for _ in range(5000)))
    write("text", b"this is not a telemetry log\n" * 20)
    write("truncated", good[: len(good) // 2 + 7])
    middle = bytearray(good)
    for i in range(len(middle) // 2, len(middle) // 2 + 64):
        middle[i] ^= 0x5A
    write("corrupt_middle", bytes(middle))
    out["no_such_file"] = folder / "does-not-exist.tlog"
    return out


def _bad_run_folders(folder: Path) -> dict[str, Path]:
    out = {}
    empty = folder / "run-empty"
    empty.mkdir()
    out["empty_folder"] = empty
    garbage = folder / "run-garbage"
    garbage.mkdir()
    (garbage / "metrics.json").write_text("{not json")
    (garbage / "scenario.json").write_text("[1, 2")
    out["corrupt_json"] = garbage
    wrong = folder / "run-wrong-shape"
    wrong.mkdir()
    (wrong / "metrics.json").write_text(json.dumps([1, 2, 3]))
    (wrong / "scenario.json").write_text(json.dumps({"scenario": 5}))
    out["wrong_shape"] = wrong
    axes = folder / "run-missing-axes"  # Table III needs x, y and z of every UAV
    axes.mkdir()
    (axes / "metrics.json").write_text(json.dumps({"proposed": {"1": {"x": {"iae": 1.0}}}}))
    (axes / "scenario.json").write_text("{}")
    out["missing_axes"] = axes
    shape = folder / "run-bad-shape-error"  # the formation's shape error is not numbers
    shape.mkdir()
    (shape / "metrics.json").write_text(json.dumps(
        {"proposed": {"1": {a: {"iae": 1.0, "max_fluctuation": 1.0, "offset": 0.5}
                            for a in "xyz"}},
         "_shape": {"proposed": {"max_m": "lots", "final_m": 1.0}}}))
    (shape / "scenario.json").write_text("{}")
    out["bad_shape_error"] = shape
    out["no_such_folder"] = folder / "no-such-run"
    return out


def _bad_campaign_dirs(folder: Path) -> dict[str, Path]:
    out = {}
    d = folder / "camp-garbage"
    d.mkdir()
    (d / "results.jsonl").write_bytes(b'{"run_id": 1, "metr\n\x00\xff garbage\n')
    (d / "campaign.toml").write_text("[[[")
    out["corrupt_results"] = d
    e = folder / "camp-empty"
    e.mkdir()
    out["empty_folder"] = e
    out["no_such_folder"] = folder / "no-such-campaign"
    return out


def _bad_campaign_specs(folder: Path, bad_scenario: Path) -> dict[str, Path]:
    out = {}
    p = folder / "spec-not-toml.toml"
    p.write_text("[campaign\n")
    out["not_toml"] = p
    q = folder / "spec-bad-scenario.toml"
    q.write_text(f'[campaign]\nname = "x"\nscenario = "{bad_scenario}"\n')
    out["bad_scenario"] = q
    out["no_such_file"] = folder / "no-such-spec.toml"
    return out


def _subparser(name: str):
    """The argparse subparser of `formation NAME`, or None when that subcommand is not there."""
    from tools import cli

    parser = cli.build_parser()
    for action in parser._actions:  # argparse keeps subparsers here; no public accessor
        if hasattr(action, "choices") and isinstance(action.choices, dict):
            return action.choices.get(name)
    return None


def _has_option(sub, option: str) -> bool:
    return any(option in a.option_strings for a in sub._actions)


def _scenario_action(sub):
    """The argparse action through which a subcommand takes a scenario (`--scenario FILE` or a
    positional SCENARIO), or None when it takes none."""
    return next((a for a in sub._actions if a.dest == "scenario"), None)


# What each subcommand that takes a scenario is given besides it: what it needs to get as far as
# loading the scenario ("{log}": a well-formed .tlog). A new subcommand that takes a scenario and
# is not here fails the test, so none escapes the malformed files.
_SCENARIO_ARGS: dict[str, list[str]] = {
    "fly": ["--no-progress"],
    "sim": ["--base-port", "0"],
    "firmware": ["--sysid", "1", "--sim", "udpout:127.0.0.1:9"],
    "replay": ["{log}", "--no-progress"],
    "timing": ["--seconds", "1", "--no-progress"],
    "reproduce": ["--no-plots", "--no-progress", "--out", "{tmp}/o"],
}


def _scenario_argvs(command: str, tmp: Path) -> list[tuple[str, list[str], Path]]:
    """(label, argv, bad file) for every malformed scenario file, given the way `command` takes
    a scenario (by option or positionally); [] when it takes none."""
    sub = _subparser(command)
    action = _scenario_action(sub)
    if action is None:
        return []
    assert command in _SCENARIO_ARGS, (
        f"`formation {command}` takes a scenario: add its arguments to _SCENARIO_ARGS")
    log = tmp / "good.tlog"
    log.write_bytes(_tlog_bytes())
    extra = [a.format(log=log, tmp=tmp) for a in _SCENARIO_ARGS[command]]
    out = []
    for label, path in _bad_scenarios(tmp).items():
        if action.option_strings:
            argv = [command, *extra, action.option_strings[-1], str(path)]
        else:
            argv = [command, str(path), *extra]
        out.append((f"scenario {label}", argv, path))
    return out


def _bad_argvs(command: str, tmp: Path) -> list[tuple[str, list[str], Path | None]]:
    """(label, argv, bad scenario file or None) for each malformed file `command` reads: every
    malformed scenario (if it takes one) first, then its other inputs."""
    cases = _scenario_argvs(command, tmp)
    if command in ("fly", "sim", "firmware", "reproduce"):
        return cases  # a scenario is the only file they read
    if command == "timing":
        blocker = tmp / "a-file"  # a file where --json's folder would be
        blocker.write_text("")
        return cases + [
            ("zero_vehicles", ["timing", "--vehicles", "0", "--seconds", "1"], None),
            ("negative_seconds", ["timing", "--seconds", "-1"], None),
            ("zero_reservoir", ["timing", "--reservoir", "0", "--seconds", "1"], None),
            ("unwritable_json", ["timing", "--seconds", "1", "--json",
                                 str(blocker / "timing.json")], None)]
    if command == "replay":
        return cases + [(k, ["replay", str(p), "--no-progress"], None)
                        for k, p in _bad_logs(tmp).items()]
    if command == "report":
        return [(k, ["report", str(p)], None) for k, p in _bad_run_folders(tmp).items()]
    if command == "compare":
        runs = _bad_run_folders(tmp)
        return [(k, ["compare", str(p), str(p)], None) for k, p in runs.items()]
    if command == "campaign":
        return [(k, ["campaign", str(p), "--dry-run", "--no-progress", "--out", str(tmp / "c")],
                 None)
                for k, p in _bad_campaign_specs(tmp, _bad_scenarios(tmp)["out_of_range"]).items()]
    if command == "campaign-report":
        return [(k, ["campaign-report", str(p), "--no-plots"], None)
                for k, p in _bad_campaign_dirs(tmp).items()]
    raise AssertionError(f"no bad-input cases for `formation {command}`: add them here")


def _running_with(marker: str) -> list[str]:
    """Processes (other than this one) whose environment holds `marker`: what a command started
    and left running (a child inherits the environment, whatever its own argv)."""
    needle = f"FORMATION_BAD_INPUT_RUN={marker}".encode()
    found = []
    for d in Path("/proc").iterdir():
        if not d.name.isdigit() or int(d.name) == os.getpid():
            continue
        try:
            env = (d / "environ").read_bytes()
            if needle in env.split(b"\0"):
                argv = (d / "cmdline").read_bytes().replace(b"\0", b" ")
                found.append(f"{d.name}: {argv!r}")
        except OSError:
            continue  # gone meanwhile, or not ours to read
    return found


def _all_commands() -> list[str]:
    from tools.cli import SUBCOMMANDS

    return list(SUBCOMMANDS)


def _check_one_line(command: str, label: str, rc: int, out: str, err: str,
                    scenario: Path | None = None) -> None:
    where = f"`formation {command}` with {label}"
    assert rc != 0, f"{where}: exit status 0 (stderr: {err!r})"
    assert "Traceback" not in err and "Traceback" not in out, f"{where}: traceback\n{err}"
    lines = [ln for ln in err.splitlines() if ln.strip()]
    ours = [ln for ln in lines if ln.startswith(f"formation {command}:")]
    assert len(ours) == 1, f"{where}: expected one error line, got stderr {lines!r}"
    assert len(ours[0]) < 400, f"{where}: the error line is not short: {ours[0]!r}"
    if scenario is not None:
        # A malformed scenario is bad input (exit 2), refused by its own name: not some other
        # error met before the scenario was read.
        assert rc == 2, f"{where}: exit status {rc}, expected 2 ({ours[0]!r})"
        assert len(lines) == 1, f"{where}: more than the error line on stderr: {lines!r}"
        assert scenario.name in ours[0], f"{where}: the line does not name the file: {ours[0]!r}"


@pytest.mark.timeout(120)
@pytest.mark.parametrize("command", _all_commands())
def test_every_subcommand_refuses_malformed_files_with_one_line(command, tmp_path, monkeypatch):
    """In process (fast): every malformed file gives one `formation CMD: …` line (a malformed
    scenario: exit 2, naming it), no traceback, and nothing left running."""
    from tools import cli

    marker = f"{os.getpid()}-{command}-{time.monotonic_ns()}"
    monkeypatch.setenv("FORMATION_BAD_INPUT_RUN", marker)  # inherited by anything it starts
    for label, argv, scenario in _bad_argvs(command, tmp_path):
        out, err = io.StringIO(), io.StringIO()
        cwd = os.getcwd()
        os.chdir(tmp_path)  # whatever it writes lands in the test's folder
        try:
            with redirect_stdout(out), redirect_stderr(err):
                try:
                    rc = cli.main(argv)
                except SystemExit as exc:  # argparse refusing an argument exits 2
                    rc = exc.code if isinstance(exc.code, int) else 2
                    if rc != 0:
                        err.write(f"formation {command}: (argparse) {err.getvalue()[-200:]}\n")
        finally:
            os.chdir(cwd)
        assert not _running_with(marker), f"{label}: left running: {_running_with(marker)}"
        text = err.getvalue()
        if "(argparse)" in text and scenario is None:
            # argparse's own refusal (usage + error) is the standard answer to a bad argument.
            assert rc == 2 and "Traceback" not in text, (label, text)
            continue
        _check_one_line(command, label, rc, out.getvalue(), text, scenario)


@pytest.mark.timeout(300)
@pytest.mark.parametrize("command", _all_commands())
def test_every_subcommand_as_a_process_fails_cleanly_on_a_bad_file(command, tmp_path, monkeypatch):
    """As a real process: every malformed scenario (they are refused before anything starts,
    ~0.2 s each) and the first two other malformed inputs of each command; exit code, stderr, and
    no process of it left running."""
    cases = _bad_argvs(command, tmp_path)
    picked = [c for c in cases if c[2] is not None] + [c for c in cases if c[2] is None][:2]
    for label, argv, scenario in picked:
        marker = f"{os.getpid()}-{command}-{label}-{time.monotonic_ns()}"
        monkeypatch.setenv("FORMATION_BAD_INPUT_RUN", marker)
        proc = run_formation(argv, timeout_s=120, cwd=tmp_path)
        _check_one_line(command, label, proc.returncode, proc.stdout, proc.stderr, scenario)
        assert not _running_with(marker), f"{label}: left running: {_running_with(marker)}"


def test_every_subcommand_that_takes_a_scenario_gets_every_malformed_one(tmp_path) -> None:
    """The cases above cover, for each subcommand with a scenario (option or positional), every
    malformed scenario file: `timing` (positional) and `replay --scenario` included."""
    takes = [c for c in _all_commands() if _subparser(c) is not None
             and _scenario_action(_subparser(c)) is not None]
    assert {"fly", "sim", "firmware", "replay", "timing", "reproduce"} <= set(takes), takes
    n_bad = len(_bad_scenarios(tmp_path))
    for command in takes:
        (tmp_path / command).mkdir()
        cases = [c for c in _bad_argvs(command, tmp_path / command) if c[2] is not None]
        assert len(cases) == n_bad, (command, [c[0] for c in cases])
        for _, argv, path in cases:
            assert str(path) in argv


# ------------------------------------------------------------------------------------------
# Fuzzed MAVLink at every listening port of a running flight
# ------------------------------------------------------------------------------------------
FUZZ_PER_FAMILY = 200  # datagrams of each family at each port
FLOOD_RATE_HZ = 5000.0  # 10 × the 500 Hz state rate
FLOOD_S = 1.0


def _link_rejected(c: dict) -> int:
    """Every frame a link refused, whatever the reason (mavlink_bridge Counters.rejected())."""
    return (c.get("crc_errors", 0) + c.get("parse_errors", 0) + c.get("truncated", 0)
            + c.get("unknown_msgid", 0) + sum(c.get("dropped", {}).values()))


@pytest.mark.timeout(600)
def test_fuzzed_mavlink_at_every_port_of_a_running_flight(procs, tmp_path):  # noqa: C901, PLR0915 -- one flight fuzzed port by port; not split yet
    import threading

    from firmware_py.scenario import load_scenario
    from hil_tests.flights.test_hil_flights import FLIGHT, bound
    from hil_tests.support import mavfuzz
    from hil_tests.support.processes import wait_for
    from hil_tests.support.stack import ManualFlight, worst

    # The clean flight's scenario and bounds (flights/test_hil_flights.py, paper-b/proposed).
    sc = load_scenario("paper-b", dict(FLIGHT["paper-b"], **{"controller.kind": "proposed"}))
    flight = ManualFlight(procs, tmp_path / "f", sc).start()
    rng = random.Random(2026)
    sent_to: dict[str, list[bytes]] = {}
    try:
        wait_for(lambda: all(len(flight.nbr().t_us[s]) >= 25 for s in flight.sysids), 60,
                 what="every vehicle flying")
        flight.gcs.parse()
        for s in flight.sysids:
            flight.fw_gcs[s].parse()
        # Every UDP port of every process of the flight, and the socket each is reached from:
        # the simulator's udpin vehicle ports from anywhere; a connected udpout socket (the
        # simulator's GCS output, each firmware's GCS and simulator links) only from its peer,
        # so those get the datagrams from that peer's socket (what reaches the parser).
        targets = []  # (label, port, sock or None, sysid of the expected sender)
        for s in flight.sysids:
            targets.append((f"sim:vehicle{s}", flight.sim_ports[s], None, s))
        sim_other = [p for p in mavfuzz.udp_ports_of(flight.sim.pid)
                     if p not in flight.sim_ports.values()]
        for p in sim_other:
            targets.append((f"sim:gcs:{p}", p, flight.gcs.sock, 255))
        for s in flight.sysids:
            gcs_addr = flight.fw_gcs[s].peers.get(s)
            for p in mavfuzz.udp_ports_of(flight.fw[s].pid):
                if gcs_addr is not None and p == gcs_addr[1]:
                    targets.append((f"fw{s}:gcs", p, flight.fw_gcs[s].sock, 255))
                else:  # its simulator link: the kernel lets only the simulator's port in
                    targets.append((f"fw{s}:sim:{p}", p, None, s))
        plan = []
        for label, port, sock, sender in targets:
            data = []
            for fam in mavfuzz.FAMILIES:
                # At a simulator vehicle port, a valid PARAM_SET or COMMAND_LONG with the
                # vehicle's own system id from another address is spoofing, which only signing
                # can refuse; the bad values sent there are the ones its decoder must drop.
                data += [(fam, d) for d in mavfuzz.family(
                    fam, rng, FUZZ_PER_FAMILY, sysid=sender, target_sysid=0,
                    typed_only=label.startswith("sim:vehicle"))]
            rng.shuffle(data)
            plan.append((label, port, sock, data))
        flood_label, flood_port = (f"sim:vehicle{flight.sysids[0]}",
                                   flight.sim_ports[flight.sysids[0]])
        flood = list(mavfuzz.family("mutated", rng, int(FLOOD_RATE_HZ * FLOOD_S),
                                    sysid=flight.sysids[0]))
        errors = []

        def fire(label, port, sock, data):
            try:
                with mavfuzz.FuzzSender(port, sock=sock) as tx:
                    for fam, d in data:
                        tx.send(iter([d]), fam)
                        time.sleep(0.0002)
                sent_to.setdefault(label, []).extend(d for _, d in data)
            except Exception as exc:  # a sender failing must fail the test, not vanish
                errors.append(f"{label}: {exc!r}")

        threads = [threading.Thread(target=fire, args=p) for p in plan]

        def fire_flood():
            with mavfuzz.FuzzSender(flood_port) as tx:
                tx.send(iter(flood), "flood", rate_hz=FLOOD_RATE_HZ)
            sent_to.setdefault(flood_label, []).extend(flood)

        threads.append(threading.Thread(target=fire_flood))
        for t in threads:
            t.start()
        for t in threads:
            t.join(120)
        assert not errors, errors
        rc = flight.wait_sim(300)
        alive = {s: p.alive() for s, p in flight.fw.items()}
    finally:
        stopped = flight.stop_firmwares()
        flight.close()
    n_inputs = sum(len(v) for v in sent_to.values())
    print(f"\nFUZZ: {n_inputs} datagrams at {len(sent_to)} ports "
          f"({', '.join(f'{k}: {len(v)}' for k, v in sent_to.items())})")
    assert rc == 0, "the simulator did not finish the fuzzed flight:\n" + flight.describe()
    assert all(alive.values()), f"a firmware died under fuzz: {alive}\n{flight.describe()}"
    for s, (rc_fw, how) in stopped.items():
        assert how == "sigint" and rc_fw == 130, f"firmware {s}: {how}, status {rc_fw}"
    for proc in [flight.sim, *flight.fw.values()]:
        assert "Traceback" not in proc.stderr(), proc.describe()

    # Every rejection counted: each datagram pymavlink finds bad must show up in the counters of
    # the link it reached (a lower bound: one datagram may hold several bad runs).
    summary = flight.summary()["counters"]
    counted = {}
    for s in flight.sysids:
        counted[f"sim:vehicle{s}"] = _link_rejected(summary["vehicles"][str(s)]["link"])
        rep = flight.report(s)
        for name, c in rep["links"].items():
            if name.startswith("gcs"):
                counted[f"fw{s}:gcs"] = _link_rejected(c)
    for k, c in enumerate(summary.get("gcs_links", [])):
        for p in sim_other:
            counted.setdefault(f"sim:gcs:{p}", 0)
        if sim_other:
            counted[f"sim:gcs:{sim_other[min(k, len(sim_other) - 1)]}"] = _link_rejected(c)
    for label, data in sent_to.items():
        if label not in counted:
            continue  # a firmware's simulator link: the kernel drops foreign datagrams
        need_n = sum(mavfuzz.must_be_rejected(d) for d in data)
        print(f"  {label}: {len(data)} sent, {need_n} bad, {counted[label]} rejections counted")
        assert counted[label] >= need_n, (
            f"{label}: {need_n} bad datagrams but only {counted[label]} rejections counted")

    # The flight stays within the clean flight's bounds.
    for s in flight.sysids:
        r, v = flight.report(s), summary["vehicles"][str(s)]
        print(f"  UAV {s}: simulator timeouts {v['timeouts']}, answers {v['answers']}; firmware "
              f"states {r['states']}, failsafe entries {r['failsafe_entries']}, rejected states "
              f"{r['rejected_states']}, params refused {r.get('params_refused')}")
    w = worst(flight.metrics())
    b = bound("paper-b", "proposed")
    print(f"  fuzzed flight worst: {w}; clean bounds {b}")
    for k, v in w.items():
        assert v <= b[k], f"fuzzed flight: worst {k} {v:.4g} > the clean flight's bound {b[k]:.4g}"


# ------------------------------------------------------------------------------------------
# A ground station's bad requests: the answer it expects, and a count
# ------------------------------------------------------------------------------------------
MAV_RESULT_DENIED = 2
MAV_RESULT_UNSUPPORTED = 3
MAV_CMD_DO_SET_MODE = 176
MAV_MODE_FLAG_CUSTOM_MODE_ENABLED = 1
MAV_PARAM_TYPE_REAL32 = 9
MAV_PARAM_TYPE_INT32 = 6


def _firmware_with_gcs(procs, tmp_path, extra=()):
    """One firmware with only a GCS link (no simulator: it ticks on its own clock, waiting)."""
    from hil_tests.support.processes import formation_cmd
    from hil_tests.support.stack import MavListener

    gcs = MavListener()
    report = tmp_path / "firmware-1.json"
    proc = procs.start(formation_cmd("firmware", "--sysid", "1", "--scenario", "paper-b",
                                     "--gcs", f"udpout:127.0.0.1:{gcs.port}",
                                     "--report", str(report), *extra), name="fw1")
    return gcs, proc, report


def _param_values(gcs, name, after):
    out = []
    for t, m in gcs.of("PARAM_VALUE", src=1):
        pid = m.param_id if isinstance(m.param_id, str) else m.param_id.decode()
        if t >= after and pid.rstrip("\x00") == name:
            out.append(m)
    return out


def _answer(gcs, send, pick, what, timeout_s=10.0):
    from hil_tests.support.processes import wait_for

    t0 = time.monotonic()
    send()
    return wait_for(lambda: pick(t0), timeout_s, what=what)


@pytest.mark.timeout(120)
def test_gcs_bad_parameter_sets_and_commands_get_the_expected_answers(procs, tmp_path):
    from pymavlink.dialects.v20 import common as mav

    from hil_tests.support.processes import wait_for

    gcs, proc, report = _firmware_with_gcs(procs, tmp_path)
    try:
        wait_for(lambda: gcs.of("HEARTBEAT", src=1), 60, what="the firmware's heartbeat")

        def read(name):
            return _answer(gcs, lambda: gcs.send(mav.MAVLink_param_request_read_message(
                1, 1, name.encode(), -1), 1),
                lambda t0: _param_values(gcs, name, t0), f"PARAM_VALUE {name}")[-1].param_value

        k1 = read("FORM_K1")
        kind = read("FORM_KIND")
        refusals = 0
        for name, value, ptype in (("FORM_K1", -5.0, MAV_PARAM_TYPE_REAL32),  # below its range
                                   ("FORM_K1", 1e12, MAV_PARAM_TYPE_REAL32),  # above its range
                                   ("FORM_K1", float("nan"), MAV_PARAM_TYPE_REAL32),
                                   ("FORM_KIND", 1.5, MAV_PARAM_TYPE_INT32),  # not an integer
                                   ("FORM_KIND", 7.0, MAV_PARAM_TYPE_INT32)):  # no such kind
            old = k1 if name == "FORM_K1" else kind
            pv = _answer(gcs, lambda name=name, value=value, ptype=ptype: gcs.send(
                mav.MAVLink_param_set_message(1, 1, name.encode(), value, ptype), 1),
                lambda t0, name=name: _param_values(gcs, name, t0),
                f"PARAM_VALUE answering PARAM_SET {name}={value}")[-1]
            assert pv.param_value == old, (
                f"PARAM_SET {name}={value}: answered {pv.param_value}, expected the old {old}")
            refusals += 1
        # A good set is taken (so the refusals above are refusals, not a deaf firmware).
        pv = _answer(gcs, lambda: gcs.send(mav.MAVLink_param_set_message(
            1, 1, b"FORM_K1", k1 * 1.25, MAV_PARAM_TYPE_REAL32), 1),
            lambda t0: _param_values(gcs, "FORM_K1", t0), "PARAM_VALUE of a good set")[-1]
        assert abs(pv.param_value - k1 * 1.25) < 1e-6 * abs(k1)

        def ack(command):
            return lambda t0: [m for t, m in gcs.of("COMMAND_ACK", src=1)
                               if t >= t0 and m.command == command]

        unknown = 31999  # not a MAV_CMD the firmware knows
        a = _answer(gcs, lambda: gcs.send(mav.MAVLink_command_long_message(
            1, 1, unknown, 0, 0, 0, 0, 0, 0, 0, 0), 1), ack(unknown), "COMMAND_ACK unknown")[-1]
        assert a.result == MAV_RESULT_UNSUPPORTED, a
        a = _answer(gcs, lambda: gcs.send(mav.MAVLink_command_long_message(
            1, 1, MAV_CMD_DO_SET_MODE, 0, MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 9, 0, 0, 0, 0, 0), 1),
            ack(MAV_CMD_DO_SET_MODE), "COMMAND_ACK of a bad mode")[-1]
        assert a.result == MAV_RESULT_DENIED, a
        texts = [m.text for _, m in gcs.of("STATUSTEXT", src=1)]
        assert sum("refused" in t for t in texts) >= refusals, texts
    finally:
        rc, how = proc.stop()
        gcs.close()
    assert how == "sigint", how
    rep = json.loads(report.read_text())["1"]
    print(f"\nGCS: {refusals} refused sets answered with the old value; "
          f"report {rep.get('params_refused')}"
          f" refused, {rep.get('params_accepted')} accepted")
    assert rep["params_refused"] >= refusals and rep["params_accepted"] >= 1


@pytest.mark.timeout(120)
def test_unsigned_and_wrongly_signed_messages_on_a_signed_link_are_refused_and_counted(
        procs, tmp_path):
    from pymavlink.dialects.v20 import common as mav

    from hil_tests.support.processes import wait_for

    key = bytes(range(32))
    key_file = tmp_path / "fleet.key"
    key_file.write_text(key.hex() + "\n")
    gcs, proc, report = _firmware_with_gcs(procs, tmp_path, ("--signing-key", str(key_file)))
    read = mav.MAVLink_param_request_read_message(1, 1, b"FORM_K1", -1)
    try:
        wait_for(lambda: gcs.of("HEARTBEAT", src=1), 60, what="the firmware's heartbeat")
        t0 = time.monotonic()
        for _ in range(5):
            gcs.send(read, 1)  # unsigned
        for _ in range(5):
            gcs.send_signed(read, 1, bytes(32))  # signed with the wrong key
        time.sleep(1.5)
        assert not _param_values(gcs, "FORM_K1", t0), (
            "an unsigned or wrongly signed request was answered")
        t1 = time.monotonic()
        gcs.send_signed(read, 1, key)
        wait_for(lambda: _param_values(gcs, "FORM_K1", t1), 10,
                 what="the answer to a correctly signed request")
    finally:
        rc, how = proc.stop()
        gcs.close()
    assert how == "sigint", how
    links = json.loads(report.read_text())["1"]["links"]
    dropped = links["gcs0"]["dropped"]["bad_signature"]
    print(f"\nSIGNING: 10 bad requests, {dropped} dropped for their signature; "
          "the signed one answered")
    assert dropped >= 10, links["gcs0"]["dropped"]
