"""The glue between `VehicleLoop` and a `mavlink_bridge` link: a `Port` on a real MAVLink link.

Inputs (from `link.poll`): HIL_STATE_QUATERNION (+ LOCAL_POSITION_NED_COV, decoded by the link
into a `VehicleState`) → `on_state`; DEBUG_FLOAT_ARRAY "NBR" → `on_neighbour_rows` (the link's
neighbour sink: a datagram's rows as arrays, no message object); PARAM_REQUEST_LIST,
PARAM_REQUEST_READ, PARAM_SET and COMMAND_LONG addressed to this system (or to all, id 0) → the
parameter and command handlers; the ground-station requests of `gcs_protocol.GCS_REQUEST_TYPES`
(COMMAND_INT, REQUEST_DATA_STREAM, the mission list, MAVLink FTP) → `loop.gcs_protocol`.
Everything else is ignored: counted in `ignored` (the firmware's `ignored_messages`), as states
of another system id are in `foreign_states`.

Parameter values travel as MAVLink floats; INT32 parameters are sent and read as the float of the
integer (ArduPilot's C-cast convention, what `mavutil.param_set_send` does), not PX4's byte-wise
encoding. Outputs are built with the link's own MAVLink object (`link.mav.*_encode`), so this
module imports no pymavlink.
"""
from __future__ import annotations

import math

from firmware_py.runtime.gcs_protocol import GCS_REQUEST_TYPES
from mavlink_bridge.gcs_messages import send_development, send_protocol_version
from mavlink_bridge.transport import MAX_READS_PER_POLL

UINT16_MAX = 65535


def _pid(param_id) -> str:
    if isinstance(param_id, bytes):
        param_id = param_id.decode("ascii", "replace")
    return param_id.split("\x00", 1)[0]


class MavPort:
    def __init__(self, link, sysid: int, name: str = "") -> None:
        self.link = link
        self.sysid = sysid
        self.name = name or link.url
        self.ignored = 0
        self.foreign_states = 0
        self._loop = None
        self._handler = self._handle  # bound once: no new bound method per poll
        # the neighbours' NBR rows straight to the loop's table (no message object per row)
        link.neighbour_sink = self._on_neighbour_rows

    def fds(self):
        return self.link.fds()

    @property
    def datagram_link(self) -> bool:
        """Whether the link is UDP (`Link.datagram_link`): the lockstep host reads such a port
        for one datagram when its selector says it is readable (app.Host)."""
        return self.link.datagram_link

    # ----------------------------------------------------------------------------- inputs
    def poll(self, loop, max_datagrams: int = MAX_READS_PER_POLL) -> None:
        """Hand every message waiting (UDP: at most `max_datagrams` datagrams) to `loop`."""
        self._loop = loop
        self.link.poll(self._handler, max_datagrams)

    def _on_neighbour_rows(self, count: int, sysids, times_us, valid, rows) -> None:
        self._loop.on_neighbour_rows(count, sysids, times_us, valid, rows)

    def _handle(self, msg, obj) -> None:
        loop = self._loop
        t = msg.get_type()
        if t == "HIL_STATE_QUATERNION":
            if obj is None:
                return
            if obj.sysid != self.sysid:
                self.foreign_states += 1
                return
            loop.on_state(obj, self)
        elif t == "LOCAL_POSITION_NED_COV":
            pass  # the state's other half: the link decodes both into the one VehicleState
        elif t == "DEBUG_FLOAT_ARRAY":
            pass  # an NBR never comes here (the link's neighbour sink takes it); FORM is the GCS's
        elif t == "PARAM_REQUEST_LIST":
            if msg.target_system in (0, self.sysid):
                loop.on_param_request_list(self)
        elif t == "PARAM_REQUEST_READ":
            if msg.target_system in (0, self.sysid):
                loop.on_param_request_read(self, _pid(msg.param_id), int(msg.param_index))
        elif t == "PARAM_SET":
            if msg.target_system in (0, self.sysid):
                loop.on_param_set(self, _pid(msg.param_id), float(msg.param_value))
        elif t == "COMMAND_LONG":
            loop.on_command_long(self, int(msg.command),
                                 (msg.param1, msg.param2, msg.param3, msg.param4, msg.param5,
                                  msg.param6, msg.param7), int(msg.target_system),
                                 msg.get_srcSystem(), msg.get_srcComponent())
        elif t in GCS_REQUEST_TYPES:  # ground-station protocol: gcs_protocol.py
            loop.gcs_protocol.on_message(self, t, msg)
        else:
            self.ignored += 1

    # ----------------------------------------------------------------------------- outputs
    def send_answer(self, ns, cmd=None) -> None:
        """The tick's answer: the neighbour state, then the actuator command (None: none this
        tick; the NBR then waits for the next datagram), in one datagram."""
        self.link.send_answer(ns, cmd)

    def send_telemetry(self, t) -> None:
        self.link.send_telemetry(t)

    def send_heartbeat(self, base_mode: int, custom_mode: int, system_status: int) -> None:
        self.link.send_heartbeat(base_mode=base_mode, custom_mode=custom_mode,
                                 system_status=system_status)

    def send_sys_status(self, load_permille: int, failsafe: bool, errors: int) -> None:
        mav = self.link.mav
        self.link.send(mav.sys_status_encode(0, 0, 0 if failsafe else 0, load_permille,
                                             UINT16_MAX, -1, -1, 0, 0, min(errors, UINT16_MAX),
                                             0, 0, 0))

    def send_attitude(self, ms, roll, pitch, yaw, p, q, r) -> None:
        self.link.send(self.link.mav.attitude_encode(ms & 0xFFFFFFFF, roll, pitch, yaw, p, q, r))

    def send_global_position(self, ms, st) -> None:
        hdg = int(round(math.degrees(st.yaw_rad) * 100.0)) % 36000
        self.link.send(self.link.mav.global_position_int_encode(
            ms & 0xFFFFFFFF, int(round(st.lat_deg * 1e7)), int(round(st.lon_deg * 1e7)),
            int(round(st.alt_m * 1000.0)), int(round(st.z_m * 1000.0)),
            _i16(st.vx_m_s * 100.0), _i16(st.vy_m_s * 100.0), _i16(-st.vz_m_s * 100.0), hdg))

    def send_statustext(self, severity: int, text: str) -> None:
        self.link.send(self.link.mav.statustext_encode(severity, text[:50].encode("ascii",
                                                                                    "replace")))

    def send_param_value(self, name: str, value: float, mav_type: int, count: int,
                         index: int) -> None:
        self.link.send(self.link.mav.param_value_encode(name.encode("ascii"), value, mav_type,
                                                        count, index))

    def send_command_ack(self, command: int, result: int, target_sysid: int = 0,
                         target_compid: int = 0) -> None:
        self.link.send(self.link.mav.command_ack_encode(command, result, 0, 0, target_sysid,
                                                        target_compid))

    def send_gcs(self, name: str, *fields) -> None:
        """Any common-dialect message by its pymavlink name (`home_position`, …): the GCS
        protocol's answers (gcs_protocol.py), never per tick."""
        self.link.send(getattr(self.link.mav, name + "_encode")(*fields))

    def send_protocol_version(self, version: int, min_version: int, max_version: int) -> None:
        send_protocol_version(self.link, version, min_version, max_version)

    def send_development(self, name: str, *fields) -> None:
        """A message of pymavlink's development dialect (the standard-modes messages)."""
        send_development(self.link, name, *fields)

    def send_named_value_float(self, ms: int, name: str, value: float) -> None:
        self.link.send(self.link.mav.named_value_float_encode(ms & 0xFFFFFFFF,
                                                              name[:10].encode("ascii"), value))


def _i16(x: float) -> int:
    v = int(round(x))
    return -32768 if v < -32768 else 32767 if v > 32767 else v
