#!/usr/bin/env bash
# Exports the fusion network's training data (and, with `heldout`, the held-out
# evaluation set) with flowdepth itself, so that the network learns the errors of real
# proposals (built-in flow, pose refinement from perturbed poses, flow-to-depth).
#
#   training/export_data.sh train   [OUT]  # default OUT out/fusion-data/train
#   training/export_data.sh heldout [OUT]  # default OUT out/fusion-data/heldout
#
# Training frames: 7-Scenes redkitchen 0-199 and ICL-NUIM livingroom1 0-149 only (sources
# are chosen among the exported range's frames, so no held-out frame is ever read), plus
# procedural synthetic streets and rooms. Held out (evaluation only, never trained on):
# 7-Scenes 200-299. The output is generated data: keep it out of the repository
# (7-Scenes is licensed for non-commercial research use only).
# Every real target is exported DRAWS times, each with its own draw of the pose noise;
# the magnitudes are uniform up to 1 deg / 5 cm (AT_MAX: the share of targets whose
# sources all move by exactly that, the benches' protocol; 0.5 was tried and made the
# network's metric scale worse, README "Fusion"); the refinement uses a 1 deg rotation prior (the noise's rotation bound; see README
# "Pose refinement with a rotation prior"), as `bench fusion` does.
# SOURCES_PER_SIDE: the pipeline's `sources_per_side` (2: the second source on a side is
# the nearest frame past the first beyond 2 T, filling up to 4 flow slots).
# POSE_SMOOTHING: the pipeline's `pose_smoothing` (half-width in frames of the poses'
# temporal smoothing, README "Smoothed camera poses"; 0: the poses as given).
# Environment: FLOWDEPTH_BIN (default: target/release/flowdepth), DATA (default
# FLOWDEPTH_DATA, else ../shared/data),
# SEED (1), SYNTHETIC (600 samples), DRAWS (2), AT_MAX (0), SOURCES_PER_SIDE (1), POSE_SMOOTHING (0),
# THREADS (2).
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$root"
bin="${FLOWDEPTH_BIN:-${CARGO_TARGET_DIR:-$root/target}/release/flowdepth}"
data="${DATA:-${FLOWDEPTH_DATA:-../shared/data}}"
seed="${SEED:-1}"
threads="${THREADS:-2}"
which="${1:-train}"
draws="${DRAWS:-2}"
at_max="${AT_MAX:-0}"
per_side="${SOURCES_PER_SIDE:-1}"
smoothing="${POSE_SMOOTHING:-0}"
repeat() { for _ in $(seq "$draws"); do printf -- '--source\n%s\n' "$@"; done; }
case "$which" in
    train)
        out="${2:-$root/out/fusion-data/train}"
        mapfile -t real < <(repeat "seven_scenes:$data/seven_scenes/redkitchen:0..200" \
            "icl_nuim:$data/icl_nuim_augmented/livingroom1_clean_micro:0..150")
        "$bin" export-fusion-data --out "$out" "${real[@]}" --source "synthetic:${SYNTHETIC:-600}" \
            --pose-noise 1,0.05 --pose-noise-at-max "$at_max" --rotation-prior-deg 1 --sources-per-side "$per_side" \
            --pose-smoothing "$smoothing" --seed "$seed" --threads "$threads"
        ;;
    heldout)
        out="${2:-$root/out/fusion-data/heldout}"
        "$bin" export-fusion-data --out "$out" \
            --source "seven_scenes:$data/seven_scenes/redkitchen:200..300:5" \
            --pose-noise 1,0.05 --rotation-prior-deg 1 --sources-per-side "$per_side" \
            --pose-smoothing "$smoothing" --seed "$((seed + 100))" --threads "$threads"
        ;;
    *)
        echo "usage: $0 train|heldout [OUT]" >&2
        exit 2
        ;;
esac
# Provenance of the export: the binary and the source tree it was built from (the commit,
# whether the tree differed from it, and a fingerprint of the working tree's src/).
/usr/bin/env python3 - "$out" "$bin" "$which" "$seed" "${SYNTHETIC:-600}" "$draws" "$at_max" "$per_side" "$smoothing" <<'PY'
import datetime, hashlib, json, os, subprocess, sys
out, binary, which, seed, synthetic, draws, at_max, per_side, smoothing = sys.argv[1:]
def git(*a):
    try:
        return subprocess.run(["git", *a], capture_output=True, text=True, check=True).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return None
def sha(path):
    h = hashlib.sha256()
    with open(path, "rb") as f:
        h.update(f.read())
    return h.hexdigest()
tree = hashlib.sha256()
for d, _, files in [] if os.environ.get("FLOWDEPTH_COMMIT") else sorted(os.walk("src")):
    for name in sorted(files):
        path = os.path.join(d, name)
        tree.update(path.encode() + b"\0" + open(path, "rb").read())
status = git("status", "--porcelain")
index = json.load(open(os.path.join(out, "index.json")))
counts = {}
for s in index["samples"]:
    counts[s["source"]] = counts.get(s["source"], 0) + 1
info = {"which": which, "seed": int(seed), "synthetic": int(synthetic) if which == "train" else 0,
        "draws": int(draws) if which == "train" else 1,
        "pose_noise_at_max": float(at_max) if which == "train" else 0.0, "sources_per_side": int(per_side),
        "pose_smoothing": int(smoothing),
        "samples": counts, "binary": os.path.abspath(binary), "binary_sha256": sha(binary),
        "binary_mtime": datetime.datetime.fromtimestamp(os.path.getmtime(binary)).isoformat(timespec="seconds"),
        "built_from_commit": os.environ.get("FLOWDEPTH_COMMIT"),
        "note": "built_from_commit: the binary was built from that commit's `git archive` (clean); without it, from the working tree described by git_*",
        "git_commit": git("rev-parse", "HEAD"), "git_dirty": bool(status),
        "git_status": status.splitlines() if status else [], "src_tree_sha256": None if os.environ.get("FLOWDEPTH_COMMIT") else tree.hexdigest(),
        "exported": datetime.datetime.now().isoformat(timespec="seconds")}
json.dump(info, open(os.path.join(out, "export.json"), "w"), indent=1)
PY
