#!/usr/bin/env python3
"""Writes the small ONNX "flow" models that tests/flow_onnx.rs runs through the `onnx`
flow backend, into the folder given as the only argument (scripts/setup: .deps/test-models).

The models are not trained networks: each computes a fixed, exactly predictable function of
its two images, so a test can predict the backend's output to float32 rounding, through the
normalisation, padding, cropping and resizing that the backend does around the model.

    linear_flow.onnx        image1, image2: float32 1x3xHxW (H, W dynamic)
                            flow = conv3x3(concat(image1, image2), W) + b: one ONNX Conv,
                            3x3 kernel, zero padding 1 (inside the model), that is
                            flow[0, k, y, x] = b[k] + sum_{c, i, j} W[k][c][i][j]
                                               * in[c, y + i - 1, x + j - 1]
                            (in = image1's 3 channels then image2's 3; 0 outside the
                            tensor). A 3x3 kernel makes the flow near the image border
                            depend on how the backend pads, so padding is tested too.
    linear_flow_grey.onnx   the same with 1-channel images (W is 2x2x3x3)
    linear_flow_fixed.onnx  linear_flow with a fixed input size 1x3x16x24
    bad_one_input.onnx      one input (image1, 1x3xHxW) -> flow 1x2xHxW: must be rejected
    bad_three_channels.onnx image1, image2 -> flow 1x3xHxW: must be rejected
    models.json             W and b of each model, read by the test (one source of truth)

Uses the PyPI `onnx` package only (no torch). Deterministic: the same bytes on every run.
"""

import json
import os
import sys

import numpy as np
import onnx
from onnx import TensorProto, helper, numpy_helper

OPSET = 17
IR_VERSION = 8  # ONNX Runtime 1.32 reads IR versions up to 11; 8 goes with opset 17



def kernel(out_channels, in_channels, salt):
    """Fixed, asymmetric 3x3 kernels of exact binary fractions in [-1/8, 1/8] (float32
    holds them exactly, so only the sums round)."""
    return [
        [
            [[(((k * 97 + c * 31 + i * 7 + j * 3 + salt) * 37) % 17 - 8) / 64.0 for j in range(3)] for i in range(3)]
            for c in range(in_channels)
        ]
        for k in range(out_channels)
    ]


WEIGHT_RGB = kernel(2, 6, 0)
BIAS_RGB = [0.25, -0.375]
WEIGHT_GREY = kernel(2, 2, 5)
BIAS_GREY = [-0.125, 0.5]
FIXED_HEIGHT, FIXED_WIDTH = 16, 24


def image_input(name, channels, height="height", width="width"):
    return helper.make_tensor_value_info(name, TensorProto.FLOAT, [1, channels, height, width])


def conv_model(graph_name, inputs, weight, bias, out_channels, height="height", width="width"):
    """concat(inputs) along channels, then a 3x3 convolution (zero padding 1) with
    `weight` (out x in x 3 x 3) and `bias`."""
    weight = np.asarray(weight, dtype=np.float32)
    assert weight.shape[0] == out_channels and weight.shape[2:] == (3, 3)
    nodes = []
    names = [i.name for i in inputs]
    if len(names) > 1:
        nodes.append(helper.make_node("Concat", names, ["stacked"], axis=1))
        conv_in = "stacked"
    else:
        conv_in = names[0]
    nodes.append(
        helper.make_node("Conv", [conv_in, "weight", "bias"], ["flow"], kernel_shape=[3, 3], pads=[1, 1, 1, 1])
    )
    initializers = [
        numpy_helper.from_array(weight, "weight"),
        numpy_helper.from_array(np.asarray(bias, dtype=np.float32), "bias"),
    ]
    output = helper.make_tensor_value_info("flow", TensorProto.FLOAT, [1, out_channels, height, width])
    graph = helper.make_graph(nodes, graph_name, inputs, [output], initializer=initializers)
    model = helper.make_model(
        graph,
        opset_imports=[helper.make_opsetid("", OPSET)],
        producer_name="flowdepth scripts/make_test_flow_model.py",
    )
    model.ir_version = IR_VERSION
    onnx.checker.check_model(model, full_check=True)
    return model


def main():
    if len(sys.argv) != 2:
        sys.exit("usage: make_test_flow_model.py OUT_DIR")
    out = sys.argv[1]
    os.makedirs(out, exist_ok=True)

    models = {
        "linear_flow": conv_model(
            "linear_flow", [image_input("image1", 3), image_input("image2", 3)], WEIGHT_RGB, BIAS_RGB, 2
        ),
        "linear_flow_grey": conv_model(
            "linear_flow_grey", [image_input("image1", 1), image_input("image2", 1)], WEIGHT_GREY, BIAS_GREY, 2
        ),
        "linear_flow_fixed": conv_model(
            "linear_flow_fixed",
            [image_input("image1", 3, FIXED_HEIGHT, FIXED_WIDTH), image_input("image2", 3, FIXED_HEIGHT, FIXED_WIDTH)],
            WEIGHT_RGB,
            BIAS_RGB,
            2,
            FIXED_HEIGHT,
            FIXED_WIDTH,
        ),
        "bad_one_input": conv_model(
            "bad_one_input", [image_input("image1", 3)], kernel(2, 3, 1), BIAS_RGB, 2
        ),
        "bad_three_channels": conv_model(
            "bad_three_channels",
            [image_input("image1", 3), image_input("image2", 3)],
            kernel(3, 6, 2),
            BIAS_RGB + [0.0],
            3,
        ),
    }
    for name, model in models.items():
        path = os.path.join(out, name + ".onnx")
        tmp = path + ".tmp"
        onnx.save(model, tmp)
        os.replace(tmp, path)

    manifest = {
        "generator": "scripts/make_test_flow_model.py",
        "onnx": onnx.__version__,
        "opset": OPSET,
        "linear_flow": {"weight": WEIGHT_RGB, "bias": BIAS_RGB},
        "linear_flow_grey": {"weight": WEIGHT_GREY, "bias": BIAS_GREY},
        "linear_flow_fixed": {
            "weight": WEIGHT_RGB,
            "bias": BIAS_RGB,
            "height": FIXED_HEIGHT,
            "width": FIXED_WIDTH,
        },
    }
    # Written last: its presence means every model above is complete.
    tmp = os.path.join(out, "models.json.tmp")
    with open(tmp, "w") as f:
        json.dump(manifest, f, indent=1)
        f.write("\n")
    os.replace(tmp, os.path.join(out, "models.json"))
    print(f"wrote {len(models)} test models to {out}")


if __name__ == "__main__":
    main()
