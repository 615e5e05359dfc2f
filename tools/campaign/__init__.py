"""Monte Carlo campaigns: every combination of a spec's swept axes × controllers, run and recorded.

A spec (TOML, see docs/campaign.md) names a scenario, the controllers and the axes to sweep. Every
combination is one run: the scenario with the combination's values applied as dotted overrides
(`disturbance.scale`, `esn.sigma`, `leader.params.ax_m`, …), flown under one controller. The whole
plan is expanded and every run's scenario is checked by the scenario schema before the first run
starts, so a malformed spec fails at once with one line naming the field.

Runs execute on a local process pool (default) or on an existing Dask distributed cluster
(`scheduler="tcp://…"`); a run is a pure function of (scenario document, overrides, controller),
so both give the same rows. Each finished run is appended to `results.jsonl` in the campaign
folder as one JSON line, flushed and fsync'd before the next is taken, so a killed campaign loses
nothing done and `resume` runs only the runs without a row. A run that raises or diverges is
recorded with its reason; the campaign goes on. A run still going after `run_timeout_s` of wall
time is stopped by its runner (a cooperative deadline, so it works in Dask's worker threads too)
and recorded as `timeout`.
"""
from __future__ import annotations

from firmware_py.base.errors import UserError
from tools.campaign import executors
from tools.campaign.driver import (
    CampaignOutcome,
    check_keep_tlogs,
    default_out_dir,
    load_campaign_dir,
    prepare_dir,
    run_campaign,
)
from tools.campaign.plan import (
    KEEP_TLOGS,
    PLAN_NAME,
    RESULTS_NAME,
    SCENARIO_COPY,
    SPEC_COPY,
    Axis,
    Plan,
    Run,
    build_scenario,
    check_plan,
    load_plan,
    run_key,
)
from tools.campaign.results import ResultsWriter, read_rows
from tools.campaign.run import RunTask, execute_run, failed_row, kinematic_runner, sitl_runner
from tools.flight.fly import is_timeout_s  # the run time limit is fly_scenario's timeout_s

__all__ = ["CampaignOutcome", "check_keep_tlogs", "default_out_dir", "load_campaign_dir",
           "prepare_dir", "run_campaign", "KEEP_TLOGS", "PLAN_NAME", "RESULTS_NAME",
           "SCENARIO_COPY", "SPEC_COPY", "Axis", "Plan", "Run", "build_scenario", "check_plan",
           "load_plan", "run_key", "ResultsWriter", "read_rows", "RunTask", "execute_run",
           "failed_row", "kinematic_runner", "sitl_runner", "UserError", "executors",
           "is_timeout_s"]
