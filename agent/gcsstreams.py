"""What `agent.gcs.GroundStation` reads from an autopilot's ground-station link, and what it
asks that link for (MAV_CMD_SET_MESSAGE_INTERVAL, which PX4 applies to the link it came in on
only: MavlinkReceiver::set_message_interval → Mavlink::configure_stream_threadsafe).

PX4 semantics (mavlink_receiver.cpp set_message_interval, mavlink_main.cpp
check_requested_subscriptions / configure_streams_to_default): interval < 0 stops the stream,
> 0 sets it (µs), 0 restores the link mode's default (the streams_mode_* table; a stream not in
it is stopped), HEARTBEAT is refused; an id PX4 has no stream for is refused (FAILED).
"""

from __future__ import annotations

from typing import Any

# The messages `GroundStation._on_message` reads.
READ_MESSAGES = ("HEARTBEAT", "EXTENDED_SYS_STATE", "LOCAL_POSITION_NED", "GLOBAL_POSITION_INT",
                 "COMMAND_ACK")  # fmt: skip


# Asked of each autopilot (SET_MESSAGE_INTERVAL), Hz. EXTENDED_SYS_STATE at 2 Hz (PX4's
# normal-mode 1 Hz): "landed" waits for one newer than the LAND. The positions are read only
# for lines people read (`describe`: progress every 5 s, the final telemetry, to 0.1 m) and for
# `sweep`'s "more than 1 m above home" when the landed state is unknown: at 2 Hz a sample is at
# most 0.5 s old (0.35 m at PX4's 0.7 m/s landing speed) and of the same moment as the landed
# state beside it. PX4 SITL's GCS link sends both at 50 Hz.
READ_RATES_HZ = {"EXTENDED_SYS_STATE": 2.0, "LOCAL_POSITION_NED": 2.0, "GLOBAL_POSITION_INT": 2.0}
# Stopped (interval -1): what PX4's GCS link streams by default and the ground station never
# reads, heaviest first: mavlink_main.cpp streams_mode_normal, with the rates SITL's
# px4-rc.mavlink raises (ATTITUDE, ATTITUDE_QUATERNION, ATTITUDE_TARGET, POSITION_TARGET_LOCAL_NED,
# SERVO_OUTPUT_RAW 50 Hz, RC_CHANNELS 20, OPTICAL_FLOW_RAD 10). The few that pymavlink's
# dialect does not name (AVAILABLE_MODES, CURRENT_MODE, ESC_INFO, ...; 1 Hz or less) keep
# PX4's rate, and so does whatever a link refuses: the pre-parse filter skips it.
UNREAD_STREAMS = (
    "ATTITUDE", "ATTITUDE_QUATERNION", "ATTITUDE_TARGET", "POSITION_TARGET_LOCAL_NED",
    "SERVO_OUTPUT_RAW", "RC_CHANNELS", "OPTICAL_FLOW_RAD", "GPS_RAW_INT", "VFR_HUD",
    "ADSB_VEHICLE", "GIMBAL_DEVICE_ATTITUDE_STATUS", "GIMBAL_DEVICE_SET_ATTITUDE",
    "GIMBAL_MANAGER_SET_PITCHYAW", "GLOBAL_POSITION_SENSOR", "MOUNT_ORIENTATION",
    "EFI_STATUS", "ORBIT_EXECUTION_STATUS", "POSITION_TARGET_GLOBAL_INT", "RAW_RPM",
    "SYS_STATUS", "ALTITUDE", "GPS2_RAW", "GPS_GLOBAL_ORIGIN", "GPS_STATUS",
    "NAV_CONTROLLER_OUTPUT", "OBSTACLE_DISTANCE", "OPEN_DRONE_ID_LOCATION",
    "OPEN_DRONE_ID_SYSTEM", "OPEN_DRONE_ID_ARM_STATUS", "SCALED_PRESSURE", "DEBUG",
    "DEBUG_FLOAT_ARRAY", "DEBUG_VECT", "NAMED_VALUE_FLOAT", "BATTERY_STATUS",
    "DISTANCE_SENSOR", "ESTIMATOR_STATUS", "GIMBAL_MANAGER_STATUS", "HOME_POSITION",
    "WIND_COV", "HYGROMETER_SENSOR", "PING", "VIBRATION", "CAMERA_IMAGE_CAPTURED",
)  # fmt: skip
STOP_US, DEFAULT_US = -1, 0  # SET_MESSAGE_INTERVAL: stop the stream; PX4's default rate


def intervals(mav: Any) -> tuple[tuple[int, int], ...]:
    """(message id, interval µs) of what the ground station asks for, in pymavlink's `mav`."""
    asked = [(name, round(1e6 / hz)) for name, hz in READ_RATES_HZ.items()]
    asked += [(name, STOP_US) for name in UNREAD_STREAMS]
    ids = ((getattr(mav, f"MAVLINK_MSG_ID_{name}", None), us) for name, us in asked)
    return tuple((i, us) for i, us in ids if i is not None)


def read_ids(mav: Any) -> frozenset[int]:
    """The MAVLink message ids of READ_MESSAGES in pymavlink's dialect `mav`."""
    return frozenset(getattr(mav, f"MAVLINK_MSG_ID_{name}") for name in READ_MESSAGES)


def may_hold_read_messages(data: bytes, ids: frozenset[int]) -> bool:
    """False only for a datagram that is whole, well-framed MAVLink packets none of which has
    one of `ids` (the messages the ground station reads): those are ignored unparsed. PX4's
    ground-station link streams about 200 messages a second per vehicle, and pymavlink's
    pure-Python parser of every one of them was most of `cpf fleet`'s CPU (1 s of 1.8 s in a
    35 s pair flight). Anything else (a read id, junk, a cut packet) goes to the parser, which
    checks the CRC and counts what it drops."""
    i, n = 0, len(data)
    while i < n:
        if data[i] == 0xFD and i + 10 <= n:  # MAVLink 2: msgid in bytes 7-9, signed if flag 1
            msgid = data[i + 7] | data[i + 8] << 8 | data[i + 9] << 16
            size = 12 + data[i + 1] + (13 if data[i + 2] & 1 else 0)
        elif data[i] == 0xFE and i + 6 <= n:  # MAVLink 1: msgid in byte 5
            msgid, size = data[i + 5], 8 + data[i + 1]
        else:
            return True
        if msgid in ids:
            return True
        i += size
    return i != n
