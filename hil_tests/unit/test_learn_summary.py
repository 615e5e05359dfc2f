"""`benchmarks/learn_summary.py`: bad input is one line, not a traceback: a campaign folder
without results.jsonl, a corrupt results.jsonl (the project's reader names the line), a path
that is not a run folder."""
from __future__ import annotations

import json

from hil_tests.support.processes import run_benchmark


def _fails(*args) -> str:
    r = run_benchmark("learn_summary.py", *args, timeout_s=60)
    assert r.returncode == 1 and "Traceback" not in r.stderr and r.stdout == "", r
    return r.stderr.strip()


def test_bad_input_is_one_line(tmp_path):
    missing = tmp_path / "missing"
    assert _fails("--campaign", missing) == f"learn_summary: no results.jsonl in {missing}"
    bad = tmp_path / "bad"
    bad.mkdir()
    row = {"run_id": "a", "controller": "dob", "status": "ok", "point": {"seed": 1}}
    (bad / "results.jsonl").write_text(json.dumps(row) + "\n{not json\n")
    assert _fails("--campaign", bad) == (
        f"learn_summary: {bad / 'results.jsonl'}: line 2 is not a run row; the file is corrupt")
    assert _fails(tmp_path) == (
        f"learn_summary: {tmp_path} is not a run folder (no metrics.json and scenario.json)")
