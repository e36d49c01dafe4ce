//! The `onnx` flow backend against models whose output is known exactly: the models that
//! `scripts/make_test_flow_model.py` writes into `.deps/test-models/` (scripts/setup runs
//! it) compute a fixed 3x3 convolution of the two images, so the flow through
//! normalisation, padding, cropping and resizing is predicted here, independently, in f64.
//! Without the models or the ONNX Runtime library the tests fail and say to run
//! scripts/setup.

use std::path::{Path, PathBuf};
use std::sync::Barrier;

use flowdepth::Error;
use flowdepth::flow::FlowEstimator;
use flowdepth::flow::onnx::{OnnxFlow, OnnxFlowOptions};
use flowdepth::grid::{FlowField, Grid, RgbImage};
use serde_json::{Value, json};

const TOL: f64 = 1e-5;

fn models_dir() -> PathBuf {
    let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join(".deps/test-models");
    assert!(
        dir.join("models.json").is_file(),
        "the ONNX test models are missing from {}: run scripts/setup (it runs scripts/make_test_flow_model.py)",
        dir.display()
    );
    dir
}

fn manifest() -> Value {
    serde_json::from_slice(&std::fs::read(models_dir().join("models.json")).unwrap()).unwrap()
}

/// A model copied into a fresh folder with `sidecar` written beside it as `<model>.json`.
struct Staged {
    _dir: tempfile::TempDir,
    model: PathBuf,
}

fn stage(model: &str, sidecar: &Value) -> Staged {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join(format!("{model}.onnx"));
    std::fs::copy(models_dir().join(format!("{model}.onnx")), &path).unwrap();
    std::fs::write(dir.path().join(format!("{model}.onnx.json")), serde_json::to_vec_pretty(sidecar).unwrap()).unwrap();
    Staged { _dir: dir, model: path }
}

fn load(staged: &Staged, sessions: usize) -> OnnxFlow {
    let options = OnnxFlowOptions { sessions, intra_threads: 1, ..Default::default() };
    OnnxFlow::load(&staged.model, &options).unwrap_or_else(|e| panic!("{e} (if a file is missing: run scripts/setup)"))
}

fn load_err(model: &Path, options: &OnnxFlowOptions) -> String {
    match OnnxFlow::load(model, options) {
        Ok(_) => panic!("{} loaded but should have been rejected", model.display()),
        Err(e) => e.to_string(),
    }
}

/// Deterministic pseudo-random image (xorshift), all 256 values likely.
fn image(width: usize, height: usize, seed: u64) -> RgbImage {
    let mut s = seed.wrapping_mul(0x9E37_79B9_7F4A_7C15) | 1;
    let mut next = || {
        s ^= s << 13;
        s ^= s >> 7;
        s ^= s << 17;
        (s >> 24) as u8
    };
    let data = (0..width * height).map(|_| [next(), next(), next()]).collect();
    Grid { width, height, data }
}

// ---------- the reference, in f64, written from the sidecar documentation ----------

struct Reference {
    color: &'static str,
    scale: f64,
    mean: Vec<f64>,
    std: Vec<f64>,
    pad_multiple: usize,
    pad_mode: &'static str,
    centre: bool,
    input_size: Option<(usize, usize)>,
    flow_scale: f64,
    weight: Vec<Vec<Vec<Vec<f64>>>>,
    bias: Vec<f64>,
}

impl Reference {
    fn new(model: &str, sidecar: &Value) -> Reference {
        let m = &manifest()[model];
        let weight: Vec<Vec<Vec<Vec<f64>>>> = serde_json::from_value(m["weight"].clone()).unwrap();
        let bias: Vec<f64> = serde_json::from_value(m["bias"].clone()).unwrap();
        let get = |k: &str| sidecar.get(k).cloned();
        let color = match get("color").as_ref().and_then(Value::as_str) {
            None | Some("rgb") => "rgb",
            Some("bgr") => "bgr",
            Some("grey") => "grey",
            Some(other) => panic!("{other}"),
        };
        let list = |k: &str| -> Vec<f64> { get(k).map(|v| serde_json::from_value(v).unwrap()).unwrap_or_default() };
        Reference {
            color,
            scale: get("scale").and_then(|v| v.as_f64()).unwrap_or(1.0),
            mean: list("mean"),
            std: list("std"),
            pad_multiple: get("pad_multiple").and_then(|v| v.as_u64()).unwrap_or(1) as usize,
            pad_mode: if get("pad_mode").as_ref().and_then(Value::as_str) == Some("zero") {
                "zero"
            } else {
                "replicate"
            },
            centre: get("pad_anchor").as_ref().and_then(Value::as_str) == Some("centre"),
            input_size: get("input_size")
                .map(|s| (s["width"].as_u64().unwrap() as usize, s["height"].as_u64().unwrap() as usize)),
            flow_scale: get("flow_scale").and_then(|v| v.as_f64()).unwrap_or(1.0),
            weight,
            bias,
        }
    }

    fn channels(&self) -> usize {
        if self.color == "grey" { 1 } else { 3 }
    }

    /// Normalised model-size planes of `img` (channels x mh x mw).
    fn planes(&self, img: &RgbImage, mw: usize, mh: usize) -> Vec<Vec<f64>> {
        let (w, h) = (img.width, img.height);
        let raw = |r: usize, c: usize, k: usize| img.data[r * w + c][k] as f64;
        let sample = |x: usize, y: usize, k: usize| -> f64 {
            if (mw, mh) == (w, h) {
                return raw(y, x, k);
            }
            bilinear(x, y, mw, mh, w, h, |r, c| raw(r, c, k))
        };
        let mut out = vec![vec![0.0; mw * mh]; self.channels()];
        for y in 0..mh {
            for x in 0..mw {
                let rgb = [sample(x, y, 0), sample(x, y, 1), sample(x, y, 2)];
                let vals = match self.color {
                    "rgb" => rgb.to_vec(),
                    "bgr" => vec![rgb[2], rgb[1], rgb[0]],
                    _ => vec![0.299 * rgb[0] + 0.587 * rgb[1] + 0.114 * rgb[2]],
                };
                for (c, v) in vals.into_iter().enumerate() {
                    let pick = |l: &[f64], d: f64| {
                        if l.is_empty() {
                            d
                        } else if l.len() == 1 {
                            l[0]
                        } else {
                            l[c]
                        }
                    };
                    out[c][y * mw + x] = (v * self.scale - pick(&self.mean, 0.0)) / pick(&self.std, 1.0);
                }
            }
        }
        out
    }

    fn flow(&self, target: &RgbImage, source: &RgbImage) -> Vec<[f64; 2]> {
        let (w, h) = (target.width, target.height);
        let (mw, mh) = self.input_size.unwrap_or((w, h));
        let m = self.pad_multiple;
        let (pw, ph) = (mw.div_ceil(m) * m, mh.div_ceil(m) * m);
        let (ox, oy) = if self.centre { ((pw - mw) / 2, (ph - mh) / 2) } else { (0, 0) };
        // The padded 2C-channel tensor the model sees.
        let mut stacked: Vec<Vec<f64>> = Vec::new();
        for img in [target, source] {
            for plane in self.planes(img, mw, mh) {
                let mut padded = vec![0.0; pw * ph];
                for py in 0..ph {
                    for px in 0..pw {
                        let inside = px >= ox && px < ox + mw && py >= oy && py < oy + mh;
                        padded[py * pw + px] = if inside {
                            plane[(py - oy) * mw + (px - ox)]
                        } else if self.pad_mode == "zero" {
                            0.0
                        } else {
                            let cx = (px as i64 - ox as i64).clamp(0, mw as i64 - 1) as usize;
                            let cy = (py as i64 - oy as i64).clamp(0, mh as i64 - 1) as usize;
                            plane[cy * mw + cx]
                        };
                    }
                }
                stacked.push(padded);
            }
        }
        // ONNX Conv, 3x3, zero padding 1, cropped to the content.
        let at = |c: usize, y: i64, x: i64| -> f64 {
            if y < 0 || x < 0 || y >= ph as i64 || x >= pw as i64 {
                0.0
            } else {
                stacked[c][y as usize * pw + x as usize]
            }
        };
        let mut model_flow = vec![[0.0; 2]; mw * mh];
        for y in 0..mh {
            for x in 0..mw {
                let (yy, xx) = ((y + oy) as i64, (x + ox) as i64);
                for (k, value) in model_flow[y * mw + x].iter_mut().enumerate() {
                    let mut sum = self.bias[k];
                    for (c, kernel) in self.weight[k].iter().enumerate() {
                        for (i, row) in kernel.iter().enumerate() {
                            for (j, weight) in row.iter().enumerate() {
                                sum += weight * at(c, yy + i as i64 - 1, xx + j as i64 - 1);
                            }
                        }
                    }
                    *value = sum * self.flow_scale;
                }
            }
        }
        if (mw, mh) == (w, h) {
            return model_flow;
        }
        let mut out = vec![[0.0; 2]; w * h];
        for y in 0..h {
            for x in 0..w {
                for k in 0..2 {
                    let v = bilinear(x, y, w, h, mw, mh, |r, c| model_flow[r * mw + c][k]);
                    out[y * w + x][k] = v * if k == 0 { w as f64 / mw as f64 } else { h as f64 / mh as f64 };
                }
            }
        }
        out
    }
}

/// Bilinear sample for output pixel (x, y) of an `ow` x `oh` resize of an `iw` x `ih`
/// raster: half-pixel centres, positions clamped to the raster.
fn bilinear(x: usize, y: usize, ow: usize, oh: usize, iw: usize, ih: usize, f: impl Fn(usize, usize) -> f64) -> f64 {
    let pos = |i: usize, o: usize, n: usize| ((i as f64 + 0.5) * n as f64 / o as f64 - 0.5).clamp(0.0, (n - 1) as f64);
    let (sx, sy) = (pos(x, ow, iw), pos(y, oh, ih));
    let (x0, y0) = (sx.floor() as usize, sy.floor() as usize);
    let (x1, y1) = ((x0 + 1).min(iw - 1), (y0 + 1).min(ih - 1));
    let (fx, fy) = (sx - x0 as f64, sy - y0 as f64);
    let top = f(y0, x0) * (1.0 - fx) + f(y0, x1) * fx;
    let bottom = f(y1, x0) * (1.0 - fx) + f(y1, x1) * fx;
    top * (1.0 - fy) + bottom * fy
}

fn assert_flow_matches(got: &FlowField, want: &[[f64; 2]], width: usize, height: usize, what: &str) {
    assert_eq!((got.width, got.height), (width, height), "{what}: flow size");
    let mut worst = (0.0f64, 0usize);
    for (i, (g, w)) in got.data.iter().zip(want).enumerate() {
        for k in 0..2 {
            let err = (g[k] as f64 - w[k]).abs();
            if err > worst.0 {
                worst = (err, i);
            }
        }
    }
    let i = worst.1;
    assert!(
        worst.0 <= TOL,
        "{what}: flow differs by {:.3e} at (row {}, col {}): got {:?}, want {:?}",
        worst.0,
        i / width,
        i % width,
        got.data[i],
        want[i]
    );
    // The flow is not trivial: it varies, and its magnitude is well above the tolerance.
    let spread = want.iter().map(|f| f[0]).fold(f64::NEG_INFINITY, f64::max)
        - want.iter().map(|f| f[0]).fold(f64::INFINITY, f64::min);
    assert!(spread > 0.1, "{what}: degenerate test flow (spread {spread})");
}

fn sidecar(extra: Value) -> Value {
    let mut s = json!({"inputs": {"target": "image1", "source": "image2"}});
    s.as_object_mut().unwrap().extend(extra.as_object().unwrap().clone());
    s
}

fn imagenet() -> Value {
    json!({"scale": 1.0 / 255.0, "mean": [0.485, 0.456, 0.406], "std": [0.229, 0.224, 0.225]})
}

// ---------- exact output ----------

#[test]
fn exact_flow_with_padding_on_an_odd_size() {
    let (w, h) = (37, 23); // padded to 40 x 24
    let (t, s) = (image(w, h, 1), image(w, h, 2));
    let cases = [
        ("linear_flow", {
            let mut s = sidecar(imagenet());
            s["pad_multiple"] = json!(8);
            s
        }),
        (
            "linear_flow",
            sidecar(
                json!({"pad_multiple": 8, "pad_mode": "zero", "pad_anchor": "centre", "color": "bgr", "scale": 0.0078125, "mean": [1.0], "std": [1.0], "output": "flow", "flow_scale": 20.0}),
            ),
        ),
        (
            "linear_flow",
            sidecar(
                json!({"pad_multiple": 16, "pad_anchor": "centre", "scale": 2.0 / 255.0, "mean": [1.0, 0.5, 1.5], "std": [1.0, 0.5, 2.0]}),
            ),
        ),
        ("linear_flow", sidecar(json!({}))),
        (
            "linear_flow_grey",
            sidecar(json!({"pad_multiple": 8, "color": "grey", "scale": 1.0 / 255.0, "mean": [0.5], "std": [0.25]})),
        ),
    ];
    for (model, sc) in &cases {
        let staged = stage(model, sc);
        let flow = load(&staged, 1);
        let got = flow.estimate(&t, &s, None).unwrap();
        let want = Reference::new(model, sc).flow(&t, &s);
        assert_flow_matches(&got, &want, w, h, &format!("{model} with {sc}"));
    }
}

#[test]
fn padding_changes_the_border_flow() {
    // The same image, replicate vs zero padding: the two differ near the padded edges only
    // (so the tests above do see the padding).
    let (w, h) = (21, 13);
    let (t, s) = (image(w, h, 3), image(w, h, 4));
    let a = load(&stage("linear_flow", &sidecar(json!({"pad_multiple": 8, "scale": 0.01}))), 1)
        .estimate(&t, &s, None)
        .unwrap();
    let b = load(&stage("linear_flow", &sidecar(json!({"pad_multiple": 8, "scale": 0.01, "pad_mode": "zero"}))), 1)
        .estimate(&t, &s, None)
        .unwrap();
    let differs = |r: usize, c: usize| {
        let (x, y) = (a.get(r, c), b.get(r, c));
        (x[0] - y[0]).abs() > 1e-4 || (x[1] - y[1]).abs() > 1e-4
    };
    assert!(differs(h - 1, 5) && differs(4, w - 1), "bottom and right edges see the padding");
    assert!(!differs(0, 5) && !differs(5, 0) && !differs(6, 10), "top, left and inside do not");
}

#[test]
fn fixed_input_size_resizes_and_rescales_the_flow() {
    let fixed = manifest()["linear_flow_fixed"].clone();
    let (fw, fh) = (fixed["width"].as_u64().unwrap() as usize, fixed["height"].as_u64().unwrap() as usize);
    let mut fixed_sidecar = sidecar(imagenet());
    fixed_sidecar["input_size"] = json!({"width": fw, "height": fh});
    // A model with a fixed size, downscaling (61 x 37 -> 24 x 16) and upscaling (13 x 9).
    let flow = load(&stage("linear_flow_fixed", &fixed_sidecar), 1);
    for (w, h) in [(61, 37), (13, 9), (fw, fh)] {
        let (t, s) = (image(w, h, 5), image(w, h, 6));
        let got = flow.estimate(&t, &s, None).unwrap();
        let want = Reference::new("linear_flow_fixed", &fixed_sidecar).flow(&t, &s);
        assert_flow_matches(&got, &want, w, h, &format!("fixed {fw}x{fh} model on {w}x{h}"));
    }
    // A dynamic model with input_size and padding: 45 x 29 -> 30 x 18 -> padded 32 x 24.
    let sc = sidecar(
        json!({"input_size": {"width": 30, "height": 18}, "pad_multiple": 8, "pad_anchor": "centre", "scale": 0.01}),
    );
    let (t, s) = (image(45, 29, 7), image(45, 29, 8));
    let got = load(&stage("linear_flow", &sc), 1).estimate(&t, &s, None).unwrap();
    assert_flow_matches(&got, &Reference::new("linear_flow", &sc).flow(&t, &s), 45, 29, "input_size 30x18 on 45x29");
    // Constant images: the model's flow is constant, and comes back scaled by W/30, H/18.
    let flat = |v: u8| Grid { width: 45, height: 29, data: vec![[v, v, v]; 45 * 29] };
    let got = load(&stage("linear_flow", &sc), 1).estimate(&flat(200), &flat(100), None).unwrap();
    let want = Reference::new("linear_flow", &sc).flow(&flat(200), &flat(100));
    let centre = want[14 * 45 + 22];
    assert!(
        (got.get(14, 22)[0] as f64 - centre[0]).abs() <= TOL && (got.get(14, 22)[1] as f64 - centre[1]).abs() <= TOL
    );
}

#[test]
fn a_fixed_size_model_needs_input_size_and_the_right_one() {
    let staged = stage("linear_flow_fixed", &sidecar(json!({})));
    let err = load_err(&staged.model, &OnnxFlowOptions::default());
    assert!(err.contains("fixed size 24x16") && err.contains("input_size"), "{err}");
    let staged =
        stage("linear_flow_fixed", &sidecar(json!({"input_size": {"width": 24, "height": 16}, "pad_multiple": 16})));
    let err = load_err(&staged.model, &OnnxFlowOptions::default());
    assert!(
        err.contains("fixed size 24x16") && err.contains("input_size 24x16 padded to a multiple of 16 is 32x16"),
        "{err}"
    );
}

// ---------- rejection at load ----------

#[test]
fn models_that_do_not_match_the_sidecar_are_rejected() {
    let base = sidecar(json!({}));
    let cases: [(&str, Value, &[&str]); 6] = [
        ("bad_one_input", base.clone(), &["1 input(s)", "`image1`", "exactly 2"]),
        ("bad_three_channels", base.clone(), &["output `flow`", "3 channels", "a flow has 2"]),
        ("linear_flow", sidecar(json!({"color": "grey"})), &["3 channel(s)", "grey"]),
        (
            "linear_flow",
            json!({"inputs": {"target": "left", "source": "image2"}}),
            &["target input `left`", "`image1`, `image2`"],
        ),
        ("linear_flow", sidecar(json!({"output": 2})), &["output index 2", "1 output(s)"]),
        ("linear_flow", sidecar(json!({"output_batch": false})), &["rank 4", "2xHxW"]),
    ];
    for (model, sc, needles) in cases {
        let staged = stage(model, &sc);
        let err = load_err(&staged.model, &OnnxFlowOptions::default());
        assert!(err.contains(&format!("{model}.onnx")), "{err}");
        assert!(err.contains("does not match its sidecar"), "{err}");
        for needle in needles {
            assert!(err.contains(needle), "{model} with {sc}: `{needle}` not in: {err}");
        }
    }
}

#[test]
fn a_missing_model_file_is_a_clear_error() {
    let dir = tempfile::tempdir().unwrap();
    let missing = dir.path().join("raft.onnx");
    match OnnxFlow::load(&missing, &OnnxFlowOptions::default()) {
        Err(Error::File { path, message }) => {
            assert_eq!(path, missing);
            assert!(message.contains("not found"), "{message}");
        }
        other => panic!("{other:?}"),
    }
}

#[test]
fn a_corrupt_model_file_is_a_clear_error() {
    let staged = stage("linear_flow", &sidecar(json!({})));
    let mut bytes = vec![0u8; 4096];
    let mut s = 0x1234_5678_u32;
    for b in &mut bytes {
        s = s.wrapping_mul(1_664_525).wrapping_add(1_013_904_223);
        *b = (s >> 24) as u8;
    }
    std::fs::write(&staged.model, &bytes).unwrap();
    let err = OnnxFlow::load(&staged.model, &OnnxFlowOptions::default()).unwrap_err();
    assert!(matches!(err, Error::File { .. }), "{err:?}");
    let msg = err.to_string();
    assert!(msg.contains("linear_flow.onnx") && msg.contains("ONNX Runtime cannot open this ONNX flow model"), "{msg}");
    // An empty file too.
    std::fs::write(&staged.model, b"").unwrap();
    let msg = load_err(&staged.model, &OnnxFlowOptions::default());
    assert!(msg.contains("cannot open this ONNX flow model"), "{msg}");
}

#[test]
fn a_missing_sidecar_or_one_with_unknown_keys_is_rejected() {
    let staged = stage("linear_flow", &sidecar(json!({"pad_multipel": 8})));
    let err = load_err(&staged.model, &OnnxFlowOptions::default());
    assert!(err.contains("linear_flow.onnx.json") && err.contains("unknown field `pad_multipel`"), "{err}");
    let staged = stage("linear_flow", &json!({"inputs": {"target": "image1", "source": "image2", "extra": "x"}}));
    let err = load_err(&staged.model, &OnnxFlowOptions::default());
    assert!(err.contains("inputs") && err.contains("unknown field `extra`"), "{err}");
    let staged = stage("linear_flow", &sidecar(json!({"std": [0.5, 0.0, 0.5]})));
    let err = load_err(&staged.model, &OnnxFlowOptions::default());
    assert!(err.contains("std") && err.contains("non-zero"), "{err}");
    // No sidecar at all.
    std::fs::remove_file(staged.model.with_extension("onnx.json")).unwrap();
    let err = load_err(&staged.model, &OnnxFlowOptions::default());
    assert!(err.contains("linear_flow.onnx.json") && err.contains("sidecar"), "{err}");
    // An explicit sidecar elsewhere, and the `<stem>.json` form.
    let other = tempfile::NamedTempFile::new().unwrap();
    std::fs::write(other.path(), serde_json::to_vec(&sidecar(json!({"pad_multiple": 4}))).unwrap()).unwrap();
    let flow =
        OnnxFlow::load(&staged.model, &OnnxFlowOptions { config: Some(other.path().into()), ..Default::default() })
            .unwrap();
    assert_eq!(flow.config().pad_multiple, 4);
    std::fs::write(
        staged.model.with_extension("json"),
        serde_json::to_vec(&sidecar(json!({"pad_multiple": 2}))).unwrap(),
    )
    .unwrap();
    assert_eq!(OnnxFlow::load(&staged.model, &OnnxFlowOptions::default()).unwrap().config().pad_multiple, 2);
}

#[test]
fn a_missing_runtime_library_is_an_error_not_a_panic() {
    let staged = stage("linear_flow", &sidecar(json!({})));
    let missing = PathBuf::from("/nonexistent/onnxruntime/libonnxruntime.so");
    let options = OnnxFlowOptions { onnxruntime_lib: Some(missing.clone()), ..Default::default() };
    let err = OnnxFlow::load(&staged.model, &options).unwrap_err();
    let msg = err.to_string();
    assert!(matches!(err, Error::File { ref path, .. } if *path == missing), "{err:?}");
    assert!(msg.contains("ONNX Runtime library not found") && msg.contains("scripts/setup"), "{msg}");
    // A file that is not a shared library: an error whether or not the real runtime was
    // already loaded by another test in this process.
    let not_a_library = staged.model.with_extension("onnx.json");
    let result = std::panic::catch_unwind(|| flowdepth::onnx_runtime::init(Some(&not_a_library)).map(|_| ()));
    let err = result.expect("no panic").unwrap_err().to_string();
    assert!(err.contains("linear_flow.onnx.json"), "{err}");
}

// ---------- run time ----------

#[test]
fn the_session_pool_serves_several_threads_at_once() {
    let sc = sidecar(json!({"pad_multiple": 8, "scale": 0.01, "mean": [1.0]}));
    let reference = Reference::new("linear_flow", &sc);
    for sessions in [2, 1] {
        let staged = stage("linear_flow", &sc);
        let flow = load(&staged, sessions);
        assert_eq!(flow.sessions(), sessions);
        let threads = 3;
        let barrier = Barrier::new(threads);
        std::thread::scope(|scope| {
            for k in 0..threads {
                let (flow, barrier, reference) = (&flow, &barrier, &reference);
                scope.spawn(move || {
                    let (w, h) = (29 + 4 * k, 17 + 2 * k);
                    let (t, s) = (image(w, h, 10 + k as u64), image(w, h, 20 + k as u64));
                    let want = reference.flow(&t, &s);
                    barrier.wait();
                    for round in 0..4 {
                        let got = flow.estimate(&t, &s, None).unwrap();
                        assert_flow_matches(
                            &got,
                            &want,
                            w,
                            h,
                            &format!("thread {k} round {round}, {sessions} session(s)"),
                        );
                    }
                });
            }
        });
    }
}

#[test]
fn mismatched_images_are_invalid_input() {
    let flow = load(&stage("linear_flow", &sidecar(json!({}))), 1);
    let err = flow.estimate(&image(10, 8, 1), &image(10, 9, 2), None).unwrap_err();
    assert!(matches!(err, Error::InvalidInput { .. }), "{err:?}");
    assert_eq!(flow.name(), "onnx");
    assert_eq!(flow.output_name(), "flow");
}
