"""Choosing between training runs: every model fuses the validation samples of a training
export (splits.is_validation: 7-Scenes redkitchen 180-199 and ICL-NUIM 130-149; never
trained on, and not the held-out frames) exactly as flowdepth does (contract.fuse, flip
average on unless --no-flip), scored against the full-resolution ground truth as
eval_heldout.py scores (indoor range, metric and median-scaled). Per model and sequence:
mean abs_rel, the mean ln ratio of fused to true depth (median per image: the global scale
bias), how much of the proposals' scale the fused depth keeps (the slope of the fused
depth's ln bias on that of the proposals' confident pixels, across images: 1 = the
proposals set the scale, 0 = the network sets it from the image alone; with the
proposals' ln-bias spread beside it), the mean ln(baseline / exact baseline) of the
sources the pipeline chose (from the export's meta.json: how much longer the perturbed poses
make the chosen baselines look), and the mean abs_rel by decile of the fused confidence with
its count of inversions. The held-out frames only report; this table decides.

    .venv/bin/python training/compare_validation.py --data out/fusion-data/train models/fusion.onnx OTHER.onnx
"""

import argparse
import json
import math
import os
import sys

import numpy as np
import onnxruntime as ort

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, HERE)
import contract as C  # noqa: E402
from eval_heldout import MAX_DEPTH, MIN_DEPTH, confidence_deciles, confidence_errors, metrics, read_sample  # noqa: E402
from splits import is_validation  # noqa: E402
from write_card import inversions  # noqa: E402


def confident_log_bias(slots, gt, m):
    """The median ln(d / d_gt) of the slots' pixels with confidence >= 0.5 and ground truth
    (pooled: an export's flow proposals are already brought to one scale); None without
    such pixels."""
    logs = [np.log(d[k] / gt[k]) for d, c in slots if (k := m & (d > 0) & (c >= 0.5)).any()]
    return float(np.median(np.concatenate(logs))) if logs else None


def scale_kept(proposal_bias, bias):
    """Least-squares slope of the fused ln bias on the proposals' over the images that have
    both ("-" with fewer than 3 or no spread)."""
    pairs = np.array([(p, b) for p, b in zip(proposal_bias, bias) if p is not None])
    if len(pairs) < 3 or np.ptp(pairs[:, 0]) == 0:
        return "-"
    return f"{np.polyfit(pairs[:, 0], pairs[:, 1], 1)[0]:.2f}"


def chosen_baseline_excess(data, entry):
    """ln(baseline_m / baseline_exact_m) of each source of a sample whose meta.json has both."""
    meta = json.load(open(os.path.join(data, entry["id"], "meta.json")))
    sources = meta.get("sources")
    return [math.log(s["baseline_m"] / s["baseline_exact_m"]) for s in sources if s.get("baseline_exact_m")] if isinstance(sources, list) else []


def spread(values):
    """Mean and standard deviation of the values that are not None."""
    values = [v for v in values if v is not None]
    return f"{np.mean(values):+.3f}, {np.std(values):.3f}" if values else "-"


def main():
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--data", required=True, help="a training export (export_data.sh train)")
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--no-flip", action="store_true", help="one network run per image (flowdepth --fusion-flip-average false)")
    p.add_argument("--sequence", action="append", help="an export source to score, one row each (repeatable; default seven_scenes and icl_nuim)")
    p.add_argument("--all", action="store_true", help="every sample of those sources, not only validation (the CI smoke test)")
    p.add_argument("models", nargs="+")
    args = p.parse_args()
    sequences = args.sequence or ["seven_scenes", "icl_nuim"]
    index = json.load(open(os.path.join(args.data, "index.json")))
    samples = [e for e in index["samples"] if e["source"] in sequences and (args.all or is_validation(e))]
    print("| model | sequence | images | abs_rel | abs_rel (median-scaled) | mean ln bias | proposals' scale kept | proposals' ln bias, std | chosen baselines, ln(seen / exact) | decile inversions | abs_rel by confidence decile (low to high) |")
    print("|---|---|---|---|---|---|---|---|---|---|---|")
    for model in args.models:
        config = json.load(open(os.path.splitext(model)[0] + ".json"))
        sess = C.session(ort, model, args.threads)
        for sequence in sequences:
            scores, bias, proposal_bias, baseline_excess, conf_err = {"metric": [], "median": []}, [], [], [], []
            for e in (e for e in samples if e["source"] == sequence):
                rgb, gt, slots = read_sample(args.data, e)
                depth, conf = C.fuse(sess, config, rgb, slots, flip_average=not args.no_flip)
                m = (gt > MIN_DEPTH) & (gt < MAX_DEPTH)
                if not m.any():
                    continue
                for scaling in scores:
                    scores[scaling].append(metrics(depth, gt, scaling == "median")["abs_rel"])
                bias.append(float(np.median(np.log(depth[m] / gt[m]))))
                proposal_bias.append(confident_log_bias(slots, gt, m))
                baseline_excess += chosen_baseline_excess(args.data, e)
                conf_err.append(confidence_errors(depth, conf, gt))
            if not bias:
                continue
            deciles = confidence_deciles(conf_err)
            print(f"| {model} | {sequence} | {len(bias)} | {np.mean(scores['metric']):.4f} | {np.mean(scores['median']):.4f} | "
                  f"{np.mean(bias):+.4f} | {scale_kept(proposal_bias, bias)} | {spread(proposal_bias)} | "
                  f"{f'{np.mean(baseline_excess):+.3f}' if baseline_excess else '-'} | "
                  f"{inversions(deciles)} | {' '.join(f'{d:.3f}' for d in deciles)} |", flush=True)


if __name__ == "__main__":
    main()
