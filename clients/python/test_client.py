"""The Python client against a running `flowdepth serve` (see test_client.sh): gRPC and
REST give the same depth bit for bit, errors name their field, Track answers every frame.

Usage: python test_client.py REST_URL GRPC_HOST:PORT
"""

import os
import sys

import numpy as np

from flowdepth_client import ApiError, Frame, GrpcClient, RestClient

ROOT = os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "..")
ICL = os.path.join(ROOT, "tests", "data", "icl_nuim_augmented", "livingroom1_clean_micro")
K = (525.0, 525.0, 319.5, 239.5)


def icl_frames(indices):
    values = np.array(open(os.path.join(ICL, "trajectory_open3d_estimated.log")).read().split(), dtype=float).reshape(-1, 19)
    frames = []
    for i in indices:
        with open(os.path.join(ICL, "image", f"{i:05d}.jpg"), "rb") as f:
            frames.append(Frame(f"{i:05d}", f.read(), K, values[i, 3:].reshape(4, 4)))
    return frames


def main():
    rest_url, grpc_target = sys.argv[1], sys.argv[2]
    rest, grpc_client = RestClient(rest_url), GrpcClient(grpc_target)
    passed = failed = 0

    def check(name, ok, detail=""):
        nonlocal passed, failed
        print(("ok   " if ok else "FAIL ") + name + (f" ({detail})" if detail and not ok else ""))
        passed, failed = passed + bool(ok), failed + (not ok)

    info = grpc_client.info()
    check("gRPC Info", info.version == rest.info()["version"] and info.limits.max_frames > 0)

    frames = icl_frames([0, 6, 12])
    g = grpc_client.estimate(frames, targets=[1], refine=False)
    r = rest.estimate(frames, targets=[1], refine=False)
    m = rest.estimate_multipart(frames, targets=[1], refine=False)
    name, depth, conf, sources = g[0]
    check("one target with two sources", len(g) == 1 and name == "00006" and sources == ["00000", "00012"], f"{name} {sources}")
    check("depth covers the image", depth.shape == (480, 640) and (depth > 0).mean() > 0.5, f"coverage {(depth > 0).mean():.2f}")
    check("REST depth == gRPC depth (bits)", np.array_equal(r[0][1].view(np.uint32), depth.view(np.uint32)))
    check("REST confidence == gRPC confidence (bits)", np.array_equal(r[0][2].view(np.uint32), conf.view(np.uint32)))
    check("multipart == JSON", np.array_equal(m[0][1].view(np.uint32), depth.view(np.uint32)))
    png = rest.depth_png16(frames, 1, refine=False)
    check("bare PNG16 file", png[1:4] == b"PNG")
    # Plausible indoor depth: the living room is within 0.3-10 m.
    valid = depth[depth > 0]
    check("depth is plausible", 0.3 < float(np.median(valid)) < 10.0, f"median {np.median(valid)}")

    bad = [Frame(f.name, f.image, f.intrinsics, f.c2w.copy()) for f in frames]
    bad[2].c2w[0, 1] = 0.5
    for label, client, code in (("gRPC", grpc_client, "INVALID_ARGUMENT"), ("REST", rest, 400)):
        try:
            client.estimate(bad, targets=[1])
            check(f"{label} rejects a non-orthonormal rotation", False, "no error")
        except ApiError as e:
            check(f"{label} rejects a non-orthonormal rotation", e.code == code and "frames[2].pose: rotation is not orthonormal" in e.message, str(e))

    results = list(grpc_client.track(icl_frames(range(0, 12, 2)), refine=False))
    check("Track answers every frame in order", [s for s, *_ in results] == list(range(6)), str([s for s, *_ in results]))
    check("Track skips frames without a source, then gives depth",
          results[0][3] is not None and any(d is not None for _, _, d, _ in results), str([(s, d is not None) for s, _, d, _ in results]))

    print(f"{passed} passed, {failed} failed")
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
