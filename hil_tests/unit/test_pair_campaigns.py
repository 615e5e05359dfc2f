"""`benchmarks/pair_campaigns.py`: rows pair by controller and seed, the ratios, the counts of
seeds that got worse and the sign test are what the rows say, `--where` picks one point of a
swept axis, and bad input is one line."""
from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from hil_tests.support.processes import run_benchmark

BENCH = Path(__file__).resolve().parents[2] / "benchmarks"
sys.path.insert(0, str(BENCH))
import pair_campaigns  # noqa: E402


def _row(controller: str, seed: int, scale: float, k: float, shape_m: float) -> dict:
    """A results.jsonl row whose every figure is k times a base (IAE 10, max 1, offset 0.1)."""
    uav = {ax: {"iae": 10.0 * k, "max_fluctuation": 1.0 * k, "offset": 0.1 * k} for ax in "xyz"}
    return {"run_id": f"{controller}-{seed}-{scale}", "controller": controller, "status": "ok",
            "point": {"seed": seed, "disturbance.scale": scale},
            "metrics": {"1": uav, "2": uav, "3": uav}, "shape": {"max_m": shape_m}}


def _campaign(folder: Path, rows: list[dict]) -> Path:
    folder.mkdir()
    (folder / "results.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))
    return folder


def _run(*args) -> subprocess.CompletedProcess:
    return run_benchmark("pair_campaigns.py", *args, timeout_s=60)


def test_the_sign_test_is_the_two_sided_binomial():
    assert pair_campaigns.sign_test_p(0, 5) == pytest.approx(2 / 32)
    assert pair_campaigns.sign_test_p(10, 10) == pytest.approx(2 / 1024)
    assert pair_campaigns.sign_test_p(3, 6) == 1.0


def test_pairs_by_controller_and_seed_and_reports_the_ratios(tmp_path):
    # before: every figure at base; after: backstepping 10 % worse on seeds 1-4, 10 % better on
    # seed 5; dob unchanged. The after campaign also sweeps a scale whose other value must not pair.
    before = _campaign(tmp_path / "before", [_row(c, s, 1.0, 1.0, 2.0)
                                             for c in ("backstepping", "dob") for s in range(1, 6)])
    after_rows = [_row("backstepping", s, 1.0, 1.1 if s < 5 else 0.9, 1.0) for s in range(1, 6)]
    after_rows += [_row("dob", s, 1.0, 1.0, 2.0) for s in range(1, 6)]
    after_rows += [_row(c, s, 2.0, 5.0, 9.0) for c in ("backstepping", "dob") for s in range(1, 6)]
    after = _campaign(tmp_path / "after", after_rows)
    r = _run(before, after, "--where", "disturbance.scale=1")
    assert r.returncode == 0, r.stderr
    bs, dob = r.stdout.split("\ndob:")
    assert "backstepping: 5 seeds paired (1–5)" in bs
    line = next(ln for ln in bs.splitlines() if "mean IAE" in ln).split()
    # median before 10, after 11, ratio median 1.1, its 5 % point 0.9 + 0.2 * (1.1 - 0.9) (numpy's
    # linear interpolation over 5 values), 4 of 5 worse, p = 2 * (1 + 5) / 32
    assert line[3:8] == ["10.000", "11.000", "1.100", "[0.940,", "1.100]"], line
    assert line[8:] == ["4/5", f"{12 / 32:.2g}"], line
    shape = next(ln for ln in bs.splitlines() if "shape error" in ln).split()
    assert shape[6:9] == ["2.000", "1.000", "0.500"], shape
    assert "27 per-UAV figures, 27 got worse in most seeds" in bs
    assert "27 per-UAV figures, 0 got worse in most seeds" in dob
    assert " 0/0 " in dob  # every pair equal: ties, no sign test
    r = _run(before, after, "--where", "disturbance.scale=1", "--all")
    assert r.returncode == 0, r.stderr
    assert r.stdout.count("UAV 3 z offset") == 2 and r.stdout.count(" UAV ") == 2 * 27, r.stdout
    # without --where the swept campaign has two rows per controller and seed: one line
    r = _run(before, after)
    assert r.returncode == 1
    assert r.stderr.strip().endswith(
        "has two rows for ('backstepping', 1); narrow it with --where"), r.stderr


def _fails(*args) -> str:
    r = _run(*args)
    assert r.returncode == 1 and "Traceback" not in r.stderr, r.stderr
    return r.stderr.strip()


def test_bad_input_is_one_line(tmp_path):
    good = _campaign(tmp_path / "good", [_row("dob", 1, 1.0, 1.0, 1.0)])
    missing = tmp_path / "missing"
    assert _fails(good, missing) == f"pair_campaigns: no results.jsonl in {missing}"
    bad = tmp_path / "bad"
    bad.mkdir()
    (bad / "results.jsonl").write_text(json.dumps(_row("dob", 1, 1.0, 1.0, 1.0)) + "\n{not json\n")
    assert _fails(good, bad) == (
        f"pair_campaigns: {bad / 'results.jsonl'}: line 2 is not a run row; the file is corrupt")
    assert _fails(good, good, "--where", "scale") == (
        "pair_campaigns: --where wants AXIS=NUMBER, got 'scale'")
    bare = _row("dob", 1, 1.0, 1.0, 1.0)
    del bare["metrics"]
    nometrics = _campaign(tmp_path / "nometrics", [bare])
    assert _fails(good, nometrics) == (
        f"pair_campaigns: {nometrics / 'results.jsonl'}: run 'dob-1-1.0' is ok but has no "
        "metrics or point (a hand-edited row?)")
    other = _campaign(tmp_path / "other", [_row("backstepping", 1, 1.0, 1.0, 1.0)])
    assert _fails(good, other) == "pair_campaigns: no controller and seed in both campaigns"


def test_split_sums_the_error_before_and_from_the_split(monkeypatch):
    """--split: the fleet's mean IAE over t < S and t ≥ S, over the ticks where every error is
    known, from the run folder's ground-truth error (here a synthetic one: |e| = 1 m on every
    UAV and axis before 1 s, 3 m from it; one tick with a NaN is left out of both sums)."""
    class _Rec:
        t_s = np.arange(0.0, 2.0, 0.5)  # 0, 0.5 | 1.0, 1.5
        scenario = type("S", (), {"scenario": type("T", (), {"tick_us": 500_000})()})()

    e = np.ones((4, 3, 3))
    e[2:] = -3.0
    e[3, 1, 2] = np.nan  # not every error known at t = 1.5: that tick counts in neither sum
    monkeypatch.setattr(pair_campaigns, "load_record", lambda folder: _Rec())
    monkeypatch.setattr(pair_campaigns, "tracking_error", lambda rec: e)
    early, late = pair_campaigns.iae_split(Path("unused"), 1.0)
    assert early == pytest.approx(2 * 1.0 * 0.5)  # two ticks of 1 m, 0.5 s each, per figure
    assert late == pytest.approx(1 * 3.0 * 0.5)


def test_split_needs_the_run_folders_and_positive_seconds(tmp_path):
    row = {**_row("dob", 1, 1.0, 1.0, 1.0), "index": 4}
    good = _campaign(tmp_path / "good", [row])
    assert _fails(good, good, "--split", "0") == "pair_campaigns: --split wants seconds > 0, got 0"
    assert _fails(good, good, "--split", "nan") == (
        "pair_campaigns: --split wants seconds > 0, got nan")
    want = good / "runs" / "00004-dob-dob-1-1.0"
    assert _fails(good, good, "--split", "30") == (
        f"pair_campaigns: --split needs the run folders; {want} is missing")
