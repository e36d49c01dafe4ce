//! Candidate patch flows from a pose prior. A target pixel p with inverse depth rho is
//! seen in the source at
//!
//!   p'(rho) ~ H p + rho e,   H = K_s R K_t^-1,   e = K_s t   (T_ts = [R | t]),
//!
//! so rho = 0 (infinite depth) gives the rotation-compensated flow and rho > 0 traces
//! the epipolar line. The search tries these as starting points only: the flow it
//! returns is refined freely in 2-D.

use nalgebra::{Matrix3, Vector3};

use crate::camera::Intrinsics;
use crate::flow::PosePrior;

/// The prior's geometry in the pixel coordinates of one pyramid level.
pub(super) struct LevelPrior {
    h: Matrix3<f64>,
    e: Vector3<f64>,
    /// Longest epipolar search in pixels of the level: half its larger side.
    search_len: f64,
    /// The level's last column and row: candidates must land inside the source image.
    max: [f64; 2],
}

/// Intrinsics of pyramid level `level`: its pixel x covers full-resolution pixels
/// 2^L x .. 2^L x + 2^L - 1, so its centre is at 2^L x + (2^L - 1) / 2.
fn at_level(k: &Intrinsics, level: usize) -> Intrinsics {
    let s = (1usize << level) as f64;
    let o = 0.5 * (s - 1.0);
    Intrinsics { fx: k.fx / s, fy: k.fy / s, cx: (k.cx - o) / s, cy: (k.cy - o) / s }
}

impl LevelPrior {
    /// The prior on pyramid level `level`, `w` x `h` pixels.
    pub fn new(prior: &PosePrior, level: usize, w: usize, h: usize) -> LevelPrior {
        let (kt, ks) = (at_level(&prior.k_target, level), at_level(&prior.k_source, level));
        let r = prior.t_ts.rotation.matrix();
        let hm = ks.matrix() * r * kt.inverse_matrix();
        let e = ks.matrix() * prior.t_ts.translation.vector;
        let max = [w.saturating_sub(1) as f64, h.saturating_sub(1) as f64];
        LevelPrior { h: hm, e, search_len: 0.5 * w.max(h) as f64, max }
    }

    /// Pushes the flows of target pixel (x, y) at infinite depth and, when searching, at
    /// inverse depths spaced about one pixel apart along the epipolar line, up to
    /// `search_len` pixels from the first; only those that land inside the source image
    /// (a flow into the replicated border matches weakly textured patches deceptively
    /// well, and is never a correspondence).
    pub fn candidates(&self, x: f32, y: f32, out: &mut Vec<[f32; 2]>) {
        let p = Vector3::new(x as f64, y as f64, 1.0);
        let q0 = self.h * p;
        if q0.z <= 1e-9 {
            return;
        }
        let (x0, y0) = (q0.x / q0.z, q0.y / q0.z);
        let mut push = |sx: f64, sy: f64| {
            if sx >= 0.0 && sy >= 0.0 && sx <= self.max[0] && sy <= self.max[1] {
                out.push([(sx - p.x) as f32, (sy - p.y) as f32]);
            }
        };
        push(x0, y0);
        let mut rho = 0.0;
        // One candidate per pixel of search, plus slack for the uneven spacing.
        for _ in 0..(2.0 * self.search_len) as usize {
            let q = q0 + rho * self.e;
            if q.z <= 1e-9 {
                break;
            }
            // d p' / d rho = (e_xy q_z - q_xy e_z) / q_z^2.
            let g = ((self.e.x * q.z - q.x * self.e.z).hypot(self.e.y * q.z - q.y * self.e.z)) / (q.z * q.z);
            if g < 1e-12 {
                break;
            }
            rho += 1.0 / g;
            let q = q0 + rho * self.e;
            if q.z <= 1e-9 {
                break;
            }
            let (sx, sy) = (q.x / q.z, q.y / q.z);
            if (sx - x0).hypot(sy - y0) > self.search_len {
                break;
            }
            push(sx, sy);
        }
    }
}
