"""tools.flight.parallel: the controllers' closed loops in worker processes give the results the
caller would have flown itself, bit for bit, with the progress of every tick, and a worker's
error reaches the caller. `formation reproduce --workers` refuses a bad count in one line."""
import json
import pickle

import numpy as np
import pytest

from firmware_py.scenario import load_scenario
from tools.flight.parallel import fly_controllers

KINDS = ["proposed", "backstepping", "dob"]


@pytest.fixture(scope="module")
def short_paper_b():
    return load_scenario("paper-b", {"scenario.duration_s": 2.0})


def test_a_scenario_survives_pickling_for_the_workers():
    sc = load_scenario("jsbsim-b")
    back = pickle.loads(pickle.dumps(sc))
    assert back.scenario.name == "jsbsim-b"
    for name in ("controller", "esn", "limits", "inner_loop", "disturbance"):
        assert getattr(back, name).as_dict() == getattr(sc, name).as_dict()
    assert back.vehicles == sc.vehicles
    with pytest.raises(AttributeError, match="no field 'nope'"):
        _ = back.controller.nope


@pytest.mark.timeout(300)
def test_workers_fly_what_one_process_flies_bit_for_bit(short_paper_b, tmp_path):
    ticks = []
    (tmp_path / "p").mkdir()
    par, par_plots = fly_controllers(short_paper_b, KINDS, workers=2, plot_dir=tmp_path / "p",
                                     on_ticks=ticks.append)
    one, one_plots = fly_controllers(short_paper_b, KINDS, workers=1)
    assert list(par) == KINDS and list(one) == KINDS
    for kind in KINDS:
        a, b = par[kind], one[kind]
        assert json.dumps(a.metrics) == json.dumps(b.metrics)  # NaN (a 2 s flight) equal too
        assert np.array_equal(a.t_s, b.t_s)
        for name in a.series:
            assert np.array_equal(a.series[name], b.series[name], equal_nan=True), (kind, name)
    assert sum(ticks) == short_paper_b.n_ticks * len(KINDS)
    assert one_plots == []
    assert sorted(p.name for p in par_plots) == sorted(p.name for p in (tmp_path / "p").iterdir())
    assert len(par_plots) == 3 * 5 + 1  # four figures, the shape error; the learning of proposed


@pytest.mark.timeout(120)
def test_an_error_in_a_worker_is_raised_in_the_caller(short_paper_b):
    with pytest.raises(ValueError, match="nonesuch"):
        fly_controllers(short_paper_b, ["backstepping", "nonesuch"], workers=2)


def test_reproduce_refuses_zero_workers_in_one_line(capsys):
    from tools.cli import main
    assert main(["reproduce", "paper-b", "--workers", "0", "--no-progress"]) != 0
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--workers" in err[0], err


@pytest.mark.timeout(120)
def test_workers_die_with_a_killed_reproduce(tmp_path, procs):
    """`kill -9` of `formation reproduce` mid-flight: its worker processes go with it (they would
    otherwise fly their controllers to the end, orphaned)."""
    import os
    import signal
    import time
    from pathlib import Path

    from hil_tests.support.processes import formation_cmd

    p = procs.start(formation_cmd("reproduce", "paper-b", "--no-progress", "--no-plots",
                                  "--out", str(tmp_path)), name="reproduce")
    deadline = time.monotonic() + 60

    def workers() -> list[int]:
        kids = Path(f"/proc/{p.pid}/task/{p.pid}/children")
        return [int(x) for x in kids.read_text().split()] if kids.exists() else []

    while len(workers()) < 2:
        assert p.alive() and time.monotonic() < deadline, p.describe()
        time.sleep(0.05)
    kids = workers()
    os.kill(p.pid, signal.SIGKILL)
    p.wait(10)
    deadline = time.monotonic() + 10
    while any(Path(f"/proc/{k}").exists() and
              Path(f"/proc/{k}/stat").read_text().split()[2] != "Z" for k in kids):
        assert time.monotonic() < deadline, "a worker outlived the killed reproduce"
        time.sleep(0.05)
