"""Two campaigns of the same seeds, compared seed by seed (issue 12: "Table III no worse").

A change to a closed loop moves every Table III figure a little, both ways, and one flight per
setting cannot tell a systematic change from the spread of the gusts. Flown over the same seeds
before and after, each seed is a pair, and the question becomes: over the seeds, is a figure
after the change larger than before more often than not, and by how much?

    python3 benchmarks/pair_campaigns.py BEFORE_DIR AFTER_DIR [--where AXIS=VALUE ...] [--all]

BEFORE_DIR and AFTER_DIR are `formation campaign` folders (their results.jsonl). Rows pair by
controller and seed; `--where` keeps only the rows whose point has AXIS = VALUE (in either
campaign; a campaign that does not sweep AXIS keeps all its rows). For each controller it prints
the medians before and after of the mean IAE, the worst max fluctuation and the shape error
after the transient, the paired ratio after / before (median [5 %, 95 %] over the seeds), how
many seeds got worse, and the two-sided sign test's p for "worse as often as better"; then, of
the 27 per-UAV figures (3 UAVs x 3 axes x IAE, max fluctuation, offset), how many got worse in
most seeds, and the five whose median ratio rose most (`--all`: each of the 27).

`--split S` adds two fleet figures: the mean IAE over t < S and over t ≥ S (the mean of the nine
per-UAV and per-axis IAEs, as the mean IAE is, each summed over the same ticks Table III sums),
so that a change of the transient can be told from a change of the steady flight. They are
computed from each run's folder (RUN_DIR/runs/, which `formation campaign` keeps), through the
same ground-truth tracking error as Table III.
"""
from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from learn_summary import table_figures  # noqa: E402  (benchmarks/, this script's folder)

from firmware_py.base.errors import UserError  # noqa: E402
from tools.campaign.plan import RESULTS_NAME  # noqa: E402
from tools.campaign.results import read_rows  # noqa: E402
from tools.flight.fly import load_record, tracking_error  # noqa: E402

METRICS = ("iae", "max_fluctuation", "offset")


def sign_test_p(worse: int, n: int) -> float:
    """Two-sided binomial sign test of `worse` of `n` pairs against p = 1/2 (ties dropped)."""
    if n == 0:
        return math.nan
    k = min(worse, n - worse)
    tail = sum(math.comb(n, i) for i in range(k + 1)) / 2 ** n
    return min(1.0, 2 * tail)


def iae_split(run_dir: Path, split_s: float) -> tuple[float, float]:
    """The fleet's mean IAE (m·s) over t < split_s and over t ≥ split_s of one run folder, over
    the ticks where every vehicle's error is known (as Table III's)."""
    try:
        rec = load_record(run_dir)
    except (OSError, ValueError, UserError) as e:
        raise SystemExit(f"pair_campaigns: {run_dir}: {e}") from None
    e = np.abs(tracking_error(rec))
    known = np.isfinite(e).all(axis=(1, 2))
    if not known.any():
        raise SystemExit(f"pair_campaigns: {run_dir}: no tick with every vehicle's error known")
    dt_s = rec.scenario.scenario.tick_us * 1e-6
    early = known & (rec.t_s < split_s)
    late = known & ~(rec.t_s < split_s)
    per_figure = e.shape[1] * e.shape[2]
    return (float(e[early].sum()) * dt_s / per_figure, float(e[late].sum()) * dt_s / per_figure)


def add_split(folder: Path, rows: dict, split_s: float) -> None:
    """Each row's `iae_split` from its run folder under `folder`/runs (the campaign's naming)."""
    for (ctl, _seed), r in rows.items():
        run_dir = folder / "runs" / f"{int(r['index']):05d}-{ctl}-{r['run_id']}"
        if not run_dir.is_dir():
            raise SystemExit(f"pair_campaigns: --split needs the run folders; {run_dir} is "
                             "missing")
        r["_iae_split"] = (split_s, *iae_split(run_dir, split_s))


def _rows(folder: Path, where: dict) -> dict:
    path = folder / RESULTS_NAME
    if not path.is_file():
        raise SystemExit(f"pair_campaigns: no {RESULTS_NAME} in {folder}")
    try:
        found = read_rows(path)
    except UserError as e:
        raise SystemExit(f"pair_campaigns: {e}") from None
    rows = {}
    for r in found:
        if r.get("status") != "ok":
            continue
        if not isinstance(r.get("metrics"), dict) or not isinstance(r.get("point"), dict):
            raise SystemExit(f"pair_campaigns: {path}: run {r.get('run_id')!r} is ok but has no "
                             "metrics or point (a hand-edited row?)")
        point = r["point"]
        if any(a in point and float(point[a]) != v for a, v in where.items()):
            continue
        key = (r["controller"], point["seed"])
        if key in rows:
            raise SystemExit(f"pair_campaigns: {folder} has two rows for {key}; "
                             "narrow it with --where")
        rows[key] = r
    return rows


def _figures(row: dict) -> dict:
    """Every per-UAV figure by name, and the three fleet figures."""
    m = row["metrics"]
    fig = {f"UAV {u} {ax} {k}": m[u][ax][k] for u in sorted(m) for ax in "xyz" for k in METRICS}
    fleet = table_figures(m, row.get("shape"))
    fig["mean IAE (m·s)"] = fleet["mean_iae"]
    fig["worst max fluctuation (m)"] = fleet["worst_max"]
    fig["shape error after the transient (m)"] = fleet["shape_max"]
    if "_iae_split" in row:
        split_s, early, late = row["_iae_split"]
        fig[f"mean IAE over t < {split_s:g} s (m·s)"] = early
        fig[f"mean IAE over t ≥ {split_s:g} s (m·s)"] = late
    return fig


def _pct(a: np.ndarray) -> str:
    return (f"{np.median(a):.3f} [{np.percentile(a, 5):.3f}, {np.percentile(a, 95):.3f}]")


def compare(before: dict, after: dict, every: bool = False) -> list[str]:
    out = []
    for ctl in sorted({c for c, _ in before} & {c for c, _ in after}):
        seeds = sorted(s for c, s in before if c == ctl and (c, s) in after)
        if not seeds:
            continue
        fb = [_figures(before[(ctl, s)]) for s in seeds]
        fa = [_figures(after[(ctl, s)]) for s in seeds]
        out.append(f"\n{ctl}: {len(seeds)} seeds paired ({seeds[0]}–{seeds[-1]})")
        out.append(f"  {'figure':38s} {'before':>9s} {'after':>9s}  {'after / before':26s} "
                   "worse  sign p")
        per_uav = [n for n in fb[0] if n.startswith("UAV ")]
        for name in (n for n in fb[0] if not n.startswith("UAV ")):
            out.append(_line(name, fb, fa))
        ratios = {n: np.array([a[n] / b[n] for a, b in zip(fa, fb)]) for n in per_uav}
        most = [n for n in per_uav if (ratios[n] > 1).sum() > len(seeds) / 2]
        shown = "each" if every else "the five whose median ratio rose most"
        out.append(f"  of the {len(per_uav)} per-UAV figures, {len(most)} got worse in most seeds; "
                   f"{shown}:")
        for name in per_uav if every else sorted(per_uav, key=lambda n: -np.median(ratios[n]))[:5]:
            out.append(_line(name, fb, fa))
    return out


def _line(name: str, fb: list, fa: list) -> str:
    b = np.array([f[name] for f in fb])
    a = np.array([f[name] for f in fa])
    r = a / b
    worse, ties = int((a > b).sum()), int((a == b).sum())
    p = sign_test_p(worse, len(a) - ties)
    return (f"  {name:38s} {np.median(b):9.3f} {np.median(a):9.3f}  {_pct(r):26s} "
            f"{worse:2d}/{len(a) - ties:<2d} {p:8.2g}")


def _where(items: list[str]) -> dict:
    out = {}
    for item in items:
        axis, _, value = item.partition("=")
        try:
            out[axis] = float(value)
        except ValueError:
            axis = ""
        if not axis:
            raise SystemExit(f"pair_campaigns: --where wants AXIS=NUMBER, got {item!r}")
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("before", type=Path)
    ap.add_argument("after", type=Path)
    ap.add_argument("--where", action="append", default=[], metavar="AXIS=VALUE")
    ap.add_argument("--all", action="store_true", help="print every per-UAV figure")
    ap.add_argument("--split", type=float, metavar="S",
                    help="also the mean IAE before and from S seconds (from the run folders)")
    args = ap.parse_args(argv)
    if args.split is not None and not (math.isfinite(args.split) and args.split > 0.0):
        raise SystemExit(f"pair_campaigns: --split wants seconds > 0, got {args.split:g}")
    where = _where(args.where)
    before, after = _rows(args.before, where), _rows(args.after, where)
    if args.split is not None:
        paired = before.keys() & after.keys()
        before = {k: r for k, r in before.items() if k in paired}
        after = {k: r for k, r in after.items() if k in paired}
        add_split(args.before, before, args.split)
        add_split(args.after, after, args.split)
    lines = compare(before, after, args.all)
    if not lines:
        raise SystemExit("pair_campaigns: no controller and seed in both campaigns")
    print(f"before: {args.before}\nafter:  {args.after}" + "\n".join(lines))
    return 0


if __name__ == "__main__":
    sys.exit(main())
