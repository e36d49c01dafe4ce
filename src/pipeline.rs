//! A window of frames in, per-target depth and confidence out: the one entry point the
//! front ends (CLI, REST, gRPC) call.
//!
//! For each target: pick sources by baseline ([`crate::select`]), get the flow
//! target -> source ([`FlowProvider`]), refine each relative pose ([`crate::refine`]),
//! compute the flow-to-depth proposals ([`crate::proposal`]), bring them to one scale
//! ([`crate::scale`]) and fuse them
//! ([`crate::fusion`]).

use std::collections::BTreeMap;
use std::time::Instant;

use nalgebra::Vector3;
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use crate::camera::{Intrinsics, Pose, centre, relative_pose};
use crate::error::{Error, Result};
use crate::flow::{FlowProvider, PosePrior};
use crate::fusion::{DEFAULT_EXTERNAL_CONFIDENCE, FusionMode, Fusions, SLOTS};
use crate::fusion::Fusion;
use crate::grid::{FlowField, Grid, RgbImage, ScalarMap};
use crate::proposal::{Proposal, TwoView, default_sigma, flow_to_depth};
use crate::refine::{RefineOptions, Refinement, refine_pose};
use crate::scale::{Baseline, PosesScale, align_scales, factor_to_proposals, fit_poses_scale, poses_weight};
use crate::select::{ScenePreset, Sources, scale_sources, select_sources};
use crate::trajectory::smooth_poses;

/// One frame of a window: its image, intrinsics and camera-to-world pose.
#[derive(Debug, Clone)]
pub struct Frame {
    pub name: String,
    pub image: RgbImage,
    pub intrinsics: Intrinsics,
    pub c2w: Pose,
}

/// Per-request knobs.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct Options {
    /// Source-selection threshold T in metres (overrides `scene`).
    pub min_baseline_m: Option<f64>,
    /// The paper's threshold by scene: outdoor 0.8 m, indoor 0.12 m.
    pub scene: ScenePreset,
    /// Sources per side, 1 (the paper) or 2 (the second beyond 2 T, [`crate::select`]); the
    /// second ones only take slots that external proposals leave free.
    pub sources_per_side: usize,
    /// Half-width in frames of the camera poses' temporal smoothing
    /// ([`crate::trajectory`]); 0: the poses as given.
    pub pose_smoothing: usize,
    /// Confidence scale in pixels at the target's own width; default 20 * width / 1242.
    pub sigma: Option<f64>,
    /// Refine each relative pose before computing its proposal (paper eq. 4).
    pub refine: bool,
    pub refine_options: RefineOptions,
    /// Under `scale_from` poses or combined, the most further frames of the window (not
    /// sources, baseline > T, evenly spaced over the window, [`crate::select::scale_sources`])
    /// whose proposals only measure the poses' scale ([`crate::scale::fit_poses_scale`]);
    /// 0: the sources alone.
    pub scale_sources: usize,
    /// Which fusion combines the proposals; default: the network where one is loaded,
    /// else classical fusion.
    pub fusion: Option<FusionMode>,
    /// Where the fused depth's metric scale comes from: the fusion's own answer (default)
    /// or the window's camera translations through the flow proposals.
    pub scale_from: ScaleFrom,
}

/// The default `pose_smoothing`: the poses as given (the shipped fusion network was trained
/// on proposals from unsmoothed poses; README "Smoothed camera poses").
pub const DEFAULT_POSE_SMOOTHING: usize = 0;
/// The largest `pose_smoothing` accepted.
pub const MAX_POSE_SMOOTHING: usize = 1000;
/// The default `scale_sources`.
pub const DEFAULT_SCALE_SOURCES: usize = 8;
/// The largest `scale_sources` accepted.
pub const MAX_SCALE_SOURCES: usize = 64;

/// The source of the fused depth's metric scale.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ScaleFrom {
    /// What the fusion returns. The network's scale comes mostly from the image (it keeps
    /// about a tenth of the proposals' scale: README "Where the network's metric scale
    /// comes from"), which suits poses with noise comparable to the baselines.
    #[default]
    Fusion,
    /// The fused depth given the scale of the poses' translations: the flow proposals' scale
    /// ([`crate::scale::factor_to_proposals`]) as fitted to the window's camera positions
    /// with `scale_sources` further frames ([`crate::scale::fit_poses_scale`]). The
    /// confidence stays the fusion's.
    Poses,
    /// The fusion's and the poses' log scales weighted by their inverse variances
    /// ([`crate::scale::poses_weight`]); the fusion's where the poses' spread is unknown
    /// (fewer than 3 proposals measured it). The confidence stays the fusion's.
    Combined,
}

impl Default for Options {
    fn default() -> Self {
        Options {
            min_baseline_m: None,
            scene: ScenePreset::Outdoor,
            sources_per_side: 1,
            pose_smoothing: DEFAULT_POSE_SMOOTHING,
            sigma: None,
            refine: true,
            refine_options: RefineOptions::default(),
            scale_sources: DEFAULT_SCALE_SOURCES,
            fusion: None,
            scale_from: ScaleFrom::Fusion,
        }
    }
}

impl Options {
    pub fn threshold_m(&self) -> f64 {
        self.min_baseline_m.unwrap_or_else(|| self.scene.min_baseline_m())
    }

    /// The window's camera-to-world poses as the pipeline uses them: as given, or with
    /// centres and rotations smoothed (`pose_smoothing`).
    pub fn poses(&self, frames: &[Frame]) -> Vec<Pose> {
        smooth_poses(&frames.iter().map(|f| f.c2w).collect::<Vec<_>>(), self.pose_smoothing)
    }

    /// The camera centres of [`Options::poses`].
    pub fn centres(&self, frames: &[Frame]) -> Vec<Vector3<f64>> {
        self.poses(frames).iter().map(centre).collect()
    }

    /// The sources of `target` among the camera centres of a window, by these options.
    pub fn sources(&self, centres: &[Vector3<f64>], target: usize) -> Sources {
        select_sources(centres, target, self.threshold_m(), self.sources_per_side)
    }

    /// The further frames whose proposals fit the poses' scale of `target` (with its
    /// `sources`): up to `scale_sources` of them where `scale_from` is poses or combined and
    /// the refinement aligns the proposals' scales, else none.
    pub fn scale_frames(&self, centres: &[Vector3<f64>], target: usize, sources: &Sources) -> Vec<usize> {
        if self.fits_poses_scale() { scale_sources(centres, target, self.threshold_m(), sources, self.scale_sources) } else { Vec::new() }
    }

    /// Whether the poses' scale is fitted ([`crate::scale::fit_poses_scale`]).
    fn fits_poses_scale(&self) -> bool {
        self.refine && self.refine_options.align_scales && self.scale_from != ScaleFrom::Fusion
    }

    pub fn validate(&self) -> Result<()> {
        if let Some(t) = self.min_baseline_m && !(t.is_finite() && t >= 0.0) {
            return Err(Error::invalid("options.min_baseline_m", format!("must be a finite number >= 0, got {t}")));
        }
        if !(1..=SLOTS / 2).contains(&self.sources_per_side) {
            return Err(Error::invalid("options.sources_per_side", format!("must be 1 or {}, got {}", SLOTS / 2, self.sources_per_side)));
        }
        if self.pose_smoothing > MAX_POSE_SMOOTHING {
            return Err(Error::invalid("options.pose_smoothing", format!("must be at most {MAX_POSE_SMOOTHING} frames, got {}", self.pose_smoothing)));
        }
        if self.scale_sources > MAX_SCALE_SOURCES {
            return Err(Error::invalid("options.scale_sources", format!("must be at most {MAX_SCALE_SOURCES} frames, got {}", self.scale_sources)));
        }
        if let Some(s) = self.sigma && !(s.is_finite() && s > 0.0) {
            return Err(Error::invalid("options.sigma", format!("must be a finite number > 0, got {s}")));
        }
        self.refine_options.validate()
    }
}

/// Which side of the target a source lies on.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Direction {
    Back,
    Fwd,
}

/// What happened with one source of a target.
#[derive(Debug, Clone)]
pub struct SourceResult {
    pub index: usize,
    pub direction: Direction,
    pub baseline_m: f64,
    /// T_ts from the window's poses.
    pub t_ts_initial: Pose,
    /// T_ts the proposal was computed with (the refined one when refining).
    pub t_ts: Pose,
    pub refinement: Option<Refinement>,
    /// Fraction of target pixels with a valid (d* > 0) proposal.
    pub valid_fraction: f64,
}

/// Wall-clock time per stage, milliseconds, summed over a target's sources (and further
/// frames); they are computed at once, so the stages can add up to more than `total_ms`.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize)]
pub struct Timings {
    pub flow_ms: f64,
    pub refine_ms: f64,
    pub proposal_ms: f64,
    pub fusion_ms: f64,
    pub total_ms: f64,
}

/// A depth map from another method for a target ("external proposal"), with its
/// confidence or without (then [`DEFAULT_EXTERNAL_CONFIDENCE`] where it has depth).
#[derive(Debug, Clone)]
pub struct ExternalProposal {
    pub depth: ScalarMap,
    pub confidence: Option<ScalarMap>,
}

impl ExternalProposal {
    /// Its fusion slot: the depth with its confidence, or the default confidence where
    /// it has depth.
    pub fn to_slot(&self) -> Proposal {
        let confidence = self.confidence.clone().unwrap_or_else(|| Grid {
            width: self.depth.width,
            height: self.depth.height,
            data: self.depth.data.iter().map(|&d| if d > 0.0 { DEFAULT_EXTERNAL_CONFIDENCE } else { 0.0 }).collect(),
        });
        Proposal { depth: self.depth.clone(), confidence }
    }
}

/// A window and what to do with it.
#[derive(Debug, Clone, Copy)]
pub struct Request<'a> {
    pub frames: &'a [Frame],
    /// Frames to estimate depth for; `None`: every frame with a source.
    pub targets: Option<&'a [usize]>,
    pub options: &'a Options,
    /// External proposals by target frame index.
    pub external: &'a BTreeMap<usize, Vec<ExternalProposal>>,
    /// When the estimate stops computing.
    pub stop: Stop<'a>,
}

/// When an estimate stops before its next two-view computation (flow, refinement,
/// proposal) or fusion, so that a service worker does not go on computing an answer
/// nobody waits for: past the request's deadline ([`Error::DeadlineExceeded`]) or once
/// its caller has gone ([`Error::Cancelled`]). `Stop::default()`: never.
#[derive(Clone, Copy, Default)]
pub struct Stop<'a> {
    pub deadline: Option<Instant>,
    /// True once nobody waits for the answer.
    pub abandoned: Option<&'a (dyn Fn() -> bool + Sync)>,
}

impl Stop<'_> {
    pub fn check(&self) -> Result<()> {
        if self.abandoned.is_some_and(|gone| gone()) {
            return Err(Error::Cancelled("nobody waits for the answer any more (the client went away)".into()));
        }
        match self.deadline {
            Some(d) if Instant::now() >= d => Err(Error::DeadlineExceeded("the request's deadline passed while it was being computed".into())),
            _ => Ok(()),
        }
    }
}

impl std::fmt::Debug for Stop<'_> {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Stop").field("deadline", &self.deadline).field("abandoned", &self.abandoned.map(|gone| gone())).finish()
    }
}

/// Depth and confidence for one target frame.
#[derive(Debug, Clone)]
pub struct TargetResult {
    pub index: usize,
    pub depth: ScalarMap,
    pub confidence: ScalarMap,
    /// The fusion that made `depth`.
    pub fusion: FusionMode,
    /// The fusion input: flow proposals (by increasing baseline), then external ones.
    pub slots: Vec<Proposal>,
    pub sources: Vec<SourceResult>,
    /// Sigma used for the confidences, pixels.
    pub sigma: f64,
    /// The poses' metric scale of the flow slots as aligned (`scale_from` poses or
    /// combined, [`crate::scale::fit_poses_scale`]); `None` when not fitted.
    pub poses_scale: Option<PosesScale>,
    /// The factor `depth` was multiplied by to take the poses' scale (`scale_from` poses or
    /// combined); `None` when the fusion's own scale stands (the default, too few confident
    /// flow pixels to measure it, or combined without the poses' spread).
    pub scale_factor: Option<f64>,
    /// The further frames whose proposals entered that fit ([`Options::scale_frames`], less
    /// any whose flow or refinement failed).
    pub scale_sources: Vec<usize>,
    pub timings: Timings,
}

/// Checks a window: at least one frame, unique names, images, and intrinsics that fit
/// them ([`Intrinsics::validate_for_image`]).
pub fn validate_window(frames: &[Frame]) -> Result<()> {
    if frames.is_empty() {
        return Err(Error::invalid("frames", "the window has no frames"));
    }
    let size = |f: &Frame| (f.image.width, f.image.height);
    for (i, f) in frames.iter().enumerate() {
        if f.image.is_empty() {
            return Err(Error::invalid(format!("frames[{i}].image"), "image is empty"));
        }
        if size(f) != size(&frames[0]) {
            let ((w, h), (w0, h0)) = (size(f), size(&frames[0]));
            return Err(Error::invalid(
                format!("frames[{i}].image"),
                format!("{w}x{h}, but frames[0] is {w0}x{h0}: the frames of a window share one size (a target's flow to a source pairs their pixels)"),
            ));
        }
        f.intrinsics.validate_for_image(f.image.width, f.image.height, &format!("frames[{i}].intrinsics"))?;
        if let Some(j) = frames[..i].iter().position(|g| g.name == f.name) {
            return Err(Error::invalid(format!("frames[{i}].name"), format!("'{}' is also the name of frames[{j}]", f.name)));
        }
    }
    Ok(())
}

/// The sources of each target (default targets: every frame that has a source) among the
/// camera `centres` of the window's poses ([`Options::poses`]), or an error naming a target
/// without one.
fn plan(frames: &[Frame], centres: &[Vector3<f64>], targets: Option<&[usize]>, options: &Options) -> Result<Vec<(usize, Sources)>> {
    let threshold = options.threshold_m();
    let Some(targets) = targets else {
        let all: Vec<_> = (0..frames.len())
            .map(|t| (t, options.sources(centres, t)))
            .filter(|(_, s)| !s.is_empty())
            .collect();
        if all.is_empty() {
            return Err(Error::invalid(
                "frames",
                format!("no frame has a source: no two cameras of the window are more than {threshold} m apart"),
            ));
        }
        return Ok(all);
    };
    if targets.is_empty() {
        return Err(Error::invalid("targets", "the list of targets is empty"));
    }
    targets
        .iter()
        .enumerate()
        .map(|(i, &t)| {
            if t >= frames.len() {
                return Err(Error::invalid(format!("targets[{i}]"), format!("frame {t} is out of range (the window has {} frames)", frames.len())));
            }
            if targets[..i].contains(&t) {
                return Err(Error::invalid(format!("targets[{i}]"), format!("frame '{}' is listed twice", frames[t].name)));
            }
            let sources = options.sources(centres, t);
            if sources.is_empty() {
                let farthest = centres.iter().map(|c| (c - centres[t]).norm()).fold(0.0f64, f64::max);
                return Err(Error::invalid(
                    format!("targets[{i}]"),
                    format!(
                        "frame '{}' has no source: no camera of the window is more than {threshold} m from it (the farthest is {farthest:.3} m)",
                        frames[t].name
                    ),
                ));
            }
            Ok((t, sources))
        })
        .collect()
}

/// Runs the pipeline on every planned target.
pub fn estimate(request: &Request, flows: &dyn FlowProvider, fusions: &Fusions) -> Result<Vec<TargetResult>> {
    estimate_each(request, flows, fusions, Ok)
}

/// [`estimate`], each target's result handed to `each` as soon as it is fused, before the
/// next target is computed: a caller that keeps less of it (a service keeps its answer:
/// the maps encoded, without the slots' maps, two for each source, each the depth map's
/// size) holds that much less while the request runs.
pub fn estimate_each<T>(request: &Request, flows: &dyn FlowProvider, fusions: &Fusions, mut each: impl FnMut(TargetResult) -> Result<T>) -> Result<Vec<T>> {
    validate_window(request.frames)?;
    request.options.validate()?;
    let poses = request.options.poses(request.frames);
    let centres: Vec<_> = poses.iter().map(centre).collect();
    let mut plan = plan(request.frames, &centres, request.targets, request.options)?;
    for (&target, proposals) in request.external {
        check_external(request.frames, target, proposals)?;
        if !plan.iter().any(|(t, _)| *t == target) {
            let targets: Vec<String> = plan.iter().map(|(t, _)| format!("'{}'", request.frames[*t].name)).collect();
            return Err(Error::invalid(
                format!("frames[{target}].proposals"),
                format!("frame '{}' is not a target of this request (the targets: {}), so its external proposals would not be used", request.frames[target].name, targets.join(", ")),
            ));
        }
    }
    // Every target's slots are checked before any flow is computed; extra sources give
    // way to external proposals.
    for (target, sources) in &mut plan {
        let target = *target;
        let n_external = request.external.get(&target).map_or(0, Vec::len);
        if !sources.limit(SLOTS.saturating_sub(n_external)) {
            let n_sources = sources.len();
            return Err(Error::invalid(
                format!("frames[{target}].proposals"),
                format!("{n_sources} flow proposals and {n_external} external ones exceed the {SLOTS} proposal slots"),
            ));
        }
    }
    let fusion = fusions.get(request.options.fusion)?;
    // Each target's further frames fitting the poses' scale; then every pair whose flow
    // will be asked for is known, and the flows are told before any is computed.
    let plan: Vec<(usize, Sources, Vec<usize>)> = plan
        .into_iter()
        .map(|(target, sources)| {
            let further = request.options.scale_frames(&centres, target, &sources);
            (target, sources, further)
        })
        .collect();
    let source_pairs: Vec<(usize, usize)> = plan.iter().flat_map(|(t, sources, _)| sources.frames().map(|s| (*t, s))).collect();
    let further_pairs: Vec<(usize, usize)> = plan.iter().flat_map(|(t, _, further)| further.iter().map(|&s| (*t, s))).collect();
    flows.check_pairs(request.frames, &source_pairs, &further_pairs)?;
    plan.into_iter()
        .map(|(target, sources, scale_frames)| {
            let external = request.external.get(&target).map_or(&[][..], Vec::as_slice);
            estimate_target(request.frames, &poses, &centres, target, sources, scale_frames, external, request.options, request.stop, flows, fusion)
        })
        .map(|result| result.and_then(&mut each))
        .collect()
}

#[allow(clippy::too_many_arguments)]
fn estimate_target(
    frames: &[Frame],
    poses: &[Pose],
    centres: &[Vector3<f64>],
    target: usize,
    sources: Sources,
    scale_frames: Vec<usize>,
    external: &[ExternalProposal],
    options: &Options,
    stop: Stop,
    flows: &dyn FlowProvider,
    fusion: &dyn Fusion,
) -> Result<TargetResult> {
    let started = Instant::now();
    let tf = &frames[target];
    let (w, h) = (tf.image.width, tf.image.height);
    let sigma = options.sigma.unwrap_or_else(|| default_sigma(w));
    let mut timings = Timings::default();
    let aligning = options.refine && options.refine_options.align_scales;
    let fitting = options.fits_poses_scale();
    let pairs: Vec<(usize, Direction)> = sources.back.iter().map(|&s| (s, Direction::Back)).chain(sources.fwd.iter().map(|&s| (s, Direction::Fwd))).collect();
    // Every two-view computation of the target at once: the sources' (the first error in
    // source order fails the target) and the further frames' (one whose flow or refinement
    // fails only leaves the fit).
    let other_frames: Vec<usize> = pairs.iter().map(|&(s, _)| s).chain(scale_frames.iter().copied()).collect();
    let mut views: Vec<Result<SourceView>> = other_frames
        .par_iter()
        .map(|&s| stop.check().and_then(|()| two_view(frames, poses, target, s, options, sigma, flows)))
        .collect();
    let further = views.split_off(pairs.len());
    let views: Vec<SourceView> = views.into_iter().collect::<Result<_>>()?;
    let mut flow_slots = Vec::new();
    let mut results = Vec::new();
    for (&(source, direction), SourceView { proposal, t_ts_initial, t_ts, refinement, timings: t }) in pairs.iter().zip(views) {
        timings.add_two_view(&t);
        let valid = proposal.depth.data.iter().filter(|&&d| d > 0.0).count();
        results.push(SourceResult {
            index: source,
            direction,
            baseline_m: (centres[source] - centres[target]).norm(),
            t_ts_initial,
            t_ts,
            refinement,
            valid_fraction: valid as f64 / (w * h).max(1) as f64,
        });
        flow_slots.push(proposal);
    }
    let (scale_used, scale_only): (Vec<usize>, Vec<(Proposal, Baseline)>) = scale_frames
        .iter()
        .zip(further)
        .filter_map(|(&s, v)| {
            let v = v.ok()?;
            timings.add_two_view(&v.timings);
            Some((s, (v.proposal, Baseline::new(&v.t_ts_initial, &v.t_ts))))
        })
        .unzip();
    // Flow proposals by increasing baseline, then the external ones.
    let mut by_baseline: Vec<(usize, Proposal)> = flow_slots.into_iter().enumerate().collect();
    by_baseline.sort_by(|a, b| results[a.0].baseline_m.total_cmp(&results[b.0].baseline_m));
    let (order, mut slots): (Vec<usize>, Vec<Proposal>) = by_baseline.into_iter().unzip();
    let mut poses_scale = None;
    if aligning {
        let clock = Instant::now();
        // The poses' scale is fitted to the proposals as flow-to-depth made them.
        if fitting {
            let baselines: Vec<Baseline> = order.iter().map(|&i| Baseline::new(&results[i].t_ts_initial, &results[i].t_ts)).collect();
            poses_scale = fit_poses_scale(&slots, &baselines, &scale_only);
        }
        let baselines: Vec<f64> = order.iter().map(|&i| results[i].baseline_m).collect();
        let factors = align_scales(&mut slots, &baselines);
        for (&i, factor) in order.iter().zip(&factors) {
            results[i].t_ts.translation.vector *= *factor;
        }
        // Relative to the slots as aligned.
        poses_scale = poses_scale.map(|p| PosesScale { gamma: p.gamma / factors[0], ..p });
        timings.refine_ms += ms_since(clock);
    }
    let flow_count = slots.len();
    slots.extend(external.iter().map(ExternalProposal::to_slot));
    stop.check()?;
    let clock = Instant::now();
    let (Proposal { depth, confidence }, scale_factor) = fuse_slots(fusion, &tf.image, &slots, flow_count, options.scale_from, poses_scale)?;
    timings.fusion_ms = ms_since(clock);
    timings.total_ms = ms_since(started);
    Ok(TargetResult { index: target, depth, confidence, fusion: fusion.mode(), slots, sources: results, sigma, poses_scale, scale_factor, scale_sources: scale_used, timings })
}

/// Fuses a target's `slots` (the first `flow_count` of them flow proposals) and gives the
/// fused depth the scale `scale_from` says (`poses_scale`: the fit, where there is one);
/// returns the factor applied. A depth that is not finite and >= 0, or a confidence
/// outside [0, 1], is [`Error::Internal`].
///
/// Where no slot has a pixel with confidence > 0 (every source's proposal came out empty
/// and no external proposal was sent), the network's depth is its guess from the image
/// alone, at the scale it learnt from the training scenes' look: nothing the client sent
/// supports it, so its confidence is 0 everywhere (the depth stays, dense).
pub fn fuse_slots(fusion: &dyn Fusion, image: &RgbImage, slots: &[Proposal], flow_count: usize, scale_from: ScaleFrom, poses_scale: Option<PosesScale>) -> Result<(Proposal, Option<f64>)> {
    let mut fused = fusion.fuse(image, slots)?;
    if slots.iter().all(|p| p.confidence.data.iter().all(|&c| c <= 0.0)) {
        fused.confidence.data.fill(0.0);
    }
    // The fitted scale where there is one, else the slots' own.
    let to_poses = || factor_to_proposals(&fused.depth, &slots[..flow_count]).map(|f| f * poses_scale.map_or(1.0, |p| p.gamma));
    let scale_factor = match scale_from {
        ScaleFrom::Fusion => None,
        ScaleFrom::Poses => to_poses(),
        ScaleFrom::Combined => match poses_weight(poses_scale.and_then(|p| p.ln_std)) {
            w if w > 0.0 => to_poses().map(|f| f.powf(w)),
            _ => None,
        },
    };
    if let Some(factor) = scale_factor {
        let factor = factor as f32;
        fused.depth.data.iter_mut().for_each(|d| *d *= factor);
    }
    // The last check: a number that overflowed on the way is an error, never an answer.
    let (depth, confidence) = (&fused.depth.data, &fused.confidence.data);
    if let Some(i) = depth.iter().zip(confidence).position(|(&d, c)| !(d.is_finite() && d >= 0.0 && (0.0..=1.0).contains(c))) {
        return Err(Error::Internal(format!(
            "the fused depth {} with confidence {} at row {}, column {} is out of range (a number overflowed on the way)",
            depth[i],
            confidence[i],
            i / fused.depth.width,
            i % fused.depth.width
        )));
    }
    Ok((fused, scale_factor))
}

/// What [`two_view`] computes for one source.
struct SourceView {
    proposal: Proposal,
    /// T_ts from the window's poses.
    t_ts_initial: Pose,
    /// T_ts the proposal was computed with.
    t_ts: Pose,
    refinement: Option<Refinement>,
    /// Its flow, refinement and proposal times.
    timings: Timings,
}

impl Timings {
    /// Adds a source's flow, refinement and proposal times.
    fn add_two_view(&mut self, t: &Timings) {
        self.flow_ms += t.flow_ms;
        self.refine_ms += t.refine_ms;
        self.proposal_ms += t.proposal_ms;
    }
}

/// The flow-to-depth proposal of `target` from `source` (flow, refinement when on, paper
/// eq. 2-3) with its poses and stage times. Each stage's result depends only on its
/// inputs (their parallel sums are in a fixed order), not on what runs beside it.
fn two_view(frames: &[Frame], poses: &[Pose], target: usize, source: usize, options: &Options, sigma: f64, flows: &dyn FlowProvider) -> Result<SourceView> {
    let mut timings = Timings::default();
    let (tf, sf) = (&frames[target], &frames[source]);
    let t_ts_initial = relative_pose(&poses[target], &poses[source]);
    let prior = PosePrior { k_target: tf.intrinsics, k_source: sf.intrinsics, t_ts: t_ts_initial };
    let clock = Instant::now();
    let flow = flows.flow(frames, target, source, &prior)?;
    check_flow(&flow, tf, sf)?;
    timings.flow_ms += ms_since(clock);
    let clock = Instant::now();
    let refinement = if options.refine {
        Some(refine_pose(&flow, &tf.intrinsics, &sf.intrinsics, &t_ts_initial, sigma, &options.refine_options)?)
    } else {
        None
    };
    timings.refine_ms += ms_since(clock);
    let t_ts = refinement.map_or(t_ts_initial, |r| r.t_ts);
    let clock = Instant::now();
    let proposal = flow_to_depth(&flow, &TwoView { k_target: &tf.intrinsics, k_source: &sf.intrinsics, t_ts: &t_ts }, sigma);
    timings.proposal_ms += ms_since(clock);
    Ok(SourceView { proposal, t_ts_initial, t_ts, refinement, timings })
}

/// The largest depth an external proposal may hold, metres: nothing in a frame is farther
/// in depth; a larger value is another unit, an inverse depth or a "no depth" sentinel
/// (which is 0 here). An external 3.4e38 m, scaled by the poses' fit, overflowed the
/// fused depth to infinity.
pub const MAX_EXTERNAL_DEPTH_M: f32 = 1e6;

/// External proposals must have the target's size, depths in 0-[`MAX_EXTERNAL_DEPTH_M`],
/// confidences in [0, 1].
fn check_external(frames: &[Frame], target: usize, proposals: &[ExternalProposal]) -> Result<()> {
    let Some(tf) = frames.get(target) else {
        return Err(Error::invalid("proposals", format!("external proposals for frame {target}, but the window has {} frames", frames.len())));
    };
    for (k, p) in proposals.iter().enumerate() {
        let field = format!("frames[{target}].proposals[{k}]");
        let maps = std::iter::once(("depth", &p.depth)).chain(p.confidence.as_ref().map(|c| ("confidence", c)));
        for (what, map) in maps {
            if !map.same_size(&tf.image) || map.data.len() != map.width * map.height {
                return Err(Error::invalid(
                    format!("{field}.{what}"),
                    format!("is {}x{} but frame '{}' is {}x{}", map.width, map.height, tf.name, tf.image.width, tf.image.height),
                ));
            }
            let range = if what == "depth" { 0.0..=MAX_EXTERNAL_DEPTH_M } else { 0.0..=1.0 };
            if let Some(i) = map.data.iter().position(|v| !range.contains(v)) {
                let want = if what == "depth" { format!("a depth in 0-{MAX_EXTERNAL_DEPTH_M:e} m (0 = no depth)") } else { "a confidence in [0, 1]".into() };
                return Err(Error::invalid(
                    format!("{field}.{what}"),
                    format!("{} at row {}, column {} is not {want}", map.data[i], i / map.width, i % map.width),
                ));
            }
        }
    }
    Ok(())
}

/// Why a `width` x `height` flow cannot be `target`'s, if it cannot.
pub(crate) fn flow_size_mismatch(width: usize, height: usize, target: &Frame) -> Option<String> {
    let (w, h) = (target.image.width, target.image.height);
    ((width, height) != (w, h)).then(|| format!("flow is {width}x{height} but frame '{}' is {w}x{h}", target.name))
}

/// A flow must have the target's size and finite values.
fn check_flow(flow: &FlowField, target: &Frame, source: &Frame) -> Result<()> {
    let field = format!("flow[{} -> {}]", target.name, source.name);
    if let Some(message) = flow_size_mismatch(flow.width, flow.height, target) {
        return Err(Error::invalid(field, message));
    }
    if let Some(i) = flow.data.iter().position(|uv| !(uv[0].is_finite() && uv[1].is_finite())) {
        return Err(Error::invalid(
            field,
            format!("flow at row {}, column {} is not finite (a flow must be dense: no NaN, infinity or invalid pixel)", i / flow.width, i % flow.width),
        ));
    }
    Ok(())
}

/// Milliseconds since `since`.
pub fn ms_since(since: Instant) -> f64 {
    since.elapsed().as_secs_f64() * 1e3
}
