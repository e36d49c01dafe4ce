//! The `onnx` backend: optical flow from a RAFT/PWC-style ONNX model (two images in, a
//! dense flow out), run with ONNX Runtime through `ort`.
//!
//! A model file `M` (say `raft.onnx`) comes with a small JSON sidecar that says how to feed
//! it: `M.json` (`raft.onnx.json`), else `M` with its extension replaced (`raft.json`), or
//! the file given in [`OnnxFlowOptions::config`]. Unknown keys are an error. Example, with
//! every key (only `inputs` is required; the others show their defaults unless noted):
//!
//! ```json
//! {
//!   "inputs": {"target": "image1", "source": "image2"},
//!   "output": 0,
//!   "output_batch": true,
//!   "layout": "nchw",
//!   "color": "rgb",
//!   "scale": 1.0,
//!   "mean": [0.0, 0.0, 0.0],
//!   "std": [1.0, 1.0, 1.0],
//!   "pad_multiple": 8,
//!   "pad_mode": "replicate",
//!   "pad_anchor": "bottom_right",
//!   "input_size": {"width": 1024, "height": 320},
//!   "flow_scale": 1.0
//! }
//! ```
//!
//! | key | meaning |
//! | --- | --- |
//! | `inputs` | the model's input names: `target` gets the frame the flow starts from (the model's first image), `source` the frame it points into. The model must have exactly these two inputs. |
//! | `output` | the flow output, by name (`"flow"`) or index (default `0`) |
//! | `output_batch` | `true` (default): the output is 1x2xHxW; `false`: 2xHxW. Channel 0 is u (x, right), channel 1 is v (y, down), in pixels of the model's input. |
//! | `layout` | `"nchw"`: inputs are 1xCxHxW float32 (the only layout today) |
//! | `color` | `"rgb"` (default), `"bgr"` or `"grey"` (1 channel, 0.299 R + 0.587 G + 0.114 B) |
//! | `scale`, `mean`, `std` | each input value is `(v * scale - mean[c]) / std[c]`, `v` the 8-bit pixel value 0..255, `c` the channel in the model's order (for `bgr`, `mean[0]` is blue's); `mean`/`std` hold one value per channel or one for all (default 0 and 1). RAFT: `scale` 1 (0..255); `scale` 1/255 with ImageNet mean/std for many others. |
//! | `pad_multiple` | the model's H and W are padded up to a multiple of this (default 1: none); the flow is cropped back |
//! | `pad_mode` | `"replicate"` (default: edge pixels repeated) or `"zero"` (0 after normalisation) |
//! | `pad_anchor` | where the image sits in the padded tensor: `"bottom_right"` (default: padding below and right) or `"centre"` (split, the extra pixel below/right, like RAFT's `InputPadder` in Sintel mode) |
//! | `input_size` | optional fixed model size: the images are resized to it (bilinear, half-pixel centres, like OpenCV `INTER_LINEAR`, no rounding), and the flow is resized back to the image's size and its u, v multiplied by W/width, H/height so that it is in pixels of the original image. Required when the model's H, W are fixed. |
//! | `flow_scale` | the model's raw output is multiplied by this (default 1; PWC-Net style models that output flow / 20 use 20) |
//!
//! [`OnnxFlow::load`] checks the sidecar and the model against each other (input names and
//! count, rank, float32, channel counts, fixed sizes) and returns an [`Error`] naming the
//! file and the mismatch. ONNX Runtime comes from [`crate::onnx_runtime`]. `ort`'s
//! `Session::run` needs exclusive access, so an [`OnnxFlow`] holds a pool of
//! [`OnnxFlowOptions::sessions`] sessions: that many [`FlowEstimator::estimate`] calls run at
//! once, more wait for a free session.

use std::borrow::Cow;
use std::path::{Path, PathBuf};

use ort::session::Session;
use ort::value::{Outlet, Tensor, TensorElementType, ValueType};
use serde::{Deserialize, Serialize};

use super::{FlowEstimator, PosePrior, check_pair};
use crate::error::{Error, Result};
use crate::grid::{FlowField, Grid, RgbImage, Tap};
use crate::onnx_runtime::{self, SessionPool};

/// How to build the estimator: pool size, threads, where the sidecar and the runtime are.
#[derive(Debug, Clone)]
pub struct OnnxFlowOptions {
    /// Sessions in the pool: how many `estimate` calls run at once (>= 1; default 1).
    pub sessions: usize,
    /// ONNX Runtime intra-op threads per session; 0 (default) lets ONNX Runtime choose.
    pub intra_threads: usize,
    /// The sidecar file; `None` (default): beside the model (module doc).
    pub config: Option<PathBuf>,
    /// The ONNX Runtime library; `None` (default): [`onnx_runtime::init`]'s search.
    pub onnxruntime_lib: Option<PathBuf>,
}

impl Default for OnnxFlowOptions {
    fn default() -> Self {
        OnnxFlowOptions { sessions: 1, intra_threads: 0, config: None, onnxruntime_lib: None }
    }
}

/// The sidecar file: how to feed the model and read its flow (module doc).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct OnnxFlowConfig {
    pub inputs: InputNames,
    #[serde(default)]
    pub output: OutputSelector,
    #[serde(default = "yes")]
    pub output_batch: bool,
    #[serde(default)]
    pub layout: Layout,
    #[serde(default)]
    pub color: ColorOrder,
    #[serde(default = "one")]
    pub scale: f32,
    #[serde(default)]
    pub mean: Vec<f32>,
    #[serde(default)]
    pub std: Vec<f32>,
    #[serde(default = "one_px")]
    pub pad_multiple: usize,
    #[serde(default)]
    pub pad_mode: PadMode,
    #[serde(default)]
    pub pad_anchor: PadAnchor,
    #[serde(default)]
    pub input_size: Option<InputSize>,
    #[serde(default = "one")]
    pub flow_scale: f32,
}

fn yes() -> bool {
    true
}
fn one() -> f32 {
    1.0
}
fn one_px() -> usize {
    1
}

/// The model's two image inputs.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct InputNames {
    /// The frame the flow starts from (RAFT's `image1`).
    pub target: String,
    /// The frame the flow points into (RAFT's `image2`).
    pub source: String,
}

/// Which model output is the flow.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(untagged)]
pub enum OutputSelector {
    Index(usize),
    Name(String),
}

impl Default for OutputSelector {
    fn default() -> Self {
        OutputSelector::Index(0)
    }
}

#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Layout {
    #[default]
    Nchw,
}

#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum ColorOrder {
    #[default]
    Rgb,
    Bgr,
    #[serde(alias = "gray")]
    Grey,
}

impl ColorOrder {
    pub fn channels(self) -> usize {
        match self {
            ColorOrder::Rgb | ColorOrder::Bgr => 3,
            ColorOrder::Grey => 1,
        }
    }
}

#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum PadMode {
    #[default]
    Replicate,
    Zero,
}

#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum PadAnchor {
    #[default]
    BottomRight,
    #[serde(alias = "center")]
    Centre,
}

/// A fixed model input size, in pixels.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct InputSize {
    pub width: usize,
    pub height: usize,
}

impl OnnxFlowConfig {
    /// Reads and checks a sidecar file.
    pub fn read(path: &Path) -> Result<Self> {
        let bytes = std::fs::read(path)
            .map_err(|e| Error::file(path, format!("cannot read the model's sidecar config: {e}")))?;
        let config: OnnxFlowConfig = crate::manifest::from_json(&bytes).map_err(|e| match e.field {
            Some(field) => Error::file(path, format!("bad sidecar config: {field}: {}", e.message)),
            None => Error::file(path, format!("bad sidecar config: {}", e.message)),
        })?;
        config.validate().map_err(|(field, msg)| Error::file(path, format!("bad sidecar config: {field}: {msg}")))?;
        Ok(config)
    }

    /// Checks the values (not the model): `Err((field, message))`.
    pub fn validate(&self) -> std::result::Result<(), (&'static str, String)> {
        if self.inputs.target.is_empty() || self.inputs.source.is_empty() {
            return Err(("inputs", "input names must not be empty".into()));
        }
        if self.inputs.target == self.inputs.source {
            return Err(("inputs", format!("target and source are both `{}`", self.inputs.target)));
        }
        if !self.scale.is_finite() || self.scale == 0.0 {
            return Err(("scale", format!("must be finite and non-zero, not {}", self.scale)));
        }
        let channels = self.color.channels();
        for (field, values) in [("mean", &self.mean), ("std", &self.std)] {
            if !(values.is_empty() || values.len() == 1 || values.len() == channels) {
                return Err((
                    field,
                    format!("{} values for {channels}-channel input: give 1 or {channels}", values.len()),
                ));
            }
            if values.iter().any(|v| !v.is_finite()) {
                return Err((field, "values must be finite".into()));
            }
        }
        if self.std.contains(&0.0) {
            return Err(("std", "values must be non-zero".into()));
        }
        if !(1..=4096).contains(&self.pad_multiple) {
            return Err(("pad_multiple", format!("must be 1..=4096, not {}", self.pad_multiple)));
        }
        if let Some(size) = self.input_size
            && (size.width == 0 || size.height == 0 || size.width > 16384 || size.height > 16384)
        {
            return Err(("input_size", format!("{}x{} is not a usable size", size.width, size.height)));
        }
        if !self.flow_scale.is_finite() || self.flow_scale == 0.0 {
            return Err(("flow_scale", format!("must be finite and non-zero, not {}", self.flow_scale)));
        }
        Ok(())
    }

    /// Per-channel `(multiplier, offset)`: input = v * multiplier + offset.
    fn affine(&self) -> Vec<(f32, f32)> {
        let pick = |values: &[f32], c: usize, default: f32| match values.len() {
            0 => default,
            1 => values[0],
            _ => values[c],
        };
        (0..self.color.channels())
            .map(|c| {
                let (mean, std) = (pick(&self.mean, c, 0.0), pick(&self.std, c, 1.0));
                (self.scale / std, -mean / std)
            })
            .collect()
    }
}

/// Where the sidecar of `model` is looked for: `model.json`, then `model` with its
/// extension replaced by `json`. Returns the first that exists, else the first.
pub fn sidecar_path(model: &Path) -> PathBuf {
    let mut appended = model.as_os_str().to_owned();
    appended.push(".json");
    let appended = PathBuf::from(appended);
    let replaced = model.with_extension("json");
    if !appended.is_file() && replaced.is_file() && replaced != model { replaced } else { appended }
}

/// Optical flow by an ONNX model; see the module doc.
pub struct OnnxFlow {
    model: PathBuf,
    config: OnnxFlowConfig,
    output_name: String,
    pool: SessionPool,
    sessions: usize,
}

impl std::fmt::Debug for OnnxFlow {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("OnnxFlow")
            .field("model", &self.model)
            .field("config", &self.config)
            .field("output", &self.output_name)
            .field("sessions", &self.sessions)
            .finish()
    }
}

impl OnnxFlow {
    /// Loads `model` with its sidecar, checks them against each other, and opens
    /// `options.sessions` sessions. Initialises ONNX Runtime if needed
    /// ([`onnx_runtime::init`] with `options.onnxruntime_lib`).
    pub fn load(model: impl AsRef<Path>, options: &OnnxFlowOptions) -> Result<Self> {
        let model = model.as_ref();
        if options.sessions == 0 {
            return Err(Error::invalid("sessions", "the ONNX flow model needs at least 1 session"));
        }
        if !model.is_file() {
            return Err(Error::file(model, "ONNX flow model not found"));
        }
        let config_path = options.config.clone().unwrap_or_else(|| sidecar_path(model));
        if !config_path.is_file() {
            return Err(Error::file(
                &config_path,
                format!(
                    "the ONNX flow model {} needs this sidecar config (input names, normalisation, padding: see the README)",
                    model.display()
                ),
            ));
        }
        let config = OnnxFlowConfig::read(&config_path)?;
        let sessions = onnx_runtime::open_sessions(model, "ONNX flow model", options.sessions, options.intra_threads, options.onnxruntime_lib.as_deref())?;
        let output_name = check_model(&sessions[0], &config).map_err(|msg| {
            Error::file(model, format!("model does not match its sidecar {}: {msg}", config_path.display()))
        })?;
        Ok(OnnxFlow {
            model: model.to_path_buf(),
            config,
            output_name,
            pool: SessionPool::new(sessions),
            sessions: options.sessions,
        })
    }

    pub fn model_path(&self) -> &Path {
        &self.model
    }

    pub fn config(&self) -> &OnnxFlowConfig {
        &self.config
    }

    /// The name of the output the flow is read from.
    pub fn output_name(&self) -> &str {
        &self.output_name
    }

    /// Sessions in the pool.
    pub fn sessions(&self) -> usize {
        self.sessions
    }

    /// The geometry of one run on a `w` x `h` image.
    fn plan(&self, w: usize, h: usize) -> Plan {
        let (mw, mh) = match self.config.input_size {
            Some(s) => (s.width, s.height),
            None => (w, h),
        };
        let m = self.config.pad_multiple;
        let (pw, ph) = (mw.div_ceil(m) * m, mh.div_ceil(m) * m);
        let (ox, oy) = match self.config.pad_anchor {
            PadAnchor::BottomRight => (0, 0),
            PadAnchor::Centre => ((pw - mw) / 2, (ph - mh) / 2),
        };
        Plan { w, h, mw, mh, pw, ph, ox, oy }
    }

    /// The model input for `image`: 1 x C x ph x pw, normalised and padded.
    fn input_tensor(&self, image: &RgbImage, plan: &Plan) -> Vec<f32> {
        let channels = self.config.color.channels();
        let affine = self.config.affine();
        let (mw, mh, pw, ph) = (plan.mw, plan.mh, plan.pw, plan.ph);
        // Colour-converted, normalised planes at the model size.
        let mut planes = vec![0f32; channels * mw * mh];
        let resized = (mw, mh) != (plan.w, plan.h);
        let xs: Vec<Tap> = (0..mw).map(|x| Tap::new(x, mw, plan.w)).collect();
        let ys: Vec<Tap> = (0..mh).map(|y| Tap::new(y, mh, plan.h)).collect();
        for y in 0..mh {
            for x in 0..mw {
                let rgb = if resized {
                    let (ty, tx) = (ys[y], xs[x]);
                    let px = |r: usize, c: usize| image.data[r * plan.w + c].map(f32::from);
                    let (a, b, c, d) = (px(ty.i0, tx.i0), px(ty.i0, tx.i1), px(ty.i1, tx.i0), px(ty.i1, tx.i1));
                    std::array::from_fn(|k| {
                        let top = a[k] + (b[k] - a[k]) * tx.f;
                        let bottom = c[k] + (d[k] - c[k]) * tx.f;
                        top + (bottom - top) * ty.f
                    })
                } else {
                    image.data[y * plan.w + x].map(f32::from)
                };
                let values: [f32; 3] = match self.config.color {
                    ColorOrder::Rgb => rgb,
                    ColorOrder::Bgr => [rgb[2], rgb[1], rgb[0]],
                    ColorOrder::Grey => [0.299 * rgb[0] + 0.587 * rgb[1] + 0.114 * rgb[2], 0.0, 0.0],
                };
                for (c, &(mul, add)) in affine.iter().enumerate() {
                    planes[(c * mh + y) * mw + x] = values[c] * mul + add;
                }
            }
        }
        // Padded tensor.
        let mut tensor = vec![0f32; channels * pw * ph];
        for c in 0..channels {
            let plane = &planes[c * mw * mh..(c + 1) * mw * mh];
            let out = &mut tensor[c * pw * ph..(c + 1) * pw * ph];
            for py in 0..ph {
                let row = &mut out[py * pw..(py + 1) * pw];
                let inside_y = py >= plan.oy && py < plan.oy + mh;
                match self.config.pad_mode {
                    PadMode::Zero => {
                        if inside_y {
                            let src = &plane[(py - plan.oy) * mw..(py - plan.oy + 1) * mw];
                            row[plan.ox..plan.ox + mw].copy_from_slice(src);
                        }
                    }
                    PadMode::Replicate => {
                        let sy = py.saturating_sub(plan.oy).min(mh - 1);
                        let src = &plane[sy * mw..(sy + 1) * mw];
                        for (px, v) in row.iter_mut().enumerate() {
                            *v = src[px.saturating_sub(plan.ox).min(mw - 1)];
                        }
                    }
                }
            }
        }
        tensor
    }

    /// Cropped (and resized back) flow from the model's raw output `data` (2 x ph x pw).
    fn flow_from_output(&self, data: &[f32], plan: &Plan) -> FlowField {
        let (mw, mh, pw, ph) = (plan.mw, plan.mh, plan.pw, plan.ph);
        let s = self.config.flow_scale;
        let (u, v) = data.split_at(pw * ph);
        let mut model_flow = Vec::with_capacity(mw * mh);
        for y in 0..mh {
            let row = (y + plan.oy) * pw + plan.ox;
            for x in 0..mw {
                model_flow.push([u[row + x] * s, v[row + x] * s]);
            }
        }
        if (mw, mh) == (plan.w, plan.h) {
            return Grid { width: mw, height: mh, data: model_flow };
        }
        let (sx, sy) = (plan.w as f32 / mw as f32, plan.h as f32 / mh as f32);
        let xs: Vec<Tap> = (0..plan.w).map(|x| Tap::new(x, plan.w, mw)).collect();
        let ys: Vec<Tap> = (0..plan.h).map(|y| Tap::new(y, plan.h, mh)).collect();
        let mut data = Vec::with_capacity(plan.w * plan.h);
        for ty in &ys {
            for tx in &xs {
                let px = |r: usize, c: usize| model_flow[r * mw + c];
                let (a, b, c, d) = (px(ty.i0, tx.i0), px(ty.i0, tx.i1), px(ty.i1, tx.i0), px(ty.i1, tx.i1));
                let f: [f32; 2] = std::array::from_fn(|k| {
                    let top = a[k] + (b[k] - a[k]) * tx.f;
                    let bottom = c[k] + (d[k] - c[k]) * tx.f;
                    top + (bottom - top) * ty.f
                });
                data.push([f[0] * sx, f[1] * sy]);
            }
        }
        Grid { width: plan.w, height: plan.h, data }
    }
}

/// Geometry of one run: image `w` x `h`, model content `mw` x `mh` (resized or not), padded
/// tensor `pw` x `ph` with the content at column `ox`, row `oy`.
#[derive(Debug, Clone, Copy)]
struct Plan {
    w: usize,
    h: usize,
    mw: usize,
    mh: usize,
    pw: usize,
    ph: usize,
    ox: usize,
    oy: usize,
}

/// Checks the model's inputs and outputs against the sidecar; the flow output's name, or
/// what does not match.
fn check_model(session: &Session, config: &OnnxFlowConfig) -> std::result::Result<String, String> {
    let inputs = session.inputs();
    let outputs = session.outputs();
    let names = |outlets: &[Outlet]| outlets.iter().map(|o| format!("`{}`", o.name())).collect::<Vec<_>>().join(", ");
    let wanted = [&config.inputs.target, &config.inputs.source];
    if inputs.len() != 2 {
        return Err(format!(
            "the model has {} input(s) ({}) but a flow model needs exactly 2 (target `{}`, source `{}`)",
            inputs.len(),
            names(inputs),
            wanted[0],
            wanted[1]
        ));
    }
    let channels = config.color.channels() as i64;
    for (role, name) in ["target", "source"].iter().zip(wanted) {
        let Some(input) = inputs.iter().find(|i| i.name() == name.as_str()) else {
            return Err(format!(
                "the sidecar's {role} input `{name}` is not among the model's inputs ({})",
                names(inputs)
            ));
        };
        let shape = float_tensor(input.dtype()).map_err(|e| format!("input `{name}`: {e}"))?;
        if shape.len() != 4 {
            return Err(format!("input `{name}` has rank {} ({shape:?}); layout nchw needs 1xCxHxW", shape.len()));
        }
        if shape[0] > 1 {
            return Err(format!("input `{name}` has batch size {}; flowdepth feeds one pair at a time", shape[0]));
        }
        if shape[1] > 0 && shape[1] != channels {
            return Err(format!(
                "input `{name}` has {} channel(s) but the sidecar's color `{}` gives {channels}",
                shape[1],
                serde_json::to_string(&config.color).unwrap_or_default().trim_matches('"')
            ));
        }
        let (h, w) = (shape[2], shape[3]);
        if h > 0 || w > 0 {
            let Some(size) = config.input_size else {
                return Err(format!(
                    "input `{name}` has a fixed size {}x{} (W x H): set \"input_size\" in the sidecar",
                    dim(w),
                    dim(h)
                ));
            };
            let m = config.pad_multiple;
            let (pw, ph) = (size.width.div_ceil(m) * m, size.height.div_ceil(m) * m);
            if (w > 0 && w as usize != pw) || (h > 0 && h as usize != ph) {
                return Err(format!(
                    "input `{name}` has a fixed size {}x{} (W x H) but the sidecar's input_size {}x{} padded to a multiple of {m} is {pw}x{ph}",
                    dim(w),
                    dim(h),
                    size.width,
                    size.height
                ));
            }
        }
    }
    let output = match &config.output {
        OutputSelector::Index(i) => outputs.get(*i).ok_or_else(|| {
            format!(
                "the sidecar's output index {i} is out of range: the model has {} output(s) ({})",
                outputs.len(),
                names(outputs)
            )
        })?,
        OutputSelector::Name(n) => outputs.iter().find(|o| o.name() == n.as_str()).ok_or_else(|| {
            format!("the sidecar's output `{n}` is not among the model's outputs ({})", names(outputs))
        })?,
    };
    let name = output.name();
    let shape = float_tensor(output.dtype()).map_err(|e| format!("output `{name}`: {e}"))?;
    let (rank, form) = if config.output_batch { (4, "1x2xHxW") } else { (3, "2xHxW (output_batch false)") };
    if shape.len() != rank {
        return Err(format!("output `{name}` has rank {} ({shape:?}); the sidecar says {form}", shape.len()));
    }
    let channel = shape[rank - 3];
    if channel > 0 && channel != 2 {
        return Err(format!("output `{name}` has {channel} channels; a flow has 2 (u, v): the sidecar says {form}"));
    }
    if config.output_batch && shape[0] > 1 {
        return Err(format!("output `{name}` has batch size {}; expected 1", shape[0]));
    }
    Ok(name.to_string())
}

fn dim(d: i64) -> String {
    if d > 0 { d.to_string() } else { "?".into() }
}

/// The shape of a float32 tensor type (dynamic dimensions are <= 0).
fn float_tensor(ty: &ValueType) -> std::result::Result<Vec<i64>, String> {
    match ty {
        ValueType::Tensor { ty: TensorElementType::Float32, shape, .. } => Ok(shape.to_vec()),
        ValueType::Tensor { ty, .. } => Err(format!("element type is {ty:?}; flowdepth needs float32")),
        other => Err(format!("is {other:?}, not a tensor")),
    }
}

impl FlowEstimator for OnnxFlow {
    fn name(&self) -> &str {
        "onnx"
    }

    fn estimate(&self, target: &RgbImage, source: &RgbImage, _prior: Option<&PosePrior>) -> Result<FlowField> {
        let (w, h) = (target.width, target.height);
        check_pair(target, source)?;
        if w == 0 || h == 0 {
            return Err(Error::invalid("target", "empty image"));
        }
        let plan = self.plan(w, h);
        let shape = [1, self.config.color.channels(), plan.ph, plan.pw];
        let model_err = |what: &str, e: &dyn std::fmt::Display| {
            Error::Internal(format!("ONNX flow model {}: {what}: {e}", self.model.display()))
        };
        let t = Tensor::from_array((shape, self.input_tensor(target, &plan))).map_err(|e| model_err("input", &e))?;
        let s = Tensor::from_array((shape, self.input_tensor(source, &plan))).map_err(|e| model_err("input", &e))?;
        let inputs = vec![
            (Cow::from(self.config.inputs.target.as_str()), ort::session::SessionInputValue::from(t)),
            (Cow::from(self.config.inputs.source.as_str()), ort::session::SessionInputValue::from(s)),
        ];
        let raw: Vec<f32> = {
            let mut session = self.pool.checkout();
            let outputs = session.run(inputs).map_err(|e| model_err("run", &e))?;
            let value = outputs.get(&self.output_name).ok_or_else(|| {
                Error::Internal(format!("ONNX flow model {}: no output `{}`", self.model.display(), self.output_name))
            })?;
            let (out_shape, data) = value.try_extract_tensor::<f32>().map_err(|e| model_err("output", &e))?;
            let want: &[i64] = if self.config.output_batch {
                &[1, 2, plan.ph as i64, plan.pw as i64]
            } else {
                &[2, plan.ph as i64, plan.pw as i64]
            };
            if &out_shape[..] != want {
                return Err(Error::file(
                    &self.model,
                    format!("the model returned a {out_shape:?} flow for a {:?} input; expected {want:?}", shape),
                ));
            }
            data.to_vec()
        };
        Ok(self.flow_from_output(&raw, &plan))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn config(json: &str) -> std::result::Result<OnnxFlowConfig, String> {
        let c: OnnxFlowConfig = serde_json::from_str(json).map_err(|e| e.to_string())?;
        c.validate().map_err(|(f, m)| format!("{f}: {m}"))?;
        Ok(c)
    }

    #[test]
    fn sidecar_defaults_and_rejections() {
        let c = config(r#"{"inputs": {"target": "a", "source": "b"}}"#).unwrap();
        assert_eq!(c.output, OutputSelector::Index(0));
        assert!(c.output_batch && c.scale == 1.0 && c.pad_multiple == 1 && c.flow_scale == 1.0);
        assert_eq!(
            (c.color, c.pad_mode, c.pad_anchor, c.input_size),
            (ColorOrder::Rgb, PadMode::Replicate, PadAnchor::BottomRight, None)
        );
        let c = config(
            r#"{"inputs": {"target": "a", "source": "b"}, "output": "flow", "pad_anchor": "center", "color": "gray"}"#,
        )
        .unwrap();
        assert_eq!(
            (c.output, c.pad_anchor, c.color),
            (OutputSelector::Name("flow".into()), PadAnchor::Centre, ColorOrder::Grey)
        );
        for bad in [
            r#"{"inputs": {"target": "a", "source": "b"}, "mystery": 1}"#,
            r#"{"inputs": {"target": "a", "source": "a"}}"#,
            r#"{"inputs": {"target": "a", "source": "b"}, "std": [1, 0, 1]}"#,
            r#"{"inputs": {"target": "a", "source": "b"}, "mean": [1, 2]}"#,
            r#"{"inputs": {"target": "a", "source": "b"}, "pad_multiple": 0}"#,
            r#"{"inputs": {"target": "a", "source": "b"}, "layout": "nhwc"}"#,
            r#"{"inputs": {"target": "a", "source": "b"}, "input_size": {"width": 0, "height": 4}}"#,
            r#"{"inputs": {"target": "a"}}"#,
        ] {
            assert!(config(bad).is_err(), "{bad}");
        }
    }

}
