"""Checks contract.py against the Rust code itself: a *probe* fusion model (two random 3x3
convolutions of the 11 input channels, one per output, so every input channel and the
padding reach the outputs; and a second probe with the optional input log_s = ln s added
to both outputs) is run by `flowdepth estimate --fusion onnx` on a small window
with odd sizes (edge blocks, padding), two flow proposals and two external proposals (one
without a confidence map: the default 0.5); the same model is then run here in ONNX
Runtime on the inputs contract.py builds from the dumped slots (both runs of flowdepth's
default flip average: a mirror done wrong shows on these asymmetric probes), and the fused
depth and confidence must agree with flowdepth's.

With --model M, the same comparison for a trained model M (and its sidecar).

Run in .venv (numpy, onnx, onnxruntime, opencv):
    .venv/bin/python training/probe_rust.py BIN [--model models/fusion.onnx]
"""

import argparse
import json
import os
import subprocess
import sys
import tempfile

import cv2
import numpy as np
import onnx
import onnxruntime as ort
from onnx import TensorProto, helper, numpy_helper

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(HERE)
sys.path.insert(0, HERE)
import contract as C  # noqa: E402

ICL = os.path.join(ROOT, "tests/data/icl_nuim_augmented/livingroom1_clean_micro")


def read_log(path):
    """Open3D/Redwood .log: 'i j n' then a 4x4 c2w, per frame."""
    lines = [l.split() for l in open(path) if l.strip()]
    return [np.array([[float(x) for x in lines[i + r]] for r in range(1, 5)]) for i in range(0, len(lines), 5)]


def probe_model(path, seed=0, with_log_s=False):
    """The probe; `with_log_s`: with the third input log_s (1 x 1), added to log_depth and,
    x 3, to log_scale, so that a wrong or missing ln s shows in both outputs."""
    rng = np.random.default_rng(seed)
    w1 = (rng.standard_normal((1, 11, 3, 3)) * 0.05).astype(np.float32)
    w2 = (rng.standard_normal((1, 11, 3, 3)) * 0.05).astype(np.float32)
    b2 = np.array([-1.5], np.float32)
    inputs = [
        helper.make_tensor_value_info("rgb", TensorProto.FLOAT, [1, 3, "h", "w"]),
        helper.make_tensor_value_info("proposals", TensorProto.FLOAT, [1, 8, "h", "w"]),
    ]
    outputs = [
        helper.make_tensor_value_info("log_depth", TensorProto.FLOAT, [1, 1, "h", "w"]),
        helper.make_tensor_value_info("log_scale", TensorProto.FLOAT, [1, 1, "h", "w"]),
    ]
    nodes = [helper.make_node("Concat", ["rgb", "proposals"], ["x"], axis=1)]
    init = [numpy_helper.from_array(w1, "w1"), numpy_helper.from_array(w2, "w2"), numpy_helper.from_array(b2, "b2")]
    if with_log_s:
        inputs.append(helper.make_tensor_value_info("log_s", TensorProto.FLOAT, [1, 1]))
        init += [numpy_helper.from_array(np.array([1, 1, 1, 1], np.int64), "shape4"), numpy_helper.from_array(np.array([0.3], np.float32), "k")]
        nodes += [
            helper.make_node("Conv", ["x", "w1"], ["ld0"], pads=[1, 1, 1, 1]),
            helper.make_node("Conv", ["x", "w2", "b2"], ["lb0"], pads=[1, 1, 1, 1]),
            helper.make_node("Reshape", ["log_s", "shape4"], ["ls4"]),
            helper.make_node("Add", ["ld0", "ls4"], ["log_depth"]),
            helper.make_node("Mul", ["ls4", "k"], ["ls4k"]),
            helper.make_node("Add", ["lb0", "ls4k"], ["log_scale"]),
        ]
    else:
        nodes += [
            helper.make_node("Conv", ["x", "w1"], ["log_depth"], pads=[1, 1, 1, 1]),
            helper.make_node("Conv", ["x", "w2", "b2"], ["log_scale"], pads=[1, 1, 1, 1]),
        ]
    graph = helper.make_graph(nodes, "fusion_probe", inputs, outputs, init)
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])
    model.ir_version = 8
    onnx.checker.check_model(model)
    onnx.save(model, path)
    config = {
        "slots": 4, "downsample": 2, "pad_multiple": 16, "confidence_tau": 0.1,
        "inputs": {"rgb": "rgb", "proposals": "proposals"},
        "outputs": {"log_depth": "log_depth", "log_scale": "log_scale"},
        "provenance": {"note": "probe model of training/probe_rust.py"},
    }
    if with_log_s:
        config["inputs"]["log_s"] = "log_s"
    with open(path[: -len(".onnx")] + ".json", "w") as f:
        json.dump(config, f)
    return config


def make_window(tmp, width=161, height=121, frames=(0, 10, 20), target=10):
    poses = read_log(os.path.join(ICL, "trajectory_open3d_estimated.log"))
    sx, sy = width / 640.0, height / 480.0
    k = {"fx": 525.0 * sx, "fy": 525.0 * sy, "cx": (319.5 + 0.5) * sx - 0.5, "cy": (239.5 + 0.5) * sy - 0.5}
    entries = []
    rng = np.random.default_rng(1)
    for i in frames:
        img = cv2.imread(os.path.join(ICL, f"image/{i:05d}.jpg"), cv2.IMREAD_COLOR)
        img = cv2.resize(img, (width, height), interpolation=cv2.INTER_AREA)
        name = f"{i:05d}"
        cv2.imwrite(os.path.join(tmp, name + ".png"), img)
        entry = {"name": name, "image": name + ".png", "intrinsics": k, "c2w": poses[i].tolist()}
        if i == target:
            gt = cv2.imread(os.path.join(ICL, f"depth/{i:05d}.png"), cv2.IMREAD_UNCHANGED).astype(np.float32) / 1000.0
            gt = cv2.resize(gt, (width, height), interpolation=cv2.INTER_NEAREST)
            ext1 = (gt * 1.1).astype(np.float32)
            ext1[10:40, 20:70] = 0.0
            conf1 = rng.uniform(0.0, 1.0, gt.shape).astype(np.float32)
            ext2 = (gt * 0.9 * rng.uniform(0.95, 1.05, gt.shape)).astype(np.float32)
            ext2[60:, 100:] = 0.0
            np.save(os.path.join(tmp, "ext1.npy"), ext1)
            np.save(os.path.join(tmp, "ext1_conf.npy"), conf1)
            np.save(os.path.join(tmp, "ext2.npy"), ext2)
            entry["proposals"] = [{"depth": "ext1.npy", "confidence": "ext1_conf.npy"}, {"depth": "ext2.npy"}]
        entries.append(entry)
    window = {"frames": entries, "targets": [f"{target:05d}"], "options": {"min_baseline_m": 0.02, "sigma": 20.0 * width / 1242}}
    path = os.path.join(tmp, "window.json")
    with open(path, "w") as f:
        json.dump(window, f)
    return path, f"{target:05d}"


def main():
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("bin", help="the flowdepth binary")
    parser.add_argument("--keep", help="work in this folder (kept) instead of a temporary one")
    parser.add_argument("--model", help="also run this fusion model (with its sidecar) through flowdepth and compare")
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as tmp_default:
        tmp = args.keep or tmp_default
        os.makedirs(tmp, exist_ok=True)
        model = os.path.join(tmp, "probe.onnx")
        config = probe_model(model)
        window, name = make_window(tmp)
        results = [compare(args.bin, tmp, model, config, window, name, "probe", 1e-4, 1e-5)]
        model3 = os.path.join(tmp, "probe_log_s.onnx")
        config3 = probe_model(model3, seed=1, with_log_s=True)
        results.append(compare(args.bin, tmp, model3, config3, window, name, "probe_log_s", 1e-4, 1e-5))
        if args.model:
            trained = json.load(open(os.path.splitext(args.model)[0] + ".json"))
            results.append(compare(args.bin, tmp, os.path.abspath(args.model), trained, window, name, "model", 1e-3, 1e-3))
        print(json.dumps(results))
        if not all(r["ok"] for r in results):
            sys.exit("probe_rust: contract.py and flowdepth disagree")


def compare(binary, tmp, model, config, window, name, label, depth_tol, conf_tol):
    """Runs `model` in flowdepth and here on the same slots; the worst differences."""
    out = os.path.join(tmp, "out_" + label)
    cmd = [binary, "estimate", "--window", window, "--out", out, "--fusion", "onnx", "--fusion-model", model, "--dump-proposals", "--threads", "2"]
    subprocess.run(cmd, check=True, cwd=ROOT, stdout=subprocess.DEVNULL)
    summary = json.load(open(os.path.join(out, "results.json")))
    slots = []
    for k in range(4):
        p = os.path.join(out, f"{name}.slot{k}.depth.npy")
        if os.path.exists(p):
            slots.append((np.load(p), np.load(os.path.join(out, f"{name}.slot{k}.conf.npy"))))
    assert len(slots) == 4, f"expected 2 flow + 2 external slots, got {len(slots)}"
    # The external slot without a confidence map has the default confidence where it has depth.
    d3, c3 = slots[3]
    assert np.all(c3[d3 > 0] == C.DEFAULT_EXTERNAL_CONFIDENCE) and np.all(c3[d3 <= 0] == 0), "default external confidence"
    rgb = cv2.cvtColor(cv2.imread(os.path.join(tmp, f"{name}.png"), cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)
    h, w, _ = rgb.shape
    session = C.session(ort, model, 2)
    s = C.proposal_scale(slots) or 1.0  # the s the contract uses (1 without confident depth)
    depth, conf = C.fuse(session, config, rgb, slots)
    rust_depth = np.load(os.path.join(out, f"{name}.depth.npy"))
    rust_conf = np.load(os.path.join(out, f"{name}.conf.npy"))
    worst_depth = float((np.abs(depth - rust_depth) / rust_depth).max())
    worst_conf = float(np.abs(conf - rust_conf).max())
    return {"check": label, "ok": worst_depth < depth_tol and worst_conf < conf_tol, "size": [w, h], "slots": len(slots),
            "flow_sources": len(summary["targets"][0]["sources"]), "s": s, "depth_rel_max": worst_depth, "conf_abs_max": worst_conf}


if __name__ == "__main__":
    main()
