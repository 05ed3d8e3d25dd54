#!/usr/bin/env bash
# Addendum 2 (RULE.md): the shipped GRIL flown with its turn memory starting at +1 or -1 on
# engage, on the 240 judging flights.
#   bash reports/2026-12-25-conservative-labels/run_tm.sh PILOT [RUNS_DIR]
# PILOT: a gril-pilot built from this commit with `TurnMemory::reset` reading GRIL_TM_INIT
# (src/policy/context.rs: `self.sign = std::env::var("GRIL_TM_INIT").ok().and_then(|v|
# v.parse().ok()).unwrap_or(0.0);`), in its own target dir. Then summary.py RUNS_DIR.
set -euo pipefail
here="$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)"
root="$(cd "$here/../.." && pwd)"
cd "$root"
pilot="$(realpath "${1:?PILOT}")"
runs="$(realpath -m "${2:-$root/../exp/cons}")"
export RUST_LOG="${RUST_LOG:-warn}"
# The GRIL these flights fly and fine-tune: the one shipped until 2026-12-25 (git 7ce8a91; later
# replaced by this report's calbn), taken from git so that a re-run after the change is the same.
r0="$runs/r0"
m="$(bash scripts/shipped_at.sh 7ce8a91 "$r0" 7befc8776689f45a98aca4fea6eba692e3bf225ebfa1be94692869ae47386c8e)"
sha="$(sha256sum "$m" | cut -d' ' -f1)"
common=(--camera-px 112 --task both --seed 7 --no-gaze-strips --max-time-s 60
        --search-rule turn-memory --jobs 3)
for init in +1 -1; do
  name="tm$init"
  for seed in 9000 9001 9002; do
    o="$runs/judge_${name}_train$seed"
    [[ -f "$o/results.csv" ]] || GRIL_TM_INIT="$init" "$pilot" eval --models "$m" --sha256 "$sha" "${common[@]}" \
        --start-set train --starts 24 --rollouts 1 --heading-seed "$seed" --out "$o" > "$o.log" 2>&1
  done
  o="$runs/judge_${name}_holdout9100"
  [[ -f "$o/results.csv" ]] || GRIL_TM_INIT="$init" "$pilot" eval --models "$m" --sha256 "$sha" "${common[@]}" \
      --start-set holdout --starts 24 --rollouts 2 --heading-seed 9100 --out "$o" > "$o.log" 2>&1
done
python3 "$here/summary.py" "$runs"
