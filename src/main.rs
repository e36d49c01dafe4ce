//! The `flowdepth` command line: a thin front end over the library.

use std::path::{Path, PathBuf};
use std::process::ExitCode;

use clap::{Parser, Subcommand};
use flowdepth::api::ServeArgs;
use flowdepth::api::config::{FlowArgs, FusionArgs, at_least};
use flowdepth::error::Error;
use flowdepth::flow::{FlowEstimator, FlowProvider};
use flowdepth::io::image::{read_image, write_png_rgb};
use flowdepth::io::viz::flow_to_rgb;
use flowdepth::io::write_flow;
use flowdepth::refine::RefineOptions;
use flowdepth::flow::builtin::{BuiltinFlow, Preset};
use flowdepth::flow::supplied::FlowDir;
use flowdepth::fusion::{FusionMode, Fusions};
use flowdepth::outputs::OutputOptions;
use flowdepth::eval::datasets;
use flowdepth::eval::run::Selection;
use flowdepth::eval::fusion_data::{self, ExportSettings, ExportSource, PoseNoise};
use flowdepth::{bench, manifest, outputs, pipeline};
use flowdepth::api::config::parse_enum;
use flowdepth::pipeline::{DEFAULT_POSE_SMOOTHING, DEFAULT_SCALE_SOURCES, ScaleFrom};

#[derive(Parser)]
#[command(name = "flowdepth", version, about = "Dense metric video depth from flow-to-depth proposals")]
struct Cli {
    /// Worker threads for the per-pixel stages (default: all cores).
    #[arg(long, global = true, env = "FLOWDEPTH_THREADS", value_parser = at_least(1usize))]
    threads: Option<usize>,
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Estimate depth for the targets of a window manifest and write the results.
    Estimate {
        /// The window manifest (JSON; see schemas/window.schema.json).
        #[arg(long, env = "FLOWDEPTH_WINDOW")]
        window: PathBuf,
        /// Output folder (created; existing files of the same names are replaced).
        #[arg(long, env = "FLOWDEPTH_OUT")]
        out: PathBuf,
        /// Folder of client-supplied flows, `<target>_<source>.flo`, `.npy` or `.png`
        /// (KITTI); without it the flow backend runs.
        #[arg(long, env = "FLOWDEPTH_FLOW_DIR")]
        flow_dir: Option<PathBuf>,
        #[command(flatten)]
        flow: FlowArgs,
        #[command(flatten)]
        fusion: FusionArgs,
        /// Also write each target's fusion input: `<name>.slot<k>.depth.npy` / `.conf.npy`.
        #[arg(long, env = "FLOWDEPTH_DUMP_PROPOSALS")]
        dump_proposals: bool,
    },
    /// Optical flow from image A (target) to image B (source).
    Flow {
        a: PathBuf,
        b: PathBuf,
        /// Output flow file: .flo, .npy (float32 H x W x 2) or .png (KITTI 16-bit).
        #[arg(long)]
        out: PathBuf,
        /// Also write a Middlebury colour-wheel picture of the flow here (PNG).
        #[arg(long)]
        viz: Option<PathBuf>,
        #[command(flatten)]
        flow: FlowArgs,
    },
    /// Write training samples for the fusion network (training/train_fusion.py): the
    /// pipeline's proposal slots with the RGB target and ground-truth depth.
    ExportFusionData {
        /// Output folder.
        #[arg(long)]
        out: PathBuf,
        /// What to export, repeatable: `seven_scenes:ROOT:A..B[:STEP]`,
        /// `icl_nuim:ROOT:A..B[:STEP]` (ROOT holds image/, depth/ and the .log trajectory)
        /// or `synthetic:COUNT`.
        #[arg(long = "source", required = true)]
        sources: Vec<String>,
        /// Random pose noise of the source frames, `DEG,M` (up to DEG degrees, M metres).
        #[arg(long, default_value = "1,0.05", value_parser = PoseNoise::parse)]
        pose_noise: PoseNoise,
        /// The share of targets (0 to 1) whose sources are moved by exactly the maximum
        /// noise, as the benches do; the others by magnitudes uniform up to it.
        #[arg(long, default_value_t = 0.0, value_parser = parse_share)]
        pose_noise_at_max: f64,
        /// Refine with a Gaussian prior on the rotation change of this standard deviation,
        /// degrees (default: no prior).
        #[arg(long)]
        rotation_prior_deg: Option<f64>,
        /// Keep each flow proposal at its own scale (refine_options.align_scales false).
        #[arg(long)]
        no_align_scales: bool,
        /// Sources per side (the pipeline option `sources_per_side`).
        #[arg(long, default_value_t = 1)]
        sources_per_side: usize,
        /// Half-width in frames of the camera poses' temporal smoothing (the pipeline
        /// option `pose_smoothing`; 0: the poses as given).
        #[arg(long, default_value_t = DEFAULT_POSE_SMOOTHING)]
        pose_smoothing: usize,
        #[arg(long, default_value_t = 0)]
        seed: u64,
        #[command(flatten)]
        flow: FlowArgs,
    },
    /// Serve the REST and gRPC API (see README "Service").
    Serve(ServeArgs),
    /// Evaluate on a dataset (metrics, per-frame rows, report; `eval merge` combines shards):
    /// see README "Batch evaluation".
    Eval(flowdepth::eval::cli::EvalCli),
    /// Benchmarks that print a table.
    Bench {
        #[command(subcommand)]
        which: BenchCommand,
    },
}

#[derive(Subcommand)]
enum BenchCommand {
    /// The flow-to-depth layer and one pose refinement at 376 x 1241.
    Geometry {
        /// Repetitions per stage (the table reports the median).
        #[arg(long, value_parser = at_least(1usize), default_value_t = 25)]
        runs: usize,
    },
    /// The built-in flow presets against OpenCV DIS on real pairs (EPE, Fl-all, time).
    Flow {
        /// The shared data folder.
        #[arg(long, env = "FLOWDEPTH_DATA", default_value = "../shared/data")]
        data: PathBuf,
        /// Timed runs per method (the table reports the median).
        #[arg(long, value_parser = at_least(1usize), default_value_t = 10)]
        runs: usize,
    },
    /// Flow-to-depth proposals from the built-in flow on real stereo pairs, KITTI pose
    /// refinement and 7-Scenes pairs (against OpenCV DIS MEDIUM).
    Depth {
        /// The shared data folder.
        #[arg(long, env = "FLOWDEPTH_DATA", default_value = "../shared/data")]
        data: PathBuf,
        /// fast, medium or accurate.
        #[arg(long, default_value = "medium")]
        preset: Preset,
    },
    /// Pose refinement with and without the rotation prior on 7-Scenes from perturbed
    /// poses: median proposal errors on frames 0-199 (where the prior's weight was chosen)
    /// and 200-299.
    Refine {
        /// The shared data folder.
        #[arg(long, env = "FLOWDEPTH_DATA", default_value = "../shared/data")]
        data: PathBuf,
        /// Pose noise on every source, exactly `DEG,M`.
        #[arg(long, default_value = "1,0.05", value_parser = PoseNoise::parse)]
        pose_noise: PoseNoise,
    },
    /// The fusion ablation on the held-out 7-Scenes and ICL-NUIM frames.
    Fusion {
        /// The shared data folder.
        #[arg(long, env = "FLOWDEPTH_DATA", default_value = "../shared/data")]
        data: PathBuf,
        /// Every STEP-th frame is a target.
        #[arg(long, value_parser = at_least(1usize), default_value_t = 2)]
        step: usize,
        /// Sources per side (the pipeline option `sources_per_side`).
        #[arg(long, default_value_t = 1)]
        sources_per_side: usize,
        /// Half-width in frames of the camera poses' temporal smoothing (the pipeline
        /// option `pose_smoothing`; 0: the poses as given).
        #[arg(long, default_value_t = DEFAULT_POSE_SMOOTHING)]
        pose_smoothing: usize,
        /// Further frames that measure the poses' scale under `--scale-from poses` or
        /// `combined` (the pipeline option `scale_sources`).
        #[arg(long, default_value_t = DEFAULT_SCALE_SOURCES)]
        scale_sources: usize,
        /// Where the fused depth's metric scale comes from (the pipeline option
        /// `scale_from`): fusion, poses or combined.
        #[arg(long, default_value = "fusion", value_parser = parse_enum::<ScaleFrom>)]
        scale_from: ScaleFrom,
        /// Which frames: the held-out ones, or the validation frames of the training range
        /// (for choosing between models and settings without looking at the held-out ones).
        #[arg(long, value_enum, default_value_t = bench::fusion::Split::Heldout)]
        split: bench::fusion::Split,
        /// Built-in flow preset: fast, medium (the one the shipped model was trained on) or
        /// accurate.
        #[arg(long, default_value = "medium")]
        preset: Preset,
        /// Also print the network + refinement row target by target, with each image's
        /// median scale and the median of its pixels' gt / pred.
        #[arg(long)]
        per_target: bool,
        #[command(flatten)]
        fusion: FusionArgs,
    },
    /// Drive a running (or started) `flowdepth serve` over REST and gRPC with concurrent
    /// clients for a fixed time: throughput, latency percentiles, errors, peak RSS.
    Load(bench::load::LoadArgs),
    /// End-to-end latency of one target with 2 sources at 376x1241 and 640x480.
    Pipeline {
        #[arg(long, value_parser = at_least(1usize), default_value_t = 15)]
        runs: usize,
        #[command(flatten)]
        fusion: FusionArgs,
    },
}

fn main() -> ExitCode {
    let cli = Cli::parse();
    let threads = cli.threads.unwrap_or_else(|| std::thread::available_parallelism().map_or(2, |n| n.get()));
    if let Err(e) = rayon::ThreadPoolBuilder::new().num_threads(threads).build_global() {
        eprintln!("flowdepth: cannot start {threads} threads: {e}");
        return ExitCode::FAILURE;
    }
    let result = match cli.command {
        Command::Estimate { window, out, flow_dir, flow, fusion, dump_proposals } => {
            fusion.fusions(threads, flow.onnxruntime_lib.as_deref()).and_then(|fusions| {
                let outputs = OutputOptions { dump_proposals };
                match flow_dir {
                    Some(dir) => estimate(&window, &out, &FlowDir { dir }, &fusions, fusion.fusion, &outputs),
                    None => flow.estimator(threads).and_then(|e| estimate(&window, &out, &e, &fusions, fusion.fusion, &outputs)),
                }
            })
        }
        Command::Flow { a, b, out, viz, flow: args } => {
            args.estimator(threads).and_then(|e| flow(&a, &b, &out, viz.as_deref(), &e))
        }
        Command::ExportFusionData { out, sources, pose_noise, pose_noise_at_max, rotation_prior_deg, no_align_scales, sources_per_side, pose_smoothing, seed, flow } => {
            let refine = RefineOptions { rotation_prior_deg, align_scales: !no_align_scales, ..RefineOptions::default() };
            refine.validate().and_then(|()| flow.estimator(threads)).and_then(|flows| {
                let settings = ExportSettings { flows: &flows, noise: pose_noise, at_max_share: pose_noise_at_max, seed, refine: Some(refine), sources_per_side, pose_smoothing };
                export_fusion_data(&out, &sources, &settings)
            })
        }
        Command::Serve(args) => flowdepth::api::serve(args, threads),
        Command::Eval(cli) => flowdepth::eval::cli::main(&cli, threads),
        Command::Bench { which: BenchCommand::Load(args) } => bench::load::run(&args),
        Command::Bench { which: BenchCommand::Geometry { runs } } => {
            bench::geometry::run(threads, runs).map(|report| print!("{report}"))
        }
        Command::Bench { which: BenchCommand::Flow { data, runs } } => bench::flow::run(&data, threads, runs).map(|_| ()),
        Command::Bench { which: BenchCommand::Fusion { data, step, sources_per_side, pose_smoothing, scale_sources, scale_from, split, preset, per_target, fusion } } => fusion.fusions(threads, None).and_then(|f| {
            let settings = bench::fusion::Settings { step: step.max(1), sources_per_side, pose_smoothing, scale_sources, scale_from, split, preset, per_target };
            bench::fusion::run(&data, f.network(), &settings).map(|report| print!("{report}"))
        }),
        Command::Bench { which: BenchCommand::Pipeline { runs, fusion } } => fusion.fusions(threads, None).and_then(|f| {
            bench::pipeline::run(&BuiltinFlow::new(Preset::Medium), &f, runs.max(1)).map(|report| print!("{report}"))
        }),
        Command::Bench { which: BenchCommand::Refine { data, pose_noise } } => {
            bench::refine::run(&data, &BuiltinFlow::new(Preset::Medium), pose_noise).map(|report| print!("{report}"))
        }
        Command::Bench { which: BenchCommand::Depth { data, preset } } => {
            bench::depth::run(&data, &BuiltinFlow::new(preset), threads).map(|report| print!("{report}"))
        }
    };
    match result {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("flowdepth: {e}");
            // 2: the input was wrong; 1: flowdepth failed.
            ExitCode::from(if matches!(e, Error::Internal(_)) { 1 } else { 2 })
        }
    }
}

fn estimate(
    window_path: &Path,
    out: &Path,
    flows: &dyn FlowProvider,
    fusions: &Fusions,
    fusion: Option<FusionMode>,
    outputs: &OutputOptions,
) -> flowdepth::Result<()> {
    let mut window = manifest::load_window(window_path)?;
    window.options.fusion = fusion.or(window.options.fusion);
    let in_manifest = |e: Error| match e {
        Error::InvalidInput { field, message } if !field.starts_with("flow[") => Error::file(window_path, format!("{field}: {message}")),
        other => other,
    };
    let request = pipeline::Request { frames: &window.frames, targets: window.targets.as_deref(), options: &window.options, external: &window.external, stop: Default::default() };
    // Each target's files are staged as soon as it is fused, and its maps go.
    let mut writer = outputs::ResultsWriter::new(out, &window.frames, *outputs)?;
    pipeline::estimate_each(&request, flows, fusions, |r| writer.add(&r)).map_err(in_manifest)?;
    writer.finish(&window.options)
}

fn flow(a: &Path, b: &Path, out: &Path, viz: Option<&Path>, estimator: &dyn FlowEstimator) -> flowdepth::Result<()> {
    let (target, source) = (read_image(a)?, read_image(b)?);
    let field = estimator.estimate(&target, &source, None)?;
    write_flow(out, &field)?;
    viz.map_or(Ok(()), |path| write_png_rgb(path, &flow_to_rgb(&field, None)))
}

/// A share in 0..=1 (`--pose-noise-at-max`).
fn parse_share(s: &str) -> Result<f64, String> {
    s.trim().parse::<f64>().ok().filter(|v| (0.0..=1.0).contains(v)).ok_or_else(|| format!("{s:?} is not a number from 0 to 1"))
}

fn export_fusion_data(out: &Path, specs: &[String], settings: &ExportSettings) -> flowdepth::Result<()> {
    let bad = |spec: &str, why: &str| Error::invalid("--source", format!("{spec:?}: {why}"));
    let range = |spec: &str, r: &str| match Selection::parse_frames(r) {
        Ok(Selection::Frames { start, end }) => Ok(start..end),
        Ok(_) => Err(bad(spec, "expected a frame range")),
        Err(why) => Err(bad(spec, &why)),
    };
    let mut sequences = Vec::new();
    let mut synthetic = Vec::new();
    for spec in specs {
        let parts: Vec<&str> = spec.split(':').collect();
        match parts.as_slice() {
            ["synthetic", n] => synthetic.push(n.parse::<usize>().map_err(|_| bad(spec, "expected synthetic:COUNT"))?),
            [kind @ ("seven_scenes" | "icl_nuim"), root, frames, rest @ ..] => {
                let step = match rest {
                    [] => 1,
                    [s] => s.parse::<usize>().ok().filter(|s| *s > 0).ok_or_else(|| bad(spec, "STEP must be >= 1"))?,
                    _ => return Err(bad(spec, "too many fields")),
                };
                let (root, frames) = (Path::new(root), range(spec, frames)?);
                let sequence = if *kind == "seven_scenes" {
                    datasets::seven_scenes::load(root, frames.clone())?
                } else {
                    datasets::icl_nuim::load(root, &datasets::icl_nuim::find_trajectory(root)?, frames.clone())?
                };
                let targets: Vec<usize> = (0..sequence.frames.len()).step_by(step).collect();
                sequences.push((kind.to_string(), sequence, targets));
            }
            _ => return Err(bad(spec, "expected seven_scenes:ROOT:A..B[:STEP], icl_nuim:ROOT:A..B[:STEP] or synthetic:COUNT")),
        }
    }
    let mut sources: Vec<ExportSource> = sequences
        .iter()
        .map(|(label, sequence, targets)| ExportSource::Sequence { label, sequence, targets: targets.clone() })
        .collect();
    sources.extend(synthetic.into_iter().map(|count| ExportSource::Synthetic { count }));
    let n = fusion_data::export(out, &sources, settings)?;
    println!("wrote {n} samples to {}", out.display());
    Ok(())
}
