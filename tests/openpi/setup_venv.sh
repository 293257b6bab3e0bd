#!/usr/bin/env bash
# Make (once) a throwaway venv with the real openpi-client from PyPI, pinned, for the
# `robofl serve` tests. Usage: setup_venv.sh VENV_DIR
set -euo pipefail
venv="$1"
here="$(cd "$(dirname "$0")" && pwd)"
if [ -x "$venv/bin/python" ] && "$venv/bin/python" -c "import openpi_client" 2>/dev/null; then
    exit 0
fi
rm -rf "$venv"
python3 -m venv "$venv"
"$venv/bin/pip" install --quiet --disable-pip-version-check -r "$here/requirements.txt"
