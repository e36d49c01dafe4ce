//! The `flowdepth` command line: a thin front end over the library.

use std::path::{Path, PathBuf};
use std::process::ExitCode;

use clap::{Args, Parser, Subcommand, ValueEnum};
use flowdepth::error::Error;
use flowdepth::flow::{FlowEstimator, FlowProvider};
use flowdepth::io::image::{read_image, write_png_rgb};
use flowdepth::io::viz::flow_to_rgb;
use flowdepth::io::write_flow;
use flowdepth::flow::builtin::{BuiltinFlow, Preset};
use flowdepth::flow::onnx::{OnnxFlow, OnnxFlowOptions};
use flowdepth::flow::supplied::FlowDir;
use flowdepth::fusion::FusionMode;
use flowdepth::{bench, manifest, outputs, pipeline};

#[derive(Parser)]
#[command(name = "flowdepth", version, about = "Dense metric video depth from flow-to-depth proposals")]
struct Cli {
    /// Worker threads for the per-pixel stages (default: all cores).
    #[arg(long, global = true, env = "FLOWDEPTH_THREADS")]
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
        /// How the proposals are fused: `none` keeps the most confident proposal per pixel.
        #[arg(long, env = "FLOWDEPTH_FUSION", default_value = "none", value_parser = parse_enum::<FusionMode>)]
        fusion: FusionMode,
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
    /// Benchmarks that print a table.
    Bench {
        #[command(subcommand)]
        which: BenchCommand,
    },
}

/// Which optical flow runs, and how.
#[derive(Args)]
struct FlowArgs {
    /// Flow backend: `builtin` (pure-Rust DIS) or `onnx` (the model of --flow-model).
    #[arg(long = "flow", env = "FLOWDEPTH_FLOW", default_value = "builtin")]
    backend: FlowBackend,
    /// Preset of the built-in flow: fast, medium or accurate.
    #[arg(long, env = "FLOWDEPTH_FLOW_PRESET", default_value = "medium")]
    flow_preset: Preset,
    /// ONNX flow model (with its sidecar `<model>.json`) for `--flow onnx`.
    #[arg(long, env = "FLOWDEPTH_FLOW_MODEL")]
    flow_model: Option<PathBuf>,
    /// The ONNX Runtime library (default: found under .deps/onnxruntime, see README).
    #[arg(long, env = "FLOWDEPTH_ONNXRUNTIME_LIB")]
    onnxruntime_lib: Option<PathBuf>,
}

#[derive(Clone, Copy, ValueEnum)]
enum FlowBackend {
    Builtin,
    Onnx,
}

impl FlowArgs {
    fn estimator(&self, threads: usize) -> flowdepth::Result<Box<dyn FlowEstimator>> {
        Ok(match self.backend {
            FlowBackend::Builtin => Box::new(BuiltinFlow::new(self.flow_preset)),
            FlowBackend::Onnx => {
                let model = self.flow_model.as_ref().ok_or_else(|| Error::invalid("--flow-model", "--flow onnx needs a model file"))?;
                let options = OnnxFlowOptions { intra_threads: threads, onnxruntime_lib: self.onnxruntime_lib.clone(), ..OnnxFlowOptions::default() };
                Box::new(OnnxFlow::load(model, &options)?)
            }
        })
    }
}

#[derive(Subcommand)]
enum BenchCommand {
    /// The flow-to-depth layer and one pose refinement at 376 x 1241.
    Geometry {
        /// Repetitions per stage (the table reports the median).
        #[arg(long, default_value_t = 25)]
        runs: usize,
    },
    /// The built-in flow presets against OpenCV DIS on real pairs (EPE, Fl-all, time).
    Flow {
        /// The shared data folder.
        #[arg(long, env = "FLOWDEPTH_DATA", default_value = "../shared/data")]
        data: PathBuf,
        /// Timed runs per method (the table reports the median).
        #[arg(long, default_value_t = 10)]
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
}

/// Parses a core enum by its serde name (`none`, `outdoor`, ...).
fn parse_enum<T: serde::de::DeserializeOwned>(s: &str) -> Result<T, String> {
    serde_json::from_value(serde_json::Value::String(s.into())).map_err(|e| e.to_string())
}

fn main() -> ExitCode {
    let cli = Cli::parse();
    let threads = cli.threads.unwrap_or_else(|| std::thread::available_parallelism().map_or(2, |n| n.get()));
    if let Err(e) = rayon::ThreadPoolBuilder::new().num_threads(threads).build_global() {
        eprintln!("flowdepth: cannot start {threads} threads: {e}");
        return ExitCode::FAILURE;
    }
    let result = match cli.command {
        Command::Estimate { window, out, flow_dir, flow, fusion } => match flow_dir {
            Some(dir) => estimate(&window, &out, &FlowDir { dir }, fusion),
            None => flow.estimator(threads).and_then(|e| estimate(&window, &out, &e, fusion)),
        },
        Command::Flow { a, b, out, viz, flow: args } => {
            args.estimator(threads).and_then(|e| flow(&a, &b, &out, viz.as_deref(), &e))
        }
        Command::Bench { which: BenchCommand::Geometry { runs } } => {
            bench::geometry::run(threads, runs).map(|report| print!("{report}"))
        }
        Command::Bench { which: BenchCommand::Flow { data, runs } } => bench::flow::run(&data, threads, runs).map(|_| ()),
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

fn estimate(window_path: &Path, out: &Path, flows: &dyn FlowProvider, fusion: FusionMode) -> flowdepth::Result<()> {
    let mut window = manifest::load_window(window_path)?;
    window.options.fusion = fusion;
    let in_manifest = |e: Error| match e {
        Error::InvalidInput { field, message } if !field.starts_with("flow[") => Error::file(window_path, format!("{field}: {message}")),
        other => other,
    };
    let results = pipeline::estimate(&window.frames, window.targets.as_deref(), &window.options, flows)
        .map_err(in_manifest)?;
    outputs::write_results(out, &window.frames, &results, &window.options)
}

fn flow(a: &Path, b: &Path, out: &Path, viz: Option<&Path>, estimator: &dyn FlowEstimator) -> flowdepth::Result<()> {
    let (target, source) = (read_image(a)?, read_image(b)?);
    let field = estimator.estimate(&target, &source, None)?;
    write_flow(out, &field)?;
    viz.map_or(Ok(()), |path| write_png_rgb(path, &flow_to_rgb(&field, None)))
}
