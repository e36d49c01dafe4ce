//! The flow-to-depth layer and its objective against the golden float64 reference.

mod common;

use common::{CASES, GoldenCase};
use flowdepth::grid::ScalarMap;
use flowdepth::proposal::{PixelSample, Proposal, Sampling, TwoView, flow_to_depth, objective};

/// Depth within 1e-5 relative and confidence within 1e-6 absolute on every pixel valid
/// in both; validity identical on >= 99.9% of pixels. Returns the validity agreement.
fn assert_matches(ours: &Proposal, depth: &ScalarMap, conf: &ScalarMap, what: &str) -> f64 {
    let mut same_validity = 0usize;
    for i in 0..depth.len() {
        let (d, rd) = (ours.depth.data[i] as f64, depth.data[i] as f64);
        let (c, rc) = (ours.confidence.data[i] as f64, conf.data[i] as f64);
        if (d > 0.0) == (rd > 0.0) {
            same_validity += 1;
        }
        if d > 0.0 && rd > 0.0 {
            assert!((d - rd).abs() <= 1e-5 * rd, "{what}: pixel {i} depth {d} vs {rd}");
            assert!((c - rc).abs() <= 1e-6, "{what}: pixel {i} confidence {c} vs {rc}");
        }
        if d == 0.0 {
            assert_eq!(c, 0.0, "{what}: invalid pixel {i} has confidence");
        }
    }
    let agreement = same_validity as f64 / depth.len() as f64;
    assert!(agreement >= 0.999, "{what}: validity agrees on only {agreement}");
    agreement
}

#[test]
fn layer_reproduces_every_golden_proposal() {
    for name in CASES {
        let case = GoldenCase::load(name);
        let (kt, ks) = (case.intrinsics("K_target"), case.intrinsics("K_source"));
        let pose = case.pose(&case.camera["T_ts_input"]);
        let view = TwoView { k_target: &kt, k_source: &ks, t_ts: &pose };
        let ours = flow_to_depth(&case.flow(), &view, case.sigma());
        let agreement = assert_matches(&ours, &case.map("proposal_depth.f32"), &case.map("proposal_conf.f32"), name);
        // Float64 throughout: the validity pattern is in fact identical.
        assert_eq!(agreement, 1.0, "{name}");
        let valid = ours.depth.data.iter().filter(|&&d| d > 0.0).count();
        assert_eq!(valid as u64, case.result["proposal_n_valid"].as_u64().unwrap(), "{name}");
    }
}

#[test]
fn case3_refined_pose_gives_the_refined_proposal() {
    let case = GoldenCase::load("case3_kitti_wrong_pose");
    let (kt, ks) = (case.intrinsics("K_target"), case.intrinsics("K_source"));
    let pose = case.pose(&case.result["refined"]["T_ts"]);
    let view = TwoView { k_target: &kt, k_source: &ks, t_ts: &pose };
    let ours = flow_to_depth(&case.flow(), &view, case.sigma());
    assert_matches(&ours, &case.map("proposal_refined_depth.f32"), &case.map("proposal_refined_conf.f32"), "case3 refined");
}

#[test]
fn exact_pose_recovers_ground_truth_depth() {
    for name in &CASES[..2] {
        let case = GoldenCase::load(name);
        let (kt, ks) = (case.intrinsics("K_target"), case.intrinsics("K_source"));
        let pose = case.pose(&case.camera["T_ts_true"]);
        let ours = flow_to_depth(&case.flow(), &TwoView { k_target: &kt, k_source: &ks, t_ts: &pose }, case.sigma());
        let (gt, mask) = (case.map("depth_gt.f32"), case.mask());
        for i in 0..gt.len() {
            if mask.data[i] == 15 {
                let (d, g) = (ours.depth.data[i] as f64, gt.data[i] as f64);
                assert!((d - g).abs() < 1e-4 * g, "{name} pixel {i}: {d} vs {g}");
                assert!(ours.confidence.data[i] > 1.0 - 1e-5);
            }
        }
    }
}

#[test]
fn objective_matches_the_reference_sums() {
    for name in CASES {
        let case = GoldenCase::load(name);
        let (kt, ks) = (case.intrinsics("K_target"), case.intrinsics("K_source"));
        let pixels = PixelSample::new(&case.flow(), Sampling::ALL);
        for (pose_key, value_key) in [("T_ts_input", "objective_at_input_pose"), ("T_ts_true", "objective_at_true_pose")] {
            let pose = case.pose(&case.camera[pose_key]);
            let ours = objective(&pixels, &TwoView { k_target: &kt, k_source: &ks, t_ts: &pose }, case.sigma());
            let reference = case.result[value_key].as_f64().unwrap();
            assert!((ours - reference).abs() <= 1e-9 * reference, "{name} {value_key}: {ours} vs {reference}");
        }
    }
}
