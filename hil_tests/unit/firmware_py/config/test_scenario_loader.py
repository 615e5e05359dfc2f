"""firmware_py.scenario: every bad-input guard fails before a flight with ONE line that names the
file, the field and the expected value (ScenarioError); also through `formation reproduce`."""
import subprocess
import sys
import tomllib
from pathlib import Path

import pytest

from firmware_py.scenario import (
    ScenarioError,
    load_scenario,
    parse_override,
    resolve_scenario_path,
    scenario_from_dict,
)
from hil_tests.support.processes import REPO_ROOT

REPO = REPO_ROOT
PAPER_B = REPO / "scenarios" / "paper-b.toml"
WHERE = "/some/dir/bad.toml"


def _doc():
    return tomllib.loads(PAPER_B.read_text(encoding="utf-8"))


def _set(path, value):
    """A mutation setting doc[a][b]… = value (list indices allowed)."""
    def mutate(doc):
        node = doc
        for p in path[:-1]:
            node = node[p]
        node[path[-1]] = value
    return mutate


def _del(path):
    def mutate(doc):
        node = doc
        for p in path[:-1]:
            node = node[p]
        del node[path[-1]]
    return mutate


def _expect_one_line(exc: ScenarioError, field: str | None, expected: str):
    msg = str(exc)
    assert "\n" not in msg, msg
    assert msg.startswith(WHERE + ": "), msg
    if field is not None:
        assert f"field '{field}'" in msg, msg
    assert "expected" in msg, msg
    assert expected in msg, msg


CASES = [
    # --- sections ---
    ("unknown section", _set(["bogus"], {}), "bogus", "a section among"),
    ("missing required section", _del(["graph"]), "graph", "a [graph] section"),
    ("section not a table", _set(["controller"], 5), "controller", "a table [controller]"),
    ("unknown field", _set(["controller", "k4"], 1.0), "controller.k4", "one of the fields"),
    ("missing required field", _del(["scenario", "duration_s"]), "scenario.duration_s",
     "the field is required"),
    # --- numbers ---
    ("number mistyped as string", _set(["controller", "k1"], "fast"), "controller.k1", "a number"),
    ("bool is not a number", _set(["controller", "k2"], True), "controller.k2", "a number"),
    ("non-finite number", _set(["controller", "k3"], float("nan")), "controller.k3",
     "a finite number"),
    ("strictly positive, got zero", _set(["scenario", "duration_s"], 0.0),
     "scenario.duration_s", "a value > 0"),
    ("below the lower bound", _set(["scenario", "transient_s"], -1.0), "scenario.transient_s",
     "a value >= 0"),
    ("above the upper bound", _set(["scenario", "tick_us"], 200_000), "scenario.tick_us",
     "a value >= 100 and <= 100000"),
    ("int given as float", _set(["scenario", "tick_us"], 2000.5), "scenario.tick_us",
     "an integer"),
    ("int field mistyped", _set(["esn", "reservoir"], "big"), "esn.reservoir", "an integer"),
    ("reservoir out of range", _set(["esn", "reservoir"], 0), "esn.reservoir", "a value >= 1"),
    ("density zero is open bound", _set(["esn", "density"], 0.0), "esn.density", "a value > 0"),
    # --- bool / str / choices ---
    ("bool mistyped", _set(["esn", "t1"], 1), "esn.t1", "true or false"),
    ("string mistyped", _set(["scenario", "name"], 3), "scenario.name", "a string"),
    ("unknown choice", _set(["scenario", "backend"], "xplane"), "scenario.backend",
     "one of kinematic, jsbsim"),
    ("unknown controller", _set(["controller", "kind"], "pid"), "controller.kind",
     "one of proposed, backstepping, dob"),
    ("unknown esn mode", _set(["esn", "mode"], "fast"), "esn.mode", "one of stable, literal"),
    ("phase wrong length", _set(["disturbance", "phase"], ["sin"]), "disturbance.phase",
     "a list of 3 strings"),
    ("phase bad choice", _set(["disturbance", "phase"], ["sin", "tan", "cos"]),
     "disturbance.phase[1]", "one of sin, cos"),
    # --- vectors and lists ---
    ("vec3 wrong length", _set(["disturbance", "amplitude_m_s"], [1.0, 2.0]),
     "disturbance.amplitude_m_s", "a list of 3 numbers"),
    ("vec3 element out of range", _set(["disturbance", "noise_std_m_s"], [0.5, -0.1, 0.5]),
     "disturbance.noise_std_m_s[1]", "a value >= 0"),
    ("vec3 element mistyped", _set(["disturbance", "omega_rad_s"], [0.1, "x", 0.5]),
     "disturbance.omega_rad_s[1]", "a number"),
    ("floats not a list", _set(["graph", "switch_t_s"], 3.0), "graph.switch_t_s",
     "a list of numbers"),
    ("floats element negative", _set(["formation", "change_t_s"], [-1.0]),
     "formation.change_t_s[0]", "a value >= 0"),
    ("ints element is float", _set(["graph", "switch_to"], [0.5]), "graph.switch_to[0]",
     "an integer"),
    ("table mistyped", _set(["leader", "params"], 3), "leader.params", "a table"),
    # --- leader path parameters ---
    ("unknown path family", _set(["leader", "path"], "spiral"), "leader.path",
     "one of paper_a_descent"),
    ("unknown path parameter", _set(["leader", "params", "az_m"], 1.0), "leader.params.az_m",
     "a parameter of path 'paper_b_lissajous'"),
    ("path parameter out of range", _set(["leader", "params", "ax_m"], -5.0),
     "leader.params.ax_m", "a value > 0"),
    # --- graph shapes ---
    ("adjacency not square for 3 vehicles", _set(["graph", "topologies"], [[[0, 1], [1, 0]]]),
     "graph.topologies[0]", "a 3x3 matrix"),
    ("adjacency ragged rows", _set(["graph", "topologies"], [[[0, 1, 1], [1, 0], [1, 1, 0]]]),
     "graph.topologies[0][1]", "a row of 3 numbers"),
    ("adjacency self-loop", _set(["graph", "topologies"], [[[1, 1, 1], [1, 0, 1], [1, 1, 0]]]),
     "graph.topologies[0][0][0]", "0 (no self-loops)"),
    ("adjacency asymmetric", _set(["graph", "topologies"], [[[0, 1, 0], [1, 0, 1], [1, 1, 0]]]),
     "graph.topologies[0][0][2]", "a symmetric non-negative weight"),
    ("adjacency negative weight", _set(["graph", "topologies"],
                                       [[[0, -1, 1], [-1, 0, 1], [1, 1, 0]]]),
     "graph.topologies[0][0][1]", "a symmetric non-negative weight"),
    ("adjacency element mistyped", _set(["graph", "topologies"],
                                        [[[0, "a", 1], [1, 0, 1], [1, 1, 0]]]),
     "graph.topologies[0][0][1]", "a number"),
    ("no topologies", _set(["graph", "topologies"], []), "graph.topologies",
     "at least one adjacency matrix"),
    ("topologies not a list", _set(["graph", "topologies"], 1), "graph.topologies",
     "a list of matrices"),
    ("matrix not a list of rows", _set(["graph", "topologies"], [[1, 2, 3]]),
     "graph.topologies[0]", "a non-empty list of rows"),
    ("initial topology out of range", _set(["graph", "initial"], 1), "graph.initial",
     "an index below 1"),
    ("switch_to shorter than switch_t_s", _set(["graph", "switch_t_s"], [1.0]), "graph.switch_to",
     "1 entries (one per switch_t_s)"),
    ("switch_to index out of range",
     lambda d: (_set(["graph", "switch_t_s"], [1.0])(d), _set(["graph", "switch_to"], [3])(d)),
     "graph.switch_to[0]", "an index below 1"),
    ("switch times not increasing",
     lambda d: (_set(["graph", "switch_t_s"], [2.0, 1.0])(d),
                _set(["graph", "switch_to"], [0, 0])(d)),
     "graph.switch_t_s", "increasing times"),
    # --- offset shapes ---
    ("offsets wrong row count", _set(["formation", "offsets_m"], [[0, 0, 0], [1, 1, 1]]),
     "formation.offsets_m", "3 rows of 3 numbers"),
    ("offsets wrong column count", _set(["formation", "offsets_m"], [[0, 0], [1, 1], [2, 2]]),
     "formation.offsets_m", "3 rows of 3 numbers"),
    ("offsets ragged", _set(["formation", "offsets_m"], [[0, 0, 0], [1, 1], [2, 2, 2]]),
     "formation.offsets_m[1]", "a row of 3 numbers"),
    ("change offsets count mismatch", _set(["formation", "change_t_s"], [5.0]),
     "formation.change_offsets_m", "1 matrices (one per change_t_s)"),
    ("change offsets wrong shape",
     lambda d: (_set(["formation", "change_t_s"], [5.0])(d),
                _set(["formation", "change_offsets_m"], [[[0, 0, 0]]])(d)),
     "formation.change_offsets_m[0]", "3 rows of 3 numbers"),
    # --- vehicles ---
    ("no vehicles", _del(["vehicle"]), "vehicle", "one or more [[vehicle]] tables"),
    ("vehicles empty", _set(["vehicle"], []), "vehicle", "one or more [[vehicle]] tables"),
    ("vehicle not a table", _set(["vehicle", 1], 5), "vehicle[1]", "a table"),
    ("vehicle unknown field", _set(["vehicle", 0, "mass_kg"], 3.0), "vehicle[0].mass_kg",
     "one of sysid"),
    ("vehicle missing psi", _del(["vehicle", 2, "psi_rad"]), "vehicle[2].psi_rad",
     "the field is required"),
    ("vehicle airspeed out of range", _set(["vehicle", 0, "airspeed_m_s"], 0.0),
     "vehicle[0].airspeed_m_s", "a value > 0"),
    ("vehicle sysid out of range", _set(["vehicle", 0, "sysid"], 0), "vehicle[0].sysid",
     "a value >= 1"),
    ("duplicate sysids", _set(["vehicle", 1, "sysid"], 1), "vehicle.sysid", "distinct system ids"),
    ("initial error wrong length", _set(["vehicle", 0, "initial_error_m"], [1.0]),
     "vehicle[0].initial_error_m", "a list of 3 numbers"),
    # --- cross-field ---
    ("physics rate not a multiple of the tick", _set(["jsbsim"], {"physics_hz": 1300}),
     "jsbsim.physics_hz", "a whole multiple of the tick rate 500 Hz"),
    ("retransmit interval zero", _set(["sitl"], {"retransmit_ms": 0}), "sitl.retransmit_ms",
     "a value >= 1"),
    ("retransmit interval not an integer", _set(["sitl"], {"retransmit_ms": 15.5}),
     "sitl.retransmit_ms", "an integer"),
    ("retransmit above half the failsafe timeout", _set(["sitl"], {"retransmit_ms": 101}),
     "sitl.retransmit_ms", "a value <= 100 (half of the smaller of sitl.vehicle_timeout_ms 2000 "
     "and firmware.failsafe_timeout_ms 200)"),
    ("retransmit above half the vehicle timeout",
     _set(["sitl"], {"retransmit_ms": 31, "vehicle_timeout_ms": 60}), "sitl.retransmit_ms",
     "a value <= 30 (half of the smaller of sitl.vehicle_timeout_ms 60"),
    ("a short failsafe timeout needs a shorter retransmit interval",
     _set(["firmware"], {"failsafe_timeout_ms": 20}), "sitl.retransmit_ms", "a value <= 10"),
]


@pytest.mark.parametrize("label,mutate,field,expected", CASES, ids=[c[0] for c in CASES])
def test_bad_field_fails_with_one_line_naming_file_field_and_expectation(label, mutate, field,
                                                                         expected):
    doc = _doc()
    mutate(doc)
    with pytest.raises(ScenarioError) as info:
        scenario_from_dict(doc, WHERE)
    _expect_one_line(info.value, field, expected)


def test_the_unmodified_paper_scenarios_load():
    for name in ("paper-a", "paper-b"):
        sc = load_scenario(name)
        assert sc.n_vehicles == 3
        assert sc.scenario.tick_us == 2000


def test_retransmit_interval_defaults_to_15_ms_and_may_reach_half_the_timeouts():
    assert scenario_from_dict(_doc(), WHERE).sitl.retransmit_ms == 15
    doc = _doc()
    doc["sitl"] = {"retransmit_ms": 100}  # exactly half the 200 ms failsafe timeout
    assert scenario_from_dict(doc, WHERE).sitl.retransmit_ms == 100
    doc["sitl"] = {"retransmit_ms": 5}
    doc["firmware"] = {"failsafe_timeout_ms": 10}
    assert scenario_from_dict(doc, WHERE).sitl.retransmit_ms == 5


def test_vehicle_start_is_formation_slot_plus_initial_error():
    sc = load_scenario("paper-b")
    doc = _doc()
    for v, vd, off in zip(sc.vehicles, doc["vehicle"], doc["formation"]["offsets_m"]):
        # p0(0) = (1000, 0, 1000) on the figure eight
        expect = [p + o + e for p, o, e in zip((1000.0, 0.0, 1000.0), off, vd["initial_error_m"])]
        assert v.position_m == pytest.approx(tuple(expect))


def test_overrides_go_through_the_same_checks():
    with pytest.raises(ScenarioError) as info:
        load_scenario("paper-b", {"esn.sigma": -1.0})
    assert "field 'esn.sigma'" in str(info.value) and "\n" not in str(info.value)
    with pytest.raises(ScenarioError, match="a dotted name SECTION.FIELD"):
        load_scenario("paper-b", {"sigma": 1.0})
    with pytest.raises(ScenarioError, match="a path through tables"):
        load_scenario("paper-b", {"scenario.name.x": 1.0})
    sc = load_scenario("paper-b", {"esn.sigma": 2.5, "scenario.duration_s": 1.0})
    assert sc.esn.sigma == 2.5 and sc.n_ticks == 500


def test_parse_override():
    assert parse_override("esn.sigma=1.5") == ("esn.sigma", 1.5)
    assert parse_override("controller.kind=dob") == ("controller.kind", "dob")
    with pytest.raises(ScenarioError, match="expected NAME=VALUE"):
        parse_override("esn.sigma")


def test_missing_file(tmp_path):
    p = tmp_path / "nope.toml"
    with pytest.raises(ScenarioError) as info:
        load_scenario(str(p))
    assert str(info.value) == f"{p}: no such scenario file"


def test_invalid_toml_is_one_line(tmp_path):
    p = tmp_path / "broken.toml"
    p.write_text("[scenario\nname = 'x'\n")
    with pytest.raises(ScenarioError) as info:
        load_scenario(str(p))
    assert str(info.value).startswith(f"{p}: not valid TOML")
    assert "\n" not in str(info.value)


def test_unreadable_file_is_one_line(tmp_path):
    p = tmp_path / "binary.toml"
    p.write_bytes(b"\xff\xfe\x00bad")
    with pytest.raises(ScenarioError) as info:
        load_scenario(str(p))
    assert str(info.value).startswith(f"{p}: cannot read")
    d = tmp_path / "adir.toml"
    d.mkdir()
    with pytest.raises(ScenarioError, match="cannot read"):
        load_scenario(str(d))


def test_names_and_paths_resolve():
    assert resolve_scenario_path("paper-b") == PAPER_B
    assert resolve_scenario_path("x/y.toml") == Path("x/y.toml")


# ---- through the command line: exit non-zero, one line on stderr, no traceback ----

def _bad_file(tmp_path, old, new):
    text = PAPER_B.read_text(encoding="utf-8")
    assert old in text
    p = tmp_path / "bad.toml"
    p.write_text(text.replace(old, new, 1), encoding="utf-8")
    return p


CLI_CASES = [
    ("k1 = 100.0 ", 'k1 = "fast" ', "controller.k1", "a number"),
    ("duration_s = 120.0", "duration_s = -3.0", "scenario.duration_s", "a value > 0"),
    ("reservoir = 1000", "reservoirs = 1000", "esn.reservoirs", "one of the fields"),
    ("offsets_m = [[0.0, 0.0, 0.0], ", "offsets_m = [", "formation.offsets_m",
     "3 rows of 3 numbers"),
]


@pytest.mark.parametrize("old,new,field,expected", CLI_CASES, ids=[c[2] for c in CLI_CASES])
def test_cli_reproduce_bad_scenario_exits_nonzero_with_one_line(tmp_path, old, new, field,
                                                                expected):
    p = _bad_file(tmp_path, old, new)
    proc = subprocess.run([sys.executable, "-m", "tools", "reproduce", str(p), "--out",
                           str(tmp_path / "runs")], capture_output=True, text=True, timeout=60,
                          cwd=tmp_path)
    assert proc.returncode != 0
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1, proc.stderr
    assert "Traceback" not in proc.stderr
    assert str(p) in lines[0] and f"field '{field}'" in lines[0] and expected in lines[0]
    assert not (tmp_path / "runs").exists()  # failed before the flight: no run folder


def test_cli_reproduce_missing_file_and_bad_controller(tmp_path):
    proc = subprocess.run([sys.executable, "-m", "tools", "reproduce", str(tmp_path / "no.toml")],
                          capture_output=True, text=True, timeout=60, cwd=tmp_path)
    assert proc.returncode != 0 and len(proc.stderr.strip().splitlines()) == 1
    assert "no such scenario file" in proc.stderr and "Traceback" not in proc.stderr
    proc = subprocess.run([sys.executable, "-m", "tools", "reproduce", "paper-b", "--controllers",
                           "pid"], capture_output=True, text=True, timeout=60, cwd=tmp_path)
    assert proc.returncode != 0 and len(proc.stderr.strip().splitlines()) == 1
    assert "--controllers" in proc.stderr and "Traceback" not in proc.stderr


@pytest.mark.parametrize("args,fragment", [
    (["--duration", "0.001"], "field 'scenario.duration_s': expected at least one tick"),
    (["--duration", "-1"], "field 'scenario.duration_s': expected a value > 0"),
    (["--set", "esn.sigma"], "expected NAME=VALUE"),
    (["--set", "esn.bogus=1"], "field 'esn.bogus'"),
    (["--set", "scenario.backend=jsbsim"], "expected kinematic"),
], ids=["shorter than a tick", "negative duration", "override without value", "unknown override",
        "jsbsim backend"])
def test_cli_reproduce_bad_arguments_exit_nonzero_with_one_line(tmp_path, args, fragment):
    proc = subprocess.run([sys.executable, "-m", "tools", "reproduce", "paper-b", "--out",
                           str(tmp_path / "runs"), *args], capture_output=True, text=True,
                          timeout=60, cwd=tmp_path)
    assert proc.returncode != 0
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in proc.stderr, proc.stderr
    assert fragment in lines[0]
    assert not (tmp_path / "runs").exists()


def test_an_unknown_field_of_a_long_table_names_the_nearest_and_stays_short():
    """[controller] has more fields than LIST_ALL_MAX: the error names the nearest ones, not all
    (a listing of every field grew past the one-line limit of the bad-input tests)."""
    from firmware_py.scenario import LIST_ALL_MAX, SCHEMA, ScenarioError, load_scenario

    assert len(SCHEMA["controller"]) > LIST_ALL_MAX
    with pytest.raises(ScenarioError) as err:
        load_scenario("jsbsim-b", {"controller.rejoin_gate": 1.0})
    text = str(err.value)
    assert "one of the fields" in text and "nearest rejoin_gate_m" in text
    assert "path_sync_lag_s" not in text and len(text) < 250
    with pytest.raises(ScenarioError, match="none near it: SCHEMA in firmware_py/scenario.py"):
        load_scenario("jsbsim-b", {"controller.zzzzzz": 1.0})
    # a short table still lists every name
    with pytest.raises(ScenarioError, match=r"\(ax_m, ay_m, z_m\)"):
        load_scenario("jsbsim-b", {"leader.params.bx_m": 1.0})
