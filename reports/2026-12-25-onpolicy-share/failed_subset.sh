#!/usr/bin/env bash
# The failed flights of an on-policy set as a dataset of their own (addendum 7): every episode of
# SET whose meta.json outcome is not "reached", hard-linked (no copies) into OUT with the same
# relative paths. No manifest: gril_train then hashes the logs and frame sizes.
#   bash reports/2026-12-25-onpolicy-share/failed_subset.sh SET OUT
set -euo pipefail
set_dir="$(realpath "$1")"; out="$2"
[[ -d "$out" ]] && { echo "$out exists" >&2; exit 1; }
mkdir -p "$out"
n=0
while IFS= read -r meta; do
  ep="$(dirname "$meta")"
  if ! grep -q '"outcome": "reached"' "$meta"; then
    rel="${ep#"$set_dir"/}"
    mkdir -p "$out/$(dirname "$rel")"
    cp -al "$ep" "$out/$rel"
    n=$((n + 1))
  fi
done < <(find "$set_dir" -name meta.json -path '*/fly*/meta.json' | sort)
echo "$n failed episodes of $set_dir -> $out"
