"""`formation reproduce NAME|FILE`: fly a paper scenario with the three controllers on model (1).

Runs the in-process kinematic closed loop (`tools.flight.closed_loop`) once per controller, writes
a run folder `runs/<YYYYmmdd-HHMMSS>-<scenario>/` with `scenario.json`, `metrics.json` (Table III,
keyed controller → UAV → axis → {iae, max_fluctuation, offset}; a diverged controller maps to
null, its partial figures and the divergence facts are under `_runs`), `table.txt`, the
decimated time series `series_<controller>.npz` and the PNG plots of Figs. 7–12, prints the table
and shows a progress bar. The controllers fly in parallel, one worker process each
(`tools.flight.parallel`; `--workers`, default the number of cores), each drawing its own figures;
the results are the same bit for bit as flown one after the other (`--workers 1`).
"""
from __future__ import annotations

import os
import sys
import time

from firmware_py.base.errors import UserError
from firmware_py.scenario import (
    CONTROLLERS,
    ScenarioError,
    learning_law,
    load_scenario,
    parse_override,
)


def add_parser(sub) -> None:
    p = sub.add_parser("reproduce", help="reproduce a paper scenario with the three controllers",
                       description=__doc__.splitlines()[0])
    p.add_argument("scenario", metavar="NAME|FILE",
                   help="paper-a, paper-b, or the path of a scenario TOML file")
    p.add_argument("--out", metavar="DIR", default="runs",
                   help="where run folders are created (default: runs)")
    p.add_argument("--controllers", nargs="+", metavar="KIND", default=list(CONTROLLERS),
                   help="controllers to fly: " + ", ".join(CONTROLLERS) + " (default: all)")
    p.add_argument("--duration", metavar="S", type=float, default=None,
                   help="override scenario.duration_s (seconds of simulated flight)")
    p.add_argument("--set", metavar="SECTION.FIELD=VALUE", action="append", default=[],
                   help="override a scenario field (checked like the file); repeatable")
    p.add_argument("--no-plots", action="store_true", help="skip the PNG plots")
    p.add_argument("--workers", metavar="N", type=int, default=None,
                   help="fly the controllers in N worker processes at once (default: the number "
                        "of cores; 1: one after the other in this process)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(func=run)


def _overrides(args) -> dict:
    ov = {}
    for text in args.set:
        name, value = parse_override(text)
        ov[name] = value
    if args.duration is not None:
        ov["scenario.duration_s"] = args.duration
    return ov


def run(args) -> int:
    kinds = _kinds(args.controllers)
    sc = load_scenario(args.scenario, _overrides(args))
    if sc.scenario.backend != "kinematic":
        raise UserError(f"{sc.path}: field 'scenario.backend': expected kinematic for "
                        f"`formation reproduce`, got {sc.scenario.backend!r}")
    if sc.n_ticks < 1:
        raise ScenarioError(f"{sc.path}: field 'scenario.duration_s': expected at least one tick "
                            f"({sc.scenario.tick_us} µs), got {sc.scenario.duration_s!r}")

    from tools.flight.runfolder import RunFolder

    folder = RunFolder.create(sc.scenario.name, args.out)
    folder.write_scenario(sc)
    wall0 = time.perf_counter()
    plot_dir = None if args.no_plots else folder.path
    results, written = _fly_all(sc, kinds, workers=_workers(args.workers),
                                progress=not args.no_progress, plot_dir=plot_dir)
    doc = _metrics_doc(sc, results, time.perf_counter() - wall0)
    folder.write_metrics(doc)
    for kind, res in results.items():  # the decimated time series, for offline analysis
        res.save_series(folder.file(f"series_{kind}.npz"))
    text = _table_text(sc, kinds, results, doc)
    folder.write_text("table.txt", text)
    print(text, end="")

    if plot_dir is not None:
        from tools.analysis.plots import comparison_plots

        written += comparison_plots(results, plot_dir)
        print(f"{len(written)} plots")
    print(f"run folder: {folder}")
    return 1 if any(r.diverged for r in results.values()) else 0


def _workers(asked: int | None) -> int:
    if asked is None:
        return os.cpu_count() or 1
    if asked < 1:
        raise UserError(f"--workers: expected a whole number of processes >= 1, got {asked}")
    return asked


def _kinds(asked: list[str]) -> list[str]:
    for kind in asked:
        if kind not in CONTROLLERS:
            raise UserError(f"--controllers: expected some of {', '.join(CONTROLLERS)}, "
                            f"got {kind!r}")
    return list(dict.fromkeys(asked))  # keep order, drop repeats


def _fly_all(sc, kinds: list[str], *, workers: int, progress: bool,
             plot_dir=None) -> tuple[dict, list]:
    """The closed loop once per controller (and, with `plot_dir`, its figures), under one
    progress bar (ticks of all of them)."""
    from tools.flight.parallel import fly_controllers

    bar = None
    if progress:
        from tqdm import tqdm
        bar = tqdm(total=sc.n_ticks * len(kinds), unit="tick", unit_scale=True,
                   file=sys.stderr, dynamic_ncols=True, desc=" ".join(kinds))
    try:
        results, written = fly_controllers(sc, kinds, workers=workers, plot_dir=plot_dir,
                                           on_ticks=bar.update if bar is not None else None)
        if bar is not None:  # a diverged run stops early: the bar still ends at 100 %
            bar.update(sum(r.n_ticks_planned - r.n_ticks_run for r in results.values()))
    finally:
        if bar is not None:
            bar.close()
    return results, written


def _metrics_doc(sc, results: dict, wall_total_s: float) -> dict:
    """metrics.json: Table III per controller (None for a diverged one, its partial figures
    under `_runs`), the shape error, and the scenario's facts."""
    from tools.analysis.shape import shape_summary

    doc: dict = {}
    runs: dict = {}
    for kind, res in results.items():
        info = res.summary()
        if res.diverged:
            doc[kind] = None
            info["partial_metrics"] = res.metrics
        else:
            doc[kind] = res.metrics
        if kind == "proposed":
            info["learning_law"] = learning_law(sc.esn)
        runs[kind] = info
    doc["_runs"] = runs
    doc["_shape"] = {kind: shape_summary(sc, res.sysids, res.t_s, res.state[:, :, :3],
                                         res.theta_rad)
                     for kind, res in results.items()}
    doc["_scenario"] = {"name": sc.scenario.name, "path": sc.path,
                        "duration_s": sc.scenario.duration_s,
                        "transient_s": sc.scenario.transient_s,
                        "tick_us": sc.scenario.tick_us, "wall_s_total": round(wall_total_s, 3)}
    return doc


def _table_text(sc, kinds: list[str], results: dict, doc: dict) -> str:
    """table.txt: Table III, one line per controller (time, divergence, rejections), the shape."""
    from tools.analysis.metrics import format_table
    from tools.analysis.shape import format_shape

    table = format_table({k: doc[k] for k in kinds},
                         title=f"Table III, {sc.scenario.name} ({sc.scenario.duration_s:g} s, "
                               f"transient {sc.scenario.transient_s:g} s)")
    notes = []
    for kind, res in results.items():
        line = f"{kind}: {res.n_ticks_run * res.tick_us * 1e-6:g} s simulated in {res.wall_s:.1f} s"
        if kind == "proposed":
            line += f"; learning: {doc['_runs']['proposed']['learning_law']}"
        if res.diverged:
            line += (f"; DIVERGED at t = {res.diverged_at_s:.3f} s (UAV{res.diverged_vehicle}, "
                     f"first non-finite: {res.first_nonfinite}, {res.divergence_reason})")
        if any(res.rejected_inputs):
            line += f"; rejected inputs per UAV {res.rejected_inputs}"
        notes.append(line)
    notes += [format_shape(kind, doc["_shape"][kind], sc.scenario.transient_s) for kind in kinds]
    return table + "\n\n" + "\n".join(notes) + "\n"
