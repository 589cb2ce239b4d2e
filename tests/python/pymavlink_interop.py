"""Interoperability check of `sim` (or flightd's ground-station port) with pymavlink, an
independent MAVLink implementation. Usage: pymavlink_interop.py sim PORT

Connects as a ground station (system 255), reads the heartbeat and positions, arms, switches
the mode, and prints one line per check. Exits non-zero on the first failure."""
import os
import sys
import time

os.environ.setdefault("MAVLINK20", "1")
from pymavlink import mavutil  # noqa: E402

PX4_MAIN_POSCTL = 3


def fail(msg):
    print("FAIL:", msg)
    sys.exit(1)


def wait(conn, kind, timeout=5.0, cond=lambda m: True):
    deadline = time.time() + timeout
    while time.time() < deadline:
        m = conn.recv_match(type=kind, blocking=True, timeout=0.2)
        if m is not None and cond(m):
            return m
        conn.mav.heartbeat_send(mavutil.mavlink.MAV_TYPE_GCS, mavutil.mavlink.MAV_AUTOPILOT_INVALID, 0, 0, 0)
    fail(f"no {kind} within {timeout} s")


def check_sim(port):
    conn = mavutil.mavlink_connection(f"udpout:127.0.0.1:{port}", source_system=255, source_component=190)
    conn.mav.heartbeat_send(mavutil.mavlink.MAV_TYPE_GCS, mavutil.mavlink.MAV_AUTOPILOT_INVALID, 0, 0, 0)
    hb = wait(conn, "HEARTBEAT", cond=lambda m: m.get_srcSystem() == 1)
    if hb.autopilot != mavutil.mavlink.MAV_AUTOPILOT_PX4 or hb.type != mavutil.mavlink.MAV_TYPE_QUADROTOR:
        fail(f"heartbeat says autopilot {hb.autopilot}, type {hb.type}")
    print("ok heartbeat: PX4 quadrotor, mavlink", conn.WIRE_PROTOCOL_VERSION)
    odo = wait(conn, "ODOMETRY")
    print(f"ok position: NED ({odo.x:.2f}, {odo.y:.2f}, {odo.z:.2f})")
    conn.mav.command_long_send(1, 1, mavutil.mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0, 0, 0, 0)
    ack = wait(conn, "COMMAND_ACK", cond=lambda m: m.command == mavutil.mavlink.MAV_CMD_COMPONENT_ARM_DISARM)
    if ack.result != mavutil.mavlink.MAV_RESULT_ACCEPTED:
        fail(f"arming refused: {ack.result}")
    wait(conn, "HEARTBEAT", cond=lambda m: m.base_mode & mavutil.mavlink.MAV_MODE_FLAG_SAFETY_ARMED)
    print("ok armed")
    conn.mav.command_long_send(1, 1, mavutil.mavlink.MAV_CMD_DO_SET_MODE, 0,
                               mavutil.mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, PX4_MAIN_POSCTL, 0, 0, 0, 0, 0)
    ack = wait(conn, "COMMAND_ACK", cond=lambda m: m.command == mavutil.mavlink.MAV_CMD_DO_SET_MODE)
    if ack.result != mavutil.mavlink.MAV_RESULT_ACCEPTED:
        fail(f"mode change refused: {ack.result}")
    print("ok mode switched")
    conn.mav.command_long_send(1, 1, mavutil.mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 0, 0, 0, 0, 0, 0, 0, 0)
    wait(conn, "HEARTBEAT", cond=lambda m: not m.base_mode & mavutil.mavlink.MAV_MODE_FLAG_SAFETY_ARMED)
    print("ok disarmed")


if __name__ == "__main__":
    if len(sys.argv) != 3 or sys.argv[1] != "sim":
        print(__doc__)
        sys.exit(2)
    check_sim(int(sys.argv[2]))
    print("pymavlink interop: all checks passed")
