"""Run folders: every flight or reproduction leaves `runs/<YYYYmmdd-HHMMSS>-<scenario>/`.

Generic on purpose (`formation reproduce` and `formation fly` both use it): create the folder,
write the checked scenario (`scenario.json`, the loader's `sc.raw` with defaults filled in) and
JSON documents such as `metrics.json`; other files (plots, .tlog, ACMI) go in by `path(name)`.
"""
from __future__ import annotations

import json
import math
import re
import time
from pathlib import Path
from typing import Any

from tools.errors import UserError

DEFAULT_ROOT = Path("runs")


def _slug(name: str) -> str:
    s = re.sub(r"[^A-Za-z0-9._-]+", "-", name).strip("-.")
    return s or "scenario"


def _jsonable(obj: Any) -> Any:
    """Numpy scalars/arrays to plain Python; NaN and ±inf to None (JSON has no NaN)."""
    try:
        import numpy as np
    except ImportError:  # pragma: no cover
        np = None
    if np is not None:
        if isinstance(obj, np.ndarray):
            return [_jsonable(v) for v in obj.tolist()]
        if isinstance(obj, np.generic):
            obj = obj.item()
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, dict):
        return {str(k): _jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_jsonable(v) for v in obj]
    return obj


class RunFolder:
    """One run's folder. `RunFolder.create(scenario_name, root)` makes a new, unique one."""

    def __init__(self, path: Path) -> None:
        self.path = Path(path)

    @classmethod
    def create(cls, scenario_name: str, root: str | Path | None = None,
               stamp: str | None = None) -> "RunFolder":
        root = Path(root) if root is not None else DEFAULT_ROOT
        stamp = stamp or time.strftime("%Y%m%d-%H%M%S", time.gmtime())
        base = f"{stamp}-{_slug(scenario_name)}"
        try:
            root.mkdir(parents=True, exist_ok=True)
            for n in range(1000):  # two runs in the same second get -2, -3, …
                path = root / (base if n == 0 else f"{base}-{n + 1}")
                try:
                    path.mkdir()
                    return cls(path)
                except FileExistsError:
                    continue
        except OSError as exc:
            raise UserError(f"cannot create a run folder under {root}: {exc.strerror or exc}") from None
        raise UserError(f"cannot create a run folder under {root}: too many runs named {base}")

    def file(self, name: str) -> Path:
        return self.path / name

    def write_json(self, name: str, doc: Any) -> Path:
        p = self.file(name)
        try:
            p.write_text(json.dumps(_jsonable(doc), indent=2, sort_keys=False) + "\n",
                         encoding="utf-8")
        except OSError as exc:
            raise UserError(f"cannot write {p}: {exc.strerror or exc}") from None
        return p

    def write_scenario(self, scenario) -> Path:
        return self.write_json("scenario.json", scenario.raw)

    def write_metrics(self, metrics: dict) -> Path:
        return self.write_json("metrics.json", metrics)

    def write_text(self, name: str, text: str) -> Path:
        p = self.file(name)
        try:
            p.write_text(text, encoding="utf-8")
        except OSError as exc:
            raise UserError(f"cannot write {p}: {exc.strerror or exc}") from None
        return p

    def __str__(self) -> str:
        return str(self.path)
