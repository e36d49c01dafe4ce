"""Hand examples for contract.py (the numpy side of src/fusion/onnx.rs), the same cases as
the Rust unit tests there plus edge blocks, padding, the median rule and the resize.
Run: python3 training/test_contract.py (numpy only; either interpreter)."""

import os
import sys

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import contract as C  # noqa: E402


def test_reduction_is_a_weighted_block_mean():
    # Rust `reduction_is_a_weighted_block_mean`: 3 x 2 image, f = 2.
    values = np.array([[1.0, 3.0, 10.0], [5.0, 7.0, 20.0]], np.float32)
    weights = np.array([[1.0, 1.0, 0.0], [0.0, 2.0, 1.0]], np.float32)
    v, w = C.reduce(values, weights, 2)
    assert v.tolist() == [[(1.0 + 3.0 + 14.0) / 4.0, 20.0]], v
    assert w.tolist() == [[1.0, 0.5]], w
    assert C.layout(2, 3, 2, 4) == (1, 2, 4, 4)
    padded = C.pad(v, 4, 4, False)
    assert padded[0, :4].tolist() == [4.5, 20.0, 0.0, 0.0]
    assert (padded[1:] == 0).all()
    rep = C.pad(v, 4, 4, True)
    assert rep[:, :2].tolist() == [[4.5, 20.0]] * 4 and rep[:, 2:].tolist() == [[20.0, 20.0]] * 4


def test_edge_blocks_and_empty_blocks():
    # 5 x 3, f = 2: blocks of 4, 2 (right column), 2 (bottom row) and 1 pixel.
    values = np.arange(15, dtype=np.float32).reshape(3, 5)
    v, w = C.reduce(values, np.ones((3, 5), np.float32), 2)
    assert v.tolist() == [[3.0, 5.0, 6.5], [10.5, 12.5, 14.0]], v
    assert w.tolist() == [[1.0, 1.0, 1.0], [1.0, 1.0, 1.0]]
    weights = np.zeros((3, 5), np.float32)
    weights[2, 4] = 0.5
    v, w = C.reduce(values, weights, 2)
    assert v.tolist() == [[0.0, 0.0, 0.0], [0.0, 0.0, 14.0]] and w[1, 2] == 0.5 and w[0, 0] == 0.0


def test_scale_is_the_upper_median_of_confident_depth():
    d = np.array([[1.0, 2.0, 3.0, 100.0]], np.float32)
    c = np.array([[0.9, 0.9, 0.9, 0.1]], np.float32)
    assert C.proposal_scale([(d, c)]) == 2.0  # Rust `scale_is_the_median_of_confident_depth`
    assert C.proposal_scale([]) is None
    # Even count: the element at len/2 (upper median), as select_nth_unstable(len/2).
    d2 = np.array([[1.0, 2.0, 3.0, 4.0]], np.float32)
    assert C.proposal_scale([(d2, np.ones_like(d2))]) == 3.0
    # Fallback to >= 0.05, and pixels without depth never count.
    low = np.array([[0.1, 0.2, 0.04, 0.3]], np.float32)
    assert C.proposal_scale([(np.array([[1.0, 5.0, 9.0, 0.0]], np.float32), low)]) == 5.0
    assert C.proposal_scale([(np.zeros((1, 4), np.float32), np.ones((1, 4), np.float32))]) is None
    # Union over slots.
    assert C.proposal_scale([(d2, np.ones_like(d2)), (d2 * 10, np.ones_like(d2))]) == 10.0


def test_network_inputs():
    h, w = 3, 5
    rgb = np.zeros((h, w, 3), np.uint8)
    rgb[:, :, 0] = 255
    rgb[0, 0, 1] = 51
    d = np.full((h, w), 2.0, np.float32)
    d[0, 0] = 0.0
    c = np.full((h, w), 0.8, np.float32)
    x_rgb, x_prop, s = C.network_inputs(rgb, [(d, c)], 2, 4)
    assert s == 2.0
    assert x_rgb.shape == (1, 3, 4, 4) and x_prop.shape == (1, 8, 4, 4)
    assert np.allclose(x_rgb[0, 0], 1.0) and np.isclose(x_rgb[0, 1, 0, 0], 0.05) and x_rgb[0, 1, 0, 3] == 0.0
    assert np.isclose(x_rgb[0, 1, 3, 0], 0.0)  # padding replicates the edge (row 1 is 0)
    assert np.allclose(x_prop[0, 0], 0.0)  # ln d - ln s = 0 everywhere
    conf = x_prop[0, 1]
    assert np.isclose(conf[0, 0], 0.6) and np.isclose(conf[0, 1], 0.8) and np.isclose(conf[1, 2], 0.8)
    assert (conf[2:] == 0).all() and (conf[:, 3] == 0).all()  # zero padding
    assert (x_prop[0, 2:] == 0).all()  # empty slots
    # No proposal: s = 1, all proposal channels 0.
    _, x_prop, s = C.network_inputs(rgb, [], 2, 4)
    assert s == 1.0 and (x_prop == 0).all()


def test_mirrored_inputs_mirror_the_reduced_planes_then_pad():
    # Rust `reduction_is_a_weighted_block_mean` (mirrored part): the reduced planes reversed
    # left-right, then the padding replicates the new edge (rgb) or is zero (proposals).
    h, w = 3, 5
    rgb = np.arange(h * w * 3, dtype=np.uint8).reshape(h, w, 3) * 5
    d = np.exp(np.arange(h * w, dtype=np.float32).reshape(h, w) / 10)
    c = np.linspace(0.1, 1.0, h * w, dtype=np.float32).reshape(h, w)
    x_rgb, x_prop, s = C.network_inputs(rgb, [(d, c)], 2, 4)
    m_rgb, m_prop, m_s = C.network_inputs(rgb, [(d, c)], 2, 4, flip=True)
    rh, rw = 2, 3
    assert m_s == s
    assert np.array_equal(m_rgb[0, :, :rh, :rw], x_rgb[0, :, :rh, :rw][:, :, ::-1])
    assert np.array_equal(m_rgb[0, :, :rh, rw:], np.repeat(m_rgb[0, :, :rh, rw - 1 : rw], 4 - rw, axis=2))
    assert np.array_equal(m_rgb[0, :, rh:, :], np.repeat(m_rgb[0, :, rh - 1 : rh, :], 4 - rh, axis=1))
    assert np.array_equal(m_prop[0, :, :rh, :rw], x_prop[0, :, :rh, :rw][:, :, ::-1])
    assert (m_prop[0, :, rh:, :] == 0).all() and (m_prop[0, :, :, rw:] == 0).all()


def test_feed_adds_log_s_only_when_the_sidecar_names_it():
    x_rgb, x_prop = np.zeros((1, 3, 4, 4), np.float32), np.zeros((1, 8, 4, 4), np.float32)
    old = {"inputs": {"rgb": "rgb", "proposals": "proposals"}}
    assert sorted(C.feed(old, x_rgb, x_prop, 2.5)) == ["proposals", "rgb"]
    new = {"inputs": {"rgb": "image", "proposals": "p", "log_s": "ln_s"}}
    f = C.feed(new, x_rgb, x_prop, 2.5)
    assert sorted(f) == ["image", "ln_s", "p"] and f["ln_s"].shape == (1, 1) and f["ln_s"].dtype == np.float32
    assert np.isclose(f["ln_s"][0, 0], np.log(2.5))
    assert C.feed(new, x_rgb, x_prop, 1.0)["ln_s"][0, 0] == 0.0  # no proposal: s = 1


def test_resize_and_outputs():
    i0, i1, f = C.taps(4, 8)
    assert (i0[0], i1[0], f[0]) == (0, 1, 0.5)
    i0, i1, f = C.taps(8, 4)
    assert (i0[0], i1[0], f[0]) == (0, 1, 0.0) and (i0[7], i1[7], f[7]) == (3, 3, 0.0)
    plane = np.array([[0.0, 1.0], [2.0, 3.0]], np.float32)
    up = C.resize_bilinear(plane, 4, 4)
    assert np.allclose(up[0], [0.0, 0.25, 0.75, 1.0]) and np.allclose(up[:, 0], [0.0, 0.5, 1.5, 2.0])
    ld = np.zeros((1, 1, 16, 16), np.float32)
    lb = np.full((1, 1, 16, 16), np.log(0.1), np.float32)
    depth, conf = C.outputs_to_depth(ld, lb, 3.0, 5, 7, 2, 0.1)
    assert depth.shape == (5, 7) and np.allclose(depth, 3.0) and np.allclose(conf, 1 - np.exp(-1.0))


def test_ground_truth_reduction():
    gt = np.array([[1.0, 0.0, 4.0], [3.0, 0.0, 0.0]], np.float32)
    assert C.reduce_gt(gt, 2).tolist() == [[2.0, 4.0]]


if __name__ == "__main__":
    tests = [(k, v) for k, v in sorted(globals().items()) if k.startswith("test_")]
    for name, fn in tests:
        fn()
        print("ok", name)
    print(f"{len(tests)} contract tests passed")
