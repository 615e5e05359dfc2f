"""Fixtures of the HIL suite: processes that are always stopped, run folders.

Every test that starts a process does it through the `procs` fixture (support/processes.py), which
stops at teardown whatever is still running, with deadlines, so no test leaves a process behind or
hangs on one. Helpers live in `hil_tests/support/`, imported as `hil_tests.support.<module>`.
"""
from __future__ import annotations

import sys
from pathlib import Path

import pytest

from hil_tests.support.processes import REPO_ROOT, ProcessGroup

# A real autopilot's log the project did not write (ArduPilot on a Pixhawk, recorded by Mission
# Planner; ../shared/logs/README.md): what the reader and the replay must do with a foreign log.
FOREIGN_TLOG = Path("/work/shared/logs/ardupilot-pixhawk-2018-09-25.tlog")

# The suite's modules import as `hil_tests.…` whether pytest was started as `pytest` or
# `python3 -m pytest`.
if str(REPO_ROOT) not in sys.path:
    sys.path.insert(0, str(REPO_ROOT))


@pytest.fixture(scope="session")
def _compiled_core_warm():
    """The compiled core and the receive path's datagram scan compiled (or loaded) once in this
    process, before any test starts a firmware or a simulator: the processes then load numba's
    cache instead of each compiling (~15 s and ~5 s)."""
    from firmware_py.core.warmup import warm_up
    from mavlink_bridge import rx_kernel

    warm_up()
    rx_kernel.warm_up()


@pytest.fixture
def procs(tmp_path, _compiled_core_warm):
    group = ProcessGroup(tmp_path)
    try:
        yield group
    finally:
        group.close()


@pytest.fixture(scope="session")
def foreign_tlog() -> Path:
    """FOREIGN_TLOG; a test that needs it fails, in one line, where it is missing: skipped, the
    foreign-log tests would pass on a machine that cannot run them."""
    if not FOREIGN_TLOG.is_file():
        pytest.fail(f"the foreign log {FOREIGN_TLOG} is not there (the tests of a log the project "
                    "did not write need it)", pytrace=False)
    return FOREIGN_TLOG


@pytest.fixture
def run_dir(tmp_path) -> Path:
    d = tmp_path / "run"
    d.mkdir()
    return d
