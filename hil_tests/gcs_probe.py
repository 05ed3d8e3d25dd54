#!/usr/bin/env python3
"""A ground station nobody here wrote (pymavlink) on a flight controller's telemetry port, for
the signing and attention scenarios against real ArduCopter SITL.

Usage: gcs_probe.py --url tcp:127.0.0.1:5763 [--key-file F] [--duration-s 90] [--inject-mode 2]

Runs until the flight controller closes the connection or --duration-s has passed.

A ground station (sysid 250): with --key-file (64 hex digits) it signs (pymavlink's MAVLink 2
signing) and sends a GCS heartbeat every second, so that the flight controller knows a system
is on this port and forwards broadcast messages to it, as ArduPilot's router does. It listens
for the pilot's attention telemetry (NAMED_VALUE_FLOAT GAZE_X, GAZE_Y, ACT_*), which the flight
controller forwards from the pilot's port. With --inject-mode, an intruder on the same port
(sysid 251, no key) sends, unsigned, MAV_CMD_DO_SET_MODE to that custom mode once a second
while the vehicle is armed in GUIDED_NOGPS: a flight controller that requires signing ignores
it. Prints
one line per kind of finding and a JSON summary last:
{"named": {"GAZE_X": n, ...}, "gaze_x": [first values], "injected": k, "modes": [...],
 "signed_in": s, "unsigned_in": u}
"""
import argparse
import collections
import contextlib
import io
import json
import os
import sys
import time

os.environ.setdefault("MAVLINK20", "1")
os.environ.setdefault("MAVLINK_DIALECT", "ardupilotmega")

from pymavlink import mavutil  # noqa: E402


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--url", required=True)
    ap.add_argument("--duration-s", type=float, default=90.0)
    ap.add_argument("--inject-mode", type=int, default=None)
    ap.add_argument("--key-file", default=None)
    args = ap.parse_args()
    deadline = time.time() + args.duration_s
    conn = None
    while conn is None and time.time() < deadline:
        try:
            conn = mavutil.mavlink_connection(args.url, source_system=250, source_component=190,
                                              dialect="ardupilotmega")
        except OSError:
            time.sleep(0.5)
    if conn is None:
        print(f"gcs_probe: cannot connect to {args.url}", file=sys.stderr)
        return 2
    if args.key_file:
        with open(args.key_file) as f:
            key = bytes.fromhex(f.read().strip())
        conn.setup_signing(key, sign_outgoing=True)
    # The intruder's frames: no key, its own system id.
    intruder = mavutil.mavlink.MAVLink(None, srcSystem=251, srcComponent=190)
    last_heartbeat = 0.0
    named = collections.Counter()
    gaze_x = []
    modes = []
    injected = 0
    signed_in = unsigned_in = 0
    last_inject = 0.0
    armed_guided = False
    while time.time() < deadline:
        # pymavlink reports a closed TCP connection only by printing "EOF on TCP socket".
        said = io.StringIO()
        try:
            with contextlib.redirect_stdout(said):
                msg = conn.recv_match(blocking=True, timeout=0.5)
        except Exception as e:  # the flight controller went away (end of the scenario)
            print(f"gcs_probe: link ended: {e}", file=sys.stderr)
            break
        if "EOF" in said.getvalue():
            print("gcs_probe: the flight controller closed the connection", file=sys.stderr)
            break
        now = time.time()
        if msg is not None and msg.get_type() != "BAD_DATA":
            buf = msg.get_msgbuf()
            if len(buf) > 2 and buf[0] == 0xFD and buf[2] & 0x01:  # MAVLINK_IFLAG_SIGNED
                signed_in += 1
            else:
                unsigned_in += 1
            t = msg.get_type()
            if t == "NAMED_VALUE_FLOAT":
                named[msg.name] += 1
                if msg.name == "GAZE_X" and len(gaze_x) < 20:
                    gaze_x.append(round(msg.value, 5))
            elif t == "HEARTBEAT" and msg.get_srcComponent() == 1 and msg.autopilot != mavutil.mavlink.MAV_AUTOPILOT_INVALID:
                if not modes or modes[-1] != msg.custom_mode:
                    modes.append(msg.custom_mode)
                armed = bool(msg.base_mode & mavutil.mavlink.MAV_MODE_FLAG_SAFETY_ARMED)
                armed_guided = armed and msg.custom_mode == 20
        if args.key_file and now - last_heartbeat >= 1.0:
            conn.mav.heartbeat_send(mavutil.mavlink.MAV_TYPE_GCS, mavutil.mavlink.MAV_AUTOPILOT_INVALID, 0, 0, 0)
            last_heartbeat = now
        if args.inject_mode is not None and armed_guided and now - last_inject >= 1.0:
            try:
                cmd = intruder.command_long_encode(1, 1, mavutil.mavlink.MAV_CMD_DO_SET_MODE, 0,
                                                   1, args.inject_mode, 0, 0, 0, 0, 0)
                conn.write(cmd.pack(intruder))
            except OSError as e:
                print(f"gcs_probe: send failed: {e}", file=sys.stderr)
                break
            injected += 1
            last_inject = now
    print(json.dumps({"named": dict(named), "gaze_x": gaze_x, "injected": injected, "modes": modes,
                      "signed_in": signed_in, "unsigned_in": unsigned_in}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
