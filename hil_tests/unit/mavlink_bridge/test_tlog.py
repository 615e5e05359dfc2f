""".tlog writing and reading: our reader and pymavlink's agree; damage is reported with offsets."""
import os
import subprocess
import sys
import time

import numpy as np
import pytest
from pymavlink import mavutil

from firmware_py.base.errors import UserError
from firmware_py.base.structs import (
    ActuatorCommand,
    FormationTelemetry,
    NeighbourState,
    VehicleState,
)
from hil_tests.support.bridge_helpers import drain
from mavlink_bridge import open_link, read_tlog
from mavlink_bridge.tlog import TlogWriter


@pytest.fixture
def written(tmp_path):
    """A flight-like exchange over real sockets, both ends recording."""
    pa, pb = tmp_path / "sim.tlog", tmp_path / "fw.tlog"
    sim = open_link("udpin:127.0.0.1:0", sysid=250, compid=1, tlog_path=pa)
    fw = open_link(f"udpout:127.0.0.1:{sim.local_port}", sysid=1, compid=1, tlog_path=pb)
    fw.send_heartbeat()
    drain(sim, lambda o: len(o) >= 1)
    for k in range(200):
        s = VehicleState(1)
        s.time_usec = 2000 * k
        s.x_m = 0.5 * k
        s.airspeed_m_s = 20.0
        sim.send_state(s)
        drain(fw, lambda o: len(o) >= 2)
        a = ActuatorCommand(1)
        a.time_usec = s.time_usec
        n = NeighbourState(1)
        n.time_usec = s.time_usec
        with fw.hold():
            fw.send_neighbour(n)
            fw.send_actuator(a)
        drain(sim, lambda o: len(o) >= 3)
    sim.close()
    fw.close()
    return pa, pb


def _pymavlink_read(path):
    conn = mavutil.mavlink_connection(str(path))
    out = []
    while True:
        m = conn.recv_match()
        if m is None:
            break
        out.append(m)
    conn.close()
    return out


def test_written_tlog_reads_back_identically_with_ours_and_pymavlink(written):
    for path in written:
        ours = list(read_tlog(path))
        theirs = _pymavlink_read(path)
        assert len(ours) == 1 + 200 * 5 == len(theirs)
        for (t_us, a), b in zip(ours, theirs):
            assert a.get_type() == b.get_type()
            assert a.to_dict() == b.to_dict()
            assert bytes(a.get_msgbuf()) == bytes(b.get_msgbuf())
            assert abs(t_us / 1e6 - b._timestamp) < 1e-6
        times = [t for t, _ in ours]
        assert times == sorted(times) and abs(times[0] / 1e6 - time.time()) < 600


def _counts(r):
    return (r.records, r.decoded, dict(r.undecoded), r.crc_errors, r.errors, r.n_errors,
            r.end_offset, r.stop_reason)


def _damaged(tmp_path, path, damage):
    if damage is None:
        return path
    data = bytearray(path.read_bytes())
    if damage == "truncated":
        data = data[:-5]
    elif damage == "corrupt":
        data[8 + 400] = 0x00  # into some record's bytes
        data[8 * 40 + 1234] = 0xFD
    else:
        data[len(data) // 2] ^= 0xFF
    out = tmp_path / f"damaged-{damage}.tlog"
    out.write_bytes(bytes(data))
    return out


@pytest.mark.parametrize("damage", [None, "truncated", "corrupt", "crc"])
def test_lazy_reader_yields_the_same_messages_and_counts(tmp_path, written, damage):
    """`lazy`: the per-tick messages are FastMessages (nothing built until a field is read):
    the same types, fields, frames, times and counts as the eager reader, damaged logs too."""
    from mavlink_bridge.frames import FAST_MSGIDS, FastMessage

    path = _damaged(tmp_path, written[1], damage)
    eager, lazy = read_tlog(path), read_tlog(path, lazy=True)
    a, b = list(eager), list(lazy)
    assert _counts(eager) == _counts(lazy) and len(a) == len(b) > 0
    n_fast = 0
    for (ta, ma), (tb, mb) in zip(a, b):
        assert ta == tb and ma.get_type() == mb.get_type()
        assert bytes(ma.get_msgbuf()) == bytes(mb.get_msgbuf())
        assert (ma.get_srcSystem(), ma.get_srcComponent(), ma.get_seq()) == \
            (mb.get_srcSystem(), mb.get_srcComponent(), mb.get_seq())
        if mb.get_msgId() in FAST_MSGIDS:
            n_fast += 1
            assert isinstance(mb, FastMessage) and mb._full is None
            assert mb.unpacked() == type(ma).unpacker.unpack(
                bytes(ma.get_payload()) + bytes(type(ma).unpacker.size - len(ma.get_payload())))
            if mb.get_type() == "DEBUG_FLOAT_ARRAY":
                assert mb.name == ma.name
        assert mb.to_dict() == ma.to_dict() and mb == ma
    assert n_fast >= 4 * 100


@pytest.mark.parametrize("damage", [None, "truncated", "corrupt", "crc"])
@pytest.mark.parametrize("sysid", [None, 1, 250])
def test_iter_msgid_yields_what_the_full_reader_filters(tmp_path, written, damage, sysid):
    """`iter_msgid` (the compiled scan on a clean log, the full reader on any other): the same
    records of the id, by sender when asked, with the same times, frames and counts."""
    from mavlink_bridge import tlog_scan
    from mavlink_bridge.frames import FastMessage

    for path in written:
        path = _damaged(tmp_path, path, damage)
        for msgid in (350, 93, 115):
            full, fast = read_tlog(path, lazy=True), read_tlog(path)
            want = [(t, bytes(m.get_msgbuf()), m.unpacked()) for t, m in full
                    if m.get_msgId() == msgid and sysid in (None, m.get_srcSystem())]
            got = list(fast.iter_msgid(msgid, sysid))
            assert [(t, bytes(m.get_msgbuf()), m.unpacked()) for t, m in got] == want
            assert all(isinstance(m, FastMessage) for _, m in got)
            assert _counts(fast) == _counts(full), (path.name, msgid)
            # the compiled walk took the clean logs, and left every damaged one to the reader
            clean = tlog_scan.scan(path.read_bytes(), msgid, sysid) is not None
            assert clean == (damage is None), (path.name, damage)
    assert any(len(list(read_tlog(p).iter_msgid(350, 1))) >= 200 for p in written)


def test_iter_msgid_reads_a_timestamp_past_2_63_as_the_full_reader_does(tmp_path):
    """A timestamp is an unsigned 64-bit big-endian number: one at or past 2⁶³ (a damaged or
    foreign log's) is read by the compiled scan as the full reader reads it (it came out
    negative before 2026-12-18); such a file is clean (neither checks times)."""
    from pymavlink.dialects.v20 import common as v2

    from mavlink_bridge import tlog_scan

    mav = v2.MAVLink(None, srcSystem=1, srcComponent=1)
    path = tmp_path / "high-ts.tlog"
    with TlogWriter(path) as w:
        for k, t_us in enumerate((5, 2**63 - 1, 2**63, 2**64 - 1)):
            w.write(v2.MAVLink_servo_output_raw_message(k, 0, *([1500] * 8)).pack(mav), t_us)
    want = [t for t, _ in read_tlog(path, lazy=True)]
    assert tlog_scan.scan(path.read_bytes(), 36) is not None  # the compiled scan reads it
    assert [t for t, _ in read_tlog(path).iter_msgid(36)] == want == [5, 2**63 - 1, 2**63,
                                                                        2**64 - 1]


def test_iter_msgid_of_a_real_ardupilot_log_falls_back_to_the_full_reader(foreign_tlog):
    """ArduPilot's log holds messages of its own dialect: the scan hands it to the full reader,
    which counts them, and the records of the id are those the full reader finds."""
    full, fast = read_tlog(foreign_tlog, lazy=True), read_tlog(foreign_tlog)
    want = [t for t, m in full if m.get_msgId() == 36]  # SERVO_OUTPUT_RAW
    assert [t for t, _ in fast.iter_msgid(36)] == want and want
    assert _counts(fast) == _counts(full) and fast.undecoded


def test_iter_msgid_refuses_a_message_that_is_not_per_tick(written):
    with pytest.raises(ValueError, match="message id 0"):
        list(read_tlog(written[0]).iter_msgid(0))


def test_mavlogdump_reads_our_tlog(written):
    out = subprocess.run([sys.executable, "-m", "pymavlink.tools.mavlogdump", str(written[0])],
                         capture_output=True, text=True, timeout=120)
    if out.returncode != 0 and "No module named" in out.stderr:
        tool = os.path.join(os.path.dirname(mavutil.__file__), "tools", "mavlogdump.py")
        out = subprocess.run([sys.executable, tool, str(written[0])], capture_output=True,
                             text=True, timeout=120)
    assert out.returncode == 0, out.stderr[-500:]
    lines = [ln for ln in out.stdout.splitlines() if ln.strip()]
    assert sum("HIL_ACTUATOR_CONTROLS" in ln for ln in lines) == 200
    assert sum("HIL_STATE_QUATERNION" in ln for ln in lines) == 200


def test_real_ardupilot_log_is_read_to_the_end_counting_foreign_messages(foreign_tlog):
    r = read_tlog(foreign_tlog)
    n = sum(1 for _ in r)
    assert r.records == 53446  # the README's count
    assert n == r.decoded and r.decoded + sum(r.undecoded.values()) == r.records
    assert r.undecoded["AHRS2"] > 0 and r.undecoded["EKF_STATUS_REPORT"] > 0
    assert r.stop_reason is None and r.end_offset == os.path.getsize(foreign_tlog)
    assert r.crc_errors == 0 and r.errors == []


def test_truncated_tlog_reports_the_offset(tmp_path, written):
    data = written[0].read_bytes()
    full = list(read_tlog(written[0]))
    cut = tmp_path / "cut.tlog"
    cut.write_bytes(data[:-5])
    r = read_tlog(cut)
    got = list(r)
    assert len(got) == len(full) - 1
    assert r.stop_reason.startswith(f"truncated record at byte {r.end_offset}")


def test_corrupt_region_is_skipped_and_reported(tmp_path, written):
    data = bytearray(written[0].read_bytes())
    full = list(read_tlog(written[0]))
    # overwrite the frame start of the 11th record
    r0 = read_tlog(written[0])
    offsets, o = [], 0
    for _t, m in r0:
        offsets.append(o)
        o += 8 + len(m.get_msgbuf())
    bad_at = offsets[10]
    data[bad_at + 8] = 0x00
    p = tmp_path / "bad.tlog"
    p.write_bytes(bytes(data))
    r = read_tlog(p)
    got = list(r)
    assert len(got) == len(full) - 1
    assert r.errors[0][0] == bad_at and "corrupt" in r.errors[0][1]
    assert r.stop_reason is None
    # a CRC error in a record is counted and reported at its offset
    data = bytearray(written[0].read_bytes())
    data[offsets[20] + 8 + 12] ^= 0xFF
    p.write_bytes(bytes(data))
    r = read_tlog(p)
    assert len(list(r)) == len(full) - 1 and r.crc_errors == 1 and r.errors[0][0] == offsets[20]
    # without resync the reader stops there
    r = read_tlog(p, resync=False)
    assert len(list(r)) == 20 and str(offsets[20]) in r.stop_reason


def test_garbage_file_and_missing_file():
    with pytest.raises(UserError):
        read_tlog("/nonexistent/x.tlog")


def test_garbage_file_does_not_raise(tmp_path):
    p = tmp_path / "junk.tlog"
    p.write_bytes(os.urandom(100_000))
    r = read_tlog(p)
    list(r)
    assert r.stop_reason is not None or r.n_errors > 0


def test_writer_in_missing_directory_is_a_user_error(tmp_path):
    with pytest.raises(UserError):
        TlogWriter(tmp_path / "no" / "such" / "dir.tlog")


def test_feed_message_of_the_lazy_reader_equals_feeding_its_frame(written, tmp_path):
    """The replay's `Link.feed_message`: a FastMessage of the lazy reader (parsed and CRC-checked
    there) is delivered and counted as `feed` of its frame bytes; a sequence gap, a sender not
    allowed and a non-fast message too."""
    from hil_tests.unit.mavlink_bridge.test_fastpath import _r, _snapshot

    def delivered(got):
        return lambda m, o: got.append(
            (m.get_type(), m.get_srcSystem(), m.get_srcComponent(), m.get_seq(),
             repr(sorted(m.to_dict().items())), bytes(m.get_msgbuf()), _r(o)))

    for allowed in (None, {250}):
        a = open_link("udpin:127.0.0.1:0", sysid=1, compid=1, allowed_sysids=allowed)
        b = open_link("udpin:127.0.0.1:0", sysid=1, compid=1, allowed_sysids=allowed)
        try:
            ga, gb = [], []
            msgs = [m for k, (_t, m) in enumerate(read_tlog(written[0], lazy=True)) if k != 7]
            for m in msgs:
                na = a.feed(bytes(m.get_msgbuf()), delivered(ga))
                nb = b.feed_message(m, delivered(gb))
                assert na == nb
            assert ga == gb and len(ga) > 0
            assert _snapshot(a) == _snapshot(b)
            assert a.counters.seq_gaps + a.counters.seq_gaps_forwarded > 0
        finally:
            a.close()
            b.close()


@pytest.mark.parametrize("lazy", [False, True])
@pytest.mark.parametrize("damage", [None, "truncated", "corrupt", "crc"])
def test_the_clean_walk_reads_what_the_record_by_record_reader_reads(tmp_path, written,
                                                                      monkeypatch, lazy, damage):
    """From `CLEAN_WALK_MIN_BYTES` on, iteration walks the file with the compiled scan first and,
    when it is clean, reads its records without checking each frame again: the same times,
    frames, ids, senders and counts as record by record; a damaged file is read record by record
    as before (its errors and offsets)."""
    import mavlink_bridge.tlog as tlog
    from mavlink_bridge import tlog_scan

    path = _damaged(tmp_path, written[1], damage)
    # the walk finds the undamaged file clean (so its records are read the walk's way)
    assert (tlog_scan.scan(path.read_bytes(), -1) is not None) == (damage is None)
    monkeypatch.setattr(tlog, "CLEAN_WALK_MIN_BYTES", 0)  # the walk for this small file too
    walked = read_tlog(path, lazy=lazy)
    a = list(walked)
    by_record = read_tlog(path, lazy=lazy)
    b = list(by_record._iter_records())
    assert _counts(walked) == _counts(by_record) and len(a) == len(b) > 0
    assert walked.end_offset == by_record.end_offset
    for (ta, ma), (tb, mb) in zip(a, b):
        assert ta == tb and type(ma) is type(mb) and ma.get_type() == mb.get_type()
        assert bytes(ma.get_msgbuf()) == bytes(mb.get_msgbuf())
        assert (ma.get_srcSystem(), ma.get_srcComponent(), ma.get_seq()) == \
            (mb.get_srcSystem(), mb.get_srcComponent(), mb.get_seq())
        assert ma.to_dict() == mb.to_dict()
        if ma.get_type() == "DEBUG_FLOAT_ARRAY":
            assert ma.name == mb.name


def test_a_foreign_log_is_read_record_by_record(foreign_tlog, monkeypatch):
    """ArduPilot's own messages make the compiled walk give up: the record-by-record reader
    counts them, whatever the file's size."""
    import mavlink_bridge.tlog as tlog

    assert os.path.getsize(foreign_tlog) >= tlog.CLEAN_WALK_MIN_BYTES
    r = read_tlog(foreign_tlog, lazy=True)
    assert sum(1 for _ in r) == r.decoded and r.undecoded["AHRS2"] > 0


def _nbr_log(tmp_path):
    """A tlog of DEBUG_FLOAT_ARRAY records written by real links: NBR rows of vehicle 2 (valid,
    invalid, with a held θ, far θ), FORM rows, rows the codec refuses (layout, non-finite, out of
    range, a wrong name), rows of another sender and of the simulator's component."""
    import struct

    from mavlink_bridge import codec

    path = tmp_path / "nbr.tlog"
    w = TlogWriter(path)
    links = {(s, c): open_link("udpin:127.0.0.1:0", sysid=s, compid=c) for s, c in
             ((2, 1), (3, 1), (2, 51))}
    rng = np.random.default_rng(5)
    head = struct.Struct("<QH10s16f")
    try:
        for k in range(300):
            for (s, _c), ln in links.items():
                n = NeighbourState(s)
                n.time_usec = 2000 * k
                n.e_m[:] = rng.normal(0.0, 3.0, 3)
                n.ftilde_m_s[:] = rng.normal(0.0, 1.0, 3)
                n.theta_rad = 1234.5678 + 0.01 * (k // 3)
                n.valid = k % 7 != 0
                n.topology = k % 2
                payload = codec.neighbour_payload(n)
                if k % 11 == 5:  # a layout the codec does not know
                    payload = payload[:8] + struct.pack("<H", 2) + payload[10:]
                elif k % 13 == 6:  # a NaN
                    vals = list(head.unpack(payload))
                    vals[4] = float("nan")
                    payload = head.pack(*vals)
                elif k % 17 == 7:  # valid neither 0 nor 1
                    vals = list(head.unpack(payload))
                    vals[17] = 0.5  # data[14]
                    payload = head.pack(*vals)
                elif k % 19 == 8:
                    payload = payload[:10] + b"NBRX" + payload[14:]
                ln._tlog = w
                ln.send_payload(codec.MSG_DEBUG_FLOAT_ARRAY, payload)
                if k % 5 == 0:
                    t = FormationTelemetry(s)
                    t.time_usec = 2000 * k
                    ln.send_telemetry(t)
    finally:
        for ln in links.values():
            ln._tlog = None
            ln.close()
        w.close()
    return path


def test_the_compiled_nbr_rows_are_the_codec_s(tmp_path):
    """tlog.neighbour_rows (the compiled receive path's NBR checks over a clean log's records) gives
    the rows that iter_msgid and decode_neighbour_t give, in order, to the bit, and the same
    counts; a log that is not clean gives None."""
    from mavlink_bridge import codec
    from mavlink_bridge.tlog import neighbour_rows

    path = _nbr_log(tmp_path)
    fast, slow = read_tlog(path), read_tlog(path)
    t_usec, valid, e_m, theta = neighbour_rows(fast, 2, 51)
    want, ns = [], NeighbourState()
    for _ts, msg in slow.iter_msgid(codec.MSG_DEBUG_FLOAT_ARRAY, 2):
        if msg.get_srcComponent() != 51 and msg.name == "NBR" and \
                codec.decode_neighbour_t(msg.unpacked(), 2, ns) is None:
            want.append((ns.time_usec, ns.valid, tuple(ns.e_m), ns.theta_rad))
    got = list(zip(t_usec.tolist(), valid.tolist(), map(tuple, e_m.tolist()), theta.tolist()))
    assert got == want and 150 < len(got) < 300 and not all(valid) and any(valid)
    assert _counts(fast) == _counts(slow)
    for damage in ("truncated", "corrupt"):
        assert neighbour_rows(read_tlog(_damaged(tmp_path, path, damage)), 2, 51) is None
