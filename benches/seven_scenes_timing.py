#!/usr/bin/env python3
"""Does 7-Scenes' colour move the way its poses say? (evidence for README "Depth from the
built-in flow").

For target/source pairs of redkitchen, the built-in flow (`flowdepth flow`, medium, no
pose prior) is compared with the flow that the ground-truth depth and the recorded poses
induce (depth registered from f = 585 to the colour's f = 525 as MANIFEST.md says). Then
the poses are re-read at shifted times (interpolated between neighbouring frames: target
at t + dt, source at s + ds, dt and ds in frames, on a grid) and the shift that brings the
induced flow closest to the image's flow is reported. Large improvements at shifts of a
frame or more mean the colour frames were not taken at the poses' times: no flow can
agree with the recorded geometry there.

    .venv/bin/python benches/seven_scenes_timing.py target/release/flowdepth \
        [--data ../shared/data] [--pairs 250:268,235:252,...]

Without --pairs: the pairs of `flowdepth bench depth` (every 5th frame of 200-299 a target,
sources at T = 0.12 m among all frames).
"""

import argparse
import os
import subprocess
import tempfile

import cv2
import numpy as np

K = np.array([[525.0, 0, 320], [0, 525.0, 240], [0, 0, 1]])
F_DEPTH = 585.0
SHIFTS = np.arange(-2.0, 2.01, 0.5)


def pose(root, i):
    return np.loadtxt(os.path.join(root, f"frame-{i:06d}.pose.txt"))


def pose_at(root, x):
    """c2w at fractional frame x: rotation along the geodesic, translation linear."""
    i = int(np.floor(x))
    a = x - i
    p, q = pose(root, i), pose(root, i + 1) if a > 0 else pose(root, i)
    r, _ = cv2.Rodrigues(p[:3, :3].T @ q[:3, :3])
    ra, _ = cv2.Rodrigues(r * a)
    out = np.eye(4)
    out[:3, :3] = p[:3, :3] @ ra
    out[:3, 3] = p[:3, 3] * (1 - a) + q[:3, 3] * a
    return out


def registered_depth(root, i):
    d = cv2.imread(os.path.join(root, f"frame-{i:06d}.depth.png"), cv2.IMREAD_UNCHANGED).astype(np.float64) / 1000
    d[d >= 65.5] = 0
    h, w = d.shape
    rr, cc = np.nonzero(d > 0)
    z = d[rr, cc]
    x = np.round((cc - 320) / F_DEPTH * 525 + 320).astype(int)
    y = np.round((rr - 240) / F_DEPTH * 525 + 240).astype(int)
    ok = (x >= 0) & (x < w) & (y >= 0) & (y < h)
    order = np.argsort(-z[ok])  # nearest written last
    out = np.zeros_like(d)
    out[y[ok][order], x[ok][order]] = z[ok][order]
    return out


def read_flo(path):
    a = np.fromfile(path, np.float32)
    w, h = a[1:3].view(np.int32)
    return a[3:].reshape(h, w, 2)


def centre(root, i):
    return pose(root, i)[:3, 3]


def bench_pairs(root, frames):
    """Source selection of `bench depth`: per target the nearest frame on each side whose
    centre is more than 0.12 m away."""
    pairs = []
    for t in range(200, 300, 5):
        for step in (-1, 1):
            s = t + step
            while 0 <= s < frames and np.linalg.norm(centre(root, s) - centre(root, t)) <= 0.12:
                s += step
            if 0 <= s < frames:
                pairs.append((t, s))
    return pairs


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("flowdepth")
    ap.add_argument("--data", default="../shared/data")
    ap.add_argument("--pairs", help="comma-separated T:S frame pairs")
    args = ap.parse_args()
    root = os.path.join(args.data, "seven_scenes/redkitchen")
    frames = len([f for f in os.listdir(root) if f.endswith(".pose.txt")])
    pairs = [tuple(map(int, p.split(":"))) for p in args.pairs.split(",")] if args.pairs else bench_pairs(root, frames)
    print("| target | source | median \\|flow - induced\\| at the recorded times | best (dt, ds), frames | at the best shift |")
    print("|---|---|---|---|---|")
    before, after = [], []
    with tempfile.TemporaryDirectory() as tmp:
        for t, s in pairs:
            flo = os.path.join(tmp, f"{t}_{s}.flo")
            img = lambda i: os.path.join(root, f"frame-{i:06d}.color.jpg")  # noqa: E731
            subprocess.run([args.flowdepth, "flow", img(t), img(s), "--out", flo, "--threads", "2"], check=True, capture_output=True)
            flow = read_flo(flo).reshape(-1, 2)
            depth = registered_depth(root, t)
            h, w = depth.shape
            yy, xx = np.mgrid[0:h, 0:w]
            valid = depth.reshape(-1) > 0
            p = np.stack([xx.reshape(-1), yy.reshape(-1), np.ones(h * w)])[:, valid]
            x = np.linalg.inv(K) @ p * depth.reshape(-1)[valid]
            f = flow[valid]

            def disagreement(dt, ds):
                t_ts = np.linalg.inv(pose_at(root, min(max(s + ds, 0), frames - 1))) @ pose_at(root, min(max(t + dt, 0), frames - 1))
                q = K @ (t_ts[:3, :3] @ x + t_ts[:3, 3:4])
                induced = np.stack([q[0] / q[2] - p[0], q[1] / q[2] - p[1]], -1)
                return float(np.median(np.linalg.norm(f - induced, axis=1)))

            recorded = disagreement(0.0, 0.0)
            best = min((disagreement(dt, ds), dt, ds) for dt in SHIFTS for ds in SHIFTS)
            before.append(recorded)
            after.append(best[0])
            print(f"| {t} | {s} | {recorded:.2f} px | ({best[1]:+.1f}, {best[2]:+.1f}) | {best[0]:.2f} px |", flush=True)
    print(f"\nmedian over {len(pairs)} pairs: {np.median(before):.2f} px at the recorded times, {np.median(after):.2f} px at the best shift")


if __name__ == "__main__":
    main()
