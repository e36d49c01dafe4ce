"""Hand examples for compare_validation.py's scale diagnostics.
Run: .venv/bin/python training/test_compare_validation.py (numpy and onnxruntime: the .venv)."""

import json
import math
import os
import sys
import tempfile

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import compare_validation as V  # noqa: E402


def test_confident_log_bias_pools_the_confident_pixels_of_every_slot():
    gt = np.full((2, 2), 2.0, np.float32)
    m = np.ones((2, 2), bool)
    # Slot 0: depth 4 (ln 2 too far), one pixel without depth; slot 1: depth 2 (exact), two
    # pixels below confidence 0.5.
    d0, c0 = np.array([[4, 4], [4, 0]], np.float32), np.ones((2, 2), np.float32)
    d1, c1 = np.full((2, 2), 2.0, np.float32), np.array([[1, 1], [0.4, 0.4]], np.float32)
    # ln 2 three times, 0 twice: the median is ln 2 (slot 0 alone would be too, slot 1 alone 0).
    assert math.isclose(V.confident_log_bias([(d0, c0), (d1, c1)], gt, m), math.log(2), rel_tol=1e-6)
    assert V.confident_log_bias([(d1, np.zeros((2, 2), np.float32))], gt, m) is None


def test_scale_kept_is_the_slope_of_the_fused_bias_on_the_proposals():
    proposals = [-0.2, 0.0, None, 0.2, 0.4]
    fused = [-0.12, -0.1, 5.0, -0.08, -0.06]  # slope 0.1; the None pair is left out
    assert V.scale_kept(proposals, fused) == "0.10"
    assert V.scale_kept([0.1, 0.1, 0.1], [0, 1, 2]) == "-"
    assert V.scale_kept([0.1, 0.2], [0, 1]) == "-"


def test_chosen_baseline_excess_reads_both_baselines_of_each_source():
    with tempfile.TemporaryDirectory() as root:
        for sid, meta in [("a", {"sources": [{"baseline_m": 0.15, "baseline_exact_m": 0.1}, {"baseline_m": 0.2, "baseline_exact_m": 0.2}]}),
                          ("b", {"sources": 3}),
                          ("c", {"sources": [{"baseline_m": 0.15}]})]:
            os.makedirs(os.path.join(root, sid))
            json.dump(meta, open(os.path.join(root, sid, "meta.json"), "w"))
        a = V.chosen_baseline_excess(root, {"id": "a"})
        assert len(a) == 2 and math.isclose(a[0], math.log(1.5)) and a[1] == 0.0
        assert V.chosen_baseline_excess(root, {"id": "b"}) == []
        assert V.chosen_baseline_excess(root, {"id": "c"}) == []


if __name__ == "__main__":
    for name, test in sorted(globals().items()):
        if name.startswith("test_"):
            test()
    print("compare_validation hand examples: ok")
