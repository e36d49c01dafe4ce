"""Checks a trained fusion model and its sidecar the way flowdepth will use them, in ONNX
Runtime (run in .venv: numpy, onnx, onnxruntime):

- the sidecar matches `FusionModelConfig` of src/fusion/onnx.rs (exactly its keys:
  serde's deny_unknown_fields; slots 4, downsample 1..8, pad_multiple >= 1, tau > 0);
- the model has opset >= 17, exactly the sidecar's inputs (rgb, proposals and, in newer
  models, log_s 1 x 1) and its two outputs, dynamic H and W, and runs at several padded sizes with 1 x 1 x H x W outputs;
- with --reference RUN/reference.npz: its outputs equal torch's (max abs difference);
- with --latency: the median time of one run at 240x320 and at 192x624 (= 188x621, half of
  376x1241, padded to 16) on --threads intra-op threads.

    .venv/bin/python training/check_onnx.py models/fusion.onnx [--reference R] [--latency] [--json OUT]
"""

import argparse
import json
import os
import sys
import time

import numpy as np
import onnx
import onnxruntime as ort

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import contract as C  # noqa: E402

CONFIG_KEYS = {"slots", "downsample", "pad_multiple", "confidence_tau", "inputs", "outputs"}
OPTIONAL_KEYS = {"provenance"}


def fail(message):
    sys.exit(f"check_onnx: {message}")


def check_sidecar(path):
    config = json.load(open(path))
    keys = set(config)
    if not CONFIG_KEYS <= keys or keys - CONFIG_KEYS - OPTIONAL_KEYS:
        fail(f"{path}: keys {sorted(keys)}; FusionModelConfig takes exactly {sorted(CONFIG_KEYS)} + provenance")
    if set(config["inputs"]) not in ({"rgb", "proposals"}, {"rgb", "proposals", "log_s"}) or set(config["outputs"]) != {"log_depth", "log_scale"}:
        fail(f"{path}: inputs must be {{rgb, proposals}} or {{rgb, proposals, log_s}}, outputs {{log_depth, log_scale}}")
    if not all(isinstance(v, str) for v in list(config["inputs"].values()) + list(config["outputs"].values())):
        fail(f"{path}: tensor names must be strings")
    if config["slots"] != 4 or not (isinstance(config["downsample"], int) and 1 <= config["downsample"] <= 8):
        fail(f"{path}: slots must be 4 and downsample 1..=8")
    if not (isinstance(config["pad_multiple"], int) and config["pad_multiple"] >= 1) or not config["confidence_tau"] > 0:
        fail(f"{path}: pad_multiple >= 1 and confidence_tau > 0")
    return config


def main():
    p = argparse.ArgumentParser()
    p.add_argument("model")
    p.add_argument("--reference")
    p.add_argument("--latency", action="store_true")
    p.add_argument("--runs", type=int, default=30)
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--json", help="write the results here")
    args = p.parse_args()
    sidecar = os.path.splitext(args.model)[0] + ".json"
    config = check_sidecar(sidecar)
    proto = onnx.load(args.model)
    onnx.checker.check_model(proto)
    opset = max(o.version for o in proto.opset_import if o.domain in ("", "ai.onnx"))
    if opset < 17:
        fail(f"opset {opset} < 17")
    sess = C.session(ort, args.model, args.threads)
    names_in = [i.name for i in sess.get_inputs()]
    names_out = [o.name for o in sess.get_outputs()]
    if sorted(names_in) != sorted(config["inputs"].values()):
        fail(f"inputs {names_in} != sidecar {config['inputs']}")
    if not set(config["outputs"].values()) <= set(names_out):
        fail(f"outputs {names_out} lack the sidecar's {config['outputs']}")
    log_s_name = config["inputs"].get("log_s")
    for i in sess.get_inputs():
        if i.name == log_s_name:
            if list(i.shape) != [1, 1]:
                fail(f"input {i.name} has shape {i.shape}: log_s must be 1 x 1")
        elif len(i.shape) != 4 or isinstance(i.shape[2], int) or isinstance(i.shape[3], int):
            fail(f"input {i.name} has shape {i.shape}: H and W must be dynamic")
    pm = config["pad_multiple"]
    rgb_name, prop_name = config["inputs"]["rgb"], config["inputs"]["proposals"]
    out_names = [config["outputs"]["log_depth"], config["outputs"]["log_scale"]]
    rng = np.random.default_rng(0)
    sizes = [(pm, pm), (64, 208), (128, 160), (240, 320), (192, 624)]
    for h, w in sizes:
        feed = {rgb_name: rng.random((1, 3, h, w), np.float32), prop_name: np.zeros((1, 8, h, w), np.float32)}
        if log_s_name:
            feed[log_s_name] = np.array([[0.7]], np.float32)
        outs = sess.run(out_names, feed)
        for name, o in zip(out_names, outs):
            if o.shape != (1, 1, h, w) or not np.isfinite(o).all():
                fail(f"output {name} at {h}x{w}: shape {o.shape}, finite {np.isfinite(o).all()}")
    result = {"model": args.model, "opset": opset, "inputs": names_in, "outputs": names_out, "sizes_run": sizes,
              "bytes": os.path.getsize(args.model), "onnxruntime": ort.__version__}
    if args.reference:
        ref = np.load(args.reference)
        worst = 0.0
        i = 0
        while f"rgb{i}" in ref:
            feed = {rgb_name: ref[f"rgb{i}"], prop_name: ref[f"proposals{i}"]}
            if log_s_name:
                feed[log_s_name] = ref[f"log_s{i}"]
            outs = sess.run(out_names, feed)
            worst = max(worst, float(np.abs(outs[0] - ref[f"log_depth{i}"]).max()), float(np.abs(outs[1] - ref[f"log_scale{i}"]).max()))
            i += 1
        if i == 0 or worst > 1e-3:
            fail(f"ONNX Runtime and torch disagree: max |difference| {worst} over {i} references")
        result["torch_parity_max_abs"] = worst
    if args.latency:
        lat = {}
        for label, (h, w) in {"240x320": (240, 320), "188x621 (padded 192x624)": (192, 624)}.items():
            feed = {rgb_name: rng.random((1, 3, h, w), np.float32), prop_name: rng.random((1, 8, h, w), np.float32)}
            if log_s_name:
                feed[log_s_name] = np.array([[0.7]], np.float32)
            for _ in range(3):
                sess.run(out_names, feed)
            times = []
            for _ in range(args.runs):
                t = time.perf_counter()
                sess.run(out_names, feed)
                times.append((time.perf_counter() - t) * 1000)
            lat[label] = {"median_ms": round(float(np.median(times)), 2), "min_ms": round(float(np.min(times)), 2),
                          "p90_ms": round(float(np.percentile(times, 90)), 2), "runs": args.runs}
        result["latency"] = {"threads": args.threads, "load_average": os.getloadavg(), **lat}
    print(json.dumps(result))
    if args.json:
        with open(args.json, "w") as f:
            json.dump(result, f, indent=1)


if __name__ == "__main__":
    main()
