"""`formation firmware`: one Pixhawk-style vehicle (or several in one process) on MAVLink.

    formation firmware --sysid N --scenario FILE [--sim URL | --sim-ports-file PATH]
                       [--gcs URL ...] [--reservoir R] [--lockstep|--realtime]
                       [--gc slack|never|default] [--param SECTION.FIELD=VALUE ...]
                       [--duration-s S] [--idle-exit-s S] [--connect-timeout-s S]
                       [--tlog-dir DIR] [--report PATH.json] [--rt-priority P] [-q]

`--sysid 1,2,3` hosts several vehicles in one process (each its own system id, links and loop;
their simulator ports come from the simulator's `--ports-file`). Exit status: 0 done (duration
reached, or the simulator went silent after a flight), 2 bad input (one line on stderr),
130 / 143 stopped by SIGINT / SIGTERM (the perf report is printed either way).
"""
from __future__ import annotations

import argparse
from pathlib import Path


def _sysids(text: str) -> list[int]:
    try:
        ids = [int(t) for t in text.split(",") if t.strip()]
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"expected system ids like 1 or 1,2,3, got {text!r}") from None
    if not ids or any(not 1 <= i <= 250 for i in ids):
        raise argparse.ArgumentTypeError(f"system ids must be 1..250, got {text!r}")
    return ids


def add_parser(subparsers) -> None:
    p = subparsers.add_parser("firmware", help="run the firmware of one UAV (a 2 ms MAVLink loop)",
                              description=__doc__.splitlines()[0])
    p.add_argument("--sysid", type=_sysids, required=True, help="system id (or ids: 1,2,3)")
    p.add_argument("--scenario", required=True, help="scenario name or TOML file")
    p.add_argument("--sim", default=None, metavar="URL",
                   help="simulator link, e.g. udpout:127.0.0.1:4560")
    p.add_argument("--sim-ports-file", type=Path, default=None,
                   help="the simulator's ports file (needed for several --sysid values)")
    p.add_argument("--gcs", action="append", default=[], metavar="URL",
                   help="ground-station link, e.g. udpout:127.0.0.1:14550; repeatable")
    p.add_argument("--reservoir", type=int, default=None, help="override esn.reservoir")
    pace = p.add_mutually_exclusive_group()
    pace.add_argument("--lockstep", dest="pacing", action="store_const", const="lockstep",
                      help="one tick per simulator state (default)")
    pace.add_argument("--realtime", dest="pacing", action="store_const", const="realtime",
                      help="absolute 2 ms deadlines on the monotonic clock")
    p.set_defaults(pacing="lockstep")
    p.add_argument("--gc", dest="gc_mode", choices=("slack", "never", "default"), default="slack",
                   help="garbage collector: frozen + gen-0 in slack time (default), frozen and "
                        "never collected, or Python's default")
    p.add_argument("--param", action="append", default=[], metavar="SECTION.FIELD=VALUE",
                   help="override a scenario field; repeatable")
    p.add_argument("--duration-s", type=float, default=None,
                   help="stop at this simulated time (default: run until the simulator stops)")
    p.add_argument("--idle-exit-s", type=float, default=5.0,
                   help="exit when the simulator has been silent this long after a flight "
                        "(0 = never: whoever started the firmware stops it, as `formation fly` "
                        "does)")
    p.add_argument("--connect-timeout-s", type=float, default=0.0,
                   help="give up when no simulator state came in this long (0 = wait for ever)")
    p.add_argument("--tlog-dir", type=Path, default=None, help="one .tlog per link in this folder")
    p.add_argument("--signing-key", default=None, help="MAVLink 2 signing key file")
    p.add_argument("--rt-priority", type=int, default=0, metavar="P",
                   help="run the loop under SCHED_FIFO priority P (1..99; needs the privilege; "
                        "default 0 = the normal scheduler)")
    p.add_argument("--report", type=Path, default=None, help="write the perf report as JSON")
    p.add_argument("-q", "--quiet", action="store_true", help="no STATUSTEXT echo on stderr")
    p.set_defaults(func=run)


def run(args) -> int:
    from firmware_py.base.errors import UserError
    from firmware_py.base.output_files import check_folder
    from firmware_py.runtime.app import run_firmware
    from firmware_py.scenario import load_scenario, parse_override
    from tools.analysis.pixhawk_fit import fit_lines

    if args.sim is not None and args.sim_ports_file is not None:
        raise UserError("give --sim or --sim-ports-file, not both")
    if args.duration_s is not None and not args.duration_s > 0:
        raise UserError(f"--duration-s {args.duration_s}: expected a positive number")
    if not args.idle_exit_s >= 0:
        raise UserError(f"--idle-exit-s {args.idle_exit_s}: expected >= 0 (0 = never)")
    if args.connect_timeout_s < 0:
        raise UserError(f"--connect-timeout-s {args.connect_timeout_s}: expected >= 0")
    if not 0 <= args.rt_priority <= 99:
        raise UserError(f"--rt-priority {args.rt_priority}: expected 0..99")
    overrides = dict(parse_override(t) for t in args.param)
    if args.reservoir is not None:
        overrides["esn.reservoir"] = args.reservoir
    scenario = load_scenario(args.scenario, overrides)
    if args.tlog_dir is not None:
        check_folder(args.tlog_dir, "--tlog-dir")
    if args.report is not None:
        check_folder(args.report.parent, f"--report {args.report}")
    return run_firmware(scenario, args.sysid, sim_url=args.sim,
                        sim_ports_file=args.sim_ports_file, gcs_urls=args.gcs,
                        pacing=args.pacing, gc_mode=args.gc_mode, tlog_dir=args.tlog_dir,
                        duration_s=args.duration_s, idle_exit_s=args.idle_exit_s or None,
                        connect_timeout_s=args.connect_timeout_s or None,
                        report_path=args.report, quiet=args.quiet,
                        signing_key=args.signing_key, rt_priority=args.rt_priority,
                        report_lines=lambda: fit_lines(scenario))
