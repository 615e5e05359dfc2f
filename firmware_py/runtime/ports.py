"""What the loop needs of a link (`Port`), and the MAVLink enum values it uses.

A port delivers inputs by calling the loop's `on_state`, `on_neighbour` (or `on_neighbour_rows`
with a datagram's rows as arrays: MavPort's link hands them over so), `on_param_request_list`,
`on_param_request_read`, `on_param_set` and `on_command_long` from `poll(loop)`, and offers the
`send_*` methods below. `mav_port.MavPort` implements it on a `mavlink_bridge` link; the unit
tests' `FakePort` (hil_tests/support/runtime_fakes.py) records everything. Values are from
MAVLink's common.xml (the loop must not import pymavlink).
"""
from __future__ import annotations

MAV_TYPE_FIXED_WING = 1
MAV_AUTOPILOT_GENERIC = 0

MAV_MODE_FLAG_CUSTOM_MODE_ENABLED = 1
MAV_MODE_FLAG_AUTO_ENABLED = 4
MAV_MODE_FLAG_SAFETY_ARMED = 128

MAV_STATE_STANDBY = 3
MAV_STATE_ACTIVE = 4
MAV_STATE_CRITICAL = 5

MAV_SEVERITY_CRITICAL = 2
MAV_SEVERITY_ERROR = 3
MAV_SEVERITY_WARNING = 4
MAV_SEVERITY_NOTICE = 5
MAV_SEVERITY_INFO = 6

MAV_CMD_DO_SET_MODE = 176
MAV_CMD_COMPONENT_ARM_DISARM = 400
MAV_CMD_USER_1 = 31010  # this firmware: dump the perf counters as STATUSTEXT

MAV_RESULT_ACCEPTED = 0
MAV_RESULT_DENIED = 2
MAV_RESULT_UNSUPPORTED = 3
