//! `flowdepth eval` end to end on the ICL-NUIM fixture (40 real frames in `tests/data`; a
//! 7-Scenes variant runs when `../shared/data` is present): every output is written, the
//! metrics equal an independent recomputation from the written NPYs, 3 shards + merge give
//! the same `metrics.json` as one run, and the report renders its pictures in headless
//! Chromium (Debian `chromium`; skipped when it is not installed unless
//! FLOWDEPTH_REQUIRE_CHROMIUM=1).

mod common;

use std::path::{Path, PathBuf};
use std::process::{Command, Output};
use std::sync::OnceLock;

use serde_json::Value;

fn flowdepth() -> Command {
    Command::new(env!("CARGO_BIN_EXE_flowdepth"))
}

fn scratch(name: &str) -> PathBuf {
    let dir = Path::new(env!("CARGO_TARGET_TMPDIR")).join("eval_cli").join(name);
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    dir
}

fn icl_root() -> PathBuf {
    common::data_dir().join("icl_nuim_augmented/livingroom1_clean_micro")
}

/// The ICL-NUIM evaluation every test here looks at: 6 targets, pose noise on.
const ICL_ARGS: [&str; 14] = [
    "eval", "--format", "icl_nuim", "--frames", "10..16", "--flow-preset", "fast", "--fusion", "classical", "--pose-noise", "0.5,0.01", "--seed", "7", "--progress",
];

fn run_ok(args: &[&str], extra: &[&str]) -> Output {
    let out = flowdepth().args(args).args(extra).env("FLOWDEPTH_THREADS", "2").output().unwrap();
    assert!(out.status.success(), "flowdepth {args:?} {extra:?} failed:\n{}\n{}", String::from_utf8_lossy(&out.stdout), String::from_utf8_lossy(&out.stderr));
    out
}

struct Run {
    out: PathBuf,
    stderr: String,
}

fn icl_run() -> &'static Run {
    static RUN: OnceLock<Run> = OnceLock::new();
    RUN.get_or_init(|| {
        let out = scratch("icl_single");
        let root = icl_root();
        let o = run_ok(&ICL_ARGS, &["plain", "--root", root.to_str().unwrap(), "--out", out.to_str().unwrap()]);
        Run { out, stderr: String::from_utf8_lossy(&o.stderr).into_owned() }
    })
}

fn json(path: &Path) -> Value {
    serde_json::from_slice(&std::fs::read(path).unwrap_or_else(|e| panic!("{}: {e}", path.display()))).unwrap()
}

#[test]
fn eval_writes_every_output_and_logs_progress() {
    let run = icl_run();
    for f in [
        "metrics.json", "metrics.md", "per_frame.csv", "per_frame.json", "report.html", "panel_best.png", "panel_median.png", "panel_worst.png",
        "abs_rel_by_depth.png", "error_by_confidence.png",
    ] {
        let p = run.out.join(f);
        assert!(p.is_file() && std::fs::metadata(&p).unwrap().len() > 100, "{} missing or empty", p.display());
    }
    for dir in ["depth", "confidence", "gt"] {
        assert_eq!(std::fs::read_dir(run.out.join(dir)).unwrap().count(), 6, "{dir}");
    }
    let m = json(&run.out.join("metrics.json"));
    assert_eq!(m["frames"]["ok"], 6);
    assert_eq!(m["config"]["fusion"], "classical");
    for key in ["abs_rel", "sq_rel", "rmse", "rmse_log", "irmse", "silog", "a1", "a2", "a3"] {
        for scaling in ["metric", "median_scaled"] {
            assert!(m["metrics"][scaling][key].as_f64().unwrap().is_finite(), "{scaling}.{key}");
        }
    }
    let abs_rel = m["metrics"]["metric"]["abs_rel"].as_f64().unwrap();
    assert!(abs_rel < 0.25, "ICL-NUIM abs_rel {abs_rel}");
    assert!(m["coverage"]["mean"].as_f64().unwrap() > 0.9);
    for stage in ["flow", "refine", "proposal", "fusion", "total"] {
        assert!(m["timing_ms"][stage]["mean"].as_f64().unwrap() > 0.0, "{stage}");
    }
    let md = std::fs::read_to_string(run.out.join("metrics.md")).unwrap();
    assert!(md.contains("| metric |") && md.contains("| median-scaled |") && md.contains("AbsRel"), "{md}");
    let csv = std::fs::read_to_string(run.out.join("per_frame.csv")).unwrap();
    assert_eq!(csv.lines().count(), 7);
    assert!(csv.lines().next().unwrap().starts_with("order,id,sequence,frame,status"));
    // Plain progress lines (stderr is not a terminal here), the last one at 100%.
    assert!(run.stderr.contains("eval: 6/6 frames (100%)") && run.stderr.contains("frames/s"), "{}", run.stderr);
}

/// A minimal NPY reader (float32, C order, 2-D), independent of flowdepth's.
fn read_npy_f32(path: &Path) -> (usize, usize, Vec<f32>) {
    let b = std::fs::read(path).unwrap();
    assert_eq!(&b[..6], b"\x93NUMPY");
    let (len, start) = if b[6] == 1 { (u16::from_le_bytes([b[8], b[9]]) as usize, 10) } else { (u32::from_le_bytes(b[8..12].try_into().unwrap()) as usize, 12) };
    let header = std::str::from_utf8(&b[start..start + len]).unwrap();
    assert!(header.contains("'descr': '<f4'") && header.contains("'fortran_order': False"), "{header}");
    let shape = header.split("'shape': (").nth(1).unwrap().split(')').next().unwrap();
    let dims: Vec<usize> = shape.split(',').filter(|s| !s.trim().is_empty()).map(|s| s.trim().parse().unwrap()).collect();
    let data: Vec<f32> = b[start + len..].chunks_exact(4).map(|c| f32::from_le_bytes(c.try_into().unwrap())).collect();
    assert_eq!(data.len(), dims[0] * dims[1]);
    (dims[0], dims[1], data)
}

/// The nine metrics of one image, straight from the definitions (DESIGN.md sec. 6).
fn nine(pairs: &[(f64, f64)], cap: f64, median_scaled: bool) -> [f64; 9] {
    let median = |mut v: Vec<f64>| {
        v.sort_by(f64::total_cmp);
        let n = v.len();
        if n % 2 == 1 { v[n / 2] } else { (v[n / 2 - 1] + v[n / 2]) / 2.0 }
    };
    let s = if median_scaled { median(pairs.iter().map(|p| p.0).collect()) / median(pairs.iter().map(|p| p.1).collect()) } else { 1.0 };
    let n = pairs.len() as f64;
    let mut m = [0.0; 9];
    let (mut d_sum, mut d_sq) = (0.0, 0.0);
    for &(g, p) in pairs {
        let p = (p * s).clamp(1e-3, cap);
        m[0] += (g - p).abs() / g;
        m[1] += (g - p).powi(2) / g;
        m[2] += (g - p).powi(2);
        m[3] += (g.ln() - p.ln()).powi(2);
        m[4] += (1.0 / g - 1.0 / p).powi(2);
        let d = p.ln() - g.ln();
        d_sum += d;
        d_sq += d * d;
        let r = (g / p).max(p / g);
        m[6] += f64::from(u8::from(r < 1.25));
        m[7] += f64::from(u8::from(r < 1.25 * 1.25));
        m[8] += f64::from(u8::from(r < 1.25 * 1.25 * 1.25));
    }
    for v in &mut m {
        *v /= n;
    }
    for k in [2, 3, 4] {
        m[k] = m[k].sqrt();
    }
    m[5] = (d_sq / n - (d_sum / n).powi(2)).max(0.0).sqrt();
    m
}

/// Recomputes the metrics of an eval output from its depth/ and gt/ NPYs (no crop: indoor)
/// and compares them with its metrics.json.
fn assert_metrics_match_npys(out: &Path, cap: f64) {
    let m = json(&out.join("metrics.json"));
    let mut names: Vec<PathBuf> = std::fs::read_dir(out.join("depth")).unwrap().map(|e| e.unwrap().path()).collect();
    names.sort();
    let mut sums = [[0.0f64; 9]; 2];
    let mut images = 0usize;
    for pred_path in &names {
        let gt_path = out.join("gt").join(pred_path.file_name().unwrap());
        let (h, w, pred) = read_npy_f32(pred_path);
        let (gh, gw, gt) = read_npy_f32(&gt_path);
        assert_eq!((h, w), (gh, gw));
        let pairs: Vec<(f64, f64)> = gt.iter().zip(&pred).map(|(&g, &p)| (f64::from(g), f64::from(p))).filter(|&(g, p)| g > 1e-3 && g < cap && p > 0.0).collect();
        if pairs.is_empty() {
            continue;
        }
        images += 1;
        for (k, scaled) in [false, true].into_iter().enumerate() {
            for (s, v) in sums[k].iter_mut().zip(nine(&pairs, cap, scaled)) {
                *s += v;
            }
        }
    }
    assert_eq!(m["metrics"]["metric"]["images"].as_u64().unwrap() as usize, images);
    let keys = ["abs_rel", "sq_rel", "rmse", "rmse_log", "irmse", "silog", "a1", "a2", "a3"];
    for (k, scaling) in ["metric", "median_scaled"].into_iter().enumerate() {
        for (i, key) in keys.iter().enumerate() {
            let want = sums[k][i] / images as f64;
            let got = m["metrics"][scaling][key].as_f64().unwrap();
            assert!((got - want).abs() <= 1e-9 * want.abs().max(1e-3), "{scaling}.{key}: metrics.json {got} vs recomputed {want}");
        }
    }
    println!("{}: {images} images, metrics.json matches the recomputation", out.display());
}

#[test]
fn metrics_equal_an_independent_recomputation_from_the_npys() {
    let run = icl_run();
    assert_metrics_match_npys(&run.out, 10.0);
    // The ground truth NPYs are the dataset's own depth PNGs in metres.
    let rows = json(&run.out.join("per_frame.json"));
    for row in rows.as_array().unwrap() {
        let frame = row["frame"].as_str().unwrap();
        let png = image::open(icl_root().join(format!("depth/{frame}.png"))).unwrap().into_luma16();
        let (_, _, gt) = read_npy_f32(&run.out.join(row["files"]["gt"].as_str().unwrap()));
        for (a, b) in png.as_raw().iter().zip(&gt) {
            assert!((f32::from(*a) / 1000.0 - b).abs() <= 1e-6, "{frame}: {a} mm vs {b} m");
        }
    }
}

#[test]
fn seven_scenes_metrics_equal_a_recomputation_when_the_shared_data_is_there() {
    let Some(root) = common::shared_data("seven_scenes/redkitchen") else { return };
    let out = scratch("seven_scenes");
    run_ok(
        &["eval", "--format", "seven_scenes", "--frames", "200..300", "--step", "33", "--flow-preset", "fast", "--fusion", "classical", "--progress", "none"],
        &["--root", root.to_str().unwrap(), "--out", out.to_str().unwrap()],
    );
    let m = json(&out.join("metrics.json"));
    assert_eq!(m["frames"]["rows"], 4);
    assert_metrics_match_npys(&out, 10.0);
}

/// metrics.json without what is measured (timings, the run record).
fn deterministic(mut v: Value) -> Value {
    let o = v.as_object_mut().unwrap();
    o.remove("run");
    o.remove("timing_ms");
    v
}

#[test]
fn three_shards_and_merge_give_the_metrics_of_one_run() {
    let single = icl_run();
    let dir = scratch("shards");
    let root = icl_root();
    for i in 0..3 {
        let out = dir.join(format!("shards/shard-{i}"));
        run_ok(&ICL_ARGS, &["none", "--root", root.to_str().unwrap(), "--out", out.to_str().unwrap(), "--shard", &format!("{i}/3")]);
        assert_eq!(json(&out.join("metrics.json"))["frames"]["rows"], 2);
    }
    let merged = dir.join("merged");
    // A folder without metrics.json stands for its sub-folders.
    let o = run_ok(&["eval", "merge", dir.join("shards").to_str().unwrap(), "--out", merged.to_str().unwrap()], &[]);
    assert!(String::from_utf8_lossy(&o.stdout).contains("metrics.json"));
    let (a, b) = (json(&single.out.join("metrics.json")), json(&merged.join("metrics.json")));
    assert_eq!(a["config"], b["config"]);
    assert_eq!(deterministic(a), deterministic(b));
    assert_eq!(json(&merged.join("metrics.json"))["run"]["merged_from"].as_array().unwrap().len(), 3);
    // The merged report has every file too, its pictures made from the shards' NPYs.
    for f in ["metrics.md", "per_frame.csv", "report.html", "panel_best.png", "panel_worst.png", "error_by_confidence.png"] {
        assert!(merged.join(f).is_file(), "{f}");
    }
    let rows = json(&merged.join("per_frame.json"));
    let depth = rows[0]["files"]["depth"].as_str().unwrap();
    assert!(depth.starts_with("../shards/shard-0/depth/") && merged.join(depth).is_file(), "{depth}");
    // Missing shards and foreign outputs are refused.
    let e = flowdepth().args(["eval", "merge"]).arg(dir.join("shards/shard-0")).arg(dir.join("shards/shard-2")).arg("--out").arg(dir.join("partial")).output().unwrap();
    assert_eq!(e.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&e.stderr).contains("shards 1/3 are missing"), "{}", String::from_utf8_lossy(&e.stderr));
    let e = flowdepth().args(["eval", "merge"]).arg(dir.join("shards/shard-0")).arg(&single.out).arg("--out").arg(dir.join("mixed")).output().unwrap();
    assert_eq!(e.status.code(), Some(2), "{}", String::from_utf8_lossy(&e.stderr));
}

fn chromium() -> Option<PathBuf> {
    let candidates = [std::env::var_os("FLOWDEPTH_CHROMIUM").map(PathBuf::from), Some("/usr/bin/chromium".into()), Some("/usr/bin/chromium-browser".into())];
    let found = candidates.into_iter().flatten().find(|p| p.is_file());
    if found.is_none() {
        assert!(std::env::var_os("FLOWDEPTH_REQUIRE_CHROMIUM").is_none(), "FLOWDEPTH_REQUIRE_CHROMIUM is set but Debian chromium is not installed (scripts/setup --chromium)");
        println!("skipped: Debian chromium is not installed (scripts/setup --chromium installs it)");
    }
    found
}

fn headless(chrome: &Path, profile: &Path, args: &[String]) -> Output {
    Command::new(chrome)
        .args(["--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run", "--disable-background-networking", "--disable-component-update", "--disable-sync", "--hide-scrollbars"])
        .arg(format!("--user-data-dir={}", profile.display()))
        .args(args)
        .output()
        .unwrap()
}

#[test]
fn the_report_renders_its_pictures_in_headless_chromium() {
    let run = icl_run();
    let Some(chrome) = chromium() else { return };
    let dir = scratch("chromium");
    let page = format!("file://{}", run.out.join("report.html").canonicalize().unwrap().display());
    let width = 1400;
    // 1. Where the page lays out its pictures, and whether they decoded.
    let dom = headless(&chrome, &dir.join("profile-dom"), &[format!("--window-size={width},1200"), "--virtual-time-budget=10000".into(), "--dump-dom".into(), page.clone()]);
    let dom = String::from_utf8_lossy(&dom.stdout).into_owned();
    assert!(dom.contains("data-ready=\"yes\""), "the page did not finish loading:\n{}", &dom[..dom.len().min(2000)]);
    let mut rects = Vec::new();
    for tag in dom.split("<img").skip(1) {
        let tag = tag.split('>').next().unwrap();
        let attr = |name: &str| tag.split(&format!("{name}=\"")).nth(1).and_then(|s| s.split('"').next()).map(str::to_owned);
        assert_eq!(attr("data-decoded").as_deref(), Some("yes"), "an image did not decode: {}", attr("alt").unwrap_or_default());
        let r: Vec<i64> = attr("data-rect").unwrap().split(',').map(|v| v.parse().unwrap()).collect();
        rects.push((attr("alt").unwrap(), r));
    }
    assert_eq!(rects.len(), 5, "{rects:?}");
    // 2. A screenshot tall enough for all of them.
    let height = rects.iter().map(|(_, r)| r[1] + r[3]).max().unwrap() + 40;
    let shot = dir.join("report.png");
    let o = headless(&chrome, &dir.join("profile-shot"), &[format!("--window-size={width},{height}"), "--virtual-time-budget=10000".into(), format!("--screenshot={}", shot.display()), page]);
    assert!(shot.is_file(), "no screenshot: {}", String::from_utf8_lossy(&o.stderr));
    let img = image::open(&shot).unwrap().into_rgb8();
    assert_eq!((img.width() as i64, img.height() as i64), (width, height));
    // 3. Where each <img> is, the screenshot shows a picture: many colours, not the page's
    // background; beside them (the right margin) the background.
    let background = image::Rgb([250u8, 250, 250]);
    let differs = |p: &image::Rgb<u8>| p.0.iter().zip(background.0).any(|(a, b)| a.abs_diff(b) > 12);
    for (alt, r) in &rects {
        let (x0, y0, w, h) = (r[0].max(0) as u32, r[1].max(0) as u32, r[2] as u32, r[3] as u32);
        let mut colours = std::collections::HashSet::new();
        let (mut painted, mut total) = (0usize, 0usize);
        for y in (y0 + 2..y0 + h - 2).step_by(3) {
            for x in (x0 + 2..x0 + w - 2).step_by(3) {
                let p = img.get_pixel(x, y);
                colours.insert(p.0);
                painted += usize::from(differs(p));
                total += 1;
            }
        }
        let fraction = painted as f64 / total as f64;
        println!("{alt}: {} colours, {:.1}% non-background", colours.len(), 100.0 * fraction);
        assert!(colours.len() > 40 && fraction > 0.02, "{alt} at {r:?} is not visible in the screenshot ({} colours, {fraction})", colours.len());
    }
    let margin: Vec<_> = (0..height as u32).step_by(7).map(|y| img.get_pixel(width as u32 - 3, y)).collect();
    assert!(margin.iter().filter(|p| differs(p)).count() < margin.len() / 10, "the right margin is not background: the check is meaningless");
}

#[test]
fn no_align_scales_reaches_the_pipeline_options() {
    let m = json(&icl_run().out.join("metrics.json"));
    assert_eq!(m["config"]["options"]["refine_options"]["align_scales"], true);
    let out = scratch("icl_own_scales");
    let root = icl_root();
    let args = ["eval", "--format", "icl_nuim", "--frames", "10..11", "--flow-preset", "fast", "--fusion", "classical", "--no-align-scales"];
    run_ok(&args, &["--root", root.to_str().unwrap(), "--out", out.to_str().unwrap()]);
    let m = json(&out.join("metrics.json"));
    assert_eq!(m["config"]["options"]["refine_options"]["align_scales"], false);
    assert_eq!(m["frames"]["ok"], 1);
}

/// With `--scale-from poses` the window holds the further frames that fit the poses'
/// scale too: with 3 of them the same sources give another scale than with none.
#[test]
fn scale_sources_reach_the_window() {
    let root = icl_root();
    let run = |k: &str| {
        let out = scratch(&format!("icl_scale_sources_{k}"));
        let args = ["eval", "--format", "icl_nuim", "--frames", "20..21", "--context", "19", "--flow-preset", "fast", "--fusion", "classical", "--pose-noise", "0.5,0.01"];
        run_ok(&args, &["--scale-from", "poses", "--scale-sources", k, "--root", root.to_str().unwrap(), "--out", out.to_str().unwrap()]);
        json(&out.join("per_frame.json"))[0].clone()
    };
    let (none, three) = (run("0"), run("3"));
    assert_eq!(none["status"], "ok");
    assert_eq!(none["sources"], three["sources"], "the further frames changed the sources");
    assert_eq!(none["scale_sources"].as_array().unwrap().len(), 0);
    let further: Vec<&str> = three["scale_sources"].as_array().unwrap().iter().map(|v| v.as_str().unwrap()).collect();
    assert_eq!(further.len(), 3, "{three}");
    for name in &further {
        let n: usize = name.parse().unwrap();
        assert!(n <= 39 && n != 20 && !three["sources"].as_array().unwrap().iter().any(|s| s == name), "{name}");
    }
    let (f0, f3) = (none["scale_factor"].as_f64().unwrap(), three["scale_factor"].as_f64().unwrap());
    assert!((f0 / f3).ln().abs() > 1e-4, "the further frames did not move the scale: {f0} vs {f3}");
}

#[test]
fn bad_input_is_a_clear_error() {
    let out = scratch("bad");
    let e = flowdepth().args(["eval", "--format", "kitti_odometry", "--root"]).arg(common::data_dir().join("kitti_odometry/KITTI_sequence_1")).arg("--out").arg(&out).output().unwrap();
    assert_eq!(e.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&e.stderr).contains("no depth ground truth"), "{}", String::from_utf8_lossy(&e.stderr));
    let e = flowdepth().args(["eval", "--format", "nope", "--root", ".", "--out"]).arg(&out).output().unwrap();
    assert_eq!(e.status.code(), Some(2));
    let e = flowdepth().args(["eval", "--format", "icl_nuim", "--frames", "500..600", "--root"]).arg(icl_root()).arg("--out").arg(&out).output().unwrap();
    assert_eq!(e.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&e.stderr).contains("no frame"), "{}", String::from_utf8_lossy(&e.stderr));
    let e = flowdepth().args(["eval", "--format", "icl_nuim", "--shard", "3/3", "--root"]).arg(icl_root()).arg("--out").arg(&out).output().unwrap();
    assert_eq!(e.status.code(), Some(2));
    let e = flowdepth().args(["eval", "--format", "icl_nuim", "--rotation-prior-deg", "0", "--root"]).arg(icl_root()).arg("--out").arg(&out).output().unwrap();
    assert_eq!(e.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&e.stderr).contains("rotation_prior_deg: must be between 0.001 and 180 degrees, got 0"), "{}", String::from_utf8_lossy(&e.stderr));
    // A bad depth cap is the arguments' fault, said once, not a failure of every frame.
    let e = flowdepth().args(["eval", "--format", "icl_nuim", "--frames", "0..3", "--max-depth=0", "--progress", "none", "--root"]).arg(icl_root()).arg("--out").arg(&out).output().unwrap();
    assert_eq!(e.status.code(), Some(2), "{}", String::from_utf8_lossy(&e.stderr));
    assert!(String::from_utf8_lossy(&e.stderr).contains("max_depth: must be finite and above min_depth 0.001, got 0"), "{}", String::from_utf8_lossy(&e.stderr));
}
