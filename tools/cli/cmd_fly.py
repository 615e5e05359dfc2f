"""`formation fly [SCENARIO]`: fly a formation in SITL over real processes, leave a run folder.

    formation fly [SCENARIO] [--realtime] [--controller proposed|backstepping|dob] [--gcs URL]
                  [--duration S] [--set SECTION.FIELD=VALUE …] [--out DIR] [--timeout S]
                  [--no-progress] [--speed-factor F] [--firmware-processes K]

With no argument it flies `jsbsim-b`: the paper's coordinated-turn formation (Scenario B) on three
JSBSim aircraft, in lockstep. The simulator and one firmware per UAV run as processes; every one of
them is stopped at the end, on Ctrl-C and when any of them crashes. The run folder
`runs/<time>-<scenario>/` gets the .tlog of every link, the ground truth, metrics.json (Table III
per UAV and axis, deadline misses, link counters), plots, a Tacview ACMI file and status.json
(`complete`, or `incomplete` with the reason, keeping what was recorded). `--timeout S` stops a
flight still going after S seconds of wall time (incomplete, "timed out after S s (wall)").
Exit status: 0 complete; 1 incomplete (a process failed, or timed out); 130 interrupted;
2 bad input.
"""
from __future__ import annotations

import math

from firmware_py.scenario import CONTROLLERS, parse_override


def add_parser(sub) -> None:
    p = sub.add_parser("fly", help="fly a formation in SITL (simulator + one firmware per UAV)",
                       description=__doc__.splitlines()[0])
    p.add_argument("scenario", nargs="?", default="jsbsim-b",
                   help="scenario name or TOML file (default: jsbsim-b, the coordinated turn)")
    p.add_argument("--realtime", action="store_true",
                   help="pace by the clock (2 ms deadlines) instead of lockstep")
    p.add_argument("--speed-factor", type=float, default=0.0, metavar="F",
                   help="lockstep at most F times real time, e.g. 1 to watch it in a ground "
                        "station as it would fly (PX4's PX4_SIM_SPEED_FACTOR; default: as fast "
                        "as the machine allows)")
    p.add_argument("--controller", choices=CONTROLLERS, default=None,
                   help="formation controller (default: the scenario's controller.kind)")
    p.add_argument("--gcs", action="append", default=[], metavar="URL",
                   help="let a ground station watch, e.g. udpout:127.0.0.1:14550; repeatable")
    p.add_argument("--duration", type=float, default=None, metavar="S",
                   help="override scenario.duration_s (seconds of simulated flight)")
    p.add_argument("--set", action="append", default=[], metavar="SECTION.FIELD=VALUE",
                   help="override a scenario field (checked like the file); repeatable")
    p.add_argument("--out", default="runs", metavar="DIR",
                   help="where run folders are created (default: runs)")
    p.add_argument("--run-dir", default=None, metavar="DIR",
                   help="use exactly this folder instead of a new one under --out")
    # A string here, checked in run(): a bad value is one line, not argparse's usage message.
    p.add_argument("--timeout", default=None, metavar="S",
                   help="stop the flight after S seconds of wall time (default: no limit)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument("--firmware-processes", type=int, default=None, metavar="K",
                   help="host the vehicles in K firmware processes (default: one per vehicle, "
                        "as one autopilot per aircraft; the same flight either way; in lockstep "
                        "on 2 cores K = 2 is faster at N = 10)")
    p.set_defaults(func=run)


def _fmt(x) -> str:
    return "n/a" if x is None or (isinstance(x, float) and not math.isfinite(x)) else f"{x:.3g}"


def _print_rows(metrics: dict, indent: str = "  ") -> None:
    """One line per UAV of a Table III ({sysid: {axis: {...}}}): IAE and max |e| per axis."""
    for sysid, axes in metrics.items():
        print(f"{indent}UAV{sysid}: IAE x/y/z " + " / ".join(_fmt(axes[a]["iae"]) for a in "xyz")
              + " m·s, max |e| " + " / ".join(_fmt(axes[a]["max_fluctuation"]) for a in "xyz")
              + " m")


def _fmt_us(x) -> str:
    return "n/a" if x is None else f"{x:.0f} µs"


def run(args) -> int:
    from firmware_py.base.errors import UserError
    from tools.flight.fly import fly_scenario

    timeout_s = None
    if args.timeout is not None:
        try:
            timeout_s = float(args.timeout)
        except ValueError:
            raise UserError(f"--timeout: expected a positive number of seconds, got "
                            f"{args.timeout!r}") from None
    from mavlink_bridge.transport import parse_url

    for url in args.gcs:  # checked here: the simulator would refuse it after the run had started
        parse_url(url)
    overrides = dict(parse_override(t) for t in args.set)
    if args.duration is not None:
        overrides["scenario.duration_s"] = args.duration
    res = fly_scenario(args.scenario, args.controller, args.run_dir, lockstep=not args.realtime,
                       gcs=args.gcs, progress=not args.no_progress, overrides=overrides,
                       runs_root=args.out, timeout_s=timeout_s,
                       firmware_processes=args.firmware_processes,
                       speed_factor=args.speed_factor)
    print(f"formation fly: {res.scenario_name} · {res.controller}: {res.status}"
          + (f" ({res.reason})" if res.reason else ""))
    if res.learning_law:
        print(f"  learning: {res.learning_law}")
    if res.metrics:
        _print_rows(res.metrics)
    if res.metrics and res.table_note:
        print(f"  {res.table_note}:")
        if res.own_metrics:
            _print_rows(res.own_metrics, indent="    ")
    if res.shape:
        print(f"  formation shape error max {_fmt(res.shape['max_m'])} m after the transient, "
              f"{_fmt(res.shape['final_m'])} m at the end (positions against one common "
              "formation; Table III's e_i is against each UAV's own θ_i)")
        if res.shape.get("left"):
            print(f"  among the UAVs still flying the formation: max "
                  f"{_fmt(res.shape['flying_max_m'])} m after the transient, "
                  f"{_fmt(res.shape['flying_final_m'])} m at the end (metrics.json _shape)")
    fly = res.summary or {}
    if fly:
        print(f"  deadline misses {fly.get('deadline_misses_total')}; "
              + "; ".join(f"UAV{s}: answers {((v.get('simulator_link') or {}).get('answers'))}, "
                          f"rejected {((v.get('simulator_link') or {}).get('rejected_messages'))}"
                          for s, v in fly.get("vehicles", {}).items()))
    if res.real_time_factor is not None:
        print(f"  real-time factor {res.real_time_factor:g}× (simulated s per wall s of the "
              "simulator's run; status.json real_time_factor)")
    cpu = res.cpu_us_per_vehicle_tick or {}
    if cpu.get("simulator") is not None or cpu.get("firmware") is not None:
        print(f"  CPU per vehicle and tick: simulator {_fmt_us(cpu.get('simulator'))}, "
              f"firmware {_fmt_us(cpu.get('firmware'))} (status.json cpu_us_per_vehicle_tick)")
    print(f"run folder: {res.run_dir}")
    if res.interrupted:
        return 130
    return 0 if res.ok else 1
