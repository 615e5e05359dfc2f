"""`formation firmware` refuses bad input with one line and exit status 2, before any flight."""
from __future__ import annotations

import json

import pytest

from hil_tests.support.processes import run_formation


@pytest.mark.parametrize("args, needle", [
    (["--sysid", "9", "--scenario", "jsbsim-a", "--gcs", "udpout:127.0.0.1:9"],
     "--sysid 9: not a vehicle of"),
    (["--sysid", "1,1", "--scenario", "jsbsim-a", "--gcs", "udpout:127.0.0.1:9"],
     "repeated system id"),
    (["--sysid", "1", "--scenario", "jsbsim-a"], "a firmware with no link"),
    (["--sysid", "1,2", "--scenario", "jsbsim-a", "--sim", "udpout:127.0.0.1:9"],
     "--sim-ports-file"),
    (["--sysid", "1", "--scenario", "jsbsim-a", "--sim", "udpout:127.0.0.1:9",
      "--sim-ports-file", "x.json"], "not both"),
    (["--sysid", "1", "--scenario", "no-such-scenario", "--gcs", "udpout:127.0.0.1:9"],
     "no such scenario file"),
    (["--sysid", "1", "--scenario", "jsbsim-a", "--reservoir", "0", "--gcs",
      "udpout:127.0.0.1:9"], "esn.reservoir"),
    (["--sysid", "1", "--scenario", "jsbsim-a", "--gcs", "bogus:1:2"], "bogus"),
    (["--sysid", "1", "--scenario", "jsbsim-a", "--duration-s", "-1", "--gcs",
      "udpout:127.0.0.1:9"], "--duration-s"),
    (["--sysid", "1", "--scenario", "jsbsim-a", "--rt-priority", "200", "--gcs",
      "udpout:127.0.0.1:9"], "--rt-priority 200: expected 0..99"),
])
def test_bad_input_is_one_line_and_status_2(args, needle):
    r = run_formation(["firmware", *args], timeout_s=60)
    assert r.returncode == 2, (r.stdout, r.stderr)
    lines = [ln for ln in r.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1 and needle in lines[0], r.stderr
    assert "Traceback" not in r.stderr


def test_bad_ports_file_is_one_line(tmp_path):
    bad = tmp_path / "ports.json"
    bad.write_text(json.dumps({"vehicles": {"7": 1234}}))
    r = run_formation(["firmware", "--sysid", "1", "--scenario", "jsbsim-a",
                       "--sim-ports-file", str(bad)], timeout_s=60)
    assert r.returncode == 2 and "no port for system id 1" in r.stderr, r.stderr
    bad.write_text("{not json")
    r = run_formation(["firmware", "--sysid", "1", "--scenario", "jsbsim-a",
                       "--sim-ports-file", str(bad)], timeout_s=60)
    assert r.returncode == 2 and "cannot read the simulator's ports" in r.stderr, r.stderr
    assert "Traceback" not in r.stderr


def test_sysid_syntax_is_checked_by_the_parser():
    r = run_formation(["firmware", "--sysid", "0", "--scenario", "jsbsim-a"], timeout_s=60)
    assert r.returncode == 2 and "system ids must be 1..250" in r.stderr


@pytest.mark.parametrize("option, leaf, needle", [
    ("--report", "r.json", "--report {target}: cannot create the folder {blocker}"),
    ("--tlog-dir", "tlogs", "--tlog-dir: cannot create the folder {target}"),
])
def test_an_output_that_cannot_be_written_is_refused_before_the_flight(tmp_path, option, leaf,
                                                                       needle):
    blocker = tmp_path / "a-file"
    blocker.write_text("")  # a file where the output's folder would be
    target = blocker / leaf
    r = run_formation(["firmware", "--sysid", "1", "--scenario", "jsbsim-a", "--sim",
                       "udpout:127.0.0.1:9", option, str(target)], timeout_s=60)
    assert r.returncode == 2, (r.stdout, r.stderr)
    lines = [ln for ln in r.stderr.splitlines() if ln.strip()]
    want = needle.format(target=target, blocker=blocker)
    assert len(lines) == 1 and want in lines[0], r.stderr
