"""Run folders: a flight, reproduction, replay or timing leaves `runs/<YYYYmmdd-HHMMSS>-<name>/`.

Generic on purpose (`formation reproduce`, `fly`, `replay` and `timing` use it): create the folder
(`RunFolder.create` under a parent, `RunFolder.exact` for `--run-dir`, `RunFolder.open` for
either), write the checked scenario (`scenario.json`, the loader's `sc.raw` with defaults filled
in), JSON documents such as `metrics.json`, arrays (`write_npz`) and `status.json` (`RunStatus`:
`running`, then `complete` or `incomplete` with the reason); other files (plots, .tlog, ACMI) go
in by `file(name)`.
"""
from __future__ import annotations

import datetime as _dt
import json
import math
import re
import time
from pathlib import Path
from typing import Any

from firmware_py.base.errors import UserError
from firmware_py.base.output_files import write_text_atomic

DEFAULT_ROOT = Path("runs")
STATUS_FILE = "status.json"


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
            raise UserError(f"cannot create a run folder under {root}: "
                            f"{exc.strerror or exc}") from None
        raise UserError(f"cannot create a run folder under {root}: too many runs named {base}")

    @classmethod
    def exact(cls, path: str | Path) -> "RunFolder":
        """Exactly this folder (`--run-dir`), made with its parents if missing; files in it that
        the run writes are replaced."""
        path = Path(path)
        try:
            path.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise UserError(f"cannot create the run folder {path}: {exc.strerror or exc}") from None
        return cls(path)

    @classmethod
    def open(cls, run_dir: str | Path | None, name: str,
             root: str | Path | None = None) -> "RunFolder":
        """`--run-dir` if given, else a new folder `<time>-<name>` under `root` (`--out`)."""
        return cls.exact(run_dir) if run_dir is not None else cls.create(name, root)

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

    def write_npz(self, name: str, **arrays) -> Path:
        p = self.file(name)
        try:
            import numpy as np

            with open(p, "wb") as f:  # a file object: np.savez would append ".npz" to the name
                np.savez_compressed(f, **arrays)
        except OSError as exc:
            raise UserError(f"cannot write {p}: {exc.strerror or exc}") from None
        return p

    def write_status(self, doc: dict) -> Path:
        """status.json, replaced atomically: a reader (or a crash) never sees half of it."""
        p = self.file(STATUS_FILE)
        write_text_atomic(p, json.dumps(_jsonable(doc), indent=2) + "\n")
        return p

    def __str__(self) -> str:
        return str(self.path)


def utc_now() -> str:
    return _dt.datetime.now(_dt.timezone.utc).strftime("%Y-%m-%dT%H:%M:%SZ")


class RunStatus:
    """A run's status.json, as `formation fly` keeps it: `running` from the start, then
    `complete` or `incomplete` with the reason.

    Used as a context manager: if the body raises before `finish`, the folder is marked
    `incomplete` with the error's first line (Ctrl-C: "interrupted") and the error goes on, so
    whatever the run wrote before stays, and says it is partial."""

    def __init__(self, folder: RunFolder, **info: Any) -> None:
        self.folder = folder
        self.doc: dict = {"status": "running", "reason": None, **info, "started_utc": utc_now()}
        self._t0 = time.perf_counter()
        folder.write_status(self.doc)

    def finish(self, status: str, reason: str | None = None, **more: Any) -> None:
        self.doc.update(more)
        self.doc.update({"status": status, "reason": reason, "ended_utc": utc_now(),
                         "wall_s": round(time.perf_counter() - self._t0, 3)})
        self.folder.write_status(self.doc)

    def __enter__(self) -> "RunStatus":
        return self

    def __exit__(self, typ, exc, tb) -> bool:
        if exc is not None and self.doc["status"] == "running":
            if isinstance(exc, KeyboardInterrupt):
                reason = "interrupted"
            else:
                reason = (str(exc).strip().splitlines() or [typ.__name__])[0]
            try:
                self.finish("incomplete", reason)
            except UserError:
                pass  # the folder is gone or unwritable: the original error is the one to show
        return False
