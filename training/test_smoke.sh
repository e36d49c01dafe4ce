#!/usr/bin/env bash
# CI smoke test of training/ (well under 2 minutes): exports a few synthetic samples with
# the given flowdepth binary, trains a few steps, exports ONNX, checks that the model loads
# in ONNX Runtime with dynamic H/W and matches torch, that the sidecar is what
# FusionModelConfig accepts, that contract.py and write_card.py agree with their hand
# examples, that flowdepth runs the smoke model (and a probe model) exactly as contract.py
# does, that compare_validation.py and shape_check.py agree with their hand examples, that compare_validation.py scores it, and that write_card.py writes its card.
#
#   training/test_smoke.sh BIN        # BIN: a flowdepth binary, debug or release
#   FLOWDEPTH_BIN=BIN training/test_smoke.sh
#
# Needs training/setup.sh (run here; idempotent) and scripts/setup's .venv.
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$root"
bin="${1:-${FLOWDEPTH_BIN:-}}"
if [ -z "$bin" ] || [ ! -x "$bin" ]; then
    echo "usage: $0 FLOWDEPTH_BINARY (or FLOWDEPTH_BIN=...)" >&2
    exit 2
fi
bin="$(cd "$(dirname "$bin")" && pwd)/$(basename "$bin")"
training/setup.sh
tmp="$(mktemp -d)"
trap 'rm -rf "$tmp"' EXIT
start=$SECONDS
/usr/bin/python3 training/test_contract.py >/dev/null
/usr/bin/python3 training/test_write_card.py >/dev/null
.venv/bin/python training/test_contract.py >/dev/null
.venv/bin/python training/test_compare_validation.py >/dev/null
.venv/bin/python training/test_shape_check.py >/dev/null
"$bin" export-fusion-data --out "$tmp/data" --source synthetic:4 --seed 3 --threads 2 >/dev/null
OPENBLAS_NUM_THREADS=1 /usr/bin/python3 training/train_fusion.py --data "$tmp/data" --out "$tmp/models" \
    --run "$tmp/run" --steps 3 --seed 1 --threads 2 --smoke >"$tmp/train.log" 2>&1 || { cat "$tmp/train.log"; exit 1; }
for f in fusion.onnx fusion.json fusion_loss.png; do
    [ -s "$tmp/models/$f" ] || { echo "test_smoke: no $f" >&2; exit 1; }
done
.venv/bin/python training/check_onnx.py "$tmp/models/fusion.onnx" --reference "$tmp/run/reference.npz" >/dev/null
.venv/bin/python training/probe_rust.py "$bin" --model "$tmp/models/fusion.onnx" >/dev/null
.venv/bin/python training/compare_validation.py --data "$tmp/data" --sequence synthetic --all "$tmp/models/fusion.onnx" \
    | grep -q '| synthetic | 4 |' || { echo "test_smoke: compare_validation.py scored no sample" >&2; exit 1; }
/usr/bin/python3 training/write_card.py --model "$tmp/models/fusion.onnx" --run "$tmp/run" --out "$tmp/fusion.md"
grep -q '^## Input contract' "$tmp/fusion.md" || { echo "test_smoke: write_card.py wrote no card" >&2; exit 1; }
echo "training smoke test passed in $((SECONDS - start)) s"
