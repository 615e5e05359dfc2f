"""Parameter table and protocol, commands, on a fake link."""
from __future__ import annotations

import math

import pytest

from firmware_py.base.constants import CONTROLLER_KINDS
from firmware_py.core.params import (
    BY_NAME,
    MAV_PARAM_TYPE_INT32,
    MAV_PARAM_TYPE_REAL32,
    PARAMS,
    check_value,
    param_defaults,
    schema_field,
)
from firmware_py.runtime import ports as P
from firmware_py.scenario import REQUIRED, SCENARIO_DIR, ScenarioError, load_scenario
from hil_tests.support.runtime_fakes import feed_tick, make_loop, scenario


def test_table_is_declared_once_with_valid_ids_units_ranges_defaults():
    names = [p.name for p in PARAMS]
    assert len(names) == len(set(names))
    for p in PARAMS:
        assert 0 < len(p.name) <= 16 and p.name.upper() == p.name
        assert p.type in ("REAL32", "INT32") and p.description
        assert p.default is None or p.lo <= p.default <= p.hi
    for needed in ("FORM_K1", "FORM_K2", "FORM_K3", "ESN_LAMBDA", "ESN_SIGMA", "FORM_KIND",
                   "IL_ROLL_KP", "IL_PITCH_KP", "IL_SPD_KP", "IL_YAW_K"):
        assert needed in BY_NAME


def test_every_parameter_takes_its_range_unit_default_and_text_from_its_schema_field():
    """One declaration: the MAVLink table is derived from the scenario schema, so a GCS's range
    and a scenario file's range are the same numbers (they once disagreed, and the served value
    was clamped: roll_kp = 150 in a file would have flown 150 and served 100)."""
    for p in PARAMS:
        f = schema_field(p.source)
        assert p.unit == f.unit and p.description == f.doc, p.name
        if f.kind == "str":
            assert (p.type, p.lo, p.hi) == ("INT32", 0, len(f.choices) - 1), p.name
            assert p.default == f.choices.index(f.default), p.name
            continue
        assert p.type == ("INT32" if f.kind == "int" else "REAL32"), p.name
        assert (p.lo, p.hi) == (f.lo, f.hi) and not f.lo_open, p.name
        assert p.default == (None if f.default is REQUIRED else f.default), p.name


@pytest.mark.parametrize("path", sorted(SCENARIO_DIR.glob("*.toml")), ids=lambda q: q.stem)
def test_every_shipped_scenario_serves_exactly_the_values_it_flies(path):
    sc = load_scenario(str(path))
    v = param_defaults(sc, sysid=sc.vehicles[0].sysid)
    for p in PARAMS:
        section, field = p.source.split(".")
        flown = (sc.vehicles[0].sysid if section == "vehicle" else
                 getattr(getattr(sc, section), field))
        if isinstance(flown, str):  # a choice (FORM_KIND, FORM_RJ_START), served as its index
            flown = schema_field(p.source).choices.index(flown)
        assert v.get(p.name) == flown, p.name


def test_a_scenario_outside_a_parameter_range_is_refused_at_load():
    with pytest.raises(ScenarioError, match="inner_loop.roll_kp': expected a value >= 0 and "
                                            "<= 100, got 150.0"):
        scenario(**{"inner_loop.roll_kp": 150.0})


def test_defaults_come_from_the_scenario_and_are_settable_back():
    sc = scenario()
    v = param_defaults(sc, sysid=2)
    assert v.FORM_K1 == sc.controller.k1 and v.ESN_SIGMA == sc.esn.sigma
    assert v.IL_THR_TRIM == sc.inner_loop.throttle_trim
    assert v.FORM_KIND == CONTROLLER_KINDS.index(sc.controller.kind)
    assert v.SYSID_THISMAV == 2
    for p in PARAMS:
        assert check_value(p, v.get(p.name)) is None, p.name


def test_check_value_guards():
    k1 = BY_NAME["FORM_K1"]
    kind = BY_NAME["FORM_KIND"]
    assert check_value(k1, math.nan) == "FORM_K1: not a finite number"
    assert "outside" in check_value(k1, -1.0)
    assert "expected an integer" in check_value(kind, 1.5)
    assert "outside" in check_value(kind, 3)
    assert check_value(kind, 2.0) is None


def test_param_request_list_streams_every_parameter_with_index_and_count():
    loop, clock, sim, law, (gcs,) = make_loop(gcs=True)
    gcs.push("param_request_list")
    for k in range(len(PARAMS)):
        feed_tick(loop, sim, clock, k)
    values = gcs.of("param_value")
    assert [v[4] for v in values] == list(range(len(PARAMS)))
    assert all(v[3] == len(PARAMS) for v in values)
    assert [v[0] for v in values] == [p.name for p in PARAMS]
    types = {v[0]: v[2] for v in values}
    assert types["FORM_K1"] == MAV_PARAM_TYPE_REAL32 and types["FORM_KIND"] == MAV_PARAM_TYPE_INT32
    assert not sim.of("param_value")  # replies go to the asking link only


def test_param_read_by_name_and_by_index():
    loop, clock, sim, law, (gcs,) = make_loop(gcs=True)
    gcs.push("param_request_read", "FORM_K2", -1)
    gcs.push("param_request_read", "", 0)
    gcs.push("param_request_read", "NO_SUCH", -1)
    feed_tick(loop, sim, clock, 0)
    vals = gcs.of("param_value")
    assert vals[0][0] == "FORM_K2" and vals[0][1] == pytest.approx(loop.scenario.controller.k2)
    assert vals[1][0] == PARAMS[0].name and vals[1][4] == 0
    assert any("no such parameter" in t for _, t in gcs.of("statustext"))


def test_param_set_in_range_is_frozen_until_the_next_tick_then_applied():
    loop, clock, sim, law, (gcs,) = make_loop(gcs=True)
    feed_tick(loop, sim, clock, 0)
    loop.on_param_set(gcs, "IL_ROLL_KP", 2.5)
    loop.on_param_set(gcs, "FORM_K1", 0.7)
    # replied with the new value at once, but the loop's values are untouched until the tick
    assert gcs.of("param_value")[-1][:2] == ("FORM_K1", 0.7)
    assert loop.params.IL_ROLL_KP != 2.5 and loop.inner.roll_kp != 2.5
    feed_tick(loop, sim, clock, 1)
    assert loop.params.IL_ROLL_KP == 2.5 and loop.inner.roll_kp == 2.5
    assert law.params.FORM_K1 == 0.7 and law.param_pushes == 1
    assert loop.store.accepted == 2


def test_param_set_out_of_range_refused_old_value_returned_and_statustext():
    loop, clock, sim, law, (gcs,) = make_loop(gcs=True)
    old = loop.params.FORM_K3
    gcs.push("param_set", "FORM_K3", -5.0)
    gcs.push("param_set", "FORM_KIND", 7.0)
    gcs.push("param_set", "IL_INT_LIM", math.inf)
    feed_tick(loop, sim, clock, 0)
    vals = gcs.of("param_value")
    assert vals[0] == ("FORM_K3", old, MAV_PARAM_TYPE_REAL32, len(PARAMS), vals[0][4])
    assert vals[1][0] == "FORM_KIND" and vals[1][1] == CONTROLLER_KINDS.index("proposed")
    texts = [t for _, t in gcs.of("statustext")]
    assert any("FORM_K3" in t and "outside" in t for t in texts)
    assert any("not a finite number" in t for t in texts)
    assert loop.params.FORM_K3 == old and loop.store.refused == 3


def test_param_set_unknown_name_refused_with_statustext_only():
    loop, clock, sim, law, (gcs,) = make_loop(gcs=True)
    gcs.push("param_set", "NOT_A_PARAM", 1.0)
    feed_tick(loop, sim, clock, 0)
    assert not gcs.of("param_value")
    assert any("unknown parameter" in t for _, t in gcs.of("statustext"))


def test_command_switches_controller_in_flight_with_ack_and_statustext():
    loop, clock, sim, law, (gcs,) = make_loop(gcs=True)
    feed_tick(loop, sim, clock, 0)
    gcs.push("command_long", P.MAV_CMD_DO_SET_MODE,
             (P.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 2, 0, 0, 0, 0, 0), 1, 255, 190)
    feed_tick(loop, sim, clock, 1)
    assert gcs.of("command_ack")[-1] == (P.MAV_CMD_DO_SET_MODE, P.MAV_RESULT_ACCEPTED)
    feed_tick(loop, sim, clock, 2)
    assert law.kind == "dob" and loop.params.FORM_KIND == 2
    assert any("controller: dob" in t for _, t in sim.of("statustext"))
    # a mode that does not exist is denied
    gcs.push("command_long", P.MAV_CMD_DO_SET_MODE,
             (P.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 5, 0, 0, 0, 0, 0), 1, 255, 190)
    feed_tick(loop, sim, clock, 3)
    assert gcs.of("command_ack")[-1] == (P.MAV_CMD_DO_SET_MODE, P.MAV_RESULT_DENIED)
    assert law.kind == "dob"


@pytest.mark.parametrize("param1", [math.nan, math.inf, -math.inf, 0.5, 2.0, -1.0])
def test_arm_disarm_with_param1_not_0_or_1_is_denied_and_keeps_the_vehicle_armed(param1):
    """A NaN param1 used to read as a disarm (NaN >= 0.5 is False): a fuzzed frame disarmed a
    vehicle mid-flight, which then left the formation (issue 12)."""
    loop, clock, sim, law, (gcs,) = make_loop(gcs=True)
    gcs.push("command_long", P.MAV_CMD_COMPONENT_ARM_DISARM, (param1, 0, 0, 0, 0, 0, 0), 1, 255,
             190)
    feed_tick(loop, sim, clock, 0)
    assert gcs.of("command_ack")[-1] == (P.MAV_CMD_COMPONENT_ARM_DISARM, P.MAV_RESULT_DENIED)
    assert loop.armed and sim.of("actuator")[-1][7] is True
    assert any("is not 0 or 1" in t for _, t in gcs.of("statustext"))


def test_arm_disarm_and_unknown_command():
    loop, clock, sim, law, (gcs,) = make_loop(gcs=True)
    gcs.push("command_long", P.MAV_CMD_COMPONENT_ARM_DISARM, (0, 0, 0, 0, 0, 0, 0), 1, 255, 190)
    feed_tick(loop, sim, clock, 0)
    a = sim.of("actuator")[-1]
    assert a[7] is False and a[3] == 0.0 and a[8][2] == 1000  # throttle cut, PWM disarmed
    assert gcs.of("command_ack")[-1] == (P.MAV_CMD_COMPONENT_ARM_DISARM, P.MAV_RESULT_ACCEPTED)
    gcs.push("command_long", P.MAV_CMD_COMPONENT_ARM_DISARM, (1, 0, 0, 0, 0, 0, 0), 0, 255, 190)
    feed_tick(loop, sim, clock, 1)
    assert sim.of("actuator")[-1][7] is True
    gcs.push("command_long", 12345, (0,) * 7, 1, 255, 190)
    feed_tick(loop, sim, clock, 2)
    assert gcs.of("command_ack")[-1] == (12345, P.MAV_RESULT_UNSUPPORTED)
    # a command for another vehicle is not ours to answer
    n = len(gcs.of("command_ack"))
    gcs.push("command_long", P.MAV_CMD_COMPONENT_ARM_DISARM, (0,) * 7, 9, 255, 190)
    feed_tick(loop, sim, clock, 3)
    assert len(gcs.of("command_ack")) == n and sim.of("actuator")[-1][7] is True


def test_perf_dump_command_sends_the_counters_as_statustext():
    # the firmware command adds the Pixhawk-fit estimate to the report (tools/cli/cmd_firmware.py)
    from tools.analysis.pixhawk_fit import fit_lines

    sc = scenario()
    loop, clock, sim, law, (gcs,) = make_loop(sc, gcs=True, report_lines=lambda: fit_lines(sc))
    for k in range(5):
        feed_tick(loop, sim, clock, k)
    gcs.push("command_long", P.MAV_CMD_USER_1, (0,) * 7, 1, 255, 190)
    feed_tick(loop, sim, clock, 5)
    texts = [t for _, t in gcs.of("statustext")]
    assert any(t.startswith("law") for t in texts)
    assert any("pixhawk n=100" in t for t in texts)
    assert all(len(t) <= 50 for t in texts)


def test_the_parameter_table_in_docs_firmware_md_is_the_declared_one():
    """docs/firmware.md's table lists every parameter of PARAMS, in MAVLink index order, with
    its type, unit, range and scenario field (its defaults and words may say more)."""
    from hil_tests.support.processes import REPO_ROOT

    text = (REPO_ROOT / "docs" / "firmware.md").read_text(encoding="utf-8")
    rows = [line.split("|")[1:-1] for line in text.splitlines()
            if line.startswith("| `") and line.count("|") == 8]
    table = [[c.strip() for c in r] for r in rows]
    assert [r[0].strip("`") for r in table] == [p.name for p in PARAMS]

    def number(x: float) -> str:
        return f"{x:g}"

    for r, p in zip(table, PARAMS):
        assert r[1] == p.type, p.name
        assert r[2] == (p.unit or "—"), p.name
        assert r[3] == f"{number(p.lo)} … {number(p.hi)}", p.name
        field = "—" if p.source == "vehicle.sysid" else p.source
        assert r[5] == f"`{field}`", p.name
