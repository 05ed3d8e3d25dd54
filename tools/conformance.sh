#!/usr/bin/env bash
# The conformance table (issue 16): tools/conformance.py's scripted exchange against gril-sim's
# built-in flight stack and against real ArduCopter SITL flying gril-sim's JSON backend, side by
# side. Usage: tools/conformance.sh OUT_DIR   (needs a release build and training/.venv;
# ArduCopter from $GRIL_ARDUPILOT_SITL or ../shared/peers/ardupilot-sitl).
set -euo pipefail
cd "$(dirname "$0")/.."
out="${1:?usage: tools/conformance.sh OUT_DIR}"
mkdir -p "$out"
py="${GRIL_PYTHON:-training/.venv/bin/python}"
sitl="${GRIL_ARDUPILOT_SITL:-$(realpath ../shared/peers/ardupilot-sitl 2>/dev/null || true)}"
[ -x "$sitl/arducopter" ] || { echo "no ArduCopter SITL (set GRIL_ARDUPILOT_SITL)"; exit 2; }
pids=()
trap 'kill "${pids[@]}" 2>/dev/null || true' EXIT

# gril-sim's own stack, real time.
./target/release/gril-sim serve --start eval:2 --mavlink 127.0.0.1:5811 --camera 127.0.0.1:0 --max-time-s 120 > "$out/builtin_sim.log" 2>&1 &
pids+=($!)
sleep 1
"$py" tools/conformance.py --url tcp:127.0.0.1:5811 --label "gril-sim built-in stack" --out "$out/builtin.json"

# ArduCopter SITL on the first instance whose ports bind now (SITL does not reuse a port in
# TIME_WAIT), booting at speedup 1 like a real one.
inst=$("$py" - <<'PY'
import socket
for i in range(7, 50):
    try:
        for port, kind in [(5760 + 10 * i, socket.SOCK_STREAM), (5762 + 10 * i, socket.SOCK_STREAM),
                           (5763 + 10 * i, socket.SOCK_STREAM), (9002 + 10 * i, socket.SOCK_DGRAM), (9003 + 10 * i, socket.SOCK_DGRAM)]:
            s = socket.socket(socket.AF_INET, kind)
            s.bind(("127.0.0.1", port))
            s.close()
        print(i)
        break
    except OSError:
        continue
PY
)
mav=$((5760 + 10 * inst)); fdm=$((9002 + 10 * inst))
work="$out/arducopter"
rm -rf "$work" && mkdir -p "$work"
./target/release/gril-sim json-backend --print-params > "$work/gril.parm"
./target/release/gril-sim json-backend --start eval:2 --fdm "127.0.0.1:$fdm" --camera 127.0.0.1:0 --keep-after-disarm > "$out/ardupilot_backend.log" 2>&1 &
pids+=($!)
(cd "$work" && exec "$sitl/arducopter" --model JSON:127.0.0.1 --speedup 1 --defaults "$sitl/copter.parm,$work/gril.parm" -I"$inst" > arducopter.log 2>&1) &
pids+=($!)
sleep 2
"$py" tools/conformance.py --url "tcp:127.0.0.1:$mav" --label "ArduCopter SITL (JSON backend)" --out "$out/ardupilot.json"
"$py" tools/conformance.py --table "$out/builtin.json" "$out/ardupilot.json" > "$out/conformance.md"
cat "$out/conformance.md"
