//! One scale for all flow proposals of a target, after pose refinement.
//!
//! The refinement's objective (paper eq. 4) cannot see |t| (scaling t scales d* and
//! leaves the reprojection error unchanged, see [`crate::refine`]), so every proposal
//! keeps the scale of its window pose's translation, and noise on the camera positions
//! gives each proposal of a target its own scale error (5 cm on a 12 cm baseline: up to
//! 40%). The proposals of one target see the same surfaces, so where two are confident,
//! ln d_i - ln d_0 is the log ratio of their translation errors. [`align_scales`]
//! measures it against the nearest-baseline proposal (median over the pixels where both
//! have confidence >= [`CONFIDENT`]) and moves every proposal that overlaps it to one
//! common scale: the mean of their log scales weighted by squared baseline (the inverse
//! variance of a scale error from independent position noise of each camera). The
//! window's poses still set that common scale; only the proposals' disagreement goes.
//! Depth and translation scale together, so confidences stay as they are.
//!
//! [`fit_poses_scale`] estimates the metric scale itself from the window's camera positions
//! (the pipeline options `scale_from: poses` and `combined`), with further frames of the
//! window whose proposals fill no slot ([`crate::select::scale_sources`]). With the ratio
//! r_i = ln(d_i / d_0) measured as above, a_i = |seen_i| exp(-r_i) is source i's distance at
//! the first proposal's scale (|seen_i| from the poses; its noise scales d_i alike, so it
//! cancels), and the true source centre is gamma a_i u_i (u_i: the refined direction). The
//! least-squares fit of gamma a_i u_i to the seen centres, gamma = sum a_i (u_i . seen_i) /
//! sum a_i^2, uses only each position's noise along u_i, weighted by squared distance; its
//! residuals give the standard deviation of ln gamma. With exactly 1 deg / 5 cm of noise on
//! each source, simulated on the camera centres of 7-Scenes redkitchen 200-299 (exact
//! ratios), the log scale error's rms is 0.19 from the target's one or two sources and
//! 0.02 with the 8 farthest frames. [`factor_to_proposals`] gives a fused depth the
//! proposals' scale afterwards: the network sets its own scale otherwise.

use nalgebra::Vector3;

use crate::camera::Pose;
use crate::grid::ScalarMap;
use crate::proposal::Proposal;

/// Confidence above which a proposal pixel counts for the scale ratio.
pub const CONFIDENT: f32 = 0.5;

/// Fewest pixels, as a fraction of the image, that two proposals must share confidently
/// for their ratio to be measured; a proposal with less overlap keeps its scale.
pub const MIN_OVERLAP_FRACTION: f64 = 0.01;

/// Where a flow proposal's source camera lies, seen from the target: the source centre in
/// the target camera frame by the window's poses (the initial relative pose, metres) and the
/// unit direction towards it by the refined pose.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Baseline {
    pub seen: Vector3<f64>,
    pub direction: Vector3<f64>,
}

impl Baseline {
    pub fn new(t_ts_initial: &Pose, t_ts_refined: &Pose) -> Self {
        let direction = t_ts_refined.inverse().translation.vector.try_normalize(f64::EPSILON).unwrap_or_else(Vector3::zeros);
        Baseline { seen: t_ts_initial.inverse().translation.vector, direction }
    }
}

/// Rescales the depths of `proposals` (flow proposals of one target, by increasing
/// baseline; `baselines` their baselines in metres) to a common scale, as the module says.
/// Returns each proposal's factor (1 for those left as they were); the caller scales the
/// translation of each relative pose by the same factor.
pub fn align_scales(proposals: &mut [Proposal], baselines: &[f64]) -> Vec<f64> {
    assert_eq!(proposals.len(), baselines.len(), "one baseline per proposal");
    let mut factors = vec![1.0; proposals.len()];
    let Some((reference, others)) = proposals.split_first() else {
        return factors;
    };
    let min_overlap = min_pixels(reference.depth.data.len());
    // ln(d_i / d_0) of every proposal that overlaps the reference (0 for the reference).
    let ratios: Vec<Option<f64>> = std::iter::once(Some(0.0))
        .chain(others.iter().map(|p| median_log_ratio(p, reference, min_overlap)))
        .collect();
    let (sum_w, sum_wr) = ratios
        .iter()
        .zip(baselines)
        .filter_map(|(r, b)| r.map(|r| (b * b, b * b * r)))
        .fold((0.0, 0.0), |(w, wr), (wi, wri)| (w + wi, wr + wri));
    if ratios.iter().filter(|r| r.is_some()).count() < 2 || sum_w <= 0.0 {
        return factors;
    }
    let common = sum_wr / sum_w;
    for ((proposal, ratio), factor) in proposals.iter_mut().zip(&ratios).zip(&mut factors) {
        if let Some(r) = ratio {
            *factor = (common - r).exp();
            let f = *factor as f32;
            proposal.depth.data.iter_mut().filter(|d| **d > 0.0).for_each(|d| *d *= f);
        }
    }
    factors
}

/// The poses' metric scale of a target's flow proposals, fitted by [`fit_poses_scale`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PosesScale {
    /// The factor that gives the first proposal, as flow-to-depth made it, the fitted scale.
    pub gamma: f64,
    /// The standard deviation of ln gamma, from the spread of the measurements about the
    /// fit; `None` with fewer than 3 measurements.
    pub ln_std: Option<f64>,
}

/// Fits the scale of `proposals` (before [`align_scales`]; `baselines` their source
/// cameras) and of `scale_only` (proposals of further frames, which fill no slot) to the
/// window's camera positions, as the module says; `None` with fewer than 2 proposals that
/// overlap the first.
pub fn fit_poses_scale(proposals: &[Proposal], baselines: &[Baseline], scale_only: &[(Proposal, Baseline)]) -> Option<PosesScale> {
    assert_eq!(proposals.len(), baselines.len(), "one baseline per proposal");
    let reference = proposals.first()?;
    let min_overlap = min_pixels(reference.depth.data.len());
    // (a_i, u_i . seen_i): a_i = |seen_i| d_0 / d_i is the source's distance at the first
    // proposal's scale, free of the position noise (it scales d_i and |seen_i| alike).
    let measured: Vec<(f64, f64)> = std::iter::once(Some(0.0))
        .chain(proposals[1..].iter().map(|p| median_log_ratio(p, reference, min_overlap)))
        .zip(baselines)
        .chain(scale_only.iter().map(|(p, b)| (median_log_ratio(p, reference, min_overlap), b)))
        .filter_map(|(r, b)| r.map(|r| (b.seen.norm() * (-r).exp(), b.direction.dot(&b.seen))))
        .collect();
    let (sum_aa, sum_ap) = measured.iter().fold((0.0, 0.0), |(aa, ap), (a, p)| (aa + a * a, ap + a * p));
    let gamma = sum_ap / sum_aa;
    if measured.len() < 2 || !(gamma > 0.0 && gamma.is_finite()) {
        return None;
    }
    let ln_std = (measured.len() > 2).then(|| {
        let residual: f64 = measured.iter().map(|(a, p)| (p - gamma * a).powi(2)).sum();
        (residual / (measured.len() - 1) as f64 / (gamma * gamma * sum_aa)).sqrt()
    });
    Some(PosesScale { gamma, ln_std })
}

/// The standard deviation of the fusion network's log scale on views it was not trained
/// on: the rms of the shipped model's per-image median ln(D / D_gt) over the validation
/// frames of `bench fusion --split validation` (7-Scenes 0.077, ICL-NUIM 0.020).
pub const NETWORK_LN_STD: f64 = 0.06;

/// The part of the poses' log scale error that the fit's residuals cannot show: a shift
/// common to every proposal of a target, which their ratios cancel. The refinement's turn of
/// the camera trades against its translation's direction (the two-view bas-relief ambiguity)
/// and, with |t| kept, moves every depth the same way, and recorded poses can disagree with
/// the images (7-Scenes). The root mean square of the fit's rms ln error on ICL-NUIM
/// livingroom1 95-114 (0.026) and on 7-Scenes redkitchen 110-129 (0.079), with the datasets'
/// poses, the 1 deg rotation prior and 8 further frames (docs/fusion-experiments.md, stop 31).
pub const POSES_COMMON_LN_STD: f64 = 0.059;

/// The weight of the poses' scale in [`crate::pipeline::ScaleFrom::Combined`]: the inverse
/// variance share of the poses' log scale (the fit's spread `ln_std` and
/// [`POSES_COMMON_LN_STD`]) against the fusion's [`NETWORK_LN_STD`]; 0 where the fit's
/// spread is unknown.
pub fn poses_weight(ln_std: Option<f64>) -> f64 {
    ln_std.map_or(0.0, |s| NETWORK_LN_STD.powi(2) / (NETWORK_LN_STD.powi(2) + s * s + POSES_COMMON_LN_STD.powi(2)))
}

/// The factor that gives a fused `depth` the scale of the target's flow `proposals`, that
/// is of the window's camera translations (the pipeline option `scale_from: poses`): exp of
/// the median ln(d_i / D) over every proposal's pixels with depth and confidence >=
/// [`CONFIDENT`] where D has depth too (pooled; after [`align_scales`] the proposals share one
/// scale). `None` with fewer such pixels than [`MIN_OVERLAP_FRACTION`] of the image.
pub fn factor_to_proposals(depth: &ScalarMap, proposals: &[Proposal]) -> Option<f64> {
    let logs = proposals
        .iter()
        .flat_map(|p| p.depth.data.iter().zip(&p.confidence.data).zip(&depth.data))
        .filter(|((d, c), fused)| **d > 0.0 && **c >= CONFIDENT && **fused > 0.0)
        .map(|((d, _), fused)| (d / fused).ln());
    median(logs, proposals.len() * depth.data.len(), min_pixels(depth.data.len())).map(f64::exp)
}

/// [`MIN_OVERLAP_FRACTION`] of an image of `pixels` pixels, at least 1.
fn min_pixels(pixels: usize) -> usize {
    ((pixels as f64 * MIN_OVERLAP_FRACTION).ceil() as usize).max(1)
}

/// The median of ln(d_a / d_b) over the pixels where both have depth and confidence >=
/// [`CONFIDENT`], or `None` with fewer than `min_overlap` such pixels.
fn median_log_ratio(a: &Proposal, b: &Proposal, min_overlap: usize) -> Option<f64> {
    let confident = |p: &Proposal, i: usize| p.depth.data[i] > 0.0 && p.confidence.data[i] >= CONFIDENT;
    let logs = (0..a.depth.data.len())
        .filter(|&i| confident(a, i) && confident(b, i))
        .map(|i| (a.depth.data[i] / b.depth.data[i]).ln());
    median(logs, a.depth.data.len(), min_overlap)
}

/// The upper median (element n / 2 in sorted order) of `values`, at most `most` of them,
/// or `None` with fewer than `min_count`. Room for `most` is reserved up front: collecting a
/// filtered iterator regrows the vector, which costs more than the selection.
pub(crate) fn median(values: impl Iterator<Item = f32>, most: usize, min_count: usize) -> Option<f64> {
    let mut gathered = Vec::with_capacity(most);
    gathered.extend(values);
    if gathered.len() < min_count {
        return None;
    }
    let mid = gathered.len() / 2;
    let (_, median, _) = gathered.select_nth_unstable_by(mid, f32::total_cmp);
    Some(f64::from(*median))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::grid::Grid;

    fn proposal(depth: Vec<f32>, confidence: Vec<f32>) -> Proposal {
        let n = depth.len();
        Proposal { depth: Grid { width: n, height: 1, data: depth }, confidence: Grid { width: n, height: 1, data: confidence } }
    }

    /// A proposal as flow-to-depth makes it from the refined direction and the seen
    /// translation: the truth times |seen| / |true|.
    fn from_source(truth: &[f32], true_centre: Vector3<f64>, noise: Vector3<f64>) -> (Proposal, Baseline) {
        let seen = true_centre + noise;
        let scale = (seen.norm() / true_centre.norm()) as f32;
        (proposal(truth.iter().map(|d| scale * d).collect(), vec![0.9; truth.len()]), Baseline { seen, direction: true_centre.normalize() })
    }

    #[test]
    fn the_poses_scale_counts_position_noise_along_the_refined_directions_only() {
        let truth: Vec<f32> = (0..200).map(|i| 1.0 + i as f32 / 100.0).collect();
        let centres = [Vector3::new(0.12, 0.0, 0.0), Vector3::new(-0.1, 0.05, 0.2), Vector3::new(0.0, 0.4, 0.0), Vector3::new(0.3, 0.0, 0.3)];
        let noises = [Vector3::new(-0.03, 0.04, 0.0), Vector3::new(0.02, -0.01, 0.03), Vector3::new(0.05, -0.02, 0.01), Vector3::new(0.0, 0.01, -0.04)];
        let made: Vec<_> = centres.iter().zip(&noises).map(|(c, n)| from_source(&truth, *c, *n)).collect();
        // Two slots (the second unconfident and wrong on a quarter of its pixels, which the
        // median must ignore) and two further frames.
        let mut slots = vec![made[0].0.clone(), made[1].0.clone()];
        slots[1].depth.data[..50].fill(9.0);
        slots[1].confidence.data[..50].fill(0.1);
        let fit = fit_poses_scale(&slots, &[made[0].1, made[1].1], &made[2..]).expect("a fit");
        // gamma d_0 = truth x (1 + sum |C| (u . n) / sum |C|^2).
        let (num, den) = centres.iter().zip(&noises).fold((0.0, 0.0), |(a, b), (c, n)| (a + c.norm() * c.normalize().dot(n), b + c.norm_squared()));
        let want = 1.0 + num / den;
        let got = fit.gamma * (centres[0] + noises[0]).norm() / 0.12;
        assert!((got - want).abs() < 1e-5, "{got} against {want}");
        // The residuals' spread: u . n - (gamma a - |C|) per source, over sum |C|^2.
        let residual: f64 = centres.iter().zip(&noises).map(|(c, n)| (c.normalize().dot(n) - (want - 1.0) * c.norm()).powi(2)).sum();
        let sd = (residual / 3.0 / (want * want * den)).sqrt();
        assert!((fit.ln_std.expect("4 measurements") - sd).abs() < 1e-4, "{:?} against {sd}", fit.ln_std);
        // Noise across the directions changes nothing; with 2 measurements there is no spread.
        let across = [Vector3::new(0.0, 0.03, -0.02), Vector3::new(0.04, 0.08, 0.0)];
        let made: Vec<_> = centres.iter().zip(&across).map(|(c, n)| from_source(&truth, *c, *n)).collect();
        let fit = fit_poses_scale(&[made[0].0.clone()], &[made[0].1], &made[1..]).expect("a fit");
        assert!((fit.gamma * (centres[0] + across[0]).norm() / 0.12 - 1.0).abs() < 1e-5, "{fit:?}");
        assert_eq!(fit.ln_std, None);
        // One proposal alone, or none overlapping it: no fit.
        assert_eq!(fit_poses_scale(&[made[0].0.clone()], &[made[0].1], &[]), None);
        let blind = (proposal(vec![1.0; 200], vec![0.0; 200]), made[1].1);
        assert_eq!(fit_poses_scale(&[made[0].0.clone()], &[made[0].1], &[blind]), None);
    }

    #[test]
    fn two_proposals_meet_at_the_squared_baseline_weighted_scale() {
        let truth: Vec<f32> = (0..200).map(|i| 1.0 + i as f32 / 100.0).collect();
        // Scale errors 0.8 and 1.5; the second is unconfident on a quarter of the pixels
        // and wrong there, which the median must ignore.
        let a = proposal(truth.iter().map(|d| 0.8 * d).collect(), vec![0.9; 200]);
        let b = proposal(
            truth.iter().enumerate().map(|(i, d)| if i < 50 { 9.0 } else { 1.5 * d }).collect(),
            (0..200).map(|i| if i < 50 { 0.1 } else { 0.8 }).collect(),
        );
        let mut ps = vec![a, b];
        let factors = align_scales(&mut ps, &[0.1, 0.2]);
        // Common ln scale: (0.01 ln 0.8 + 0.04 ln 1.5) / 0.05.
        let common = ((0.01 * 0.8f64.ln() + 0.04 * 1.5f64.ln()) / 0.05).exp();
        assert!((factors[0] - common / 0.8).abs() < 1e-5, "{factors:?}");
        assert!((factors[1] - common / 1.5).abs() < 1e-5, "{factors:?}");
        for (i, t) in truth.iter().enumerate().take(200).skip(50) {
            let want = common as f32 * t;
            assert!((ps[0].depth.data[i] - want).abs() < 1e-4 * want);
            assert!((ps[1].depth.data[i] - want).abs() < 1e-4 * want);
        }
        // Confidences are untouched.
        assert_eq!(ps[1].confidence.data[0], 0.1);
    }

    #[test]
    fn the_fused_depth_takes_the_confident_proposal_pixels_scale() {
        let truth: Vec<f32> = (0..200).map(|i| 1.0 + i as f32 / 100.0).collect();
        let fused = Grid { width: 200, height: 1, data: truth.iter().map(|d| 2.0 * d).collect() };
        // Both proposals 0.9 x truth where confident; wrong (and unconfident) elsewhere.
        let p = |from: usize| {
            let depth = truth.iter().enumerate().map(|(i, d)| if i < from { 50.0 } else { 0.9 * d }).collect();
            proposal(depth, (0..200).map(|i| if i < from { 0.2 } else { 0.7 }).collect())
        };
        let factor = factor_to_proposals(&fused, &[p(40), p(120)]).unwrap();
        assert!((factor - 0.45).abs() < 1e-5, "{factor}");
        // One confident pixel of 200 is below MIN_OVERLAP_FRACTION (2 pixels); two reach it.
        assert_eq!(factor_to_proposals(&fused, &[p(199)]), None);
        assert!(factor_to_proposals(&fused, &[p(198)]).is_some());
        assert_eq!(factor_to_proposals(&fused, &[]), None);
    }

    #[test]
    fn without_overlap_or_with_one_proposal_nothing_changes() {
        let a = proposal(vec![1.0; 100], vec![0.9; 100]);
        let b = proposal(vec![2.0; 100], (0..100).map(|i| if i == 0 { 0.9 } else { 0.0 }).collect());
        let mut ps = vec![a.clone(), b.clone()];
        // 1 shared confident pixel of 100 reaches MIN_OVERLAP_FRACTION: measured.
        assert_ne!(align_scales(&mut ps, &[1.0, 1.0]), vec![1.0, 1.0]);
        let b_none = proposal(vec![2.0; 100], vec![0.0; 100]);
        let mut ps = vec![a.clone(), b_none.clone()];
        assert_eq!(align_scales(&mut ps, &[1.0, 1.0]), vec![1.0, 1.0]);
        assert_eq!(ps, vec![a.clone(), b_none]);
        let mut one = vec![a.clone()];
        assert_eq!(align_scales(&mut one, &[1.0]), vec![1.0]);
        assert_eq!(one, vec![a]);
        assert!(align_scales(&mut [], &[]).is_empty());
    }
}
