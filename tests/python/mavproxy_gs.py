#!/usr/bin/env python3
"""MAVProxy as the ground station of `flightd run` in SITL, driven as a user types into it.

MAVProxy listens where flightd's ground-station link talks (`--master=udpin:...`), its
commands addressed to flightd's component (191). The script waits until MAVProxy has seen
the vehicle's PX4 heartbeat (component 1, routed by flightd) and flightd's own (191) and
flightd's "plan 1 ready", arms through flightd, starts the race with MISSION_START, and
waits for the race's end. It prints one JSON object of what MAVProxy showed.

usage: mavproxy_gs.py PORT TIMEOUT
"""

import json
import queue
import subprocess
import sys
import threading
import time

port, timeout = int(sys.argv[1]), float(sys.argv[2])
proc = subprocess.Popen(
    [
        "mavproxy.py",
        f"--master=udpin:127.0.0.1:{port}",
        "--target-system=1",
        "--target-component=191",
        "--source-system=255",
        "--mav20",
        "--nowait",
        # No telemetry log or state files in the working directory.
        "--no-state",
    ],
    stdin=subprocess.PIPE,
    stdout=subprocess.PIPE,
    stderr=subprocess.STDOUT,
    text=True,
    bufsize=1,
)
lines = queue.Queue()
transcript = []


def reader():
    for line in proc.stdout:
        lines.put(line.rstrip("\n"))


threading.Thread(target=reader, daemon=True).start()


def wait_for(*needles, within=timeout):
    """The first line holding all of `needles` (transcript kept); None at the time-out."""
    deadline = time.monotonic() + within
    while time.monotonic() < deadline:
        try:
            line = lines.get(timeout=0.2)
        except queue.Empty:
            continue
        transcript.append(line)
        if all(n in line for n in needles):
            return line
    return None


def type_in(command):
    proc.stdin.write(command + "\n")
    proc.stdin.flush()


seen = {}
try:
    seen["vehicle"] = wait_for("Detected vehicle 1:1") is not None
    seen["plan_ready"] = wait_for("plan 1 ready") is not None
    seen["flightd"] = any("Detected vehicle 1:191" in l for l in transcript) or (
        wait_for("Detected vehicle 1:191", within=3) is not None
    )
    type_in("arm throttle")
    seen["armed"] = wait_for("COMPONENT_ARM_DISARM: ACCEPTED", within=30) is not None
    # flightd takes MISSION_START once its controller has armed the vehicle on the ground
    # (TEMPORARILY_REJECTED until then): retried as a user would.
    started = False
    for _ in range(30):
        type_in("long MISSION_START 0 0")
        if wait_for("MISSION_START: ACCEPTED", within=1.0) is not None:
            started = True
            break
    seen["race_started"] = started
    seen["landed"] = wait_for("flight finished: landed", within=timeout) is not None
finally:
    type_in("quit")
    try:
        proc.wait(timeout=5)
    except subprocess.TimeoutExpired:
        proc.kill()
seen["transcript"] = transcript[-200:]
print(json.dumps(seen))
