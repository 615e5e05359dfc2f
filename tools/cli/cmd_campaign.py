"""`formation campaign SPEC.toml`: run every combination of a spec's swept axes × controllers.

Rows go to DIR/results.jsonl as runs finish; `--resume DIR` runs only the runs without a row.
Runs on a local process pool, or on an existing Dask cluster with `--scheduler tcp://HOST:PORT`.
`--run-timeout S` (or the spec's `campaign.run_timeout_s`) stops a run still going after S seconds
of wall time and records it as `timeout`. `--keep-tlogs all|failed|none` (or the spec's
`campaign.keep_tlogs`) says which SITL runs keep their MAVLink logs. See docs/campaign.md for the
spec format.
"""
from __future__ import annotations

import argparse
import sys

from firmware_py.base.errors import UserError


def add_parser(sub) -> None:
    p = sub.add_parser("campaign", help="Monte Carlo sweep over seeds, disturbances, gains, "
                       "controllers (local pool or Dask cluster)",
                       description=__doc__.splitlines()[0])
    p.add_argument("spec", nargs="?", help="campaign spec (TOML); optional with --resume")
    p.add_argument("--scheduler", metavar="ADDRESS",
                   help="an existing Dask scheduler (tcp://HOST:PORT); default: local processes")
    p.add_argument("--workers", type=int, metavar="N",
                   help="local worker processes (default: the number of cores)")
    p.add_argument("--resume", metavar="DIR", help="continue the campaign in DIR: run only the "
                   "runs without a row in DIR/results.jsonl")
    p.add_argument("--out", metavar="DIR",
                   help="campaign folder (default: runs/campaign-NAME-UTCSTAMP)")
    # Parsed here, not by argparse's type=float, so a bad value is one line like the others.
    p.add_argument("--run-timeout", metavar="S", help="stop a run after S seconds of wall time "
                   "and record it as timeout (overrides the spec's campaign.run_timeout_s; "
                   "default: the spec's, else no limit)")
    p.add_argument("--keep-tlogs", metavar="WHICH", help="stack sitl: which runs keep their "
                   "MAVLink logs (*.tlog, ~90 %% of a run folder): all, failed (only the runs "
                   "that are not ok) or none (overrides the spec's campaign.keep_tlogs; "
                   "default: the spec's, else all)")
    p.add_argument("--dry-run", action="store_true",
                   help="check the spec and every run's scenario, print the plan, run nothing")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from tools import campaign

    run_timeout_s = None
    if args.run_timeout is not None:
        try:
            run_timeout_s = float(args.run_timeout)
        except ValueError:
            run_timeout_s = None
        if run_timeout_s is None or not campaign.is_timeout_s(run_timeout_s):
            raise UserError(f"--run-timeout: expected a positive number of seconds, got "
                            f"{args.run_timeout!r}")
    if args.workers is not None and args.workers < 1:
        raise UserError(f"--workers: expected 1 or more, got {args.workers}")
    if args.scheduler is not None and args.workers is not None:
        raise UserError("--workers sizes the local pool; with --scheduler the cluster's own "
                        "workers run the campaign: give one of them")
    if args.scheduler is not None and "://" not in args.scheduler:
        raise UserError(f"--scheduler: expected an address like tcp://HOST:PORT, got "
                        f"{args.scheduler!r}")
    if args.resume:
        if args.out:
            raise UserError("--out and --resume: give one (a resumed campaign stays in its DIR)")
        plan = campaign.load_campaign_dir(args.resume, args.spec)
        out = args.resume
    else:
        if not args.spec:
            raise UserError("a campaign SPEC.toml is needed (or --resume DIR)")
        plan = campaign.load_plan(args.spec)
        out = args.out or str(campaign.default_out_dir(plan))

    axes = ", ".join(f"{a.name} ({len(a.values)})" for a in plan.axes) or "no axes"
    limit_s = run_timeout_s if run_timeout_s is not None else plan.run_timeout_s
    limit = f"; {limit_s:g} s per run at most" if limit_s is not None else ""
    keep = (plan.keep_tlogs if args.keep_tlogs is None
            else campaign.check_keep_tlogs(plan, args.keep_tlogs))
    logs = {"all": "", "failed": "; tlogs kept for the runs that are not ok only",
            "none": "; no run keeps its tlogs"}[keep]
    print(f"campaign {plan.name}: {len(plan.runs)} runs = {len(plan.controllers)} controllers × "
          f"{axes}; stack {plan.stack}; scenario {plan.scenario_where}{limit}{logs}",
          file=sys.stderr)
    if args.dry_run:
        return 0
    from tools.flight.procs import signals_as_interrupt

    try:
        # `kill PID` (SIGTERM, as a batch scheduler stops a job) and SIGHUP take the Ctrl-C path:
        # the pool is shut down and the resume line printed.
        with signals_as_interrupt():
            outcome = campaign.run_campaign(plan, out, workers=args.workers,
                                            scheduler=args.scheduler, resume=bool(args.resume),
                                            progress=not args.no_progress,
                                            run_timeout_s=run_timeout_s,
                                            keep_tlogs=args.keep_tlogs)
    except KeyboardInterrupt:
        print(f"campaign {plan.name}: stopped; every finished run is in {out}/"
              f"{campaign.RESULTS_NAME}; continue with: formation campaign --resume {out}"
              + (f" --keep-tlogs {args.keep_tlogs}" if args.keep_tlogs is not None else ""),
              file=sys.stderr)
        raise
    rate = (len(outcome.executed) / outcome.wall_s * 60.0) if outcome.wall_s > 0 else 0.0
    print(f"campaign {plan.name}: {len(outcome.executed)} runs in {outcome.wall_s:.1f} s "
          f"({rate:.1f} runs/min): {outcome.n_ok} ok, {outcome.n_diverged} diverged, "
          f"{outcome.n_failed} failed, {outcome.n_timeout} timed out; {outcome.n_skipped} already "
          f"done", file=sys.stderr)
    print(outcome.out_dir)
    return 0
