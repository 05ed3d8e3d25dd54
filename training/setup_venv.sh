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
if [[ ! -x "$venv/bin/python" ]]; then
    echo "creating $venv"
    "$python" -m venv "$venv"
    "$venv/bin/pip" install --quiet --upgrade pip
fi
echo "installing gril_train and its pinned dependencies (torch is a large download, once)"
"$venv/bin/pip" install -e "$here[dev,campaign]"
echo "$want" > "$stamp"
echo "training venv ready ($venv)"
