"""The firmware process's scheduling policy: SCHED_BATCH in lockstep, the normal one in real time.

A lockstep firmware woken by its state must not preempt the simulator while it is still sending
the other vehicles' states (app.set_batch_scheduling, docs/firmware.md "Scheduling"); a real-time
firmware keeps the normal policy, whose wake-up preference its 2 ms deadline needs.
"""
from __future__ import annotations

import os
import socket

import pytest

from hil_tests.support.processes import formation_cmd, wait_for


@pytest.mark.timeout(120)
@pytest.mark.parametrize("pacing, policy", [("--lockstep", os.SCHED_BATCH),
                                            ("--realtime", os.SCHED_OTHER)])
def test_firmware_scheduling_policy_follows_its_pacing(pacing, policy, procs):
    gcs = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        gcs.bind(("127.0.0.1", 0))
        fw = procs.start(formation_cmd("firmware", "--sysid", "1", "--scenario", "paper-b",
                                       pacing, "--gcs", f"udpout:127.0.0.1:{gcs.getsockname()[1]}"),
                         name="fw")
        # the policy is set before the loops are built, so "ready" means it is in place
        wait_for(lambda: "ready" in fw.stderr(), 60, what="the firmware's ready line")
        assert os.sched_getscheduler(fw.pid) == policy, fw.describe()
    finally:
        gcs.close()
