//! `flowdepth bench fusion`: the paper's ablation on held-out real frames (7-Scenes
//! redkitchen 200-299 and ICL-NUIM 150-210, never trained on). Every row fuses the
//! proposals of the same targets, computed with the built-in flow (the medium preset
//! unless `--preset` says otherwise) from source poses perturbed by exactly 1 deg and 5 cm
//! (seeded), and is scored with the paper's metrics, metric and median-scaled (indoor cap
//! 10 m):
//!
//! - best single proposal: per target the proposal with the most confident pixels, scored
//!   on its pixels with confidence >= 0.5 only (with their coverage);
//! - classical fusion (with refinement);
//! - network without pose refinement;
//! - network with refinement;
//! - network with refinement by the paper's objective alone (no rotation prior);
//! - network with refinement, each proposal at its own scale (`align_scales` off,
//!   [`crate::scale`]);
//! - network with refinement + an external proposal: a **simulated** external depth (the
//!   ground truth scaled by a random 0.85-1.15, box-blurred, with 5% multiplicative noise
//!   and 20% of it cut out in rectangles; no confidence map, so the default 0.5);
//! - network on RGB alone (the paper's "RGB frames only" row): no proposal, so s = 1 and
//!   the metric columns show how well the network learnt the scene's scale from its
//!   appearance (read the median-scaled columns for depth up to scale).
//!
//! Refinement, unless said, is the posterior with a rotation prior of standard deviation
//! 1 deg, the noise the bench applies (see [`crate::refine`]). `--scale-from poses` or
//! `combined` gives every fused row the scale the pipeline option does (with
//! `--scale-sources` further frames, [`crate::scale::fit_poses_scale`]).
//!
//! Also the mean abs_rel of the network's pixels by decile of its fused confidence, metric
//! and with each image median-scaled first (the part of the error the confidence ranks
//! within an image, without the image's global scale error). With `--per-target`, the
//! network + refinement row target by target, with each image's median scale beside the
//! median of its pixels' gt / pred ([`crate::eval::metrics::median_ratio`]).

use std::collections::HashMap;
use std::fmt::Write as _;
use std::ops::Range;
use std::path::Path;
use std::sync::Mutex;

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use crate::api::config::enum_name;
use crate::error::Result;
use crate::eval::datasets::{Sequence, icl_nuim, seven_scenes};
use crate::eval::fusion_data::{PoseNoise, estimate_one, perturb_frames};
use crate::eval::metrics::{EvalSettings, Report, image_report, mean_report, median_ratio};
use crate::flow::builtin::{BuiltinFlow, Preset};
use crate::flow::{FlowEstimator, FlowProvider, PosePrior};
use crate::fusion::classical::ClassicalFusion;
use crate::fusion::onnx::OnnxFusion;
use crate::fusion::{BestProposal, Fusion, Fusions, FusionMode};
use crate::grid::{FlowField, Grid, ScalarMap};
use crate::pipeline::{DEFAULT_POSE_SMOOTHING, ExternalProposal, Frame, Options, ScaleFrom, TargetResult, fuse_slots};
use crate::proposal::Proposal;
use crate::refine::RefineOptions;

/// Flows computed once per (target, source) and reused by every row.
struct CachedFlows<'a> {
    estimator: &'a dyn FlowEstimator,
    cache: Mutex<HashMap<(usize, usize), FlowField>>,
}

impl FlowProvider for CachedFlows<'_> {
    fn flow(&self, frames: &[Frame], target: usize, source: usize, prior: &PosePrior) -> Result<FlowField> {
        if let Some(f) = self.cache.lock().unwrap_or_else(|e| e.into_inner()).get(&(target, source)) {
            return Ok(f.clone());
        }
        let flow = self.estimator.estimate(&frames[target].image, &frames[source].image, Some(prior))?;
        self.cache.lock().unwrap_or_else(|e| e.into_inner()).insert((target, source), flow.clone());
        Ok(flow)
    }
}

/// The simulated external proposal of the module doc.
pub fn simulated_external(gt: &ScalarMap, rng: &mut impl Rng) -> ScalarMap {
    let (w, h) = (gt.width, gt.height);
    let scale: f32 = rng.random_range(0.85..1.15);
    let radius = 3usize;
    let mut out = Grid::filled(w, h, 0.0f32);
    for r in 0..h {
        for c in 0..w {
            if gt.data[r * w + c] <= 0.0 {
                continue;
            }
            let (mut sum, mut n) = (0.0f32, 0.0f32);
            for rr in r.saturating_sub(radius)..(r + radius + 1).min(h) {
                for cc in c.saturating_sub(radius)..(c + radius + 1).min(w) {
                    let d = gt.data[rr * w + cc];
                    if d > 0.0 {
                        sum += d;
                        n += 1.0;
                    }
                }
            }
            let noise = 1.0 + 0.05 * (rng.random::<f32>() * 2.0 - 1.0) * 1.732;
            out.data[r * w + c] = scale * sum / n * noise;
        }
    }
    // Holes: rectangles until 20% of the image is cut out.
    let mut cut = 0usize;
    while cut < w * h / 5 {
        let (rw, rh) = (rng.random_range(w / 10..w / 4 + 1), rng.random_range(h / 10..h / 4 + 1));
        let (x0, y0) = (rng.random_range(0..w - rw.min(w - 1)), rng.random_range(0..h - rh.min(h - 1)));
        for r in y0..(y0 + rh).min(h) {
            for c in x0..(x0 + rw).min(w) {
                if out.data[r * w + c] > 0.0 || gt.data[r * w + c] > 0.0 {
                    cut += 1;
                }
                out.data[r * w + c] = 0.0;
            }
        }
    }
    out
}

/// Which frames the bench runs on.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum Split {
    /// 7-Scenes redkitchen 200-299 and ICL-NUIM 150-210 (never trained on).
    Heldout,
    /// The validation targets of the training export (`training/splits.py`): 7-Scenes
    /// 180-199 and ICL-NUIM 130-149, sources among 140-199 and 90-149 (training range).
    Validation,
    /// Targets inside the training ranges with frames on both sides: 7-Scenes 110-129 and
    /// ICL-NUIM 95-114, sources among 85-154 and 70-139 (trained on: for pipeline changes
    /// that video targets, unlike the validation ones at the ranges' ends, exercise).
    Inside,
}

/// What the bench runs.
pub struct Settings {
    /// Every `step`-th frame of the split a target.
    pub step: usize,
    /// The pipeline's `sources_per_side`.
    pub sources_per_side: usize,
    /// The pipeline's `pose_smoothing`.
    pub pose_smoothing: usize,
    /// The pipeline's `scale_sources`.
    pub scale_sources: usize,
    /// The pipeline's `scale_from`, for every fused row.
    pub scale_from: ScaleFrom,
    pub split: Split,
    /// Built-in flow preset of the proposals.
    pub preset: Preset,
    /// Also print the network + refinement row target by target.
    pub per_target: bool,
}

/// The pose noise on every source: exactly 1 deg and 5 cm.
const NOISE: PoseNoise = PoseNoise { rotation_deg: 1.0, translation_m: 0.05 };

/// Rows of the ablation, in order.
const ROWS: [&str; 8] = [
    "best single proposal (conf >= 0.5 px only)",
    "classical fusion",
    "network, no pose refinement",
    "network + refinement",
    "network + refinement, no rotation prior",
    "network + refinement, proposals not brought to one scale",
    "network + refinement + external (simulated)",
    "network, RGB only",
];

/// The row of [`ROWS`] whose confidence the deciles rank: network + refinement.
const REFINED: usize = 3;

/// Scores of one dataset.
struct Scores {
    rows: Vec<Vec<Report>>,
    coverage: Vec<f64>,
    dense: Vec<bool>,
    /// Per decile of fused confidence (network + refinement): (sum of abs_rel, sum of
    /// median-scaled abs_rel, pixels).
    deciles: Vec<(f64, f64, usize)>,
    /// With `per_target`, network + refinement per target: frame, flow proposals, its
    /// report and the median of its pixels' gt / pred.
    targets: Vec<(String, usize, Report, f64)>,
}

fn masked(p: &Proposal, threshold: f32) -> ScalarMap {
    Grid { width: p.depth.width, height: p.depth.height, data: p.depth.data.iter().zip(&p.confidence.data).map(|(&d, &c)| if c >= threshold { d } else { 0.0 }).collect() }
}

/// Scores the `targets` (every `settings.step`-th) of a sequence.
fn evaluate(sequence: &Sequence, targets: Range<usize>, settings: &Settings, flow: &dyn FlowEstimator, network: Option<&OnnxFusion>, seed: u64) -> Result<Scores> {
    let frames = sequence.frames.iter().map(|f| f.load()).collect::<Result<Vec<_>>>()?;
    let metrics = EvalSettings::indoor();
    let noise = NOISE;
    let flows = CachedFlows { estimator: flow, cache: Mutex::new(HashMap::new()) };
    let none = Fusions::new(None);
    let classical = ClassicalFusion::default();
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let mut scores = Scores { rows: vec![Vec::new(); ROWS.len()], coverage: Vec::new(), dense: vec![true; ROWS.len()], deciles: vec![(0.0, 0.0, 0); 10], targets: Vec::new() };
    // (confidence, abs_rel, median-scaled abs_rel) of every scored pixel.
    let mut all_conf: Vec<(f32, f32, f32)> = Vec::new();
    for t in targets.step_by(settings.step) {
        let noisy = perturb_frames(&frames, t, &noise, true, &mut rng);
        let Some(gt) = sequence.frames[t].ground_truth(frames[t].image.width, frames[t].image.height)? else { continue };
        let run = |refine: bool, rotation_prior_deg: Option<f64>, align_scales: bool, external: Vec<ExternalProposal>| -> Result<Option<TargetResult>> {
            let refine_options = RefineOptions { rotation_prior_deg, align_scales, ..RefineOptions::default() };
            let options = Options {
                scene: sequence.scene,
                sources_per_side: settings.sources_per_side,
                pose_smoothing: settings.pose_smoothing,
                scale_sources: settings.scale_sources,
                scale_from: settings.scale_from,
                refine,
                refine_options,
                fusion: Some(FusionMode::None),
                ..Options::default()
            };
            estimate_one(&noisy, t, &options, &flows, &none, external)
        };
        // A fused row of a run's slots, with the scale `scale_from` gives it.
        let fused = |fusion: &dyn Fusion, r: &TargetResult| fuse_slots(fusion, &frames[t].image, &r.slots, r.sources.len(), settings.scale_from, r.poses_scale).map(|f| f.0);
        let Some(refined) = run(true, Some(NOISE.rotation_deg), true, Vec::new())? else { continue };
        let slots = &refined.slots;
        let image = &frames[t].image;
        let best = slots.iter().max_by_key(|p| p.confidence.data.iter().filter(|&&c| c >= 0.5).count()).cloned().unwrap_or_else(|| BestProposal.fuse(image, &[]).expect("empty fuse"));
        let best_depth = masked(&best, 0.5);
        let gt_px = gt.data.iter().filter(|&&d| d > 0.0).count();
        scores.coverage.push(best_depth.data.iter().zip(&gt.data).filter(|(d, g)| **d > 0.0 && **g > 0.0).count() as f64 / gt_px.max(1) as f64);
        let mut preds: Vec<Option<ScalarMap>> = vec![Some(best_depth), Some(fused(&classical, &refined)?.depth)];
        let mut refined_confidence = None;
        match network {
            Some(net) => {
                let with_refine = fused(net, &refined)?;
                refined_confidence = Some(with_refine.confidence);
                // Through the pipeline, which decides which extra sources give way to it.
                let external = ExternalProposal { depth: simulated_external(&gt, &mut rng), confidence: None };
                let runs = [
                    run(false, None, true, Vec::new())?,
                    run(true, None, true, Vec::new())?,
                    run(true, Some(NOISE.rotation_deg), false, Vec::new())?,
                    run(true, Some(NOISE.rotation_deg), true, vec![external])?,
                ];
                let [Some(unrefined), Some(no_prior), Some(own_scales), Some(with_external)] = runs else { continue };
                preds.push(Some(fused(net, &unrefined)?.depth));
                preds.push(Some(with_refine.depth));
                preds.push(Some(fused(net, &no_prior)?.depth));
                preds.push(Some(fused(net, &own_scales)?.depth));
                preds.push(Some(fused(net, &with_external)?.depth));
                preds.push(Some(net.fuse(image, &[])?.depth));
            }
            None => preds.extend([None, None, None, None, None, None]),
        }
        // The refined row's median scale of this image, for the median-scaled deciles.
        let mut refined_scale = 1.0;
        for (i, pred) in preds.iter().enumerate() {
            let Some(pred) = pred else { continue };
            if i > 0 && pred.data.iter().any(|&d| !(d > 0.0)) {
                scores.dense[i] = false;
            }
            if let Some(r) = image_report(pred, &gt, &metrics)? {
                if i == REFINED {
                    refined_scale = r.median_scaled.scale.unwrap_or(1.0) as f32;
                    if settings.per_target {
                        let ratio = median_ratio(pred, &gt, &metrics)?.unwrap_or(f64::NAN);
                        scores.targets.push((sequence.frames[t].name.clone(), refined.sources.len(), r, ratio));
                    }
                }
                scores.rows[i].push(r);
            }
        }
        if let (Some(confidence), Some(depth)) = (refined_confidence, &preds[REFINED]) {
            for (p, (&d, &g)) in confidence.data.iter().zip(depth.data.iter().zip(&gt.data)) {
                if g > 0.0 && (g as f64) < metrics.max_depth && d > 0.0 {
                    all_conf.push((*p, (d - g).abs() / g, (refined_scale * d - g).abs() / g));
                }
            }
        }
    }
    // Deciles of confidence.
    all_conf.sort_by(|a, b| a.0.total_cmp(&b.0));
    let n = all_conf.len();
    for (k, chunk) in all_conf.chunks(n.div_ceil(10).max(1)).enumerate() {
        scores.deciles[k.min(9)] = (chunk.iter().map(|c| c.1 as f64).sum(), chunk.iter().map(|c| c.2 as f64).sum(), chunk.len());
    }
    Ok(scores)
}

/// Runs the ablation on both sets of the split and returns the printed report.
pub fn run(data_root: &Path, network: Option<&OnnxFusion>, settings: &Settings) -> Result<String> {
    let mut out = String::new();
    let flow = BuiltinFlow::new(settings.preset);
    let kitchen = data_root.join("seven_scenes/redkitchen");
    if !kitchen.is_dir() {
        return Ok(format!("fusion benchmark data not found under {}: skipped\n", data_root.display()));
    }
    let icl = data_root.join("icl_nuim_augmented/livingroom1_clean_micro");
    let icl_poses = icl.join("trajectory_open3d_estimated.log");
    // (name, sequence, indices of its targets)
    let sets = match settings.split {
        Split::Heldout => [
            ("7-Scenes redkitchen 200-299".to_string(), seven_scenes::load(&kitchen, 200..300)?, 0..100),
            ("ICL-NUIM livingroom1 150-210".to_string(), icl_nuim::load(&icl, &icl_poses, 150..211)?, 0..61),
        ],
        Split::Validation => [
            ("7-Scenes redkitchen 180-199 (validation)".to_string(), seven_scenes::load(&kitchen, 140..200)?, 40..60),
            ("ICL-NUIM livingroom1 130-149 (validation)".to_string(), icl_nuim::load(&icl, &icl_poses, 90..150)?, 40..60),
        ],
        Split::Inside => [
            ("7-Scenes redkitchen 110-129 (inside the training range)".to_string(), seven_scenes::load(&kitchen, 85..155)?, 25..45),
            ("ICL-NUIM livingroom1 95-114 (inside the training range)".to_string(), icl_nuim::load(&icl, &icl_poses, 70..140)?, 25..45),
        ],
    };
    let step = settings.step;
    // What differs from the defaults, for the headings.
    let mut changed = if settings.sources_per_side == 1 { String::new() } else { format!("; {} sources per side", settings.sources_per_side) };
    if settings.scale_from != ScaleFrom::Fusion {
        let _ = write!(changed, "; scale_from {}, up to {} further frames measuring the poses' scale", enum_name(&settings.scale_from), settings.scale_sources);
    }
    if settings.pose_smoothing != DEFAULT_POSE_SMOOTHING {
        let _ = write!(changed, "; camera poses smoothed over {} frames each way", settings.pose_smoothing);
    }
    if settings.preset != Preset::Medium {
        let _ = write!(changed, "; built-in flow preset {}", settings.preset.name());
    }
    if network.is_none() {
        let _ = writeln!(out, "(no fusion model loaded: network rows left out)\n");
    }
    for (name, sequence, targets) in &sets {
        let s = evaluate(sequence, targets.clone(), settings, &flow, network, 11)?;
        let _ = writeln!(out, "## {name} (every {step}th frame a target; source poses perturbed by 1 deg / 5 cm; refinement with a 1 deg rotation prior unless said{changed})\n");
        let _ = writeln!(out, "| row | images | abs_rel | sq_rel | rmse | rmse_log | a1 | abs_rel (med.) | rmse (med.) | a1 (med.) | dense |");
        let _ = writeln!(out, "|---|---|---|---|---|---|---|---|---|---|---|");
        for (i, row) in ROWS.iter().enumerate() {
            let Some(m) = mean_report(&s.rows[i]) else { continue };
            let (r, ms) = (&m.raw.mean, &m.median_scaled.mean);
            let label = if i == 0 { format!("{row}, coverage {:.1}%", 100.0 * crate::bench::median(&s.coverage)) } else { row.to_string() };
            let dense = if i == 0 { "no" } else if s.dense[i] { "yes" } else { "NO" };
            let _ = writeln!(
                out,
                "| {label} | {} | {:.4} | {:.4} | {:.4} | {:.4} | {:.4} | {:.4} | {:.4} | {:.4} | {dense} |",
                m.raw.images, r.abs_rel, r.sq_rel, r.rmse, r.rmse_log, r.a1, ms.abs_rel, ms.rmse, ms.a1
            );
        }
        if network.is_some() {
            let _ = writeln!(out, "\nNetwork + refinement, mean abs_rel by decile of fused confidence (low to high; `(med.)`: each image multiplied by median(gt) / median(pred) first):\n");
            let cells = |sum: fn(&(f64, f64, usize)) -> f64| s.deciles.iter().map(|d| format!("{:.4}", sum(d) / d.2.max(1) as f64)).collect::<Vec<_>>().join(" | ");
            let _ = writeln!(
                out,
                "| decile | {} |\n|---|{}\n| abs_rel | {} |\n| abs_rel (med.) | {} |\n",
                (1..=10).map(|k| k.to_string()).collect::<Vec<_>>().join(" | "),
                "---|".repeat(10),
                cells(|d| d.0),
                cells(|d| d.1)
            );
        }
        if !s.targets.is_empty() {
            let _ = writeln!(out, "\nNetwork + refinement, target by target (`scale`: median(gt) / median(pred), the factor of the median-scaled columns; `median ratio`: the median of the pixels' gt / pred, which a view whose depths fall in two modes can hold far from it):\n");
            let _ = writeln!(out, "| target | flow proposals | abs_rel | abs_rel (med.) | scale | median ratio |\n|---|---|---|---|---|---|");
            for (frame, sources, r, ratio) in &s.targets {
                let _ = writeln!(out, "| {frame} | {sources} | {:.4} | {:.4} | {:.4} | {ratio:.4} |", r.raw.abs_rel, r.median_scaled.abs_rel, r.median_scaled.scale.unwrap_or(f64::NAN));
            }
            out.push('\n');
        }
        out.push('\n');
    }
    Ok(out)
}
