"""`formation fly` argument guards: a bad value is one line on stderr, exit status 2, and nothing
is started (no run folder)."""
from __future__ import annotations

import pytest

from tools.cli import main


@pytest.mark.parametrize("args,expect", [
    (["--gcs", "bogus://x"], "link URL 'bogus://x': unknown kind 'bogus'"),
    (["--gcs", "udpout:127.0.0.1:14550", "--gcs", "udpout:127.0.0.1"],
     "link URL 'udpout:127.0.0.1': expected udpout:HOST:PORT"),
    (["--gcs", "udpout:127.0.0.1:70000"], "port 70000 out of range"),
    (["--timeout", "soon"], "--timeout: expected a positive number of seconds, got 'soon'"),
    (["--set", "esn.policy=tanh"], "field 'esn.policy': expected one of quadratic, bounded"),
    (["--firmware-processes", "0"],
     "--firmware-processes: expected a whole number from 1 to the 3 vehicles, got 0"),
    (["--firmware-processes", "4"],
     "--firmware-processes: expected a whole number from 1 to the 3 vehicles, got 4"),
    (["--speed-factor", "-2"], "--speed-factor -2.0: expected a number > 0"),
    (["--speed-factor", "nan"], "--speed-factor nan: expected a number > 0"),
    (["--speed-factor", "1", "--realtime"], "--speed-factor 1: lockstep only"),
])
def test_bad_arguments_are_one_line_and_start_nothing(capsys, tmp_path, args, expect):
    rc = main(["fly", "--out", str(tmp_path / "runs"), "--no-progress", *args])
    err = capsys.readouterr().err
    assert rc == 2
    assert expect in err and len(err.strip().splitlines()) == 1, err
    assert not (tmp_path / "runs").exists(), "a refused flight left a run folder"


def test_firmware_groups_are_consecutive_and_as_even_as_they_go():
    from tools.flight.fly import firmware_groups

    assert firmware_groups([1, 2, 3], None) == [(1,), (2,), (3,)]
    assert firmware_groups([1, 2, 3], 3) == [(1,), (2,), (3,)]
    assert firmware_groups([1, 2, 3], 2) == [(1, 2), (3,)]
    assert firmware_groups([1, 2, 3], 1) == [(1, 2, 3)]
    assert firmware_groups(list(range(1, 11)), 3) == [(1, 2, 3, 4), (5, 6, 7), (8, 9, 10)]
    assert firmware_groups([7, 4], 2) == [(7,), (4,)]  # scenario order, not sorted
