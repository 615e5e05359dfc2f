"""Ground-station protocol of one vehicle: what MAVProxy and QGroundControl ask on connect.

Out of `VehicleLoop.tick`: the port hands every GCS request to `GcsProtocol.on_message` (from
`port.poll`, i.e. in the rx stage, answered at once), `VehicleLoop.on_command_long` asks
`on_command_long` first (the loop holds it as `loop.gcs_protocol`), and `_gcs` reads
`custom_mode()`, `interval_us` and calls `service()` once per tick (one attribute test unless
home has to be sent). docs/mavlink.md, "Ground-station protocol", is the table of what is
answered and how.

* Custom modes (HEARTBEAT custom_mode, MAV_CMD_DO_SET_MODE with MAV_MODE_FLAG_CUSTOM_MODE_ENABLED):
  0 PROPOSED, 1 BACKSTEPPING, 2 DOB (the formation law and its two baselines: FORM_KIND),
  3 LEAVE (stop flying the formation law: wings level, hold the altitude of the moment it was
  chosen, reference airspeed; `loop.in_formation` is False), 4 FAILSAFE (loss of state; shown,
  never selectable).
* Requests by id (MAV_CMD_REQUEST_MESSAGE): AUTOPILOT_VERSION, PROTOCOL_VERSION, HOME_POSITION,
  HEARTBEAT, SYS_STATUS, ATTITUDE, GLOBAL_POSITION_INT, MESSAGE_INTERVAL, and the standard-modes
  AVAILABLE_MODES (the table's names), CURRENT_MODE, AVAILABLE_MODES_MONITOR; any other valid id is
  UNSUPPORTED, an id that is not a message id (non-integer, negative, > 2^24-1) DENIED.
* Rates: MAV_CMD_SET_MESSAGE_INTERVAL / REQUEST_DATA_STREAM for ATTITUDE, GLOBAL_POSITION_INT
  and the FORM DEBUG_FLOAT_ARRAY, 10 000 … 10 000 000 µs (100 … 0.1 Hz), -1 off, 0 default
  (FW_TELEM_HZ). Outside: DENIED (REQUEST_DATA_STREAM has no ACK: STATUSTEXT).
* MAVLink FTP (gcs_ftp.py): read-only, one file, `@PARAM/param.pck` (the parameter table as
  ArduPilot serves it: open, read, burst read, terminate); every other path is NAK FileNotFound
  and every other opcode NAK UnknownCommand at once, so a client never waits for a timeout.
* Mission protocol: MISSION_REQUEST_LIST of mission, fence or rally → MISSION_COUNT 0; an upload
  (MISSION_COUNT > 0) → MISSION_ACK UNSUPPORTED; MISSION_CLEAR_ALL → MISSION_ACK ACCEPTED.

Every refusal is counted in `rejected[reason]` and said on STATUSTEXT (REQUEST_DATA_STREAM of a
stream this firmware does not have: once per stream id, MAVProxy repeats them); nothing here
raises into the loop (`on_message` catches and counts `errors`).
"""
from __future__ import annotations

import math

from firmware_py.base.constants import CONTROLLER_KINDS
from firmware_py.base.geo import LocalFrame
from firmware_py.core.params import INT32, PARAMS
from firmware_py.runtime import ports as P
from firmware_py.runtime.gcs_ftp import FtpServer

# Custom modes (HEARTBEAT custom_mode). 0..2 are FORM_KIND's values (CONTROLLER_KINDS order).
MODE_PROPOSED = 0
MODE_BACKSTEPPING = 1
MODE_DOB = 2
MODE_LEAVE = 3
MODE_FAILSAFE = 4
MODE_NAMES = ("PROPOSED", "BACKSTEPPING", "DOB", "LEAVE", "FAILSAFE")
# AVAILABLE_MODES: every mode is MAV_STANDARD_MODE_NON_STANDARD (0): none has exactly a standard
# mode's meaning. FAILSAFE carries MAV_MODE_PROPERTY_NOT_USER_SELECTABLE (2).
MAV_STANDARD_MODE_NON_STANDARD = 0
MAV_MODE_PROPERTY_NOT_USER_SELECTABLE = 2
MODE_PROPERTIES = (0, 0, 0, 0, MAV_MODE_PROPERTY_NOT_USER_SELECTABLE)
assert MODE_NAMES[:len(CONTROLLER_KINDS)] == tuple(k.upper() for k in CONTROLLER_KINDS)

# Message ids (common.xml; PROTOCOL_VERSION is standard.xml, not in pymavlink 2.4's common).
MSG_HEARTBEAT = 0
MSG_SYS_STATUS = 1
MSG_ATTITUDE = 30
MSG_GLOBAL_POSITION_INT = 33
MSG_AUTOPILOT_VERSION = 148
MSG_HOME_POSITION = 242
MSG_MESSAGE_INTERVAL = 244
MSG_PROTOCOL_VERSION = 300
MSG_DEBUG_FLOAT_ARRAY = 350
MSG_AVAILABLE_MODES = 435  # development.xml (standard modes), as the next two
MSG_CURRENT_MODE = 436
MSG_AVAILABLE_MODES_MONITOR = 437
MSGID_MAX = (1 << 24) - 1

MAV_CMD_DO_SET_HOME = 179
MAV_CMD_GET_HOME_POSITION = 410
MAV_CMD_GET_MESSAGE_INTERVAL = 510
MAV_CMD_SET_MESSAGE_INTERVAL = 511
MAV_CMD_REQUEST_MESSAGE = 512
MAV_CMD_REQUEST_PROTOCOL_VERSION = 519
MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES = 520

MAV_PROTOCOL_CAPABILITY_PARAM_FLOAT = 2
MAV_PROTOCOL_CAPABILITY_COMMAND_INT = 8
MAV_PROTOCOL_CAPABILITY_FTP = 32
MAV_PROTOCOL_CAPABILITY_MAVLINK2 = 8192
MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_C_CAST = 131072
# What is true of this firmware: MAVLink 2 framing, float parameters with INT32 sent as the float
# of the integer (C cast, ArduPilot's convention, see mav_port.py), COMMAND_INT handled like
# COMMAND_LONG, MAVLink FTP (read-only: `@PARAM/param.pck`, gcs_ftp.py). Not MISSION_INT, FENCE
# or RALLY (no missions: the lists are answered empty, uploads refused).
CAPABILITIES = (MAV_PROTOCOL_CAPABILITY_MAVLINK2 | MAV_PROTOCOL_CAPABILITY_PARAM_FLOAT
                | MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_C_CAST | MAV_PROTOCOL_CAPABILITY_COMMAND_INT
                | MAV_PROTOCOL_CAPABILITY_FTP)
FLIGHT_SW_VERSION = (0 << 24) | (1 << 16) | (0 << 8) | 0  # 0.1.0, FIRMWARE_VERSION_TYPE_DEV
MAVLINK_VERSION = 200  # PROTOCOL_VERSION version / max_version; min_version 100 (v1 is read)

MAV_RESULT_FAILED = 4
MAV_MISSION_ACCEPTED = 0
MAV_MISSION_UNSUPPORTED = 3
MAV_MISSION_TYPES = (0, 1, 2)  # mission, fence, rally

# Streams a GCS can set: name (the key of VehicleLoop._due_us) by message id, and by
# REQUEST_DATA_STREAM stream id (MAV_DATA_STREAM: ALL 0, POSITION 6, EXTRA1 10, EXTRA3 12).
STREAM_BY_MSGID = {MSG_ATTITUDE: "attitude", MSG_GLOBAL_POSITION_INT: "position",
                   MSG_DEBUG_FLOAT_ARRAY: "telemetry"}
MSGID_BY_STREAM = {v: k for k, v in STREAM_BY_MSGID.items()}
STREAMS_BY_DATA_STREAM = {0: ("attitude", "position", "telemetry"), 6: ("position",),
                          10: ("attitude",), 12: ("telemetry",)}
FIXED_1HZ = (MSG_HEARTBEAT, MSG_SYS_STATUS)  # not settable: the link-alive signals
INTERVAL_MIN_US = 10_000  # 100 Hz, FW_TELEM_HZ's maximum: the rate whose tick budget is tested
INTERVAL_MAX_US = 10_000_000  # 0.1 Hz
INTERVAL_OFF = 1 << 62  # "disabled": a due time that never comes
RATE_MAX_HZ = 1_000_000 // INTERVAL_MIN_US

# MAVLink FTP (https://mavlink.io/en/services/ftp.html): payload header and codes.
FTP_OP_ACK = 128
FTP_OP_NAK = 129
FTP_ERR_UNKNOWN_COMMAND = 7
FTP_PAYLOAD_LEN = 251

# The message types the port hands to `on_message` (COMMAND_LONG goes to the loop, as before).
GCS_REQUEST_TYPES = frozenset(("COMMAND_INT", "REQUEST_DATA_STREAM", "MISSION_REQUEST_LIST",
                               "MISSION_COUNT", "MISSION_CLEAR_ALL", "FILE_TRANSFER_PROTOCOL"))


def _is_int(x: float) -> bool:
    return isinstance(x, (int, float)) and math.isfinite(x) and x == int(x)


class GcsProtocol:
    def __init__(self, loop) -> None:
        self.loop = loop
        # Per stream: 0 = FW_TELEM_HZ, INTERVAL_OFF = disabled, else µs. Read by VehicleLoop._gcs.
        self.interval_us = {"attitude": 0, "position": 0, "telemetry": 0}
        self.hold_z_m = 0.0  # LEAVE: the altitude held (paper frame, z up)
        # Home: the vehicle's start point of the scenario until the first good state, then the
        # position of that state (where this vehicle's flight began), or what MAV_CMD_DO_SET_HOME
        # sets. Sent to every GCS port when it changes.
        self.home_lat_deg, self.home_lon_deg, self.home_alt_m = 0.0, 0.0, 0.0
        self.home_ned_m = [0.0, 0.0, 0.0]
        self.home_from_state = False
        self.home_changes = 0
        self._home_pending = False
        self._scenario_home(loop.scenario, loop.index)
        self.rejected: dict[str, int] = {}
        self.answered: dict[str, int] = {}
        self.ftp_naks = 0
        self.ftp_replies = 0
        # the parameters' start-up values are their defaults (param.pck ?withdefaults=1)
        self._param_defaults = [getattr(loop.params, p.name) for p in PARAMS]
        self.ftp = FtpServer(self._param_entries)
        self.errors = 0
        self._warned_streams: set[int] = set()

    # ----------------------------------------------------------------------------- modes
    def custom_mode(self) -> int:
        loop = self.loop
        if loop.failsafe.active:
            return MODE_FAILSAFE
        if not loop.in_formation:
            return MODE_LEAVE
        return CONTROLLER_KINDS.index(loop.kind)

    def set_mode(self, base_mode: float, custom: float, port) -> int:
        """MAV_CMD_DO_SET_MODE. Returns the MAV_RESULT."""
        loop = self.loop
        if not _is_int(base_mode) or not int(base_mode) & P.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
            return self._refuse("bad_mode", "mode: only custom modes (base mode flag 1)", port)
        if not _is_int(custom) or not 0 <= custom < len(MODE_NAMES):
            return self._refuse("bad_mode", f"mode {custom:g}: no such mode (0..4)", port)
        mode = int(custom)
        if mode == MODE_FAILSAFE:
            return self._refuse("bad_mode", "mode FAILSAFE: entered on loss of state only", port)
        if mode == MODE_LEAVE:
            if loop.in_formation:
                self.hold_z_m = loop.state.z_m  # before the first state: set by service()
                loop.set_in_formation(False, f"left formation: holding {self.hold_z_m:.0f} m, "
                                             "wings level")
            return P.MAV_RESULT_ACCEPTED
        ok, _, reason = loop.store.request_set("FORM_KIND", mode)  # applied at the next tick
        if not ok:
            return self._refuse("bad_mode", f"mode: {reason}", port)
        if not loop.in_formation:
            # Rejoin: no sub-steps over the time out (the loop); at the first NBR valid again
            # the law re-places θ where the vehicle is (FormationController.request_rejoin) and
            # the path-parameter coordination brings it to the others' (issue 12).
            loop.set_in_formation(True, f"rejoined formation: {MODE_NAMES[mode]}")
        return P.MAV_RESULT_ACCEPTED

    # ----------------------------------------------------------------------------- inputs
    def on_message(self, port, mtype: str, msg) -> None:
        """A GCS request (a type of GCS_REQUEST_TYPES) addressed to this system or to all."""
        try:
            if getattr(msg, "target_system", 0) not in (0, self.loop.sysid):
                return
            src, comp = msg.get_srcSystem(), msg.get_srcComponent()
            if mtype == "COMMAND_INT":
                # COMMAND_LONG's meaning; x, y are degE7 (MAV_CMD_DO_SET_HOME's lat/lon)
                self.loop.on_command_long(port, int(msg.command), (
                    msg.param1, msg.param2, msg.param3, msg.param4, msg.x * 1e-7, msg.y * 1e-7,
                    msg.z), int(msg.target_system), src, comp)
            elif mtype == "REQUEST_DATA_STREAM":
                self.on_request_data_stream(port, int(msg.req_stream_id),
                                            int(msg.req_message_rate), int(msg.start_stop))
            elif mtype == "MISSION_REQUEST_LIST":
                self.on_mission_request_list(port, int(msg.mission_type), src, comp)
            elif mtype == "MISSION_COUNT":
                t = int(msg.mission_type)
                ok = msg.count == 0 and t in MAV_MISSION_TYPES
                if not ok:
                    self._count("mission_upload")
                    self.loop._statustext(P.MAV_SEVERITY_WARNING,
                                          "mission upload refused: no missions", port)
                port.send_gcs("mission_ack", src, comp,
                              MAV_MISSION_ACCEPTED if ok else MAV_MISSION_UNSUPPORTED, t)
            elif mtype == "MISSION_CLEAR_ALL":
                port.send_gcs("mission_ack", src, comp, MAV_MISSION_ACCEPTED,
                              int(msg.mission_type))
            elif mtype == "FILE_TRANSFER_PROTOCOL":
                self.on_ftp(port, msg.payload, src, comp)
        except Exception as exc:  # never into the loop: count and say it once
            self.errors += 1
            if self.errors == 1:
                self.loop._statustext(P.MAV_SEVERITY_ERROR,
                                      f"gcs {mtype}: {type(exc).__name__}: {exc}"[:50])

    def on_command_long(self, port, command: int, params, src_sysid: int,
                        src_compid: int) -> bool:
        """The commands of this module: answers (ACK, then the message) and returns True;
        False for the loop's own (arm, USER_1, unknown → UNSUPPORTED)."""
        if command == MAV_CMD_REQUEST_MESSAGE:
            msgid = params[0]
            if not _is_int(msgid) or not 0 <= msgid <= MSGID_MAX:
                result = self._refuse("bad_message_id", f"request message {msgid:g}: not an id",
                                      port)
                port.send_command_ack(command, result, src_sysid, src_compid)
                return True
            msgid = int(msgid)
            ok = msgid in _PROVIDED
            if msgid == MSG_AVAILABLE_MODES and not (
                    _is_int(params[1]) and 0 <= params[1] <= len(MODE_NAMES)):
                result = self._refuse("bad_mode_index", f"available modes {params[1]:g}: "
                                      f"index 0 (all) or 1..{len(MODE_NAMES)}", port)
                port.send_command_ack(command, result, src_sysid, src_compid)
                return True
            port.send_command_ack(command, P.MAV_RESULT_ACCEPTED if ok else
                                  P.MAV_RESULT_UNSUPPORTED, src_sysid, src_compid)
            if ok:
                self.send_message(port, msgid, params[1])
            return True
        if command == MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES:  # deprecated form of the above
            port.send_command_ack(command, P.MAV_RESULT_ACCEPTED, src_sysid, src_compid)
            self.send_message(port, MSG_AUTOPILOT_VERSION, 0)
            return True
        if command == MAV_CMD_REQUEST_PROTOCOL_VERSION:
            port.send_command_ack(command, P.MAV_RESULT_ACCEPTED, src_sysid, src_compid)
            self.send_message(port, MSG_PROTOCOL_VERSION, 0)
            return True
        if command == MAV_CMD_GET_HOME_POSITION:
            port.send_command_ack(command, P.MAV_RESULT_ACCEPTED, src_sysid, src_compid)
            self.send_message(port, MSG_HOME_POSITION, 0)
            return True
        if command == MAV_CMD_SET_MESSAGE_INTERVAL:
            result = self.set_interval(params[0], params[1], port)
            port.send_command_ack(command, result, src_sysid, src_compid)
            return True
        if command == MAV_CMD_GET_MESSAGE_INTERVAL:
            msgid = params[0]
            if not _is_int(msgid) or not 0 <= msgid <= MSGID_MAX:
                result = self._refuse("bad_message_id", f"get interval {msgid:g}: not an id",
                                      port)
                port.send_command_ack(command, result, src_sysid, src_compid)
                return True
            port.send_command_ack(command, P.MAV_RESULT_ACCEPTED, src_sysid, src_compid)
            self.send_message(port, MSG_MESSAGE_INTERVAL, msgid)
            return True
        if command == P.MAV_CMD_DO_SET_MODE:
            port.send_command_ack(command, self.set_mode(params[0], params[1], port), src_sysid,
                                  src_compid)
            return True
        if command == MAV_CMD_DO_SET_HOME:
            port.send_command_ack(command, self.set_home_command(params, port), src_sysid,
                                  src_compid)
            return True
        return False

    def set_interval(self, msgid: float, interval: float, port) -> int:
        """MAV_CMD_SET_MESSAGE_INTERVAL: param1 message id, param2 µs (-1 off, 0 default)."""
        if not _is_int(msgid) or not 0 <= msgid <= MSGID_MAX:
            return self._refuse("bad_message_id", f"interval of {msgid:g}: not an id", port)
        msgid = int(msgid)
        if msgid in FIXED_1HZ:
            return self._refuse("interval_fixed", f"interval of {msgid}: fixed at 1 Hz", port)
        name = STREAM_BY_MSGID.get(msgid)
        if name is None:
            self._count("interval_unsupported")
            return P.MAV_RESULT_UNSUPPORTED
        if not _is_int(interval) or not (interval in (-1, 0) or
                                         INTERVAL_MIN_US <= interval <= INTERVAL_MAX_US):
            return self._refuse("interval_out_of_range",
                                f"interval {interval:g} us outside {INTERVAL_MIN_US}.."
                                f"{INTERVAL_MAX_US}", port)
        self._set_stream(name, INTERVAL_OFF if interval == -1 else int(interval))
        return P.MAV_RESULT_ACCEPTED

    def on_request_data_stream(self, port, stream_id: int, rate_hz: int, start_stop: int) -> None:
        names = STREAMS_BY_DATA_STREAM.get(stream_id)
        if names is None:
            self._count("stream_unsupported")
            if stream_id not in self._warned_streams and len(self._warned_streams) < 16:
                self._warned_streams.add(stream_id)
                self.loop._statustext(P.MAV_SEVERITY_INFO,
                                      f"data stream {stream_id}: not provided", port)
            return
        if start_stop and not 0 <= rate_hz <= RATE_MAX_HZ:
            self._refuse("rate_out_of_range",
                         f"stream {stream_id} rate {rate_hz} Hz outside 1..{RATE_MAX_HZ}", port)
            return
        iv = INTERVAL_OFF if not start_stop or rate_hz == 0 else 1_000_000 // rate_hz
        for name in names:
            self._set_stream(name, iv)
        self._answer("REQUEST_DATA_STREAM")

    def on_mission_request_list(self, port, mission_type: int, src: int, comp: int) -> None:
        if mission_type not in MAV_MISSION_TYPES:
            self._count("mission_type")
            self.loop._statustext(P.MAV_SEVERITY_WARNING,
                                  f"mission type {mission_type}: not a list", port)
            port.send_gcs("mission_ack", src, comp, MAV_MISSION_UNSUPPORTED, mission_type)
            return
        port.send_gcs("mission_count", src, comp, 0, mission_type)
        self._answer("MISSION_COUNT")

    def on_ftp(self, port, payload, src: int, comp: int) -> None:
        """Answer at once (gcs_ftp.py): seq + 1, same session, req_opcode = the request's."""
        if len(payload) < 12:
            self._count("ftp_short")
            return
        if payload[3] in (FTP_OP_ACK, FTP_OP_NAK):
            self._count("ftp_reply_to_server")  # a reply is not a request: nothing to answer
            return
        for out in self.ftp.handle(payload):
            port.send_gcs("file_transfer_protocol", 0, src, comp, out)
            if out[3] == FTP_OP_NAK:
                self.ftp_naks += 1
            else:
                self.ftp_replies += 1

    def _param_entries(self):
        store = self.loop.store
        return [(p.name, p.type == INT32, store.value_of(p.name), d)
                for p, d in zip(PARAMS, self._param_defaults)]

    # ----------------------------------------------------------------------------- outputs
    def send_message(self, port, msgid: int, param2: float = 0) -> None:
        loop = self.loop
        if msgid == MSG_AUTOPILOT_VERSION:
            z8 = [0] * 8
            port.send_gcs("autopilot_version", CAPABILITIES, FLIGHT_SW_VERSION, 0, 0, 0, z8, z8,
                          z8, 0, 0, loop.sysid, [0] * 18)
        elif msgid == MSG_PROTOCOL_VERSION:
            port.send_protocol_version(MAVLINK_VERSION, 100, MAVLINK_VERSION)
        elif msgid == MSG_HOME_POSITION:
            self._send_home(port)
        elif msgid == MSG_MESSAGE_INTERVAL:
            mid = int(param2) if _is_int(param2) else -1
            port.send_gcs("message_interval", mid & 0xFFFF, self.interval_of(mid))
        elif msgid == MSG_AVAILABLE_MODES:  # param2: 0 all, else the 1-based index
            k = int(param2)
            for i in range(len(MODE_NAMES)) if k == 0 else (k - 1,):
                port.send_development("available_modes", len(MODE_NAMES), i + 1,
                                      MAV_STANDARD_MODE_NON_STANDARD, i, MODE_PROPERTIES[i],
                                      MODE_NAMES[i])
        elif msgid == MSG_CURRENT_MODE:
            mode = self.custom_mode()
            port.send_development("current_mode", MAV_STANDARD_MODE_NON_STANDARD, mode, mode)
        elif msgid == MSG_AVAILABLE_MODES_MONITOR:
            port.send_development("available_modes_monitor", 0)  # the set never changes
        elif msgid == MSG_HEARTBEAT:
            loop._due_us["heartbeat"] = 0  # the next tick's GCS stage sends it
        elif msgid == MSG_SYS_STATUS:
            loop._due_us["sys_status"] = 0
        elif msgid in (MSG_ATTITUDE, MSG_GLOBAL_POSITION_INT):
            loop._due_us[STREAM_BY_MSGID[msgid]] = 0
        self._answer(_PROVIDED.get(msgid, str(msgid)))

    def interval_of(self, msgid: int) -> int:
        """MESSAGE_INTERVAL's interval_us: > 0 µs, -1 disabled, 0 not sent by this firmware."""
        if msgid in FIXED_1HZ:
            return 1_000_000
        name = STREAM_BY_MSGID.get(msgid)
        if name is None:
            return 0
        iv = self.interval_us[name]
        if iv == INTERVAL_OFF:
            return -1
        return iv or 1_000_000 // max(1, self.loop.params.FW_TELEM_HZ)

    # ----------------------------------------------------------------------------- home
    def _scenario_home(self, scenario, index: int) -> None:
        from firmware_py.base.geo import LocalFrame  # the one flat-earth mapping (pure arithmetic)

        v = scenario.vehicles[index]
        x, y, z = (float(c) for c in v.position_m)
        frame = LocalFrame.from_origin(scenario.origin)
        self.home_lat_deg, self.home_lon_deg, self.home_alt_m = frame.geodetic_from_paper(x, y, z)
        self.home_ned_m[:] = (x, y, -z)

    def set_home(self, lat_deg: float, lon_deg: float, alt_m: float, x_m: float, y_m: float,
                 z_m: float) -> None:
        """Home at a geodetic point and its paper-frame position; sent where the telemetry goes
        at the end of this tick's GCS stage."""
        self.home_lat_deg, self.home_lon_deg, self.home_alt_m = lat_deg, lon_deg, alt_m
        self.home_ned_m[:] = (x_m, y_m, -z_m)
        self.home_changes += 1
        self._home_pending = True

    def set_home_command(self, params, port) -> int:
        """MAV_CMD_DO_SET_HOME: param1 = 1 the current position, else param5..7 lat, lon, alt."""
        loop = self.loop
        if params[0] == 1:
            if not loop.failsafe.have_state:
                return self._refuse("home_no_state", "set home: no position yet", port)
            st = loop.state
            self.set_home(st.lat_deg, st.lon_deg, st.alt_m, st.x_m, st.y_m, st.z_m)
            return P.MAV_RESULT_ACCEPTED
        lat, lon, alt = params[4], params[5], params[6]
        if not (all(isinstance(c, (int, float)) and math.isfinite(c) for c in (lat, lon, alt))
                and -90 <= lat <= 90 and -180 <= lon <= 180 and -500 <= alt <= 10_000):
            return self._refuse("home_out_of_range", "set home: lat/lon/alt out of range", port)

        x, y, z = LocalFrame.from_origin(loop.scenario.origin).paper_from_geodetic(lat, lon, alt)
        self.set_home(lat, lon, alt, x, y, z)
        return P.MAV_RESULT_ACCEPTED

    def service(self) -> None:
        """Once per tick from the GCS stage: home from the first good state, and a changed home
        sent to every GCS port."""
        if not self.home_from_state and self.loop.failsafe.have_state:
            self.home_from_state = True
            st = self.loop.state
            self.set_home(st.lat_deg, st.lon_deg, st.alt_m, st.x_m, st.y_m, st.z_m)
            if not self.loop.in_formation:  # LEAVE chosen before any state: hold this one
                self.hold_z_m = st.z_m
        if self._home_pending:
            self._home_pending = False
            # where the telemetry goes: the GCS links and the simulator link, whose router
            # forwards to its GCS outputs (`formation fly --gcs`); after the tick's answer
            for p in self.loop.telemetry_ports:
                self._send_home(p)

    def _send_home(self, port) -> None:
        n, e, d = self.home_ned_m
        # time_usec on the flight's clock, the newest state's time (0 before the first), as the
        # rest of the telemetry: the own process clock is seconds since the machine booted, which
        # a tool reading time_usec as flight time took for the end of the flight.
        port.send_gcs("home_position", int(round(self.home_lat_deg * 1e7)),
                      int(round(self.home_lon_deg * 1e7)), int(round(self.home_alt_m * 1000.0)),
                      n, e, d, [1.0, 0.0, 0.0, 0.0], 0.0, 0.0, 0.0,
                      int(self.loop.state.time_usec))

    # ----------------------------------------------------------------------------- helpers
    def _set_stream(self, name: str, iv: int) -> None:
        self.interval_us[name] = iv
        self.loop._due_us[name] = iv if iv == INTERVAL_OFF else 0  # the new rate starts now

    def _count(self, reason: str) -> None:
        self.rejected[reason] = self.rejected.get(reason, 0) + 1

    def _answer(self, what: str) -> None:
        self.answered[what] = self.answered.get(what, 0) + 1

    def _refuse(self, reason: str, text: str, port) -> int:
        self._count(reason)
        self.loop._statustext(P.MAV_SEVERITY_WARNING, text[:50], port)
        return P.MAV_RESULT_DENIED

    def report(self) -> dict:
        return {"answered": dict(self.answered), "rejected": dict(self.rejected),
                "ftp_naks": self.ftp_naks, "ftp_replies": self.ftp_replies,
                "ftp_files_opened": self.ftp.opened, "errors": self.errors,
                "home_changes": self.home_changes, "intervals_us": dict(self.interval_us)}


_PROVIDED = {MSG_AUTOPILOT_VERSION: "AUTOPILOT_VERSION", MSG_PROTOCOL_VERSION: "PROTOCOL_VERSION",
             MSG_HOME_POSITION: "HOME_POSITION", MSG_MESSAGE_INTERVAL: "MESSAGE_INTERVAL",
             MSG_HEARTBEAT: "HEARTBEAT", MSG_SYS_STATUS: "SYS_STATUS",
             MSG_ATTITUDE: "ATTITUDE", MSG_GLOBAL_POSITION_INT: "GLOBAL_POSITION_INT",
             MSG_AVAILABLE_MODES: "AVAILABLE_MODES", MSG_CURRENT_MODE: "CURRENT_MODE",
             MSG_AVAILABLE_MODES_MONITOR: "AVAILABLE_MODES_MONITOR"}
