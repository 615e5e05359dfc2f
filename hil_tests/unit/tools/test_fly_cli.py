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
])
def test_bad_arguments_are_one_line_and_start_nothing(capsys, tmp_path, args, expect):
    rc = main(["fly", "--out", str(tmp_path / "runs"), "--no-progress", *args])
    err = capsys.readouterr().err
    assert rc == 2
    assert expect in err and len(err.strip().splitlines()) == 1, err
    assert not (tmp_path / "runs").exists(), "a refused flight left a run folder"
