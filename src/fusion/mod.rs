//! Depth fusion (paper sec. III-C): from a target's proposals to one dense depth and
//! confidence map.
//!
//! Input contract, shared by every fusion and by the network in `models/`: the RGB target
//! and [`SLOTS`] proposal slots, each a (depth, confidence) pair of the target's size.
//! Flow proposals fill the first slots in order of increasing baseline, external proposals
//! (depth from other methods) the rest; an empty slot has confidence 0 everywhere, and a
//! pixel without depth has depth 0 and confidence 0.

use serde::{Deserialize, Serialize};

pub mod classical;
pub mod onnx;

use crate::error::{Error, Result};
use crate::grid::{Grid, RgbImage};
use crate::proposal::Proposal;

/// Proposal slots of the fusion input.
pub const SLOTS: usize = 4;

/// Confidence given to an external proposal that comes without one.
pub const DEFAULT_EXTERNAL_CONFIDENCE: f32 = 0.5;

/// Which fusion combines a request's proposals.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum FusionMode {
    /// No fusion: per pixel, the proposal with the highest confidence (the first on ties).
    None,
    /// Confidence-weighted log-depth average with edge-aware filling ([`classical`]).
    Classical,
    /// The fusion network ([`onnx`]), where a model is loaded.
    Onnx,
}

/// A way to fuse proposal slots into one dense depth map with its confidence.
pub trait Fusion: Send + Sync {
    fn mode(&self) -> FusionMode;
    /// `slots` (at most [`SLOTS`], all of the target's size) in the slot order above.
    fn fuse(&self, target: &RgbImage, slots: &[Proposal]) -> Result<Proposal>;
}

/// The fusions a process has: the two classical ones always, the network when its model
/// is loaded; requests pick one by [`FusionMode`] or get the default.
pub struct Fusions {
    classical: classical::ClassicalFusion,
    network: Option<onnx::OnnxFusion>,
}

impl Fusions {
    pub fn new(network: Option<onnx::OnnxFusion>) -> Self {
        Fusions { classical: classical::ClassicalFusion::default(), network }
    }

    /// The network when loaded, else classical fusion.
    pub fn default_mode(&self) -> FusionMode {
        if self.network.is_some() { FusionMode::Onnx } else { FusionMode::Classical }
    }

    pub fn network(&self) -> Option<&onnx::OnnxFusion> {
        self.network.as_ref()
    }

    pub fn get(&self, mode: Option<FusionMode>) -> Result<&dyn Fusion> {
        Ok(match mode.unwrap_or_else(|| self.default_mode()) {
            FusionMode::None => &BestProposal,
            FusionMode::Classical => &self.classical,
            FusionMode::Onnx => match &self.network {
                Some(n) => n,
                None => return Err(Error::invalid("options.fusion", "onnx fusion was asked for but no fusion model is loaded")),
            },
        })
    }
}

/// `none`: per pixel, the depth and confidence of the most confident proposal.
pub struct BestProposal;

impl Fusion for BestProposal {
    fn mode(&self) -> FusionMode {
        FusionMode::None
    }

    fn fuse(&self, target: &RgbImage, slots: &[Proposal]) -> Result<Proposal> {
        let (w, h) = (target.width, target.height);
        let mut best = Proposal { depth: Grid::filled(w, h, 0.0), confidence: Grid::filled(w, h, 0.0) };
        for p in slots {
            for ((d, c), (pd, pc)) in best.depth.data.iter_mut().zip(best.confidence.data.iter_mut()).zip(p.depth.data.iter().zip(&p.confidence.data)) {
                if *pd > 0.0 && (*d == 0.0 || *pc > *c) {
                    *d = *pd;
                    *c = *pc;
                }
            }
        }
        Ok(best)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn proposal(depth: Vec<f32>, conf: Vec<f32>) -> Proposal {
        Proposal { depth: Grid::from_vec(2, 1, depth).unwrap(), confidence: Grid::from_vec(2, 1, conf).unwrap() }
    }

    #[test]
    fn most_confident_proposal_wins_each_pixel() {
        let a = proposal(vec![1.0, 2.0], vec![0.9, 0.1]);
        let b = proposal(vec![3.0, 4.0], vec![0.9, 0.5]);
        let f = BestProposal.fuse(&Grid::filled(2, 1, [0; 3]), &[a, b]).unwrap();
        assert_eq!(f.depth.data, vec![1.0, 4.0]);
        assert_eq!(f.confidence.data, vec![0.9, 0.5]);
    }

    #[test]
    fn onnx_without_a_model_is_a_clear_error() {
        let fusions = Fusions::new(None);
        assert_eq!(fusions.default_mode(), FusionMode::Classical);
        let e = fusions.get(Some(FusionMode::Onnx)).err().unwrap().to_string();
        assert!(e.contains("no fusion model is loaded"), "{e}");
        assert_eq!(fusions.get(None).unwrap().mode(), FusionMode::Classical);
    }
}
