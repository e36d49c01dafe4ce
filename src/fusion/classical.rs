//! Classical fusion: the baseline the network must beat and the fallback when no model is
//! loaded. Proposals are averaged in log-depth with their confidences as weights, then
//! low-confidence regions are filled edge-aware, guided by the RGB target, by normalised
//! convolution with the recursive domain-transform filter (Gastal and Oliveira,
//! "Domain Transform for Edge-Aware Image and Video Processing", SIGGRAPH 2011).

use super::{Fusion, FusionMode};
use crate::error::Result;
use crate::grid::{Grid, RgbImage};
use crate::proposal::Proposal;
use rayon::prelude::*;

/// [`fuse_classical`] as a [`Fusion`].
#[derive(Debug, Clone, Copy, Default)]
pub struct ClassicalFusion {
    pub params: ClassicalParams,
}

impl Fusion for ClassicalFusion {
    fn mode(&self) -> FusionMode {
        FusionMode::Classical
    }

    fn fuse(&self, target: &RgbImage, slots: &[Proposal]) -> Result<Proposal> {
        Ok(fuse_classical(target, slots, &self.params))
    }
}

/// Tuning of the classical fusion.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ClassicalParams {
    /// Proposal pixels below this confidence are ignored.
    pub min_confidence: f32,
    /// Spatial reach of the filling, as a fraction of the image diagonal.
    pub spatial_fraction: f64,
    /// Colour edge scale (RGB in [0, 1], L1 over channels).
    pub range_sigma: f64,
    /// Filter iterations (each with a smaller spatial sigma).
    pub iterations: usize,
    /// Summed weight at which a pixel keeps its own average half-way.
    pub own_weight_half: f64,
    /// A proposal pixel's weight is its confidence to this power.
    pub confidence_power: f32,
}

impl Default for ClassicalParams {
    fn default() -> Self {
        ClassicalParams { min_confidence: 0.05, spatial_fraction: 0.05, range_sigma: 0.12, iterations: 3, own_weight_half: 0.5, confidence_power: 4.0 }
    }
}

/// Fuses `proposals` (all of the target's size) into a dense depth map. The confidence is
/// the edge-aware local density of proposal weight (confidence^power), mapped back to
/// confidence units and capped at 1: c where one proposal of confidence c covers the
/// neighbourhood, more where several do, falling towards 0 deep inside filled regions.
pub fn fuse_classical(target: &RgbImage, proposals: &[Proposal], params: &ClassicalParams) -> Proposal {
    let (w, h) = (target.width, target.height);
    let n = w * h;
    // Per pixel (sum of c ln d, sum of c): filtered together as pairs.
    let mut sums = vec![[0f32; 2]; n];
    for p in proposals {
        sums.par_iter_mut().zip(p.depth.data.par_iter().zip(&p.confidence.data)).for_each(|(s, (&d, &c))| {
            if d > 0.0 && d.is_finite() && c >= params.min_confidence {
                let weight = c.powf(params.confidence_power);
                s[0] += weight * d.ln();
                s[1] += weight;
            }
        });
    }
    if sums.iter().all(|s| s[1] == 0.0) {
        return Proposal { depth: Grid::filled(w, h, 0.0), confidence: Grid::filled(w, h, 0.0) };
    }
    let own = sums.clone();
    let transform = DomainTransform::new(target, params.range_sigma);
    let sigma_h = params.spatial_fraction * ((w * w + h * h) as f64).sqrt();
    for k in 0..params.iterations {
        // Gastal and Oliveira's schedule: the variances of the iterations sum to sigma_h^2.
        let m = params.iterations as f64;
        let sigma = sigma_h * 3f64.sqrt() * 2f64.powf(m - k as f64 - 1.0) / (4f64.powf(m) - 1.0).sqrt();
        transform.filter(&mut sums, sigma as f32);
    }
    let half = params.own_weight_half as f32;
    let power = params.confidence_power;
    let (depth, conf): (Vec<f32>, Vec<f32>) = own
        .par_iter()
        .zip(&sums)
        .map(|(o, f)| {
            let own_log = if o[1] > 0.0 { o[0] / o[1] } else { 0.0 };
            let filled = if f[1] > 1e-12 { f[0] / f[1] } else { own_log };
            let alpha = o[1] / (o[1] + half);
            // The filtered weight back in confidence units (one proposal of confidence c
            // everywhere gives c).
            ((alpha * own_log + (1.0 - alpha) * filled).exp(), f[1].max(0.0).powf(1.0 / power).min(1.0))
        })
        .unzip();
    Proposal { depth: Grid { width: w, height: h, data: depth }, confidence: Grid { width: w, height: h, data: conf } }
}

/// The recursive edge-aware filter of the domain transform: a first-order recursive
/// filter left-right, right-left, top-down and bottom-up, whose feedback between
/// neighbours, a^(1 + (sigma_s / sigma_r) |dI|) with a = exp(-sqrt(2) / sigma_s), shrinks
/// with their colour difference. Since a^((sigma_s / sigma_r) |dI|) =
/// exp(-sqrt(2) |dI| / sigma_r) does not depend on sigma_s, it is computed once.
struct DomainTransform {
    width: usize,
    /// exp(-sqrt(2) |dI| / sigma_r) between each pixel and its left / upper neighbour.
    edge_x: Vec<f32>,
    edge_y: Vec<f32>,
}

impl DomainTransform {
    fn new(image: &RgbImage, range_sigma: f64) -> Self {
        let w = image.width;
        let k = -(2f32.sqrt()) / (255.0 * range_sigma as f32);
        let edge = |a: &[u8; 3], b: &[u8; 3]| -> f32 {
            let d: f32 = a.iter().zip(b).map(|(x, y)| (*x as f32 - *y as f32).abs()).sum();
            (k * d).exp()
        };
        let n = image.data.len();
        let edge_x = (0..n).into_par_iter().map(|i| if i % w > 0 { edge(&image.data[i], &image.data[i - 1]) } else { 1.0 }).collect();
        let edge_y = (0..n).into_par_iter().map(|i| if i >= w { edge(&image.data[i], &image.data[i - w]) } else { 1.0 }).collect();
        DomainTransform { width: w, edge_x, edge_y }
    }

    /// One iteration (horizontal then vertical) with spatial sigma `sigma`, in place.
    fn filter(&self, values: &mut [[f32; 2]], sigma: f32) {
        let base = (-(2f32.sqrt()) / sigma).exp();
        let w = self.width;
        let step = |v: &mut [f32; 2], from: [f32; 2], edge: f32| {
            let f = base * edge;
            v[0] += f * (from[0] - v[0]);
            v[1] += f * (from[1] - v[1]);
        };
        // Rows are independent left-right and right-left.
        values.par_chunks_mut(w).zip(self.edge_x.par_chunks(w)).for_each(|(row, edges)| {
            for c in 1..row.len() {
                let from = row[c - 1];
                step(&mut row[c], from, edges[c]);
            }
            for c in (0..row.len().saturating_sub(1)).rev() {
                let from = row[c + 1];
                step(&mut row[c], from, edges[c + 1]);
            }
        });
        // Top-down and bottom-up, a whole row at a time (independent across columns).
        let rows = values.len() / w.max(1);
        for r in 1..rows {
            let (above, below) = values.split_at_mut(r * w);
            for ((v, from), &e) in below[..w].iter_mut().zip(&above[(r - 1) * w..]).zip(&self.edge_y[r * w..(r + 1) * w]) {
                step(v, *from, e);
            }
        }
        for r in (0..rows.saturating_sub(1)).rev() {
            let (upper, lower) = values.split_at_mut((r + 1) * w);
            for ((v, from), &e) in upper[r * w..].iter_mut().zip(&lower[..w]).zip(&self.edge_y[(r + 1) * w..(r + 2) * w]) {
                step(v, *from, e);
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn flat(w: usize, h: usize, depth: f32, conf: f32) -> Proposal {
        Proposal { depth: Grid::filled(w, h, depth), confidence: Grid::filled(w, h, conf) }
    }

    #[test]
    fn agreeing_proposals_give_their_depth_everywhere() {
        let image = Grid::filled(16, 8, [90u8, 90, 90]);
        let mut p = flat(16, 8, 4.0, 0.9);
        for c in 0..16 {
            p.depth.data[3 * 16 + c] = 0.0; // a hole row
            p.confidence.data[3 * 16 + c] = 0.0;
        }
        let f = fuse_classical(&image, &[p], &ClassicalParams::default());
        assert!(f.depth.data.iter().all(|&d| (d - 4.0).abs() < 1e-4), "{:?}", f.depth.data);
        assert!(f.confidence.data[0] > 0.8 && f.confidence.data[3 * 16] < f.confidence.data[0]);
    }

    #[test]
    fn log_average_weights_by_confidence() {
        let image = Grid::filled(4, 4, [0u8; 3]);
        let f = fuse_classical(&image, &[flat(4, 4, 2.0, 1.0), flat(4, 4, 8.0, 1.0)], &ClassicalParams::default());
        assert!(f.depth.data.iter().all(|&d| (d - 4.0).abs() < 1e-4));
    }

    #[test]
    fn filling_does_not_cross_colour_edges() {
        // Left half dark at 2 m, right half bright with no proposal but a far column at the
        // right border: the hole next to the edge takes its depth from its own side.
        let (w, h) = (40, 10);
        let mut image = Grid::filled(w, h, [20u8; 3]);
        let mut p = flat(w, h, 0.0, 0.0);
        for r in 0..h {
            for c in 0..w {
                let i = r * w + c;
                if c >= 20 {
                    image.data[i] = [230; 3];
                }
                if c < 20 {
                    p.depth.data[i] = 2.0;
                    p.confidence.data[i] = 1.0;
                } else if c == w - 1 {
                    p.depth.data[i] = 10.0;
                    p.confidence.data[i] = 1.0;
                }
            }
        }
        let f = fuse_classical(&image, &[p], &ClassicalParams::default());
        let just_right = f.depth.data[5 * w + 21];
        assert!(just_right > 8.0, "the hole right of the edge took {just_right} m");
    }

    #[test]
    fn no_proposal_at_all_gives_no_depth() {
        let f = fuse_classical(&Grid::filled(3, 3, [0u8; 3]), &[flat(3, 3, 0.0, 0.0)], &ClassicalParams::default());
        assert!(f.depth.data.iter().all(|&d| d == 0.0));
    }
}
