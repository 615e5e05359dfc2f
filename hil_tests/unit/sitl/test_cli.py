"""`formation sim` argument guards: each bad value is one line on stderr and exit status 2."""
import pytest

from tools.cli import main


@pytest.mark.parametrize("args,expect", [
    (["--base-port", "70000"], "--base-port 70000: expected 0..65535"),
    (["--base-port", "-1"], "--base-port -1: expected 0..65535"),
    (["--duration-s", "0"], "--duration-s 0.0: expected a positive number"),
    (["--duration-s", "nan"], "--duration-s nan: expected a positive number"),
    (["--connect-timeout-s", "-1"], "--connect-timeout-s -1.0: expected >= 0"),
    (["--truth", "/tmp/never-written.npz", "--truth-every", "0", "--base-port", "0"],
     "--truth-every must be >= 1, got 0"),
    (["--param", "sitl.on_timeout=sometimes"], "sitl.on_timeout"),
    (["--param", "jsbsim.physics_hz=750"], "whole multiple"),
])
def test_bad_arguments_are_one_line(capsys, args, expect):
    rc = main(["sim", "--scenario", "paper-b", "--backend", "kinematic", *args])
    err = capsys.readouterr().err
    assert rc == 2
    assert expect in err and len(err.strip().splitlines()) == 1, err


def test_unknown_scenario_is_one_line(capsys):
    assert main(["sim", "--scenario", "no-such-scenario"]) == 2
    err = capsys.readouterr().err
    assert "no such scenario file" in err and len(err.strip().splitlines()) == 1


@pytest.mark.parametrize("option", ["--ports-file", "--started-file", "--summary", "--truth"])
def test_a_file_that_cannot_be_written_is_refused_before_the_flight(capsys, tmp_path, option):
    blocker = tmp_path / "a-file"
    blocker.write_text("")  # a file where the option's folder would be
    rc = main(["sim", "--scenario", "paper-b", "--backend", "kinematic", "--base-port", "0",
               option, str(blocker / "out.json")])
    err = capsys.readouterr().err
    assert rc == 2
    assert f"{option} {blocker / 'out.json'}: cannot create the folder {blocker}" in err, err
    assert len(err.strip().splitlines()) == 1, err


def test_a_tlog_folder_that_cannot_be_made_is_refused_before_the_flight(capsys, tmp_path):
    blocker = tmp_path / "a-file"
    blocker.write_text("")
    rc = main(["sim", "--scenario", "paper-b", "--backend", "kinematic", "--base-port", "0",
               "--tlog-dir", str(blocker / "tlogs")])
    err = capsys.readouterr().err
    assert rc == 2 and f"--tlog-dir: cannot create the folder {blocker / 'tlogs'}" in err, err
    assert len(err.strip().splitlines()) == 1, err


def test_a_json_file_that_fails_to_write_is_one_user_error(tmp_path):
    from firmware_py.base.errors import UserError
    from firmware_py.base.output_files import write_json_atomic

    (tmp_path / "taken").mkdir()  # a folder where the file would go: the rename fails
    with pytest.raises(UserError, match=f"cannot write {tmp_path / 'taken'}: "):
        write_json_atomic(tmp_path / "taken", {"flying": True})
