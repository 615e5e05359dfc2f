"""The campaign: its folder, resume, and the loop that runs the plan and writes each row."""
from __future__ import annotations

import json
import os
import shutil
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

from firmware_py.base.errors import UserError
from tools.campaign.executors import _run_dask, _run_local
from tools.campaign.plan import (
    PLAN_NAME,
    RESULTS_NAME,
    SCENARIO_COPY,
    SPEC_COPY,
    Plan,
    keep_tlogs_expected,
    load_plan,
)
from tools.campaign.results import ResultsWriter, read_rows
from tools.campaign.run import RunTask
from tools.flight.fly import is_timeout_s  # the run time limit is fly_scenario's timeout_s


@dataclass
class CampaignOutcome:
    out_dir: Path
    n_runs: int  # in the plan
    n_skipped: int  # already recorded before this call (resume)
    executed: list[str]  # run ids run by this call, in the order they finished
    n_ok: int = 0
    n_diverged: int = 0
    n_failed: int = 0
    n_timeout: int = 0
    wall_s: float = 0.0


def prepare_dir(plan: Plan, out_dir: str | os.PathLike) -> Path:
    """A new campaign folder: spec and scenario copies and campaign.json (refuses to overwrite)."""
    out = Path(out_dir)
    if (out / RESULTS_NAME).exists() or (out / PLAN_NAME).exists():
        raise UserError(f"{out}: already holds a campaign; continue it with --resume {out}")
    out.mkdir(parents=True, exist_ok=True)
    shutil.copyfile(plan.spec_path, out / SPEC_COPY)
    (out / SCENARIO_COPY).write_text(plan.scenario_text, encoding="utf-8")
    (out / PLAN_NAME).write_text(json.dumps(plan.describe(), indent=1) + "\n", encoding="utf-8")
    (out / RESULTS_NAME).touch()
    return out


def load_campaign_dir(out_dir: str | os.PathLike, spec_path: str | os.PathLike | None = None
                      ) -> Plan:
    """The plan of an existing campaign folder (for --resume), from its own copies."""
    out = Path(out_dir)
    plan_file = out / PLAN_NAME
    if not plan_file.exists() or not (out / SPEC_COPY).exists():
        raise UserError(f"{out}: not a campaign folder (no {PLAN_NAME} / {SPEC_COPY})")
    try:
        desc = json.loads(plan_file.read_text(encoding="utf-8"))
    except (OSError, ValueError) as exc:
        raise UserError(f"{plan_file}: unreadable: {exc}") from None
    if spec_path is not None:
        try:
            given = Path(spec_path).read_bytes()
        except OSError as exc:
            raise UserError(f"{spec_path}: cannot read: {exc}") from None
        if given != (out / SPEC_COPY).read_bytes():
            raise UserError(f"{spec_path}: differs from the spec the campaign in {out} started "
                            f"with ({out / SPEC_COPY}); resume with that one")
    plan = load_plan(out / SPEC_COPY, scenario_file=out / SCENARIO_COPY,
                     scenario_where=desc.get("scenario"))
    ids = [r["run_id"] for r in desc.get("runs", [])]
    if ids != [r.run_id for r in plan.runs]:
        raise UserError(f"{plan_file}: its runs do not match {out / SPEC_COPY} (edited by hand?)")
    return plan


def run_campaign(plan: Plan, out_dir: str | os.PathLike, *, workers: int | None = None,
                 scheduler: str | None = None, resume: bool = False, runner: Callable | None = None,
                 progress: bool = True, limit: int | None = None,
                 run_timeout_s: float | None = None,
                 keep_tlogs: str | None = None) -> CampaignOutcome:
    """Run the plan's runs that have no row in out_dir/results.jsonl yet, appending their rows.

    `runner(scenario, controller, run_dir) -> result` replaces the stack's runner (tests, tools);
    it must be picklable by reference (a module-level function), and with a time limit it is
    called with `deadline_s=` too (see execute_run). `limit` runs at most that many (then stops;
    `resume` finishes). `run_timeout_s` overrides the spec's `run_timeout_s` (--run-timeout),
    `keep_tlogs` its `keep_tlogs` (--keep-tlogs).
    Returns counts and the run ids this call executed."""
    out = Path(out_dir)
    # checked before the folder is made, as the spec is
    keep = plan.keep_tlogs if keep_tlogs is None else check_keep_tlogs(plan, keep_tlogs)
    if resume:
        if not (out / PLAN_NAME).exists():
            raise UserError(f"{out}: not a campaign folder (no {PLAN_NAME})")
    else:
        prepare_dir(plan, out)
    results = out / RESULTS_NAME
    rows = read_rows(results, repair=True)
    planned = {r.run_id for r in plan.runs}
    done = {r["run_id"] for r in rows if r.get("run_id") in planned}
    todo = [r for r in plan.runs if r.run_id not in done]
    if limit is not None:
        todo = todo[:max(0, limit)]
    outcome = CampaignOutcome(out, len(plan.runs), len(done), [])

    if workers is None:
        workers = max(1, min(os.cpu_count() or 1, len(todo) or 1))
    if workers < 1:
        raise UserError(f"--workers: expected 1 or more, got {workers}")
    if run_timeout_s is not None and not is_timeout_s(run_timeout_s):
        raise UserError(f"--run-timeout: expected a positive number of seconds, got "
                        f"{run_timeout_s!r}")
    timeout_s = run_timeout_s if run_timeout_s is not None else plan.run_timeout_s
    tasks = [RunTask(r, plan.scenario_doc, plan.scenario_where, plan.stack,
                     _sitl_run_dir(plan, out, r), runner, timeout_s, plan.firmware_processes,
                     keep)
             for r in todo]

    bar = None
    if progress and tasks:
        from tqdm import tqdm

        bar = tqdm(total=len(plan.runs), initial=len(done), desc=plan.name, unit="run",
                   dynamic_ncols=True)
    t0 = time.perf_counter()
    try:
        if tasks:
            stream = _run_dask(tasks, scheduler) if scheduler else _run_local(tasks, workers)
            with ResultsWriter(results) as writer:
                for _task, row in stream:
                    writer.write(row)
                    _count(outcome, row)
                    if bar is not None:
                        post = {"failed": outcome.n_failed, "diverged": outcome.n_diverged}
                        if timeout_s is not None:
                            post["timeout"] = outcome.n_timeout
                        bar.set_postfix(post, refresh=False)
                        bar.update(1)
    finally:
        if bar is not None:
            bar.close()
    outcome.wall_s = time.perf_counter() - t0
    return outcome


def check_keep_tlogs(plan: Plan, keep_tlogs: str) -> str:
    """--keep-tlogs, checked by the spec's rule (`plan.keep_tlogs_expected`; one line if it is
    wrong)."""
    expected = keep_tlogs_expected(plan.stack, keep_tlogs)
    if expected is not None:
        raise UserError(f"--keep-tlogs: expected {expected}, got {keep_tlogs!r}")
    return keep_tlogs


def _sitl_run_dir(plan: Plan, out: Path, r) -> str | None:
    """A SITL run's own run folder under the campaign's `runs/` (None: in-process runs)."""
    if plan.stack != "sitl":
        return None
    return str((out / "runs" / f"{r.index:05d}-{r.controller}-{r.run_id}").resolve())


def _count(outcome: CampaignOutcome, row: dict) -> None:
    outcome.executed.append(row["run_id"])
    status = row["status"]
    if status == "ok":
        outcome.n_ok += 1
    elif status == "diverged":
        outcome.n_diverged += 1
    elif status == "timeout":
        outcome.n_timeout += 1
    else:
        outcome.n_failed += 1


def default_out_dir(plan: Plan) -> Path:
    stamp = time.strftime("%Y%m%d-%H%M%S", time.gmtime())
    return Path("runs") / f"campaign-{plan.name}-{stamp}"
