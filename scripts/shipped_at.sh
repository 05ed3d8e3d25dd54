#!/usr/bin/env bash
# The GRIL that was shipped at git revision REV, taken from git into DIR (gril_int8.onnx and
# gril_fp32.onnx, kept when already there), its int8 file checked against SHA256; prints the int8
# path. For report scripts that fly or fine-tune a model shipped before, so that they re-run the
# same after the shipped model changes.
#   m="$(bash scripts/shipped_at.sh REV DIR SHA256)"
set -euo pipefail
rev="${1:?REV}" dir="${2:?DIR}" want="${3:?SHA256}"
cd "$(dirname "${BASH_SOURCE[0]}")/.."
mkdir -p "$dir"
for f in gril_int8.onnx gril_fp32.onnx; do
  [[ -f "$dir/$f" ]] || git show "$rev:models/$f" > "$dir/$f"
done
echo "$want  $dir/gril_int8.onnx" | sha256sum -c --quiet - >&2
echo "$dir/gril_int8.onnx"
