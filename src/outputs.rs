//! Writing a window's results to a folder: per target `<name>.depth.npy`,
//! `<name>.conf.npy` (float32, metres / [0, 1]), `<name>.viz.png` (colourised depth) and
//! one `results.json` ([`ResultsWriter`]). Files are written to a staging folder first and
//! moved into place only when all of them were written, so a failure leaves no partial
//! outputs.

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

/// The summary of one target of the window `frames`.
pub fn target_summary(r: &TargetResult, frames: &[Frame], outputs: &OutputOptions) -> TargetSummary {
    let name_of = |i: usize| frames[i].name.clone();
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

/// Writes a window's results into a folder as they come, all or nothing: each target's
/// files go into a staging folder inside it as soon as the target is fused (so that a long
/// window's maps are not all held at once), and only [`ResultsWriter::finish`] writes
/// `results.json` and moves every file into place. Dropped unfinished (an estimate that
/// failed), it removes what it wrote, and the folder too if it made it.
pub struct ResultsWriter<'a> {
    dir: PathBuf,
    staging: PathBuf,
    made_dir: bool,
    finished: bool,
    frames: &'a [Frame],
    outputs: OutputOptions,
    targets: Vec<TargetSummary>,
    /// Staged file names, in the order written.
    files: Vec<String>,
}

impl<'a> ResultsWriter<'a> {
    /// Makes `dir` (if needed) and its staging folder.
    pub fn new(dir: &Path, frames: &'a [Frame], outputs: OutputOptions) -> Result<ResultsWriter<'a>> {
        let made_dir = !dir.exists();
        std::fs::create_dir_all(dir).map_err(|e| Error::file(dir, format!("cannot create the output folder: {e}")))?;
        let staging = dir.join(format!(".flowdepth-staging-{}", std::process::id()));
        let writer = ResultsWriter { dir: dir.into(), staging, made_dir, finished: false, frames, outputs, targets: Vec::new(), files: Vec::new() };
        std::fs::create_dir_all(&writer.staging).map_err(|e| Error::file(&writer.staging, e))?;
        Ok(writer)
    }

    /// Stages one target's depth, confidence, colourised depth (and, with
    /// `dump_proposals`, its slots).
    pub fn add(&mut self, r: &TargetResult) -> Result<()> {
        let t = target_summary(r, self.frames, &self.outputs);
        let viz = encode_png_rgb(&depth_to_rgb(&r.depth, None)).map_err(|e| Error::Internal(format!("viz PNG: {e}")))?;
        self.stage(&t.files.depth, &encode_npy_map(&r.depth))?;
        self.stage(&t.files.confidence, &encode_npy_map(&r.confidence))?;
        self.stage(&t.files.viz, &viz)?;
        for (slot, [depth, conf]) in r.slots.iter().zip(&t.files.slots) {
            self.stage(depth, &encode_npy_map(&slot.depth))?;
            self.stage(conf, &encode_npy_map(&slot.confidence))?;
        }
        self.targets.push(t);
        Ok(())
    }

    /// Writes `results.json` and moves every staged file into the folder.
    pub fn finish(mut self, options: &Options) -> Result<()> {
        let summary = Summary::new(options, std::mem::take(&mut self.targets));
        let json = serde_json::to_vec_pretty(&summary).map_err(|e| Error::Internal(format!("results.json: {e}")))?;
        self.stage("results.json", &json)?;
        for (i, name) in self.files.iter().enumerate() {
            if let Err(e) = std::fs::rename(self.staging.join(name), self.dir.join(name)) {
                for moved in &self.files[..i] {
                    let _ = std::fs::remove_file(self.dir.join(moved));
                }
                return Err(Error::file(self.dir.join(name), e));
            }
        }
        self.finished = true;
        Ok(())
    }

    fn stage(&mut self, name: &str, bytes: &[u8]) -> Result<()> {
        let p = self.staging.join(name);
        std::fs::write(&p, bytes).map_err(|e| Error::file(&p, e))?;
        self.files.push(name.into());
        Ok(())
    }
}

impl Drop for ResultsWriter<'_> {
    fn drop(&mut self) {
        let _ = std::fs::remove_dir_all(&self.staging);
        if self.made_dir && !self.finished {
            // The folder it made holds nothing else (remove_dir leaves one that is not empty).
            let _ = std::fs::remove_dir(&self.dir);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::camera::{Intrinsics, Pose};
    use crate::grid::Grid;

    fn frames() -> Vec<Frame> {
        ["a", "b"]
            .map(|name| Frame {
                name: name.into(),
                image: Grid::filled(4, 3, [0; 3]),
                intrinsics: Intrinsics { fx: 4.0, fy: 4.0, cx: 1.5, cy: 1.0 },
                c2w: Pose::identity(),
            })
            .into()
    }

    fn result(index: usize) -> TargetResult {
        TargetResult {
            index,
            depth: Grid::filled(4, 3, 2.0),
            confidence: Grid::filled(4, 3, 0.5),
            fusion: FusionMode::Classical,
            slots: Vec::new(),
            sources: Vec::new(),
            sigma: 1.0,
            poses_scale: None,
            scale_factor: None,
            scale_sources: Vec::new(),
            timings: Timings::default(),
        }
    }

    fn listing(dir: &Path) -> Vec<String> {
        let mut names: Vec<String> = std::fs::read_dir(dir).unwrap().map(|e| e.unwrap().file_name().to_string_lossy().into_owned()).collect();
        names.sort();
        names
    }

    /// Each target is staged when added; only `finish` moves the files into place, and a
    /// writer dropped before it leaves the folder as it found it.
    #[test]
    fn results_are_staged_as_they_come_and_placed_all_or_nothing() {
        let tmp = tempfile::tempdir().unwrap();
        let (frames, out) = (frames(), tmp.path().join("out"));
        let mut writer = ResultsWriter::new(&out, &frames, OutputOptions::default()).unwrap();
        writer.add(&result(1)).unwrap();
        assert_eq!(listing(&writer.staging), ["b.conf.npy", "b.depth.npy", "b.viz.png"]);
        drop(writer);
        assert!(!out.exists(), "an unfinished writer left the folder it made");
        std::fs::create_dir(&out).unwrap();
        std::fs::write(out.join("mine.txt"), "kept").unwrap();
        let mut writer = ResultsWriter::new(&out, &frames, OutputOptions::default()).unwrap();
        writer.add(&result(0)).unwrap();
        drop(writer);
        assert_eq!(listing(&out), ["mine.txt"]);
        let mut writer = ResultsWriter::new(&out, &frames, OutputOptions::default()).unwrap();
        writer.add(&result(0)).unwrap();
        writer.add(&result(1)).unwrap();
        writer.finish(&Options::default()).unwrap();
        let files = ["a.conf.npy", "a.depth.npy", "a.viz.png", "b.conf.npy", "b.depth.npy", "b.viz.png", "mine.txt", "results.json"];
        assert_eq!(listing(&out), files);
        let summary: serde_json::Value = serde_json::from_slice(&std::fs::read(out.join("results.json")).unwrap()).unwrap();
        let names: Vec<&str> = summary["targets"].as_array().unwrap().iter().map(|t| t["name"].as_str().unwrap()).collect();
        assert_eq!(names, ["a", "b"]);
        assert_eq!(crate::io::npy::read_npy_map(out.join("b.depth.npy")).unwrap().data, [2.0; 12]);
    }
}
