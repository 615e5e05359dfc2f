"""`formation replay LOG.tlog`: re-execute a logged flight through a fresh firmware, or play \
it back.

    formation replay LOG.tlog [--sysid N] [--param NAME=VALUE …] [--scenario FILE] [--no-progress]
    formation replay LOG.tlog --to URL [--speed X] [--seconds S] [--no-progress]
    (both: [--out DIR | --run-dir DIR] [--json PATH])

Re-execution (default): the simulator-to-firmware messages of one vehicle are fed, in order and
on the log's clock, to a fresh firmware with the logged parameters (the run folder's scenario and
the log's PARAM_SETs), at full speed; its actuator messages are compared with the logged ones.
With no --param every one must be reproduced exactly (exit 0), else the first differing tick is
named (exit 1). With --param NAME=VALUE (a MAVLink id such as FORM_K1, or a scenario field such
as esn.sigma) the new outputs (per channel: mean, max |·|, and the max and RMS of new − logged)
and the tracking-error metrics are shown beside the logged ones. Use the firmware's own log
(`firmwareN_sim.tlog`) for an exact re-execution: it holds what the firmware received, in the
order and at the time it did.

Playback (--to): the log's messages go to a ground station at X times real time, with their
original spacing. A damaged log is replayed as far as it can be, then one line names the byte
offset and the reason (exit 1).

Both show a progress bar on stderr (log messages done of the log's; `--no-progress`: none); what
goes to stdout is the same either way.

Both leave a run folder `runs/<time>-replay-<log stem>/` (`--out DIR`: its parent; `--run-dir
DIR`: exactly this folder), made once the input is checked (bad input, exit 2, makes none):
replay.json (what --json PATH also gets), table.txt (the printed report; for a re-execution with the
comparison of outputs and tracking errors), status.json (`complete`, or `incomplete` with the
reason: the damaged log's offset, an error, "interrupted"), and for a re-execution outputs.npz
(the logged and the re-executed actuator series, tools.flight.replay.output_series) and outputs.png.
The last line on stdout is `run folder: PATH`.
"""
from __future__ import annotations

import sys
from pathlib import Path

from firmware_py.base.errors import UserError


def add_parser(sub) -> None:
    p = sub.add_parser("replay",
                       help="re-execute a .tlog through a fresh firmware, or play it back",
                       description=__doc__.splitlines()[0])
    p.add_argument("log", metavar="LOG.tlog",
                   help="a .tlog (ideally a run folder's firmwareN_sim.tlog)")
    p.add_argument("--sysid", type=int, default=None, metavar="N",
                   help="the vehicle to re-execute (default: the log's only one)")
    p.add_argument("--param", action="append", default=[], metavar="NAME=VALUE",
                   help="change a parameter for the re-execution; repeatable")
    p.add_argument("--scenario", default=None, metavar="FILE",
                   help="the flight's scenario (default: scenario.toml of the log's run folder)")
    p.add_argument("--to", default=None, metavar="URL",
                   help="play the log back to this link (e.g. udpout:127.0.0.1:14550)")
    p.add_argument("--speed", type=float, default=1.0, metavar="X",
                   help="playback speed, times real time (default 1)")
    p.add_argument("--seconds", type=float, default=None, metavar="S",
                   help="playback: only the first S seconds of the log")
    p.add_argument("--json", default=None, metavar="PATH",
                   help="also write the result as JSON to PATH (the run folder's replay.json)")
    p.add_argument("--out", default="runs", metavar="DIR",
                   help="where run folders are created (default: runs)")
    p.add_argument("--run-dir", default=None, metavar="DIR",
                   help="use exactly this folder instead of a new one under --out")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(func=run)


class _Bar:
    """A tqdm bar on stderr fed with absolute counts (`progress(done, total)` of
    tools.flight.replay); it clears itself when closed, so stderr keeps only the result lines."""

    def __init__(self, desc: str) -> None:
        self.desc = desc
        self.bar = None

    def __call__(self, done: int, total: int) -> None:
        if self.bar is None:
            from tqdm import tqdm

            self.bar = tqdm(total=total, unit="msg", unit_scale=True, file=sys.stderr,
                            dynamic_ncols=True, leave=False, desc=self.desc)
        if done > self.bar.n:
            self.bar.update(done - self.bar.n)

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()


def run(args) -> int:
    from tools.flight.replay import (
        find_scenario,
        param_overrides,
        pick_vehicle,
        read_log,
        reexecution_scenario,
    )
    from tools.flight.runfolder import RunFolder, RunStatus

    if not (args.speed > 0 and args.speed < 1e6):
        raise UserError(f"--speed {args.speed}: expected a positive number")
    if args.to is not None and args.scenario is not None:
        raise UserError("--scenario is for re-execution; a playback sends the log as it is")
    if args.to is not None and args.param:
        raise UserError("--param is for re-execution; it cannot change a playback")
    # A --scenario given is checked before the log is read (seconds for a long flight's log), so a
    # bad file is refused at once and by its own name, whatever the log holds.
    given_sc = find_scenario(Path(args.log), args.scenario) if args.scenario is not None else None
    log = read_log(args.log)
    doc: dict = {"log": str(log.path), "records": log.records, "decoded": log.decoded,
                 "undecoded": sum(log.undecoded.values()), "log_error": log.error_line()}
    info: dict = {"command": "replay", "log": str(log.path)}
    if args.to is None:
        if not log.vehicles and log.error_line():
            # Nothing replayable, and the log is damaged: the damage is the one-line reason.
            raise UserError(f"{log.error_line()}; nothing to re-execute")
        sysid = pick_vehicle(log, args.sysid)
        sc = given_sc if given_sc is not None else find_scenario(log.path, None)
        overrides = param_overrides(args.param)
        reexecution_scenario(sc, sysid, overrides)  # refused here, before a folder is made
        info.update(mode="re-execution", sysid=sysid, overrides=overrides)
    else:
        info.update(mode="playback", to=args.to, speed=args.speed)
    # Only now, with every input checked: a refused command leaves no folder behind.
    folder = RunFolder.open(args.run_dir, f"replay-{Path(args.log).stem}", args.out)
    with RunStatus(folder, **info) as st:
        if args.to is not None:
            status, lines = _playback(args, log, doc)
        else:
            status, lines = _reexecute(args, log, sysid, sc, overrides, doc, folder)
        folder.write_text("table.txt", "\n".join(lines) + "\n")
        folder.write_json("replay.json", doc)
        # The damaged log's reason (offset) marks the folder: what it holds is only what could
        # be read before and around the damage.
        st.finish("incomplete" if log.error_line() else "complete", log.error_line(),
                  verdict=doc.get("verdict"), exact=doc.get("exact"))
    if args.json:
        # The same document as replay.json, byte for byte (NaN written as null: valid JSON).
        try:
            Path(args.json).write_bytes(folder.file("replay.json").read_bytes())
        except OSError as exc:
            raise UserError(f"--json {args.json}: cannot write: {exc.strerror or exc}") from None
    print(f"run folder: {folder}")
    if log.error_line():
        print(f"formation replay: {log.error_line()}", file=sys.stderr)
        return 1
    return status


def _emit(lines: list[str], text: str) -> None:
    """Print a report line and keep it for the run folder's table.txt."""
    print(text)
    lines.append(text)


def _playback(args, log, doc: dict) -> tuple[int, list[str]]:
    from tools.flight.replay import playback

    lines: list[str] = []
    bar = None if args.no_progress else _Bar(f"playback {args.speed:g}x")
    try:
        res = playback(log, args.to, args.speed, max_s=args.seconds, progress=bar)
    finally:
        if bar is not None:
            bar.close()
    _emit(lines, f"formation replay: sent {res.sent} messages spanning {res.log_span_s:.3f} s "
                 f"of the log in {res.wall_s:.3f} s ({args.speed:g}x); worst lateness "
                 f"{res.worst_late_s * 1e3:.1f} ms"
          + (f" ({sum(log.undecoded.values())} of them of other dialects, sent as they are)"
             if log.undecoded else ""))
    doc["playback"] = res.__dict__
    return 0, lines


def _reexecute(args, log, sysid: int, sc, overrides: dict, doc: dict,
               folder) -> tuple[int, list[str]]:
    from tools.flight.replay import (
        comparison_table,
        output_differences,
        output_series,
        reexecute,
        tracking_metrics,
    )

    lines: list[str] = []
    status = 0
    bar = None if args.no_progress else _Bar(f"replay vehicle {sysid}")
    try:
        rep = reexecute(log, sysid, sc, overrides=overrides, progress=bar)
    finally:
        if bar is not None:
            bar.close()
    _emit(lines, f"formation replay: {rep.states_fed} states of vehicle {sysid} fed "
                 f"({rep.timer_ticks} timer ticks, {rep.reanswers} re-answers) in "
                 f"{rep.wall_s:.2f} s: {rep.flown_s:g} s of flight, real-time factor "
                 f"{rep.real_time_factor:.1f}× ({rep.cpu_s:.2f} s CPU, "
                 f"{rep.cpu_us_per_state:.0f} µs per state)")
    tm, diffs = tracking_metrics(rep), output_differences(rep)
    table = comparison_table(rep, tm, diffs)
    if overrides:
        _emit(lines, "with " + ", ".join(f"{k}={v}" for k, v in overrides.items()) + ":")
        _emit(lines, table)
        _emit(lines, rep.verdict().replace("DIFFERS", "differs", 1))
    else:
        _emit(lines, rep.verdict())
        if not rep.exact:
            status = 1
        lines += ["", table]  # the folder keeps the comparison; stdout stays the verdict
    doc.update({"sysid": sysid, "states_fed": rep.states_fed, "exact": rep.exact,
                "flown_s": rep.flown_s, "wall_s": round(rep.wall_s, 3),
                "real_time_factor": round(rep.real_time_factor, 3),
                "cpu_s": round(rep.cpu_s, 3), "cpu_us_per_state": round(rep.cpu_us_per_state, 1),
                "first_diff": rep.first_diff, "logged": len(rep.logged),
                "replayed": len(rep.replayed), "verdict": rep.verdict(),
                "overrides": overrides, "tracking_error": tm, "output_differences": diffs})
    series = output_series(rep)
    folder.write_npz("outputs.npz", **series)
    from tools.analysis.plots import replay_outputs

    what = (", ".join(f"{k}={v}" for k, v in overrides.items()) if overrides
            else "no parameter changed")
    replay_outputs(series, folder.path, f"{log.path.name} · vehicle {sysid} · {what}")
    return status, lines
