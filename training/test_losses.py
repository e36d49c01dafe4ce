"""Hand examples for the uncertainty loss of train_fusion.py (run by test_smoke.sh)."""

import math
import os
import sys

import torch

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from train_fusion import uncertainty_nll  # noqa: E402


def test_scale_error_goes_to_the_global_term_only():
    # One image, 3 pixels with ground truth (the fourth masked out), errors 0.2 + (-0.1, 0, 0.1):
    # median m = 0.2, local errors 0.1, 0, 0.1.
    err = torch.tensor([0.1, 0.2, 0.3, 5.0]).view(1, 1, 2, 2)
    mask = torch.tensor([1.0, 1.0, 1.0, 0.0]).view(1, 1, 2, 2)
    local_log_b = torch.full((1, 1, 2, 2), math.log(0.05))
    global_log_b = torch.full((1, 1, 1, 1), math.log(0.2))
    got = float(uncertainty_nll(err, mask, mask.sum(), local_log_b, global_log_b))
    want = (0.1 / 0.05 + 0 + 0.1 / 0.05) / 3 + math.log(0.05) + (0.2 / 0.2 + math.log(0.2))
    assert abs(got - want) < 1e-5, (got, want)


def test_an_image_without_ground_truth_adds_nothing():
    err = torch.zeros(2, 1, 1, 2)
    err[0] = 0.3
    mask = torch.zeros(2, 1, 1, 2)
    mask[1] = 1.0
    local_log_b = torch.zeros(2, 1, 1, 2)
    global_log_b = torch.zeros(2, 1, 1, 1)
    got = float(uncertainty_nll(err, mask, mask.sum(), local_log_b, global_log_b))
    assert abs(got) < 1e-6, got


if __name__ == "__main__":
    test_scale_error_goes_to_the_global_term_only()
    test_an_image_without_ground_truth_adds_nothing()
    print("test_losses: ok")
