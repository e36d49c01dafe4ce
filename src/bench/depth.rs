//! `flowdepth bench depth`: the flow-to-depth proposals from the built-in flow on real
//! data in `shared/data` — rectified stereo pairs as two-view windows, pose refinement
//! on KITTI odometry, and 7-Scenes video pairs (against OpenCV DIS MEDIUM flow). The flow
//! always gets the window's pose prior, as in the pipeline.
//!
//! The acceptance criteria printed after the tables (those of the flow issue, meant for
//! the default `medium` preset):
//!
//! 1. stereo, on ground-truth pixels with confidence >= 0.5, which must be >= 70% of
//!    them: abs_rel <= 0.08 metric on Middlebury 2014 Motorcycle, <= 0.12 median-scaled
//!    on KITTI 2015 000046;
//! 2. KITTI odometry refinement from 1 deg / 5 deg perturbed poses: median errors
//!    <= 0.1 deg rotation and <= 1 deg translation direction over >= 20 pairs;
//! 3. 7-Scenes: the median over pairs of the per-pair median relative depth error (a GT
//!    pixel without proposal depth counting as an error of 1)
//!    <= 0.055 and <= 0.8 x that of OpenCV DIS MEDIUM flow computed in the same run.

use std::fmt::Write as _;
use std::path::Path;

use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

use super::{median, medians};
use crate::camera::{Intrinsics, centre, relative_pose, rotation_error_deg, translation_direction_error_deg};
use crate::error::Result;
use crate::eval::datasets::{Sequence, StereoPair, kitti_odometry, kitti_stereo, middlebury_stereo, seven_scenes};
use crate::flow::{FlowEstimator, PosePrior};
use crate::grid::{FlowField, ScalarMap};
use crate::pipeline::Frame;
use crate::proposal::{Proposal, TwoView, default_sigma, flow_to_depth};
use crate::refine::{RefineOptions, refine_pose};
use crate::select::select_sources;
use crate::synthetic::perturbed_pose;

/// Accuracy of a stereo pair's proposal on ground-truth pixels with confidence >= 0.5.
#[derive(Debug, Clone)]
pub struct StereoScore {
    pub name: &'static str,
    /// Fraction of ground-truth pixels with confidence >= 0.5.
    pub coverage: f64,
    pub abs_rel_metric: f64,
    pub abs_rel_median_scaled: f64,
}

/// The proposal of a two-view stereo window with the known geometry (no refinement).
pub fn stereo_proposal(pair: &StereoPair, flow: &dyn FlowEstimator) -> Result<Proposal> {
    let t_ts = relative_pose(&pair.left.c2w, &pair.right.c2w);
    let prior = PosePrior { k_target: pair.left.intrinsics, k_source: pair.right.intrinsics, t_ts };
    let field = flow.estimate(&pair.left.image, &pair.right.image, Some(&prior))?;
    let view = TwoView { k_target: &pair.left.intrinsics, k_source: &pair.right.intrinsics, t_ts: &t_ts };
    Ok(flow_to_depth(&field, &view, default_sigma(pair.left.image.width)))
}

/// abs_rel over the pixels where `gt > 0`, `pred > 0` and `keep`, metric and
/// median-scaled, and the number of such pixels.
fn abs_rel(pred: &ScalarMap, gt: &ScalarMap, keep: impl Fn(usize) -> bool) -> (f64, f64, usize) {
    let pairs: Vec<(f64, f64)> = (0..gt.len())
        .filter(|&i| gt.data[i] > 0.0 && pred.data[i] > 0.0 && keep(i))
        .map(|i| (pred.data[i] as f64, gt.data[i] as f64))
        .collect();
    if pairs.is_empty() {
        return (f64::NAN, f64::NAN, 0);
    }
    let rel = |scale: f64| pairs.iter().map(|(p, g)| (p * scale - g).abs() / g).sum::<f64>() / pairs.len() as f64;
    let (pred_median, gt_median) = medians(&pairs);
    let scale = gt_median / pred_median;
    (rel(1.0), rel(scale), pairs.len())
}

pub fn score_stereo(name: &'static str, pair: &StereoPair, proposal: &Proposal) -> StereoScore {
    let gt_pixels = pair.depth.data.iter().filter(|&&d| d > 0.0).count();
    let (metric, scaled, n) = abs_rel(&proposal.depth, &pair.depth, |i| proposal.confidence.data[i] >= 0.5);
    StereoScore { name, coverage: n as f64 / gt_pixels.max(1) as f64, abs_rel_metric: metric, abs_rel_median_scaled: scaled }
}

/// The stereo pairs of `shared/data`: Middlebury 2014 Motorcycle (its calib.txt) and
/// KITTI 2015 000046 with the 1242x375 KITTI raw calibration (f = 721.5377 px,
/// B = 0.5327 m), since KITTI 2015's own calibration is not in the data.
pub fn stereo_pairs(data_root: &Path) -> Result<Vec<(&'static str, StereoPair)>> {
    let kitti_k = Intrinsics { fx: 721.5377, fy: 721.5377, cx: 609.5593, cy: 172.854 };
    Ok(vec![
        ("Middlebury 2014 Motorcycle (metric)", middlebury_stereo::load(&data_root.join("middlebury_stereo_2014/trainingQ/Motorcycle"))?),
        ("KITTI 2015 000046 (median-scaled)", kitti_stereo::load(&data_root.join("kitti_stereo_2015/training"), "000046_10", kitti_k, 0.5327)?),
    ])
}

/// Pose refinement from perturbed poses with the built-in flow.
#[derive(Debug, Clone)]
pub struct RefineScore {
    pub pairs: usize,
    /// Per pair: (rotation, translation direction) error in degrees after refinement.
    pub errors: Vec<(f64, f64)>,
}

/// For each target of `frames` with a source at `threshold_m` (the nearest ahead, else
/// behind), the GT relative pose perturbed by exactly `rot_deg` / `dir_deg` about random
/// axes (seeded), refined with the flow of `flow`.
pub fn refine_from_perturbed(
    frames: &[Frame],
    threshold_m: f64,
    rot_deg: f64,
    dir_deg: f64,
    flow: &dyn FlowEstimator,
    seed: u64,
) -> Result<RefineScore> {
    let centres: Vec<_> = frames.iter().map(|f| centre(&f.c2w)).collect();
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let mut errors = Vec::new();
    for t in 0..frames.len() {
        let sources = select_sources(&centres, t, threshold_m, 1);
        let Some(&s) = sources.fwd.first().or(sources.back.first()) else { continue };
        let (tf, sf) = (&frames[t], &frames[s]);
        let truth = relative_pose(&tf.c2w, &sf.c2w);
        let initial = perturbed_pose(&truth, rot_deg, dir_deg, 1.0, &mut rng);
        let prior = PosePrior { k_target: tf.intrinsics, k_source: sf.intrinsics, t_ts: initial };
        let field = flow.estimate(&tf.image, &sf.image, Some(&prior))?;
        let sigma = default_sigma(tf.image.width);
        let r = refine_pose(&field, &tf.intrinsics, &sf.intrinsics, &initial, sigma, &RefineOptions::default())?;
        errors.push((rotation_error_deg(&r.t_ts, &truth), translation_direction_error_deg(&r.t_ts, &truth)));
    }
    Ok(RefineScore { pairs: errors.len(), errors })
}

/// Median relative depth error of a proposal (its depth times `scale`) over the pixels
/// with ground truth (below `max_depth_m`), a pixel without proposal depth counting as an
/// error of 1 (depth 0: a flow that fails on most of the image must not score on the few
/// pixels it gets), and the fraction of those pixels that have a proposal.
pub fn median_relative_error(proposal: &Proposal, gt: &ScalarMap, max_depth_m: f64, scale: f64) -> (f64, f64) {
    let rel: Vec<f64> = (0..gt.len())
        .filter(|&i| gt.data[i] > 0.0 && (gt.data[i] as f64) < max_depth_m)
        .map(|i| {
            let (d, g) = (proposal.depth.data[i] as f64, gt.data[i] as f64);
            if d > 0.0 { (d * scale - g).abs() / g } else { 1.0 }
        })
        .collect();
    let covered = (0..gt.len()).filter(|&i| gt.data[i] > 0.0 && (gt.data[i] as f64) < max_depth_m && proposal.depth.data[i] > 0.0).count();
    (median(&rel), covered as f64 / rel.len().max(1) as f64)
}

/// The (target, source) pairs of a video evaluation: every `step`-th frame of `targets` a
/// target, its sources chosen at `threshold_m` among all the frames of the sequence (a
/// target near the start of the range may take a source before it).
pub fn video_pairs(sequence: &Sequence, targets: std::ops::Range<usize>, step: usize, threshold_m: f64) -> Vec<(usize, usize)> {
    let centres: Vec<_> = sequence.frames.iter().map(|f| centre(&f.c2w)).collect();
    targets.step_by(step).flat_map(|t| select_sources(&centres, t, threshold_m, 1).frames().map(move |s| (t, s)).collect::<Vec<_>>()).collect()
}

/// The frames `pairs` use, and the pairs renumbered into them.
pub(super) fn used_frames(sequence: &Sequence, pairs: &[(usize, usize)]) -> (Sequence, Vec<(usize, usize)>) {
    let used: std::collections::BTreeSet<usize> = pairs.iter().flat_map(|&(t, s)| [t, s]).collect();
    let at: std::collections::BTreeMap<usize, usize> = used.iter().enumerate().map(|(i, &f)| (f, i)).collect();
    let subset = Sequence { frames: used.iter().map(|&f| sequence.frames[f].clone()).collect(), scene: sequence.scene, max_depth_m: sequence.max_depth_m };
    (subset, pairs.iter().map(|&(t, s)| (at[&t], at[&s])).collect())
}

/// Median of gt / pred over the pixels that have both (only used where some have: a
/// proposal without depth scores 1 whatever its scale).
pub(super) fn median_scale(pred: &[f32], gt: &[f32], max_depth_m: f64) -> f64 {
    median(&pred.iter().zip(gt).filter(|(p, g)| **p > 0.0 && **g > 0.0 && (**g as f64) < max_depth_m).map(|(p, g)| (*g / *p) as f64).collect::<Vec<_>>())
}

/// One video pair's proposal against the ground truth.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct VideoPairScore {
    /// Median relative error ([`median_relative_error`], metric).
    pub error: f64,
    /// Fraction of the GT pixels with proposal depth.
    pub coverage: f64,
    /// The pair's scale error: the median of gt / d over the pixels with both.
    pub scale: f64,
    /// The median relative error of the proposal times `scale`.
    pub error_scaled: f64,
}

/// Per pair of a video: the scores of the proposal from the flows `flows[i]` of
/// `pairs[i]`, with the GT poses.
pub fn score_video_pairs(sequence: &Sequence, frames: &[Frame], pairs: &[(usize, usize)], flows: &[FlowField]) -> Result<Vec<VideoPairScore>> {
    pairs
        .iter()
        .zip(flows)
        .map(|(&(t, s), field)| {
            let (tf, sf) = (&frames[t], &frames[s]);
            let t_ts = relative_pose(&tf.c2w, &sf.c2w);
            let view = TwoView { k_target: &tf.intrinsics, k_source: &sf.intrinsics, t_ts: &t_ts };
            let proposal = flow_to_depth(field, &view, default_sigma(tf.image.width));
            let gt = sequence.frames[t].ground_truth(tf.image.width, tf.image.height)?.unwrap_or_else(|| crate::grid::Grid::filled(0, 0, 0.0));
            let (error, coverage) = median_relative_error(&proposal, &gt, sequence.max_depth_m, 1.0);
            let scale = median_scale(&proposal.depth.data, &gt.data, sequence.max_depth_m);
            let error_scaled = if scale.is_finite() { median_relative_error(&proposal, &gt, sequence.max_depth_m, scale).0 } else { error };
            Ok(VideoPairScore { error, coverage, scale, error_scaled })
        })
        .collect()
}

/// Medians over pairs: (error, coverage, error_scaled).
fn video_medians(scores: &[VideoPairScore]) -> (f64, f64, f64) {
    let of = |f: fn(&VideoPairScore) -> f64| median(&scores.iter().map(f).collect::<Vec<_>>());
    (of(|s| s.error), of(|s| s.coverage), of(|s| s.error_scaled))
}

/// What `bench depth` prints besides its tables.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct DepthBenchOptions {
    /// Also a table of the 7-Scenes pairs one by one.
    pub per_pair: bool,
}

impl DepthBenchOptions {
    /// The options from the environment: `FLOWDEPTH_BENCH_PER_PAIR` set to anything but
    /// `0` or empty turns on `per_pair`.
    pub fn from_env() -> DepthBenchOptions {
        let per_pair = std::env::var("FLOWDEPTH_BENCH_PER_PAIR").is_ok_and(|v| !v.is_empty() && v != "0");
        DepthBenchOptions { per_pair }
    }
}

/// One acceptance criterion of the depth benchmark.
#[derive(Debug, Clone, PartialEq)]
pub struct DepthCriterion {
    pub what: &'static str,
    pub text: String,
    pub pass: bool,
}

/// Criterion 1 for one stereo pair: abs_rel (metric or median-scaled) at most `limit` on
/// a coverage of at least 70%.
pub fn stereo_criterion(what: &'static str, s: &StereoScore, metric: bool, limit: f64) -> DepthCriterion {
    let (value, kind) = if metric { (s.abs_rel_metric, "metric") } else { (s.abs_rel_median_scaled, "median-scaled") };
    DepthCriterion {
        what,
        text: format!("abs_rel {kind} {value:.4} <= {limit} on {:.1}% >= 70% of GT pixels", 100.0 * s.coverage),
        pass: value <= limit && s.coverage >= 0.7,
    }
}

/// Criterion 2: median refinement errors at most 0.1 deg / 1 deg over at least 20 pairs.
pub fn refine_criterion(r: &RefineScore) -> DepthCriterion {
    let (rot, dir) = refine_medians(r);
    DepthCriterion {
        what: "KITTI odometry",
        text: format!("median {rot:.3} deg rotation <= 0.1, {dir:.3} deg translation dir. <= 1 ({} pairs >= 20)", r.pairs),
        pass: rot <= 0.1 && dir <= 1.0 && r.pairs >= 20,
    }
}

/// Criterion 3: the built-in figure at most 0.055 and at most 0.8 x DIS MEDIUM's.
pub fn video_criteria(ours: f64, dis: Option<f64>) -> Vec<DepthCriterion> {
    let mut out = vec![DepthCriterion { what: "7-Scenes", text: format!("median rel. error {ours:.4} <= 0.055"), pass: ours <= 0.055 }];
    match dis {
        Some(dis) => out.push(DepthCriterion {
            what: "7-Scenes",
            text: format!("median rel. error {ours:.4} <= 0.8 x DIS MEDIUM = {:.4} ({:.3}x)", 0.8 * dis, ours / dis),
            pass: ours <= 0.8 * dis,
        }),
        None => out.push(DepthCriterion { what: "7-Scenes", text: "<= 0.8 x DIS MEDIUM: DIS did not run".into(), pass: false }),
    }
    out
}

fn refine_medians(r: &RefineScore) -> (f64, f64) {
    medians(&r.errors)
}

/// Median over pixels of the end-point distance between two flows of the same size.
fn median_flow_difference(a: &FlowField, b: &FlowField) -> f64 {
    if !a.same_size(b) {
        return f64::NAN;
    }
    median(&a.data.iter().zip(&b.data).map(|(p, q)| ((p[0] - q[0]) as f64).hypot((p[1] - q[1]) as f64)).collect::<Vec<_>>())
}

/// Runs the whole depth benchmark with the options of the environment
/// ([`DepthBenchOptions::from_env`]) and returns its printed report.
pub fn run(data_root: &Path, flow: &dyn FlowEstimator, threads: usize) -> Result<String> {
    run_with(data_root, flow, threads, &DepthBenchOptions::from_env())
}

/// Runs the whole depth benchmark and returns its printed report: the tables, then one
/// PASS/FAIL line per acceptance criterion.
pub fn run_with(data_root: &Path, flow: &dyn FlowEstimator, threads: usize, options: &DepthBenchOptions) -> Result<String> {
    let mut out = String::new();
    if !data_root.join("middlebury_stereo_2014").exists() {
        return Ok(format!("depth benchmark data not found under {}: skipped\n", data_root.display()));
    }
    let mut criteria = Vec::new();
    let _ = writeln!(out, "## Stereo pairs as two-view windows (built-in flow `{}` with the pose prior, known geometry, no refinement)\n", flow.name());
    let _ = writeln!(out, "| pair | GT pixels with conf >= 0.5 | abs_rel metric | abs_rel median-scaled |\n|---|---|---|---|");
    for (i, (name, pair)) in stereo_pairs(data_root)?.into_iter().enumerate() {
        let s = score_stereo(name, &pair, &stereo_proposal(&pair, flow)?);
        let _ = writeln!(out, "| {} | {:.1}% | {:.4} | {:.4} |", s.name, 100.0 * s.coverage, s.abs_rel_metric, s.abs_rel_median_scaled);
        criteria.push(match i {
            0 => stereo_criterion("Middlebury", &s, true, 0.08),
            _ => stereo_criterion("KITTI 2015", &s, false, 0.12),
        });
    }
    let kitti = kitti_odometry::load(&data_root.join("kitti_odometry/KITTI_sequence_1"))?;
    let frames = kitti.frames.iter().map(|f| f.load()).collect::<Result<Vec<_>>>()?;
    let r = refine_from_perturbed(&frames, kitti.scene.min_baseline_m(), 1.0, 5.0, flow, 7)?;
    let (rot, dir) = refine_medians(&r);
    let _ = writeln!(
        out,
        "\n## Pose refinement, KITTI odometry (GT poses perturbed by 1 deg rotation and 5 deg translation direction, flow with the perturbed prior)\n\n\
         | pairs | median rotation error | median translation direction error | max rotation | max translation direction |\n\
         |---|---|---|---|---|\n\
         | {} | {rot:.3} deg | {dir:.3} deg | {:.3} deg | {:.3} deg |",
        r.pairs,
        r.errors.iter().fold(0.0f64, |a, e| a.max(e.0)),
        r.errors.iter().fold(0.0f64, |a, e| a.max(e.1)),
    );
    criteria.push(refine_criterion(&r));
    let root = data_root.join("seven_scenes/redkitchen");
    let all = seven_scenes::load_all(&root)?;
    let (sequence, pairs) = used_frames(&all, &video_pairs(&all, 200..300.min(all.frames.len()), 5, all.scene.min_baseline_m()));
    let frames = sequence.frames.iter().map(|f| f.load()).collect::<Result<Vec<_>>>()?;
    let ours: Vec<FlowField> = pairs
        .iter()
        .map(|&(t, s)| {
            let prior = PosePrior { k_target: frames[t].intrinsics, k_source: frames[s].intrinsics, t_ts: relative_pose(&frames[t].c2w, &frames[s].c2w) };
            flow.estimate(&frames[t].image, &frames[s].image, Some(&prior))
        })
        .collect::<Result<_>>()?;
    let ours_pairs = score_video_pairs(&sequence, &frames, &pairs, &ours)?;
    let (ours_err, ours_cov, ours_scaled) = video_medians(&ours_pairs);
    let _ = writeln!(
        out,
        "\n## 7-Scenes redkitchen 200-299 (every 5th frame a target, sources at T = 0.12 m among all frames, GT poses)\n\n\
         The last column takes out each pair's scale error (its proposal times the median of gt / d): a diagnostic, not the criterion.\n\n\
         | flow | pairs | median over pairs of the median relative depth error | median coverage | the same, each pair's scale taken out |\n|---|---|---|---|---|\n\
         | built-in `{}` (with pose prior) | {} | {ours_err:.4} | {:.1}% | {ours_scaled:.4} |",
        flow.name(),
        pairs.len(),
        100.0 * ours_cov
    );
    let specs: Vec<(String, &Path, &Path)> =
        pairs.iter().map(|&(t, s)| (format!("{t}_{s}"), sequence.frames[t].image.as_path(), sequence.frames[s].image.as_path())).collect();
    let dis = match super::flow::opencv_dis(&specs, &["medium"], threads, 1, 0) {
        Ok(runs) => {
            let flows: Vec<FlowField> = runs.into_iter().filter_map(|mut r| r.remove("medium").map(|f| f.0)).collect();
            let dis_pairs = score_video_pairs(&sequence, &frames, &pairs, &flows)?;
            let (dis_err, dis_cov, dis_scaled) = video_medians(&dis_pairs);
            let _ = writeln!(out, "| OpenCV DIS MEDIUM (no prior) | {} | {dis_err:.4} | {:.1}% | {dis_scaled:.4} |", pairs.len(), 100.0 * dis_cov);
            let _ = writeln!(out, "\nratio built-in / DIS MEDIUM: {:.3} (each pair's scale taken out: {:.3})", ours_err / dis_err, ours_scaled / dis_scaled);
            Some((dis_err, dis_pairs, flows))
        }
        Err(e) => {
            let _ = writeln!(out, "\nOpenCV DIS MEDIUM could not run: {e}");
            None
        }
    };
    if options.per_pair {
        let _ = writeln!(
            out,
            "\n### 7-Scenes pairs (frame numbers in the sequence)\n\n\
             | target | source | rotation | baseline | built-in median rel. error | DIS MEDIUM | built-in / DIS | coverage built-in / DIS | median \\|built-in - DIS\\| flow | scale (median gt / d) built-in / DIS | error with it, built-in / DIS |\n\
             |---|---|---|---|---|---|---|---|---|---|---|"
        );
        for (i, &(t, s)) in pairs.iter().enumerate() {
            let t_ts = relative_pose(&frames[t].c2w, &frames[s].c2w);
            let (name_t, name_s) = (&frames[t].name, &frames[s].name);
            let rot = rotation_error_deg(&t_ts, &crate::camera::Pose::identity());
            let base = t_ts.translation.vector.norm();
            let o = ours_pairs[i];
            let d = dis.as_ref().map(|(_, dp, _)| dp[i]);
            // "ours / DIS" cells; "-" where DIS could not run.
            let both = |f: &dyn Fn(&VideoPairScore) -> String| format!("{} / {}", f(&o), d.as_ref().map_or("-".into(), f));
            let cov = both(&|p| format!("{:.1}%", 100.0 * p.coverage));
            let scale = both(&|p| format!("{:.3}", p.scale));
            let scaled = both(&|p| format!("{:.4}", p.error_scaled));
            let (d_err, ratio) = d.map_or(("-".into(), "-".into()), |d| (format!("{:.4}", d.error), format!("{:.3}", o.error / d.error)));
            let diff = dis.as_ref().map_or("-".into(), |(_, _, flows)| format!("{:.2} px", median_flow_difference(&ours[i], &flows[i])));
            let _ = writeln!(out, "| {name_t} | {name_s} | {rot:.1} deg | {base:.3} m | {:.4} | {d_err} | {ratio} | {cov} | {diff} | {scale} | {scaled} |", o.error);
        }
    }
    criteria.extend(video_criteria(ours_err, dis.as_ref().map(|d| d.0)));
    let _ = writeln!(out, "\nacceptance (the flow issue's criteria, set for the default `medium` preset):");
    for c in &criteria {
        let _ = writeln!(out, "  {:<15} {:<82} {}", c.what, c.text, if c.pass { "PASS" } else { "FAIL" });
    }
    let failed = criteria.iter().filter(|c| !c.pass).count();
    let _ = writeln!(out, "{} passed, {} failed", criteria.len() - failed, failed);
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn criteria_check_their_thresholds() {
        let stereo = |coverage, metric, scaled| StereoScore { name: "p", coverage, abs_rel_metric: metric, abs_rel_median_scaled: scaled };
        assert!(stereo_criterion("m", &stereo(0.9, 0.08, 0.5), true, 0.08).pass);
        assert!(!stereo_criterion("m", &stereo(0.9, 0.081, 0.0), true, 0.08).pass);
        assert!(!stereo_criterion("m", &stereo(0.69, 0.01, 0.01), true, 0.08).pass, "coverage below 70%");
        assert!(stereo_criterion("k", &stereo(0.9, 0.5, 0.12), false, 0.12).pass);
        let refine = |n: usize, rot: f64, dir: f64| RefineScore { pairs: n, errors: vec![(rot, dir); n] };
        assert!(refine_criterion(&refine(20, 0.1, 1.0)).pass);
        assert!(!refine_criterion(&refine(19, 0.05, 0.5)).pass, "too few pairs");
        assert!(!refine_criterion(&refine(30, 0.11, 0.5)).pass);
        assert!(!refine_criterion(&refine(30, 0.05, 1.1)).pass);
        let pass = |ours, dis| video_criteria(ours, dis).iter().map(|c| c.pass).collect::<Vec<_>>();
        assert_eq!(pass(0.05, Some(0.0625)), [true, true]);
        assert_eq!(pass(0.05, Some(0.06)), [true, false]);
        assert_eq!(pass(0.06, Some(0.1)), [false, true]);
        assert_eq!(pass(0.05, None), [true, false]);
    }

    #[test]
    fn a_pair_s_scale_error_is_measured_and_taken_out() {
        use crate::grid::Grid;
        // GT 1..4 m (one pixel invalid, one beyond the range); the proposal 1.25x too deep
        // everywhere but one pixel without depth.
        let gt = Grid::from_vec(3, 2, vec![1.0, 2.0, 3.0, 4.0, 0.0, 20.0]).unwrap();
        let depth = Grid::from_vec(3, 2, vec![1.25, 2.5, 0.0, 5.0, 1.0, 25.0]).unwrap();
        let proposal = Proposal { confidence: Grid::filled(3, 2, 1.0), depth };
        let scale = median_scale(&proposal.depth.data, &gt.data, 10.0);
        assert!((scale - 0.8).abs() < 1e-6, "{scale}");
        let (metric, coverage) = median_relative_error(&proposal, &gt, 10.0, 1.0);
        assert!((metric - 0.25).abs() < 1e-6 && (coverage - 0.75).abs() < 1e-9, "{metric} {coverage}");
        // Scaled: errors 0, 0, 1 (no depth), 0.
        assert!(median_relative_error(&proposal, &gt, 10.0, scale).0 < 1e-6);
    }

    #[test]
    fn missing_data_is_reported_as_skipped() {
        let dir = tempfile::tempdir().unwrap();
        let flow = crate::flow::builtin::BuiltinFlow::default();
        let report = run_with(dir.path(), &flow, 1, &DepthBenchOptions { per_pair: true }).unwrap();
        assert!(report.contains("skipped"), "{report}");
    }
}
