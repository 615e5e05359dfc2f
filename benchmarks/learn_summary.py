"""Figures for the learning-controller study (docs/controller.md, "The bounded policy"; issue 13).

Per `formation fly` run folder, one row: the mean of the 9 Table III IAEs, the worst max
fluctuation, the shape error after the transient, and from one UAV's firmware log
(`firmwareN_sim.tlog`) after the transient:
  ff share      the mean feedforward share ‖u*‖/(‖u^a‖+‖u*‖) of the FORM telemetry rows in that
                log. The simulator forwards every vehicle's FORM rows into it, so this is the
                fleet's mean (as in every table this script has made);
  φ_c, γ_c on limit  the fraction of that UAV's own ticks (HIL_ACTUATOR_CONTROLS controls[4],
                [5]) with the command on its limit. µ is not on the wire, so its saturation is
                not read here.

    python3 benchmarks/learn_summary.py RUN_DIR [RUN_DIR …] [--uav 1]
    python3 benchmarks/learn_summary.py --campaign CAMPAIGN_DIR [--uav 1]

`--campaign` reads a `formation campaign` folder: its results.jsonl rows that are "ok", and for
each (stack "sitl") its run folder under runs/, or (stack "kinematic") the row's own `learning`
figures (tools.campaign.run.learning_figures: every UAV, the recorded samples); it prints, per
controller and value of every swept axis other than the seed, the median [5 %, 95 %] over the
runs of each figure (the campaign report's convention), with the number of runs.
"""
from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from firmware_py.base.errors import UserError  # noqa: E402
from mavlink_bridge import read_tlog  # noqa: E402
from tools.campaign.plan import RESULTS_NAME  # noqa: E402
from tools.campaign.results import read_rows  # noqa: E402

_DFA, _HIL_ACT = 350, 93
# indices in FastMessage.unpacked(), the payload's fields in wire order:
# DEBUG_FLOAT_ARRAY (time_usec, array_id, name, data[58]); HIL_ACTUATOR_CONTROLS (time_usec,
# flags, controls[16], mode)
_FORM_FF_SHARE = 3 + 9  # FORM data[9]
_PHI_C, _GAMMA_C = 2 + 4, 2 + 5  # controls[4], controls[5]


def table_figures(metrics: dict, shape: dict | None) -> dict:
    """mean IAE, worst max fluctuation, shape max of one controller's Table III."""
    iae = [ax["iae"] for u in metrics.values() for ax in u.values()]
    mx = [ax["max_fluctuation"] for u in metrics.values() for ax in u.values()]
    return {"mean_iae": sum(iae) / len(iae), "worst_max": max(mx),
            "shape_max": (shape or {}).get("max_m", math.nan)}


def _table(folder: Path) -> dict:
    m = json.loads((folder / "metrics.json").read_text())
    kinds = [k for k in m if not k.startswith("_") and m[k]]
    k = kinds[0]
    shape = m.get("_shape", {}).get(k, m.get("_shape", {}))
    return {"kind": k, **table_figures(m[k], shape if isinstance(shape, dict) else None)}


def log_figures(folder: Path, uav: int, transient_s: float, phi_max: float,
                gamma_max: float) -> dict:
    """ff share, φ_c and γ_c on limit after the transient, from UAV `uav`'s firmware log."""
    ff = []
    n = sp = sg = 0
    t0_us = transient_s * 1e6
    for _ts, msg in read_tlog(folder / f"firmware{uav}_sim.tlog", lazy=True):
        mid = msg.get_msgId()
        if mid == _DFA:
            if msg.name != "FORM":
                continue
            t = msg.unpacked()
            if t[0] >= t0_us:
                ff.append(t[_FORM_FF_SHARE])
        elif mid == _HIL_ACT and msg.get_srcSystem() == uav:
            t = msg.unpacked()
            if t[0] >= t0_us:
                n += 1
                sp += abs(t[_PHI_C]) >= phi_max * (1 - 1e-6)
                sg += abs(t[_GAMMA_C]) >= gamma_max * (1 - 1e-6)
    return {"ff_share": sum(ff) / len(ff) if ff else math.nan,
            "phi_on_limit": sp / n if n else math.nan, "gamma_on_limit": sg / n if n else math.nan}


def _limits(folder: Path) -> tuple[float, float, float]:
    sc = json.loads((folder / "scenario.json").read_text())
    lim = sc["limits"]
    return (float(sc["scenario"]["transient_s"]), float(lim["phi_max_rad"]),
            float(lim["gamma_max_rad"]))


def _runs(paths: list[str], uav: int) -> None:
    for r in paths:
        if not ((Path(r) / "metrics.json").is_file() and (Path(r) / "scenario.json").is_file()):
            raise SystemExit(f"learn_summary: {r} is not a run folder (no metrics.json and "
                             "scenario.json)")
    print("| run | kind | mean IAE (m·s) | worst max (m) | shape max (m) | ff share | φ_c on limit "
          "| γ_c on limit |")
    print("|---|---|---:|---:|---:|---:|---:|---:|")
    for r in paths:
        f = Path(r)
        t = _table(f)
        lg = log_figures(f, uav, *_limits(f))
        shape = "n/a" if t["shape_max"] != t["shape_max"] else f"{t['shape_max']:.2f}"
        print(f"| {f.name} | {t['kind']} | {t['mean_iae']:.1f} | {t['worst_max']:.2f} | {shape} "
              f"| {lg['ff_share']:.3f} | {lg['phi_on_limit']:.3f} | {lg['gamma_on_limit']:.3f} |")


def _spread(values: list[float], digits: int) -> str:
    v = np.asarray([x for x in values if x == x], dtype=float)
    if not v.size:
        return "n/a"
    lo, med, hi = np.percentile(v, [5, 50, 95])
    return f"{med:.{digits}f} [{lo:.{digits}f}, {hi:.{digits}f}]"


def _campaign(folder: Path, uav: int) -> None:
    path = folder / RESULTS_NAME
    if not path.is_file():
        raise SystemExit(f"learn_summary: no {RESULTS_NAME} in {folder}")
    try:
        rows = read_rows(path)  # the project's reader: a cut last line dropped, corruption named
    except UserError as e:
        raise SystemExit(f"learn_summary: {e}") from None
    ok = [r for r in rows if r.get("status") == "ok" and r.get("metrics")]
    runs = folder / "runs"  # stack sitl only: a kinematic campaign keeps no run folders
    run_dirs = ({p.name.split("-")[-1]: p for p in runs.iterdir() if p.is_dir()}
                if runs.is_dir() else {})
    groups: dict[tuple, list[dict]] = {}
    for r in ok:
        point = {k: v for k, v in r["point"].items() if k != "seed"}
        key = (r["controller"], tuple(sorted(point.items())))
        fig = table_figures(r["metrics"], r.get("shape"))
        if r.get("learning"):  # stack kinematic: the row has them (all UAVs, decimated)
            fig.update(r["learning"])
        elif r["run_id"] in run_dirs:
            d = run_dirs[r["run_id"]]
            fig.update(log_figures(d, uav, *_limits(d)))
        fig["seed"] = r["point"].get("seed")
        groups.setdefault(key, []).append(fig)
    print(f"{folder}: {len(ok)} of {len(rows)} rows ok; median [5 %, 95 %] over the runs")
    # the last three columns come from the run folders' logs: a resumed campaign folder holds
    # only the runs it flew itself, so they count their own runs ("runs with logs")
    print("| controller | point | runs | seeds | mean IAE (m·s) | worst max (m) | shape max (m) "
          "| runs with logs | ff share | φ_c on limit | γ_c on limit |")
    print("|---|---|---:|---|---:|---:|---:|---:|---:|---:|---:|")
    for (ctl, point), figs in sorted(groups.items(), key=lambda kv: (kv[0][1], kv[0][0])):
        seeds = sorted(f["seed"] for f in figs if f["seed"] is not None)
        seed_txt = f"{seeds[0]}–{seeds[-1]}" if seeds else "–"
        cols = [_spread([f["mean_iae"] for f in figs], 1),
                _spread([f["worst_max"] for f in figs], 2),
                _spread([f["shape_max"] for f in figs], 2),
                str(sum("ff_share" in f for f in figs))]
        for k in ("ff_share", "phi_on_limit", "gamma_on_limit"):
            cols.append(_spread([f[k] for f in figs if k in f], 3))
        pt = ", ".join(f"{k} {v}" for k, v in point) or "–"
        print(f"| {ctl} | {pt} | {len(figs)} | {seed_txt} | " + " | ".join(cols) + " |")


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("runs", nargs="*")
    ap.add_argument("--campaign", action="append", default=[],
                    help="a formation campaign folder; repeatable")
    ap.add_argument("--uav", type=int, default=1)
    a = ap.parse_args()
    for folder in a.campaign:
        _campaign(Path(folder), a.uav)
    if a.runs:
        _runs(a.runs, a.uav)
    if not (a.campaign or a.runs):
        ap.error("give run folders or --campaign DIR")


if __name__ == "__main__":
    main()
