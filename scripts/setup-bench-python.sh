#!/usr/bin/env bash
# Creates (or reuses) the virtual environment at .venv that the flow benchmark runs
# OpenCV DIS from, and installs benches/requirements.txt into it from PyPI.
# Usage: scripts/setup-bench-python.sh   (from anywhere; paths are relative to the crate)
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
venv="$root/.venv"
python="${PYTHON:-python3}"
if [ ! -x "$venv/bin/python" ]; then
    "$python" -m venv "$venv"
fi
"$venv/bin/python" -m pip install --disable-pip-version-check -q --upgrade pip
"$venv/bin/python" -m pip install --disable-pip-version-check -q -r "$root/benches/requirements.txt"
"$venv/bin/python" -c 'import cv2; print("opencv", cv2.__version__, "ready in", "'"$venv"'")'
