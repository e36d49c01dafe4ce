//! Training data for the fusion network, made by flowdepth itself so that the network
//! learns the errors of real proposals: for each target, the pipeline (built-in flow,
//! pose refinement from perturbed poses, flow-to-depth) fills the proposal slots, and the
//! sample is written with the RGB target and the ground-truth depth.
//!
//! Layout of an export folder (read by `training/train_fusion.py`):
//!
//! ```text
//! index.json                 {"slots": 4, "samples": [{"id", "source", "width", "height", "slots_used"}]}
//! <id>/rgb.png               the target, 8-bit RGB (id: <source>_<i>_<frame or number>,
//!                            i the index of the --source: a source given twice is two
//!                            draws of the pose noise)
//! <id>/gt.npy                float32 H x W ground-truth depth, metres (0 = unknown)
//! <id>/slots.npy             float32 4 x 2 x H x W: per slot (depth, confidence); empty = 0
//! <id>/meta.json             sources (baseline_m from the perturbed poses the pipeline saw,
//!                            baseline_exact_m from the exact ones), pose noise, refinement
//! ```

use std::collections::BTreeMap;
use std::path::Path;

use nalgebra::{Rotation3, Translation3, Vector3};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::Serialize;

use super::datasets::Sequence;
use crate::camera::{Intrinsics, Pose, centre};
use crate::error::{Error, Result};
use crate::flow::FlowProvider;
use crate::fusion::{Fusions, FusionMode, SLOTS};
use crate::grid::{Grid, ScalarMap};
use crate::io::{image::encode_png_rgb, npy::encode_npy_map};
use crate::pipeline::{ExternalProposal, Frame, Options, Request, TargetResult, estimate};
use crate::refine::RefineOptions;
use crate::select::ScenePreset;
use crate::synthetic::Scene;

/// Random pose noise: each source camera's c2w is moved by a rotation of up to
/// `rotation_deg` about a random axis and a translation of up to `translation_m` in a
/// random direction (both uniform in magnitude).
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct PoseNoise {
    pub rotation_deg: f64,
    pub translation_m: f64,
}

impl PoseNoise {
    pub const NONE: PoseNoise = PoseNoise { rotation_deg: 0.0, translation_m: 0.0 };

    /// Parses `DEG,M`, e.g. `1,0.05`.
    pub fn parse(s: &str) -> std::result::Result<Self, String> {
        let (a, b) = s.split_once(',').ok_or_else(|| format!("expected DEG,M (e.g. 1,0.05), got {s:?}"))?;
        let num = |t: &str| t.trim().parse::<f64>().ok().filter(|v| v.is_finite() && *v >= 0.0).ok_or_else(|| format!("{t:?} is not a number >= 0"));
        Ok(PoseNoise { rotation_deg: num(a)?, translation_m: num(b)? })
    }

    /// `c2w` moved by a random draw of the noise (exactly the maximum when `exact`).
    pub fn apply(&self, c2w: &Pose, exact: bool, rng: &mut impl Rng) -> Pose {
        let unit = |rng: &mut dyn rand::RngCore| loop {
            let v = Vector3::from_fn(|_, _| rng.random_range(-1.0..1.0));
            if v.norm() > 1e-3 && v.norm() <= 1.0 {
                return v.normalize();
            }
        };
        let (a, t) = if exact { (1.0, 1.0) } else { (rng.random::<f64>(), rng.random::<f64>()) };
        let rotation = Rotation3::new(unit(rng) * (a * self.rotation_deg).to_radians());
        let translation = unit(rng) * (t * self.translation_m);
        c2w * Pose::from_parts(Translation3::from(translation), rotation)
    }
}

/// `frames` with every frame but `keep` moved by `noise` (seeded).
pub fn perturb_frames(frames: &[Frame], keep: usize, noise: &PoseNoise, exact: bool, rng: &mut impl Rng) -> Vec<Frame> {
    frames
        .iter()
        .enumerate()
        .map(|(i, f)| if i == keep { f.clone() } else { Frame { c2w: noise.apply(&f.c2w, exact, rng), ..f.clone() } })
        .collect()
}

#[derive(Debug, Serialize)]
struct IndexEntry {
    id: String,
    source: String,
    width: usize,
    height: usize,
    slots_used: usize,
}

#[derive(Debug, Serialize)]
struct Index {
    slots: usize,
    samples: Vec<IndexEntry>,
}

/// Writes one sample folder.
fn write_sample(dir: &Path, id: &str, frame: &Frame, gt: &ScalarMap, result: &TargetResult, meta: &serde_json::Value) -> Result<()> {
    let sample = dir.join(id);
    std::fs::create_dir_all(&sample).map_err(|e| Error::file(&sample, e))?;
    let write = |name: &str, bytes: Vec<u8>| std::fs::write(sample.join(name), bytes).map_err(|e| Error::file(sample.join(name), e));
    write("rgb.png", encode_png_rgb(&frame.image).map_err(Error::Internal)?)?;
    write("gt.npy", encode_npy_map(gt))?;
    let (w, h) = (frame.image.width, frame.image.height);
    // 4 x 2 x H x W as one (4 * 2 * H) x W map: the NPY header says (H', W'); the reader
    // reshapes.
    let mut planes = Vec::with_capacity(SLOTS * 2 * w * h);
    for k in 0..SLOTS {
        match result.slots.get(k) {
            Some(p) => {
                planes.extend_from_slice(&p.depth.data);
                planes.extend_from_slice(&p.confidence.data);
            }
            None => planes.resize(planes.len() + 2 * w * h, 0.0),
        }
    }
    write("slots.npy", encode_npy_map(&Grid { width: w, height: SLOTS * 2 * h, data: planes }))?;
    write("meta.json", serde_json::to_vec_pretty(meta).map_err(|e| Error::Internal(e.to_string()))?)
}

/// What an export runs: which flow, how much pose noise, which seed.
pub struct ExportSettings<'a> {
    pub flows: &'a dyn FlowProvider,
    pub noise: PoseNoise,
    /// The share of targets (0..=1) whose sources are all moved by exactly the maximum
    /// of `noise` (the benches' protocol); the others draw magnitudes uniformly up to it.
    pub at_max_share: f64,
    pub seed: u64,
    /// Pose refinement and its options; `None`: no refinement.
    pub refine: Option<RefineOptions>,
    /// The pipeline's `sources_per_side`.
    pub sources_per_side: usize,
    /// The pipeline's `pose_smoothing`.
    pub pose_smoothing: usize,
}

impl ExportSettings<'_> {
    /// One target's draw: whether its sources move by exactly the maximum (no random
    /// number is drawn when the share is 0, so such exports repeat older ones).
    fn draw_at_max(&self, rng: &mut impl Rng) -> bool {
        self.at_max_share > 0.0 && rng.random::<f64>() < self.at_max_share
    }

    /// The pipeline options of an export: proposals only, refined as set.
    fn options(&self, scene: ScenePreset) -> Options {
        Options {
            scene,
            sources_per_side: self.sources_per_side,
            pose_smoothing: self.pose_smoothing,
            refine: self.refine.is_some(),
            refine_options: self.refine.unwrap_or_default(),
            fusion: Some(FusionMode::None),
            ..Options::default()
        }
    }
}

/// Runs the pipeline for target `t` alone, with the target's `external` proposals; `None`
/// when the target has no source.
pub(crate) fn estimate_one(
    frames: &[Frame],
    t: usize,
    options: &Options,
    flows: &dyn FlowProvider,
    fusions: &Fusions,
    external: Vec<ExternalProposal>,
) -> Result<Option<TargetResult>> {
    if options.sources(&options.centres(frames), t).is_empty() {
        return Ok(None);
    }
    let external = BTreeMap::from([(t, external)]);
    let request = Request { frames, targets: Some(&[t]), options, external: &external, stop: Default::default() };
    Ok(Some(estimate(&request, flows, fusions)?.remove(0)))
}

/// Runs the pipeline on `targets` of a dataset sequence (sources among all its frames) and
/// writes one sample per target that has a source; returns the index entries.
fn export_sequence(out: &Path, id: &str, label: &str, sequence: &Sequence, targets: &[usize], settings: &ExportSettings, index: &mut Index) -> Result<()> {
    let frames = sequence.frames.iter().map(|f| f.load()).collect::<Result<Vec<_>>>()?;
    let mut rng = ChaCha8Rng::seed_from_u64(settings.seed);
    let options = settings.options(sequence.scene);
    let fusions = Fusions::new(None);
    for &t in targets {
        let at_max = settings.draw_at_max(&mut rng);
        let noisy = perturb_frames(&frames, t, &settings.noise, at_max, &mut rng);
        let frame = &frames[t];
        let Some(gt) = sequence.frames[t].ground_truth(frame.image.width, frame.image.height)? else { continue };
        let Some(result) = estimate_one(&noisy, t, &options, settings.flows, &fusions, Vec::new())? else { continue };
        let id = format!("{id}_{}", frame.name);
        let meta = serde_json::json!({
            "source": label, "frame": frame.name, "pose_noise": settings.noise, "pose_noise_at_max": at_max, "refine_options": settings.refine,
            "sources": result.sources.iter().map(|s| serde_json::json!({
                "frame": frames[s.index].name, "baseline_m": s.baseline_m,
                "baseline_exact_m": (centre(&frames[s.index].c2w) - centre(&frame.c2w)).norm(),
                "objective_before": s.refinement.map(|r| r.objective_before), "objective_after": s.refinement.map(|r| r.objective_after),
            })).collect::<Vec<_>>(),
        });
        write_sample(out, &id, frame, &gt, &result, &meta)?;
        index.samples.push(IndexEntry { id, source: label.into(), width: frame.image.width, height: frame.image.height, slots_used: result.slots.len() });
    }
    Ok(())
}

/// A synthetic sequence: a street or a room, the camera moving through it (forward for
/// streets, sideways/diagonal for rooms, with yaw/pitch), `frames` frames at `step_m`
/// apart, rendered with noise added to the images.
pub fn synthetic_sequence(rng: &mut impl Rng, setting: ScenePreset, width: usize, height: usize, frames: usize) -> (Vec<Frame>, Vec<ScalarMap>) {
    let scene = match setting {
        ScenePreset::Outdoor => Scene::street(rng),
        ScenePreset::Indoor => Scene::room(rng),
    };
    let f = width as f64 * rng.random_range(0.6..1.0);
    let k = Intrinsics { fx: f, fy: f, cx: width as f64 / 2.0 - 0.5 + rng.random_range(-5.0..5.0), cy: height as f64 / 2.0 - 0.5 + rng.random_range(-5.0..5.0) };
    // One step is below the selection threshold, two are above it.
    let step = setting.min_baseline_m() * rng.random_range(0.62..0.95);
    let direction = match setting {
        ScenePreset::Outdoor => Vector3::new(rng.random_range(-0.1..0.1), 0.0, 1.0),
        ScenePreset::Indoor => Vector3::new(rng.random_range(-1.0..1.0), rng.random_range(-0.2..0.2), rng.random_range(-0.5..1.0)),
    }
    .normalize();
    let yaw_rate = rng.random_range(-1.0f64..1.0).to_radians() * if setting == ScenePreset::Indoor { 3.0 } else { 1.0 };
    let pitch = rng.random_range(-3.0f64..3.0).to_radians();
    let start = -(frames as f64 / 2.0) * step;
    let mut images = Vec::new();
    let mut depths = Vec::new();
    for i in 0..frames {
        let s = start + i as f64 * step;
        let c2w = Pose::from_parts(Translation3::from(direction * s), Rotation3::from_euler_angles(pitch, yaw_rate * i as f64, 0.0));
        let (depth, mut image) = scene.render(&k, &c2w, width, height);
        let sigma = rng.random_range(0.0..4.0);
        let gain = rng.random_range(0.85..1.15);
        for px in &mut image.data {
            for v in px.iter_mut() {
                let noise: f64 = (rng.random::<f64>() + rng.random::<f64>() + rng.random::<f64>() - 1.5) * 2.0 * sigma;
                *v = (*v as f64 * gain + noise).clamp(0.0, 255.0) as u8;
            }
        }
        images.push(Frame { name: format!("{i:03}"), image, intrinsics: k, c2w });
        depths.push(depth);
    }
    (images, depths)
}

/// Exports `count` synthetic samples (alternating streets and rooms): the middle frame of
/// each 5-frame sequence is the target.
fn export_synthetic(out: &Path, id: &str, count: usize, settings: &ExportSettings, index: &mut Index) -> Result<()> {
    let mut rng = ChaCha8Rng::seed_from_u64(settings.seed);
    let fusions = Fusions::new(None);
    for n in 0..count {
        let (setting, w, h) = if n % 2 == 0 { (ScenePreset::Outdoor, 416, 128) } else { (ScenePreset::Indoor, 320, 240) };
        let (frames, depths) = synthetic_sequence(&mut rng, setting, w, h, 5);
        let t = 2;
        let at_max = settings.draw_at_max(&mut rng);
        let noisy = perturb_frames(&frames, t, &settings.noise, at_max, &mut rng);
        let options = settings.options(setting);
        let Some(result) = estimate_one(&noisy, t, &options, settings.flows, &fusions, Vec::new())? else { continue };
        let id = format!("{id}_{n:05}");
        let meta = serde_json::json!({"source": "synthetic", "setting": setting, "pose_noise": settings.noise, "pose_noise_at_max": at_max, "refine_options": settings.refine, "sources": result.sources.len()});
        write_sample(out, &id, &frames[t], &depths[t], &result, &meta)?;
        index.samples.push(IndexEntry { id, source: "synthetic".into(), width: w, height: h, slots_used: result.slots.len() });
    }
    Ok(())
}

/// Where the samples of one export come from.
pub enum ExportSource<'a> {
    /// A dataset sequence and the indices (into it) of its targets.
    Sequence { label: &'a str, sequence: &'a Sequence, targets: Vec<usize> },
    Synthetic { count: usize },
}

/// Writes the samples of `sources` and `index.json` into `out`.
pub fn export(out: &Path, sources: &[ExportSource], settings: &ExportSettings) -> Result<usize> {
    std::fs::create_dir_all(out).map_err(|e| Error::file(out, e))?;
    let mut index = Index { slots: SLOTS, samples: Vec::new() };
    for (i, source) in sources.iter().enumerate() {
        let settings = ExportSettings { seed: settings.seed.wrapping_add(i as u64 * 1000), ..*settings };
        match source {
            ExportSource::Sequence { label, sequence, targets } => {
                export_sequence(out, &format!("{label}_{i}"), label, sequence, targets, &settings, &mut index)?
            }
            ExportSource::Synthetic { count } => export_synthetic(out, &format!("synthetic_{i}"), *count, &settings, &mut index)?,
        }
    }
    let path = out.join("index.json");
    std::fs::write(&path, serde_json::to_vec_pretty(&index).map_err(|e| Error::Internal(e.to_string()))?).map_err(|e| Error::file(&path, e))?;
    Ok(index.samples.len())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn pose_noise_parses_and_moves_by_exactly_the_maximum() {
        let noise = PoseNoise::parse("1,0.05").unwrap();
        assert_eq!(noise, PoseNoise { rotation_deg: 1.0, translation_m: 0.05 });
        assert!(PoseNoise::parse("1").is_err() && PoseNoise::parse("x,1").is_err() && PoseNoise::parse("-1,0").is_err());
        let mut rng = ChaCha8Rng::seed_from_u64(1);
        let base = Pose::new(Vector3::new(1.0, 2.0, 3.0), Vector3::new(0.1, 0.2, 0.3));
        let moved = noise.apply(&base, true, &mut rng);
        assert!((crate::camera::rotation_error_deg(&base, &moved) - 1.0).abs() < 1e-9);
        assert!(((base.inverse() * moved).translation.vector.norm() - 0.05).abs() < 1e-12);
    }

    #[test]
    fn at_max_share_picks_targets_and_draws_nothing_when_zero() {
        let flows = crate::flow::builtin::BuiltinFlow::new(crate::flow::builtin::Preset::Fast);
        let settings = |at_max_share| ExportSettings { flows: &flows, noise: PoseNoise::NONE, at_max_share, seed: 0, refine: None, sources_per_side: 1, pose_smoothing: 0 };
        let (mut a, b) = (ChaCha8Rng::seed_from_u64(3), ChaCha8Rng::seed_from_u64(3));
        assert!(!settings(0.0).draw_at_max(&mut a));
        assert_eq!(a, b, "share 0 must leave the random stream of older exports unchanged");
        let draws: Vec<bool> = (0..1000).map(|_| settings(0.5).draw_at_max(&mut a)).collect();
        let share = draws.iter().filter(|&&d| d).count();
        assert!((400..600).contains(&share), "{share} of 1000 at the maximum");
        assert!((0..100).all(|_| settings(1.0).draw_at_max(&mut a)));
    }
}
