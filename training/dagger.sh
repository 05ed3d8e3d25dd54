#!/usr/bin/env bash
# The on-policy (DAgger) loop for one method, resumable:
#   training/dagger.sh DEMOS_DIR LOOP_DIR [--method gril] [--rounds 3] [more gril_train dagger options]
# Builds the pilot, then per round: the previous model flies the 24 training starts in lockstep
# SITL (gril-pilot eval --start-set train --collect: the shadow expert labels every frame), more
# mixed flights, then fine-tuning on the demonstrations + all on-policy data, export, int8.
# LOOP_DIR/dagger.csv (and .png) holds every round's model, data and training-start success.
set -euo pipefail
here="$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)"
if [[ $# -lt 2 ]]; then
    echo "usage: $0 DEMOS_DIR LOOP_DIR [gril_train dagger options]" >&2
    exit 2
fi
demos="$1"
out="$2"
shift 2
"$here/setup_venv.sh"
(cd "$here/.." && cargo build --release --workspace --bins)
export RUST_LOG="${RUST_LOG:-warn}"
exec "$here/.venv/bin/python" -m gril_train dagger --demos "$demos" --out "$out" "$@"
