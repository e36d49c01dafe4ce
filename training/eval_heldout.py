"""Pre-check of a trained fusion model on held-out frames, in Python with ONNX Runtime
(run in .venv): the samples of an export-fusion-data folder made from frames never
trained on (training/export_data.sh heldout: 7-Scenes redkitchen 200-299, every 5th a
target), fused at full resolution exactly as flowdepth does (contract.py, checked against
the Rust code by probe_rust.py), scored with the paper's metrics against the full-resolution
ground truth (indoor: valid GT in (1e-3, 10) m, prediction clipped to that range), metric
and median-scaled. For evaluation only: nothing here feeds back into training.

Rows: best single proposal (its pixels with confidence >= 0.5 only), the network on the
flow proposals, the network with a simulated external proposal (as `flowdepth bench
fusion` makes it: GT x U(0.85, 1.15), 7x7 box blur, 5% noise, 20% cut out, default
confidence 0.5), the network on RGB alone (s = 1, ln s = 0 as in flowdepth); and the network's mean
abs_rel by decile of its fused confidence.

    .venv/bin/python training/eval_heldout.py --model models/fusion.onnx --data out/fusion-data/heldout [--json OUT]
"""

import argparse
import json
import os
import sys

import cv2
import numpy as np
import onnxruntime as ort

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, HERE)
import contract as C  # noqa: E402

MIN_DEPTH, MAX_DEPTH = 1e-3, 10.0


def scaled(p, g, median_scaling):
    """The prediction p of the ground truth g (float64, pixels with both) as the metrics
    score it: multiplied by median(g) / median(p) if median_scaling, clipped to the valid range."""
    if median_scaling:
        p = p * np.median(g) / np.median(p)
    return np.clip(p, MIN_DEPTH, MAX_DEPTH)


def metrics(pred, gt, median_scaling):
    m = (gt > MIN_DEPTH) & (gt < MAX_DEPTH) & (pred > 0)
    if not m.any():
        return None
    g = gt[m].astype(np.float64)
    p = scaled(pred[m].astype(np.float64), g, median_scaling)
    ratio = np.maximum(g / p, p / g)
    return {"abs_rel": float(np.mean(np.abs(p - g) / g)), "sq_rel": float(np.mean((p - g) ** 2 / g)),
            "rmse": float(np.sqrt(np.mean((p - g) ** 2))), "rmse_log": float(np.sqrt(np.mean((np.log(p) - np.log(g)) ** 2))),
            "a1": float(np.mean(ratio < 1.25)), "pixels": int(m.sum())}


def simulated_external(gt, rng):
    """The simulated external proposal of src/bench/fusion.rs (the same recipe; its own
    random numbers)."""
    h, w = gt.shape
    scale = rng.uniform(0.85, 1.15)
    valid = (gt > 0).astype(np.float32)
    k = 7
    num = cv2.boxFilter(gt * valid, -1, (k, k), normalize=False, borderType=cv2.BORDER_CONSTANT)
    den = cv2.boxFilter(valid, -1, (k, k), normalize=False, borderType=cv2.BORDER_CONSTANT)
    out = np.where(gt > 0, scale * num / np.maximum(den, 1e-6), 0).astype(np.float32)
    out *= (1.0 + 0.05 * (rng.random((h, w)) * 2 - 1) * 1.732).astype(np.float32)
    cut = 0
    while cut < w * h // 5:
        rw, rh = int(rng.integers(w // 10, w // 4 + 1)), int(rng.integers(h // 10, h // 4 + 1))
        x0, y0 = int(rng.integers(0, w - min(rw, w - 1))), int(rng.integers(0, h - min(rh, h - 1)))
        block = (slice(y0, min(y0 + rh, h)), slice(x0, min(x0 + rw, w)))
        cut += int(((out[block] > 0) | (gt[block] > 0)).sum())
        out[block] = 0
    return out


def read_sample(root, entry):
    """One sample of an export folder: (rgb H x W x 3 uint8, ground truth, the used slots as
    (depth, confidence) pairs)."""
    sid, h, w = entry["id"], entry["height"], entry["width"]
    rgb = cv2.cvtColor(cv2.imread(os.path.join(root, sid, "rgb.png"), cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)
    gt = np.load(os.path.join(root, sid, "gt.npy"))
    slots = C.read_npy_slots(os.path.join(root, sid, "slots.npy"), h, w)
    return rgb, gt, [(slots[k, 0], slots[k, 1]) for k in range(entry["slots_used"])]


def confidence_errors(depth, conf, gt):
    """The (confidence, abs_rel) pairs of an image's pixels with ground truth in range: N x 2."""
    m = (gt > MIN_DEPTH) & (gt < MAX_DEPTH)
    return np.stack([conf[m], np.abs(depth[m] - gt[m]) / gt[m]], 1)


def confidence_deciles(conf_err, edges=False):
    """Mean abs_rel by decile of confidence (low to high) of the pixels of all images:
    `conf_err`, per image an N x 2 array of (confidence, abs_rel); with `edges` also each
    decile's lowest confidence."""
    ce = np.concatenate(conf_err)
    parts = np.array_split(ce[np.argsort(ce[:, 0], kind="stable")], 10)
    deciles = [float(c[:, 1].mean()) for c in parts]
    return (deciles, [float(c[0, 0]) for c in parts]) if edges else deciles


def mean_rows(rows):
    keys = [k for k in rows[0] if k != "pixels"]
    return {k: float(np.mean([r[k] for r in rows])) for k in keys} | {"images": len(rows)}


def main():
    p = argparse.ArgumentParser()
    p.add_argument("--model", required=True)
    p.add_argument("--data", required=True)
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--seed", type=int, default=11)
    p.add_argument("--json")
    args = p.parse_args()
    config = json.load(open(os.path.splitext(args.model)[0] + ".json"))
    sess = C.session(ort, args.model, args.threads)
    index = json.load(open(os.path.join(args.data, "index.json")))
    rng = np.random.default_rng(args.seed)
    rows = {k: {"metric": [], "median": []} for k in ("best_proposal", "network", "network+external", "network_rgb_only")}
    coverage = []
    conf_err = []

    def fuse(rgb, slots):
        return C.fuse(sess, config, rgb, slots)

    for e in index["samples"]:
        rgb, gt, slots = read_sample(args.data, e)
        best = max(slots, key=lambda s: int((s[1] >= 0.5).sum()))
        best_depth = np.where(best[1] >= 0.5, best[0], 0)
        coverage.append(float(((best_depth > 0) & (gt > 0)).sum() / max(1, (gt > 0).sum())))
        ext = simulated_external(gt, rng)
        preds = {
            "best_proposal": best_depth,
            "network": None,
            # The external takes the last slot (a longest-baseline flow proposal gives way, as
            # train_fusion.make_input does).
            "network+external": fuse(rgb, slots[:C.SLOTS - 1] + [(ext, np.where(ext > 0, C.DEFAULT_EXTERNAL_CONFIDENCE, 0).astype(np.float32))])[0],
            "network_rgb_only": fuse(rgb, [])[0],
        }
        depth, conf = fuse(rgb, slots)
        preds["network"] = depth
        conf_err.append(confidence_errors(depth, conf, gt))
        for k, pred in preds.items():
            for scaling in ("metric", "median"):
                r = metrics(pred, gt, scaling == "median")
                if r is not None:
                    rows[k][scaling].append(r)
    deciles, conf_edges = confidence_deciles(conf_err, edges=True)
    result = {
        "data": os.path.abspath(args.data),
        "model": os.path.abspath(args.model),
        "targets": len(index["samples"]),
        "best_proposal_coverage_median": float(np.median(coverage)),
        "rows": {k: {s: mean_rows(v[s]) for s in v if v[s]} for k, v in rows.items()},
        "confidence_deciles_abs_rel": deciles,
        "confidence_decile_lower_edges": conf_edges,
        "deciles_monotonic": bool(all(a >= b for a, b in zip(deciles, deciles[1:]))),
    }
    print(json.dumps(result, indent=1))
    if args.json:
        with open(args.json, "w") as fh:
            json.dump(result, fh, indent=1)


if __name__ == "__main__":
    main()
