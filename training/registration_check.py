"""Does the 7-Scenes ground truth, registered as MANIFEST.md says, fit the colour images?

7-Scenes does not calibrate its colour camera against its depth camera; flowdepth registers
each depth map to the colour image as if the two cameras shared their centre and axes
(`src/eval/datasets/mod.rs`, `register_depth`). A Kinect's colour camera sits a few
centimetres beside its depth camera. This script measures that without any flowdepth output
and then asks what it costs the evaluation:

1. Edge alignment, a criterion that uses the images and the ground truth only: the mean
   colour-gradient magnitude (grey levels, 3x3 Sobel) at the registered ground truth's depth
   edges (4-neighbours whose ln z differ by more than 0.1). A coordinate search over the
   colour camera's offset b (X_colour = X_depth + b, same axes) on every 4th training frame
   (0, 4, ..., 196) fits b; the score is then printed on other training frames (2, 6, ...,
   198) and on the held-out ones (200, 204, ..., 296). The same search on ICL-NUIM
   (rendered, registered exactly) is the control: its optimum should be b = 0.
2. For each `flowdepth eval` output folder given (`--eval DIR`, a 7-Scenes redkitchen
   run), the mean over its frames of the median-scaled abs_rel of the served depth against
   the ground truth in both registrations (`eval_heldout.metrics`: valid in (1e-3, 10) m, as the benches).

Run: `.venv/bin/python training/registration_check.py [--data ../shared/data] [--eval DIR ...]`
(about 1 min on 2 cores with four eval folders).
"""

import argparse
import glob
import os
import sys

import cv2
import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from eval_heldout import metrics  # noqa: E402

DEPTH_F, COLOUR_F = 585.0, 525.0  # MANIFEST.md: depth camera f, colour images' f (both c = 320, 240)
H, W = 480, 640
ROWS, COLS = np.mgrid[0:H, 0:W].astype(np.float64)


def read_depth(root, i, icl):
    """Depth (m, 0 = none) of frame i."""
    z = cv2.imread(f"{root}/depth/{i:05d}.png" if icl else f"{root}/frame-{i:06d}.depth.png", cv2.IMREAD_UNCHANGED).astype(np.float64)
    z[z == 65535] = 0
    return z / 1000.0


def read_frame(root, i, icl):
    """Colour-gradient magnitude (grey levels, 3x3 Sobel) and depth of frame i."""
    grey = cv2.imread(f"{root}/image/{i:05d}.jpg" if icl else f"{root}/frame-{i:06d}.color.jpg", cv2.IMREAD_COLOR).astype(np.float64).mean(axis=2)
    gm = np.hypot(cv2.Sobel(grey, cv2.CV_64F, 1, 0, ksize=3), cv2.Sobel(grey, cv2.CV_64F, 0, 1, ksize=3))
    return gm, read_depth(root, i, icl)


def register(z, b, f_from, c_from, f_to=COLOUR_F, c_to=(320.0, 240.0)):
    """Depth map z of a camera (f_from, c_from) seen from a camera b away (same axes, f_to,
    c_to): each pixel's point X + b is projected and the nearest depth kept."""
    d = z.ravel()
    m = d > 0
    x = np.stack([(COLS.ravel() - c_from[0]) / f_from * d, (ROWS.ravel() - c_from[1]) / f_from * d, d], 1)[m] + b
    u = np.round(x[:, 0] / x[:, 2] * f_to + c_to[0]).astype(int)
    v = np.round(x[:, 1] / x[:, 2] * f_to + c_to[1]).astype(int)
    k = (u >= 0) & (u < W) & (v >= 0) & (v < H) & (x[:, 2] > 0)
    out = np.full(H * W, np.inf)
    np.minimum.at(out, v[k] * W + u[k], x[k, 2])
    out[np.isinf(out)] = 0
    return out.reshape(H, W)


def frame_number(path):
    """The frame number of a `flowdepth eval` output file (`<sequence>_<frame>.npy`)."""
    return int(os.path.basename(path).rsplit("_", 1)[-1].split(".")[0])


def depth_edges(z, valid):
    """The depth edges of z: (across_x, across_y), the pairs of horizontal and of vertical
    4-neighbours, both valid, whose ln z differ by more than 0.1."""
    lz = np.log(np.where(valid, z, 1.0))
    across_x = valid[:, 1:] & valid[:, :-1] & (np.abs(lz[:, 1:] - lz[:, :-1]) > 0.1)
    across_y = valid[1:] & valid[:-1] & (np.abs(lz[1:] - lz[:-1]) > 0.1)
    return across_x, across_y


def edge_score(frames, b, camera):
    """Mean colour gradient at the registered depth's edges, averaged over frames."""
    scores = []
    for gm, z in frames:
        r = register(z, b, *camera)
        across_x, across_y = depth_edges(r, r > 0)
        at = np.concatenate([(0.5 * (gm[:, 1:] + gm[:, :-1]))[across_x], (0.5 * (gm[1:] + gm[:-1]))[across_y]])
        scores.append(at.mean())
    return float(np.mean(scores))


def fit_offset(frames, camera):
    """Coordinate search for the b that maximises the edge score (steps 1 cm, halved twice)."""
    b, best = np.zeros(3), edge_score(frames, np.zeros(3), camera)
    step = 0.01
    for _ in range(3):
        for k in range(3):
            improved = True
            while improved:
                improved = False
                for sign in (-1, 1):
                    trial = b.copy()
                    trial[k] += sign * step
                    score = edge_score(frames, trial, camera)
                    if score > best + 1e-3:
                        b, best, improved = trial, score, True
                        break
        step /= 2
    return b, best


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--data", default=os.path.join(os.path.dirname(__file__), "../../shared/data"))
    ap.add_argument("--eval", nargs="*", default=[], help="flowdepth eval output folders of 7-Scenes redkitchen runs")
    args = ap.parse_args()
    kitchen = os.path.join(args.data, "seven_scenes/redkitchen")
    icl = os.path.join(args.data, "icl_nuim_augmented/livingroom1_clean_micro")
    if not os.path.isdir(kitchen) or not os.path.isdir(icl):
        print(f"7-Scenes / ICL-NUIM not found under {args.data}: skipped")
        return
    seven = (DEPTH_F, (320.0, 240.0))
    load = lambda frames: [read_frame(kitchen, i, False) for i in frames]
    fit_frames = load(range(0, 200, 4))
    fitted, _ = fit_offset(fit_frames, seven)
    zero = np.zeros(3)
    print("## Edge alignment of the registered 7-Scenes ground truth (mean colour gradient at its depth edges)\n")
    print(f"Fitted on frames 0, 4, ..., 196: b = ({fitted[0]:+.4f}, {fitted[1]:+.4f}, {fitted[2]:+.4f}) m\n")
    print("| frames | shared centre (MANIFEST.md) | fitted b |\n|---|---|---|")
    # Each table row's frames are loaded when it is printed (the fit's are reused).
    for label, frames in [("0-196, every 4th (fitted on)", lambda: fit_frames), ("2-198, every 4th", lambda: load(range(2, 200, 4))), ("200-296, every 4th (held out)", lambda: load(range(200, 300, 4)))]:
        loaded = frames()
        print(f"| {label} | {edge_score(loaded, zero, seven):.2f} | {edge_score(loaded, fitted, seven):.2f} |")
    icl_frames = [read_frame(icl, i, True) for i in range(0, 150, 4)]
    icl_camera = (COLOUR_F, (319.5, 239.5), COLOUR_F, (319.5, 239.5))
    icl_fit, icl_score = fit_offset(icl_frames, icl_camera)
    print(f"\nControl, ICL-NUIM livingroom1 0-148 every 4th (registered exactly): the same search ends at b = ({icl_fit[0]:+.4f}, {icl_fit[1]:+.4f}, {icl_fit[2]:+.4f}) m, score {icl_score:.2f} (b = 0: {edge_score(icl_frames, zero, icl_camera):.2f})")
    if args.eval:
        print("\n## Median-scaled abs_rel of flowdepth's depth against the two registrations\n")
        print("| eval output | frames | shared centre | fitted b |\n|---|---|---|---|")
    for folder in args.eval:
        rows = []
        for path in sorted(glob.glob(os.path.join(folder, "depth", "*.npy"))):
            z = read_depth(kitchen, frame_number(path), False)
            pred = np.load(path)
            rows.append([metrics(pred, register(z, b, *seven), median_scaling=True)["abs_rel"] for b in (zero, fitted)])
        r = np.mean(rows, axis=0)
        print(f"| {folder} | {len(rows)} | {r[0]:.4f} | {r[1]:.4f} |")


if __name__ == "__main__":
    main()
