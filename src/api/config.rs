//! The command-line choice of flow backend and fusion, shared by every subcommand that
//! runs the pipeline (`estimate`, `flow`, `serve`, the benches): one definition of the
//! flags and of how they turn into a loaded estimator and fusion.

use std::path::{Path, PathBuf};

use clap::{Args, ValueEnum};

use crate::error::Error;
use crate::flow::FlowEstimator;
use crate::flow::builtin::{BuiltinFlow, Preset};
use crate::flow::onnx::{OnnxFlow, OnnxFlowOptions};
use crate::fusion::onnx::{DOWNSAMPLES, OnnxFusion, OnnxFusionOptions};
use crate::fusion::{FusionMode, Fusions};

/// Which optical flow runs, and how.
#[derive(Args, Debug, Clone)]
pub struct FlowArgs {
    /// Flow backend: `builtin` (pure-Rust DIS) or `onnx` (the model of --flow-model).
    #[arg(long = "flow", env = "FLOWDEPTH_FLOW", default_value = "builtin")]
    pub backend: FlowBackend,
    /// Preset of the built-in flow: fast, medium or accurate.
    #[arg(long, env = "FLOWDEPTH_FLOW_PRESET", default_value = "medium")]
    pub flow_preset: Preset,
    /// ONNX flow model (with its sidecar `<model>.json`) for `--flow onnx`.
    #[arg(long, env = "FLOWDEPTH_FLOW_MODEL")]
    pub flow_model: Option<PathBuf>,
    /// The ONNX Runtime library (default: found under .deps/onnxruntime, see README).
    #[arg(long, env = "FLOWDEPTH_ONNXRUNTIME_LIB")]
    pub onnxruntime_lib: Option<PathBuf>,
}

/// Which fusion runs.
#[derive(Args, Debug, Clone)]
pub struct FusionArgs {
    /// `none` (the most confident proposal per pixel), `classical` or `onnx` (the network);
    /// default: `onnx` when the fusion model loads, else `classical`.
    #[arg(long, env = "FLOWDEPTH_FUSION", value_parser = parse_enum::<FusionMode>)]
    pub fusion: Option<FusionMode>,
    /// The fusion network (with its sidecar `<model>.json`).
    #[arg(long, env = "FLOWDEPTH_FUSION_MODEL", default_value = "models/fusion.onnx")]
    pub fusion_model: PathBuf,
    /// Run the network on the target and on its mirror image and average the two answers
    /// (`false`: one run, about half the network's time).
    #[arg(long, env = "FLOWDEPTH_FUSION_FLIP_AVERAGE", default_value_t = true, action = clap::ArgAction::Set)]
    pub fusion_flip_average: bool,
    /// Network resolution: the image reduced by N in each direction (1 = full resolution;
    /// default: the model sidecar's `downsample`, the one it was trained at).
    #[arg(long, env = "FLOWDEPTH_FUSION_DOWNSAMPLE", value_parser = clap::value_parser!(u32).range(*DOWNSAMPLES.start() as i64..=*DOWNSAMPLES.end() as i64))]
    pub fusion_downsample: Option<u32>,
}

#[derive(Clone, Copy, Debug, PartialEq, Eq, ValueEnum)]
pub enum FlowBackend {
    Builtin,
    Onnx,
}

impl FlowBackend {
    pub fn name(self) -> &'static str {
        match self {
            FlowBackend::Builtin => "builtin",
            FlowBackend::Onnx => "onnx",
        }
    }
}

impl FusionArgs {
    /// The fusions, with the network loaded unless `none` or `classical` was asked for.
    /// A missing default model falls back to classical fusion with a warning; a model that
    /// exists but does not load is an error.
    pub fn fusions(&self, threads: usize, onnxruntime_lib: Option<&Path>) -> crate::Result<Fusions> {
        self.fusions_with_sessions(threads, onnxruntime_lib, 1)
    }

    /// [`FusionArgs::fusions`] with `sessions` ONNX sessions (that many fusions at once).
    pub fn fusions_with_sessions(&self, threads: usize, onnxruntime_lib: Option<&Path>, sessions: usize) -> crate::Result<Fusions> {
        if matches!(self.fusion, Some(FusionMode::None | FusionMode::Classical)) {
            return Ok(Fusions::new(None));
        }
        if !self.fusion_model.is_file() && self.fusion.is_none() {
            eprintln!("flowdepth: warning: no fusion model at {}: using classical fusion", self.fusion_model.display());
            return Ok(Fusions::new(None));
        }
        let options = OnnxFusionOptions {
            sessions: sessions.max(1),
            intra_threads: threads,
            onnxruntime_lib: onnxruntime_lib.map(Path::to_path_buf),
            flip_average: self.fusion_flip_average,
            downsample: self.fusion_downsample.map(|f| f as usize),
        };
        Ok(Fusions::new(Some(OnnxFusion::load(&self.fusion_model, &options)?)))
    }
}

impl FlowArgs {
    pub fn estimator(&self, threads: usize) -> crate::Result<Box<dyn FlowEstimator>> {
        self.estimator_with_sessions(threads, 1)
    }

    /// [`FlowArgs::estimator`] with `sessions` ONNX sessions (that many flows at once).
    pub fn estimator_with_sessions(&self, threads: usize, sessions: usize) -> crate::Result<Box<dyn FlowEstimator>> {
        Ok(match self.backend {
            FlowBackend::Builtin => Box::new(BuiltinFlow::new(self.flow_preset)),
            FlowBackend::Onnx => {
                let model = self.flow_model.as_ref().ok_or_else(|| Error::invalid("--flow-model", "--flow onnx needs a model file"))?;
                let options = OnnxFlowOptions {
                    sessions: sessions.max(1),
                    intra_threads: threads,
                    onnxruntime_lib: self.onnxruntime_lib.clone(),
                    ..OnnxFlowOptions::default()
                };
                Box::new(OnnxFlow::load(model, &options)?)
            }
        })
    }
}

/// A flag's parser for a number of at least `min` (`--workers 0` would start a server that
/// is ready and never answers).
pub fn at_least<T>(min: T) -> impl Fn(&str) -> Result<T, String> + Clone + Send + Sync + 'static
where
    T: std::str::FromStr + PartialOrd + std::fmt::Display + Copy + Send + Sync + 'static,
    T::Err: std::fmt::Display,
{
    move |s| match s.parse::<T>() {
        Ok(n) if n >= min => Ok(n),
        Ok(_) => Err(format!("must be at least {min}")),
        Err(e) => Err(e.to_string()),
    }
}

/// Parses a core enum by its serde name (`none`, `outdoor`, ...).
pub fn parse_enum<T: serde::de::DeserializeOwned>(s: &str) -> Result<T, String> {
    serde_json::from_value(serde_json::Value::String(s.into())).map_err(|e| e.to_string())
}

/// The serde name of a core enum value, as [`parse_enum`] reads it.
pub fn enum_name<T: serde::Serialize>(value: &T) -> String {
    serde_json::to_value(value).ok().and_then(|v| v.as_str().map(str::to_owned)).unwrap_or_default()
}
