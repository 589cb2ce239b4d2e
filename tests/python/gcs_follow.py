#!/usr/bin/env python3
"""A ground station following a flight on the simulator's ground-station link, as
QGroundControl or MAVProxy would (pymavlink, an independent MAVLink implementation).

It listens where the simulator's ground-station link talks, counts what a ground station
shows (the autopilot's heartbeat and mode, the companion computer's heartbeat forwarded by
the autopilot, positions, status texts) and stops when the vehicle reports it has landed
and disarmed, or after TIMEOUT seconds. It prints one JSON object.

usage: gcs_follow.py PORT TIMEOUT
"""

import json
import os
import sys
import time

os.environ.setdefault("MAVLINK20", "1")
from pymavlink import mavutil  # noqa: E402

port, timeout = int(sys.argv[1]), float(sys.argv[2])
conn = mavutil.mavlink_connection(f"udpin:127.0.0.1:{port}", source_system=255)
seen = {
    "autopilot_heartbeats": 0,
    "autopilot_px4": False,
    "companion_heartbeats": 0,
    "positions": 0,
    "max_altitude_m": 0.0,
    "armed_seen": False,
    "texts": [],
}
deadline = time.monotonic() + timeout
last_heartbeat = 0.0
while time.monotonic() < deadline:
    # A ground station's own heartbeat, once a second (the link learns our address).
    if time.monotonic() - last_heartbeat > 1.0:
        last_heartbeat = time.monotonic()
        conn.mav.heartbeat_send(mavutil.mavlink.MAV_TYPE_GCS, mavutil.mavlink.MAV_AUTOPILOT_INVALID, 0, 0, 0)
    msg = conn.recv_match(blocking=True, timeout=0.5)
    if msg is None:
        continue
    kind, sys_id, comp_id = msg.get_type(), msg.get_srcSystem(), msg.get_srcComponent()
    if kind == "HEARTBEAT" and sys_id == 1 and comp_id == 1:
        seen["autopilot_heartbeats"] += 1
        seen["autopilot_px4"] |= msg.autopilot == mavutil.mavlink.MAV_AUTOPILOT_PX4
        seen["armed_seen"] |= bool(msg.base_mode & mavutil.mavlink.MAV_MODE_FLAG_SAFETY_ARMED)
    elif kind == "HEARTBEAT" and sys_id == 1:
        seen["companion_heartbeats"] += 1
    elif kind == "LOCAL_POSITION_NED":
        seen["positions"] += 1
        seen["max_altitude_m"] = max(seen["max_altitude_m"], -msg.z)
    elif kind == "STATUSTEXT":
        seen["texts"].append(msg.text)
        if "landed: disarmed" in msg.text:
            break
print(json.dumps(seen))
