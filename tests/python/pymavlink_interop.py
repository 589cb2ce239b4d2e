"""Interoperability check of `sim` or of flightd's ground-station port with pymavlink, an
independent MAVLink implementation. Usage: pymavlink_interop.py sim|flightd PORT

sim: connects to PORT as a ground station (system 255), reads the heartbeat and positions,
arms, switches the mode. flightd: listens on PORT as flightd's ground station, reads its
heartbeat, has a command from an unlisted system id (42) refused, arms and starts the race
through flightd (system 255), follows the flight's positions and attitude to the landing.
Prints one line per check; exits non-zero on the first failure."""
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


def command(conn, cmd, param1=0.0, source_system=255, timeout=15.0, retry_while_rejected=True):
    """COMMAND_LONG to flightd (system 1, component 191) from `source_system`; its ACK."""
    deadline = time.time() + timeout
    while time.time() < deadline:
        conn.mav.srcSystem = source_system
        conn.mav.command_long_send(1, 191, cmd, 0, param1, 0, 0, 0, 0, 0, 0)
        conn.mav.srcSystem = 255
        end = time.time() + 0.5
        while time.time() < end:
            m = conn.recv_match(type="COMMAND_ACK", blocking=True, timeout=0.1)
            if m is not None and m.command == cmd:
                if m.result == mavutil.mavlink.MAV_RESULT_TEMPORARILY_REJECTED and retry_while_rejected:
                    break
                return m
    fail(f"no final COMMAND_ACK for command {cmd} within {timeout} s")


def check_flightd(port):
    conn = mavutil.mavlink_connection(f"udpin:127.0.0.1:{port}", source_system=255, source_component=190)
    # flightd routes: the vehicle (component 1) and flightd (191) on this one link.
    hb = wait(conn, "HEARTBEAT", timeout=30, cond=lambda m: m.get_srcSystem() == 1 and m.get_srcComponent() == 191)
    if hb.type != mavutil.mavlink.MAV_TYPE_ONBOARD_CONTROLLER:
        fail(f"flightd's heartbeat says type {hb.type}")
    print("ok heartbeat from flightd: onboard controller, mavlink", conn.WIRE_PROTOCOL_VERSION)
    hb = wait(conn, "HEARTBEAT", timeout=30, cond=lambda m: m.get_srcSystem() == 1 and m.get_srcComponent() == 1)
    if hb.autopilot != mavutil.mavlink.MAV_AUTOPILOT_PX4:
        fail(f"the vehicle's heartbeat says autopilot {hb.autopilot}")
    print("ok the vehicle's PX4 heartbeat on the same link")
    arm = mavutil.mavlink.MAV_CMD_COMPONENT_ARM_DISARM
    ack = command(conn, arm, 1.0, source_system=42, retry_while_rejected=False)
    if ack.result != mavutil.mavlink.MAV_RESULT_DENIED:
        fail(f"an unlisted system's ARM got {ack.result}, not DENIED")
    print("ok unlisted system id refused")
    ack = command(conn, arm, 1.0)
    if ack.result != mavutil.mavlink.MAV_RESULT_ACCEPTED:
        fail(f"ARM got {ack.result}")
    ack = command(conn, mavutil.mavlink.MAV_CMD_MISSION_START, timeout=60)
    if ack.result != mavutil.mavlink.MAV_RESULT_ACCEPTED:
        fail(f"MISSION_START got {ack.result}")
    print("ok armed and started through flightd")
    positions, attitudes, top, texts = 0, 0, 0.0, []
    deadline = time.time() + 120
    while time.time() < deadline and not any(t.startswith("flight finished") for t in texts):
        m = conn.recv_match(type=["LOCAL_POSITION_NED", "ATTITUDE", "STATUSTEXT"], blocking=True, timeout=0.5)
        if m is None:
            continue
        kind = m.get_type()
        if kind == "LOCAL_POSITION_NED":
            positions += 1
            top = max(top, -m.z)
        elif kind == "ATTITUDE":
            attitudes += 1
        else:
            texts.append(m.text)
    if "flight finished: landed" not in texts:
        fail(f"no landing reported: {texts}")
    # Lockstep flies faster than real time: telemetry at 10 Hz of wall clock sees a few reports.
    if positions < 3 or attitudes < 3 or top < 0.5:
        fail(f"{positions} positions, {attitudes} attitudes, highest {top:.2f} m")
    print(f"ok flight followed: {positions} positions, {attitudes} attitudes, highest {top:.2f} m, landed")


if __name__ == "__main__":
    if len(sys.argv) != 3 or sys.argv[1] not in ("sim", "flightd"):
        print(__doc__)
        sys.exit(2)
    if sys.argv[1] == "sim":
        check_sim(int(sys.argv[2]))
    else:
        check_flightd(int(sys.argv[2]))
    print("pymavlink interop: all checks passed")
