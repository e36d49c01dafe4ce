//! The `flowdepth` command line: a thin front end over the library.

use std::path::{Path, PathBuf};
use std::process::ExitCode;

use clap::{Parser, Subcommand};
use flowdepth::error::Error;
use flowdepth::flow::FlowProvider;
use flowdepth::flow::builtin::{BuiltinFlow, Preset};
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
        /// Folder of client-supplied flows, `<target>_<source>.flo` or `.npy`; without it
        /// the built-in flow runs.
        #[arg(long, env = "FLOWDEPTH_FLOW_DIR")]
        flow_dir: Option<PathBuf>,
        /// Preset of the built-in flow: fast, medium or accurate.
        #[arg(long, env = "FLOWDEPTH_FLOW_PRESET", default_value = "medium")]
        flow_preset: Preset,
        /// How the proposals are fused: `none` keeps the most confident proposal per pixel.
        #[arg(long, env = "FLOWDEPTH_FUSION", default_value = "none", value_parser = parse_enum::<FusionMode>)]
        fusion: FusionMode,
    },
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
        #[arg(long, default_value_t = 25)]
        runs: usize,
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
        Command::Estimate { window, out, flow_dir, flow_preset, fusion } => {
            let builtin = BuiltinFlow::new(flow_preset);
            let supplied = flow_dir.map(|dir| FlowDir { dir });
            let flows: &dyn FlowProvider = match &supplied {
                Some(dir) => dir,
                None => &builtin,
            };
            estimate(&window, &out, flows, fusion)
        }
        Command::Bench { which: BenchCommand::Geometry { runs } } => {
            bench::geometry::run(threads, runs).map(|report| print!("{report}"))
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
