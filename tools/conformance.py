#!/usr/bin/env python3
"""The same scripted MAVLink exchange against a flight stack, message by message, timed.

Plays a companion computer with pymavlink (a third party's MAVLink implementation, not ours):
first heartbeat, a parameter read, stream-rate requests, GUIDED_NOGPS, arming (retried with the
flight controller's reasons), a climb on SET_ATTITUDE_TARGET, LAND and the disarm on touchdown.
Every step records what came back and how long it took; unsolicited traffic is counted by type.

    python tools/conformance.py --url tcp:127.0.0.1:5760 --label builtin --out builtin.json
    python tools/conformance.py --table builtin.json ardupilot.json > table.md

Run it against `gril-sim serve --start eval:2` (the built-in stack) and against ArduCopter SITL
flying `gril-sim json-backend` (see README "Real ArduCopter SITL"); `tools/conformance.sh` does
both and writes the table.
"""
from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time

os.environ.setdefault("MAVLINK20", "1")
os.environ.setdefault("MAVLINK_DIALECT", "ardupilotmega")
from pymavlink import mavutil  # noqa: E402

GUIDED_NOGPS = 20
LAND = 9


class Exchange:
    def __init__(self, url: str):
        end = time.monotonic() + 60.0  # a stack that is still starting refuses for a while
        while True:
            try:
                self.m = mavutil.mavlink_connection(url, source_system=255, source_component=190, autoreconnect=False)
                break
            except ConnectionRefusedError:
                if time.monotonic() > end:
                    raise
                time.sleep(0.5)
        self.t0 = time.monotonic()
        self.unsolicited: dict[str, int] = {}
        self.statustext: list[str] = []
        self.steps: list[dict] = []
        self.hb = None

    def now(self) -> float:
        return time.monotonic() - self.t0

    def recv(self, timeout: float):
        msg = self.m.recv_match(blocking=True, timeout=timeout)
        if msg is None:
            return None
        t = msg.get_type()
        if t == "HEARTBEAT" and msg.get_srcSystem() == 1 and msg.get_srcComponent() == 1:
            self.hb = msg
        if t == "STATUSTEXT":
            self.statustext.append(msg.text)
        return msg

    def wait(self, pred, timeout: float, also=None):
        """First message for which pred(msg) holds, within timeout; counts the others."""
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            msg = self.recv(max(0.01, end - time.monotonic()))
            if msg is None:
                continue
            if pred(msg):
                return msg
            if also:
                also(msg)
            t = msg.get_type()
            self.unsolicited[t] = self.unsolicited.get(t, 0) + 1
        return None

    def step(self, name: str, sent: str, reply, t_sent: float, t_reply: float | None = None, **extra):
        """A step's row; latency from `t_sent` to `t_reply` (default: now)."""
        end = self.now() if t_reply is None else t_reply
        row = {"step": name, "sent": sent, "reply": reply, "latency_ms": None if t_sent is None else round(1000 * (end - t_sent), 1)}
        row.update(extra)
        self.steps.append(row)
        print(f"  {name:28s} {reply}  ({row['latency_ms']} ms)", file=sys.stderr)
        return row

    def command(self, cmd: int, *params: float):
        p = list(params) + [0.0] * (7 - len(params))
        self.m.mav.command_long_send(1, 1, cmd, 0, *p)

    def ack(self, cmd: int, timeout: float = 3.0):
        return self.wait(lambda x: x.get_type() == "COMMAND_ACK" and x.command == cmd, timeout)

    def setpoint(self, thrust: float):
        ms = int(self.now() * 1000) & 0xFFFFFFFF
        self.m.mav.set_attitude_target_send(ms, 1, 1, 0, [1.0, 0.0, 0.0, 0.0], 0.0, 0.0, 0.0, thrust)


def ack_text(a) -> str:
    if a is None:
        return "no COMMAND_ACK"
    return mavutil.mavlink.enums["MAV_RESULT"][a.result].name


def run(url: str, label: str, ready_s: float) -> dict:
    x = Exchange(url)
    # 1. First heartbeat.
    hb = x.wait(lambda m: m.get_type() == "HEARTBEAT" and m.get_srcComponent() == 1, 60)
    x.step("first HEARTBEAT", "-", "none" if hb is None else f"type {hb.type} autopilot {hb.autopilot} mode {hb.custom_mode}", 0.0)
    if hb is None:
        return {"label": label, "url": url, "steps": x.steps}
    # 2. A parameter.
    t = x.now()
    x.m.mav.param_request_read_send(1, 1, b"MOT_THST_HOVER", -1)
    pv = x.wait(lambda m: m.get_type() == "PARAM_VALUE" and m.param_id.rstrip("\x00") == "MOT_THST_HOVER", 3)
    x.step("PARAM_REQUEST_READ", "MOT_THST_HOVER", "none" if pv is None else f"PARAM_VALUE {pv.param_value:.3f}", t)
    # 3. Stream rates.
    for mid, name, hz in [(30, "ATTITUDE", 20), (32, "LOCAL_POSITION_NED", 10), (33, "GLOBAL_POSITION_INT", 10)]:
        t = x.now()
        x.command(511, mid, 1e6 / hz)
        x.step(f"SET_MESSAGE_INTERVAL {name}", f"{hz} Hz", ack_text(x.ack(511)), t)
    t = x.now()
    n = 0
    end = time.monotonic() + 2.0
    while time.monotonic() < end:
        m = x.recv(0.1)
        if m is not None and m.get_type() == "ATTITUDE":
            n += 1
    x.step("ATTITUDE rate", "-", f"{n / 2.0:.1f} Hz", None)
    # 4. Readiness: LOCAL_POSITION_NED flowing.
    t = x.now()
    lp = x.wait(lambda m: m.get_type() == "LOCAL_POSITION_NED", ready_s)
    x.step("LOCAL_POSITION_NED flows", "-", "never" if lp is None else f"after {x.now():.1f} s from connect", t)
    # 5. GUIDED_NOGPS.
    t = x.now()
    x.command(176, 1, GUIDED_NOGPS)
    a = x.ack(176)
    t_ack = x.now()
    hb_t = x.wait(lambda m: m.get_type() == "HEARTBEAT" and m.get_srcComponent() == 1 and m.custom_mode == GUIDED_NOGPS, 5)
    x.step("DO_SET_MODE GUIDED_NOGPS", "mode 20", ack_text(a), t, t_ack,
           heartbeat_ms=None if hb_t is None else round(1000 * (x.now() - t), 1))
    # 6. Arm, retried with the reasons.
    attempts = 0
    reasons: list[str] = []
    t_first = x.now()
    armed = False
    while attempts < 30 and not armed:
        attempts += 1
        t = x.now()
        before = len(x.statustext)
        x.command(400, 1)
        a = x.ack(400)
        t_ack = x.now()
        reasons += [s for s in x.statustext[before:] if "PreArm" in s or "Arm:" in s]
        if a is not None and a.result == 0:
            armed = True
            x.step("MAV_CMD_COMPONENT_ARM_DISARM", "arm", f"ACCEPTED after {attempts} attempt(s)", t, t_ack,
                   refusals=sorted(set(reasons))[:4], since_first_s=round(x.now() - t_first, 1))
        else:
            time.sleep(1.0)
    if not armed:
        x.step("MAV_CMD_COMPONENT_ARM_DISARM", "arm", f"refused {attempts} times", t_first, refusals=sorted(set(reasons))[:4])
        return {"label": label, "url": url, "steps": x.steps, "unsolicited": x.unsolicited}
    # 7. Climb on SET_ATTITUDE_TARGET (thrust 0.8: a climb in ArduCopter's default thrust mode).
    t = x.now()
    z0 = None
    zs = []
    end = time.monotonic() + 4.0
    while time.monotonic() < end:
        x.setpoint(0.8)
        m = x.wait(lambda m: m.get_type() == "LOCAL_POSITION_NED", 0.05)
        if m is not None:
            z0 = m.z if z0 is None else z0
            zs.append((x.now(), -m.z))
    climb = (zs[-1][1] - zs[len(zs) // 2][1]) / max(1e-3, zs[-1][0] - zs[len(zs) // 2][0]) if len(zs) > 4 else float("nan")
    x.step("SET_ATTITUDE_TARGET x 4 s", "thrust 0.8, level", f"climbed to {zs[-1][1]:.1f} m, {climb:+.2f} m/s" if zs else "no position", t)
    # 8. LAND, 9. disarm on touchdown.
    t = x.now()
    x.command(176, 1, LAND)
    a = x.ack(176)
    t_ack = x.now()
    hb_t = x.wait(lambda m: m.get_type() == "HEARTBEAT" and m.get_srcComponent() == 1 and m.custom_mode == LAND, 5)
    x.step("DO_SET_MODE LAND", "mode 9", ack_text(a), t, t_ack, heartbeat_ms=None if hb_t is None else round(1000 * (x.now() - t), 1))
    t = x.now()
    disarmed = x.wait(lambda m: m.get_type() == "HEARTBEAT" and m.get_srcComponent() == 1
                      and not (m.base_mode & mavutil.mavlink.MAV_MODE_FLAG_SAFETY_ARMED), 40)
    x.step("disarm on touchdown", "-", "never" if disarmed is None else f"after {x.now() - t:.1f} s", t)
    return {"label": label, "url": url, "steps": x.steps, "unsolicited": x.unsolicited,
            "statustext": x.statustext[:40]}


def table(files: list[str]) -> str:
    runs = [json.load(open(f)) for f in files]
    names = []
    for r in runs:
        for s in r["steps"]:
            if s["step"] not in names:
                names.append(s["step"])
    out = ["| step | sent | " + " | ".join(r["label"] for r in runs) + " |",
           "|---|---|" + "---|" * len(runs)]
    for n in names:
        cells = []
        sent = ""
        for r in runs:
            s = next((s for s in r["steps"] if s["step"] == n), None)
            if s is None:
                cells.append("-")
                continue
            sent = s["sent"]
            c = s["reply"]
            if s.get("latency_ms") is not None and "rate" not in n and "flows" not in n:
                c += f" ({s['latency_ms']:.0f} ms)"
            if s.get("heartbeat_ms") is not None:
                c += f"; heartbeat with the mode after {s['heartbeat_ms']:.0f} ms"
            if s.get("refusals"):
                c += "; refusals: " + "; ".join(s["refusals"])
            cells.append(c)
        out.append(f"| {n} | {sent} | " + " | ".join(cells) + " |")
    out.append("")
    out.append("Unsolicited traffic over the exchange (messages not asked for in that step), by type:")
    out.append("")
    for r in runs:
        u = r.get("unsolicited", {})
        top = sorted(u.items(), key=lambda kv: -kv[1])[:10]
        out.append(f"- {r['label']}: " + ", ".join(f"{k} {v}" for k, v in top))
    return "\n".join(out) + "\n"


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--url", help="pymavlink connection string, e.g. tcp:127.0.0.1:5760")
    ap.add_argument("--label", default="stack")
    ap.add_argument("--out", help="write the run (JSON) here")
    ap.add_argument("--ready-s", type=float, default=90.0, help="wait this long for LOCAL_POSITION_NED")
    ap.add_argument("--table", nargs="+", help="print the markdown table of these runs and exit")
    a = ap.parse_args()
    if a.table:
        sys.stdout.write(table(a.table))
        return 0
    if not a.url:
        ap.error("--url or --table")
    r = run(a.url, a.label, a.ready_s)
    text = json.dumps(r, indent=1)
    if a.out:
        open(a.out, "w").write(text)
    else:
        print(text)
    ok = any(s["step"] == "disarm on touchdown" and s["reply"] != "never" for s in r["steps"])
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
