//! `flowdepth bench refine`: pose refinement on real indoor video, with and without the
//! rotation prior (see [`crate::refine`]). On 7-Scenes redkitchen (every 5th frame a
//! target, sources at T = 0.12 m among all frames, as `bench depth`) each source pose is
//! perturbed by exactly `rotation_deg` / `translation_m` (seeded) and the proposal of the
//! built-in flow is scored, per pair, by its median relative depth error (a GT pixel
//! without proposal counting as 1), metric and median-scaled; the table gives the median
//! over pairs, for the recorded (GT) pose, the perturbed pose unrefined, the paper's
//! refinement, and the refinement with rotation priors of several widths. Frames 0-199 are
//! the fusion network's training frames, where the prior's weight was chosen; 200-299 the
//! held-out ones.

use std::collections::BTreeMap;
use std::collections::btree_map::Entry;
use std::fmt::Write as _;
use std::path::Path;

use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

use super::depth::{median_relative_error, median_scale, used_frames, video_pairs};
use super::medians;
use crate::camera::relative_pose;
use crate::error::Result;
use crate::eval::datasets::seven_scenes;
use crate::eval::fusion_data::PoseNoise;
use crate::flow::{FlowEstimator, PosePrior};
use crate::proposal::{TwoView, default_sigma, flow_to_depth};
use crate::refine::{ROTATION_PRIOR_WEIGHT, RefineOptions, refine_pose};

/// Widths (degrees) of the rotation priors compared.
const PRIOR_DEG: [f64; 5] = [2.0, 1.4, 1.0, 0.7, 0.5];

/// The frame ranges of the table's columns: the training frames, then the held-out ones.
const RANGES: [std::ops::Range<usize>; 2] = [0..200, 200..300];

/// The report for redkitchen under `noise`.
pub fn run(data_root: &Path, flow: &dyn FlowEstimator, noise: PoseNoise) -> Result<String> {
    let root = data_root.join("seven_scenes/redkitchen");
    if !root.is_dir() {
        return Ok(format!("refinement benchmark data not found under {}: skipped\n", data_root.display()));
    }
    let all = seven_scenes::load_all(&root)?;
    let mut rows: Vec<String> = vec!["recorded pose".into(), "perturbed, not refined".into(), "refined, no prior (paper)".into()];
    rows.extend(PRIOR_DEG.iter().map(|d| format!("refined, rotation prior {d} deg")));
    let mut out = String::new();
    let _ = writeln!(
        out,
        "## Pose refinement on 7-Scenes redkitchen (source poses perturbed by {} deg / {} m, prior weight kappa = {ROTATION_PRIOR_WEIGHT})\n\n\
         median over pairs of the per-pair median relative depth error, metric / median-scaled\n",
        noise.rotation_deg, noise.translation_m
    );
    let mut header = String::from("| row |");
    let mut columns: Vec<Vec<String>> = vec![Vec::new(); rows.len()];
    for range in RANGES {
        let (sequence, pairs) = used_frames(&all, &video_pairs(&all, range.clone(), 5, all.scene.min_baseline_m()));
        let frames = sequence.frames.iter().map(|f| f.load()).collect::<Result<Vec<_>>>()?;
        let mut truths = BTreeMap::new();
        let mut rng = ChaCha8Rng::seed_from_u64(7);
        let mut errors: Vec<Vec<(f64, f64)>> = vec![Vec::new(); rows.len()];
        for &(t, s) in &pairs {
            let (tf, sf) = (&frames[t], &frames[s]);
            let truth = relative_pose(&tf.c2w, &sf.c2w);
            let initial = relative_pose(&tf.c2w, &noise.apply(&sf.c2w, true, &mut rng));
            if let Entry::Vacant(e) = truths.entry(t) {
                e.insert(sequence.frames[t].ground_truth(tf.image.width, tf.image.height)?);
            }
            let Some(gt) = &truths[&t] else { continue };
            let prior = PosePrior { k_target: tf.intrinsics, k_source: sf.intrinsics, t_ts: initial };
            let field = flow.estimate(&tf.image, &sf.image, Some(&prior))?;
            let sigma = default_sigma(tf.image.width);
            let refined = |rotation_prior_deg: Option<f64>| {
                let options = RefineOptions { rotation_prior_deg, ..RefineOptions::default() };
                refine_pose(&field, &tf.intrinsics, &sf.intrinsics, &initial, sigma, &options).map(|r| r.t_ts)
            };
            let mut poses = vec![truth, initial, refined(None)?];
            for d in PRIOR_DEG {
                poses.push(refined(Some(d))?);
            }
            for (k, pose) in poses.iter().enumerate() {
                let p = flow_to_depth(&field, &TwoView { k_target: &tf.intrinsics, k_source: &sf.intrinsics, t_ts: pose }, sigma);
                let metric = median_relative_error(&p, gt, all.max_depth_m, 1.0).0;
                let scaled = median_relative_error(&p, gt, all.max_depth_m, median_scale(&p.depth.data, &gt.data, all.max_depth_m)).0;
                errors[k].push((metric, scaled));
            }
        }
        let _ = write!(header, " frames {}-{} ({} pairs) |", range.start, range.end - 1, pairs.len());
        for (k, e) in errors.iter().enumerate() {
            let (metric, scaled) = medians(e);
            columns[k].push(format!("{metric:.4} / {scaled:.4}"));
        }
    }
    let _ = writeln!(out, "{header}\n|---|{}", "---|".repeat(RANGES.len()));
    for (row, cells) in rows.iter().zip(&columns) {
        let _ = writeln!(out, "| {row} | {} |", cells.join(" | "));
    }
    Ok(out)
}

