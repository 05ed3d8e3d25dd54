#!/usr/bin/env python3
"""Interoperability check of the gril-sim flight stack with pymavlink, a MAVLink client nobody
here wrote. Flies like a companion computer would against ArduCopter:

1. connect to tcp:127.0.0.1:5760, wait for the autopilot HEARTBEAT (QUADROTOR, ARDUPILOTMEGA);
2. request LOCAL_POSITION_NED and ATTITUDE at 20 Hz (MAV_CMD_SET_MESSAGE_INTERVAL, acked);
3. set GUIDED_NOGPS (MAV_CMD_DO_SET_MODE, acked, seen in HEARTBEAT), arm (acked, SAFETY_ARMED);
4. stream SET_ATTITUDE_TARGET (type_mask 0, level, thrust 0.8 = climb 1.5 m/s): z must fall > 2 m;
5. stream a mixed rate-bit type_mask (0b001) with thrust 1.0: ArduCopter ignores it, so the climb
   rate must stay at the previous ~1.5 m/s and not accelerate to 2.5 m/s;
6. control for step 5: the same thrust 1.0 with type_mask 0 must accelerate the climb to ~2.5 m/s
   (so step 5's check would catch a stack that accepted the mixed mask).

Exits 0 on success, 1 with a reason on failure; bounded to --timeout seconds (default 55).
Usage: python sim/tests/pymavlink_interop.py [--url tcp:127.0.0.1:5760] [--speedup 1]
(--speedup: the server's sim-time speed-up, so the wall-clock phases can be shortened.)
"""
import argparse
import os
import sys
import time

os.environ.setdefault("MAVLINK20", "1")
from pymavlink import mavutil  # noqa: E402

mavlink = mavutil.mavlink
GUIDED_NOGPS = 20


class Failure(Exception):
    pass


def check(cond, what):
    if not cond:
        raise Failure(what)
    print("ok:", what, flush=True)


class Flight:
    def __init__(self, url, speedup, deadline):
        self.speedup = speedup
        self.deadline = deadline
        self.m = mavutil.mavlink_connection(url, source_system=255, source_component=190, autoreconnect=False)
        self.last_pos = None
        self.last_hb = None

    def left(self):
        return self.deadline - time.monotonic()

    def pump(self, seconds):
        """Read messages for `seconds` of wall time, keeping the latest position/heartbeat."""
        end = time.monotonic() + seconds
        got = []
        while time.monotonic() < end:
            if self.left() <= 0:
                raise Failure("overall timeout")
            msg = self.m.recv_match(blocking=True, timeout=max(0.0, min(0.02, end - time.monotonic())))
            if msg is None:
                continue
            t = msg.get_type()
            if t == "LOCAL_POSITION_NED":
                self.last_pos = msg
            elif t == "HEARTBEAT" and msg.get_srcSystem() == self.m.target_system and msg.get_srcComponent() == 1:
                self.last_hb = msg
            elif t == "STATUSTEXT":
                print("  statustext:", msg.text, flush=True)
            got.append(msg)
        return got

    def command(self, cmd, *params):
        p = list(params) + [0] * (7 - len(params))
        self.m.mav.command_long_send(self.m.target_system, self.m.target_component, cmd, 0, *p)
        end = time.monotonic() + 3.0
        while time.monotonic() < end:
            for msg in self.pump(0.05):
                if msg.get_type() == "COMMAND_ACK" and msg.command == cmd:
                    return msg.result
        raise Failure("no COMMAND_ACK for command %d" % cmd)

    def setpoint(self, thrust, type_mask):
        self.m.mav.set_attitude_target_send(
            int(time.monotonic() * 1000) & 0xFFFFFFFF,
            self.m.target_system,
            self.m.target_component,
            type_mask,
            [1.0, 0.0, 0.0, 0.0],
            0.0,
            0.0,
            0.0,
            thrust,
        )

    def fly(self, sim_seconds, thrust, type_mask):
        """Stream setpoints at 20 Hz wall for `sim_seconds` of sim time; return [(t, z, vz)]."""
        samples = []
        end = time.monotonic() + sim_seconds / self.speedup
        while time.monotonic() < end:
            self.setpoint(thrust, type_mask)
            for msg in self.pump(0.05):
                if msg.get_type() == "LOCAL_POSITION_NED":
                    samples.append((msg.time_boot_ms / 1000.0, msg.z, msg.vz))
        if not samples:
            raise Failure("no LOCAL_POSITION_NED while flying")
        return samples


def mean_vz_last(samples, sim_seconds):
    t_end = samples[-1][0]
    tail = [vz for (t, _, vz) in samples if t >= t_end - sim_seconds]
    return sum(tail) / len(tail)


def run(args):
    deadline = time.monotonic() + args.timeout
    f = Flight(args.url, args.speedup, deadline)
    hb = f.m.wait_heartbeat(timeout=10)
    check(hb is not None, "heartbeat received")
    check(hb.type == mavlink.MAV_TYPE_QUADROTOR and hb.autopilot == mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA,
          "heartbeat says QUADROTOR / ARDUPILOTMEGA (sysid %d)" % f.m.target_system)
    f.m.target_component = 1

    for msg_id in (mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED, mavlink.MAVLINK_MSG_ID_ATTITUDE):
        r = f.command(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, msg_id, 50000)
        check(r == mavlink.MAV_RESULT_ACCEPTED, "SET_MESSAGE_INTERVAL %d accepted" % msg_id)
    got = f.pump(1.0)
    n_att = sum(1 for m in got if m.get_type() == "ATTITUDE")
    check(n_att >= 5, "ATTITUDE streaming (%d in 1 s wall)" % n_att)
    check(f.last_pos is not None, "LOCAL_POSITION_NED streaming")

    mode_map = f.m.mode_mapping() or {}
    check(mode_map.get("GUIDED_NOGPS") == GUIDED_NOGPS, "pymavlink maps GUIDED_NOGPS to 20")
    f.m.set_mode("GUIDED_NOGPS")
    # set_mode does not wait; the ack and the next heartbeat tell
    end = time.monotonic() + 3.0
    while time.monotonic() < end and not (f.last_hb is not None and f.last_hb.custom_mode == GUIDED_NOGPS):
        f.pump(0.1)
    check(f.last_hb is not None and f.last_hb.custom_mode == GUIDED_NOGPS, "HEARTBEAT custom_mode is GUIDED_NOGPS")

    r = f.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1)
    check(r == mavlink.MAV_RESULT_ACCEPTED, "arm accepted")
    end = time.monotonic() + 3.0
    while time.monotonic() < end and not (f.last_hb.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED):
        f.pump(0.1)
    check(f.last_hb.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED, "HEARTBEAT shows SAFETY_ARMED")

    z0 = f.last_pos.z
    climb = f.fly(5.0, 0.8, 0)
    z1 = climb[-1][1]
    check(z0 - z1 > 2.0, "climbed with thrust 0.8: z %.2f -> %.2f (%.2f m)" % (z0, z1, z0 - z1))
    vz_climb = mean_vz_last(climb, 1.0)
    check(abs(vz_climb + 1.5) < 0.3, "climb rate %.2f m/s for thrust 0.8 (WPNAV_SPEED_UP 2.5 m/s)" % -vz_climb)

    mixed = f.fly(2.0, 1.0, 0b001)
    vz_mixed = mean_vz_last(mixed, 1.0)
    check(vz_mixed > -2.0 and vz_mixed < -1.0,
          "mixed rate bits ignored: climb stays %.2f m/s (would be 2.5 if accepted)" % -vz_mixed)

    full = f.fly(2.5, 1.0, 0)
    vz_full = mean_vz_last(full, 0.8)
    check(vz_full < -2.2, "control: same thrust 1.0 with type_mask 0 climbs at %.2f m/s" % -vz_full)

    f.fly(1.0, 0.5, 0)
    print("PASS: pymavlink flew the flight stack", flush=True)


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--url", default="tcp:127.0.0.1:5760")
    ap.add_argument("--speedup", type=float, default=1.0, help="server sim-time speed-up")
    ap.add_argument("--timeout", type=float, default=55.0, help="overall limit, s")
    args = ap.parse_args()
    try:
        run(args)
    except Failure as e:
        print("FAIL:", e, flush=True)
        return 1
    except (OSError, ConnectionError) as e:
        print("FAIL: connection:", e, flush=True)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
