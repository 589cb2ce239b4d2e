#!/usr/bin/env python3
"""A user's MAVSDK script against `sim` as if it were PX4 SITL, unchanged.

MAVSDK (the PyPI wheel `mavsdk` >= 4, the PX4 project's C++ library behind ctypes) listens
where a PX4 SITL talks to it, `udpin://0.0.0.0:14540`, and flies: health and armable, arm,
take-off to 2 m, offboard position setpoints to a point 3 m north, attitude-rate setpoints,
land, disarmed. It prints one JSON object: what MAVSDK saw, with the autopilot's time stamps,
for the test to compare against the simulator's ground truth.

usage: mavsdk_sitl.py HOVER_THRUST [CONNECTION]
"""

import json
import math
import sys
import time

from mavsdk import ComponentType, Configuration, Mavsdk
from mavsdk.plugins.action import Action
from mavsdk.plugins.offboard import AttitudeRate, Offboard, PositionNedYaw
from mavsdk.plugins.telemetry import Telemetry

HOVER_THRUST = float(sys.argv[1])
CONNECTION = sys.argv[2] if len(sys.argv) > 2 else "udpin://0.0.0.0:14540"


def wait_for(what, predicate, timeout_s):
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if predicate():
            return
        time.sleep(0.05)
    raise SystemExit(f"timed out after {timeout_s} s waiting for {what}")


def sample(telemetry, label):
    """Position and attitude now, with the autopilot's time stamp of the attitude."""
    pv = telemetry.position_velocity_ned()
    q = telemetry.attitude_quaternion()
    return {
        "label": label,
        "t_us": q.timestamp_us,
        "ned": [pv.position.north_m, pv.position.east_m, pv.position.down_m],
        "q": [q.w, q.x, q.y, q.z],
        "in_air": telemetry.in_air(),
    }


def main():
    mavsdk = Mavsdk(Configuration.create_with_component_type(ComponentType.GROUND_STATION))
    result = mavsdk.add_any_connection(CONNECTION)
    print(f"connection {CONNECTION}: {result}", file=sys.stderr)
    system = mavsdk.first_autopilot(20.0)
    if system is None:
        raise SystemExit("no autopilot discovered")
    telemetry, action, offboard = Telemetry(system), Action(system), Offboard(system)
    report = {"samples": []}

    wait_for("health all ok", telemetry.health_all_ok, 15)
    health = telemetry.health()
    report["health"] = {
        k: bool(getattr(health, k))
        for k in (
            "is_gyrometer_calibration_ok",
            "is_accelerometer_calibration_ok",
            "is_magnetometer_calibration_ok",
            "is_local_position_ok",
            "is_global_position_ok",
            "is_home_position_ok",
            "is_armable",
        )
    }
    home = telemetry.home()
    report["home"] = [home.latitude_deg, home.longitude_deg, home.absolute_altitude_m]
    report["samples"].append(sample(telemetry, "on the ground"))

    action.set_takeoff_altitude(2.0)
    action.arm()
    wait_for("armed", telemetry.armed, 5)
    action.takeoff()
    wait_for("in the air", telemetry.in_air, 10)
    wait_for(
        "2 m up",
        lambda: telemetry.position_velocity_ned().position.down_m < -1.9,
        15,
    )
    time.sleep(1.0)
    report["samples"].append(sample(telemetry, "took off"))

    # Offboard with position setpoints: the current point first (PX4 wants a stream before
    # the switch), then 3 m north.
    pv = telemetry.position_velocity_ned().position
    start = (pv.north_m, pv.east_m)
    offboard.set_position_ned(PositionNedYaw(start[0], start[1], -2.0, 0.0))
    offboard.start()
    # The mode is telemetry: it follows the HEARTBEAT after the switch (MAVSDK 4.1 returns
    # the cached one, still HOLD, when asked at once), as against PX4.
    try:
        wait_for(
            "the OFFBOARD mode",
            lambda: telemetry.flight_mode().name == "OFFBOARD",
            3,
        )
    except SystemExit:
        pass
    report["flight_mode_offboard"] = telemetry.flight_mode().name
    target = (start[0] + 3.0, start[1], -2.0)
    offboard.set_position_ned(PositionNedYaw(*target, 0.0))

    def at_target():
        p = telemetry.position_velocity_ned().position
        return math.dist((p.north_m, p.east_m, p.down_m), target) < 0.15

    wait_for("the point 3 m north", at_target, 15)
    time.sleep(1.0)
    report["samples"].append(sample(telemetry, "at the point"))

    # Attitude-rate setpoints: level, no rotation, hover thrust, for 1.5 s.
    offboard.set_attitude_rate(AttitudeRate(0.0, 0.0, 0.0, HOVER_THRUST))
    time.sleep(1.5)
    report["samples"].append(sample(telemetry, "after rate setpoints"))
    report["in_air_after_rates"] = telemetry.in_air()
    offboard.stop()

    action.land()
    wait_for("landed", lambda: not telemetry.in_air(), 30)
    wait_for("disarmed", lambda: not telemetry.armed(), 10)
    time.sleep(0.5)
    report["samples"].append(sample(telemetry, "landed"))
    report["disarmed"] = not telemetry.armed()
    print(json.dumps(report))


if __name__ == "__main__":
    main()
