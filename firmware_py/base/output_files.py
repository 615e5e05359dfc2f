"""The files a process writes for others to read (ports, reports, markers): checked before the
run, so that a folder that cannot be written is one line at the start, not a traceback at the
end; and written whole or not at all."""
from __future__ import annotations

import json
import os
from pathlib import Path

from firmware_py.base.errors import UserError

__all__ = ["check_folder", "write_json_atomic", "write_text_atomic"]


def check_folder(folder: Path | str, what: str) -> None:
    """Create `folder` if need be; UserError (one line, naming `what`, the option) when it cannot
    be created or written into."""
    folder = Path(folder)
    try:
        folder.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise UserError(f"{what}: cannot create the folder {folder}: "
                        f"{exc.strerror or exc}") from None
    if not os.access(folder, os.W_OK):
        raise UserError(f"{what}: the folder {folder} is not writable")


def write_text_atomic(path: Path | str, text: str) -> None:
    """`text` (UTF-8) at `path`, which a reader, or a crash, sees complete or not at all (written
    beside it, then renamed); UserError (one line) when it cannot be written. Its folder must
    exist (`check_folder` makes it before the run)."""
    path = Path(path)
    tmp = path.with_name(path.name + ".tmp")
    try:
        tmp.write_text(text, encoding="utf-8")
        os.replace(tmp, path)
    except OSError as exc:
        raise UserError(f"cannot write {path}: {exc.strerror or exc}") from None


def write_json_atomic(path: Path | str, doc: dict) -> None:
    """`doc` as one line of JSON at `path`, as `write_text_atomic` writes."""
    write_text_atomic(path, json.dumps(doc))
