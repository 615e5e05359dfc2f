"""Numba's on-disk cache, kept honest across files.

Numba keys a cached kernel on its own source file only (its modification time and size). A kernel
that has a kernel of another file compiled into it, or reads another file's module-level constants
(they are frozen into the machine code), keeps running the old code after an edit of that other
file. So each kernel module calls `guard_cache` at import with the files its kernels are compiled
from: when any of them changed since the module's kernels were cached, their cache is flushed and
they recompile on their first call. The fingerprint lives beside numba's cache files, in the
module's `__pycache__`.
"""
from __future__ import annotations

import hashlib
from pathlib import Path
from typing import Iterable

__all__ = ["guard_cache", "guard_module", "own_kernels", "sources_fingerprint"]


def sources_fingerprint(sources: Iterable[Path | str]) -> str:
    """A hash of the names and bytes of `sources`, in name order."""
    h = hashlib.sha256()
    for f in sorted(Path(s) for s in sources):
        h.update(f.name.encode())
        h.update(f.read_bytes())
    return h.hexdigest()[:16]


def guard_cache(module_file: str, dispatchers: Iterable, sources: Iterable[Path | str]) -> None:
    """Flush the on-disk cache of `dispatchers` (numba dispatchers of `module_file`) unless it was
    made from the current bytes of `sources`, then record that it now is."""
    stem = Path(module_file).stem
    marker_dir = Path(module_file).parent / "__pycache__"
    marker = marker_dir / f"{stem}.sources-{sources_fingerprint(sources)}"
    if marker.exists():
        return
    for d in dispatchers:
        cache = getattr(d, "_cache", None)
        if cache is not None:
            try:
                cache.flush()
            except OSError:  # a read-only install: numba then keeps its cache in memory only
                pass
    try:
        marker_dir.mkdir(exist_ok=True)
        for old in marker_dir.glob(f"{stem}.sources-*"):
            old.unlink(missing_ok=True)
        marker.touch()
    except OSError:
        pass


def own_kernels(namespace: dict) -> list:
    """The numba dispatchers defined in the module whose globals are `namespace` (not the ones it
    imported from another kernel module, which that module guards)."""
    name = namespace["__name__"]
    return [v for v in namespace.values()
            if hasattr(v, "_cache") and getattr(getattr(v, "py_func", None), "__module__",
                                                None) == name]


def guard_module(namespace: dict, *compiled_in: str) -> None:
    """`guard_cache` for the module whose globals are `namespace` (call it at the module's end):
    its own kernels, over its own file and the files beside it named in `compiled_in`, whose
    kernels or constants its kernels compile in."""
    here = Path(namespace["__file__"])
    guard_cache(str(here), own_kernels(namespace),
                [here, *(here.with_name(name) for name in compiled_in)])
