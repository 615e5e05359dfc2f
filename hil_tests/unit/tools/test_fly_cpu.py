"""`formation fly`'s CPU per vehicle and tick (tools/flight/fly.py `cpu_per_vehicle_tick`): the
simulator's run CPU over ticks × vehicles; the firmware processes' loop CPU, each counted once
however many vehicles it hosts, over their vehicles' ticks; a side without figures is None."""
from __future__ import annotations

import json

from tools.flight.fly import cpu_per_vehicle_tick, firmware_reports


def _report(folder, name: str, loops: dict) -> None:
    (folder / name).write_text(json.dumps(loops))


def test_one_process_per_vehicle_and_a_hosting_process_are_pooled(tmp_path):
    _report(tmp_path, "firmware-1.json", {"1": {"ticks": 1000, "process_cpu_s": 0.3}})
    # one process hosting 2 and 3: its 0.5 s is for both vehicles' 2000 ticks, counted once
    _report(tmp_path, "firmware-2+3.json", {"2": {"ticks": 1000, "process_cpu_s": 0.5},
                                            "3": {"ticks": 1000, "process_cpu_s": 0.5}})
    cpu = cpu_per_vehicle_tick({"cpu_s": 0.6, "ticks": 1000}, firmware_reports(tmp_path), 3)
    assert cpu == {"simulator": 200.0, "firmware": round(0.8 / 3000 * 1e6, 1)}


def test_missing_figures_leave_that_side_none(tmp_path):
    none = {"simulator": None, "firmware": None}
    assert cpu_per_vehicle_tick({}, firmware_reports(tmp_path), 3) == none
    _report(tmp_path, "firmware-1.json", {"1": {"ticks": 1000}})  # an older report: no CPU
    (tmp_path / "firmware-2.json").write_text("{not json")
    assert cpu_per_vehicle_tick({"cpu_s": 1.0, "ticks": 0}, firmware_reports(tmp_path), 3) == none
