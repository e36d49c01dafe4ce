#!/usr/bin/env python3
"""OpenCV DIS optical flow baseline for the flowdepth flow benchmark.

For each pair NAME=TARGET,SOURCE and each DIS preset, computes the flow target -> source
on grey images with cv2.DISOpticalFlow (Kroeger et al., ECCV 2016), writes it to
OUT/NAME.PRESET.flo and the wall times of REPS runs (after WARMUP runs) to
OUT/timings.json: "times_ms" {"NAME": {"PRESET": [milliseconds, ...]}} and their
"median_ms". Accuracy is scored by the Rust side, with the same code as the built-in
flow.
"""

import argparse
import json
import os
import statistics
import struct
import sys
import time

import cv2
import numpy as np

PRESETS = {
    "ultrafast": cv2.DISOPTICAL_FLOW_PRESET_ULTRAFAST,
    "fast": cv2.DISOPTICAL_FLOW_PRESET_FAST,
    "medium": cv2.DISOPTICAL_FLOW_PRESET_MEDIUM,
}


def write_flo(path, flow):
    """Middlebury .flo: tag 202021.25, width, height, then H x W x 2 float32 (u, v)."""
    h, w = flow.shape[:2]
    with open(path, "wb") as f:
        f.write(struct.pack("<fii", 202021.25, w, h))
        f.write(np.ascontiguousarray(flow, dtype="<f4").tobytes())


def read_grey(path):
    img = cv2.imread(path, cv2.IMREAD_GRAYSCALE)
    if img is None:
        sys.exit(f"opencv_dis.py: cannot read image {path}")
    return img


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", required=True, help="folder for the .flo files and timings.json")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--reps", type=int, default=10, help="timed runs per pair and preset")
    ap.add_argument("--warmup", type=int, default=2, help="untimed runs before them")
    ap.add_argument("--presets", default="ultrafast,fast,medium")
    ap.add_argument("pairs", nargs="+", metavar="NAME=TARGET,SOURCE")
    args = ap.parse_args()

    cv2.setNumThreads(args.threads)
    os.makedirs(args.out, exist_ok=True)
    timings, medians = {}, {}
    for spec in args.pairs:
        name, paths = spec.split("=", 1)
        target_path, source_path = paths.split(",", 1)
        target, source = read_grey(target_path), read_grey(source_path)
        timings[name], medians[name] = {}, {}
        for preset in args.presets.split(","):
            dis = cv2.DISOpticalFlow_create(PRESETS[preset])
            flow = None
            for _ in range(args.warmup):
                flow = dis.calc(target, source, None)
            times = []
            for _ in range(args.reps):
                t0 = time.perf_counter()
                flow = dis.calc(target, source, None)
                times.append((time.perf_counter() - t0) * 1e3)
            write_flo(os.path.join(args.out, f"{name}.{preset}.flo"), flow)
            timings[name][preset] = times
            medians[name][preset] = statistics.median(times)
    with open(os.path.join(args.out, "timings.json"), "w") as f:
        json.dump(
            {"threads": args.threads, "reps": args.reps, "opencv": cv2.__version__, "times_ms": timings, "median_ms": medians},
            f,
            indent=1,
        )


if __name__ == "__main__":
    main()
