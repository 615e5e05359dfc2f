"""The one MAVLink layer: links, typed codec, router, .tlog, signing (only package on pymavlink).

`from mavlink_bridge import open_link, Router, read_tlog, NeighbourTable, dialect` — `dialect` is
pymavlink's common-dialect module, for constants (`dialect.MAV_TYPE_FIXED_WING`) without
importing pymavlink elsewhere. See docs/mavlink.md.
"""
from pymavlink.dialects.v20 import common as dialect

from . import codec
from .link import Counters, Link, open_link
from .neighbours import NeighbourTable
from .router import VEHICLE_BROADCAST_MSGIDS, Router
from .signing import load_key
from .structs import ActuatorCommand, FormationTelemetry, NeighbourState, VehicleState
from .tlog import TlogReader, TlogWriter, read_tlog

__all__ = ["open_link", "Link", "Counters", "Router", "VEHICLE_BROADCAST_MSGIDS", "NeighbourTable",
           "read_tlog", "TlogReader", "TlogWriter", "load_key", "codec", "dialect",
           "VehicleState", "ActuatorCommand", "NeighbourState", "FormationTelemetry"]
