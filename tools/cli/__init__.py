"""The `formation` command: one subcommand per job, each in its own module
`tools/cli/cmd_<name>.py`.

Each subcommand module defines `add_parser(subparsers)` (registers its arguments and sets
`func=run`) and `run(args) -> int` (the exit status). Expected failures (a bad scenario, a port in
use, a corrupt log) raise `firmware_py.base.errors.UserError` or `ScenarioError` and are printed
here as one line on stderr with exit status 2; nothing the user did wrong ends in a traceback.

The subcommand modules import the heavy layers (numpy, pymavlink, JSBSim, matplotlib) inside
`run()`, not at their top: building the parser imports every one of them, and `formation --help`
would otherwise take a second instead of 0.4 s. Everywhere else imports sit at module top.
"""
from __future__ import annotations

import argparse
import atexit
import importlib
import os
import signal
import sys

# Subcommand name -> module.
SUBCOMMANDS = {
    "fly": "tools.cli.cmd_fly",
    "sim": "tools.cli.cmd_sim",
    "firmware": "tools.cli.cmd_firmware",
    "replay": "tools.cli.cmd_replay",
    "timing": "tools.cli.cmd_timing",
    "report": "tools.cli.cmd_report",
    "compare": "tools.cli.cmd_compare",
    "reproduce": "tools.cli.cmd_reproduce",
    "campaign": "tools.cli.cmd_campaign",
    "campaign-report": "tools.cli.cmd_campaign_report",
}


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="formation",
        description="Fly, replay, time and reproduce learning-based fixed-wing formation "
                    "controllers in software-in-the-loop (JSBSim + MAVLink).")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for module_name in SUBCOMMANDS.values():
        importlib.import_module(module_name).add_parser(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    from firmware_py.base.errors import UserError
    from firmware_py.scenario import ScenarioError

    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "func", None):
        parser.print_help()
        return 2
    try:
        return int(args.func(args) or 0)
    except (UserError, ScenarioError) as exc:
        print(f"formation {args.command}: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"formation {args.command}: interrupted", file=sys.stderr)
        return 130


def run_process() -> None:
    """The `formation` process (the console script and `python3 -m tools`): `main`, then exit
    with its status.

    A supervisor's SIGINT or SIGTERM can reach a command that has just finished on its own (a
    simulator at its scenario's end while `formation fly` or a test stops the flight). Once
    `main` has returned, its work and files are done, so such a late stop ends the process at
    once with `main`'s own status. Without this, the interpreter's shutdown takes it as a
    KeyboardInterrupt with a traceback, or dies on it once its signal module has put SIGINT
    back to the default action (exit -2; SIGTERM: -15), and the supervisor reads a finished
    flight as a killed one."""
    atexit.register(_ignore_late_stops)  # registered first, so it runs after every other one
    status = main()

    def exit_with_status(signum, frame):
        for stream in (sys.stdout, sys.stderr):
            try:
                stream.flush()
            except (OSError, ValueError, RuntimeError):  # closed, or caught mid-write
                pass
        os._exit(status)

    for s in (signal.SIGINT, signal.SIGTERM):
        signal.signal(s, exit_with_status)
    sys.exit(status)


def _ignore_late_stops() -> None:
    """The last atexit callback: from here on only the interpreter's own finalisation is left,
    which would reset a Python-level handler to the default action (kill) but keeps SIG_IGN."""
    for s in (signal.SIGINT, signal.SIGTERM):
        signal.signal(s, signal.SIG_IGN)


if __name__ == "__main__":
    run_process()
