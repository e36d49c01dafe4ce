//! The fusion network (paper sec. III-C), run with ONNX Runtime: an encoder-decoder that
//! takes the RGB target and the proposal slots and returns log-depth and its uncertainty.
//!
//! The model comes with a sidecar `<model>.json` ([`FusionModelConfig`], written by
//! `training/train_fusion.py`). Tensor contract, at the network's resolution (the image
//! reduced by `downsample`, then padded to a multiple of `pad_multiple`):
//!
//! - input `rgb`: 1 x 3 x H x W, R/255, G/255, B/255 (padding replicates the edge);
//! - input `proposals`: 1 x 2N x H x W, per slot k: channel 2k = ln(d_k) - ln(s), channel
//!   2k+1 = c_k, both 0 where the slot has no depth (and in the padding);
//! - optional input `log_s` (sidecar `inputs.log_s`, absent in older models): 1 x 1, ln(s)
//!   itself (0 without any proposal), so that the network can judge (and correct) the
//!   absolute scale of the proposals, which the relative channels above do not carry;
//! - output `log_depth`: 1 x 1 x H x W, ln(D) - ln(s);
//! - output `log_scale`: 1 x 1 x H x W, ln(b) of a Laplace distribution of ln(D).
//!
//! s is the median depth of the slots' pixels with confidence >= 0.5 (>= 0.05 if there are
//! none; 1 without any proposal, when the output is depth up to scale), so the network
//! works in units of the scene's own scale, indoors and outdoors alike. Reduction is a box
//! average of `downsample` x `downsample` blocks (for a slot: the confidence-weighted mean of
//! ln d over its pixels with depth, and the block's mean confidence); the outputs are
//! resized back bilinearly. The fused depth is D = s exp(log_depth) at every pixel, and its
//! confidence is P(|ln D - ln D_true| < tau) = 1 - exp(-tau / b) under the network's Laplace
//! distribution: the probability that the depth is within about tau (relative) of the truth.

use std::borrow::Cow;
use std::path::{Path, PathBuf};

use ort::session::SessionInputValue;
use ort::value::Tensor;
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use super::{Fusion, FusionMode, SLOTS};
use crate::error::{Error, Result};
use crate::grid::{Grid, RgbImage, resize_bilinear};
use crate::onnx_runtime::{SessionPool, open_sessions};
use crate::proposal::Proposal;

/// The sidecar of a fusion model.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct FusionModelConfig {
    /// Proposal slots the model takes (must be [`SLOTS`]).
    pub slots: usize,
    /// The network runs at 1/downsample of the image resolution.
    pub downsample: usize,
    /// Network input sizes are padded up to a multiple of this.
    pub pad_multiple: usize,
    /// tau of the confidence 1 - exp(-tau / b).
    pub confidence_tau: f32,
    pub inputs: FusionInputs,
    pub outputs: FusionOutputs,
    /// How the model was made (informative: data, seed, steps, scores).
    #[serde(default)]
    pub provenance: serde_json::Value,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct FusionInputs {
    pub rgb: String,
    pub proposals: String,
    /// Name of the 1 x 1 input holding ln(s); `None` (older models): the model takes only
    /// the two inputs above.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub log_s: Option<String>,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct FusionOutputs {
    pub log_depth: String,
    pub log_scale: String,
}

/// The network resolutions flowdepth runs: the image reduced by 1 to 8 in each direction.
pub const DOWNSAMPLES: std::ops::RangeInclusive<usize> = 1..=8;

/// How many sessions and threads the network gets.
#[derive(Debug, Clone, Default)]
pub struct OnnxFusionOptions {
    /// Sessions (concurrent fusions); 0 means 1.
    pub sessions: usize,
    /// Intra-op threads per session; 0 lets ONNX Runtime choose.
    pub intra_threads: usize,
    pub onnxruntime_lib: Option<PathBuf>,
    /// Run the network also on the mirrored input and average the two (see
    /// [`OnnxFusion`]'s `fuse`). With 2 or more `intra_threads` the two runs go at once,
    /// each in its own session with half the threads, rounded down (twice the sessions): a
    /// convolution network uses one thread better than it splits across two.
    pub flip_average: bool,
    /// Network resolution: the image reduced by this factor in each direction, in place of
    /// the sidecar's `downsample` (the one the model was trained at).
    pub downsample: Option<usize>,
}

/// A loaded fusion network.
pub struct OnnxFusion {
    model: PathBuf,
    config: FusionModelConfig,
    pool: SessionPool,
    flip: Flip,
}

/// Whether and how the mirrored input is run too.
#[derive(Debug, Clone, Copy, PartialEq)]
enum Flip {
    Off,
    /// After the first run, in the same session.
    After,
    /// At the same time as the first run, in a second session.
    Concurrent,
}

impl std::fmt::Debug for OnnxFusion {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("OnnxFusion").field("model", &self.model).field("config", &self.config).finish_non_exhaustive()
    }
}

impl OnnxFusion {
    /// Loads `model` and its sidecar `<model>.json`, checks them against each other and
    /// opens the sessions.
    pub fn load(model: &Path, options: &OnnxFusionOptions) -> Result<Self> {
        // A wrong model path is named as such, not as a missing sidecar.
        if !model.is_file() {
            return Err(Error::file(model, "fusion model not found"));
        }
        let sidecar = model.with_extension("json");
        let text = std::fs::read_to_string(&sidecar).map_err(|e| match e.kind() {
            std::io::ErrorKind::NotFound => Error::file(&sidecar, format!("the fusion model {} needs this sidecar config", model.display())),
            _ => Error::file(&sidecar, e),
        })?;
        let mut config: FusionModelConfig = serde_json::from_str(&text).map_err(|e| Error::file(&sidecar, format!("invalid fusion sidecar: {e}")))?;
        if let Some(f) = options.downsample {
            if !DOWNSAMPLES.contains(&f) {
                return Err(Error::invalid("fusion downsample", format!("must be {DOWNSAMPLES:?}, got {f}")));
            }
            config.downsample = f;
        }
        if config.slots != SLOTS || !DOWNSAMPLES.contains(&config.downsample) || config.pad_multiple == 0 || !(config.confidence_tau > 0.0) {
            return Err(Error::file(
                &sidecar,
                format!("unsupported fusion model: slots must be {SLOTS}, downsample {DOWNSAMPLES:?}, pad_multiple >= 1, confidence_tau > 0"),
            ));
        }
        let (flip, sessions, threads) = match (options.flip_average, options.intra_threads) {
            (false, threads) => (Flip::Off, options.sessions.max(1), threads),
            (true, 0 | 1) => (Flip::After, options.sessions.max(1), options.intra_threads),
            (true, threads) => (Flip::Concurrent, 2 * options.sessions.max(1), threads / 2),
        };
        let sessions = open_sessions(model, "fusion model", sessions, threads, options.onnxruntime_lib.as_deref())?;
        check_model(&sessions[0], &config).map_err(|m| Error::file(model, format!("fusion model does not match its sidecar: {m}")))?;
        Ok(OnnxFusion { model: model.to_path_buf(), config, pool: SessionPool::new(sessions), flip })
    }

    pub fn model_path(&self) -> &Path {
        &self.model
    }

    pub fn config(&self) -> &FusionModelConfig {
        &self.config
    }
}

fn check_model(session: &ort::session::Session, config: &FusionModelConfig) -> std::result::Result<(), String> {
    let inputs: Vec<&str> = session.inputs().iter().map(|i| i.name()).collect();
    let outputs: Vec<&str> = session.outputs().iter().map(|o| o.name()).collect();
    let expected: Vec<&String> = [&config.inputs.rgb, &config.inputs.proposals].into_iter().chain(config.inputs.log_s.as_ref()).collect();
    for name in &expected {
        if !inputs.contains(&name.as_str()) {
            return Err(format!("no input `{name}` (the model has {inputs:?})"));
        }
    }
    if inputs.len() != expected.len() {
        return Err(format!("expected {} inputs {expected:?} (sidecar `inputs`), the model has {inputs:?}", expected.len()));
    }
    for name in [&config.outputs.log_depth, &config.outputs.log_scale] {
        if !outputs.contains(&name.as_str()) {
            return Err(format!("no output `{name}` (the model has {outputs:?})"));
        }
    }
    Ok(())
}

/// The scale s of the contract: the median depth of confident slot pixels.
pub fn proposal_scale(slots: &[Proposal]) -> Option<f32> {
    [0.5f32, 0.05].into_iter().find_map(|threshold| {
        let depths = slots
            .iter()
            .flat_map(|p| p.depth.data.iter().zip(&p.confidence.data))
            .filter(|(d, c)| **d > 0.0 && **c >= threshold)
            .map(|(d, _)| *d);
        crate::scale::median(depths, slots.iter().map(|p| p.depth.data.len()).sum(), 1).map(|m| m as f32)
    })
}

/// Network-resolution planes: size before padding and after.
struct Layout {
    w: usize,
    h: usize,
    /// Reduced size.
    rw: usize,
    rh: usize,
    /// Padded size.
    pw: usize,
    ph: usize,
}

impl Layout {
    fn new(w: usize, h: usize, config: &FusionModelConfig) -> Self {
        let (rw, rh) = (w.div_ceil(config.downsample), h.div_ceil(config.downsample));
        Layout { w, h, rw, rh, pw: rw.next_multiple_of(config.pad_multiple), ph: rh.next_multiple_of(config.pad_multiple) }
    }
}

/// Box average of `f` x `f` blocks (edge blocks hold fewer pixels) of `value(i)` weighted
/// by `weight(i)`, i the pixel's row-major index; a block without weight gets 0. Returns
/// (value, mean weight). Parallel over rows of blocks; within a block the pixels are summed
/// row by row, left to right.
fn reduce(l: &Layout, f: usize, value: impl Fn(usize) -> f32 + Sync, weight: impl Fn(usize) -> f32 + Sync) -> (Vec<f32>, Vec<f32>) {
    let mut v = vec![0f32; l.rw * l.rh];
    let mut mean_weight = vec![0f32; l.rw * l.rh];
    v.par_chunks_mut(l.rw).zip(mean_weight.par_chunks_mut(l.rw)).enumerate().for_each(|(by, (v, mean_weight))| {
        let rows = by * f..((by + 1) * f).min(l.h);
        // One image row at a time into every block of this row of blocks.
        let (mut sum, mut wsum) = (vec![0f32; l.rw], vec![0f32; l.rw]);
        for r in rows.clone() {
            for (bx, (sum, wsum)) in sum.iter_mut().zip(&mut wsum).enumerate() {
                for i in r * l.w + bx * f..r * l.w + ((bx + 1) * f).min(l.w) {
                    let w = weight(i);
                    *sum += w * value(i);
                    *wsum += w;
                }
            }
        }
        for (bx, ((v, mean_weight), (sum, wsum))) in v.iter_mut().zip(mean_weight).zip(sum.iter().zip(&wsum)).enumerate() {
            let pixels = rows.len() * (((bx + 1) * f).min(l.w) - bx * f);
            *v = if *wsum > 0.0 { sum / wsum } else { 0.0 };
            *mean_weight = wsum / pixels as f32;
        }
    });
    (v, mean_weight)
}

/// Appends `row`, reversed when `flip`.
fn extend_row(out: &mut Vec<f32>, row: &[f32], flip: bool) {
    if flip {
        out.extend(row.iter().rev());
    } else {
        out.extend_from_slice(row);
    }
}

/// Pads a reduced plane (mirrored left-right when `flip`) to the padded size, replicating
/// edges or with zeros.
fn pad(plane: &[f32], l: &Layout, replicate: bool, flip: bool, out: &mut Vec<f32>) {
    for y in 0..l.ph {
        if y >= l.rh && !replicate {
            out.resize(out.len() + l.pw, 0.0);
            continue;
        }
        let row = &plane[y.min(l.rh - 1) * l.rw..][..l.rw];
        extend_row(out, row, flip);
        let edge = match (replicate, flip) {
            (false, _) => 0.0,
            (true, false) => row[l.rw - 1],
            (true, true) => row[0],
        };
        out.resize(out.len() + l.pw - l.rw, edge);
    }
}

/// The network-resolution inputs before padding: three RGB planes (padding replicates
/// their edges), then per slot its log-depth and confidence planes (zero padding), and s.
struct Reduced {
    rgb: Vec<Vec<f32>>,
    proposals: Vec<Vec<f32>>,
    s: f32,
}

impl Reduced {
    /// The padded `rgb` and `proposals` tensors' data, of the input or its mirror image.
    fn padded(&self, l: &Layout, flip: bool) -> (Vec<f32>, Vec<f32>) {
        let mut rgb = Vec::with_capacity(3 * l.pw * l.ph);
        self.rgb.iter().for_each(|p| pad(p, l, true, flip, &mut rgb));
        let mut proposals = Vec::with_capacity(2 * SLOTS * l.pw * l.ph);
        self.proposals.iter().for_each(|p| pad(p, l, false, flip, &mut proposals));
        (rgb, proposals)
    }
}

impl OnnxFusion {
    /// The inputs at network resolution, before padding.
    fn reduced(&self, target: &RgbImage, slots: &[Proposal], l: &Layout) -> Reduced {
        let f = self.config.downsample;
        // The scale (a sequential selection) beside the parallel RGB reduction.
        let (rgb, s) = rayon::join(
            || (0..3).map(|ch| reduce(l, f, |i| target.data[i][ch] as f32 / 255.0, |_| 1.0).0).collect(),
            || proposal_scale(slots).unwrap_or(1.0),
        );
        let ln_s = s.ln();
        let mut proposals = Vec::with_capacity(2 * SLOTS);
        for k in 0..SLOTS {
            match slots.get(k) {
                Some(p) => {
                    let (depth, confidence) = (&p.depth.data, &p.confidence.data);
                    let log = |i: usize| if depth[i] > 0.0 { depth[i].ln() - ln_s } else { 0.0 };
                    let (ld, conf) = reduce(l, f, log, |i| if depth[i] > 0.0 { confidence[i] } else { 0.0 });
                    proposals.extend([ld, conf]);
                }
                None => proposals.extend([vec![0.0; l.rw * l.rh], vec![0.0; l.rw * l.rh]]),
            }
        }
        Reduced { rgb, proposals, s }
    }

    /// One network run on the (mirrored when `flip`) input: log-depth and log-scale at the
    /// reduced size, unpadded and in the input's own orientation.
    fn run(&self, inputs: &Reduced, l: &Layout, flip: bool) -> Result<(Vec<f32>, Vec<f32>)> {
        let model_err = |what: &str, e: &dyn std::fmt::Display| Error::Internal(format!("fusion model {}: {what}: {e}", self.model.display()));
        let (rgb, proposals) = inputs.padded(l, flip);
        let rgb = Tensor::from_array(([1, 3, l.ph, l.pw], rgb)).map_err(|e| model_err("input", &e))?;
        let props = Tensor::from_array(([1, 2 * SLOTS, l.ph, l.pw], proposals)).map_err(|e| model_err("input", &e))?;
        let mut feed = vec![
            (Cow::from(self.config.inputs.rgb.as_str()), SessionInputValue::from(rgb)),
            (Cow::from(self.config.inputs.proposals.as_str()), SessionInputValue::from(props)),
        ];
        if let Some(name) = &self.config.inputs.log_s {
            let log_s = Tensor::from_array(([1usize, 1], vec![inputs.s.ln()])).map_err(|e| model_err("input", &e))?;
            feed.push((Cow::from(name.as_str()), SessionInputValue::from(log_s)));
        }
        let mut session = self.pool.checkout();
        let outputs = session.run(feed).map_err(|e| model_err("run", &e))?;
        let plane = |name: &str| -> Result<Vec<f32>> {
            let value = outputs.get(name).ok_or_else(|| Error::Internal(format!("fusion model: no output `{name}`")))?;
            let (shape, data) = value.try_extract_tensor::<f32>().map_err(|e| model_err("output", &e))?;
            if shape[..] != [1, 1, l.ph as i64, l.pw as i64] {
                return Err(model_err("output", &format!("`{name}` has shape {shape:?}, expected [1, 1, {}, {}]", l.ph, l.pw)));
            }
            // Crop the padding (and undo the mirror).
            let mut plane = Vec::with_capacity(l.rw * l.rh);
            data.chunks(l.pw).take(l.rh).for_each(|row| extend_row(&mut plane, &row[..l.rw], flip));
            Ok(plane)
        };
        Ok((plane(&self.config.outputs.log_depth)?, plane(&self.config.outputs.log_scale)?))
    }
}

impl Fusion for OnnxFusion {
    fn mode(&self) -> FusionMode {
        FusionMode::Onnx
    }

    fn fuse(&self, target: &RgbImage, slots: &[Proposal]) -> Result<Proposal> {
        let (w, h) = (target.width, target.height);
        if slots.len() > SLOTS {
            return Err(Error::invalid("proposals", format!("{} proposals, the fusion network takes at most {SLOTS}", slots.len())));
        }
        if w == 0 || h == 0 {
            return Err(Error::invalid("target", "empty image"));
        }
        let l = Layout::new(w, h, &self.config);
        let inputs = self.reduced(target, slots, &l);
        // The network was trained on mirrored inputs too; with `flip`, the mean of its two
        // answers (log-depth, and the Laplace scale b) is the estimate. Each run holds a
        // session only while it runs, so concurrent fusions cannot deadlock on the pool.
        let ((mut log_depth, mut log_scale), mirror) = match self.flip {
            Flip::Off => (self.run(&inputs, &l, false)?, None),
            Flip::After => (self.run(&inputs, &l, false)?, Some(self.run(&inputs, &l, true)?)),
            Flip::Concurrent => {
                let (first, mirror) = rayon::join(|| self.run(&inputs, &l, false), || self.run(&inputs, &l, true));
                (first?, Some(mirror?))
            }
        };
        if let Some((mirror_depth, mirror_scale)) = mirror {
            log_depth.par_iter_mut().zip(&mirror_depth).for_each(|(a, b)| *a = 0.5 * (*a + b));
            log_scale.par_iter_mut().zip(&mirror_scale).for_each(|(a, b)| *a = (0.5 * (a.clamp(-30.0, 30.0).exp() + b.clamp(-30.0, 30.0).exp())).ln());
        }
        let tau = self.config.confidence_tau;
        let (depth, confidence) = rayon::join(
            || resize_bilinear(&log_depth, l.rw, l.rh, w, h).into_par_iter().map(|x| inputs.s * x.clamp(-30.0, 30.0).exp()).collect(),
            || resize_bilinear(&log_scale, l.rw, l.rh, w, h).into_par_iter().map(|lb| 1.0 - (-tau / lb.clamp(-30.0, 30.0).exp()).exp()).collect(),
        );
        Ok(Proposal { depth: Grid { width: w, height: h, data: depth }, confidence: Grid { width: w, height: h, data: confidence } })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn layout(w: usize, h: usize, downsample: usize) -> Layout {
        let config = FusionModelConfig {
            slots: SLOTS,
            downsample,
            pad_multiple: 4,
            confidence_tau: 0.1,
            inputs: FusionInputs { rgb: "rgb".into(), proposals: "proposals".into(), log_s: None },
            outputs: FusionOutputs { log_depth: "log_depth".into(), log_scale: "log_scale".into() },
            provenance: serde_json::Value::Null,
        };
        Layout::new(w, h, &config)
    }

    #[test]
    fn reduction_is_a_weighted_block_mean() {
        let l = layout(3, 2, 2);
        assert_eq!((l.rw, l.rh, l.pw, l.ph), (2, 1, 4, 4));
        let values = [1.0, 3.0, 10.0, 5.0, 7.0, 20.0];
        let weights = [1.0, 1.0, 0.0, 0.0, 2.0, 1.0];
        let (v, w) = reduce(&l, 2, |i| values[i], |i| weights[i]);
        assert_eq!(v, vec![(1.0 + 3.0 + 14.0) / 4.0, 20.0]);
        assert_eq!(w, vec![1.0, 0.5]);
        let mut padded = Vec::new();
        pad(&v, &l, false, false, &mut padded);
        assert_eq!(&padded[..4], &[4.5, 20.0, 0.0, 0.0]);
        assert!(padded[4..].iter().all(|&x| x == 0.0));
        let mut mirrored = Vec::new();
        pad(&v, &l, true, true, &mut mirrored);
        assert_eq!(mirrored, [[20.0, 4.5, 4.5, 4.5]; 4].concat(), "mirrored, then the new edge replicated");
    }

    #[test]
    fn sidecars_with_and_without_log_s_parse() {
        let old = r#"{"slots": 4, "downsample": 2, "pad_multiple": 16, "confidence_tau": 0.1,
            "inputs": {"rgb": "rgb", "proposals": "proposals"}, "outputs": {"log_depth": "log_depth", "log_scale": "log_scale"}}"#;
        let config: FusionModelConfig = serde_json::from_str(old).unwrap();
        assert_eq!(config.inputs.log_s, None);
        // Serialising an old config does not invent the field.
        assert!(!serde_json::to_string(&config).unwrap().contains(r#""log_s""#));
        let new = old.replace(r#""proposals": "proposals"}"#, r#""proposals": "proposals", "log_s": "ln_s"}"#);
        let config: FusionModelConfig = serde_json::from_str(&new).unwrap();
        assert_eq!(config.inputs.log_s.as_deref(), Some("ln_s"));
        let typo = old.replace(r#""proposals": "proposals"}"#, r#""proposals": "proposals", "log_scale": "ln_s"}"#);
        assert!(serde_json::from_str::<FusionModelConfig>(&typo).is_err(), "unknown input keys are rejected");
    }

    #[test]
    fn scale_is_the_median_of_confident_depth() {
        let p = Proposal {
            depth: Grid::from_vec(4, 1, vec![1.0, 2.0, 3.0, 100.0]).unwrap(),
            confidence: Grid::from_vec(4, 1, vec![0.9, 0.9, 0.9, 0.1]).unwrap(),
        };
        assert_eq!(proposal_scale(std::slice::from_ref(&p)), Some(2.0));
        assert_eq!(proposal_scale(&[]), None);
    }
}
