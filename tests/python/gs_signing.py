"""flightd's ground-station link with MAVLink 2 signing, checked by pymavlink.
Usage: gs_signing.py PORT KEY_HEX

Listens on PORT as the ground station (system 255). With the key set up and unsigned input
refused, a HEARTBEAT only arrives if flightd's signatures verify; a signed MAV_CMD_USER_1 is
accepted; the same command unsigned gets no answer."""
import os
import sys
import time

os.environ.setdefault("MAVLINK20", "1")
from pymavlink import mavutil  # noqa: E402


def fail(msg):
    print("FAIL:", msg)
    sys.exit(1)


port, key_hex = int(sys.argv[1]), sys.argv[2]
conn = mavutil.mavlink_connection(f"udpin:127.0.0.1:{port}", source_system=255, source_component=190)
conn.setup_signing(bytes.fromhex(key_hex), sign_outgoing=True, allow_unsigned_callback=lambda mav, msg_id: False)

hb = conn.recv_match(type="HEARTBEAT", blocking=True, timeout=15)
if hb is None:
    fail("no verifiable HEARTBEAT (signature rejected or nothing sent)")
print("signed heartbeat verified")


def ack_for(command, timeout):
    deadline = time.time() + timeout
    while time.time() < deadline:
        m = conn.recv_match(type="COMMAND_ACK", blocking=True, timeout=0.2)
        if m is not None and m.command == command:
            return m
    return None


USER_1 = 31010
# flightd answers USER_1 once its worker is up: retry until it does.
deadline = time.time() + 15
ack = None
while time.time() < deadline:
    conn.mav.command_long_send(1, 191, USER_1, 0, 0, 0, 0, 0, 0, 0, 0)
    ack = ack_for(USER_1, 1.0)
    if ack is not None and ack.result != mavutil.mavlink.MAV_RESULT_TEMPORARILY_REJECTED:
        break
if ack is None or ack.result != mavutil.mavlink.MAV_RESULT_ACCEPTED:
    fail(f"signed command not accepted: {ack}")
print("signed command accepted")

conn.mav.signing.sign_outgoing = False
conn.mav.command_long_send(1, 191, USER_1, 0, 0, 0, 0, 0, 0, 0, 0)
if ack_for(USER_1, 2.0) is not None:
    fail("an unsigned command was answered")
print("unsigned command ignored")
print("all checks passed")
