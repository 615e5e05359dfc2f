"""A campaign's plan: the spec schema, its axes expanded, every run's scenario checked
before the first run."""
from __future__ import annotations

import copy
import hashlib
import itertools
import json
import math
import os
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Mapping

from firmware_py.base.errors import UserError
from firmware_py.scenario import (
    CONTROLLERS,
    ScenarioError,
    field_error,
    resolve_scenario_path,
    scenario_from_dict,
)
from tools.flight.fly import is_timeout_s  # the run time limit is fly_scenario's timeout_s

RESULTS_NAME = "results.jsonl"
PLAN_NAME = "campaign.json"
SPEC_COPY = "spec.toml"
SCENARIO_COPY = "scenario.toml"

STACKS = ("kinematic", "sitl")
CAMPAIGN_FIELDS = ("name", "description", "scenario", "controllers", "stack", "run_timeout_s",
                   "firmware_processes", "keep_tlogs")
# stack = sitl: which runs keep their MAVLink logs (*.tlog: ~230 MB of a 120 s three-UAV flight's
# ~256 MB folder; metrics, truth.npz and the reports stay either way). "all": every run;
# "failed": only the runs that are not ok (diverged, failed, timed out), to replay and debug;
# "none": no run.
KEEP_TLOGS = ("all", "failed", "none")
SPEC_SECTIONS = ("campaign", "overrides", "axes")

# Convenience axis names -> what they set. `seed` moves every random source of the scenario that
# a Monte Carlo sweep means to vary (the scenario seed and the disturbance noise); the reservoir's
# own `esn.seed` is a design choice and is swept by name when wanted.
SEED_FIELDS = ("scenario.seed", "disturbance.noise_seed")
# Vehicle fields: `vehicle.FIELD` (or the bare name of a vehicle-only field such as
# `initial_error_m`) sets FIELD on every [[vehicle]]; `vehicle[i].FIELD` on the i-th only.
VEHICLE_CONVENIENCE = ("initial_error_m",)




@dataclass(frozen=True)
class Axis:
    name: str  # as written in the spec (`seed`, `disturbance.scale`, `initial_error_m`)
    values: tuple[Any, ...]


@dataclass(frozen=True)
class Run:
    index: int  # position in the plan (axes in spec order, the last varying fastest; controllers
    # innermost, so a campaign stopped early has every controller on the same points)
    run_id: str  # content hash of what the run computes: the key `resume` matches rows by
    controller: str
    point: dict[str, Any]  # axis name -> value, as written in the spec
    overrides: dict[str, Any]  # dotted scenario overrides (fixed ones and the point's)
    vehicle_overrides: dict[str, Any]  # "FIELD" (every vehicle) or "[i].FIELD" -> value


@dataclass(frozen=True)
class Plan:
    spec_path: Path
    name: str
    description: str
    stack: str
    controllers: tuple[str, ...]
    scenario_where: str  # the scenario file as the spec named it (for messages and the report)
    scenario_text: str  # the scenario file's TOML text, copied into the campaign folder
    scenario_doc: dict[str, Any]  # parsed, not yet checked (checked per run with its overrides)
    scenario_sha256: str
    fixed: dict[str, Any]  # [overrides] of the spec
    axes: tuple[Axis, ...]
    runs: tuple[Run, ...] = field(repr=False)
    # Wall-clock limit of one run (None: no limit). Not part of what a run computes, so not in
    # run_id: `--run-timeout` may change it on resume without changing the plan.
    run_timeout_s: float | None = None
    # stack = sitl: how many firmware processes host a run's vehicles (`formation fly
    # --firmware-processes`; None: one per vehicle). The same flight either way, so not in run_id.
    firmware_processes: int | None = None
    # stack = sitl: which runs keep their tlogs (KEEP_TLOGS). What a run leaves on disk, not what
    # it computes, so not in run_id: --keep-tlogs may change it on resume.
    keep_tlogs: str = "all"

    def describe(self) -> dict[str, Any]:
        """JSON-ready description (campaign.json): what the report needs besides the rows."""
        return {
            "name": self.name,
            "description": self.description,
            "stack": self.stack,
            "controllers": list(self.controllers),
            "scenario": self.scenario_where,
            "scenario_sha256": self.scenario_sha256,
            "overrides": _jsonable(self.fixed),
            "axes": [{"name": a.name, "values": _jsonable(list(a.values))} for a in self.axes],
            "run_timeout_s": self.run_timeout_s,
            "firmware_processes": self.firmware_processes,
            "keep_tlogs": self.keep_tlogs,
            "n_runs": len(self.runs),
            "runs": [{"index": r.index, "run_id": r.run_id, "controller": r.controller,
                      "point": _jsonable(r.point)} for r in self.runs],
        }


def _is_number(v: Any) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool)


def _expand_range(where: str, key: str, spec: Mapping[str, Any]) -> tuple[Any, ...]:
    """{start, stop, step} or {start, stop, num}: stop included (a sweep 1..10 means ten values)."""
    allowed = {"start", "stop", "step", "num"}
    for k in spec:
        if k not in allowed:
            raise field_error(where, f"{key}.{k}", "start, stop and step or num", k)
    for k in ("start", "stop"):
        if k not in spec:
            raise field_error(where, f"{key}.{k}",
                              "a number (a range needs start and stop)", "nothing")
        if not _is_number(spec[k]) or not math.isfinite(spec[k]):
            raise field_error(where, f"{key}.{k}", "a finite number", spec[k])
    start, stop = spec["start"], spec["stop"]
    if ("step" in spec) == ("num" in spec):
        raise field_error(where, key, "a range with exactly one of step or num", dict(spec))
    if "num" in spec:
        num = spec["num"]
        if not isinstance(num, int) or isinstance(num, bool) or num < 1:
            raise field_error(where, f"{key}.num", "an integer >= 1", num)
        if num == 1:
            if start != stop:
                raise field_error(where, f"{key}.num", "2 or more when start != stop", num)
            return (float(start),)
        # Computed from the ends each time (not by accumulation) so values are exact at both ends.
        return tuple(float(start + (stop - start) * i / (num - 1)) for i in range(num))
    step = spec["step"]
    if not _is_number(step) or not math.isfinite(step) or step == 0:
        raise field_error(where, f"{key}.step", "a non-zero finite number", step)
    if (stop - start) * step < 0:
        raise field_error(where, key, "a step that goes from start towards stop", dict(spec))
    n = int(math.floor((stop - start) / step + 1e-9)) + 1
    if n > 1_000_000:
        raise field_error(where, key, "at most 1000000 values", n)
    if all(isinstance(spec[k], int) for k in ("start", "stop", "step")):
        return tuple(start + i * step for i in range(n))  # integers stay integers (seeds)
    return tuple(float(start + i * step) for i in range(n))


def _axis_values(where: str, name: str, spec: Any) -> tuple[Any, ...]:
    key = f"axes.{name}"
    if isinstance(spec, list):
        if not spec:
            raise field_error(where, key,
                              "a non-empty list or a range {start, stop, step|num}", spec)
        return tuple(spec)
    if isinstance(spec, dict):
        return _expand_range(where, key, spec)
    raise field_error(where, key, "a list of values or a range {start, stop, step|num}", spec)


def _split_target(name: str) -> tuple[str, Any]:
    """Where an axis or override name lands: ("seed", None), ("vehicle", "FIELD" | "[i].FIELD")
    or ("scenario", dotted)."""
    if name == "seed":
        return "seed", None
    if name in VEHICLE_CONVENIENCE:
        return "vehicle", name
    if name.startswith("vehicle."):
        return "vehicle", name[len("vehicle."):]
    if name.startswith("vehicle["):
        return "vehicle", name[len("vehicle"):]
    return "scenario", name


def _resolve(values: Mapping[str, Any]) -> tuple[dict[str, Any], dict[str, Any]]:
    """Spec names -> (dotted scenario overrides, vehicle overrides)."""
    scen: dict[str, Any] = {}
    veh: dict[str, Any] = {}
    for name, value in values.items():
        kind, target = _split_target(name)
        if kind == "seed":
            for f in SEED_FIELDS:
                scen[f] = value
        elif kind == "vehicle":
            veh[target] = value
        else:
            scen[target] = value
    return scen, veh


def apply_vehicle_overrides(doc: dict[str, Any], vehicle_overrides: Mapping[str, Any],
                            where: str) -> dict[str, Any]:
    """A copy of `doc` with the vehicle overrides applied (the loader's dotted overrides cannot
    reach into the [[vehicle]] array)."""
    if not vehicle_overrides:
        return doc

    doc = copy.deepcopy(doc)
    vehicles = doc.get("vehicle")
    if not isinstance(vehicles, list) or not vehicles:
        raise ScenarioError(f"{where}: field 'vehicle': expected one or more [[vehicle]] tables "
                            f"to apply vehicle overrides to, got {vehicles!r}")
    for target, value in vehicle_overrides.items():
        if target.startswith("["):
            close = target.find("]")
            idx_text, rest = target[1:close], target[close + 1:]
            if close < 0 or not idx_text.isdigit() or not rest.startswith(".") or len(rest) < 2:
                raise ScenarioError(f"{where}: field 'vehicle{target}': expected vehicle[INDEX]."
                                    f"FIELD, got {target!r}")
            idx = int(idx_text)
            if idx >= len(vehicles):
                raise ScenarioError(f"{where}: field 'vehicle{target}': expected an index below "
                                    f"{len(vehicles)}, got {idx}")
            vehicles[idx][rest[1:]] = value
        else:
            for v in vehicles:
                v[target] = value
    return doc


def build_scenario(doc: Mapping[str, Any], where: str, overrides: Mapping[str, Any],
                   vehicle_overrides: Mapping[str, Any]):
    """The checked Scenario of one run (raises ScenarioError with one line)."""
    doc = apply_vehicle_overrides(dict(doc), vehicle_overrides, where)
    return scenario_from_dict(doc, where, overrides)


def _jsonable(v: Any) -> Any:
    """Plain JSON values; non-finite floats become null (JSON has no NaN)."""
    if isinstance(v, bool) or v is None or isinstance(v, (int, str)):
        return v
    if isinstance(v, float):
        return v if math.isfinite(v) else None
    if isinstance(v, Mapping):
        return {str(k): _jsonable(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [_jsonable(x) for x in v]
    try:  # numpy scalars and arrays
        import numpy as np

        if isinstance(v, np.generic):
            return _jsonable(v.item())
        if isinstance(v, np.ndarray):
            return _jsonable(v.tolist())
    except ImportError:  # pragma: no cover
        pass
    return str(v)


def run_key(scenario_sha256: str, stack: str, controller: str, overrides: Mapping[str, Any],
            vehicle_overrides: Mapping[str, Any]) -> str:
    """What a run computes, hashed: equal keys ⇔ the same run (used to match rows on resume)."""
    canon = json.dumps({"scenario": scenario_sha256, "stack": stack, "controller": controller,
                        "overrides": _jsonable(dict(sorted(overrides.items()))),
                        "vehicle": _jsonable(dict(sorted(vehicle_overrides.items())))},
                       sort_keys=True, separators=(",", ":"))
    return hashlib.sha256(canon.encode()).hexdigest()[:16]


def load_plan(spec_path: str | os.PathLike, *, scenario_file: str | os.PathLike | None = None,
              scenario_where: str | None = None, check: bool = True) -> Plan:
    """Read a campaign spec, expand its combinations and (with `check`) check every run's scenario.

    `scenario_file` reads the scenario from another file than the spec names (resume reads the
    copy kept in the campaign folder), still labelled `scenario_where` in messages.
    Any problem raises UserError (or ScenarioError) with one line naming the field.
    """
    spec_path = Path(spec_path)
    where = str(spec_path)
    spec = _read_toml(spec_path, where, "no such campaign spec")
    for key in spec:
        if key not in SPEC_SECTIONS:
            raise field_error(where, key, "a section among " + ", ".join(SPEC_SECTIONS), key)
    camp = _campaign_section(where, spec.get("campaign"), spec_path.stem)
    if scenario_file is None:
        scenario_file = _scenario_path(spec_path, camp["scenario"])
        scenario_where = scenario_where or str(scenario_file)
    scenario_where = scenario_where or str(scenario_file)
    scen_text, scen_doc = _read_scenario(where, Path(scenario_file), scenario_where)
    sha = hashlib.sha256(scen_text.encode()).hexdigest()
    fixed = _fixed_overrides(where, spec.get("overrides", {}))
    axes = _axes(where, spec.get("axes", {}))
    runs = _expand(sha, camp["stack"], camp["controllers"], fixed, axes)
    if not runs:  # pragma: no cover - product of non-empty axes is non-empty
        raise field_error(where, "axes", "at least one combination", 0)

    plan = Plan(spec_path, camp["name"], camp["description"], camp["stack"],
                tuple(camp["controllers"]), scenario_where, scen_text, scen_doc, sha, fixed,
                tuple(axes), tuple(runs), camp["run_timeout_s"], camp["firmware_processes"],
                camp["keep_tlogs"])
    if check:
        check_plan(plan)
    return plan


def _read_toml(path: Path, where: str, missing: str) -> dict:
    try:
        return tomllib.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise UserError(f"{where}: {missing}") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise UserError(f"{where}: cannot read: {exc}") from None
    except tomllib.TOMLDecodeError as exc:
        raise UserError(f"{where}: not valid TOML: {exc}") from None


def _campaign_section(where: str, camp: Any, default_name: str) -> dict:
    """The [campaign] table, checked field by field, with its defaults filled in."""
    if not isinstance(camp, dict):
        raise field_error(where, "campaign", "a [campaign] table", camp)
    for key in camp:
        if key not in CAMPAIGN_FIELDS:
            raise field_error(where, f"campaign.{key}",
                              "one of the fields " + ", ".join(CAMPAIGN_FIELDS), key)
    name = camp.get("name", default_name)
    if not isinstance(name, str) or not name or any(c in name for c in "/\\\0"):
        raise field_error(where, "campaign.name", "a non-empty name without slashes", name)
    description = camp.get("description", "")
    if not isinstance(description, str):
        raise field_error(where, "campaign.description", "a string", description)
    stack = camp.get("stack", "kinematic")
    if stack not in STACKS:
        raise field_error(where, "campaign.stack", "one of " + ", ".join(STACKS), stack)
    controllers = camp.get("controllers")
    if not isinstance(controllers, list) or not controllers:
        raise field_error(where, "campaign.controllers",
                          "a non-empty list of " + ", ".join(CONTROLLERS), controllers)
    for i, c in enumerate(controllers):
        if c not in CONTROLLERS:
            raise field_error(where, f"campaign.controllers[{i}]",
                              "one of " + ", ".join(CONTROLLERS), c)
    if len(set(controllers)) != len(controllers):
        raise field_error(where, "campaign.controllers", "distinct controllers", controllers)
    run_timeout_s = camp.get("run_timeout_s")
    if run_timeout_s is not None:
        if not is_timeout_s(run_timeout_s):
            raise field_error(where, "campaign.run_timeout_s", "a positive number of seconds",
                              run_timeout_s)
        run_timeout_s = float(run_timeout_s)
    processes = _firmware_processes(where, stack, camp.get("firmware_processes"))
    keep_tlogs = _keep_tlogs(where, stack, camp.get("keep_tlogs", "all"))
    scen_name = camp.get("scenario")
    if not isinstance(scen_name, str) or not scen_name:
        raise field_error(where, "campaign.scenario", "a scenario name or path", scen_name)
    return {"name": name, "description": description, "stack": stack,
            "controllers": controllers, "run_timeout_s": run_timeout_s,
            "firmware_processes": processes, "keep_tlogs": keep_tlogs, "scenario": scen_name}


def _firmware_processes(where: str, stack: str, processes: Any) -> int | None:
    """`campaign.firmware_processes`: None, or a whole number ≥ 1 for a sitl campaign (its upper
    bound, the scenario's vehicles, is checked with the runs' scenarios in `check_plan`)."""
    if processes is None:
        return None
    if stack != "sitl":
        raise field_error(where, "campaign.firmware_processes",
                          'nothing (it is for stack = "sitl", whose firmwares are processes)',
                          processes)
    if isinstance(processes, bool) or not isinstance(processes, int) or processes < 1:
        raise field_error(where, "campaign.firmware_processes", "a whole number of 1 or more",
                          processes)
    return processes


def keep_tlogs_expected(stack: str, keep: Any) -> str | None:
    """The one rule of `campaign.keep_tlogs` and `--keep-tlogs`: None when `keep` may be a
    campaign's of this `stack`, else what was expected (one of KEEP_TLOGS; other than "all" only
    for a sitl campaign, the one stack that writes tlogs)."""
    if keep not in KEEP_TLOGS:
        return "one of " + ", ".join(KEEP_TLOGS)
    if keep != "all" and stack != "sitl":
        return f'all (the default; stack = "sitl" alone writes tlogs, this one is {stack})'
    return None


def _keep_tlogs(where: str, stack: str, keep: Any) -> str:
    """`campaign.keep_tlogs`, checked by `keep_tlogs_expected`."""
    expected = keep_tlogs_expected(stack, keep)
    if expected is not None:
        raise field_error(where, "campaign.keep_tlogs", expected, keep)
    return keep


def _scenario_path(spec_path: Path, scen_name: str) -> Path:
    """A shipped scenario's name, or a path: from the working directory, else beside the spec."""
    scen_path = resolve_scenario_path(scen_name)
    if not scen_path.is_absolute() and not scen_path.exists():
        beside = spec_path.parent / scen_path
        if beside.exists():
            scen_path = beside
    return scen_path


def _read_scenario(where: str, scenario_file: Path, scenario_where: str) -> tuple[str, dict]:
    try:
        scen_text = scenario_file.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise field_error(where, "campaign.scenario",
                          "an existing scenario", str(scenario_file)) from None
    except (OSError, UnicodeDecodeError) as exc:
        raise UserError(f"{scenario_where}: cannot read: {exc}") from None
    try:
        return scen_text, tomllib.loads(scen_text)
    except tomllib.TOMLDecodeError as exc:
        raise UserError(f"{scenario_where}: not valid TOML: {exc}") from None


def _fixed_overrides(where: str, fixed: Any) -> dict[str, Any]:
    if not isinstance(fixed, dict):
        raise field_error(where, "overrides", "an [overrides] table of dotted names", fixed)
    fixed = _flatten(fixed)
    if "controller.kind" in fixed:
        raise field_error(where, "overrides.controller.kind", "no value (use campaign.controllers)",
                          fixed["controller.kind"])
    return fixed


def _axes(where: str, axes_doc: Any) -> list[Axis]:
    """The [axes] table: one Axis per swept field, distinct values, no two axes on one field."""
    if not isinstance(axes_doc, dict):
        raise field_error(where, "axes", "an [axes] table", axes_doc)
    axes_doc = _flatten(axes_doc, stop_at_ranges=True)
    axes = []
    targets_seen: dict[str, str] = {}
    for aname, aspec in axes_doc.items():
        if aname in ("controller.kind", "controller", "controllers"):
            raise field_error(where, f"axes.{aname}",
                              "no axis (list controllers in campaign.controllers)", aspec)
        values = _axis_values(where, aname, aspec)
        if len(set(json.dumps(_jsonable(v), sort_keys=True) for v in values)) != len(values):
            raise field_error(where, f"axes.{aname}", "distinct values", list(values))
        s, v = _resolve({aname: values[0]})
        for t in [*s, *(f"vehicle.{k}" for k in v)]:
            if t in targets_seen:
                raise field_error(where, f"axes.{aname}",
                                  f"a field no other axis sets ('{targets_seen[t]}'"
                                  f" sets {t})", aname)
            targets_seen[t] = aname
        axes.append(Axis(aname, values))
    return axes


def _expand(sha: str, stack: str, controllers: list[str], fixed: dict[str, Any],
            axes: list[Axis]) -> list[Run]:
    """Every combination of the axes' values, times every controller, in spec order."""
    fixed_scen, fixed_veh = _resolve(fixed)
    runs = []
    for combo in itertools.product(*(a.values for a in axes)):
        point = {a.name: v for a, v in zip(axes, combo)}
        scen_o, veh_o = _resolve(point)
        overrides = {**fixed_scen, **scen_o}
        veh = {**fixed_veh, **veh_o}
        for c in controllers:
            runs.append(Run(len(runs), run_key(sha, stack, c, overrides, veh), c, point,
                            overrides, veh))
    return runs


def _flatten(d: Mapping[str, Any], prefix: str = "", stop_at_ranges: bool = False
             ) -> dict[str, Any]:
    """TOML nested tables -> dotted names (`[overrides.esn] sigma = 1` ≡ `"esn.sigma" = 1`);
    for axes, a table with `start` is a range, not a section."""
    out: dict[str, Any] = {}
    for k, v in d.items():
        name = f"{prefix}{k}"
        if isinstance(v, dict) and v and not (stop_at_ranges and "start" in v):
            out.update(_flatten(v, name + ".", stop_at_ranges))
        else:
            out[name] = v
    return out


def check_plan(plan: Plan) -> None:
    """Check every run's scenario against the schema before any run starts; name the axis.

    Each distinct (overrides, vehicle overrides) is checked once; controllers share it."""
    seen: set[str] = set()
    for run in plan.runs:
        key = json.dumps(_jsonable([sorted(run.overrides.items()),
                                    sorted(run.vehicle_overrides.items())]))
        if key in seen:
            continue
        seen.add(key)
        try:
            sc = build_scenario(plan.scenario_doc, plan.scenario_where, run.overrides,
                                run.vehicle_overrides)
        except ScenarioError as exc:
            shown = ", ".join(f"{k} = {json.dumps(_jsonable(v))}" for k, v in run.point.items())
            at = f" (at {shown})" if shown else ""
            raise UserError(f"{plan.spec_path}{at}: {exc}") from None
        k = plan.firmware_processes
        if k is not None and k > sc.n_vehicles:
            raise field_error(str(plan.spec_path), "campaign.firmware_processes",
                              f"at most the scenario's {sc.n_vehicles} vehicles", k)


