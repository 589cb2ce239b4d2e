"""flightd's ground-station link with MAVLink 2 signing, checked by pymavlink.
Usage: gs_signing.py PORT KEY_HEX [record FILE | replay FILE]

Listens on PORT as the ground station (system 255). With the key set up and unsigned input
refused, a HEARTBEAT only arrives if flightd's signatures verify; a signed MAV_CMD_USER_1 is
accepted; the same command unsigned gets no answer.
`record FILE` also writes the accepted signed command's bytes to FILE; `replay FILE` (run
against a restarted flightd) first sends those bytes again and expects no answer, then a
freshly signed command and expects it accepted."""
import os
import sys
import time

os.environ.setdefault("MAVLINK20", "1")
from pymavlink import mavutil  # noqa: E402


def fail(msg):
    print("FAIL:", msg)
    sys.exit(1)


port, key_hex = int(sys.argv[1]), sys.argv[2]
mode, path = (sys.argv[3], sys.argv[4]) if len(sys.argv) > 4 else (None, None)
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


def signed_user_1():
    """A signed USER_1 as bytes (signed now, with a fresh timestamp)."""
    msg = conn.mav.command_long_encode(1, 191, USER_1, 0, 0, 0, 0, 0, 0, 0, 0)
    return msg.pack(conn.mav)


if mode == "replay":
    with open(path, "rb") as f:
        recorded = f.read()
    # The restarted flightd must refuse the frame the first run accepted.
    for _ in range(3):
        conn.write(recorded)
    if ack_for(USER_1, 2.0) is not None:
        fail("a replayed signed command was answered after a restart")
    print("replayed command refused")

# flightd answers USER_1 once its worker is up: retry until it does.
deadline = time.time() + 15
ack = None
while time.time() < deadline:
    sent = signed_user_1()
    conn.write(sent)
    ack = ack_for(USER_1, 1.0)
    if ack is not None and ack.result != mavutil.mavlink.MAV_RESULT_TEMPORARILY_REJECTED:
        break
if ack is None or ack.result != mavutil.mavlink.MAV_RESULT_ACCEPTED:
    fail(f"signed command not accepted: {ack}")
print("signed command accepted")
if mode == "record":
    with open(path, "wb") as f:
        f.write(sent)

conn.mav.signing.sign_outgoing = False
conn.mav.command_long_send(1, 191, USER_1, 0, 0, 0, 0, 0, 0, 0, 0)
if ack_for(USER_1, 2.0) is not None:
    fail("an unsigned command was answered")
print("unsigned command ignored")
print("all checks passed")
