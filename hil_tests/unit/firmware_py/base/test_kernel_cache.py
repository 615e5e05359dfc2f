"""`guard_cache`: a module's cached kernels are flushed when, and only when, a file they are
compiled from changed; and every bridge kernel module guards the files it compiles in."""
from __future__ import annotations

from pathlib import Path

from firmware_py.base.kernel_cache import guard_cache, own_kernels, sources_fingerprint


class _Cache:
    def __init__(self) -> None:
        self.flushes = 0

    def flush(self) -> None:
        self.flushes += 1


class _Dispatcher:
    def __init__(self) -> None:
        self._cache = _Cache()


def test_the_cache_is_flushed_once_per_change_of_a_source(tmp_path: Path) -> None:
    mod, dep = tmp_path / "kernels.py", tmp_path / "constants.py"
    mod.write_text("# kernels\n")
    dep.write_text("CRC = 1\n")
    d = _Dispatcher()
    guard_cache(str(mod), [d], [mod, dep])
    assert d._cache.flushes == 1  # no record of what the cache was made from: flushed
    guard_cache(str(mod), [d], [mod, dep])
    assert d._cache.flushes == 1  # nothing changed
    dep.write_text("CRC = 2\n")  # only the other file: numba alone would keep the old code
    guard_cache(str(mod), [d], [mod, dep])
    assert d._cache.flushes == 2
    guard_cache(str(mod), [d], [mod, dep])
    assert d._cache.flushes == 2
    markers = list((tmp_path / "__pycache__").glob("kernels.sources-*"))
    assert [m.name for m in markers] == [f"kernels.sources-{sources_fingerprint([mod, dep])}"]


def test_the_bridge_kernels_guard_every_file_they_compile_in() -> None:
    import mavlink_bridge.rx_kernel as rx
    import mavlink_bridge.tlog_scan as ts
    import mavlink_bridge.tx_kernel as tx

    # own_kernels finds each module's own dispatchers, not the ones it imports
    assert {k.py_func.__name__ for k in own_kernels(vars(ts))} == {"_record", "_walk", "_x25"}
    assert "ingest" in {k.py_func.__name__ for k in own_kernels(vars(rx))}
    assert "_x25" not in {k.py_func.__name__ for k in own_kernels(vars(rx))}
    assert "state_frames" in {k.py_func.__name__ for k in own_kernels(vars(tx))}
    # each one's marker is the fingerprint of its current sources
    bridge = Path(rx.__file__).parent
    for mod, files in ((ts, ("frames.py", "tlog_scan.py")),
                       (rx, ("frames.py", "tlog_scan.py", "rx_kernel.py")),
                       (tx, ("codec.py", "frames.py", "tlog_scan.py", "tx_kernel.py"))):
        stem = Path(mod.__file__).stem
        fp = sources_fingerprint(bridge / f for f in files)
        assert (bridge / "__pycache__" / f"{stem}.sources-{fp}").exists(), stem
