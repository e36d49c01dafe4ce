//! Optical-flow benchmark: the built-in flow's presets against OpenCV's DIS presets on
//! three real pairs with ground truth, at a fixed thread count, in one run.
//!
//! | pair | images | ground truth |
//! | --- | --- | --- |
//! | `urban` | Middlebury flow `Urban` frame10 -> frame11 | `flow10.flo` |
//! | `kitti` | KITTI 2015 stereo 000046 image_2 -> image_3 | u = -disparity, v = 0 where disp_occ_0 > 0 |
//! | `motorcycle` | Middlebury 2014 Motorcycle (quarter res.) im0 -> im1 | u = -disp0GT, v = 0 where finite |
//!
//! Every method is scored by the same code here: EPE (mean end-point error over the
//! pixels with ground truth) and Fl-all (KITTI's outlier rate: end-point error above both
//! 3 px and 5% of the true flow's length). Times are medians of about `repetitions` runs,
//! done in [`ROUNDS`] rounds that alternate the two methods, each round after [`WARMUP`]
//! warm-ups. OpenCV runs in `benches/opencv_dis.py` (`cv2.DISOpticalFlow` on grey
//! images, `cv2.setNumThreads`), with the interpreter of the `.venv` that
//! `scripts/setup` creates from `requirements.txt`, or `FLOWDEPTH_BENCH_PYTHON`. Neither method
//! gets a pose prior. The acceptance criteria printed after the table:
//! `medium` EPE <= DIS MEDIUM's and time <= DIS MEDIUM's; `accurate` EPE <= 0.8 x DIS
//! MEDIUM's; `fast` EPE <= DIS FAST's and time <= DIS FAST's.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::Instant;

use crate::error::{Error, Result};
use crate::flow::FlowEstimator;
use crate::flow::builtin::{BuiltinFlow, Preset};
use crate::grid::{FlowField, Grid, RgbImage};
use crate::io::{depth::read_depth_png, flo::read_flo, image::read_image, pfm::read_pfm};

use super::median;

/// Untimed runs before the timed ones, for both methods (in every round).
pub const WARMUP: usize = 2;

/// The timed runs of each pair are split into this many rounds, alternating OpenCV and
/// the built-in flow, so that a change of machine load in the middle of a run (other
/// jobs on a shared machine) hits both methods alike.
pub const ROUNDS: usize = 10;

/// OpenCV DIS presets, as `benches/opencv_dis.py` names them.
pub const DIS_PRESETS: [&str; 3] = ["ultrafast", "fast", "medium"];

/// One image pair with ground-truth flow (`None` where unknown).
pub struct Pair {
    pub name: &'static str,
    pub target_path: PathBuf,
    pub source_path: PathBuf,
    pub target: RgbImage,
    pub source: RgbImage,
    pub truth: Grid<Option<[f32; 2]>>,
}

/// Accuracy of one flow against the ground truth.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Score {
    /// Mean end-point error, pixels.
    pub epe: f64,
    /// Fraction of pixels with end-point error > 3 px and > 5% of the true length.
    pub fl_all: f64,
}

/// One method on one pair.
#[derive(Debug, Clone, PartialEq)]
pub struct Row {
    /// `builtin fast` ... `dis medium`.
    pub method: String,
    pub score: Score,
    pub median_ms: f64,
}

/// One acceptance criterion on one pair.
#[derive(Debug, Clone, PartialEq)]
pub struct Criterion {
    pub pair: &'static str,
    pub text: String,
    pub pass: bool,
}

#[derive(Debug, Clone, Default, PartialEq)]
pub struct Report {
    /// Rows per pair name, in the order the pairs ran.
    pub rows: Vec<(&'static str, Vec<Row>)>,
    pub criteria: Vec<Criterion>,
    /// Why OpenCV did not run (then there are no criteria).
    pub opencv_skipped: Option<String>,
    /// Why nothing ran (the data is missing).
    pub skipped: Option<String>,
}

impl Report {
    /// Whether every criterion was checked and passed.
    pub fn all_pass(&self) -> bool {
        self.skipped.is_none() && self.opencv_skipped.is_none() && self.criteria.iter().all(|c| c.pass)
    }
}

/// Loads the three pairs from `data_root` (the `shared/data` folder).
pub fn load_pairs(data_root: &Path) -> Result<Vec<Pair>> {
    let urban = data_root.join("middlebury_flow/Urban");
    let kitti = data_root.join("kitti_stereo_2015/training");
    let moto = data_root.join("middlebury_stereo_2014/trainingQ/Motorcycle");
    let pair = |name, target_path: PathBuf, source_path: PathBuf, truth| -> Result<Pair> {
        let (target, source) = (read_image(&target_path)?, read_image(&source_path)?);
        Ok(Pair { name, target_path, source_path, target, source, truth })
    };
    let flo = read_flo(urban.join("flow10.flo"))?;
    let urban_truth = map_grid(&flo, |&[u, v]| (u.is_finite() && v.is_finite()).then_some([u, v]));
    let disp = read_depth_png(kitti.join("disp_occ_0/000046_10.png"), 256.0)?;
    let kitti_truth = map_grid(&disp, |&d| (d > 0.0).then_some([-d, 0.0]));
    let disp0 = read_pfm(moto.join("disp0GT.pfm"))?;
    let moto_truth = map_grid(&disp0, |&d| d.is_finite().then_some([-d, 0.0]));
    Ok(vec![
        pair("urban", urban.join("frame10.png"), urban.join("frame11.png"), urban_truth)?,
        pair("kitti", kitti.join("image_2/000046_10.png"), kitti.join("image_3/000046_10.png"), kitti_truth)?,
        pair("motorcycle", moto.join("im0.png"), moto.join("im1.png"), moto_truth)?,
    ])
}

fn map_grid<T, U>(g: &Grid<T>, f: impl Fn(&T) -> U) -> Grid<U> {
    Grid { width: g.width, height: g.height, data: g.data.iter().map(f).collect() }
}

/// EPE and Fl-all of `flow` over the pixels with ground truth.
pub fn score(flow: &FlowField, truth: &Grid<Option<[f32; 2]>>) -> Result<Score> {
    if !flow.same_size(truth) {
        return Err(Error::invalid(
            "flow",
            format!("flow is {}x{} but the ground truth is {}x{}", flow.width, flow.height, truth.width, truth.height),
        ));
    }
    let (mut n, mut sum, mut outliers) = (0usize, 0.0f64, 0usize);
    for (f, t) in flow.data.iter().zip(&truth.data) {
        let Some(t) = t else { continue };
        let (du, dv) = (f[0] as f64 - t[0] as f64, f[1] as f64 - t[1] as f64);
        let e = if du.is_finite() && dv.is_finite() { du.hypot(dv) } else { f64::INFINITY };
        n += 1;
        sum += e;
        if e > 3.0 && e > 0.05 * (t[0] as f64).hypot(t[1] as f64) {
            outliers += 1;
        }
    }
    if n == 0 {
        return Err(Error::invalid("truth", "no pixel has ground truth"));
    }
    Ok(Score { epe: sum / n as f64, fl_all: outliers as f64 / n as f64 })
}

/// Runs `estimator` on `pair` in `pool`: the last flow and the times (ms) of
/// `repetitions` runs after [`WARMUP`].
pub fn time_builtin(estimator: &BuiltinFlow, pair: &Pair, pool: &rayon::ThreadPool, repetitions: usize) -> Result<(FlowField, Vec<f64>)> {
    pool.install(|| {
        let mut flow = estimator.estimate(&pair.target, &pair.source, None)?;
        for _ in 1..WARMUP {
            flow = estimator.estimate(&pair.target, &pair.source, None)?;
        }
        let mut times = Vec::with_capacity(repetitions);
        for _ in 0..repetitions.max(1) {
            let start = Instant::now();
            flow = estimator.estimate(&pair.target, &pair.source, None)?;
            times.push(start.elapsed().as_secs_f64() * 1e3);
        }
        Ok((flow, times))
    })
}

/// The interpreter that runs `benches/opencv_dis.py`.
fn python() -> PathBuf {
    if let Some(p) = std::env::var_os("FLOWDEPTH_BENCH_PYTHON") {
        return p.into();
    }
    let venv = Path::new(env!("CARGO_MANIFEST_DIR")).join(".venv/bin/python");
    if venv.exists() { venv } else { "python3".into() }
}

/// Per OpenCV DIS preset name: the flow and the times (ms) of the timed runs.
pub type DisRuns = BTreeMap<String, (FlowField, Vec<f64>)>;

/// Runs OpenCV DIS on `pair`: per preset, its flow and the times (ms) of `repetitions` runs.
fn run_opencv(pair: &Pair, threads: usize, repetitions: usize) -> Result<DisRuns, String> {
    let mut all = opencv_dis(&[(pair.name.to_string(), &pair.target_path, &pair.source_path)], &DIS_PRESETS, threads, repetitions, WARMUP)?;
    Ok(all.remove(0))
}

/// Runs OpenCV DIS (`benches/opencv_dis.py`) on image pairs (name, target, source) with
/// each of `presets`: per pair and preset, the flow target -> source and the times (ms) of
/// `repetitions` runs after `warmup` untimed ones, on `threads` threads.
pub fn opencv_dis(
    pairs: &[(String, &Path, &Path)],
    presets: &[&str],
    threads: usize,
    repetitions: usize,
    warmup: usize,
) -> Result<Vec<DisRuns>, String> {
    let dir = std::env::temp_dir().join(format!(
        "flowdepth-bench-{}-{}",
        std::process::id(),
        std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map_or(0, |d| d.as_nanos())
    ));
    let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("benches/opencv_dis.py");
    let python = python();
    let output = Command::new(&python)
        .arg(&script)
        .arg("--out")
        .arg(&dir)
        .args(["--threads", &threads.to_string(), "--reps", &repetitions.to_string(), "--warmup", &warmup.to_string()])
        .args(["--presets", &presets.join(",")])
        .args(pairs.iter().map(|(name, t, s)| format!("{name}={},{}", t.display(), s.display())))
        .output()
        .map_err(|e| format!("cannot run {} {}: {e}", python.display(), script.display()))?;
    let result = (|| {
        if !output.status.success() {
            let stderr = String::from_utf8_lossy(&output.stderr);
            return Err(format!("{} failed ({}): {}", script.display(), output.status, stderr.trim()));
        }
        let timings: serde_json::Value = serde_json::from_slice(
            &std::fs::read(dir.join("timings.json")).map_err(|e| format!("no timings.json from {}: {e}", script.display()))?,
        )
        .map_err(|e| format!("bad timings.json: {e}"))?;
        pairs
            .iter()
            .map(|(name, _, _)| {
                let mut out = BTreeMap::new();
                for preset in presets {
                    let times = timings["times_ms"][name.as_str()][preset]
                        .as_array()
                        .and_then(|t| t.iter().map(serde_json::Value::as_f64).collect::<Option<Vec<f64>>>())
                        .ok_or_else(|| format!("timings.json lacks the times of {name} {preset}"))?;
                    let flow = read_flo(dir.join(format!("{name}.{preset}.flo"))).map_err(|e| e.to_string())?;
                    out.insert(preset.to_string(), (flow, times));
                }
                Ok(out)
            })
            .collect()
    })();
    // Best effort: a leftover temp folder is harmless.
    let _ = std::fs::remove_dir_all(&dir);
    result
}

/// Benchmarks the built-in presets and OpenCV DIS on the pairs under `data_root` with
/// `threads` threads each and `repetitions` timed runs per method, prints the table and
/// the acceptance lines to stdout, and returns them. Missing data is reported as skipped,
/// not as an error; OpenCV that cannot run is reported and its criteria left out.
pub fn run(data_root: &Path, threads: usize, repetitions: usize) -> Result<Report> {
    let mut report = Report::default();
    if !data_root.join("middlebury_flow/Urban/frame10.png").exists() {
        let why = format!("benchmark data not found under {}: skipped", data_root.display());
        println!("{why}");
        report.skipped = Some(why);
        return Ok(report);
    }
    let pairs = load_pairs(data_root)?;
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(threads.max(1))
        .build()
        .map_err(|e| Error::Internal(format!("cannot start {threads} threads: {e}")))?;
    let per_round = per_round(repetitions);
    println!(
        "optical flow benchmark: {threads} thread(s), median of {} runs per method in {ROUNDS} rounds alternating the methods \
         (each after {WARMUP} warm-ups), no pose prior",
        per_round * ROUNDS
    );
    println!("{:<11} {:>9} {:<17} {:>8} {:>8} {:>9}", "pair", "size", "method", "EPE", "Fl-all", "time ms");
    let builtin: Vec<BuiltinFlow> = Preset::ALL.into_iter().map(BuiltinFlow::new).collect();
    for pair in &pairs {
        // Method name -> (last flow, times of all rounds).
        let mut runs: BTreeMap<String, (FlowField, Vec<f64>)> = BTreeMap::new();
        let mut add = |method: String, flow: FlowField, times: Vec<f64>| {
            let entry = runs.entry(method).or_insert_with(|| (Grid { width: 0, height: 0, data: Vec::new() }, Vec::new()));
            entry.0 = flow;
            entry.1.extend(times);
        };
        for _ in 0..ROUNDS {
            if report.opencv_skipped.is_none() {
                match run_opencv(pair, threads, per_round) {
                    Ok(dis) => dis.into_iter().for_each(|(preset, (flow, times))| add(format!("dis {preset}"), flow, times)),
                    Err(why) => {
                        println!("OpenCV DIS skipped: {why} (run scripts/setup)");
                        report.opencv_skipped = Some(why);
                    }
                }
            }
            for (preset, estimator) in Preset::ALL.into_iter().zip(&builtin) {
                let (flow, times) = time_builtin(estimator, pair, &pool, per_round)?;
                add(format!("builtin {preset}"), flow, times);
            }
        }
        let mut rows = Vec::new();
        for (method, (flow, times)) in &runs {
            rows.push(Row { method: method.clone(), score: score(flow, &pair.truth)?, median_ms: median(times) });
        }
        rows.sort_by_key(|r| method_order(&r.method));
        for r in &rows {
            println!(
                "{:<11} {:>9} {:<17} {:>8.3} {:>7.2}% {:>9.2}",
                pair.name,
                format!("{}x{}", pair.target.width, pair.target.height),
                r.method,
                r.score.epe,
                100.0 * r.score.fl_all,
                r.median_ms
            );
        }
        report.criteria.extend(criteria(pair.name, &rows));
        report.rows.push((pair.name, rows));
    }
    if !report.criteria.is_empty() {
        println!("acceptance:");
        for c in &report.criteria {
            println!("  {:<11} {:<62} {}", c.pair, c.text, if c.pass { "PASS" } else { "FAIL" });
        }
        let failed = report.criteria.iter().filter(|c| !c.pass).count();
        println!("{} passed, {} failed", report.criteria.len() - failed, failed);
    }
    Ok(report)
}

/// Timed runs per method and round, for about `repetitions` in all.
fn per_round(repetitions: usize) -> usize {
    repetitions.max(1).div_ceil(ROUNDS)
}

fn method_order(method: &str) -> usize {
    ["builtin fast", "builtin medium", "builtin accurate", "dis ultrafast", "dis fast", "dis medium"]
        .iter()
        .position(|m| *m == method)
        .unwrap_or(usize::MAX)
}

/// The acceptance criteria of one pair (none when a method is missing).
fn criteria(pair: &'static str, rows: &[Row]) -> Vec<Criterion> {
    let get = |m: &str| rows.iter().find(|r| r.method == m);
    let (Some(fast), Some(medium), Some(accurate), Some(dis_fast), Some(dis_medium)) =
        (get("builtin fast"), get("builtin medium"), get("builtin accurate"), get("dis fast"), get("dis medium"))
    else {
        return Vec::new();
    };
    let c = |text: String, pass: bool| Criterion { pair, text, pass };
    vec![
        c(
            format!("medium EPE {:.3} <= DIS medium {:.3}", medium.score.epe, dis_medium.score.epe),
            medium.score.epe <= dis_medium.score.epe,
        ),
        c(
            format!(
                "medium time {:.2} ms <= DIS medium {:.2} ms ({:.2}x)",
                medium.median_ms,
                dis_medium.median_ms,
                medium.median_ms / dis_medium.median_ms
            ),
            medium.median_ms <= dis_medium.median_ms,
        ),
        c(
            format!("accurate EPE {:.3} <= 0.8 x DIS medium = {:.3}", accurate.score.epe, 0.8 * dis_medium.score.epe),
            accurate.score.epe <= 0.8 * dis_medium.score.epe,
        ),
        c(
            format!("fast EPE {:.3} <= DIS fast {:.3}", fast.score.epe, dis_fast.score.epe),
            fast.score.epe <= dis_fast.score.epe,
        ),
        c(
            format!(
                "fast time {:.2} ms <= DIS fast {:.2} ms ({:.2}x)",
                fast.median_ms,
                dis_fast.median_ms,
                fast.median_ms / dis_fast.median_ms
            ),
            fast.median_ms <= dis_fast.median_ms,
        ),
    ]
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn score_is_epe_and_kitti_outlier_rate_over_known_pixels() {
        let truth = Grid { width: 4, height: 1, data: vec![Some([10.0, 0.0]), Some([100.0, 0.0]), Some([0.0, 0.0]), None] };
        // Errors 4 (> 3 px and > 5% of 10: outlier), 4 (< 5% of 100: not), 0; the unknown
        // pixel is ignored whatever its flow.
        let flow = Grid { width: 4, height: 1, data: vec![[14.0, 0.0], [100.0, 4.0], [0.0, 0.0], [1e6, 1e6]] };
        let s = score(&flow, &truth).unwrap();
        assert!((s.epe - 8.0 / 3.0).abs() < 1e-12, "{s:?}");
        assert!((s.fl_all - 1.0 / 3.0).abs() < 1e-12, "{s:?}");
        let small = Grid { width: 2, height: 2, data: vec![[0.0; 2]; 4] };
        assert!(score(&small, &truth).is_err());
    }

    #[test]
    fn criteria_compare_against_the_right_dis_presets() {
        let row = |method: &str, epe: f64, ms: f64| Row { method: method.into(), score: Score { epe, fl_all: 0.0 }, median_ms: ms };
        let rows = [
            row("builtin fast", 1.0, 5.0),
            row("builtin medium", 0.9, 20.0),
            row("builtin accurate", 0.7, 500.0),
            row("dis fast", 1.1, 4.0),
            row("dis medium", 1.0, 30.0),
        ];
        let pass: Vec<bool> = criteria("p", &rows).iter().map(|c| c.pass).collect();
        // medium EPE, medium time, accurate EPE (0.7 <= 0.8), fast EPE, fast time (5 > 4).
        assert_eq!(pass, [true, true, true, true, false]);
        assert!(criteria("p", &rows[..4]).is_empty());
    }

    #[test]
    fn missing_data_is_reported_as_skipped() {
        let dir = tempfile::tempdir().unwrap();
        let report = run(dir.path(), 1, 1).unwrap();
        assert!(report.skipped.is_some() && report.rows.is_empty() && !report.all_pass());
    }
}
