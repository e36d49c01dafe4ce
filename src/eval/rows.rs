//! The per-frame rows of an evaluation and what is computed from them.
//!
//! A row holds everything the summary needs, at full precision: the per-image metrics of
//! both scalings, the pixel counts, the binned errors behind the report's plots (sums and
//! counts, so they add up exactly), and the timings. `per_frame.json` stores the rows
//! (floats written as the shortest string that parses back to the same f64, and parsed
//! back exactly), so `flowdepth eval merge` rebuilds the same per-image metrics and averages
//! them in the same order (rows sorted by their position in the whole selection): the
//! merged `metrics.json` equals the one of a single run, not an average of averages.
//! `per_frame.csv` has the same rows, flattened, for people and spreadsheets.

use std::fmt::Write as _;

use serde::{Deserialize, Serialize};

use crate::error::{Error, Result};
use crate::eval::metrics::{DepthMetrics, MeanMetrics, Report, mean_report};

/// Bins of ground-truth depth over (0, max_depth] for the abs_rel-against-depth plot.
pub const DEPTH_BINS: usize = 40;
/// Bins of confidence over [0, 1] for the error-by-confidence curve.
pub const CONFIDENCE_BINS: usize = 50;

/// What happened to a frame.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Status {
    /// Evaluated: it has metrics.
    Ok,
    /// No source frame within the context is farther than the baseline threshold.
    NoSource,
    /// The frame has no ground truth (or none inside the crop and depth range).
    NoGroundTruth,
    /// Ground truth, but no predicted depth on any of its pixels.
    NoPrediction,
    /// The pipeline failed on it (see `message`).
    Failed,
}

impl Status {
    pub fn as_str(self) -> &'static str {
        match self {
            Status::Ok => "ok",
            Status::NoSource => "no_source",
            Status::NoGroundTruth => "no_ground_truth",
            Status::NoPrediction => "no_prediction",
            Status::Failed => "failed",
        }
    }
}

/// The paper's nine metrics, in table order: (key, label, lower is better).
pub const NINE: [(&str, &str, bool); 9] = [
    ("abs_rel", "AbsRel", true),
    ("sq_rel", "SqRel", true),
    ("rmse", "RMSE", true),
    ("rmse_log", "RMSE log", true),
    ("irmse", "iRMSE", true),
    ("silog", "SILog", true),
    ("a1", "δ<1.25", false),
    ("a2", "δ<1.25²", false),
    ("a3", "δ<1.25³", false),
];

/// The value of one of the nine by key.
pub fn metric_value(m: &DepthMetrics, key: &str) -> f64 {
    match key {
        "abs_rel" => m.abs_rel,
        "sq_rel" => m.sq_rel,
        "rmse" => m.rmse,
        "rmse_log" => m.rmse_log,
        "irmse" => m.irmse,
        "silog" => m.silog,
        "a1" => m.a1,
        "a2" => m.a2,
        "a3" => m.a3,
        _ => f64::NAN,
    }
}

/// Wall-clock time of a frame's stages, milliseconds.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
pub struct StageTimes {
    /// Decoding the window's images (not already cached) and the ground truth.
    pub load: f64,
    pub flow: f64,
    pub refine: f64,
    pub proposal: f64,
    pub fusion: f64,
    /// The whole pipeline call (flow + refine + proposal + fusion + overhead).
    pub pipeline: f64,
    /// Metrics and bins.
    pub eval: f64,
    /// Writing the NPYs.
    pub write: f64,
    /// The frame from start to end.
    pub total: f64,
}

impl StageTimes {
    pub const NAMES: [&'static str; 9] = ["load", "flow", "refine", "proposal", "fusion", "pipeline", "eval", "write", "total"];

    pub fn get(&self, name: &str) -> f64 {
        match name {
            "load" => self.load,
            "flow" => self.flow,
            "refine" => self.refine,
            "proposal" => self.proposal,
            "fusion" => self.fusion,
            "pipeline" => self.pipeline,
            "eval" => self.eval,
            "write" => self.write,
            _ => self.total,
        }
    }
}

/// Sums of per-pixel abs_rel (metric, prediction clipped as the metrics do) and pixel
/// counts per bin.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
pub struct Bins {
    pub abs_rel_sum: Vec<f64>,
    pub pixels: Vec<u64>,
}

impl Bins {
    pub fn new(n: usize) -> Self {
        Bins { abs_rel_sum: vec![0.0; n], pixels: vec![0; n] }
    }

    pub fn add(&mut self, bin: usize, abs_rel: f64) {
        self.abs_rel_sum[bin] += abs_rel;
        self.pixels[bin] += 1;
    }

    /// Adds `other` bin by bin (same length).
    pub fn accumulate(&mut self, other: &Bins) {
        if self.pixels.is_empty() {
            *self = Bins::new(other.pixels.len());
        }
        for (k, (s, p)) in other.abs_rel_sum.iter().zip(&other.pixels).enumerate() {
            self.abs_rel_sum[k] += s;
            self.pixels[k] += p;
        }
    }
}

/// Paths of a frame's outputs, relative to the folder of the `per_frame.json` that lists them.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
pub struct FrameFiles {
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub depth: Option<String>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub confidence: Option<String>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub gt: Option<String>,
}

/// One target frame of an evaluation.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct FrameRow {
    /// Position in the whole selection (before sharding): rows are kept in this order.
    pub order: usize,
    /// `<sequence>/<frame>`.
    pub id: String,
    pub sequence: String,
    pub frame: String,
    pub status: Status,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub message: Option<String>,
    /// The target image (absolute path).
    pub image: String,
    /// Source frames used (names) and their baselines, metres.
    pub sources: Vec<String>,
    pub baselines_m: Vec<f64>,
    /// The further frames that fitted the poses' scale (`--scale-from poses` or
    /// `combined`), and the factor that gave the fused depth its scale (none where the
    /// fusion's stands).
    #[serde(default)]
    pub scale_sources: Vec<String>,
    #[serde(default)]
    pub scale_factor: Option<f64>,
    /// Ground-truth pixels that count (inside the crop and depth range).
    pub gt_pixels: usize,
    /// Of those, pixels with a predicted depth (the metrics' n).
    pub pred_pixels: usize,
    /// `pred_pixels / gt_pixels` (0 without ground truth).
    pub coverage: f64,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub metric: Option<DepthMetrics>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub median_scaled: Option<DepthMetrics>,
    pub timing_ms: StageTimes,
    pub depth_bins: Bins,
    pub confidence_bins: Bins,
    pub files: FrameFiles,
}

impl FrameRow {
    pub fn report(&self) -> Option<Report> {
        Some(Report { raw: self.metric?, median_scaled: self.median_scaled? })
    }
}

/// File-name form of a row id.
pub fn file_stem(id: &str) -> String {
    id.chars().map(|c| if c.is_ascii_alphanumeric() || matches!(c, '.' | '-' | '_') { c } else { '_' }).collect()
}

/// Timing statistics of a stage over frames, milliseconds.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct StageStats {
    pub mean: f64,
    pub median: f64,
    pub p90: f64,
    pub total: f64,
}

fn stats(mut v: Vec<f64>) -> Option<StageStats> {
    if v.is_empty() {
        return None;
    }
    v.sort_by(f64::total_cmp);
    let at = |q: f64| v[((v.len() - 1) as f64 * q).round() as usize];
    let total: f64 = v.iter().sum();
    Some(StageStats { mean: total / v.len() as f64, median: at(0.5), p90: at(0.9), total })
}

/// Frame counts by status.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize)]
pub struct FrameCounts {
    /// Rows of this output.
    pub rows: usize,
    pub ok: usize,
    pub no_source: usize,
    pub no_ground_truth: usize,
    pub no_prediction: usize,
    pub failed: usize,
}

/// The mean metrics, both scalings.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct MeanReport {
    /// No scaling: the prediction taken as metric.
    pub metric: MeanMetrics,
    /// Median-scaled per image, as the paper's code does.
    pub median_scaled: MeanMetrics,
}

/// Coverage of the ground truth by the prediction.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct Coverage {
    /// Mean over evaluated frames of pred_pixels / gt_pixels.
    pub mean: f64,
    /// Lowest per-frame coverage.
    pub min: f64,
    /// All evaluated pixels over all ground-truth pixels that count.
    pub pixels: f64,
    pub pred_pixels: usize,
    pub gt_pixels: usize,
}

/// A curve of the report: x, mean abs_rel, pixels.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Curve {
    pub x: Vec<f64>,
    pub abs_rel: Vec<f64>,
    pub pixels: Vec<u64>,
}

/// A frame named in the report.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Highlight {
    pub which: &'static str,
    pub id: String,
    pub order: usize,
    pub abs_rel: f64,
}

/// Everything of `metrics.json` that follows from the rows alone.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Aggregate {
    pub frames: FrameCounts,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub metrics: Option<MeanReport>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub coverage: Option<Coverage>,
    /// Mean abs_rel (metric) by ground-truth depth bin: x = bin centre, metres.
    pub abs_rel_by_depth: Curve,
    /// Sparsification by confidence: keeping the pixels with confidence >= x, the mean
    /// abs_rel (metric) of those kept and how many there are.
    pub abs_rel_by_confidence: Curve,
    /// Best, median and worst frame by metric abs_rel.
    pub highlights: Vec<Highlight>,
    /// Per stage over the frames that ran the pipeline.
    pub timing_ms: std::collections::BTreeMap<String, StageStats>,
}

/// Computes the aggregate of `rows` (sorted by `order`), with depth bins over
/// (0, `max_depth`].
pub fn aggregate(rows: &[FrameRow], max_depth: f64) -> Aggregate {
    let mut frames = FrameCounts { rows: rows.len(), ..FrameCounts::default() };
    for r in rows {
        *match r.status {
            Status::Ok => &mut frames.ok,
            Status::NoSource => &mut frames.no_source,
            Status::NoGroundTruth => &mut frames.no_ground_truth,
            Status::NoPrediction => &mut frames.no_prediction,
            Status::Failed => &mut frames.failed,
        } += 1;
    }
    let ok: Vec<&FrameRow> = rows.iter().filter(|r| r.status == Status::Ok && r.metric.is_some()).collect();
    let reports: Vec<Report> = ok.iter().filter_map(|r| r.report()).collect();
    let metrics = mean_report(&reports).map(|m| MeanReport { metric: m.raw, median_scaled: m.median_scaled });
    let coverage = (!ok.is_empty()).then(|| {
        let (pred, gt) = ok.iter().fold((0usize, 0usize), |(p, g), r| (p + r.pred_pixels, g + r.gt_pixels));
        Coverage {
            mean: ok.iter().map(|r| r.coverage).sum::<f64>() / ok.len() as f64,
            min: ok.iter().map(|r| r.coverage).fold(f64::INFINITY, f64::min),
            pixels: pred as f64 / gt.max(1) as f64,
            pred_pixels: pred,
            gt_pixels: gt,
        }
    });
    let (mut depth, mut conf) = (Bins::default(), Bins::default());
    for r in &ok {
        depth.accumulate(&r.depth_bins);
        conf.accumulate(&r.confidence_bins);
    }
    let width = max_depth / DEPTH_BINS as f64;
    let by_depth = {
        let keep: Vec<usize> = (0..depth.pixels.len()).filter(|&k| depth.pixels[k] > 0).collect();
        Curve {
            x: keep.iter().map(|&k| (k as f64 + 0.5) * width).collect(),
            abs_rel: keep.iter().map(|&k| depth.abs_rel_sum[k] / depth.pixels[k] as f64).collect(),
            pixels: keep.iter().map(|&k| depth.pixels[k]).collect(),
        }
    };
    let by_conf = {
        let (mut x, mut abs_rel, mut pixels) = (Vec::new(), Vec::new(), Vec::new());
        let (mut sum, mut count) = (0.0, 0u64);
        for k in (0..conf.pixels.len()).rev() {
            sum += conf.abs_rel_sum[k];
            count += conf.pixels[k];
            if conf.pixels[k] > 0 {
                x.push(k as f64 / conf.pixels.len() as f64);
                abs_rel.push(sum / count as f64);
                pixels.push(count);
            }
        }
        x.reverse();
        abs_rel.reverse();
        pixels.reverse();
        Curve { x, abs_rel, pixels }
    };
    let mut ranked: Vec<&FrameRow> = ok.clone();
    ranked.sort_by(|a, b| {
        let (x, y) = (a.metric.map_or(f64::NAN, |m| m.abs_rel), b.metric.map_or(f64::NAN, |m| m.abs_rel));
        x.total_cmp(&y).then(a.order.cmp(&b.order))
    });
    let highlights = if ranked.is_empty() {
        Vec::new()
    } else {
        [("best", 0), ("median", (ranked.len() - 1) / 2), ("worst", ranked.len() - 1)]
            .into_iter()
            .map(|(which, i)| Highlight { which, id: ranked[i].id.clone(), order: ranked[i].order, abs_rel: ranked[i].metric.map_or(f64::NAN, |m| m.abs_rel) })
            .collect()
    };
    let ran: Vec<&FrameRow> = rows.iter().filter(|r| matches!(r.status, Status::Ok | Status::NoGroundTruth | Status::NoPrediction)).collect();
    let timing_ms = StageTimes::NAMES
        .iter()
        .filter_map(|&name| stats(ran.iter().map(|r| r.timing_ms.get(name)).collect()).map(|s| (name.to_owned(), s)))
        .collect();
    Aggregate { frames, metrics, coverage, abs_rel_by_depth: by_depth, abs_rel_by_confidence: by_conf, highlights, timing_ms }
}

/// `per_frame.json`: the rows, in order.
pub fn write_rows_json(rows: &[FrameRow]) -> Result<Vec<u8>> {
    serde_json::to_vec_pretty(rows).map_err(|e| Error::Internal(e.to_string()))
}

/// Reads a `per_frame.json`.
pub fn read_rows_json(path: &std::path::Path) -> Result<Vec<FrameRow>> {
    let bytes = std::fs::read(path).map_err(|e| Error::file(path, e))?;
    serde_json::from_slice(&bytes).map_err(|e| Error::file(path, format!("not a per_frame.json: {e}")))
}

fn csv_field(s: &str) -> String {
    if s.contains([',', '"', '\n']) { format!("\"{}\"", s.replace('"', "\"\"")) } else { s.to_owned() }
}

/// `per_frame.csv`: one line per row; metric columns empty where there are none. Numbers
/// are written in full precision.
pub fn write_rows_csv(rows: &[FrameRow]) -> String {
    let metric_keys = ["abs_rel", "sq_rel", "rmse", "rmse_log", "irmse", "silog", "a1", "a2", "a3", "n"];
    let mut header: Vec<String> = ["order", "id", "sequence", "frame", "status", "sources", "baselines_m", "scale_sources", "scale_factor", "gt_pixels", "pred_pixels", "coverage"]
        .iter()
        .map(|s| s.to_string())
        .collect();
    header.extend(metric_keys.iter().map(|k| format!("metric_{k}")));
    header.extend(metric_keys.iter().map(|k| format!("median_scaled_{k}")));
    header.push("median_scale".into());
    header.extend(StageTimes::NAMES.iter().map(|k| format!("{k}_ms")));
    header.extend(["depth_npy", "confidence_npy", "gt_npy", "image", "message"].map(String::from));
    let mut out = header.join(",");
    out.push('\n');
    for r in rows {
        let mut f: Vec<String> = vec![
            r.order.to_string(),
            csv_field(&r.id),
            csv_field(&r.sequence),
            csv_field(&r.frame),
            r.status.as_str().into(),
            csv_field(&r.sources.join(" ")),
            csv_field(&r.baselines_m.iter().map(|b| b.to_string()).collect::<Vec<_>>().join(" ")),
            csv_field(&r.scale_sources.join(" ")),
            r.scale_factor.map(|f| f.to_string()).unwrap_or_default(),
            r.gt_pixels.to_string(),
            r.pred_pixels.to_string(),
            r.coverage.to_string(),
        ];
        for m in [&r.metric, &r.median_scaled] {
            match m {
                Some(m) => {
                    f.extend(metric_keys[..9].iter().map(|k| metric_value(m, k).to_string()));
                    f.push(m.n.to_string());
                }
                None => f.extend(std::iter::repeat_n(String::new(), metric_keys.len())),
            }
        }
        f.push(r.median_scaled.and_then(|m| m.scale).map(|s| s.to_string()).unwrap_or_default());
        f.extend(StageTimes::NAMES.iter().map(|k| r.timing_ms.get(k).to_string()));
        for p in [&r.files.depth, &r.files.confidence, &r.files.gt] {
            f.push(p.as_deref().map(csv_field).unwrap_or_default());
        }
        f.push(csv_field(&r.image));
        f.push(r.message.as_deref().map(csv_field).unwrap_or_default());
        let _ = writeln!(out, "{}", f.join(","));
    }
    out
}
