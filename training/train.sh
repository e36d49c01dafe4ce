#!/usr/bin/env bash
# Produces models/fusion.onnx, models/fusion.json (sidecar), models/fusion_loss.png and
# models/fusion.md (model card) from scratch: the documented command of the model card.
#
#   training/train.sh              # export the data afresh, train, check, evaluate, write the card
#   REUSE_DATA=1 training/train.sh # keep existing exports under $FUSION_DATA
#
# Needs: training/setup.sh (Debian python3-torch etc.; run here, idempotent) and
# scripts/setup (.venv with onnxruntime, the ONNX Runtime library for flowdepth).
# Environment: SEED (1), STEPS (30000), FUSION_DATA (out/fusion-data: generated data and
# run folders, never in the repository), THREADS (2), SOURCES_PER_SIDE (1; for export_data.sh and bench fusion), POSE_SMOOTHING (0; for
# export_data.sh), and which flowdepth makes the data:
# FLOWDEPTH_REV (default HEAD): that commit, extracted with `git archive` (read-only; the
# working tree's uncommitted changes do not leak in) under $FUSION_DATA/src/<commit> and
# built there (release, --locked, CARGO_TARGET_DIR default $FUSION_DATA/target); or
# FLOWDEPTH_BIN: a binary you built yourself (recorded by its sha256).
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$root"
seed="${SEED:-1}"
steps="${STEPS:-30000}"
threads="${THREADS:-2}"
data="${FUSION_DATA:-$root/out/fusion-data}"
training/setup.sh
if ! .venv/bin/python -c 'import onnxruntime, onnx, cv2' 2>/dev/null; then
    echo "train.sh: .venv lacks onnxruntime/onnx/opencv: run scripts/setup first" >&2
    exit 1
fi
# The command as run (recorded in the sidecar's provenance and the model card).
invocation="SEED=$seed STEPS=$steps"
[ -n "${REUSE_DATA:-}" ] && invocation="REUSE_DATA=$REUSE_DATA $invocation"
[ "$threads" != 2 ] && invocation="$invocation THREADS=$threads"
per_side="${SOURCES_PER_SIDE:-1}"
[ "$per_side" != 1 ] && invocation="$invocation SOURCES_PER_SIDE=$per_side"
[ "${POSE_SMOOTHING:-0}" != 0 ] && invocation="$invocation POSE_SMOOTHING=$POSE_SMOOTHING"
[ -n "${FUSION_DATA:-}" ] && invocation="$invocation FUSION_DATA=$FUSION_DATA"
if [ -n "${FLOWDEPTH_BIN:-}" ]; then
    invocation="$invocation FLOWDEPTH_BIN=$FLOWDEPTH_BIN"
else
    invocation="$invocation FLOWDEPTH_REV=${FLOWDEPTH_REV:-HEAD}"
fi
invocation="$invocation training/train.sh"
if [ -z "${FLOWDEPTH_BIN:-}" ]; then
    commit="$(git rev-parse --verify "${FLOWDEPTH_REV:-HEAD}^{commit}")"
    src="$data/src/$commit"
    if [ ! -f "$src/Cargo.toml" ]; then
        rm -rf "$src.tmp"
        mkdir -p "$src.tmp"
        git archive "$commit" | tar -x -C "$src.tmp"
        mv "$src.tmp" "$src"
    fi
    target="${CARGO_TARGET_DIR:-$data/target}"
    (cd "$src" && CARGO_TARGET_DIR="$target" cargo build --release --locked --quiet)
    FLOWDEPTH_BIN="$target/release/flowdepth"
    export FLOWDEPTH_COMMIT="$commit"
fi
export FLOWDEPTH_BIN
run="$data/runs/seed$seed"
mkdir -p "$run"
if [ -z "${REUSE_DATA:-}" ] || [ ! -f "$data/train/index.json" ] || [ ! -f "$data/heldout/index.json" ]; then
    rm -rf "$data/train" "$data/heldout"
    SEED="$seed" THREADS="$threads" training/export_data.sh train "$data/train"
    SEED="$seed" THREADS="$threads" training/export_data.sh heldout "$data/heldout"
fi
# One BLAS thread: torch's own 2 threads do the parallel work (OpenBLAS's pool on top of
# them only oversubscribes the 2 cores).
OPENBLAS_NUM_THREADS=1 OMP_NUM_THREADS="$threads" /usr/bin/python3 training/train_fusion.py \
    --data "$data/train" --out models --run "$run" --steps "$steps" --seed "$seed" --threads "$threads" \
    --data-command "SEED=$seed training/export_data.sh train (flowdepth export-fusion-data, SYNTHETIC=${SYNTHETIC:-600}, DRAWS=${DRAWS:-2}, AT_MAX=${AT_MAX:-0}, SOURCES_PER_SIDE=${SOURCES_PER_SIDE:-1}, POSE_SMOOTHING=${POSE_SMOOTHING:-0})" \
    --train-command "$invocation"
.venv/bin/python training/check_onnx.py models/fusion.onnx --reference "$run/reference.npz" --latency --threads "$threads" --json "$run/check.json"
.venv/bin/python training/probe_rust.py "$FLOWDEPTH_BIN" --model models/fusion.onnx | tee "$run/probe.json"
.venv/bin/python training/eval_heldout.py --model models/fusion.onnx --data "$data/heldout" --threads "$threads" --json "$run/heldout.json" >/dev/null
# The benchmarks of the card: the ablation on the held-out frames (needs ../shared/data) and
# the end-to-end latency, with this model, run by the same flowdepth binary.
bench_args=()
if [ -d "${FLOWDEPTH_DATA:-../shared/data}/seven_scenes/redkitchen" ]; then
    { echo "\$ flowdepth --threads $threads bench fusion --step 4 --sources-per-side $per_side --fusion onnx --fusion-model models/fusion.onnx"
      "$FLOWDEPTH_BIN" --threads "$threads" bench fusion --step 4 --sources-per-side "$per_side" --fusion onnx --fusion-model models/fusion.onnx; } >"$run/bench_fusion.txt"
    bench_args+=(--bench-fusion "$run/bench_fusion.txt")
fi
{ echo "\$ flowdepth --threads $threads bench pipeline --fusion-model models/fusion.onnx   # load average $(cut -d' ' -f1-3 /proc/loadavg)"
  "$FLOWDEPTH_BIN" --threads "$threads" bench pipeline --fusion-model models/fusion.onnx; } >"$run/bench_pipeline.txt"
bench_args+=(--bench-pipeline "$run/bench_pipeline.txt")
/usr/bin/python3 training/write_card.py --model models/fusion.onnx --run "$run" --out models/fusion.md "${bench_args[@]}"
echo "train.sh: wrote models/fusion.onnx, fusion.json, fusion_loss.png, fusion.md (run folder $run)"
