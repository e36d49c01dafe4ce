"""Where in a view the median-scaled error sits: depth contrast, tilt and edges.

Reads two `flowdepth eval` output folders of the same frames and protocol: one served by the
network (`--fusion onnx`) and one by `--fusion none` (each pixel's most confident proposal).
For each range of frame numbers given it prints

1. the depth contrast: per image, 1 + the least-squares slope of median(ln d - ln gt) on
   median(ln gt) over 10 quantile bins of ln gt (1: the view's depth range kept; below 1: its
   near parts too far and its far parts too near), for the proposals and for the network on
   the proposals' confident pixels (confidence >= 0.5), the median over the images;
2. the network's bias by image row: the mean over pixels of ln(s d / gt) in six bands of
   rows, top to bottom, s = median(gt) / median(d) of each image (the median scaling);
3. how much of the network's median-scaled abs_rel lies near the ground truth's depth edges
   (4-neighbours whose ln gt differ by more than 0.1), by distance to the nearest one.

Ground truth valid in (1e-3, 10) m, as the benches. Run (about 10 s for 100 frames):
`.venv/bin/python training/shape_check.py --net DIR --proposals DIR --ranges 0-179,180-199,200-299`
"""

import argparse
import glob
import os

import sys

import cv2
import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from eval_heldout import MAX_DEPTH, MIN_DEPTH, scaled  # noqa: E402
from registration_check import depth_edges, frame_number  # noqa: E402

BANDS = 6
EDGE_BINS = [0, 2, 4, 8, 16, np.inf]


def contrast(d, gt):
    lg = np.log(gt)
    edges = np.quantile(lg, np.linspace(0, 1, 11))
    centres, residuals = [], []
    for lo, hi in zip(edges[:-1], edges[1:]):
        b = (lg >= lo) & (lg <= hi)
        centres.append(np.median(lg[b]))
        residuals.append(np.median(np.log(d[b]) - lg[b]))
    return 1.0 + np.polyfit(centres, residuals, 1)[0]


def edge_distance(gt, valid):
    """Distance in pixels to the nearest pixel on either side of a depth edge."""
    dx, dy = depth_edges(gt, valid)
    edge = np.zeros(gt.shape, bool)
    edge[:, 1:] |= dx
    edge[:, :-1] |= dx
    edge[1:] |= dy
    edge[:-1] |= dy
    return cv2.distanceTransform((~edge).astype(np.uint8), cv2.DIST_L2, 5)


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--net", required=True, help="eval output folder served by the network")
    ap.add_argument("--proposals", required=True, help="eval output folder of the same frames with --fusion none")
    ap.add_argument("--ranges", required=True, help="frame ranges A-B (B included), comma-separated")
    args = ap.parse_args()
    ranges = [tuple(int(x) for x in r.split("-")) for r in args.ranges.split(",")]
    per_range = {r: {"images": 0, "contrast": [], "band": np.zeros((2, BANDS)), "edge": np.zeros((2, len(EDGE_BINS) - 1))} for r in ranges}
    for path in sorted(glob.glob(os.path.join(args.net, "gt", "*.npy"))):
        r = next((r for r in ranges if r[0] <= frame_number(path) <= r[1]), None)
        if r is None:
            continue
        name = os.path.basename(path)
        gt = np.load(path)
        net = np.load(os.path.join(args.net, "depth", name))
        prop = np.load(os.path.join(args.proposals, "depth", name))
        conf = np.load(os.path.join(args.proposals, "confidence", name))
        valid = (gt > MIN_DEPTH) & (gt < MAX_DEPTH)
        confident = valid & (prop > 0) & (conf >= 0.5)
        acc = per_range[r]
        acc["images"] += 1
        if confident.sum() >= 1000:
            acc["contrast"].append((contrast(prop[confident], gt[confident]), contrast(net[confident], gt[confident])))
        # The bias before the clip to the valid range, the error as the metrics score it.
        log_ratio = np.log(np.median(gt[valid]) / np.median(net[valid]) * net[valid] / gt[valid])
        g = gt[valid].astype(np.float64)
        rel_err = np.abs(scaled(net[valid].astype(np.float64), g, median_scaling=True) - g) / g
        rows = np.nonzero(valid)[0] * BANDS // gt.shape[0]
        acc["band"] += [np.bincount(rows, log_ratio, BANDS), np.bincount(rows, minlength=BANDS)]
        bins = np.digitize(edge_distance(gt, valid)[valid], EDGE_BINS[1:-1])
        acc["edge"] += [np.bincount(bins, rel_err, len(EDGE_BINS) - 1), np.bincount(bins, minlength=len(EDGE_BINS) - 1)]
    print("| frames | images | depth contrast, proposals | depth contrast, network | network's ln bias by row band, top to bottom | share of pixels / of abs_rel (med.) at edge distance " + ", ".join(f"[{a:g}, {b:g})" for a, b in zip(EDGE_BINS[:-1], EDGE_BINS[1:])) + " px |")
    print("|---|---|---|---|---|---|")
    for r, acc in per_range.items():
        c = np.median(acc["contrast"], axis=0) if acc["contrast"] else (np.nan, np.nan)
        band = acc["band"][0] / np.maximum(acc["band"][1], 1)
        err, count = acc["edge"]
        shares = ", ".join(f"{n / count.sum():.3f} / {e / err.sum():.3f}" for e, n in zip(err, count))
        print(f"| {r[0]}-{r[1]} | {acc['images']} | {c[0]:.3f} | {c[1]:.3f} | " + " ".join(f"{b:+.3f}" for b in band) + f" | {shares} |")


if __name__ == "__main__":
    main()
