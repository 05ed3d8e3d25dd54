#!/usr/bin/env bash
# Create training/.venv and install gril_train (editable, with the dev and campaign extras) into it.
# Idempotent: does nothing when the venv exists and pyproject.toml is unchanged since the last
# install (sha256 stamp in training/.venv/.gril_deps.sha256). Never deletes an existing venv.
set -euo pipefail
here="$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)"
venv="$here/.venv"
stamp="$venv/.gril_deps.sha256"
want="$(sha256sum "$here/pyproject.toml" | cut -d' ' -f1)"
python="${PYTHON:-python3}"

if [[ -x "$venv/bin/python" && -f "$stamp" && "$(cat "$stamp")" == "$want" ]]; then
    echo "training venv up to date ($venv)"
    exit 0
fi
# PyPI's torch is the CUDA build: the installed venv is about 6 GB, and pip needs room for the
# wheels it unpacks beside it. Say so before starting rather than failing half-way with ENOSPC.
need_kib=$((9 * 1024 * 1024))
free_kib="$(df -Pk "$here" | awk 'NR == 2 { print $4 }')"
if [[ -n "$free_kib" ]] && (( free_kib < need_kib )); then
    echo "setup_venv.sh: the training venv needs about 9 GB free on the disk holding $here;" \
         "$((free_kib / 1024)) MB are free. Free some space (target/, training/cache/) and rerun." >&2
    exit 1
fi
if [[ ! -x "$venv/bin/python" ]]; then
    echo "creating $venv"
    "$python" -m venv "$venv"
    "$venv/bin/pip" install --quiet --no-cache-dir --upgrade pip
fi
echo "installing gril_train and its pinned dependencies (torch is a large download, once)"
# --no-cache-dir: a second copy of the wheels in ~/.cache/pip would double the disk it takes.
"$venv/bin/pip" install --no-cache-dir -e "$here[dev,campaign]"
echo "$want" > "$stamp"
echo "training venv ready ($venv)"
