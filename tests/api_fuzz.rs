//! Seeded random mutations of valid REST requests: whatever a client sends, the answer is
//! a 200 whose maps hold finite depths >= 0 and confidences in [0, 1], or a 4xx whose JSON
//! error names the problem; never a 5xx, a dropped connection or a hang. (The extreme
//! numbers found two silent wrong answers: a camera at 1e308 m gave NaN depth with
//! confidence 1 under `fusion: none`, and an external depth of 3.4e38 m, scaled by the
//! poses' fit, an infinite one.)

mod api_support;

use std::time::Duration;

use api_support::*;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde_json::{Value, json};

/// Requests sent; each takes a few ms.
const REQUESTS: usize = 400;

/// Values a mutation puts anywhere.
fn anything() -> Vec<Value> {
    vec![
        json!(0),
        json!(-1),
        json!(1),
        json!(2),
        json!(0.5),
        json!(1e308),
        json!(-1e308),
        json!(5e-324),
        json!(4294967296u64),
        json!(u64::MAX),
        json!(i64::MIN),
        json!(""),
        json!("x"),
        json!("NaN"),
        json!("001"),
        json!(null),
        json!(true),
        json!([]),
        json!({}),
        json!([[]]),
        json!("AAAA"),
    ]
}

/// Numbers a mutation puts where a number is: the ends of what each field takes.
const EXTREMES: [f64; 12] = [1e308, -1e308, 1e15, 1e10, -1e10, 9.9e9, 1e-300, 5e-324, 0.0, -0.0, 1e6, 3.4e38];

/// A valid request: 3 frames of 48 x 36, a target with a source, maybe an
/// external proposal (with or without confidence) and one of the fusions.
fn valid(rng: &mut ChaCha8Rng) -> Value {
    let window = frames(48, 36, 3, 1);
    let mut r = request_json(&window);
    r["targets"] = json!([2]);
    r["options"]["fusion"] = json!(["classical", "none"][rng.random_range(0..2)]);
    r["options"]["scale_from"] = json!(["fusion", "poses", "combined"][rng.random_range(0..3)]);
    if rng.random_bool(0.5) {
        let depth: Vec<f32> = (0..48 * 36).map(|_| if rng.random_bool(0.2) { 0.0 } else { rng.random_range(0.5..5.0) }).collect();
        let mut proposal = json!({"target": 2, "depth": {"data": f32_b64(&depth), "width": 48, "height": 36}});
        if rng.random_bool(0.5) {
            proposal["confidence"] = json!({"data": f32_b64(&vec![0.7f32; 48 * 36]), "width": 48, "height": 36});
        }
        r["proposals"] = json!([proposal]);
    }
    r
}

/// JSON pointers of every value below `v`.
fn pointers(v: &Value, at: &str, out: &mut Vec<String>) {
    let children: Vec<(String, &Value)> = match v {
        Value::Object(m) => m.iter().map(|(k, x)| (format!("{at}/{k}"), x)).collect(),
        Value::Array(a) => a.iter().enumerate().map(|(i, x)| (format!("{at}/{i}"), x)).collect(),
        _ => vec![],
    };
    for (p, x) in children {
        out.push(p.clone());
        pointers(x, &p, out);
    }
}

/// One to three random edits of `r`: a value replaced (by anything, a number by an
/// extreme one or by itself scaled), removed, duplicated in its list, or wrapped in a list.
fn mutate(r: &mut Value, rng: &mut ChaCha8Rng) {
    for _ in 0..[1, 1, 1, 2, 3][rng.random_range(0..5)] {
        let mut all = Vec::new();
        pointers(r, "", &mut all);
        let at = &all[rng.random_range(0..all.len())];
        let (parent, key) = at.rsplit_once('/').unwrap();
        let old = r.pointer(at).unwrap().clone();
        let container = r.pointer_mut(parent).unwrap();
        let edit = rng.random_range(0..100);
        match container {
            Value::Object(m) if (50..65).contains(&edit) => {
                m.remove(key);
            }
            Value::Array(a) if (50..65).contains(&edit) => {
                a.remove(key.parse::<usize>().unwrap());
            }
            Value::Array(a) if (65..75).contains(&edit) => a.push(old),
            _ => {
                let new = match edit {
                    75..85 => json!([old]),
                    _ if old.is_number() && edit < 20 => json!(EXTREMES[rng.random_range(0..EXTREMES.len())]),
                    _ if old.is_number() && edit < 50 => json!(old.as_f64().unwrap() * rng.random_range(-3.0..3.0)),
                    _ => {
                        let mut values = anything();
                        values.swap_remove(rng.random_range(0..values.len()))
                    }
                };
                *r.pointer_mut(at).unwrap() = new;
            }
        }
    }
}

/// What is wrong with a 200's body, if anything: a float32 map that is not finite depth
/// >= 0 or confidence in [0, 1].
fn wrong_maps(body: &Value) -> Option<String> {
    for m in body["maps"].as_array()? {
        for (which, ok) in [("depth", (|v: f32| v.is_finite() && v >= 0.0) as fn(f32) -> bool), ("confidence", |v: f32| (0.0..=1.0).contains(&v))] {
            let map = &m[which];
            if map["encoding"] != "float32" {
                continue;
            }
            if let Some(v) = f32s(&b64(&map["data"])).into_iter().find(|&v| !ok(v)) {
                return Some(format!("{which} {v} in target {}", m["index"]));
            }
        }
    }
    None
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn random_requests_get_a_sound_answer_or_a_clear_4xx() {
    let server = start().await;
    let mut rng = ChaCha8Rng::seed_from_u64(7);
    let (mut answered, mut refused) = (0, 0);
    for i in 0..REQUESTS {
        let mut request = valid(&mut rng);
        if i > 0 {
            mutate(&mut request, &mut rng);
        }
        let said = format!("request {i}: {}", abridged(&request));
        let r = tokio::time::timeout(Duration::from_secs(30), server.post_json(&request)).await.unwrap_or_else(|_| panic!("no answer in 30 s: {said}"));
        let status = r.status().as_u16();
        let body: Value = r.json().await.unwrap_or_else(|e| panic!("{status}, not JSON ({e}): {said}"));
        match status {
            200 => {
                answered += 1;
                assert_eq!(wrong_maps(&body), None, "{said}");
            }
            400..=499 => {
                refused += 1;
                let message = body["error"]["message"].as_str().unwrap_or_default();
                assert!(message.len() > 10, "{status} with {body}: {said}");
            }
            _ => panic!("{status} {body}: {said}"),
        }
    }
    assert!(answered.min(refused) >= REQUESTS / 20, "too one-sided to test both: {answered} answered, {refused} refused");
    server.stop().await;
}

/// The request with its base64 strings cut short, for a failure message.
fn abridged(v: &Value) -> String {
    let mut v = v.clone();
    fn cut(v: &mut Value) {
        match v {
            Value::String(s) if s.len() > 40 => *s = format!("{}...", &s[..20]),
            Value::Object(m) => m.values_mut().for_each(cut),
            Value::Array(a) => a.iter_mut().for_each(cut),
            _ => {}
        }
    }
    cut(&mut v);
    v.to_string()
}
