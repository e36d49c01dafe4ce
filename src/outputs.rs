//! Writing a window's results to a folder: per target `<name>.depth.npy`,
//! `<name>.conf.npy` (float32, metres / [0, 1]), `<name>.viz.png` (colourised depth) and
//! one `results.json`. Files are written to a staging folder first and moved into place
//! only when all of them were written, so a failure leaves no partial outputs.

use std::path::{Path, PathBuf};

use serde::Serialize;

use crate::camera::pose_to_rows;
use crate::error::{Error, Result};
use crate::io::{image::encode_png_rgb, npy::encode_npy_map, viz::depth_to_rgb};
use crate::fusion::FusionMode;
use crate::pipeline::{Direction, Frame, Options, TargetResult, Timings};

/// What to write besides depth, confidence and the picture.
#[derive(Debug, Clone, Copy, Default)]
pub struct OutputOptions {
    /// Each target's fusion input: `<name>.slot<k>.depth.npy` and `.conf.npy`.
    pub dump_proposals: bool,
}

/// `results.json`.
#[derive(Debug, Serialize)]
pub struct Summary<'a> {
    pub flowdepth_version: &'static str,
    pub options: &'a Options,
    pub min_baseline_m: f64,
    pub targets: Vec<TargetSummary>,
}

#[derive(Debug, Serialize)]
pub struct TargetSummary {
    pub name: String,
    pub index: usize,
    pub width: usize,
    pub height: usize,
    pub sigma: f64,
    pub fusion: FusionMode,
    /// Fraction of pixels with depth after fusion.
    pub coverage: f64,
    /// The factor the fused depth was multiplied by to take the poses' scale
    /// (`options.scale_from`: poses or combined); null when the fusion's own scale stands.
    pub scale_factor: Option<f64>,
    /// The further frames whose proposals fitted the poses' scale (`scale_from` poses or
    /// combined with `scale_sources` > 0; none otherwise).
    pub scale_sources: Vec<String>,
    pub files: TargetFiles,
    pub sources: Vec<SourceSummary>,
    pub timings: Timings,
}

#[derive(Debug, Serialize)]
pub struct TargetFiles {
    pub depth: String,
    pub confidence: String,
    pub viz: String,
    /// The fusion input slots (with --dump-proposals): (depth, confidence) file names.
    #[serde(skip_serializing_if = "Vec::is_empty")]
    pub slots: Vec<[String; 2]>,
}

#[derive(Debug, Serialize)]
pub struct SourceSummary {
    pub name: String,
    pub index: usize,
    pub direction: Direction,
    pub baseline_m: f64,
    pub t_ts_initial: [[f64; 4]; 4],
    pub t_ts_used: [[f64; 4]; 4],
    pub refinement: Option<RefinementSummary>,
    /// Fraction of target pixels where this source's proposal is valid.
    pub valid_fraction: f64,
}

#[derive(Debug, Serialize)]
pub struct RefinementSummary {
    /// Mean confidence over the sampled pixels before and after refinement.
    pub objective_before: f64,
    pub objective_after: f64,
    pub iterations: u64,
    pub evaluations: u64,
    pub rounds: usize,
    pub sampled_pixels: usize,
    /// How far the refinement moved the pose.
    pub rotation_change_deg: f64,
    pub translation_direction_change_deg: f64,
    /// |t| used / |t| initial: the factor that brought the target's proposals to one
    /// scale (`refine_options.align_scales`), 1 when not aligned.
    pub translation_scale: f64,
}

impl<'a> Summary<'a> {
    pub fn new(options: &'a Options, targets: Vec<TargetSummary>) -> Summary<'a> {
        Summary { flowdepth_version: env!("CARGO_PKG_VERSION"), options, min_baseline_m: options.threshold_m(), targets }
    }
}

/// The JSON summary of a window's results.
pub fn summarize<'a>(frames: &[Frame], results: &[TargetResult], options: &'a Options, outputs: &OutputOptions) -> Summary<'a> {
    Summary::new(options, results.iter().map(|r| target_summary(r, |i| frames[i].name.clone(), outputs)).collect())
}

/// The summary of one target; `name_of` gives a window frame's name by index.
pub fn target_summary(r: &TargetResult, name_of: impl Fn(usize) -> String, outputs: &OutputOptions) -> TargetSummary {
    let name = name_of(r.index);
    let covered = r.depth.data.iter().filter(|&&d| d > 0.0).count();
    TargetSummary {
        files: TargetFiles {
            depth: format!("{name}.depth.npy"),
            confidence: format!("{name}.conf.npy"),
            viz: format!("{name}.viz.png"),
            slots: if outputs.dump_proposals {
                (0..r.slots.len()).map(|k| [format!("{name}.slot{k}.depth.npy"), format!("{name}.slot{k}.conf.npy")]).collect()
            } else {
                Vec::new()
            },
        },
        name,
        index: r.index,
        width: r.depth.width,
        height: r.depth.height,
        sigma: r.sigma,
        fusion: r.fusion,
        coverage: covered as f64 / r.depth.len().max(1) as f64,
        scale_factor: r.scale_factor,
        scale_sources: r.scale_sources.iter().map(|&i| name_of(i)).collect(),
        sources: r
            .sources
            .iter()
            .map(|s| SourceSummary {
                name: name_of(s.index),
                index: s.index,
                direction: s.direction,
                baseline_m: s.baseline_m,
                t_ts_initial: pose_to_rows(&s.t_ts_initial),
                t_ts_used: pose_to_rows(&s.t_ts),
                refinement: s.refinement.map(|f| RefinementSummary {
                    objective_before: f.objective_before,
                    objective_after: f.objective_after,
                    iterations: f.iterations,
                    evaluations: f.evaluations,
                    rounds: f.rounds,
                    sampled_pixels: f.sampled_pixels,
                    rotation_change_deg: crate::camera::rotation_error_deg(&s.t_ts_initial, &s.t_ts),
                    translation_direction_change_deg: crate::camera::translation_direction_error_deg(&s.t_ts_initial, &s.t_ts),
                    translation_scale: s.t_ts.translation.vector.norm() / s.t_ts_initial.translation.vector.norm(),
                }),
                valid_fraction: s.valid_fraction,
            })
            .collect(),
        timings: r.timings,
    }
}

/// Writes every output file of `results` into `dir` (created if needed), all or nothing.
pub fn write_results(dir: &Path, frames: &[Frame], results: &[TargetResult], options: &Options, outputs: &OutputOptions) -> Result<()> {
    let summary = summarize(frames, results, options, outputs);
    let mut files: Vec<(String, Vec<u8>)> = Vec::new();
    for (r, t) in results.iter().zip(&summary.targets) {
        files.push((t.files.depth.clone(), encode_npy_map(&r.depth)));
        files.push((t.files.confidence.clone(), encode_npy_map(&r.confidence)));
        let viz = encode_png_rgb(&depth_to_rgb(&r.depth, None)).map_err(|e| Error::Internal(format!("viz PNG: {e}")))?;
        files.push((t.files.viz.clone(), viz));
        for (slot, [depth, conf]) in r.slots.iter().zip(&t.files.slots) {
            files.push((depth.clone(), encode_npy_map(&slot.depth)));
            files.push((conf.clone(), encode_npy_map(&slot.confidence)));
        }
    }
    let json = serde_json::to_vec_pretty(&summary).map_err(|e| Error::Internal(format!("results.json: {e}")))?;
    files.push(("results.json".into(), json));
    write_all_or_nothing(dir, &files)
}

/// Writes `files` into a staging folder inside `dir`, then renames each into `dir`.
fn write_all_or_nothing(dir: &Path, files: &[(String, Vec<u8>)]) -> Result<()> {
    std::fs::create_dir_all(dir).map_err(|e| Error::file(dir, format!("cannot create the output folder: {e}")))?;
    let staging: PathBuf = dir.join(format!(".flowdepth-staging-{}", std::process::id()));
    let result = (|| {
        std::fs::create_dir_all(&staging).map_err(|e| Error::file(&staging, e))?;
        for (name, bytes) in files {
            let p = staging.join(name);
            std::fs::write(&p, bytes).map_err(|e| Error::file(&p, e))?;
        }
        for (i, (name, _)) in files.iter().enumerate() {
            if let Err(e) = std::fs::rename(staging.join(name), dir.join(name)) {
                for (moved, _) in &files[..i] {
                    let _ = std::fs::remove_file(dir.join(moved));
                }
                return Err(Error::file(dir.join(name), e));
            }
        }
        Ok(())
    })();
    let _ = std::fs::remove_dir_all(&staging);
    result
}
