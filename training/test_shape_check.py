"""Hand examples for shape_check.py.
Run: .venv/bin/python training/test_shape_check.py (numpy and opencv: the .venv)."""

import math
import os
import sys

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import shape_check as S  # noqa: E402


def test_contrast_is_the_power_of_a_depth_map_against_the_truth():
    gt = np.linspace(0.8, 4.0, 5000)
    # d = 1.3 gt^0.8: ln d - ln gt = ln 1.3 - 0.2 ln gt, slope -0.2 -> contrast 0.8; a global
    # scale does not change it.
    assert math.isclose(S.contrast(1.3 * gt**0.8, gt), 0.8, rel_tol=1e-9)
    assert math.isclose(S.contrast(gt, gt), 1.0, rel_tol=1e-9)


def test_edge_distance_is_zero_on_both_sides_of_a_depth_step_and_grows_away_from_it():
    gt = np.ones((5, 40))
    gt[:, 20:] = 2.0  # ln 2 > 0.1 between columns 19 and 20
    valid = gt > 0
    d = S.edge_distance(gt, valid)
    assert (d[:, 19] == 0).all() and (d[:, 20] == 0).all()
    assert (np.diff(d[2, :20]) <= 0).all() and d[2, 0] > 10
    # A step below the threshold is no edge.
    assert (S.edge_distance(np.where(gt > 1, 1.05, 1.0), valid) > 0).all()


if __name__ == "__main__":
    for name, test in sorted(globals().items()):
        if name.startswith("test_"):
            test()
    print("test_shape_check: all passed")
