//! Classical fusion: the baseline the network must beat and the fallback when no model is
//! loaded. Proposals are averaged in log-depth with their confidences as weights, then
//! low-confidence regions are filled edge-aware, guided by the RGB target, by normalised
//! convolution with the recursive domain-transform filter (Gastal and Oliveira,
//! "Domain Transform for Edge-Aware Image and Video Processing", SIGGRAPH 2011).

use crate::grid::{Grid, RgbImage};
use crate::proposal::Proposal;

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
    /// Summed confidence at which a pixel keeps its own average half-way.
    pub own_weight_half: f64,
}

impl Default for ClassicalParams {
    fn default() -> Self {
        ClassicalParams { min_confidence: 0.05, spatial_fraction: 0.05, range_sigma: 0.12, iterations: 3, own_weight_half: 0.5 }
    }
}

/// Fuses `proposals` (all of the target's size) into a dense depth map. The confidence is
/// the edge-aware local density of proposal confidence, in [0, 1]: 1 where confident
/// proposals cover the neighbourhood, falling towards 0 deep inside filled regions.
pub fn fuse_classical(target: &RgbImage, proposals: &[Proposal], params: &ClassicalParams) -> Proposal {
    let (w, h) = (target.width, target.height);
    let n = w * h;
    let mut log_sum = vec![0f64; n];
    let mut weight = vec![0f64; n];
    for p in proposals {
        for i in 0..n {
            let (d, c) = (p.depth.data[i], p.confidence.data[i]);
            if d > 0.0 && d.is_finite() && c >= params.min_confidence {
                log_sum[i] += c as f64 * (d as f64).ln();
                weight[i] += c as f64;
            }
        }
    }
    if weight.iter().all(|&x| x == 0.0) {
        return Proposal { depth: Grid::filled(w, h, 0.0), confidence: Grid::filled(w, h, 0.0) };
    }
    let own: Vec<f64> = log_sum.iter().zip(&weight).map(|(s, &wt)| if wt > 0.0 { s / wt } else { 0.0 }).collect();
    let transform = DomainTransform::new(target, params.range_sigma);
    let sigma_h = params.spatial_fraction * ((w * w + h * h) as f64).sqrt();
    let mut num = log_sum.clone();
    let mut den = weight.clone();
    for k in 0..params.iterations {
        // Gastal and Oliveira's schedule: the variances of the iterations sum to sigma_h^2.
        let m = params.iterations as f64;
        let sigma = sigma_h * 3f64.sqrt() * 2f64.powf(m - k as f64 - 1.0) / (4f64.powf(m) - 1.0).sqrt();
        transform.filter(&mut num, &mut den, sigma);
    }
    let mut depth = vec![0f32; n];
    let mut conf = vec![0f32; n];
    for i in 0..n {
        let filled = if den[i] > 1e-12 { num[i] / den[i] } else { own[i] };
        let alpha = weight[i] / (weight[i] + params.own_weight_half);
        depth[i] = (alpha * own[i] + (1.0 - alpha) * filled).exp() as f32;
        conf[i] = den[i].clamp(0.0, 1.0) as f32;
    }
    Proposal { depth: Grid { width: w, height: h, data: depth }, confidence: Grid { width: w, height: h, data: conf } }
}

/// The recursive edge-aware filter of the domain transform: a first-order recursive
/// filter left-right, right-left, top-down and bottom-up, whose feedback between
/// neighbours, a^(1 + (sigma_s / sigma_r) |dI|) with a = exp(-sqrt(2) / sigma_s), shrinks
/// with their colour difference. Since a^((sigma_s / sigma_r) |dI|) =
/// exp(-sqrt(2) |dI| / sigma_r) does not depend on sigma_s, it is computed once.
struct DomainTransform {
    width: usize,
    height: usize,
    /// exp(-sqrt(2) |dI| / sigma_r) between each pixel and its left / upper neighbour.
    edge_x: Vec<f64>,
    edge_y: Vec<f64>,
}

impl DomainTransform {
    fn new(image: &RgbImage, range_sigma: f64) -> Self {
        let (w, h) = (image.width, image.height);
        let edge = |a: &[u8; 3], b: &[u8; 3]| -> f64 {
            let d = a.iter().zip(b).map(|(x, y)| (*x as f64 - *y as f64).abs()).sum::<f64>() / 255.0;
            (-(2f64.sqrt()) * d / range_sigma).exp()
        };
        let mut edge_x = vec![1.0; w * h];
        let mut edge_y = vec![1.0; w * h];
        for r in 0..h {
            for c in 0..w {
                let i = r * w + c;
                if c > 0 {
                    edge_x[i] = edge(&image.data[i], &image.data[i - 1]);
                }
                if r > 0 {
                    edge_y[i] = edge(&image.data[i], &image.data[i - w]);
                }
            }
        }
        DomainTransform { width: w, height: h, edge_x, edge_y }
    }

    /// One iteration (horizontal then vertical) with spatial sigma `sigma`, in place, on
    /// both arrays.
    fn filter(&self, a: &mut [f64], b: &mut [f64], sigma: f64) {
        let base = (-(2f64.sqrt()) / sigma).exp();
        let (w, h) = (self.width, self.height);
        let mut step = |i: usize, j: usize, edge: f64| {
            let f = base * edge;
            a[i] += f * (a[j] - a[i]);
            b[i] += f * (b[j] - b[i]);
        };
        for r in 0..h {
            let row = r * w;
            for c in 1..w {
                step(row + c, row + c - 1, self.edge_x[row + c]);
            }
            for c in (0..w.saturating_sub(1)).rev() {
                step(row + c, row + c + 1, self.edge_x[row + c + 1]);
            }
        }
        for i in w..w * h {
            step(i, i - w, self.edge_y[i]);
        }
        for i in (0..w * h.saturating_sub(1)).rev() {
            step(i, i + w, self.edge_y[i + w]);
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
