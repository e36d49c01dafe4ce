#!/usr/bin/env python3
"""Writes the small ONNX "fusion" models that tests/fusion.rs runs through the `onnx`
fusion (src/fusion/onnx.rs), with their sidecars, into the folder given as the only
argument (scripts/setup: .deps/test-models).

Not trained networks: each computes a fixed function of its inputs, so a test can predict
the fusion's output exactly through the scale normalisation, the 2x reduction, padding,
cropping and bilinear resizing that the Rust side does around the model.

    fusion_slot0.onnx   rgb 1x3xHxW, proposals 1x8xHxW (H, W dynamic)
                        log_depth = proposals[:, 0:1]  (slot 0's ln d - ln s)
                        log_scale = 0 * proposals[:, 1:2] + ln(0.05)
    fusion_slot0.json   its sidecar (downsample 2, pad_multiple 8, confidence_tau 0.1)
    fusion_wrong.onnx   the same with its output named `depth`: must be rejected
    fusion_wrong.json
    fusion_log_s.onnx   three inputs: rgb, proposals and log_s 1x1 (ln s, sidecar
                        `inputs.log_s`); log_depth = proposals[:, 0:1] + log_s, so the
                        fused depth is s x slot 0 (reduced) instead of slot 0 alone:
                        it shows that ln s arrives
    fusion_log_s.json

Uses the PyPI `onnx` package only. Deterministic: the same bytes on every run.
"""

import json
import math
import os
import sys

import onnx
from onnx import TensorProto, helper

OPSET = 17
IR_VERSION = 8


def model(depth_output, with_log_s=False):
    rgb = helper.make_tensor_value_info("rgb", TensorProto.FLOAT, [1, 3, "height", "width"])
    proposals = helper.make_tensor_value_info("proposals", TensorProto.FLOAT, [1, 8, "height", "width"])
    inputs = [rgb, proposals]
    outs = [
        helper.make_tensor_value_info(depth_output, TensorProto.FLOAT, [1, 1, "height", "width"]),
        helper.make_tensor_value_info("log_scale", TensorProto.FLOAT, [1, 1, "height", "width"]),
    ]
    ints = lambda name, values: helper.make_tensor(name, TensorProto.INT64, [len(values)], values)
    floats = lambda name, values: helper.make_tensor(name, TensorProto.FLOAT, [len(values)], values)
    init = [
        ints("s0", [0]), ints("e0", [1]), ints("s1", [1]), ints("e1", [2]), ints("axis", [1]),
        floats("zero", [0.0]), floats("lnb", [math.log(0.05)]),
    ]
    slot0 = "slot0" if with_log_s else depth_output
    nodes = [
        helper.make_node("Slice", ["proposals", "s0", "e0", "axis"], [slot0]),
        helper.make_node("Slice", ["proposals", "s1", "e1", "axis"], ["conf0"]),
        helper.make_node("Mul", ["conf0", "zero"], ["zeros"]),
        helper.make_node("Add", ["zeros", "lnb"], ["log_scale"]),
    ]
    if with_log_s:
        inputs.append(helper.make_tensor_value_info("log_s", TensorProto.FLOAT, [1, 1]))
        ints4 = ints("shape4", [1, 1, 1, 1])
        init.append(ints4)
        nodes += [
            helper.make_node("Reshape", ["log_s", "shape4"], ["log_s4"]),
            helper.make_node("Add", ["slot0", "log_s4"], [depth_output]),
        ]
    graph = helper.make_graph(nodes, "fusion_test", inputs, outs, init)
    m = helper.make_model(graph, opset_imports=[helper.make_opsetid("", OPSET)], producer_name="flowdepth-tests")
    m.ir_version = IR_VERSION
    onnx.checker.check_model(m)
    return m


def sidecar(depth_output, with_log_s=False):
    config = {
        "slots": 4,
        "downsample": 2,
        "pad_multiple": 8,
        "confidence_tau": 0.1,
        "inputs": {"rgb": "rgb", "proposals": "proposals"},
        "outputs": {"log_depth": "log_depth", "log_scale": "log_scale"},
        "provenance": {"made_by": "scripts/make_test_fusion_model.py", "output": depth_output},
    }
    if with_log_s:
        config["inputs"]["log_s"] = "log_s"
    return config


def main():
    out = sys.argv[1]
    os.makedirs(out, exist_ok=True)
    for name, output, with_log_s in [("fusion_slot0", "log_depth", False), ("fusion_wrong", "depth", False), ("fusion_log_s", "log_depth", True)]:
        onnx.save(model(output, with_log_s), os.path.join(out, name + ".onnx"))
        with open(os.path.join(out, name + ".json"), "w") as f:
            json.dump(sidecar(output, with_log_s), f, indent=1)
    print(out)


if __name__ == "__main__":
    main()
