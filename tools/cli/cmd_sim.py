"""`formation sim`: the simulator process (sitl.sim) for one scenario.

    formation sim --scenario FILE [--backend jsbsim|kinematic] [--lockstep|--realtime]
                  [--base-port P] [--ports-file PATH] [--gcs URL ...] [--truth PATH.npz]
                  [--truth-every K] [--tlog-dir DIR] [--duration-s S] [--connect-timeout-s S]
                  [--param SECTION.FIELD=VALUE ...] [--summary PATH.json]
                  [--started-file PATH.json] [--speed-factor F]
                  [--pause-at S ...]

Exit status: 0 the scenario's end time was reached; 1 a fatal fault (a vehicle crashed or went
non-finite, or a vehicle timed out with sitl.on_timeout = "stop"); 2 bad input (scenario, port in
use, unknown aircraft, trim failure: one line on stderr); 130 / 143 stopped by SIGINT / SIGTERM
(a clean exit: the truth file, tlogs and summary are written).
"""
from __future__ import annotations

import logging
import sys
from pathlib import Path


def add_parser(subparsers) -> None:
    p = subparsers.add_parser("sim", help="run the multi-UAV simulator (JSBSim or kinematic)",
                              description=__doc__.splitlines()[0])
    p.add_argument("--scenario", required=True, help="scenario name or TOML file")
    p.add_argument("--backend", choices=("jsbsim", "kinematic"), default=None,
                   help="default: the scenario's scenario.backend")
    pace = p.add_mutually_exclusive_group()
    pace.add_argument("--lockstep", dest="pacing", action="store_const", const="lockstep",
                      help="step when every vehicle answered (default)")
    pace.add_argument("--realtime", dest="pacing", action="store_const", const="realtime",
                      help="absolute 2 ms deadlines on the monotonic clock")
    p.set_defaults(pacing="lockstep")
    p.add_argument("--base-port", type=int, default=None,
                   help="vehicle i listens on udpin 127.0.0.1:(P+i); 0 = any free port "
                        "(default: the scenario's sitl.base_port, 4560)")
    p.add_argument("--ports-file", type=Path, default=None,
                   help='write {"vehicles": {"SYSID": PORT}} here once bound')
    p.add_argument("--gcs", action="append", default=[], metavar="URL",
                   help="forward telemetry to this link too (e.g. udpout:127.0.0.1:14550); "
                        "repeatable")
    p.add_argument("--truth", type=Path, default=None, help="ground truth to this .npz file")
    p.add_argument("--truth-every", type=int, default=1, help="record every K-th tick (default 1)")
    p.add_argument("--tlog-dir", type=Path, default=None, help="one .tlog per link in this folder")
    p.add_argument("--duration-s", type=float, default=None,
                   help="stop after this much simulated time (default: scenario.duration_s)")
    p.add_argument("--connect-timeout-s", type=float, default=0.0,
                   help="give up when a firmware's first HEARTBEAT has not come "
                        "(0 = wait for ever)")
    p.add_argument("--param", action="append", default=[], metavar="SECTION.FIELD=VALUE",
                   help="override a scenario field; repeatable")
    p.add_argument("--summary", type=Path, default=None, help="write the run's counters as JSON")
    p.add_argument("--started-file", type=Path, default=None,
                   help="write this JSON file once every vehicle's HEARTBEAT has been heard, "
                        "before the first state (a supervisor's sign that the flight began)")
    p.add_argument("--speed-factor", type=float, default=0.0, metavar="F",
                   help="lockstep at most F times real time (PX4's PX4_SIM_SPEED_FACTOR; "
                        "default 0: as fast as the machine allows)")
    p.add_argument("--pause-at", type=float, action="append", default=[], metavar="S",
                   help="lockstep: stop (SIGSTOP) when the flight's clock reaches S s, before "
                        "that tick's states; SIGCONT resumes; repeatable")
    p.add_argument("-q", "--quiet", action="store_true", help="only warnings and the final line")
    p.set_defaults(func=run)


def run(args) -> int:
    from firmware_py.base.errors import UserError
    from firmware_py.scenario import load_scenario, parse_override
    from sitl.sim import run_sim

    logging.basicConfig(level=logging.WARNING if args.quiet else logging.INFO,
                        format="formation sim: %(message)s", stream=sys.stderr)
    if args.base_port is not None and not 0 <= args.base_port <= 65535:
        raise UserError(f"--base-port {args.base_port}: expected 0..65535")
    if args.duration_s is not None and not args.duration_s > 0:
        raise UserError(f"--duration-s {args.duration_s}: expected a positive number")
    if args.connect_timeout_s < 0:
        raise UserError(f"--connect-timeout-s {args.connect_timeout_s}: expected >= 0")
    overrides = dict(parse_override(t) for t in args.param)
    scenario = load_scenario(args.scenario, overrides)
    result = run_sim(scenario, backend_name=args.backend, pacing=args.pacing,
                     base_port=args.base_port, ports_file=args.ports_file, gcs_urls=args.gcs,
                     truth_path=args.truth, truth_every=args.truth_every, tlog_dir=args.tlog_dir,
                     duration_s=args.duration_s, connect_timeout_s=args.connect_timeout_s,
                     summary_path=args.summary, started_path=args.started_file,
                     speed_factor=args.speed_factor, pause_at_s=args.pause_at)
    c = result.counters
    bad = sum(v["rejected_messages"] + v["rejected_values"] + v["clamped_values"]
              for v in c.get("vehicles", {}).values())
    extra = ""
    if "realtime" in c:
        r = c["realtime"]
        extra = (f", late ticks {r['late_ticks']}/{r['ticks']} (> {r['late_threshold_us']:g} µs), "
                 f"worst {r['worst_late_us']:.0f} µs")
    print(f"formation sim: {result.reason}: {result.ticks} ticks, "
          f"t = {result.time_usec / 1e6:.3f} s "
          f"in {result.wall_s:.2f} s wall ({result.realtime_factor:.1f}x real time), "
          f"{bad} bad commands{extra}; exit {result.status}", file=sys.stderr)
    return result.status
