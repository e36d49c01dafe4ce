//! Fusion: slot handling in the pipeline, the ONNX fusion's tensor contract (with a test
//! model whose output is predictable), model loading errors, and classical fusion against
//! the best single proposal on a synthetic scene.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use flowdepth::Error;
use flowdepth::camera::{relative_pose, rotation_error_deg};
use flowdepth::eval::fusion_data::{PoseNoise, perturb_frames};
use flowdepth::flow::builtin::{BuiltinFlow, Preset};
use flowdepth::flow::supplied::{FlowDir, SuppliedFlows};
use flowdepth::flow::{FlowProvider, PosePrior};
use flowdepth::fusion::classical::ClassicalFusion;
use flowdepth::fusion::onnx::{OnnxFusion, OnnxFusionOptions};
use flowdepth::fusion::{Fusion, FusionMode, Fusions};
use flowdepth::grid::{FlowField, Grid, ScalarMap};
use flowdepth::pipeline::{ExternalProposal, Frame, MAX_SCALE_SOURCES, Options, Request, ScaleFrom, SourceResult, Stop, TargetResult, estimate, fuse_slots};
use flowdepth::scale::poses_weight;
use flowdepth::proposal::Proposal;
use flowdepth::refine::RefineOptions;
use flowdepth::select::ScenePreset;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

fn test_model(name: &str) -> PathBuf {
    let p = Path::new(env!("CARGO_MANIFEST_DIR")).join(".deps/test-models").join(format!("{name}.onnx"));
    assert!(p.is_file(), "{} is missing: run scripts/setup (it runs scripts/make_test_fusion_model.py)", p.display());
    p
}

/// A five-frame synthetic room and the ground truth of its target, the middle frame
/// (whose sources at the indoor threshold are frames 0 and 4).
fn room(seed: u64) -> (Vec<Frame>, ScalarMap) {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let (frames, depths) = flowdepth::eval::fusion_data::synthetic_sequence(&mut rng, ScenePreset::Indoor, 320, 240, 5);
    (frames, depths[2].clone())
}

fn options(fusion: FusionMode) -> Options {
    Options { scene: ScenePreset::Indoor, fusion: Some(fusion), ..Options::default() }
}

fn run(frames: &[Frame], external: BTreeMap<usize, Vec<ExternalProposal>>, fusion: FusionMode) -> flowdepth::Result<Vec<TargetResult>> {
    let opts = options(fusion);
    let request = Request { frames, targets: Some(&[2]), options: &opts, external: &external, stop: Default::default() };
    estimate(&request, &BuiltinFlow::new(Preset::Fast), &Fusions::new(None))
}

#[test]
fn slots_hold_flow_proposals_by_baseline_then_external_ones() {
    let (frames, gt) = room(1);
    let ext_with = ExternalProposal { depth: gt.clone(), confidence: Some(Grid::filled(gt.width, gt.height, 0.8)) };
    let ext_without = ExternalProposal { depth: gt.clone(), confidence: None };
    let r = run(&frames, BTreeMap::from([(2, vec![ext_with, ext_without])]), FusionMode::None).unwrap().remove(0);
    assert_eq!(r.slots.len(), 4);
    assert_eq!(r.sources.len(), 2);
    // Slot order: the smaller baseline first (recognised by its valid fraction).
    let mut by_baseline = r.sources.clone();
    by_baseline.sort_by(|a, b| a.baseline_m.total_cmp(&b.baseline_m));
    for (slot, source) in r.slots.iter().zip(&by_baseline) {
        let valid = slot.depth.data.iter().filter(|&&d| d > 0.0).count() as f64 / slot.depth.len() as f64;
        assert_eq!(valid, source.valid_fraction);
    }
    assert_eq!(r.slots[2].confidence.data[5000], 0.8);
    // Without a confidence map: the documented default where there is depth.
    let i = gt.data.iter().position(|&d| d > 0.0).unwrap();
    assert_eq!(r.slots[3].confidence.data[i], flowdepth::fusion::DEFAULT_EXTERNAL_CONFIDENCE);
}

#[test]
fn bad_external_proposals_are_clear_errors() {
    let (frames, gt) = room(2);
    let cases: Vec<(ExternalProposal, &str)> = vec![
        (ExternalProposal { depth: Grid::filled(10, 10, 1.0), confidence: None }, "frames[2].proposals[0].depth: is 10x10 but frame '002' is 320x240"),
        (ExternalProposal { depth: Grid::filled(320, 240, -1.0), confidence: None }, "frames[2].proposals[0].depth: -1 at row 0, column 0 is not a depth in 0-1e6 m (0 = no depth)"),
        (ExternalProposal { depth: Grid::filled(320, 240, f32::NAN), confidence: None }, "NaN at row 0, column 0 is not a depth in 0-1e6 m"),
        (ExternalProposal { depth: Grid::filled(320, 240, f32::INFINITY), confidence: None }, "inf at row 0, column 0 is not a depth in 0-1e6 m"),
        (ExternalProposal { depth: Grid::filled(320, 240, 3.4e38), confidence: None }, "340000000000000000000000000000000000000 at row 0, column 0 is not a depth in 0-1e6 m"),
        (ExternalProposal { depth: gt.clone(), confidence: Some(Grid::filled(320, 240, 1.5)) }, "frames[2].proposals[0].confidence: 1.5 at row 0, column 0 is not a confidence in [0, 1]"),
        (ExternalProposal { depth: gt.clone(), confidence: Some(Grid::filled(32, 24, 0.5)) }, "frames[2].proposals[0].confidence: is 32x24"),
    ];
    for (proposal, expect) in cases {
        let e = run(&frames, BTreeMap::from([(2, vec![proposal])]), FusionMode::Classical).unwrap_err();
        assert!(matches!(e, Error::InvalidInput { .. }), "{e:?}");
        assert!(e.to_string().contains(expect), "expected {expect:?} in {e}");
    }
    let three = vec![ExternalProposal { depth: gt.clone(), confidence: None }; 3];
    let e = run(&frames, BTreeMap::from([(2, three)]), FusionMode::Classical).unwrap_err().to_string();
    assert!(e.contains("2 flow proposals and 3 external ones exceed the 4 proposal slots"), "{e}");
}

#[test]
fn two_sources_per_side_fill_four_slots_and_give_way_to_external_ones() {
    let mut rng = ChaCha8Rng::seed_from_u64(3);
    let (frames, depths) = flowdepth::eval::fusion_data::synthetic_sequence(&mut rng, ScenePreset::Indoor, 160, 120, 9);
    let gt = depths[4].clone();
    let opts = Options { sources_per_side: 2, ..options(FusionMode::None) };
    let estimate_with = |external: Vec<ExternalProposal>, opts: &Options| {
        let external = BTreeMap::from([(4, external)]);
        let request = Request { frames: &frames, targets: Some(&[4]), options: opts, external: &external, stop: Default::default() };
        estimate(&request, &BuiltinFlow::new(Preset::Fast), &Fusions::new(None))
    };
    let r = estimate_with(vec![], &opts).unwrap().remove(0);
    assert_eq!(r.sources.len(), 4);
    let baseline = |i: usize| (frames[i].c2w.translation.vector - frames[4].c2w.translation.vector).norm();
    for side in [r.sources.iter().filter(|s| s.index < 4).collect::<Vec<_>>(), r.sources.iter().filter(|s| s.index > 4).collect()] {
        // Nearest first on each side; the second one is beyond 2 T.
        assert_eq!(side.len(), 2);
        assert!(baseline(side[0].index) > 0.12 && baseline(side[1].index) > 0.24 && side[1].baseline_m > side[0].baseline_m);
    }
    assert_eq!(r.slots.len(), 4);
    let ext = ExternalProposal { depth: gt.clone(), confidence: None };
    let r = estimate_with(vec![ext.clone()], &opts).unwrap().remove(0);
    assert_eq!((r.sources.len(), r.slots.len()), (3, 4));
    let r = estimate_with(vec![ext.clone(), ext.clone()], &opts).unwrap().remove(0);
    assert_eq!((r.sources.len(), r.slots.len()), (2, 4));
    // The nearest source of each side never gives way.
    let e = estimate_with(vec![ext.clone(); 3], &opts).unwrap_err().to_string();
    assert!(e.contains("2 flow proposals and 3 external ones exceed the 4 proposal slots"), "{e}");
    let e = estimate_with(vec![], &Options { sources_per_side: 3, ..opts }).unwrap_err().to_string();
    assert!(e.contains("options.sources_per_side: must be 1 or 2, got 3"), "{e}");
}

/// The upper median of ln(d / reference) over the pixels of `slots` (pooled) with
/// confidence >= 0.5 where both have depth.
fn median_log_error(slots: &[Proposal], reference: &ScalarMap) -> f64 {
    let mut v: Vec<f64> = slots
        .iter()
        .flat_map(|slot| slot.depth.data.iter().zip(&slot.confidence.data).zip(&reference.data))
        .filter(|((d, c), g)| **d > 0.0 && **c >= 0.5 && **g > 0.0)
        .map(|((d, _), g)| f64::from(d / g).ln())
        .collect();
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

#[test]
fn a_target_s_proposals_are_brought_to_one_scale() {
    let (mut frames, gt) = room(5);
    // The window puts the forward source 30% too far from the target: its proposal is 30%
    // deeper than the backward one.
    let (c2, c4) = (frames[2].c2w.translation.vector, frames[4].c2w.translation.vector);
    frames[4].c2w.translation.vector = c2 + 1.3 * (c4 - c2);
    let estimate_with = |align_scales: bool| {
        let opts = Options { refine_options: RefineOptions { align_scales, ..RefineOptions::default() }, ..options(FusionMode::None) };
        let request = Request { frames: &frames, targets: Some(&[2]), options: &opts, external: &BTreeMap::new(), stop: Default::default() };
        estimate(&request, &BuiltinFlow::new(Preset::Fast), &Fusions::new(None)).unwrap().remove(0)
    };
    fn source(r: &TargetResult, i: usize) -> &SourceResult {
        r.sources.iter().find(|s| s.index == i).unwrap()
    }
    let slot_of = |r: &TargetResult, i: usize| {
        let rank = r.sources.iter().filter(|s| s.baseline_m < source(r, i).baseline_m).count();
        median_log_error(std::slice::from_ref(&r.slots[rank]), &gt)
    };
    let own = estimate_with(false);
    let (back, fwd) = (slot_of(&own, 0), slot_of(&own, 4));
    assert!((fwd - back - 1.3f64.ln()).abs() < 0.04, "own scales: back {back:.3}, fwd {fwd:.3}");
    let one = estimate_with(true);
    let (back1, fwd1) = (slot_of(&one, 0), slot_of(&one, 4));
    assert!((back1 - fwd1).abs() < 0.02, "one scale: back {back1:.3}, fwd {fwd1:.3}");
    // Between the two, weighted by squared baseline (the forward one is the longer).
    let (wb, wf) = (source(&one, 0).baseline_m.powi(2), source(&one, 4).baseline_m.powi(2));
    let want = (wb * back + wf * fwd) / (wb + wf);
    assert!((back1 - want).abs() < 0.02, "common scale {back1:.3}, expected {want:.3}");
    // The translations used carry the same factors: their ratio is now the true one.
    let used = |r: &TargetResult, i: usize| source(r, i).t_ts.translation.vector.norm();
    let true_ratio = (c4 - c2).norm() / (frames[0].c2w.translation.vector - c2).norm();
    assert!((used(&one, 4) / used(&one, 0) / true_ratio - 1.0).abs() < 0.03, "|t| ratio {} vs true {true_ratio}", used(&one, 4) / used(&one, 0));
    // Without refinement nothing is aligned.
    let opts = Options { refine: false, ..options(FusionMode::None) };
    let request = Request { frames: &frames, targets: Some(&[2]), options: &opts, external: &BTreeMap::new(), stop: Default::default() };
    let r = estimate(&request, &BuiltinFlow::new(Preset::Fast), &Fusions::new(None)).unwrap().remove(0);
    assert!(r.sources.iter().all(|s| s.t_ts == s.t_ts_initial));
}

/// The benches' pose noise: every frame but the target moved by exactly 1 deg / 5 cm.
const BENCH_NOISE: PoseNoise = PoseNoise { rotation_deg: 1.0, translation_m: 0.05 };
/// The target of [`video`]: its middle frame.
const VIDEO_TARGET: usize = 12;

/// A 25-frame synthetic room video at 160 x 120, its depths, and the generator to draw
/// pose noise from.
fn video(seed: u64) -> (ChaCha8Rng, Vec<Frame>, Vec<ScalarMap>) {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let (frames, depths) = flowdepth::eval::fusion_data::synthetic_sequence(&mut rng, ScenePreset::Indoor, 160, 120, 25);
    (rng, frames, depths)
}

#[test]
fn smoothed_poses_undo_most_of_independent_pose_noise() {
    let (mut rng, frames, _) = video(7);
    let (noise, target) = (BENCH_NOISE, VIDEO_TARGET);
    let exact_baseline = |i: usize| (frames[i].c2w.translation.vector - frames[target].c2w.translation.vector).norm();
    // Over 20 draws of the benches' noise (every frame but the target moved by exactly
    // 1 deg / 5 cm): the chosen sources' baselines against the exact ones, and the poses'
    // rotation errors.
    let (mut baseline_error, mut rotation_error) = ([0.0; 2], [0.0; 2]);
    for _ in 0..20 {
        let noisy = perturb_frames(&frames, target, &noise, true, &mut rng);
        for (k, pose_smoothing) in [0, 8].into_iter().enumerate() {
            let opts = Options { pose_smoothing, ..options(FusionMode::None) };
            let poses = opts.poses(&noisy);
            let centres = opts.centres(&noisy);
            for s in opts.sources(&centres, target).frames() {
                baseline_error[k] += ((centres[s] - centres[target]).norm() / exact_baseline(s)).ln().abs();
            }
            rotation_error[k] += poses.iter().zip(&frames).map(|(p, f)| rotation_error_deg(p, &f.c2w)).sum::<f64>();
        }
    }
    assert!(baseline_error[1] < 0.4 * baseline_error[0], "summed |ln(seen / exact baseline)|: {baseline_error:?}");
    assert!(rotation_error[1] < 0.5 * rotation_error[0], "summed rotation errors, degrees: {rotation_error:?}");
    // The pipeline chooses and triangulates with the smoothed poses.
    let noisy = perturb_frames(&frames, target, &noise, true, &mut rng);
    let opts = Options { refine: false, pose_smoothing: 8, ..options(FusionMode::None) };
    let request = Request { frames: &noisy, targets: Some(&[target]), options: &opts, external: &BTreeMap::new(), stop: Default::default() };
    let r = estimate(&request, &BuiltinFlow::new(Preset::Fast), &Fusions::new(None)).unwrap().remove(0);
    let poses = opts.poses(&noisy);
    assert_eq!(r.sources.len(), 2);
    for s in &r.sources {
        assert_eq!(s.t_ts_initial, relative_pose(&poses[target], &poses[s.index]));
        assert_ne!(s.t_ts_initial, relative_pose(&noisy[target].c2w, &noisy[s.index].c2w));
    }
    let e = Options { pose_smoothing: 1001, ..opts }.validate().unwrap_err().to_string();
    assert!(e.contains("options.pose_smoothing: must be at most 1000 frames, got 1001"), "{e}");
}

/// Under the benches' pose noise (every frame but the target moved by exactly 1 deg / 5 cm),
/// further frames of the window bring the poses' scale of the fused depth nearer the truth
/// than the target's two sources alone; more than `MAX_SCALE_SOURCES` is a clear error.
#[test]
fn further_frames_fit_the_poses_scale() {
    let (mut rng, frames, depths) = video(3);
    let (noise, target) = (BENCH_NOISE, VIDEO_TARGET);
    let mut errors = [0.0; 2];
    for _ in 0..6 {
        let noisy = perturb_frames(&frames, target, &noise, true, &mut rng);
        for (k, scale_sources) in [0, 8].into_iter().enumerate() {
            let opts = Options { scale_from: ScaleFrom::Poses, scale_sources, ..options(FusionMode::Classical) };
            let request = Request { frames: &noisy, targets: Some(&[target]), options: &opts, external: &BTreeMap::new(), stop: Default::default() };
            let r = estimate(&request, &BuiltinFlow::new(Preset::Fast), &Fusions::new(None)).unwrap().remove(0);
            let sources: Vec<usize> = r.sources.iter().map(|s| s.index).collect();
            assert_eq!(r.scale_sources.is_empty(), scale_sources == 0, "further frames {:?}", r.scale_sources);
            assert!(r.scale_sources.iter().all(|s| *s != target && !sources.contains(s)), "{:?} against sources {sources:?}", r.scale_sources);
            let dense = Proposal { depth: r.depth.clone(), confidence: Grid::filled(r.depth.width, r.depth.height, 1.0) };
            errors[k] += median_log_error(std::slice::from_ref(&dense), &depths[target]).abs();
        }
    }
    assert!(errors[1] < 0.6 * errors[0], "summed |ln scale error| with 0 and 8 further frames: {errors:?}");
    let e = Options { scale_sources: MAX_SCALE_SOURCES + 1, ..Options::default() }.validate().unwrap_err().to_string();
    assert!(e.contains("options.scale_sources: must be at most 64 frames, got 65"), "{e}");
}

/// A flow provider that fails for the frames it lists, the first of them only after the
/// others have failed, so that their errors come first in time.
struct FailingFlows(Vec<usize>);

impl FlowProvider for FailingFlows {
    fn flow(&self, frames: &[Frame], target: usize, source: usize, prior: &PosePrior) -> flowdepth::Result<FlowField> {
        if self.0.first() == Some(&source) {
            std::thread::sleep(std::time::Duration::from_millis(200));
        }
        if self.0.contains(&source) {
            return Err(Error::invalid(format!("flow[{source}]"), "no flow"));
        }
        BuiltinFlow::new(Preset::Fast).flow(frames, target, source, prior)
    }
}

/// A target's sources and further frames are computed at once: the outputs do not depend on
/// the thread count, and of several failing sources the first in source order (back, then
/// forward) is the error, whichever fails first.
#[test]
fn sources_computed_at_once_give_the_one_thread_answer_and_the_first_error() {
    let (mut rng, frames, _) = video(5);
    let noisy = perturb_frames(&frames, VIDEO_TARGET, &BENCH_NOISE, true, &mut rng);
    let opts = Options { sources_per_side: 2, scale_from: ScaleFrom::Poses, scale_sources: 4, ..options(FusionMode::Classical) };
    let request = Request { frames: &noisy, targets: Some(&[VIDEO_TARGET]), options: &opts, external: &BTreeMap::new(), stop: Default::default() };
    let on = |threads: usize| {
        let pool = rayon::ThreadPoolBuilder::new().num_threads(threads).build().unwrap();
        pool.install(|| estimate(&request, &BuiltinFlow::new(Preset::Fast), &Fusions::new(None))).unwrap().remove(0)
    };
    let one = on(1);
    assert_eq!((one.sources.len(), one.scale_sources.len()), (4, 4));
    for threads in [2, 3] {
        let r = on(threads);
        assert_eq!((&r.depth, &r.confidence), (&one.depth, &one.confidence), "{threads} threads");
        assert_eq!(r.slots, one.slots);
        assert_eq!((&r.scale_sources, r.scale_factor), (&one.scale_sources, one.scale_factor));
        let poses = |r: &TargetResult| r.sources.iter().map(|s| (s.index, s.t_ts)).collect::<Vec<_>>();
        assert_eq!(poses(&r), poses(&one));
    }
    let order: Vec<usize> = one.sources.iter().map(|s| s.index).collect();
    assert!(order.windows(2).all(|w| w[0] != w[1]));
    let (first, last) = (order[0], order[3]);
    for failing in [vec![first, last], vec![last]] {
        let e = estimate(&request, &FailingFlows(failing.clone()), &Fusions::new(None)).unwrap_err().to_string();
        assert!(e.contains(&format!("flow[{}]", failing[0])), "{failing:?}: {e}");
    }
    // A further frame that fails only leaves the fit.
    let further = one.scale_sources[0];
    let r = estimate(&request, &FailingFlows(vec![further]), &Fusions::new(None)).unwrap().remove(0);
    assert_eq!(r.scale_sources, one.scale_sources[1..]);
}

/// A flow provider that takes 100 ms a pair and counts the pairs it was asked for.
struct SlowFlows(std::sync::atomic::AtomicUsize);

impl FlowProvider for SlowFlows {
    fn flow(&self, frames: &[Frame], target: usize, source: usize, prior: &PosePrior) -> flowdepth::Result<FlowField> {
        self.0.fetch_add(1, std::sync::atomic::Ordering::SeqCst);
        std::thread::sleep(std::time::Duration::from_millis(100));
        BuiltinFlow::new(Preset::Fast).flow(frames, target, source, prior)
    }
}

/// Past the request's deadline, or once nobody waits for the answer, the pipeline stops:
/// no further two-view computation starts, and the answer is DeadlineExceeded or Cancelled.
#[test]
fn past_its_deadline_or_abandoned_an_estimate_stops_computing() {
    let (frames, _) = room(6);
    let opts = options(FusionMode::Classical);
    let external = BTreeMap::new();
    let counted = |stop: Stop| {
        let flows = SlowFlows(Default::default());
        let r = estimate(&Request { frames: &frames, targets: None, options: &opts, external: &external, stop }, &flows, &Fusions::new(None));
        (r, flows.0.into_inner())
    };
    let (whole, pairs) = counted(Stop::default());
    assert!(whole.unwrap().len() >= 3 && pairs >= 4, "the test needs several targets: {pairs} pairs");
    let started = std::time::Instant::now();
    let (cut, asked) = counted(Stop { deadline: Some(started + std::time::Duration::from_millis(150)), abandoned: None });
    assert!(matches!(cut, Err(Error::DeadlineExceeded(_))), "{cut:?}");
    assert!(asked < pairs, "{asked} of {pairs} flows were computed");
    let (late, none) = counted(Stop { deadline: Some(started), abandoned: None });
    assert!(matches!(late, Err(Error::DeadlineExceeded(_))) && none == 0, "{late:?} after {none} flows");
    // The caller goes away after 150 ms.
    let started = std::time::Instant::now();
    let gone = || started.elapsed() > std::time::Duration::from_millis(150);
    let (cut, asked) = counted(Stop { deadline: None, abandoned: Some(&gone) });
    assert!(matches!(cut, Err(Error::Cancelled(_))), "{cut:?}");
    assert!(asked < pairs, "{asked} of {pairs} flows were computed");
}

/// The built-in (fast) flow `frames[t]` -> `frames[s]`, with the prior of their poses.
fn pair_flow(frames: &[Frame], t: usize, s: usize) -> FlowField {
    let prior = PosePrior { k_target: frames[t].intrinsics, k_source: frames[s].intrinsics, t_ts: relative_pose(&frames[t].c2w, &frames[s].c2w) };
    BuiltinFlow::new(Preset::Fast).flow(frames, t, s, &prior).unwrap()
}

/// A flow the client sent for a pair the pipeline will not compute is refused before any
/// flow is computed, not after the whole request; the pairs it computes include the
/// further frames that fit the poses' scale.
#[test]
fn a_supplied_flow_no_pair_takes_is_refused_before_any_flow_is_computed() {
    let mut rng = ChaCha8Rng::seed_from_u64(3);
    let (frames, _) = flowdepth::eval::fusion_data::synthetic_sequence(&mut rng, ScenePreset::Indoor, 160, 120, 9);
    let opts = Options { scale_from: ScaleFrom::Poses, ..options(FusionMode::Classical) };
    let centres = opts.centres(&frames);
    let sources = opts.sources(&centres, 4);
    let further = opts.scale_frames(&centres, 4, &sources);
    let taken: Vec<usize> = sources.frames().chain(further.iter().copied()).collect();
    let idle = (0..9).find(|&s| s != 4 && !taken.contains(&s)).expect("the test needs a frame target 4 does not take");
    assert!(!further.is_empty(), "the test needs a further frame: sources {sources:?}");
    let external = BTreeMap::new();
    let supplied = |pair: (usize, usize)| {
        let fallback = SlowFlows(Default::default());
        let flows = SuppliedFlows::new(BTreeMap::from([(pair, pair_flow(&frames, pair.0, pair.1))]), &fallback);
        let request = Request { frames: &frames, targets: Some(&[4]), options: &opts, external: &external, stop: Stop::default() };
        let r = estimate(&request, &flows, &Fusions::new(None));
        (r.map_err(|e| e.to_string()), fallback.0.into_inner())
    };
    let names = |of: &mut dyn Iterator<Item = usize>| of.map(|s| format!("'{}'", frames[s].name)).collect::<Vec<_>>().join(", ");
    let (t, s) = (&frames[4].name, &frames[idle].name);
    let (r, computed) = supplied((4, idle));
    assert_eq!(r.err(), Some(format!("flows: the flow '{t}' -> '{s}' would not be used: the sources of target '{t}' are {}, and the frames fitting its poses' scale {}", names(&mut sources.frames()), names(&mut further.iter().copied()))));
    assert_eq!(computed, 0, "flows computed before the refusal");
    let (r, computed) = supplied((idle, 4));
    assert!(r.as_ref().is_err_and(|e| e.ends_with(&format!("'{s}' is not a target of this request"))) && computed == 0, "{r:?} after {computed} flows");
    // The client's flow of a source and of a further frame each stand for its pair.
    for pair in [(4, sources.frames().next().unwrap()), (4, further[0])] {
        let (r, computed) = supplied(pair);
        assert!(r.is_ok() && computed == taken.len() - 1, "{pair:?}: {:?} with {computed} of {} flows computed", r.err(), taken.len());
    }
}

/// The window of the `--flow-dir` tests.
struct FlowDirWindow {
    frames: Vec<Frame>,
    opts: Options,
    centres: Vec<nalgebra::Vector3<f64>>,
    /// Every (target, source) pair, targets in order.
    pairs: Vec<(usize, usize)>,
}

fn flow_dir_window() -> FlowDirWindow {
    let (frames, _) = room(6);
    let opts = options(FusionMode::Classical);
    let centres = opts.centres(&frames);
    let pairs = (0..frames.len()).flat_map(|t| opts.sources(&centres, t).frames().map(move |s| (t, s)).collect::<Vec<_>>()).collect();
    FlowDirWindow { frames, opts, centres, pairs }
}

/// A folder of flows missing the last target's file ends the run before any target is
/// computed, naming the file; a further frame's missing file only leaves the fit.
#[test]
fn a_flow_folder_missing_a_pair_is_refused_before_any_target() {
    let FlowDirWindow { frames, opts, centres, pairs } = flow_dir_window();
    let targets: std::collections::BTreeSet<usize> = pairs.iter().map(|p| p.0).collect();
    assert!(targets.len() >= 3, "the test needs several targets: {pairs:?}");
    let dir = tempfile::tempdir().unwrap();
    let (&missing, written) = pairs.split_last().unwrap();
    let write = |(t, s): (usize, usize)| flowdepth::io::write_flow(dir.path().join(format!("{}_{}.npy", frames[t].name, frames[s].name)), &pair_flow(&frames, t, s)).unwrap();
    written.iter().copied().for_each(write);
    let external = BTreeMap::new();
    let request = Request { frames: &frames, targets: None, options: &opts, external: &external, stop: Stop::default() };
    let flows = FlowDir { dir: dir.path().to_path_buf() };
    let mut handed = 0;
    let r = flowdepth::pipeline::estimate_each(&request, &flows, &Fusions::new(None), |_| {
        handed += 1;
        Ok(())
    });
    let stem = format!("{}_{}", frames[missing.0].name, frames[missing.1].name);
    assert!(matches!(&r, Err(Error::File { message, .. }) if message.contains(&format!("expected {stem}.flo"))), "{r:?}");
    assert_eq!(handed, 0, "targets computed before the refusal");
    // The sources' files are what a run needs: a further frame's, fitting the poses'
    // scale, only leaves the fit where it is missing.
    write(missing);
    let fitting = Options { scale_from: ScaleFrom::Poses, ..opts };
    let t = missing.0;
    assert!(!fitting.scale_frames(&centres, t, &fitting.sources(&centres, t)).is_empty(), "the test needs a further frame");
    let request = Request { options: &fitting, ..request };
    let results = estimate(&request, &flows, &Fusions::new(None)).unwrap();
    assert_eq!(results.len(), targets.len());
}

/// A folder of flows whose last pair's file is a flow of another size, in any of the three
/// formats, ends the run before any target is computed, naming the file and both sizes; so
/// does a further frame's file of the wrong size (one that is missing only leaves the fit).
#[test]
fn a_flow_folder_with_a_wrong_size_file_is_refused_before_any_target() {
    let FlowDirWindow { frames, opts, centres, pairs } = flow_dir_window();
    let (&last, _) = pairs.split_last().unwrap();
    let name = |(t, s): (usize, usize), ext: &str| format!("{}_{}.{ext}", frames[t].name, frames[s].name);
    let external = BTreeMap::new();
    let (w, h) = (frames[0].image.width, frames[0].image.height);
    let small: FlowField = Grid::filled(w - 1, h, [0.0, 0.0]);
    let expected = format!("flow is {}x{h} but frame '{}' is {w}x{h}", w - 1, frames[last.0].name);
    let refused = |dir: &std::path::Path, options: &Options, file: &str| {
        let request = Request { frames: &frames, targets: None, options, external: &external, stop: Stop::default() };
        let mut handed = 0;
        let r = flowdepth::pipeline::estimate_each(&request, &FlowDir { dir: dir.to_path_buf() }, &Fusions::new(None), |_| {
            handed += 1;
            Ok(())
        });
        assert!(matches!(&r, Err(Error::File { path, message }) if path.ends_with(file) && message == &expected), "{file}: {r:?}");
        assert_eq!(handed, 0, "{file}: targets computed before the refusal");
    };
    let dir = tempfile::tempdir().unwrap();
    let write = |pair: (usize, usize), ext: &str, flow: &FlowField| flowdepth::io::write_flow(dir.path().join(name(pair, ext)), flow).unwrap();
    pairs[..pairs.len() - 1].iter().for_each(|&pair| write(pair, "npy", &pair_flow(&frames, pair.0, pair.1)));
    for ext in ["flo", "npy", "png"] {
        write(last, ext, &small);
        refused(dir.path(), &opts, &name(last, ext));
        std::fs::remove_file(dir.path().join(name(last, ext))).unwrap();
    }
    // A further frame fitting the poses' scale: its file, where there is one, is checked too.
    write(last, "npy", &pair_flow(&frames, last.0, last.1));
    let fitting = Options { scale_from: ScaleFrom::Poses, ..opts };
    let t = last.0;
    let further = *fitting.scale_frames(&centres, t, &fitting.sources(&centres, t)).first().expect("the test needs a further frame");
    write((t, further), "flo", &small);
    refused(dir.path(), &fitting, &name((t, further), "flo"));
}

/// `estimate_each` hands each target's result on before the next target's flows start (so
/// that a service can encode its answer and drop its maps at once).
#[test]
fn each_target_is_handed_on_as_soon_as_it_is_fused() {
    let (frames, _) = room(6);
    let opts = options(FusionMode::Classical);
    let external = BTreeMap::new();
    let flows = SlowFlows(Default::default());
    let request = Request { frames: &frames, targets: None, options: &opts, external: &external, stop: Stop::default() };
    let handed: Vec<(usize, usize)> =
        flowdepth::pipeline::estimate_each(&request, &flows, &Fusions::new(None), |r| Ok((r.sources.len() + r.scale_sources.len(), flows.0.load(std::sync::atomic::Ordering::SeqCst)))).unwrap();
    assert!(handed.len() >= 3, "the test needs several targets: {handed:?}");
    let mut pairs = 0;
    for &(own, asked) in &handed {
        pairs += own;
        assert_eq!(asked, pairs, "flows computed when a target was handed on (its own and its predecessors' pairs: {pairs}): {handed:?}");
    }
}

/// What the test models compute from slot 0's depth `depth` (`w` x `h`) at network
/// resolution `f`: ln d averaged over f x f blocks (edge blocks hold fewer pixels), resized
/// back bilinearly.
fn block_mean_log_upsampled(depth: &[f32], w: usize, h: usize, f: usize) -> Vec<f32> {
    let (rw, rh) = (w.div_ceil(f), h.div_ceil(f));
    let mut reduced = vec![0f32; rw * rh];
    let mut count = vec![0f32; rw * rh];
    for r in 0..h {
        for c in 0..w {
            reduced[(r / f) * rw + c / f] += depth[r * w + c].ln();
            count[(r / f) * rw + c / f] += 1.0;
        }
    }
    let reduced: Vec<f32> = reduced.iter().zip(&count).map(|(v, n)| v / n).collect();
    flowdepth::grid::resize_bilinear(&reduced, rw, rh, w, h)
}

/// With and without the mirror-image average (after the first run with one thread, at the
/// same time in a second session with two): the test model's answer (slot 0's reduced ln d)
/// must come back in the input's orientation either way (a mirror left undone would
/// reverse the columns of this depth ramp).
#[test]
fn onnx_fusion_follows_the_tensor_contract() {
    for (flip_average, intra_threads) in [(false, 0), (true, 1), (true, 2)] {
        let net = OnnxFusion::load(&test_model("fusion_slot0"), &OnnxFusionOptions { flip_average, intra_threads, ..Default::default() }).unwrap();
        // Odd size: reduction with partial edge blocks, padding to a multiple of 8, cropping.
        let (w, h) = (37, 23);
        let image = Grid::filled(w, h, [100u8, 150, 200]);
        // Slot 0: depth 2^(c/8) (so ln d is linear in c), confidence 1; slot 1 irrelevant.
        let depth: Vec<f32> = (0..w * h).map(|i| 2f32.powf((i % w) as f32 / 8.0)).collect();
        let slot0 = Proposal { depth: Grid::from_vec(w, h, depth.clone()).unwrap(), confidence: Grid::filled(w, h, 1.0) };
        let slot1 = Proposal { depth: Grid::filled(w, h, 50.0), confidence: Grid::filled(w, h, 0.3) };
        let fused = net.fuse(&image, &[slot0.clone(), slot1]).unwrap();
        // The prediction: the network returns slot 0's reduced ln d - ln s; the Rust side adds
        // ln s back, so D = exp(bilinear(block mean of ln d)) whatever s is.
        let expected = block_mean_log_upsampled(&depth, w, h, 2);
        for (i, (&got, e)) in fused.depth.data.iter().zip(&expected).enumerate() {
            let want = e.exp();
            assert!((got - want).abs() <= 1e-4 * want, "flip_average {flip_average}, {intra_threads} threads, pixel {i}: {got} vs {want}");
        }
        // Confidence 1 - exp(-tau / b) with b = 0.05, tau = 0.1.
        let c = 1.0 - (-0.1f32 / 0.05).exp();
        assert!(fused.confidence.data.iter().all(|&x| (x - c).abs() < 1e-5));
        // No proposal at all: s = 1, log depth 0, so depth 1 everywhere.
        let rgb_only = net.fuse(&image, &[]).unwrap();
        assert!(rgb_only.depth.data.iter().all(|&d| (d - 1.0).abs() < 1e-6));
        // Five slots are too many.
        let e = net.fuse(&image, &vec![slot0; 5]).unwrap_err().to_string();
        assert!(e.contains("at most 4"), "{e}");
    }
}

/// `downsample` in the options overrides the sidecar's: the network runs on f x f blocks
/// (1: the image itself, so the test model's answer is slot 0's depth exactly); outside
/// 1..=8 is a clear error.
#[test]
fn onnx_fusion_runs_at_the_resolution_asked_for() {
    let (w, h) = (37, 23);
    let image = Grid::filled(w, h, [100u8, 150, 200]);
    let depth: Vec<f32> = (0..w * h).map(|i| 2f32.powf((i % w) as f32 / 8.0 + (i / w) as f32 / 5.0)).collect();
    let slot0 = Proposal { depth: Grid::from_vec(w, h, depth.clone()).unwrap(), confidence: Grid::filled(w, h, 1.0) };
    for f in [1, 3] {
        let net = OnnxFusion::load(&test_model("fusion_slot0"), &OnnxFusionOptions { downsample: Some(f), ..Default::default() }).unwrap();
        assert_eq!(net.config().downsample, f);
        let fused = net.fuse(&image, std::slice::from_ref(&slot0)).unwrap();
        let expected = block_mean_log_upsampled(&depth, w, h, f);
        for (i, (&got, e)) in fused.depth.data.iter().zip(&expected).enumerate() {
            let want = e.exp();
            assert!((got - want).abs() <= 1e-4 * want, "downsample {f}, pixel {i}: {got} vs {want}");
        }
        if f == 1 {
            assert!(fused.depth.data.iter().zip(&depth).all(|(g, d)| (g - d).abs() <= 1e-4 * d));
        }
    }
    for f in [0, 9] {
        let e = OnnxFusion::load(&test_model("fusion_slot0"), &OnnxFusionOptions { downsample: Some(f), ..Default::default() }).unwrap_err().to_string();
        assert!(e.contains(&format!("must be 1..=8, got {f}")), "{e}");
    }
}

/// A model with the optional third input `log_s` (sidecar `inputs.log_s`) gets ln s, the
/// scale the proposal channels are relative to: its log_depth is slot 0's ln d - ln s plus
/// ln s, and flowdepth multiplies by s, so D = s x exp(bilinear(block mean of ln d)) (it
/// would be exp(...) alone if ln s did not arrive), with s the median of the confident slot
/// depths (here slot 0's: slot 1's confidence is below 0.5).
#[test]
fn onnx_fusion_feeds_ln_s_to_models_that_take_it() {
    let net = OnnxFusion::load(&test_model("fusion_log_s"), &OnnxFusionOptions::default()).unwrap();
    assert_eq!(net.config().inputs.log_s.as_deref(), Some("log_s"));
    let (w, h) = (21, 13);
    let image = Grid::filled(w, h, [10u8, 20, 30]);
    let depth: Vec<f32> = (0..w * h).map(|i| 1.5 * 2f32.powf((i % w) as f32 / 6.0)).collect();
    let slot0 = Proposal { depth: Grid::from_vec(w, h, depth.clone()).unwrap(), confidence: Grid::filled(w, h, 0.9) };
    let slot1 = Proposal { depth: Grid::filled(w, h, 50.0), confidence: Grid::filled(w, h, 0.3) };
    let slots = [slot0, slot1];
    let s = flowdepth::fusion::onnx::proposal_scale(&slots).unwrap();
    assert!(s > 2.0, "the test needs s far from 1, got {s}");
    let fused = net.fuse(&image, &slots).unwrap();
    let expected = block_mean_log_upsampled(&depth, w, h, 2);
    for (i, (&got, e)) in fused.depth.data.iter().zip(&expected).enumerate() {
        let want = s * e.exp();
        assert!((got - want).abs() <= 1e-4 * want, "pixel {i}: {got} vs {want} (s = {s})");
    }
    // Without proposals s = 1 and ln s = 0: depth 1.
    assert!(net.fuse(&image, &[]).unwrap().depth.data.iter().all(|&d| (d - 1.0).abs() < 1e-6));
}

/// A fusion that gives back what it is told to: the slot's depth times `factor`.
struct Scaled(f32);

impl Fusion for Scaled {
    fn mode(&self) -> FusionMode {
        FusionMode::Classical
    }

    fn fuse(&self, _: &flowdepth::grid::RgbImage, slots: &[Proposal]) -> flowdepth::Result<Proposal> {
        let mut p = slots[0].clone();
        p.depth.data.iter_mut().for_each(|d| *d *= self.0);
        Ok(p)
    }
}

/// A depth that overflowed, in the fusion or in the poses' scale factor after it, is an
/// internal error naming the pixel, never an answer.
#[test]
fn a_fused_depth_that_is_not_finite_is_an_error() {
    let (w, h) = (5, 4);
    let image = Grid::filled(w, h, [10u8, 20, 30]);
    let slot = Proposal { depth: Grid::filled(w, h, 3e38), confidence: Grid::filled(w, h, 0.9) };
    let (fused, _) = fuse_slots(&Scaled(1.0), &image, std::slice::from_ref(&slot), 1, ScaleFrom::Fusion, None).unwrap();
    assert_eq!(fused.depth, slot.depth);
    for factor in [10.0, f32::NAN] {
        let e = fuse_slots(&Scaled(factor), &image, std::slice::from_ref(&slot), 1, ScaleFrom::Fusion, None).unwrap_err();
        assert!(matches!(e, Error::Internal(_)), "{e}");
        assert!(e.to_string().contains("at row 0, column 0 is out of range (a number overflowed on the way)"), "{e}");
    }
}

#[test]
fn without_any_proposal_pixel_the_fused_confidence_is_zero() {
    let net = OnnxFusion::load(&test_model("fusion_log_s"), &OnnxFusionOptions::default()).unwrap();
    let (w, h) = (21, 13);
    let image = Grid::filled(w, h, [10u8, 20, 30]);
    let empty = Proposal { depth: Grid::filled(w, h, 0.0), confidence: Grid::filled(w, h, 0.0) };
    let mut one_pixel = empty.clone();
    one_pixel.depth.data[7] = 2.0;
    one_pixel.confidence.data[7] = 0.8;
    let fuse = |slots: &[Proposal]| fuse_slots(&net, &image, slots, 2, ScaleFrom::Fusion, None).unwrap().0;
    let bare = [empty.clone(), empty.clone()];
    assert!(net.fuse(&image, &bare).unwrap().confidence.data.iter().all(|&c| c > 0.5), "the test needs a network confident without proposals");
    let guess = fuse(&bare);
    assert!(guess.confidence.data.iter().all(|&c| c == 0.0));
    assert_eq!(guess.depth, net.fuse(&image, &bare).unwrap().depth, "the image-only depth stays");
    assert!(guess.depth.data.iter().all(|&d| d > 0.0), "dense");
    // One supported pixel is enough for the network's own confidence.
    let supported = [one_pixel, empty];
    assert_eq!(fuse(&supported).confidence, net.fuse(&image, &supported).unwrap().confidence);
}

#[test]
fn sidecar_and_model_must_agree_on_the_log_s_input() {
    let tmp = tempfile::tempdir().unwrap();
    // A two-input model whose sidecar names a log_s input.
    let model = tmp.path().join("two.onnx");
    std::fs::copy(test_model("fusion_slot0"), &model).unwrap();
    let mut config: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(test_model("fusion_slot0").with_extension("json")).unwrap()).unwrap();
    config["inputs"]["log_s"] = "log_s".into();
    std::fs::write(model.with_extension("json"), config.to_string()).unwrap();
    let e = OnnxFusion::load(&model, &OnnxFusionOptions::default()).unwrap_err().to_string();
    assert!(e.contains("fusion model does not match its sidecar: no input `log_s`"), "{e}");
    // A three-input model whose sidecar does not name it.
    let model = tmp.path().join("three.onnx");
    std::fs::copy(test_model("fusion_log_s"), &model).unwrap();
    config["inputs"].as_object_mut().unwrap().remove("log_s");
    std::fs::write(model.with_extension("json"), config.to_string()).unwrap();
    let e = OnnxFusion::load(&model, &OnnxFusionOptions::default()).unwrap_err().to_string();
    assert!(e.contains("expected 2 inputs"), "{e}");
}

#[test]
fn fusion_model_errors_are_clear_at_start_up() {
    let tmp = tempfile::tempdir().unwrap();
    let missing = tmp.path().join("fusion.onnx");
    let e = OnnxFusion::load(&missing, &OnnxFusionOptions::default()).unwrap_err().to_string();
    assert!(e.contains("fusion.onnx: fusion model not found"), "{e}");
    std::fs::write(&missing, b"not an onnx model at all").unwrap();
    let e = OnnxFusion::load(&missing, &OnnxFusionOptions::default()).unwrap_err().to_string();
    assert!(e.contains("fusion.json") && e.contains("needs this sidecar"), "{e}");
    std::fs::copy(test_model("fusion_slot0").with_extension("json"), tmp.path().join("fusion.json")).unwrap();
    let e = OnnxFusion::load(&missing, &OnnxFusionOptions::default()).unwrap_err().to_string();
    assert!(e.contains("ONNX Runtime cannot open this fusion model"), "{e}");
    let e = OnnxFusion::load(&test_model("fusion_wrong"), &OnnxFusionOptions::default()).unwrap_err().to_string();
    assert!(e.contains("fusion model does not match its sidecar: no output `log_depth`"), "{e}");
    std::fs::copy(test_model("fusion_slot0"), &missing).unwrap();
    std::fs::write(tmp.path().join("fusion.json"), br#"{"slots": 4, "unknown": 1}"#).unwrap();
    let e = OnnxFusion::load(&missing, &OnnxFusionOptions::default()).unwrap_err().to_string();
    assert!(e.contains("invalid fusion sidecar"), "{e}");
}

/// Mean abs_rel over the pixels where both `pred` and `gt` have depth.
fn abs_rel(pred: &ScalarMap, gt: &ScalarMap, mask: &[bool]) -> f64 {
    let errors: Vec<f64> = pred.data.iter().zip(&gt.data).zip(mask).filter(|(_, m)| **m).map(|((p, g), _)| ((p - g) / g).abs() as f64).collect();
    errors.iter().sum::<f64>() / errors.len() as f64
}

/// Over four synthetic rooms (real proposals: built-in flow and refinement), classical
/// fusion has a lower mean abs_rel than the best single proposal (the one with the most
/// pixels of confidence >= 0.5, scored on those pixels, where classical fusion is scored
/// too) and beats it in at least three of the four; it is dense.
#[test]
fn classical_fusion_beats_the_best_single_proposal_on_a_synthetic_scene() {
    let (mut better, mut single_sum, mut fused_sum) = (0, 0.0, 0.0);
    let scenes = 4;
    for seed in 0..scenes {
        let (frames, gt) = room(10 + seed);
        let r = run(&frames, BTreeMap::new(), FusionMode::None).unwrap().remove(0);
        let fused = ClassicalFusion::default().fuse(&frames[2].image, &r.slots).unwrap();
        assert!(fused.depth.data.iter().zip(&gt.data).all(|(d, g)| *g <= 0.0 || *d > 0.0), "classical fusion must be dense");
        let best = r.slots.iter().max_by_key(|p| p.confidence.data.iter().filter(|&&c| c >= 0.5).count()).unwrap();
        let mask: Vec<bool> = (0..gt.len()).map(|i| gt.data[i] > 0.0 && best.confidence.data[i] >= 0.5 && best.depth.data[i] > 0.0).collect();
        let (single, classical) = (abs_rel(&best.depth, &gt, &mask), abs_rel(&fused.depth, &gt, &mask));
        println!("seed {seed}: best single proposal abs_rel {single:.4}, classical fusion {classical:.4}");
        better += usize::from(classical < single);
        single_sum += single;
        fused_sum += classical;
    }
    assert!(fused_sum < single_sum, "mean abs_rel: classical {} vs best single {}", fused_sum / 4.0, single_sum / 4.0);
    assert!(better >= 3, "classical fusion beat the best single proposal on only {better} of {scenes} scenes");
}

#[test]
fn fusions_pick_the_requested_mode() {
    let net = OnnxFusion::load(&test_model("fusion_slot0"), &OnnxFusionOptions::default()).unwrap();
    let fusions = Fusions::new(Some(net));
    assert_eq!(fusions.default_mode(), FusionMode::Onnx);
    for mode in [FusionMode::None, FusionMode::Classical, FusionMode::Onnx] {
        assert_eq!(fusions.get(Some(mode)).unwrap().mode(), mode);
    }
    let (frames, _) = room(3);
    let opts = Options { fusion: None, ..options(FusionMode::Onnx) };
    let external = BTreeMap::new();
    let r = estimate(&Request { frames: &frames, targets: Some(&[2]), options: &opts, external: &external, stop: Default::default() }, &BuiltinFlow::new(Preset::Fast), &fusions).unwrap();
    assert_eq!(r[0].fusion, FusionMode::Onnx);
    assert!(r[0].depth.data.iter().all(|&d| d > 0.0), "the network output is dense");
}

/// `scale_from: poses`: the fused depth is rescaled so that its median ln ratio to the
/// confident flow proposals is 0, and the factor is reported. The `fusion_log_s` test model
/// answers s x slot 0 (s: the median confident depth, a few metres here), so its own scale
/// is far from the proposals'.
#[test]
fn scale_from_poses_gives_the_fused_depth_the_proposals_scale() {
    let fusions = Fusions::new(Some(OnnxFusion::load(&test_model("fusion_log_s"), &OnnxFusionOptions::default()).unwrap()));
    let (frames, gt) = room(4);
    let external = BTreeMap::from([(2, vec![ExternalProposal { depth: gt.clone(), confidence: None }])]);
    let run = |scale_from: ScaleFrom| {
        let opts = Options { scale_from, ..options(FusionMode::Onnx) };
        estimate(&Request { frames: &frames, targets: Some(&[2]), options: &opts, external: &external, stop: Default::default() }, &BuiltinFlow::new(Preset::Fast), &fusions).unwrap().remove(0)
    };
    let own = run(ScaleFrom::Fusion);
    let poses = run(ScaleFrom::Poses);
    assert_eq!(own.scale_factor, None);
    assert_eq!(own.poses_scale, None, "no fit without scale_from poses or combined");
    let factor = poses.scale_factor.expect("a factor");
    // The median ln(d / D) over the confident pixels of the two flow proposals (not the
    // external one, slot 2), less the fitted scale's log.
    let median_log = |r: &TargetResult| median_log_error(&r.slots[..2], &r.depth);
    let gamma = poses.poses_scale.expect("a fit").gamma;
    assert!(median_log(&own).abs() > 0.5, "the test needs a fusion off the proposals' scale: {}", median_log(&own));
    assert!((median_log(&poses) + gamma.ln()).abs() < 1e-4, "{} against ln gamma {}", median_log(&poses), gamma.ln());
    assert!((factor.ln() - median_log(&own) - gamma.ln()).abs() < 1e-4, "factor {factor}");
    // Combined: the poses' log factor times its inverse-variance weight (the fit's spread is
    // known: the 5-frame window gives the two sources and up to two further frames).
    let combined = run(ScaleFrom::Combined);
    let w = poses_weight(combined.poses_scale.expect("a fit").ln_std);
    match combined.scale_factor {
        Some(f) => assert!(w > 0.0 && (f.ln() - w * factor.ln()).abs() < 1e-4, "combined factor {f}, weight {w}"),
        None => assert_eq!(w, 0.0),
    }
    for (a, b) in poses.depth.data.iter().zip(&own.depth.data) {
        assert!((a - b * factor as f32).abs() <= 1e-5 * a.max(1.0));
    }
    assert_eq!(poses.confidence, own.confidence, "the confidence stays the fusion's");
}
