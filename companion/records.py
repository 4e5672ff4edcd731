"""The tlog vocabulary: what the companion writes into its tlogs beside the frames of the
link, and the message ids its readers (the replay, the report) look for. One place, so
that the daemon, the replay and the report cannot drift apart.

The record-only frames come from the recorder's own component
(:data:`RECORDER_COMPONENT_ID`, MAV_COMP_ID_LOG), never on the link:

* ``STATUSTEXT`` ``FPID mission: <name>`` (:data:`MISSION_PREFIX`) first;
* the planner's state of mind after every plan, NAMED_VALUE_FLOAT
  :data:`DIAGNOSTIC_NAMES` (FPID_KA also goes on the link, from the companion itself);
* the obstacle set each plan used (``companion.obstacles.record``: NAMED_VALUE_INT
  :data:`OBSTACLE_COUNT_NAME`, DEBUG_VECT ``OBP/OBV/OBS<k>``, STATUSTEXT
  :data:`OBSTACLE_STATUS_PREFIX`);
* every MQTT payload (``companion.obstacles.feed_record``: TUNNEL frames of the local
  payload types :data:`FEED_MARK` and :data:`FEED_DATA`).
"""

from __future__ import annotations

from typing import Final

from companion.link.codec import dialect

__all__ = [
    "DIAGNOSTIC_NAMES",
    "DIAGNOSTIC_PREFIX",
    "FEED_DATA",
    "FEED_MARK",
    "FEED_SOURCE_MAVLINK",
    "FEED_SOURCE_MQTT",
    "MISSION_PREFIX",
    "MSG_ADSB_VEHICLE",
    "MSG_ATTITUDE",
    "MSG_GLOBAL_POSITION_INT",
    "MSG_HEARTBEAT",
    "MSG_HOME_POSITION",
    "MSG_LOCAL_POSITION_NED",
    "MSG_NAMED_VALUE_FLOAT",
    "MSG_OBSTACLE_DISTANCE",
    "MSG_OBSTACLE_DISTANCE_3D",
    "MSG_SET_POSITION_TARGET_LOCAL_NED",
    "MSG_STATUSTEXT",
    "MSG_TUNNEL",
    "OBSTACLE_COUNT_NAME",
    "OBSTACLE_MESSAGE_IDS",
    "OBSTACLE_STATUS_PREFIX",
    "RECORDER_COMPONENT_ID",
]

#: the component of the record-only frames (MAV_COMP_ID_LOG)
RECORDER_COMPONENT_ID: Final = 155
#: the STATUSTEXT that names the mission flown, the tlog's first record
MISSION_PREFIX: Final = "FPID mission: "
#: NAMED_VALUE_FLOAT names of the planner's state of mind, in this order: k_a, k_b, zeta,
#: the normalised error and its rate, and the error scale e_m
DIAGNOSTIC_NAMES: Final = ("FPID_KA", "FPID_KB", "FPID_ZETA", "FPID_E", "FPID_DE", "FPID_EM")
DIAGNOSTIC_PREFIX: Final = "FPID_"
#: the obstacle record: the count (NAMED_VALUE_INT) and the STATUSTEXT of an obstacle's id
OBSTACLE_COUNT_NAME: Final = "FPID_OBN"
OBSTACLE_STATUS_PREFIX: Final = "FPID obstacle "
#: TUNNEL payload types (local range) of the MQTT feed record: the marker, the data
FEED_MARK: Final = 32801
FEED_DATA: Final = 32802
#: the obstacle store's sources: the MQTT feed, MAVLink obstacle messages
FEED_SOURCE_MQTT: Final = "mqtt"
FEED_SOURCE_MAVLINK: Final = "mavlink"

MSG_HEARTBEAT: Final = int(dialect.MAVLINK_MSG_ID_HEARTBEAT)
MSG_ATTITUDE: Final = int(dialect.MAVLINK_MSG_ID_ATTITUDE)
MSG_LOCAL_POSITION_NED: Final = int(dialect.MAVLINK_MSG_ID_LOCAL_POSITION_NED)
MSG_GLOBAL_POSITION_INT: Final = int(dialect.MAVLINK_MSG_ID_GLOBAL_POSITION_INT)
MSG_HOME_POSITION: Final = int(dialect.MAVLINK_MSG_ID_HOME_POSITION)
MSG_SET_POSITION_TARGET_LOCAL_NED: Final = int(dialect.MAVLINK_MSG_ID_SET_POSITION_TARGET_LOCAL_NED)
MSG_NAMED_VALUE_FLOAT: Final = int(dialect.MAVLINK_MSG_ID_NAMED_VALUE_FLOAT)
MSG_OBSTACLE_DISTANCE: Final = int(dialect.MAVLINK_MSG_ID_OBSTACLE_DISTANCE)
MSG_OBSTACLE_DISTANCE_3D: Final = int(dialect.MAVLINK_MSG_ID_OBSTACLE_DISTANCE_3D)
MSG_ADSB_VEHICLE: Final = int(dialect.MAVLINK_MSG_ID_ADSB_VEHICLE)
MSG_TUNNEL: Final = int(dialect.MAVLINK_MSG_ID_TUNNEL)
MSG_STATUSTEXT: Final = int(dialect.MAVLINK_MSG_ID_STATUSTEXT)
#: the obstacle messages the daemon takes into its store
OBSTACLE_MESSAGE_IDS: Final = frozenset(
    {MSG_OBSTACLE_DISTANCE_3D, MSG_OBSTACLE_DISTANCE, MSG_ADSB_VEHICLE}
)
