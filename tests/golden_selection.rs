//! Source selection against every example of the golden cases.

mod common;

use common::{CASES, GoldenCase};
use flowdepth::camera::centre;
use flowdepth::select::{Sources, select_sources};
use serde_json::Value;

fn index(v: &Value) -> Option<usize> {
    v.as_u64().map(|i| i as usize)
}

/// The one source per side of the paper's rule, (back, fwd).
fn nearest(s: &Sources) -> (Option<usize>, Option<usize>) {
    (s.back.first().copied(), s.fwd.first().copied())
}

#[test]
fn every_selection_example_is_exact() {
    let mut checked = 0;
    for name in CASES {
        let case = GoldenCase::load(name);
        let centres: Vec<_> = case.window_c2w().iter().map(centre).collect();
        let examples = case.camera["selection_examples"].as_array().unwrap();
        for ex in examples {
            let target = index(&ex["target_index"]).unwrap();
            let s = nearest(&select_sources(&centres, target, ex["threshold_m"].as_f64().unwrap(), 1));
            assert_eq!(s, (index(&ex["back"]), index(&ex["fwd"])), "{name}: {ex}");
            checked += 1;
        }
        let s = nearest(&select_sources(
            &centres,
            index(&case.camera["target_index"]).unwrap(),
            case.camera["selection_threshold_m"].as_f64().unwrap(),
            1,
        ));
        let expected = &case.camera["selection_result"];
        assert_eq!(s, (index(&expected["back"]), index(&expected["fwd"])), "{name}");
        let used = match case.camera["source_used"].as_str().unwrap() {
            "back" => s.0,
            _ => s.1,
        };
        assert_eq!(used, index(&case.camera["source_index"]), "{name}");
    }
    assert!(checked >= 36, "only {checked} examples");
}
