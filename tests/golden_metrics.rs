//! The depth metrics recomputed from the golden maps match every key of `result.json`.

mod common;

use std::collections::BTreeSet;

use common::{CASES, GoldenCase};
use flowdepth::eval::metrics::{Crop, EvalSettings, image_report};
use serde_json::Value;

/// Relative tolerance on every float metric; `n` must match exactly.
const REL_TOL: f64 = 1e-6;

/// The golden settings: 1e-3 .. 80 m, no crop; checked against `metric_settings`.
fn settings(case: &GoldenCase) -> EvalSettings {
    let settings = EvalSettings { crop: Crop::None, ..EvalSettings::kitti() };
    let golden = &case.result["metric_settings"];
    assert_eq!(golden["min_depth"].as_f64(), Some(settings.min_depth));
    assert_eq!(golden["max_depth"].as_f64(), Some(settings.max_depth));
    settings
}

/// Asserts `ours` has exactly the keys of `golden`, recursively, with equal integers and
/// floats within [`REL_TOL`].
fn assert_matches(ours: &Value, golden: &Value, path: &str) {
    match golden {
        Value::Object(golden) => {
            let ours = ours.as_object().unwrap_or_else(|| panic!("{path}: {ours} is not an object"));
            assert_eq!(ours.keys().collect::<BTreeSet<_>>(), golden.keys().collect::<BTreeSet<_>>(), "{path}: keys");
            for (key, value) in golden {
                assert_matches(&ours[key], value, &format!("{path}.{key}"));
            }
        }
        Value::Number(n) if n.is_u64() => assert_eq!(ours.as_u64(), n.as_u64(), "{path}"),
        _ => {
            let (a, b) = (ours.as_f64().unwrap(), golden.as_f64().unwrap());
            assert!((a - b).abs() <= REL_TOL * b.abs(), "{path}: {a} vs golden {b}");
        }
    }
}

fn check(case_name: &str, pred_file: &str, result_key: &str) {
    let case = GoldenCase::load(case_name);
    let report = image_report(&case.map(pred_file), &case.map("depth_gt.f32"), &settings(&case)).unwrap();
    let ours = serde_json::to_value(report.expect("some pixels count")).unwrap();
    assert_matches(&ours, &case.result[result_key], &format!("{case_name}.{result_key}"));
}

#[test]
fn proposal_metrics_match_golden() {
    for case in CASES {
        check(case, "proposal_depth.f32", "metrics_proposal_vs_gt");
    }
}

#[test]
fn refined_proposal_metrics_match_golden() {
    check("case3_kitti_wrong_pose", "proposal_refined_depth.f32", "metrics_refined_proposal_vs_gt");
}
