//! Depth fusion (paper sec. III-C): from the proposals of a target's sources to one depth
//! and confidence map.

use serde::{Deserialize, Serialize};

pub mod classical;

use crate::grid::{Grid, RgbImage};
use crate::proposal::Proposal;

/// How the proposals of a target are combined.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum FusionMode {
    /// No fusion: per pixel, the proposal with the highest confidence (the first on ties).
    #[default]
    None,
    /// Confidence-weighted log-depth average with edge-aware filling ([`classical`]).
    Classical,
}

/// Fuses the proposals (all of the target's size) into one depth and confidence map.
pub fn fuse(mode: FusionMode, target: &RgbImage, proposals: &[Proposal]) -> Proposal {
    match mode {
        FusionMode::None => best_per_pixel(proposals),
        FusionMode::Classical => classical::fuse_classical(target, proposals, &classical::ClassicalParams::default()),
    }
}

/// Per pixel, the depth and confidence of the most confident proposal.
fn best_per_pixel(proposals: &[Proposal]) -> Proposal {
    let Some(first) = proposals.first() else {
        return Proposal { depth: Grid::filled(0, 0, 0.0), confidence: Grid::filled(0, 0, 0.0) };
    };
    let mut best = first.clone();
    for p in &proposals[1..] {
        for ((d, c), (pd, pc)) in best.depth.data.iter_mut().zip(best.confidence.data.iter_mut()).zip(p.depth.data.iter().zip(&p.confidence.data)) {
            if *pc > *c {
                *d = *pd;
                *c = *pc;
            }
        }
    }
    best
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
        let f = fuse(FusionMode::None, &Grid::filled(2, 1, [0; 3]), &[a, b]);
        assert_eq!(f.depth.data, vec![1.0, 4.0]);
        assert_eq!(f.confidence.data, vec![0.9, 0.5]);
    }
}
