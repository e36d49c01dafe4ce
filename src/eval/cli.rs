//! The flags of `flowdepth eval` and `flowdepth eval merge` (the flow and fusion flags are
//! the CLI's shared ones), and what the two commands print.

use std::path::PathBuf;

use clap::{Args, Subcommand};

use super::fusion_data::PoseNoise;
use super::metrics::Crop;
use super::progress::ProgressMode;
use super::run::{EvalConfig, Format, Selection, Shard, parse_crop, run};
use crate::api::config::{FlowArgs, FlowBackend, FusionArgs, parse_enum};
use crate::error::{Error, Result};
use crate::flow::FlowProvider;
use crate::fusion::{FusionMode, Fusions};
use crate::pipeline::{DEFAULT_POSE_SMOOTHING, DEFAULT_SCALE_SOURCES, Options, ScaleFrom};
use crate::refine::RefineOptions;

/// `flowdepth eval [merge]`: everything the CLI's `Eval` variant holds.
#[derive(Args, Debug, Clone)]
#[command(args_conflicts_with_subcommands = true, subcommand_negates_reqs = true)]
pub struct EvalCli {
    #[command(subcommand)]
    pub command: Option<EvalCommand>,
    #[command(flatten)]
    pub args: EvalArgs,
    #[command(flatten)]
    pub flow: FlowArgs,
    #[command(flatten)]
    pub fusion: FusionArgs,
}

/// Runs `flowdepth eval` or `flowdepth eval merge`.
pub fn main(cli: &EvalCli, threads: usize) -> Result<()> {
    if let Some(EvalCommand::Merge(args)) = &cli.command {
        return merge_command(args);
    }
    let fusions = cli.fusion.fusions(threads, cli.flow.onnxruntime_lib.as_deref())?;
    let estimator = cli.flow.estimator(threads)?;
    let flow_name = match cli.flow.backend {
        FlowBackend::Builtin => format!("builtin:{}", cli.flow.flow_preset.name()),
        FlowBackend::Onnx => format!("onnx:{}", cli.flow.flow_model.as_deref().map(|p| p.display().to_string()).unwrap_or_default()),
    };
    run_command(&cli.args, flow_name, &estimator, &fusions, cli.fusion.fusion)
}

/// The flags of an evaluation run.
#[derive(Args, Debug, Clone)]
pub struct EvalArgs {
    /// Dataset layout: seven_scenes, icl_nuim (Redwood/Open3D .log), kitti_raw, tum, scannet
    /// or deepvideomvs.
    #[arg(long, env = "FLOWDEPTH_EVAL_FORMAT", value_parser = Format::parse, required = true)]
    pub format: Option<Format>,
    /// The sequence folder (kitti_raw: the drive folder, or with a split of
    /// `<date>/<drive> <frame> l` lines the raw root).
    #[arg(long, env = "FLOWDEPTH_EVAL_ROOT", required = true)]
    pub root: Option<PathBuf>,
    /// Target frames by number: A..B (B excluded), A..=B or A-B (B included); default all.
    #[arg(long, env = "FLOWDEPTH_EVAL_FRAMES", value_parser = Selection::parse_frames, conflicts_with = "split")]
    pub frames: Option<Selection>,
    /// A split file: one target per line, a frame name or number (kitti_raw also takes
    /// the Eigen split's `<date>/<drive> <frame> l` lines); `#` starts a comment.
    #[arg(long, env = "FLOWDEPTH_EVAL_SPLIT")]
    pub split: Option<PathBuf>,
    /// Output folder (created; files of the same names are replaced).
    #[arg(long, env = "FLOWDEPTH_EVAL_OUT", required = true)]
    pub out: Option<PathBuf>,
    /// Evaluate only the i-th of n contiguous shares of the targets (0 <= i < n); merge the
    /// shard outputs with `flowdepth eval merge`.
    #[arg(long, env = "FLOWDEPTH_EVAL_SHARD", value_parser = Shard::parse)]
    pub shard: Option<Shard>,
    /// Every STEP-th selected frame is a target.
    #[arg(long, env = "FLOWDEPTH_EVAL_STEP", default_value_t = 1)]
    pub step: usize,
    /// Source frames are searched this many frames either side of a target.
    #[arg(long, env = "FLOWDEPTH_EVAL_CONTEXT", default_value_t = 30)]
    pub context: usize,
    /// Random noise on the source poses, `DEG,M` (up to DEG degrees and M metres; seeded
    /// per target).
    #[arg(long, env = "FLOWDEPTH_EVAL_POSE_NOISE", default_value = "0,0", value_parser = PoseNoise::parse)]
    pub pose_noise: PoseNoise,
    /// Seed of the pose noise.
    #[arg(long, env = "FLOWDEPTH_EVAL_SEED", default_value_t = 0)]
    pub seed: u64,
    /// Source-selection threshold T, metres (default: the dataset's scene, indoor 0.12 m,
    /// outdoor 0.8 m).
    #[arg(long, env = "FLOWDEPTH_EVAL_MIN_BASELINE")]
    pub min_baseline: Option<f64>,
    /// Confidence scale in pixels (default 20 * width / 1242).
    #[arg(long, env = "FLOWDEPTH_EVAL_SIGMA")]
    pub sigma: Option<f64>,
    /// Skip pose refinement.
    #[arg(long, env = "FLOWDEPTH_EVAL_NO_REFINE")]
    pub no_refine: bool,
    /// Refine with a Gaussian prior on the rotation change of this standard deviation,
    /// degrees (the initial rotations' known accuracy; default: no prior).
    #[arg(long, env = "FLOWDEPTH_EVAL_ROTATION_PRIOR_DEG")]
    pub rotation_prior_deg: Option<f64>,
    /// Keep each flow proposal at its own scale (refine_options.align_scales false; see
    /// README "One scale for a target's proposals").
    #[arg(long, env = "FLOWDEPTH_EVAL_NO_ALIGN_SCALES")]
    pub no_align_scales: bool,
    /// Sources per side: 1 (the paper) or 2 (the second beyond 2 T; widen --context to
    /// reach it).
    #[arg(long, env = "FLOWDEPTH_EVAL_SOURCES_PER_SIDE", default_value_t = 1)]
    pub sources_per_side: usize,
    /// Half-width in frames of the camera poses' temporal smoothing (0: the poses as
    /// given; README "Smoothed camera poses"), over the target's --context.
    #[arg(long, env = "FLOWDEPTH_EVAL_POSE_SMOOTHING", default_value_t = DEFAULT_POSE_SMOOTHING)]
    pub pose_smoothing: usize,
    /// Where the fused depth's metric scale comes from: `fusion` (its own), `poses` (the
    /// poses' translations, fitted with --scale-sources further frames) or `combined`
    /// (README "Metric scale from the poses").
    #[arg(long, env = "FLOWDEPTH_EVAL_SCALE_FROM", default_value = "fusion", value_parser = parse_enum::<ScaleFrom>)]
    pub scale_from: ScaleFrom,
    /// Further frames of the target's --context that measure the poses' scale under
    /// --scale-from poses or combined.
    #[arg(long, env = "FLOWDEPTH_EVAL_SCALE_SOURCES", default_value_t = DEFAULT_SCALE_SOURCES)]
    pub scale_sources: usize,
    /// Ground truth at or beyond this is not evaluated, metres (default: KITTI 80, indoor 10).
    #[arg(long, env = "FLOWDEPTH_EVAL_MAX_DEPTH")]
    pub max_depth: Option<f64>,
    /// Crop: none, garg or eigen (default: garg for KITTI, none indoors).
    #[arg(long, env = "FLOWDEPTH_EVAL_CROP", value_parser = parse_crop)]
    pub crop: Option<Crop>,
    /// KITTI raw camera: 2 (left colour) or 3 (right colour).
    #[arg(long, env = "FLOWDEPTH_EVAL_CAMERA", default_value_t = 2)]
    pub camera: usize,
    /// KITTI depth benchmark root (`data_depth_annotated`) with the `proj_depth` ground truth.
    #[arg(long, env = "FLOWDEPTH_EVAL_DEPTH_ROOT")]
    pub depth_root: Option<PathBuf>,
    /// Progress display: auto (a bar on a terminal, plain lines otherwise), bar, plain, none.
    #[arg(long, env = "FLOWDEPTH_EVAL_PROGRESS", default_value = "auto", value_parser = ProgressMode::parse)]
    pub progress: ProgressMode,
}

/// `flowdepth eval <subcommand>`.
#[derive(Subcommand, Debug, Clone)]
pub enum EvalCommand {
    /// Combine shard outputs into one report: metrics recomputed from the per-frame rows.
    Merge(MergeArgs),
}

#[derive(Args, Debug, Clone)]
pub struct MergeArgs {
    /// Output folders of `flowdepth eval` (a folder without metrics.json stands for its
    /// sub-folders that have one).
    #[arg(required = true)]
    pub dirs: Vec<PathBuf>,
    /// Output folder of the merged report.
    #[arg(long)]
    pub out: PathBuf,
}

impl EvalArgs {
    /// The evaluation these flags ask for, with the flow's name and the requested fusion.
    pub fn config(&self, flow: String, fusion: Option<FusionMode>) -> Result<EvalConfig> {
        let missing = |flag: &str| Error::invalid(flag, "is required");
        let selection = match (&self.frames, &self.split) {
            (Some(f), None) => f.clone(),
            (None, Some(path)) => Selection::Split { path: path.clone() },
            (None, None) => Selection::All,
            (Some(_), Some(_)) => return Err(Error::invalid("--frames", "give --frames or --split, not both")),
        };
        let refine_options = RefineOptions { rotation_prior_deg: self.rotation_prior_deg, align_scales: !self.no_align_scales, ..RefineOptions::default() };
        let options = Options {
            min_baseline_m: self.min_baseline,
            sources_per_side: self.sources_per_side,
            pose_smoothing: self.pose_smoothing,
            sigma: self.sigma,
            refine: !self.no_refine,
            refine_options,
            fusion,
            scale_from: self.scale_from,
            scale_sources: self.scale_sources,
            ..Options::default()
        };
        options.validate()?;
        Ok(EvalConfig {
            format: self.format.ok_or_else(|| missing("--format"))?,
            root: self.root.clone().ok_or_else(|| missing("--root"))?,
            selection,
            step: self.step,
            shard: self.shard,
            context: self.context,
            camera: self.camera,
            depth_root: self.depth_root.clone(),
            pose_noise: self.pose_noise,
            seed: self.seed,
            options,
            max_depth: self.max_depth,
            crop: self.crop,
            flow,
            out: self.out.clone().ok_or_else(|| missing("--out"))?,
            progress: self.progress,
        })
    }
}

fn summary_line(metrics_json: &std::path::Path) -> String {
    let v: Option<serde_json::Value> = std::fs::read(metrics_json).ok().and_then(|b| serde_json::from_slice(&b).ok());
    let get = |v: &serde_json::Value, path: &[&str]| path.iter().try_fold(v, |v, k| v.get(k)).and_then(|x| x.as_f64());
    match v {
        Some(v) => match (get(&v, &["metrics", "metric", "abs_rel"]), get(&v, &["metrics", "median_scaled", "abs_rel"]), get(&v, &["frames", "ok"])) {
            (Some(a), Some(b), Some(n)) => format!("abs_rel {a:.4} metric, {b:.4} median-scaled over {n} frames"),
            _ => "no frame evaluated".into(),
        },
        None => String::new(),
    }
}

/// Runs `flowdepth eval` and prints where the outputs are; an error if any frame failed
/// (after all outputs are written).
pub fn run_command(args: &EvalArgs, flow_name: String, flows: &dyn FlowProvider, fusions: &Fusions, fusion: Option<FusionMode>) -> Result<()> {
    let config = args.config(flow_name, fusion)?;
    let outcome = run(&config, flows, fusions)?;
    println!("wrote {} ({})", outcome.metrics_json.display(), summary_line(&outcome.metrics_json));
    if outcome.failed > 0 {
        return Err(Error::Internal(format!("{} of {} frames failed: see {}", outcome.failed, outcome.rows, config.out.join("per_frame.csv").display())));
    }
    Ok(())
}

/// Runs `flowdepth eval merge`.
pub fn merge_command(args: &MergeArgs) -> Result<()> {
    let path = super::merge::merge(&args.dirs, &args.out)?;
    println!("wrote {} ({})", path.display(), summary_line(&path));
    Ok(())
}
