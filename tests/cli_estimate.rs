//! `flowdepth estimate` end to end on windows built from the golden cases, and its
//! handling of bad input.

mod common;

use std::path::{Path, PathBuf};
use std::process::Command;

use common::{GoldenCase, rows4};
use flowdepth::camera::{Pose, pose_to_rows, rotation_error_deg, translation_direction_error_deg};
use flowdepth::io::{flo::write_flo, image::write_png_rgb, npy::read_npy_map};
use serde_json::{Value, json};

fn flowdepth(args: &[&str]) -> std::process::Output {
    Command::new(env!("CARGO_BIN_EXE_flowdepth")).args(args).env("FLOWDEPTH_THREADS", "2").output().unwrap()
}

fn intrinsics(case: &GoldenCase, key: &str) -> Value {
    let k = case.intrinsics(key);
    json!({"fx": k.fx, "fy": k.fy, "cx": k.cx, "cy": k.cy})
}

/// A two-frame window (target and its golden source) in `dir`, with the golden flow in
/// `dir/flow`; the source's c2w is chosen so that inv(c2w_s) c2w_t = `t_ts`.
fn two_view_window(case: &GoldenCase, dir: &Path, t_ts: &Pose, refine: bool) -> PathBuf {
    let c2w_t = case.window_c2w()[case.camera["target_index"].as_u64().unwrap() as usize];
    let c2w_s = c2w_t * t_ts.inverse();
    std::fs::create_dir_all(dir.join("img")).unwrap();
    std::fs::create_dir_all(dir.join("flow")).unwrap();
    write_png_rgb(dir.join("img/target.png"), &case.image("image_target.u8")).unwrap();
    write_png_rgb(dir.join("img/source.png"), &case.image("image_source.u8")).unwrap();
    write_flo(dir.join("flow/target_source.flo"), &case.flow()).unwrap();
    let manifest = json!({
        "frames": [
            {"name": "target", "image": "img/target.png", "intrinsics": intrinsics(case, "K_target"), "c2w": pose_to_rows(&c2w_t)},
            {"name": "source", "image": "img/source.png", "intrinsics": intrinsics(case, "K_source"), "c2w": pose_to_rows(&c2w_s)},
        ],
        "targets": ["target"],
        "options": {"min_baseline_m": 0.01, "sigma": case.sigma(), "refine": refine}
    });
    let path = dir.join("window.json");
    std::fs::write(&path, serde_json::to_vec_pretty(&manifest).unwrap()).unwrap();
    path
}

/// Whether `schemas/window.schema.json` accepts a manifest.
fn schema_accepts(manifest: &Value) -> bool {
    let schema: Value = serde_json::from_slice(&std::fs::read(Path::new(env!("CARGO_MANIFEST_DIR")).join("schemas/window.schema.json")).unwrap()).unwrap();
    jsonschema::validator_for(&schema).unwrap().is_valid(manifest)
}

fn run_estimate(window: &Path, out: &Path) -> std::process::Output {
    let flow_dir = window.parent().unwrap().join("flow");
    flowdepth(&["estimate", "--window", window.to_str().unwrap(), "--out", out.to_str().unwrap(), "--flow-dir", flow_dir.to_str().unwrap(), "--fusion", "none"])
}

#[test]
fn outputs_equal_the_golden_proposals() {
    for name in ["case1_kitti_forward", "case2_indoor_sideways", "case3_kitti_wrong_pose"] {
        let case = GoldenCase::load(name);
        let tmp = tempfile::tempdir().unwrap();
        let input = case.pose(&case.camera["T_ts_input"]);
        let window = two_view_window(&case, &tmp.path().join("in"), &input, false);
        let manifest: Value = serde_json::from_slice(&std::fs::read(&window).unwrap()).unwrap();
        assert!(schema_accepts(&manifest), "{name}: the schema rejects a manifest the CLI accepts");
        let out = tmp.path().join("out");
        let run = run_estimate(&window, &out);
        assert!(run.status.success(), "{name}: {}", String::from_utf8_lossy(&run.stderr));
        let depth = read_npy_map(out.join("target.depth.npy")).unwrap();
        let conf = read_npy_map(out.join("target.conf.npy")).unwrap();
        let (gd, gc) = (case.map("proposal_depth.f32"), case.map("proposal_conf.f32"));
        let mut same_validity = 0;
        for i in 0..gd.len() {
            let (d, g) = (depth.data[i] as f64, gd.data[i] as f64);
            same_validity += usize::from((d > 0.0) == (g > 0.0));
            if d > 0.0 && g > 0.0 {
                assert!((d - g).abs() <= 1e-5 * g, "{name} pixel {i}: depth {d} vs {g}");
                assert!((conf.data[i] - gc.data[i]).abs() <= 1e-6, "{name} pixel {i}: confidence");
            }
        }
        assert!(same_validity as f64 >= 0.999 * gd.len() as f64, "{name}: validity differs");
        assert!(out.join("target.viz.png").is_file());
        let results: Value = serde_json::from_slice(&std::fs::read(out.join("results.json")).unwrap()).unwrap();
        let target = &results["targets"][0];
        assert_eq!(target["sources"][0]["name"], "source");
        assert!(target["timings"]["total_ms"].as_f64().unwrap() > 0.0);
        // The pose the layer used is the pose of the window.
        let used = common::matrix4(&target["sources"][0]["t_ts_used"]);
        assert!((used - input.to_homogeneous()).abs().max() < 1e-12, "{name}");
    }
}

#[test]
fn refinement_in_the_cli_recovers_the_wrong_pose_of_case3() {
    let case = GoldenCase::load("case3_kitti_wrong_pose");
    let tmp = tempfile::tempdir().unwrap();
    let input = case.pose(&case.camera["T_ts_input"]);
    let truth = case.pose(&case.camera["T_ts_true"]);
    let window = two_view_window(&case, &tmp.path().join("in"), &input, true);
    let out = tmp.path().join("out");
    let run = run_estimate(&window, &out);
    assert!(run.status.success(), "{}", String::from_utf8_lossy(&run.stderr));
    let results: Value = serde_json::from_slice(&std::fs::read(out.join("results.json")).unwrap()).unwrap();
    let source = &results["targets"][0]["sources"][0];
    let refined = flowdepth::camera::pose_from_rows(&rows4(&source["t_ts_used"]), "t_ts_used").unwrap();
    assert!(rotation_error_deg(&refined, &truth) <= 0.1);
    assert!(translation_direction_error_deg(&refined, &truth) <= 1.0);
    let r = &source["refinement"];
    assert!(r["objective_after"].as_f64().unwrap() > r["objective_before"].as_f64().unwrap());
    // With the refined pose the proposal is the true depth times |t_input| / |t_true|.
    let depth = read_npy_map(out.join("target.depth.npy")).unwrap();
    let gt = case.map("depth_gt.f32");
    let scale = input.translation.vector.norm() / truth.translation.vector.norm();
    let within = depth.data.iter().zip(&gt.data).filter(|(d, g)| ((**d as f64) - scale * **g as f64).abs() < 1e-3 * scale * **g as f64).count();
    assert!(within as f64 >= 0.99 * gt.len() as f64, "only {within} pixels match the scaled ground truth");
}

/// Runs `estimate` on a broken copy of the case-1 window; expects exit code 2, a one-line
/// message containing `expect`, and no output files.
fn assert_rejected(break_it: impl FnOnce(&Path, &mut Value), expect: &str) {
    let case = GoldenCase::load("case1_kitti_forward");
    let tmp = tempfile::tempdir().unwrap();
    let input = case.pose(&case.camera["T_ts_input"]);
    let window = two_view_window(&case, &tmp.path().join("in"), &input, false);
    let mut manifest: Value = serde_json::from_slice(&std::fs::read(&window).unwrap()).unwrap();
    break_it(window.parent().unwrap(), &mut manifest);
    if !manifest.is_null() {
        std::fs::write(&window, serde_json::to_vec(&manifest).unwrap()).unwrap();
    }
    let out = tmp.path().join("out");
    let run = run_estimate(&window, &out);
    let stderr = String::from_utf8_lossy(&run.stderr);
    assert_eq!(run.status.code(), Some(2), "{expect}: {stderr}");
    assert!(stderr.contains(expect), "expected '{expect}' in: {stderr}");
    assert_eq!(stderr.trim_end().lines().count(), 1, "not one line: {stderr}");
    let leftovers: Vec<_> = std::fs::read_dir(&out).map(|d| d.map(|e| e.unwrap().path()).collect()).unwrap_or_default();
    assert!(leftovers.is_empty(), "{expect}: partial outputs {leftovers:?}");
}

#[test]
fn the_schema_rejects_what_the_loader_rejects() {
    let case = GoldenCase::load("case1_kitti_forward");
    let tmp = tempfile::tempdir().unwrap();
    let window = two_view_window(&case, tmp.path(), &case.pose(&case.camera["T_ts_input"]), true);
    let good: Value = serde_json::from_slice(&std::fs::read(&window).unwrap()).unwrap();
    assert!(schema_accepts(&good));
    let mut poses = good.clone();
    poses["options"]["scale_from"] = json!("poses");
    assert!(schema_accepts(&poses));
    let breaks: [fn(&mut Value); 7] = [
        |m| m["frames"][0]["intrinsics"]["fz"] = json!(1.0),
        |m| m["frames"][0]["intrinsics"]["fx"] = json!(-5.0),
        |m| { m["frames"][1].as_object_mut().unwrap().remove("c2w"); },
        |m| m["frames"][1]["w2c"] = m["frames"][1]["c2w"].clone(),
        |m| m["options"]["scene"] = json!("underwater"),
        |m| m["options"]["scale_from"] = json!("gps"),
        |m| m["frames"][0]["c2w"][3] = json!([0, 0, 1]),
    ];
    for (i, b) in breaks.iter().enumerate() {
        let mut m = good.clone();
        b(&mut m);
        assert!(!schema_accepts(&m), "break {i} passes the schema");
    }
}

#[test]
fn bad_input_is_a_one_line_error_with_exit_code_2_and_no_outputs() {
    assert_rejected(|dir, m| {
        std::fs::write(dir.join("window.json"), b"{\"frames\": [").unwrap();
        *m = Value::Null;
    }, "window.json: invalid JSON");
    assert_rejected(|dir, m| {
        std::fs::write(dir.join("window.json"), format!("{m}\n{{\"frames\": []}}")).unwrap();
        *m = Value::Null;
    }, "window.json: invalid JSON: trailing characters at line 2 column 1");
    assert_rejected(|_, m| m["frames"][1]["image"] = json!("img/missing.png"), "img/missing.png: file not found");
    assert_rejected(|dir, _| std::fs::write(dir.join("img/source.png"), b"not a png").unwrap(), "img/source.png:");
    assert_rejected(
        |dir, _| write_png_rgb(dir.join("img/source.png"), &flowdepth::grid::Grid::filled(8, 6, [90u8; 3])).unwrap(),
        "frames[1].image: 8x6, but frames[0] is",
    );
    assert_rejected(|_, m| m["frames"][0]["intrinsics"]["fz"] = json!(1.0), "frames[0].intrinsics.fz: unknown field `fz`");
    assert_rejected(|_, m| m["frames"][0]["intrinsics"]["fx"] = json!(-5.0), "frames[0].intrinsics.fx: focal length must be positive");
    assert_rejected(|_, m| m["frames"][0]["intrinsics"]["fx"] = json!(0.6), "frames[0].intrinsics.fx: fx = 0.6 gives a 179.");
    assert_rejected(|_, m| m["frames"][1]["intrinsics"]["cy"] = json!(-3.0), "frames[1].intrinsics: principal point (");
    assert_rejected(|_, m| m["frames"][1]["c2w"][0][1] = json!(0.5), "frames[1].c2w: rotation is not orthonormal");
    assert_rejected(|_, m| { m["frames"][1].as_object_mut().unwrap().remove("c2w"); }, "frames[1].c2w: missing");
    assert_rejected(|_, m| m["targets"] = json!(["nope"]), "targets[0]: no frame is named 'nope'");
    assert_rejected(|_, m| m["options"]["min_baseline_m"] = json!(50.0), "has no source");
    assert_rejected(|_, m| m["options"]["sigma"] = json!(0.0), "options.sigma");
    assert_rejected(|_, m| m["options"]["scale_from"] = json!("gps"), "options.scale_from: unknown variant `gps`");
    assert_rejected(|_, m| m["frames"][1]["name"] = json!("target"), "frames[1].name: 'target' is also the name of frames[0]");
    assert_rejected(|dir, _| std::fs::remove_file(dir.join("flow/target_source.flo")).unwrap(), "no flow for target -> source: expected target_source.flo, target_source.npy or target_source.png");
    assert_rejected(|dir, _| {
        let small = flowdepth::grid::Grid::filled(10, 10, [0.0f32, 0.0]);
        write_flo(dir.join("flow/target_source.flo"), &small).unwrap();
    }, "flow is 10x10 but frame 'target' is 208x64");
    assert_rejected(|dir, _| std::fs::write(dir.join("flow/target_source.flo"), b"PIEH").unwrap(), "target_source.flo:");
    assert_rejected(|dir, _| {
        let mut flow = GoldenCase::load("case1_kitti_forward").flow();
        flow.data[208 * 3 + 5][1] = f32::NAN;
        std::fs::remove_file(dir.join("flow/target_source.flo")).unwrap();
        flowdepth::io::npy::write_npy_flow(dir.join("flow/target_source.npy"), &flow).unwrap();
    }, "flow[target -> source]: flow at row 3, column 5 is not finite");
}

#[test]
fn flow_command_writes_the_flow_and_its_picture() {
    let case = GoldenCase::load("case1_kitti_forward");
    let tmp = tempfile::tempdir().unwrap();
    let (a, b) = (tmp.path().join("a.png"), tmp.path().join("b.png"));
    write_png_rgb(&a, &case.image("image_target.u8")).unwrap();
    write_png_rgb(&b, &case.image("image_source.u8")).unwrap();
    for ext in ["flo", "npy", "png"] {
        let out = tmp.path().join(format!("f.{ext}"));
        let viz = tmp.path().join(format!("f_{ext}.png"));
        let run = flowdepth(&["flow", a.to_str().unwrap(), b.to_str().unwrap(), "--out", out.to_str().unwrap(), "--viz", viz.to_str().unwrap(), "--flow-preset", "fast"]);
        assert!(run.status.success(), "{}", String::from_utf8_lossy(&run.stderr));
        let flow = flowdepth::io::read_flow(&out).unwrap();
        assert_eq!((flow.width, flow.height), (208, 64));
        assert!(flowdepth::io::image::read_image(&viz).is_ok());
    }
    let run = flowdepth(&["flow", a.to_str().unwrap(), "missing.png", "--out", "x.flo"]);
    assert_eq!(run.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&run.stderr).contains("missing.png: file not found"));
}

#[test]
fn counts_below_their_minimum_are_refused_before_any_work() {
    for args in [
        &["--threads", "0", "estimate", "--window", "w.json", "--out", "o"][..],
        &["bench", "pipeline", "--runs", "0"],
        &["bench", "geometry", "--runs", "0"],
    ] {
        let run = flowdepth(args);
        let stderr = String::from_utf8_lossy(&run.stderr);
        assert_eq!(run.status.code(), Some(2), "{args:?}: {stderr}");
        assert!(stderr.contains("invalid value '0'") && stderr.contains("must be at least 1"), "{args:?}: {stderr}");
    }
}
