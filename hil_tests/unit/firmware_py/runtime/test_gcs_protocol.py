"""The ground-station protocol (firmware_py/runtime/gcs_protocol.py) on a fake port and clock:
modes, requests by id, rates and their bounds, home, missions, FTP; one test per guard.
The real-socket side is hil_tests/flights/test_gcs_connect.py; the streams at the highest rate
are test_streams_at_the_highest_rate_arrive_and_the_gcs_stage_cost_is_printed below."""
from __future__ import annotations

import socket
import time
from types import SimpleNamespace

import pytest

from firmware_py.runtime import gcs_protocol as G
from firmware_py.runtime import ports as P
from hil_tests.support.runtime_fakes import feed_tick, make_loop, state

GCS = (255, 190)


def _loop():
    loop, clock, sim, law, gports = make_loop(gcs=True)
    return loop, clock, sim, law, gports[0]


def _cmd(loop, port, command, *params):
    p = tuple(params) + (0.0,) * (7 - len(params))
    port.sent.clear()
    loop.on_command_long(port, command, p, loop.sysid, *GCS)
    return port.sent


def _acks(sent):
    return [p[1] for k, p in sent if k == "command_ack"]


def _gcs(sent, name=None):
    return [p[1] for k, p in sent if k == "gcs" and (name is None or p[0] == name)]


def _msg(mtype, **fields):
    m = SimpleNamespace(target_system=1, target_component=1, **fields)
    m.get_srcSystem = lambda: GCS[0]
    m.get_srcComponent = lambda: GCS[1]
    return m


def _texts(sent):
    return [p[1] for k, p in sent if k == "statustext"]


# ------------------------------------------------------------------------- the wire definitions
def test_protocol_version_layout_and_crc_extra_match_pymavlink_generator(tmp_path):
    from pymavlink.generator import mavparse

    from mavlink_bridge import gcs_messages as GM

    xml = tmp_path / "pv.xml"
    xml.write_text("""<?xml version="1.0"?><mavlink><version>3</version><messages>
<message id="300" name="PROTOCOL_VERSION"><description>d</description>
<field type="uint16_t" name="version">v</field><field type="uint16_t" name="min_version">v</field>
<field type="uint16_t" name="max_version">v</field>
<field type="uint8_t[8]" name="spec_version_hash">h</field>
<field type="uint8_t[8]" name="library_version_hash">h</field></message></messages></mavlink>""")
    m = mavparse.MAVXML(str(xml), "2.0").message[0]
    assert m.id == GM.MSG_PROTOCOL_VERSION and m.crc_extra == GM.PROTOCOL_VERSION_CRC_EXTRA
    assert m.wire_length == GM.PROTOCOL_VERSION_STRUCT.size


def test_protocol_version_frame_from_a_link_decodes_and_a_damaged_one_does_not():
    from mavlink_bridge import gcs_messages as GM
    from mavlink_bridge.link import Link

    rx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    rx.bind(("127.0.0.1", 0))
    rx.settimeout(2.0)
    try:
        with Link(f"udpout:127.0.0.1:{rx.getsockname()[1]}", sysid=3, compid=1) as link:
            GM.send_protocol_version(link, 200, 100, 200)
            frame = rx.recv(512)
        assert frame[5] == 3 and GM.decode_protocol_version(frame) == (200, 100, 200)
        bad = bytearray(frame)
        bad[10] ^= 1
        assert GM.decode_protocol_version(bytes(bad)) is None
    finally:
        rx.close()


def test_gcs_messages_encode_with_pymavlinks_common_dialect():
    """Every `send_gcs` name and field list the protocol uses is a valid common-dialect encode."""
    from pymavlink.dialects.v20 import common as mav

    loop, clock, sim, law, gp = _loop()
    for c in ((512, 148), (512, 242), (510, 30)):
        _cmd(loop, gp, *c)
        for name, fields in [p for k, p in gp.sent if k == "gcs"]:
            getattr(mav.MAVLink(None, 1, 1), name + "_encode")(*fields).pack(mav.MAVLink(None))
    for mt in (0, 1, 2, 7):
        gp.sent.clear()
        loop.gcs_protocol.on_message(gp, "MISSION_REQUEST_LIST", _msg("", mission_type=mt))
        for name, fields in [p for k, p in gp.sent if k == "gcs"]:
            getattr(mav.MAVLink(None, 1, 1), name + "_encode")(*fields).pack(mav.MAVLink(None))


# ------------------------------------------------------------------------- requests by id
def test_autopilot_version_capabilities_tell_the_truth():
    loop, clock, sim, law, gp = _loop()
    sent = _cmd(loop, gp, G.MAV_CMD_REQUEST_MESSAGE, G.MSG_AUTOPILOT_VERSION)
    assert _acks(sent) == [P.MAV_RESULT_ACCEPTED]
    (av,) = _gcs(sent, "autopilot_version")
    caps = av[0]
    assert caps & G.MAV_PROTOCOL_CAPABILITY_MAVLINK2
    assert caps & G.MAV_PROTOCOL_CAPABILITY_PARAM_FLOAT
    assert caps & G.MAV_PROTOCOL_CAPABILITY_FTP  # read-only @PARAM/param.pck (gcs_ftp.py)
    assert not caps & (1 | 4 | 16384 | 32768)  # no missions, fences, rally points
    assert av[10] == loop.sysid  # uid


def test_request_message_of_a_non_id_is_denied_counted_and_said():
    loop, clock, sim, law, gp = _loop()
    for bad in (1.5, -1.0, float("nan"), float("inf"), 2.0 ** 24):
        sent = _cmd(loop, gp, G.MAV_CMD_REQUEST_MESSAGE, bad)
        assert _acks(sent) == [P.MAV_RESULT_DENIED] and _texts(sent), bad
    assert loop.gcs_protocol.rejected["bad_message_id"] == 5


def test_request_message_of_a_message_not_provided_is_unsupported():
    loop, clock, sim, law, gp = _loop()
    for msgid in (397, 395, 438, 24):
        sent = _cmd(loop, gp, G.MAV_CMD_REQUEST_MESSAGE, msgid)
        assert _acks(sent) == [P.MAV_RESULT_UNSUPPORTED] and not _gcs(sent)


def test_available_modes_name_every_mode_and_failsafe_is_not_selectable():
    loop, clock, sim, law, gp = _loop()
    sent = _cmd(loop, gp, G.MAV_CMD_REQUEST_MESSAGE, G.MSG_AVAILABLE_MODES, 0)
    assert _acks(sent) == [P.MAV_RESULT_ACCEPTED]
    modes = _gcs(sent, "available_modes")
    assert [(m[1], m[3], m[5]) for m in modes] == [(i + 1, i, n) for i, n in
                                                   enumerate(G.MODE_NAMES)]
    assert all(m[0] == 5 and m[2] == 0 for m in modes)  # number_modes, NON_STANDARD
    assert [m[4] for m in modes] == [0, 0, 0, 0, G.MAV_MODE_PROPERTY_NOT_USER_SELECTABLE]
    sent = _cmd(loop, gp, G.MAV_CMD_REQUEST_MESSAGE, G.MSG_AVAILABLE_MODES, 4)
    assert [m[5] for m in _gcs(sent, "available_modes")] == ["LEAVE"]
    loop.in_formation = False
    sent = _cmd(loop, gp, G.MAV_CMD_REQUEST_MESSAGE, G.MSG_CURRENT_MODE)
    assert _gcs(sent, "current_mode") == [(0, G.MODE_LEAVE, G.MODE_LEAVE)]


def test_available_modes_of_an_index_out_of_range_is_denied_counted_and_said():
    loop, clock, sim, law, gp = _loop()
    for bad in (6, -1, 1.5, float("nan")):
        sent = _cmd(loop, gp, G.MAV_CMD_REQUEST_MESSAGE, G.MSG_AVAILABLE_MODES, bad)
        assert _acks(sent) == [P.MAV_RESULT_DENIED] and _texts(sent) and not _gcs(sent), bad
    assert loop.gcs_protocol.rejected["bad_mode_index"] == 4


def test_standard_modes_frames_decode_with_pymavlinks_development_dialect():
    from pymavlink.dialects.v20 import development as dev

    from mavlink_bridge.gcs_messages import send_development
    from mavlink_bridge.link import Link

    rx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    rx.bind(("127.0.0.1", 0))
    rx.settimeout(2.0)
    try:
        with Link(f"udpout:127.0.0.1:{rx.getsockname()[1]}", sysid=2, compid=1) as link:
            send_development(link, "available_modes", 5, 5, 0, 4, 2, "FAILSAFE")
            send_development(link, "current_mode", 0, 3, 3)
            frames = [rx.recv(512), rx.recv(512)]
        a, c = (dev.MAVLink(None).decode(bytearray(f)) for f in frames)  # CRC checked
        assert (a.get_type(), a.mode_index, a.custom_mode, a.properties, a.mode_name) == \
            ("AVAILABLE_MODES", 5, 4, 2, "FAILSAFE")
        assert (c.get_type(), c.custom_mode, c.intended_custom_mode) == ("CURRENT_MODE", 3, 3)
        assert a.get_srcSystem() == 2
    finally:
        rx.close()


def test_unknown_command_is_still_unsupported():
    loop, clock, sim, law, gp = _loop()
    assert _acks(_cmd(loop, gp, 42424)) == [P.MAV_RESULT_UNSUPPORTED]


def test_request_message_heartbeat_and_attitude_come_at_the_next_tick():
    loop, clock, sim, law, gp = _loop()
    for k in range(3):
        feed_tick(loop, sim, clock, k)
    _cmd(loop, gp, G.MAV_CMD_REQUEST_MESSAGE, G.MSG_HEARTBEAT)
    feed_tick(loop, sim, clock, 3)
    assert gp.of("heartbeat")
    gp.sent.clear()
    _cmd(loop, gp, G.MAV_CMD_REQUEST_MESSAGE, G.MSG_ATTITUDE)
    feed_tick(loop, sim, clock, 4)
    assert gp.of("attitude")


# ------------------------------------------------------------------------- rates
def _count_over(loop, sim, clock, gp, kind, ticks, k0=0):
    gp.sent.clear()
    for k in range(k0, k0 + ticks):
        feed_tick(loop, sim, clock, k)
    return len(gp.of(kind))


def test_set_message_interval_changes_the_rate_and_minus_one_turns_it_off():
    loop, clock, sim, law, gp = _loop()
    assert _acks(_cmd(loop, gp, G.MAV_CMD_SET_MESSAGE_INTERVAL, G.MSG_ATTITUDE, 10_000)) == [0]
    n = _count_over(loop, sim, clock, gp, "attitude", 1000)  # 2 s
    assert 190 <= n <= 201, n  # 100 Hz
    assert _acks(_cmd(loop, gp, G.MAV_CMD_SET_MESSAGE_INTERVAL, G.MSG_ATTITUDE, -1)) == [0]
    assert _count_over(loop, sim, clock, gp, "attitude", 500, 1000) == 0
    assert _acks(_cmd(loop, gp, G.MAV_CMD_SET_MESSAGE_INTERVAL, G.MSG_ATTITUDE, 0)) == [0]
    n = _count_over(loop, sim, clock, gp, "attitude", 1000, 1500)
    assert 19 <= n <= 21, n  # the default, FW_TELEM_HZ = 10
    sent = _cmd(loop, gp, G.MAV_CMD_GET_MESSAGE_INTERVAL, G.MSG_ATTITUDE)
    assert _gcs(sent, "message_interval") == [(G.MSG_ATTITUDE, 100_000)]


def test_set_message_interval_out_of_range_is_denied_counted_and_said():
    loop, clock, sim, law, gp = _loop()
    for bad in (1, 9_999, 10_000_001, -2, 12_345.5, float("nan")):
        sent = _cmd(loop, gp, G.MAV_CMD_SET_MESSAGE_INTERVAL, G.MSG_ATTITUDE, bad)
        assert _acks(sent) == [P.MAV_RESULT_DENIED] and _texts(sent), bad
    assert loop.gcs_protocol.rejected["interval_out_of_range"] == 6
    assert loop.gcs_protocol.interval_us["attitude"] == 0  # unchanged


def test_set_message_interval_of_heartbeat_is_denied_it_stays_1_hz():
    loop, clock, sim, law, gp = _loop()
    for msgid in (G.MSG_HEARTBEAT, G.MSG_SYS_STATUS):
        sent = _cmd(loop, gp, G.MAV_CMD_SET_MESSAGE_INTERVAL, msgid, 100_000)
        assert _acks(sent) == [P.MAV_RESULT_DENIED] and _texts(sent)
    assert loop.gcs_protocol.rejected["interval_fixed"] == 2


def test_set_message_interval_of_a_message_not_streamed_is_unsupported():
    loop, clock, sim, law, gp = _loop()
    assert _acks(_cmd(loop, gp, G.MAV_CMD_SET_MESSAGE_INTERVAL, 74, 100_000)) == [3]  # VFR_HUD
    assert _acks(_cmd(loop, gp, G.MAV_CMD_SET_MESSAGE_INTERVAL, 1.5, 100_000)) == [2]


def test_request_data_stream_sets_the_rate_and_stops_it():
    loop, clock, sim, law, gp = _loop()
    proto = loop.gcs_protocol
    proto.on_message(gp, "REQUEST_DATA_STREAM", _msg("", req_stream_id=0, req_message_rate=50,
                                                      start_stop=1))
    assert proto.interval_us == {"attitude": 20_000, "position": 20_000, "telemetry": 20_000}
    n = _count_over(loop, sim, clock, gp, "global_position", 1000)
    assert 95 <= n <= 101, n
    proto.on_message(gp, "REQUEST_DATA_STREAM", _msg("", req_stream_id=6, req_message_rate=4,
                                                      start_stop=0))
    assert proto.interval_us["position"] == G.INTERVAL_OFF
    assert _count_over(loop, sim, clock, gp, "global_position", 500, 1000) == 0


def test_request_data_stream_rate_out_of_range_is_refused_counted_and_said():
    loop, clock, sim, law, gp = _loop()
    proto = loop.gcs_protocol
    proto.on_message(gp, "REQUEST_DATA_STREAM", _msg("", req_stream_id=10, req_message_rate=101,
                                                      start_stop=1))
    assert proto.rejected["rate_out_of_range"] == 1 and _texts(gp.sent)
    assert proto.interval_us["attitude"] == 0


def test_request_data_stream_of_a_stream_not_provided_is_counted_and_said_once():
    loop, clock, sim, law, gp = _loop()
    proto = loop.gcs_protocol
    for _ in range(5):  # MAVProxy repeats its stream requests
        proto.on_message(gp, "REQUEST_DATA_STREAM", _msg("", req_stream_id=3, req_message_rate=4,
                                                          start_stop=1))
    assert proto.rejected["stream_unsupported"] == 5 and len(_texts(gp.sent)) == 1


# ------------------------------------------------------------------------- modes
def test_heartbeat_custom_mode_names_law_baselines_leave_and_failsafe():
    loop, clock, sim, law, gp = _loop()
    proto = loop.gcs_protocol
    assert proto.custom_mode() == G.MODE_PROPOSED
    loop.kind = "dob"
    assert proto.custom_mode() == G.MODE_DOB
    loop.in_formation = False
    assert proto.custom_mode() == G.MODE_LEAVE
    loop.failsafe.active = True
    assert proto.custom_mode() == G.MODE_FAILSAFE
    assert G.MODE_NAMES == ("PROPOSED", "BACKSTEPPING", "DOB", "LEAVE", "FAILSAFE")


def test_do_set_mode_selects_a_baseline_through_form_kind():
    loop, clock, sim, law, gp = _loop()
    assert _acks(_cmd(loop, gp, P.MAV_CMD_DO_SET_MODE, 1, G.MODE_BACKSTEPPING)) == [0]
    feed_tick(loop, sim, clock, 0)
    assert loop.kind == "backstepping" and law.kind == "backstepping"
    assert loop.gcs_protocol.custom_mode() == G.MODE_BACKSTEPPING


def test_mode_leave_stops_the_law_holds_wings_level_and_altitude():
    loop, clock, sim, law, gp = _loop()
    for k in range(10):
        feed_tick(loop, sim, clock, k, state(1, z_m=500.0))
    calls = law.calls
    assert _acks(_cmd(loop, gp, P.MAV_CMD_DO_SET_MODE, 1, G.MODE_LEAVE)) == [0]
    assert loop.in_formation is False and "left formation" in _texts(gp.sent)[0]
    for k in range(10, 20):
        feed_tick(loop, sim, clock, k, state(1, z_m=480.0))  # 20 m below the held altitude
    assert law.calls == calls  # the law is not stepped
    act = sim.of("actuator")[-1]
    assert act[5] == 0.0 and act[6] > 0.0  # φ_c = 0, climbing back to 500 m
    assert loop.gcs_protocol.hold_z_m == 500.0


def test_mode_leave_then_a_law_mode_rejoins_where_the_vehicle_is():
    loop, clock, sim, law, gp = _loop()
    for k in range(5):
        feed_tick(loop, sim, clock, k)
    _cmd(loop, gp, P.MAV_CMD_DO_SET_MODE, 1, G.MODE_LEAVE)
    for k in range(5, 500):
        feed_tick(loop, sim, clock, k)
    calls = law.calls
    assert _acks(_cmd(loop, gp, P.MAV_CMD_DO_SET_MODE, 1, G.MODE_PROPOSED)) == [0]
    assert loop.in_formation
    assert "rejoined formation: PROPOSED" in _texts(gp.sent)[-1]
    feed_tick(loop, sim, clock, 500)
    assert law.calls == calls + 1  # one step, no catch-up sub-steps over the 1 s gap
    assert loop.count.gap_substeps == 0
    # that step is already the rejoin (θ placed where the vehicle is, dt = 0; issue 12), asked
    # once: not an integration over the time out followed by a rejoin a tick later
    assert law.rejoins_before_update == 1 and law.rejoin_requests == 1


def test_a_short_leave_also_rejoins_instead_of_sub_stepping():
    """A LEAVE shorter than the failsafe timeout is time the law did not fly, like a long one: the
    first step back rejoins (one rule, vehicle.py `_law_skipped`), it does not catch up."""
    loop, clock, sim, law, gp = _loop()
    for k in range(5):
        feed_tick(loop, sim, clock, k)
    _cmd(loop, gp, P.MAV_CMD_DO_SET_MODE, 1, G.MODE_LEAVE)
    for k in range(5, 25):  # 40 ms out, well under the 200 ms failsafe timeout
        feed_tick(loop, sim, clock, k)
    _cmd(loop, gp, P.MAV_CMD_DO_SET_MODE, 1, G.MODE_PROPOSED)
    calls = law.calls
    feed_tick(loop, sim, clock, 25)
    assert law.calls == calls + 1 and loop.count.gap_substeps == 0
    assert law.rejoins_before_update == 1 and law.rejoin_requests == 1
    feed_tick(loop, sim, clock, 26)  # and flies on from there
    assert law.calls == calls + 2 and law.rejoin_requests == 1


def test_mode_failsafe_is_not_selectable():
    loop, clock, sim, law, gp = _loop()
    sent = _cmd(loop, gp, P.MAV_CMD_DO_SET_MODE, 1, G.MODE_FAILSAFE)
    assert _acks(sent) == [P.MAV_RESULT_DENIED] and _texts(sent)
    assert loop.gcs_protocol.rejected["bad_mode"] == 1


def test_mode_out_of_range_or_without_the_custom_flag_is_denied():
    loop, clock, sim, law, gp = _loop()
    for base, custom in ((1, 9), (1, -1), (1, 1.5), (0, 1), (1, float("nan")),
                         (float("nan"), 1)):
        sent = _cmd(loop, gp, P.MAV_CMD_DO_SET_MODE, base, custom)
        assert _acks(sent) == [P.MAV_RESULT_DENIED] and _texts(sent), (base, custom)
    assert loop.gcs_protocol.rejected["bad_mode"] == 6 and loop.in_formation


# ------------------------------------------------------------------------- home
def test_home_is_the_start_point_and_is_sent_when_it_changes():
    loop, clock, sim, law, gp = _loop()
    sc = loop.scenario
    sent = _cmd(loop, gp, G.MAV_CMD_GET_HOME_POSITION)
    (h,) = _gcs(sent, "home_position")
    v = sc.vehicles[0]
    assert h[3:6] == (v.position_m[0], v.position_m[1], -v.position_m[2])  # NED of the start
    assert abs(h[0] * 1e-7 - sc.origin.lat_deg) < 0.01
    gp.sent.clear()
    feed_tick(loop, sim, clock, 0)  # the first good state: home is where the flight began
    (h,) = _gcs(gp.sent, "home_position")
    assert h[0] == 474000000 and h[2] == 500000
    gp.sent.clear()
    feed_tick(loop, sim, clock, 1)
    assert not _gcs(gp.sent, "home_position")  # sent on change only
    _cmd(loop, gp, G.MAV_CMD_DO_SET_HOME, 0, 0, 0, 0, 47.5, 8.6, 600.0)
    feed_tick(loop, sim, clock, 2)
    (h,) = _gcs(gp.sent, "home_position")
    assert (h[0], h[1], h[2]) == (475000000, 86000000, 600000)


def test_home_time_is_the_flights_not_the_process_clocks():
    """HOME_POSITION.time_usec is the newest state's time, as the rest of the telemetry: the
    process clock (seconds since the machine booted) read as flight time crashed `formation
    fly`'s progress bar."""
    loop, clock, sim, law, gp = _loop()
    clock.advance_us(21_500_000_000)
    feed_tick(loop, sim, clock, 7)  # the first good state sets home and sends it
    (h,) = _gcs(gp.sent, "home_position")
    assert h[-1] == loop.state.time_usec == 7 * 2000


def test_set_home_out_of_range_is_denied_counted_and_said():
    loop, clock, sim, law, gp = _loop()
    for lat, lon, alt in ((91.0, 8.0, 0.0), (47.0, 181.0, 0.0), (47.0, 8.0, float("nan"))):
        sent = _cmd(loop, gp, G.MAV_CMD_DO_SET_HOME, 0, 0, 0, 0, lat, lon, alt)
        assert _acks(sent) == [P.MAV_RESULT_DENIED] and _texts(sent)
    sent = _cmd(loop, gp, G.MAV_CMD_DO_SET_HOME, 1)  # "here", with no state yet
    assert _acks(sent) == [P.MAV_RESULT_DENIED]
    assert loop.gcs_protocol.rejected == {"home_out_of_range": 3, "home_no_state": 1}


# ------------------------------------------------------------------------- missions, FTP
def test_mission_fence_and_rally_lists_are_empty():
    loop, clock, sim, law, gp = _loop()
    for mt in G.MAV_MISSION_TYPES:
        gp.sent.clear()
        loop.gcs_protocol.on_message(gp, "MISSION_REQUEST_LIST", _msg("", mission_type=mt))
        assert _gcs(gp.sent, "mission_count") == [(GCS[0], GCS[1], 0, mt)]


def test_mission_request_list_of_an_unknown_type_is_refused_counted_and_said():
    loop, clock, sim, law, gp = _loop()
    loop.gcs_protocol.on_message(gp, "MISSION_REQUEST_LIST", _msg("", mission_type=255))
    assert _gcs(gp.sent, "mission_ack") == [(GCS[0], GCS[1], G.MAV_MISSION_UNSUPPORTED, 255)]
    assert _texts(gp.sent) and loop.gcs_protocol.rejected["mission_type"] == 1


def test_mission_upload_is_refused_counted_and_said():
    loop, clock, sim, law, gp = _loop()
    loop.gcs_protocol.on_message(gp, "MISSION_COUNT", _msg("", count=3, mission_type=0))
    assert _gcs(gp.sent, "mission_ack") == [(GCS[0], GCS[1], G.MAV_MISSION_UNSUPPORTED, 0)]
    assert _texts(gp.sent) and loop.gcs_protocol.rejected["mission_upload"] == 1


def test_request_for_another_system_is_not_answered():
    loop, clock, sim, law, gp = _loop()
    m = _msg("", mission_type=0)
    m.target_system = 7
    loop.gcs_protocol.on_message(gp, "MISSION_REQUEST_LIST", m)
    assert gp.sent == []


@pytest.mark.parametrize("opcode", [0, 3, 6, 7, 8, 9, 10, 11, 12, 13, 14, 16, 200])
def test_every_ftp_opcode_not_served_gets_a_nak_at_once(opcode):
    loop, clock, sim, law, gp = _loop()
    payload = [0] * 251
    payload[0], payload[1], payload[2], payload[3] = 0xFF, 0x12, 3, opcode  # seq 0x12FF
    loop.gcs_protocol.on_message(gp, "FILE_TRANSFER_PROTOCOL",
                                 _msg("", target_network=0, payload=payload))
    ((net, tsys, tcomp, out),) = _gcs(gp.sent, "file_transfer_protocol")
    assert (tsys, tcomp) == GCS and len(out) == 251
    assert out[0] | out[1] << 8 == 0x1300 and out[2] == 3  # seq + 1, same session
    assert out[3] == G.FTP_OP_NAK and out[4] == 1 and out[5] == opcode
    assert out[12] == G.FTP_ERR_UNKNOWN_COMMAND


# MAVLink FTP reads of @PARAM/param.pck (gcs_ftp.py), decoded by the format's definition
def _ftp(loop, gp, opcode, seq=0, session=0, offset=0, size=0, data=b""):
    import struct

    payload = bytearray(251)
    struct.pack_into("<HBBBBBBI", payload, 0, seq, session, opcode, size or len(data), 0, 0, 0,
                     offset)
    payload[12:12 + len(data)] = data
    gp.sent.clear()
    loop.gcs_protocol.on_message(gp, "FILE_TRANSFER_PROTOCOL", _msg("", payload=list(payload)))
    out = []
    for _, tsys, tcomp, p in _gcs(gp.sent, "file_transfer_protocol"):
        assert (tsys, tcomp) == GCS
        seq_, sess, op, n, req, burst, _, ofs = struct.unpack("<HBBBBBBI", bytes(p[:12]))
        out.append(SimpleNamespace(seq=seq_, session=sess, opcode=op, size=n, req_opcode=req,
                                   burst_complete=burst, offset=ofs, data=bytes(p[12:12 + n])))
    return out


def _decode_param_pck(data: bytes):
    import struct

    magic, n, total = struct.unpack("<HHH", data[:6])
    assert magic in (0x671B, 0x671C) and n == total
    i, last, params, defaults = 6, b"", {}, {}
    while i < len(data):
        if data[i] == 0:  # pad byte
            i += 1
            continue
        ptype, lens = data[i] & 0x0F, data[i + 1]
        has_default = magic == 0x671C and data[i] >> 4 & 1
        common, nlen = lens & 0x0F, (lens >> 4) + 1
        name = last[:common] + data[i + 2:i + 2 + nlen]
        fmt = {3: "<i", 4: "<f"}[ptype]
        j = i + 2 + nlen
        (v,) = struct.unpack_from(fmt, data, j)
        j += 4
        if has_default:
            (defaults[name.decode()],) = struct.unpack_from(fmt, data, j)
            j += 4
        params[name.decode()] = (v, ptype)
        last, i = name, j
    assert len(params) == total
    return params, defaults


def test_ftp_param_pck_download_is_the_parameter_table_with_its_defaults():
    from firmware_py.core.params import INT32, PARAMS, param_defaults

    loop, clock, sim, law, gp = _loop()
    loop.on_param_set(gp, "FORM_K1", 2.5)  # a value that is not its default
    path = b"@PARAM/param.pck?withdefaults=1"
    (ack,) = _ftp(loop, gp, 4, seq=10, data=path)
    assert ack.opcode == G.FTP_OP_ACK and ack.req_opcode == 4 and ack.seq == 11 and ack.size == 4
    length = int.from_bytes(ack.data, "little")
    burst = _ftp(loop, gp, 15, seq=11, session=ack.session, size=80)
    assert [p.seq for p in burst] == list(range(12, 12 + len(burst)))
    assert all(p.opcode == G.FTP_OP_ACK and p.size <= 80 for p in burst)
    assert [p.burst_complete for p in burst] == [0] * (len(burst) - 1) + [1]
    data = b"".join(p.data for p in burst)
    assert len(data) == length and burst[-1].size < 80  # a short last packet: the end
    params, defaults = _decode_param_pck(data)
    assert list(params) == [p.name for p in PARAMS]
    for spec in PARAMS:
        v, ptype = params[spec.name]
        assert ptype == (3 if spec.type == INT32 else 4)
        want = loop.store.value_of(spec.name)
        assert v == pytest.approx(want, rel=1e-6), spec.name
    # only a value that differs from its default carries one
    k1_default = param_defaults(loop.scenario, loop.sysid).FORM_K1
    assert defaults == {"FORM_K1": pytest.approx(k1_default)} and params["FORM_K1"][0] == 2.5
    (eof,) = _ftp(loop, gp, 15, seq=40, session=ack.session, offset=length, size=80)
    assert eof.opcode == G.FTP_OP_NAK and eof.data == bytes((6,))  # ERR_EndOfFile
    (term,) = _ftp(loop, gp, 1, seq=41, session=ack.session)
    assert term.opcode == G.FTP_OP_ACK
    assert loop.gcs_protocol.ftp.opened == 1


def test_ftp_read_file_reads_chunks_at_offsets():
    loop, clock, sim, law, gp = _loop()
    (ack,) = _ftp(loop, gp, 4, data=b"@PARAM/param.pck")
    length = int.from_bytes(ack.data, "little")
    got = b""
    while len(got) < length:
        (r,) = _ftp(loop, gp, 5, session=ack.session, offset=len(got), size=100)
        assert r.opcode == G.FTP_OP_ACK and r.offset == len(got) and 0 < r.size <= 100
        got += r.data
    from firmware_py.core.params import PARAMS

    params, defaults = _decode_param_pck(got)
    assert list(params) == [p.name for p in PARAMS] and defaults == {}  # no ?withdefaults=1


def test_ftp_open_of_another_path_is_file_not_found():
    loop, clock, sim, law, gp = _loop()
    for path in (b"@SYS/threads.txt", b"/etc/passwd", b"@PARAM/param.pck.x", b""):
        (r,) = _ftp(loop, gp, 4, data=path)
        assert r.opcode == G.FTP_OP_NAK and r.data == bytes((10,)), path  # ERR_FileNotFound


def test_ftp_read_of_a_session_not_open_is_invalid_session():
    loop, clock, sim, law, gp = _loop()
    for opcode in (5, 15, 1):
        (r,) = _ftp(loop, gp, opcode, session=7, size=80)
        assert r.opcode == G.FTP_OP_NAK and r.data == bytes((4,)), opcode  # ERR_InvalidSession
    (ack,) = _ftp(loop, gp, 4, data=b"@PARAM/param.pck")
    (r,) = _ftp(loop, gp, 5, session=(ack.session + 1) & 0xFF, size=80)
    assert r.opcode == G.FTP_OP_NAK and r.data == bytes((4,))
    (r,) = _ftp(loop, gp, 2)  # ResetSessions closes it
    assert r.opcode == G.FTP_OP_ACK
    (r,) = _ftp(loop, gp, 5, session=ack.session, size=80)
    assert r.opcode == G.FTP_OP_NAK and r.data == bytes((4,))


def test_ftp_replies_and_short_payloads_are_counted_not_answered():
    loop, clock, sim, law, gp = _loop()
    proto = loop.gcs_protocol
    for opcode in (G.FTP_OP_ACK, G.FTP_OP_NAK):
        payload = [0] * 251
        payload[3] = opcode
        proto.on_message(gp, "FILE_TRANSFER_PROTOCOL", _msg("", payload=payload))
    proto.on_message(gp, "FILE_TRANSFER_PROTOCOL", _msg("", payload=[0] * 5))
    assert gp.sent == [] and proto.rejected == {"ftp_reply_to_server": 2, "ftp_short": 1}


def test_gcs_message_that_breaks_the_handler_is_counted_and_never_raised():
    loop, clock, sim, law, gp = _loop()
    proto = loop.gcs_protocol
    proto.on_message(gp, "REQUEST_DATA_STREAM", _msg(""))  # fields missing
    proto.on_message(gp, "MISSION_REQUEST_LIST", _msg("", mission_type="x"))
    assert proto.errors == 2 and len(_texts(gp.sent)) == 1  # said once


def test_command_int_is_handled_like_command_long():
    loop, clock, sim, law, gp = _loop()
    loop.gcs_protocol.on_message(gp, "COMMAND_INT", _msg(
        "", command=G.MAV_CMD_DO_SET_HOME, frame=0, current=0, autocontinue=0, param1=0,
        param2=0, param3=0, param4=0, x=475000000, y=86000000, z=600.0))
    assert _acks(gp.sent) == [0] and loop.gcs_protocol.home_lat_deg == pytest.approx(47.5)


# ------------------------------------------------------------------------- budget
def _gcs_stage_run(interval_us: int | None, n_ticks: int = 1000):
    """Real MavPort to a loopback GCS socket, the real monotonic clock, `n_ticks` ticks paced
    at 2 ms; the three streams at `interval_us` (None: the default). Returns the GCS stage's
    PerfCounter and the messages the GCS end received, by name."""
    from firmware_py.runtime.clock import MonotonicClock
    from firmware_py.runtime.mav_port import MavPort
    from firmware_py.runtime.vehicle import VehicleLoop
    from hil_tests.support.bridge_helpers import count_waiting_datagrams
    from hil_tests.support.runtime_fakes import FakePort, StandInLaw, StandInOutput, scenario
    from mavlink_bridge.link import Link

    clock = MonotonicClock()
    rx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    rx.bind(("127.0.0.1", 0))
    rx.setblocking(False)
    link = Link(f"udpout:127.0.0.1:{rx.getsockname()[1]}", sysid=1, compid=1)
    sim = FakePort()
    gp = MavPort(link, 1, "gcs")
    try:
        loop = VehicleLoop(scenario(), 1, clock, sim_port=sim, gcs_ports=[gp], gc_mode="never",
                           controller=StandInLaw(clock), controller_out=StandInOutput(),
                           log=lambda t: None)
        loop.start()
        if interval_us is not None:
            for msgid in G.STREAM_BY_MSGID:
                loop.on_command_long(gp, G.MAV_CMD_SET_MESSAGE_INTERVAL,
                                     (msgid, interval_us, 0, 0, 0, 0, 0), 1, *GCS)
        counts: dict[str, int] = {}
        buf = bytearray(65536)
        t_next = time.monotonic()
        for k in range(n_ticks):
            sim.push_state(state(1, k * 2000))
            loop.poll()
            loop.tick(k * 2000)
            sim.sent.clear()
            count_waiting_datagrams(rx, buf, counts)
            t_next += 0.002
            time.sleep(max(0.0, t_next - time.monotonic()))
        return loop.perf["gcs"], counts
    finally:
        link.close()
        rx.close()


def test_streams_at_the_highest_rate_arrive_and_the_gcs_stage_cost_is_printed():
    """ATTITUDE, GLOBAL_POSITION_INT and FORM all at 100 Hz (INTERVAL_MIN_US) for 1000 ticks
    of 2 ms on a real port and clock, after the same at the default 10 Hz: each stream arrives
    at >= 70 Hz. The GCS stage's time and overruns at both rates are printed, not asserted: they
    are a speed figure of the machine (docs/mavlink.md, "Tick budget at the highest rate").
    The overrun A/B this test held until 2026-12-17 failed in full-suite runs on a slower
    machine (diffs 110-131 of 1000 against 0-31 alone), and the code of 2026-12-16 gives the
    same figures there, so it measured the machine, not the streams."""
    base, _ = _gcs_stage_run(None)
    pg, counts = _gcs_stage_run(G.INTERVAL_MIN_US)
    for name in ("ATTITUDE", "GLOBAL_POSITION_INT", "DEBUG_FLOAT_ARRAY"):
        # >= 70 % of 100 Hz: the GCS stage sends one kind per tick and does not catch up a
        # late one, so a preempted tick costs a send (measured 153-181 of 200 at load 3-8)
        assert counts.get(name, 0) >= 0.7 * 100 * 2.0, counts
    print(f"\nGCS stage at 3 x 100 Hz: avg {pg.avg_ns / 1e3:.1f} us, max "
          f"{pg.max_ns / 1e3:.1f} us, overruns {pg.overruns}/{pg.events}; at the default "
          f"10 Hz: avg {base.avg_ns / 1e3:.1f} us, max {base.max_ns / 1e3:.1f} us, overruns "
          f"{base.overruns}/{base.events}; budget {pg.budget_ns / 1e3:.0f} us; received {counts}")
