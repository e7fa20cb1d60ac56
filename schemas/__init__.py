"""fairway wire protocol: messages, validation and key expressions (pure: msgpack, no zenoh, no rerun).

Fixed names: ``schemas.encode(msg) -> bytes``, ``schemas.decode(data) -> message``, ``schemas.SchemaError``.
"""

from .codec import MAX_PAYLOAD, decode, encode, readable_ids
from .errors import (
    InvalidIdError,
    NotMsgpackError,
    PayloadTooLargeError,
    SchemaError,
    UnknownTypeError,
    VersionError,
)
from .fields import check_id
from .keys import Keys
from .messages import (
    AREA_KINDS,
    CART_MODES,
    ERROR_LEVELS,
    MAX_SPEED_CAPS,
    MAX_STOPS,
    MAX_WAYPOINTS,
    OPS_COMMANDS,
    ORDER_STATUSES,
    PROTOCOL_VERSION,
    REGISTRY,
    REJECT_CODES,
    RIDE_STATES,
    STOP_ACTIONS,
    TERMINAL_RIDE_STATES,
    Area,
    CartState,
    CartSummary,
    Controls,
    ErrorItem,
    FleetStatus,
    FleetStatusQuery,
    FleetSummary,
    FleetSummaryQuery,
    HistoryItem,
    Incident,
    Location,
    Message,
    OpsCommand,
    OpsResult,
    Order,
    Pose,
    RideAccepted,
    RideCancel,
    RideEvent,
    RideRejected,
    RideRequest,
    RideStatus,
    RideStatusQuery,
    RideSummary,
    SessionClash,
    Stop,
)
from .stamp import Stamper
from .typed import LOCATION_FORMS, location_argv, parse_location

__all__ = [
    "AREA_KINDS", "CART_MODES", "ERROR_LEVELS", "LOCATION_FORMS", "MAX_PAYLOAD", "MAX_SPEED_CAPS", "MAX_STOPS",
    "MAX_WAYPOINTS", "OPS_COMMANDS", "ORDER_STATUSES", "PROTOCOL_VERSION", "REGISTRY", "REJECT_CODES", "RIDE_STATES",
    "STOP_ACTIONS", "TERMINAL_RIDE_STATES", "Area", "CartState", "CartSummary", "Controls", "ErrorItem", "FleetStatus",
    "FleetStatusQuery", "FleetSummary", "FleetSummaryQuery", "HistoryItem", "Incident",
    "InvalidIdError", "Keys", "Location", "Message", "NotMsgpackError", "OpsCommand", "OpsResult", "Order",
    "PayloadTooLargeError", "Pose",
    "RideAccepted", "RideCancel", "RideEvent", "RideRejected", "RideRequest", "RideStatus", "RideStatusQuery",
    "RideSummary", "SchemaError", "SessionClash", "Stamper", "Stop", "UnknownTypeError", "VersionError", "check_id",
    "decode", "encode", "location_argv", "parse_location", "readable_ids",
]
