#!/usr/bin/env bash
# Installs what training/ needs, from the Debian archive only (we run as root):
# python3-torch (torch 1.13, CPU-only; brings numpy 1.24), python3-matplotlib (the loss
# curve) and python3-pil (PNG reading). They work with the system interpreter
# /usr/bin/python3 only. Idempotent: apt-get runs only when an import fails.
# The ONNX checks (training/check_onnx.py) run in the project's .venv, whose onnxruntime
# comes from requirements.txt (scripts/setup).
set -euo pipefail
py=/usr/bin/python3
if [ -x "$py" ] && "$py" -c 'import torch, matplotlib, PIL' >/dev/null 2>&1; then
    exit 0
fi
if [ "$(id -u)" != 0 ]; then
    sudo=sudo
else
    sudo=
fi
export DEBIAN_FRONTEND=noninteractive
$sudo apt-get update -q
$sudo apt-get install -y -q --no-install-recommends python3 python3-torch python3-matplotlib python3-pil
"$py" -c 'import torch, matplotlib, PIL; print("training/setup: torch", torch.__version__)'
