#!/usr/bin/env python3
"""Check that a gril-pilot flight log (.tlog) opens with pymavlink and holds a real flight.

Usage: check_tlog.py FLIGHT.tlog [--require TYPE ...] [--min-count TYPE=N ...]
                    [--min-named NAME=N ...] [--quiet]

Opens the file with pymavlink's mavutil.mavlink_connection (the same reader MAVExplorer uses),
counts message types, checks every record's timestamp is plausible (2000..2100, never more than
a minute backwards), prints a summary, and exits non-zero when the file is empty, unreadable,
has corrupt frames, or misses a required type (default: HEARTBEAT and SET_ATTITUDE_TARGET).
"""
import argparse
import collections
import os
import sys

# The pilot logs MAVLink 2 frames; make pymavlink parse them with the ArduPilot dialect.
os.environ.setdefault("MAVLINK20", "1")
os.environ.setdefault("MAVLINK_DIALECT", "ardupilotmega")

from pymavlink import mavutil  # noqa: E402

T_MIN = 946684800.0  # 2000-01-01
T_MAX = 4102444800.0  # 2100-01-01


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("tlog")
    ap.add_argument("--require", action="append", metavar="TYPE",
                    help="message type that must be present (repeatable); "
                         "default HEARTBEAT and SET_ATTITUDE_TARGET")
    ap.add_argument("--min-count", action="append", default=[], metavar="TYPE=N",
                    help="require at least N messages of TYPE (repeatable)")
    ap.add_argument("--min-named", action="append", default=[], metavar="NAME=N",
                    help="require at least N NAMED_VALUE_FLOAT named NAME, e.g. GAZE_X=10 (the "
                         "pilot's attention telemetry; repeatable)")
    ap.add_argument("--quiet", action="store_true", help="print only failures")
    args = ap.parse_args()
    required = args.require or ["HEARTBEAT", "SET_ATTITUDE_TARGET"]

    if not os.path.isfile(args.tlog):
        print(f"check_tlog: no such file: {args.tlog}", file=sys.stderr)
        return 2
    try:
        mlog = mavutil.mavlink_connection(args.tlog, dialect="ardupilotmega")
    except Exception as e:  # pymavlink raises assorted errors on unreadable files
        print(f"check_tlog: cannot open {args.tlog}: {e}", file=sys.stderr)
        return 2

    counts = collections.Counter()
    named = collections.Counter()
    senders = collections.Counter()
    bad = 0
    t_first = t_last = None
    backwards = 0
    while True:
        try:
            msg = mlog.recv_match()
        except Exception as e:
            print(f"check_tlog: read error after {sum(counts.values())} messages: {e}", file=sys.stderr)
            return 1
        if msg is None:
            break
        mtype = msg.get_type()
        if mtype == "BAD_DATA":
            bad += 1
            continue
        counts[mtype] += 1
        if mtype == "NAMED_VALUE_FLOAT":
            named[msg.name] += 1
        senders[(msg.get_srcSystem(), msg.get_srcComponent())] += 1
        t = getattr(msg, "_timestamp", None)
        if t is None or not (T_MIN <= t <= T_MAX):
            print(f"check_tlog: implausible timestamp {t} on {mtype} "
                  f"(record is not 8-byte big-endian unix microseconds?)", file=sys.stderr)
            return 1
        if t_last is not None and t < t_last - 60.0:
            backwards += 1
        t_first = t if t_first is None else t_first
        t_last = t

    total = sum(counts.values())
    failures = []
    if total == 0:
        failures.append("no MAVLink messages")
    if bad:
        failures.append(f"{bad} corrupt frame(s) (BAD_DATA)")
    if backwards:
        failures.append(f"{backwards} timestamp(s) more than 60 s backwards")
    for r in required:
        if counts[r] == 0:
            failures.append(f"no {r}")
    for flag, specs, have, what in (("--min-count", args.min_count, counts, ""),
                                     ("--min-named", args.min_named, named, "NAMED_VALUE_FLOAT ")):
        for spec in specs:
            name, _, n = spec.partition("=")
            try:
                need = int(n)
            except ValueError:
                print(f"check_tlog: bad {flag} {spec!r} (want NAME=N)", file=sys.stderr)
                return 2
            if have[name] < need:
                failures.append(f"{have[name]} {what}{name} < {need}")

    if not args.quiet or failures:
        span = (t_last - t_first) if total else 0.0
        print(f"{args.tlog}: {total} messages, {len(counts)} types, {span:.2f} s")
        for name, n in sorted(counts.items(), key=lambda kv: (-kv[1], kv[0])):
            print(f"  {name:28s} {n:8d}")
        print("  senders (sysid, compid): " + ", ".join(
            f"({s},{c}) x{n}" for (s, c), n in sorted(senders.items())))
        if named:
            print("  NAMED_VALUE_FLOAT: " + ", ".join(f"{k} x{v}" for k, v in sorted(named.items())))
        if span >= 1.0 and counts["SET_ATTITUDE_TARGET"]:
            print(f"  SET_ATTITUDE_TARGET rate: {counts['SET_ATTITUDE_TARGET'] / span:.1f} Hz")
    if failures:
        for f in failures:
            print(f"check_tlog: FAIL: {f}", file=sys.stderr)
        return 1
    if not args.quiet:
        print("check_tlog: OK")
    return 0


if __name__ == "__main__":
    sys.exit(main())
