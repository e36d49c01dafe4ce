//! Pose refinement on golden case 3: from a pose 2 deg / 8 deg off back to the truth.

mod common;

use common::GoldenCase;
use flowdepth::camera::{rotation_error_deg, translation_direction_error_deg};
use flowdepth::refine::{RefineOptions, refine_pose};

#[test]
fn case3_wrong_pose_is_refined_to_the_true_pose() {
    let case = GoldenCase::load("case3_kitti_wrong_pose");
    let (kt, ks) = (case.intrinsics("K_target"), case.intrinsics("K_source"));
    let input = case.pose(&case.camera["T_ts_input"]);
    let truth = case.pose(&case.camera["T_ts_true"]);
    let r = refine_pose(&case.flow(), &kt, &ks, &input, case.sigma(), &RefineOptions::default()).unwrap();
    let (rot, dir) = (rotation_error_deg(&r.t_ts, &truth), translation_direction_error_deg(&r.t_ts, &truth));
    println!("rotation error {rot:.2e} deg, direction error {dir:.2e} deg, {r:?}");
    assert!(rot <= 0.1, "rotation error {rot} deg");
    assert!(dir <= 1.0, "translation direction error {dir} deg");
    // |t| is a gauge freedom: kept from the input.
    let norm_ratio = r.t_ts.translation.vector.norm() / input.translation.vector.norm();
    assert!((norm_ratio - 1.0).abs() < 1e-12);
    assert!(r.objective_after > r.objective_before);
    // At the true pose every pixel has zero reprojection error.
    assert!(r.objective_after > 0.999, "{}", r.objective_after);
}
