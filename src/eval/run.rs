//! `flowdepth eval`: the pipeline over a dataset sequence, scored against its ground truth.
//!
//! Targets are the selected frames (`--frames A..B`, a split file, or all), every
//! `step`-th, then this shard's contiguous share of them (`--shard i/n`). For each target
//! the sources are chosen by the paper's baseline rule among the sequence's frames within
//! `context` frames of it (so a target's result never depends on the shard or on the
//! selection), the source poses optionally perturbed by seeded pose noise (seeded per
//! target: the same in every shard), and the pipeline runs on the window of the target and
//! its sources. The fused depth is scored with the paper's metrics ([`crate::eval::metrics`])
//! under the dataset's protocol (KITTI: Garg crop, 80 m; indoor: 10 m), metric and
//! median-scaled; see [`crate::eval::report`] for the outputs.

use std::collections::{BTreeMap, HashMap, VecDeque};
use std::ops::Range;
use std::path::{Path, PathBuf};
use std::time::Instant;

use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use super::datasets::{self, Sequence};
use super::fusion_data::PoseNoise;
use super::metrics::{Crop, EvalSettings, MIN_DEPTH, counted_gt, image_report};
use super::progress::{Progress, ProgressMode};
use super::report;
use super::rows::{Bins, CONFIDENCE_BINS, DEPTH_BINS, FrameFiles, FrameRow, StageTimes, Status, file_stem};
use crate::api::config::enum_name;
use crate::camera::{Pose, centre};
use crate::error::{Error, Result};
use crate::flow::FlowProvider;
use crate::fusion::Fusions;
use crate::grid::{RgbImage, ScalarMap};
use crate::io::npy::write_npy_map;
use crate::pipeline::{self, Frame, Options, Request, ms_since};
use crate::trajectory::smooth_poses;

/// A dataset layout `flowdepth eval` reads (see [`datasets`]).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Format {
    /// 7-Scenes sequence folder (`frame-NNNNNN.*`).
    SevenScenes,
    /// Augmented ICL-NUIM / Redwood / Open3D: `image/` or `color/`, `depth/`, a `.log` trajectory.
    IclNuim,
    /// KITTI raw: a drive folder `<date>/<date>_drive_NNNN_sync` (or, with a split file of
    /// `<date>/<drive> <frame> l|r` lines, the raw root holding the date folders).
    KittiRaw,
    /// KITTI odometry (no depth ground truth: rejected by `eval`).
    KittiOdometry,
    /// TUM RGB-D sequence folder.
    Tum,
    /// ScanNet scene exported by SensReader.
    Scannet,
    /// DeepVideoMVS preprocessed scene.
    Deepvideomvs,
}

impl Format {
    pub fn parse(s: &str) -> std::result::Result<Format, String> {
        let s = s.replace('-', "_").to_lowercase();
        let alias = match s.as_str() {
            "7scenes" | "seven_scenes" => "seven_scenes",
            "icl_nuim" | "redwood" | "open3d" => "icl_nuim",
            "deepvideomvs" | "deep_video_mvs" => "deepvideomvs",
            "tum" | "tum_rgbd" => "tum",
            other => other,
        };
        serde_json::from_value(serde_json::Value::String(alias.into())).map_err(|_| {
            format!("unknown format {s:?}: expected seven_scenes, icl_nuim, kitti_raw, kitti_odometry, tum, scannet or deepvideomvs")
        })
    }

    pub fn as_str(self) -> &'static str {
        match self {
            Format::SevenScenes => "seven_scenes",
            Format::IclNuim => "icl_nuim",
            Format::KittiRaw => "kitti_raw",
            Format::KittiOdometry => "kitti_odometry",
            Format::Tum => "tum",
            Format::Scannet => "scannet",
            Format::Deepvideomvs => "deepvideomvs",
        }
    }

    fn is_kitti(self) -> bool {
        matches!(self, Format::KittiRaw | Format::KittiOdometry)
    }
}

/// Which frames are targets.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Selection {
    All,
    /// Frame numbers (or positions, where names are not numbers) in this half-open range.
    Frames { start: usize, end: usize },
    /// A split file (see [`read_split`]).
    Split { path: PathBuf },
}

impl Selection {
    /// Parses `A..B` (B excluded), `A..=B` or `A-B` (B included).
    pub fn parse_frames(s: &str) -> std::result::Result<Selection, String> {
        let bad = || format!("expected a frame range A..B (B excluded), A..=B or A-B (B included), got {s:?}");
        let (a, b, inclusive) = if let Some((a, b)) = s.split_once("..=") {
            (a, b, true)
        } else if let Some((a, b)) = s.split_once("..") {
            (a, b, false)
        } else if let Some((a, b)) = s.split_once('-') {
            (a, b, true)
        } else {
            return Err(bad());
        };
        let (a, b): (usize, usize) = (a.trim().parse().map_err(|_| bad())?, b.trim().parse().map_err(|_| bad())?);
        let end = if inclusive { b + 1 } else { b };
        if a >= end {
            return Err(format!("the frame range {s:?} is empty"));
        }
        Ok(Selection::Frames { start: a, end })
    }
}

/// `i/n`: this process evaluates the i-th of n contiguous shares of the targets.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct Shard {
    pub index: usize,
    pub count: usize,
}

impl Shard {
    pub fn parse(s: &str) -> std::result::Result<Shard, String> {
        let (i, n) = s.split_once('/').ok_or_else(|| format!("expected a shard i/n (0 <= i < n), got {s:?}"))?;
        let (index, count): (usize, usize) =
            (i.trim().parse().map_err(|_| format!("{i:?} is not a shard index"))?, n.trim().parse().map_err(|_| format!("{n:?} is not a shard count"))?);
        if count == 0 || index >= count {
            return Err(format!("shard {s:?}: need 0 <= i < n"));
        }
        Ok(Shard { index, count })
    }

    /// This shard's share of `0..total`.
    pub fn range(&self, total: usize) -> Range<usize> {
        total * self.index / self.count..total * (self.index + 1) / self.count
    }
}

/// An evaluation to run.
#[derive(Debug, Clone)]
pub struct EvalConfig {
    pub format: Format,
    pub root: PathBuf,
    pub selection: Selection,
    /// Every `step`-th selected frame is a target.
    pub step: usize,
    pub shard: Option<Shard>,
    /// Sources are searched this many frames either side of the target.
    pub context: usize,
    /// KITTI raw camera (2 = left colour, 3 = right).
    pub camera: usize,
    /// KITTI depth benchmark root for `proj_depth` ground truth outside the drive folders.
    pub depth_root: Option<PathBuf>,
    pub pose_noise: PoseNoise,
    pub seed: u64,
    /// Pipeline options; `scene` is set from the dataset unless `min_baseline_m` is given.
    pub options: Options,
    /// Overrides of the protocol's depth cap and crop.
    pub max_depth: Option<f64>,
    pub crop: Option<Crop>,
    /// Name of the flow (for the record).
    pub flow: String,
    pub out: PathBuf,
    pub progress: ProgressMode,
}

/// The part of the configuration that must agree between shards that are merged; stored
/// in `metrics.json`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ConfigRecord {
    pub format: Format,
    pub root: String,
    pub selection: Selection,
    pub step: usize,
    pub context: usize,
    pub camera: usize,
    pub pose_noise: [f64; 2],
    pub seed: u64,
    pub options: Options,
    pub min_depth: f64,
    pub max_depth: f64,
    pub crop: String,
    pub flow: String,
    /// The fusion that ran (`classical` when the network was asked for by default but is
    /// not there).
    pub fusion: String,
    /// Targets of the whole selection (all shards).
    pub targets: usize,
}

/// The run-specific part of `metrics.json` (differs between a single run and shards + merge).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, Default)]
pub struct RunRecord {
    pub version: String,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub shard: Option<Shard>,
    /// Output folders merged into this one.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub merged_from: Vec<String>,
    /// Wall-clock seconds of this run (for a merge: the sum over the shards).
    pub wall_s: f64,
    /// Frames per second of wall-clock time.
    pub frames_per_s: f64,
}

fn crop_name(c: Crop) -> &'static str {
    match c {
        Crop::None => "none",
        Crop::Garg => "garg",
        Crop::Eigen => "eigen",
    }
}

/// Parses a crop name.
pub fn parse_crop(s: &str) -> std::result::Result<Crop, String> {
    match s {
        "none" => Ok(Crop::None),
        "garg" => Ok(Crop::Garg),
        "eigen" => Ok(Crop::Eigen),
        _ => Err(format!("unknown crop {s:?}: expected none, garg or eigen")),
    }
}

/// One target: a frame of one of the sequences.
#[derive(Debug, Clone, Copy)]
struct Target {
    sequence: usize,
    index: usize,
}

/// The sequences of a dataset root, with labels.
struct Dataset {
    sequences: Vec<(String, Sequence)>,
}

fn label_of(path: &Path) -> String {
    let p = path.canonicalize().unwrap_or_else(|_| path.to_path_buf());
    p.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_else(|| "sequence".into())
}

/// The lines of a split file: blank lines and `#` comments are skipped.
pub fn read_split(path: &Path) -> Result<Vec<Vec<String>>> {
    let text = std::fs::read_to_string(path).map_err(|e| Error::file(path, e))?;
    Ok(text
        .lines()
        .map(|l| l.split('#').next().unwrap_or("").trim())
        .filter(|l| !l.is_empty())
        .map(|l| l.split_whitespace().map(str::to_owned).collect())
        .collect())
}

fn load_sequence(config: &EvalConfig, root: &Path) -> Result<Sequence> {
    match config.format {
        Format::SevenScenes => datasets::seven_scenes::load_all(root),
        Format::IclNuim => datasets::icl_nuim::load_all(root),
        Format::KittiRaw => datasets::kitti_raw::load_drive(root, config.camera, &datasets::kitti_raw::Options { depth_root: config.depth_root.clone() }),
        Format::KittiOdometry => Err(Error::invalid("--format", "kitti_odometry has no depth ground truth: flowdepth eval needs it (use kitti_raw)")),
        Format::Tum => datasets::tum::load(root),
        Format::Scannet => datasets::scannet::load(root),
        Format::Deepvideomvs => datasets::deepvideomvs::load(root),
    }
}

/// Finds a frame of `seq` by name or number.
fn find_frame(seq: &Sequence, key: &str) -> Option<usize> {
    seq.frames.iter().position(|f| f.name == key).or_else(|| {
        let n: usize = key.parse().ok()?;
        seq.frames.iter().position(|f| f.number() == Some(n))
    })
}

/// The dataset and the whole selection of targets, in order.
fn plan(config: &EvalConfig) -> Result<(Dataset, Vec<Target>)> {
    let mut sequences: Vec<(String, Sequence)> = Vec::new();
    let mut targets = Vec::new();
    match &config.selection {
        Selection::Split { path } => {
            let lines = read_split(path)?;
            let kitti_drives = config.format == Format::KittiRaw && lines.first().is_some_and(|l| l.len() >= 2 && l[0].contains('/'));
            if kitti_drives {
                let mut by_drive: HashMap<String, usize> = HashMap::new();
                for (n, line) in lines.iter().enumerate() {
                    let bad = |why: String| Error::file(path, format!("line {}: {why}", n + 1));
                    let (drive, frame) = match line.as_slice() {
                        [d, f] | [d, f, _] => (d, f),
                        _ => return Err(bad("expected `<date>/<drive> <frame> [l|r]`".into())),
                    };
                    if let Some(side) = line.get(2).filter(|s| s.as_str() != if config.camera == 3 { "r" } else { "l" }) {
                        return Err(bad(format!("side {side:?} but --camera is {}", config.camera)));
                    }
                    let s = match by_drive.get(drive) {
                        Some(&s) => s,
                        None => {
                            let seq = load_sequence(config, &config.root.join(drive))?;
                            sequences.push((label_of(&config.root.join(drive)), seq));
                            by_drive.insert(drive.clone(), sequences.len() - 1);
                            sequences.len() - 1
                        }
                    };
                    let index = find_frame(&sequences[s].1, frame).ok_or_else(|| bad(format!("no frame {frame} in {drive}")))?;
                    targets.push(Target { sequence: s, index });
                }
            } else {
                let seq = load_sequence(config, &config.root)?;
                for (n, line) in lines.iter().enumerate() {
                    let index = find_frame(&seq, &line[0]).ok_or_else(|| Error::file(path, format!("line {}: no frame {} in {}", n + 1, line[0], config.root.display())))?;
                    targets.push(Target { sequence: 0, index });
                }
                sequences.push((label_of(&config.root), seq));
            }
        }
        Selection::All | Selection::Frames { .. } => {
            let seq = load_sequence(config, &config.root)?;
            let numbered = seq.frames.iter().all(|f| f.number().is_some());
            for (i, f) in seq.frames.iter().enumerate() {
                let key = if numbered { f.number().unwrap_or(i) } else { i };
                if let Selection::Frames { start, end } = config.selection && !(start..end).contains(&key) {
                    continue;
                }
                targets.push(Target { sequence: 0, index: i });
            }
            if targets.is_empty() {
                return Err(Error::invalid("--frames", format!("no frame of {} is in the range", config.root.display())));
            }
            sequences.push((label_of(&config.root), seq));
        }
    }
    let targets: Vec<Target> = targets.into_iter().step_by(config.step.max(1)).collect();
    Ok((Dataset { sequences }, targets))
}

/// The protocol of a dataset, with the configuration's overrides.
fn settings_for(config: &EvalConfig, sequence_cap: f64) -> EvalSettings {
    let base = if config.format.is_kitti() { EvalSettings::kitti() } else { EvalSettings::indoor() };
    EvalSettings {
        min_depth: MIN_DEPTH,
        max_depth: config.max_depth.unwrap_or(sequence_cap.min(base.max_depth)),
        crop: config.crop.unwrap_or(base.crop),
        median_scaling: false,
    }
}

/// Decoded images, the most recent few (consecutive targets share sources).
struct ImageCache {
    map: HashMap<(usize, usize), RgbImage>,
    order: VecDeque<(usize, usize)>,
}

impl ImageCache {
    const CAPACITY: usize = 12;

    fn get(&mut self, dataset: &Dataset, seq: usize, index: usize) -> Result<RgbImage> {
        if let Some(img) = self.map.get(&(seq, index)) {
            return Ok(img.clone());
        }
        let image = dataset.sequences[seq].1.frames[index].load()?.image;
        if self.order.len() >= Self::CAPACITY && let Some(old) = self.order.pop_front() {
            self.map.remove(&old);
        }
        self.order.push_back((seq, index));
        self.map.insert((seq, index), image.clone());
        Ok(image)
    }
}

/// Per-target seed: the same whatever the shard.
fn target_seed(seed: u64, sequence: usize, index: usize) -> u64 {
    seed.wrapping_mul(0x9E37_79B9_7F4A_7C15) ^ ((sequence as u64) << 40) ^ index as u64
}

/// The pixels that count, as the metrics select them, binned by ground-truth depth and by
/// confidence: sums of the metric abs_rel of the clipped prediction.
fn bins(pred: &ScalarMap, confidence: &ScalarMap, gt: &ScalarMap, settings: &EvalSettings) -> (usize, Bins, Bins) {
    let (mut depth_bins, mut conf_bins) = (Bins::new(DEPTH_BINS), Bins::new(CONFIDENCE_BINS));
    let mut gt_pixels = 0;
    for (i, g) in counted_gt(gt, settings) {
        gt_pixels += 1;
        let p = f64::from(pred.data[i]);
        if !(p > 0.0) {
            continue;
        }
        let e = (g - p.clamp(settings.min_depth, settings.max_depth)).abs() / g;
        let kd = ((g / settings.max_depth * DEPTH_BINS as f64) as usize).min(DEPTH_BINS - 1);
        let kc = ((f64::from(confidence.data[i]) * CONFIDENCE_BINS as f64) as usize).min(CONFIDENCE_BINS - 1);
        depth_bins.add(kd, e);
        conf_bins.add(kc, e);
    }
    (gt_pixels, depth_bins, conf_bins)
}

struct Runner<'a> {
    config: &'a EvalConfig,
    dataset: &'a Dataset,
    flows: &'a dyn FlowProvider,
    fusions: &'a Fusions,
    cache: ImageCache,
}

impl Runner<'_> {
    fn evaluate(&mut self, order: usize, target: Target) -> FrameRow {
        let started = Instant::now();
        let (label, seq) = &self.dataset.sequences[target.sequence];
        let frame = &seq.frames[target.index];
        let id = format!("{label}/{}", frame.name);
        let mut row = FrameRow {
            order,
            id: id.clone(),
            sequence: label.clone(),
            frame: frame.name.clone(),
            status: Status::Ok,
            message: None,
            image: std::path::absolute(&frame.image).unwrap_or_else(|_| frame.image.clone()).to_string_lossy().into_owned(),
            sources: Vec::new(),
            baselines_m: Vec::new(),
            scale_sources: Vec::new(),
            scale_factor: None,
            gt_pixels: 0,
            pred_pixels: 0,
            coverage: 0.0,
            metric: None,
            median_scaled: None,
            timing_ms: StageTimes::default(),
            depth_bins: Bins::default(),
            confidence_bins: Bins::default(),
            files: FrameFiles::default(),
        };
        if let Err(e) = self.evaluate_into(&mut row, target) {
            row.status = Status::Failed;
            row.message = Some(e.to_string());
        }
        row.timing_ms.total = ms_since(started);
        row
    }

    fn evaluate_into(&mut self, row: &mut FrameRow, target: Target) -> Result<()> {
        let config = self.config;
        let (_, seq) = &self.dataset.sequences[target.sequence];
        let i = target.index;
        let (lo, hi) = (i.saturating_sub(config.context), (i + config.context + 1).min(seq.frames.len()));
        let mut rng = ChaCha8Rng::seed_from_u64(target_seed(config.seed, target.sequence, i));
        let noisy = config.pose_noise != PoseNoise::NONE;
        let poses: Vec<Pose> =
            (lo..hi).map(|j| if j == i || !noisy { seq.frames[j].c2w } else { config.pose_noise.apply(&seq.frames[j].c2w, false, &mut rng) }).collect();
        // Smoothed over the context, since the window below holds only the chosen frames.
        let poses = smooth_poses(&poses, config.options.pose_smoothing);
        let centres: Vec<_> = poses.iter().map(centre).collect();
        let sources = config.options.sources(&centres, i - lo);
        if sources.is_empty() {
            row.status = Status::NoSource;
            let farthest = centres.iter().map(|c| (c - centres[i - lo]).norm()).fold(0.0f64, f64::max);
            row.message = Some(format!("no frame within {} frames is more than {} m away (farthest {farthest:.3} m)", config.context, config.options.threshold_m()));
            return Ok(());
        }
        let clock = Instant::now();
        // The target, its sources and the further frames that fit the poses' scale, in
        // order: the pipeline chooses the same sources and further frames among them.
        let mut members: Vec<usize> = sources.frames().chain([i - lo]).chain(config.options.scale_frames(&centres, i - lo, &sources)).collect();
        members.sort_unstable();
        let window: Vec<Frame> = members
            .iter()
            .map(|&k| {
                let f = &seq.frames[lo + k];
                Ok(Frame { name: f.name.clone(), image: self.cache.get(self.dataset, target.sequence, lo + k)?, intrinsics: f.intrinsics, c2w: poses[k] })
            })
            .collect::<Result<_>>()?;
        let target_in_window = members.partition_point(|&k| k < i - lo);
        let (w, h) = (window[target_in_window].image.width, window[target_in_window].image.height);
        let gt = seq.frames[i].ground_truth(w, h)?;
        row.timing_ms.load = ms_since(clock);
        let clock = Instant::now();
        let external = BTreeMap::new();
        let options = Options { pose_smoothing: 0, ..config.options };
        let request = Request { frames: &window, targets: Some(&[target_in_window]), options: &options, external: &external, stop: Default::default() };
        let result = pipeline::estimate(&request, self.flows, self.fusions)?.remove(0);
        row.timing_ms.pipeline = ms_since(clock);
        let t = result.timings;
        (row.timing_ms.flow, row.timing_ms.refine, row.timing_ms.proposal, row.timing_ms.fusion) = (t.flow_ms, t.refine_ms, t.proposal_ms, t.fusion_ms);
        row.sources = result.sources.iter().map(|s| window[s.index].name.clone()).collect();
        row.baselines_m = result.sources.iter().map(|s| s.baseline_m).collect();
        row.scale_sources = result.scale_sources.iter().map(|&s| window[s].name.clone()).collect();
        row.scale_factor = result.scale_factor;
        let clock = Instant::now();
        let settings = settings_for(config, seq.max_depth_m);
        match &gt {
            Some(gt) => {
                let (gt_pixels, depth_bins, conf_bins) = bins(&result.depth, &result.confidence, gt, &settings);
                row.gt_pixels = gt_pixels;
                match image_report(&result.depth, gt, &settings)? {
                    Some(report) => {
                        row.metric = Some(report.raw);
                        row.median_scaled = Some(report.median_scaled);
                        row.pred_pixels = report.raw.n;
                        row.coverage = report.raw.n as f64 / gt_pixels.max(1) as f64;
                        row.depth_bins = depth_bins;
                        row.confidence_bins = conf_bins;
                    }
                    None if gt_pixels == 0 => {
                        row.status = Status::NoGroundTruth;
                        row.message = Some("no ground-truth pixel inside the crop and depth range".into());
                    }
                    None => {
                        row.status = Status::NoPrediction;
                        row.message = Some("no predicted depth on any ground-truth pixel".into());
                    }
                }
            }
            None => {
                row.status = Status::NoGroundTruth;
                row.message = Some("the frame has no ground-truth depth".into());
            }
        }
        row.timing_ms.eval = ms_since(clock);
        let clock = Instant::now();
        let stem = file_stem(&row.id);
        let write = |dir: &str, map: &ScalarMap| -> Result<String> {
            let rel = format!("{dir}/{stem}.npy");
            let path = config.out.join(&rel);
            write_npy_map(&path, map)?;
            Ok(rel)
        };
        row.files.depth = Some(write("depth", &result.depth)?);
        row.files.confidence = Some(write("confidence", &result.confidence)?);
        if let Some(gt) = &gt {
            row.files.gt = Some(write("gt", gt)?);
        }
        row.timing_ms.write = ms_since(clock);
        Ok(())
    }
}

/// What a run did.
#[derive(Debug, Clone)]
pub struct Outcome {
    pub rows: usize,
    pub failed: usize,
    pub metrics_json: PathBuf,
}

/// Runs an evaluation and writes its outputs into `config.out` (see [`report`]).
pub fn run(config: &EvalConfig, flows: &dyn FlowProvider, fusions: &Fusions) -> Result<Outcome> {
    let started = Instant::now();
    if config.step == 0 {
        return Err(Error::invalid("--step", "must be >= 1"));
    }
    let (dataset, targets) = plan(config)?;
    let fusion = fusions.get(config.options.fusion)?.mode();
    let mut options = config.options;
    if options.min_baseline_m.is_none() {
        options.scene = dataset.sequences[0].1.scene;
    }
    let config = &EvalConfig { options, ..config.clone() };
    let cap = dataset.sequences.iter().map(|(_, s)| s.max_depth_m).fold(f64::INFINITY, f64::min);
    let settings = settings_for(config, cap);
    // A bad --max-depth fails here, once, rather than every frame.
    settings.validate()?;
    let record = ConfigRecord {
        format: config.format,
        root: std::path::absolute(&config.root).unwrap_or_else(|_| config.root.clone()).to_string_lossy().into_owned(),
        selection: match &config.selection {
            Selection::Split { path } => Selection::Split { path: std::path::absolute(path).unwrap_or_else(|_| path.clone()) },
            s => s.clone(),
        },
        step: config.step,
        context: config.context,
        camera: config.camera,
        pose_noise: [config.pose_noise.rotation_deg, config.pose_noise.translation_m],
        seed: config.seed,
        options: config.options,
        min_depth: settings.min_depth,
        max_depth: settings.max_depth,
        crop: crop_name(settings.crop).into(),
        flow: config.flow.clone(),
        fusion: enum_name(&fusion),
        targets: targets.len(),
    };
    let range = config.shard.map_or(0..targets.len(), |s| s.range(targets.len()));
    for dir in ["", "depth", "confidence", "gt"] {
        let d = config.out.join(dir);
        std::fs::create_dir_all(&d).map_err(|e| Error::file(&d, e))?;
    }
    let mut runner = Runner { config, dataset: &dataset, flows, fusions, cache: ImageCache { map: HashMap::new(), order: VecDeque::new() } };
    let mut progress = Progress::new(range.len() as u64, config.progress);
    let mut rows = Vec::with_capacity(range.len());
    for order in range {
        let row = runner.evaluate(order, targets[order]);
        progress.frame_done(&row);
        rows.push(row);
    }
    progress.finish();
    let failed = rows.iter().filter(|r| r.status == Status::Failed).count();
    let wall_s = started.elapsed().as_secs_f64();
    let run = RunRecord {
        version: env!("CARGO_PKG_VERSION").into(),
        shard: config.shard,
        merged_from: Vec::new(),
        wall_s,
        frames_per_s: rows.len() as f64 / wall_s.max(1e-9),
    };
    let metrics_json = report::write_outputs(&config.out, &record, &run, &rows)?;
    Ok(Outcome { rows: rows.len(), failed, metrics_json })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn shards_split_the_targets_into_contiguous_shares() {
        let shares: Vec<Range<usize>> = (0..3).map(|i| Shard { index: i, count: 3 }.range(10)).collect();
        assert_eq!(shares, vec![0..3, 3..6, 6..10]);
        assert_eq!(Shard::parse("2/3"), Ok(Shard { index: 2, count: 3 }));
        assert!(Shard::parse("3/3").is_err() && Shard::parse("0/0").is_err() && Shard::parse("x").is_err());
    }

    #[test]
    fn frame_ranges_parse_both_ways() {
        assert_eq!(Selection::parse_frames("200..300"), Ok(Selection::Frames { start: 200, end: 300 }));
        assert_eq!(Selection::parse_frames("200..=299"), Ok(Selection::Frames { start: 200, end: 300 }));
        assert_eq!(Selection::parse_frames("200-299"), Ok(Selection::Frames { start: 200, end: 300 }));
        assert!(Selection::parse_frames("5..5").is_err());
        assert_eq!(Format::parse("7scenes"), Ok(Format::SevenScenes));
        assert_eq!(Format::parse("redwood"), Ok(Format::IclNuim));
        assert!(Format::parse("nope").is_err());
    }
}
