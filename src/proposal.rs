//! The flow-to-depth layer: a depth proposal and its confidence from optical flow and a
//! relative pose (paper sec. III-A, eq. 3), and the gradient of the summed confidence with
//! respect to the pose that drives the refinement of eq. 4.
//!
//! For target pixel p = [c, r, 1] seen at p' = p + flow(p) in the source, with
//! M' = K_s [R | t] (R, t from T_ts):
//!
//! ```text
//! a = K_s R K_t^-1 p        b = K_s t
//! m = a_xy - a_z p'_xy      n = b_z p'_xy - b_xy      d* = m.n / m.m
//! x = d* a + b              eps = |x_xy / x_z - p'_xy|   C = exp(-eps / sigma)
//! ```
//!
//! A pixel is invalid (depth 0, confidence 0) where m.m <= 1e-12, d* <= 0, x_z <= 1e-12 or
//! the flow is not finite. All per-pixel arithmetic is f64: near the focus of expansion
//! f32 is not accurate enough.

use nalgebra::{Matrix3, Vector3};
use rayon::prelude::*;

use crate::camera::{Intrinsics, Pose};
use crate::grid::{FlowField, Grid, ScalarMap};
use crate::simd::{exp_neg, multiversion};

/// Below this m.m the triangulation is degenerate (the ray is parallel to the epipolar
/// direction, e.g. at the epipole).
const MIN_MM: f64 = 1e-12;
/// Points must lie at least this far in front of the source camera.
const MIN_SOURCE_Z: f64 = 1e-12;

/// Default confidence scale: the paper's 20 px at KITTI's 1242-px width, scaled to `width`.
pub fn default_sigma(width: usize) -> f64 {
    20.0 * width as f64 / 1242.0
}

/// Depth and confidence maps of one (target, source) pair.
#[derive(Debug, Clone, PartialEq)]
pub struct Proposal {
    pub depth: ScalarMap,
    pub confidence: ScalarMap,
}

/// The two views: target and source intrinsics and T_ts (target camera -> source camera).
#[derive(Debug, Clone, Copy)]
pub struct TwoView<'a> {
    pub k_target: &'a Intrinsics,
    pub k_source: &'a Intrinsics,
    pub t_ts: &'a Pose,
}

/// Per-image constants: a(p) = a_row(r) + a_col c with a_row(r) = A[:, 1] r + A[:, 2].
#[derive(Clone, Copy)]
struct Projection {
    a_col: [f64; 3],
    a_r: [f64; 3],
    a_1: [f64; 3],
    b: [f64; 3],
}

impl Projection {
    fn new(view: &TwoView) -> Self {
        let ks = view.k_source.matrix();
        let a = ks * view.t_ts.rotation.matrix() * view.k_target.inverse_matrix();
        let b = ks * view.t_ts.translation.vector;
        Projection { a_col: column(&a, 0), a_r: column(&a, 1), a_1: column(&a, 2), b: [b.x, b.y, b.z] }
    }

    #[inline(always)]
    fn row(&self, row: f64) -> [f64; 3] {
        std::array::from_fn(|i| self.a_r[i] * row + self.a_1[i])
    }

    /// a(p) for p = [col, row, 1], as `row(row) + a_col col` (the layer's order).
    #[inline(always)]
    fn ray(&self, col: f64, row: f64) -> [f64; 3] {
        let a_row = self.row(row);
        std::array::from_fn(|i| a_row[i] + self.a_col[i] * col)
    }
}

fn column(m: &Matrix3<f64>, j: usize) -> [f64; 3] {
    [m[(0, j)], m[(1, j)], m[(2, j)]]
}

/// The closed-form triangulation of one pixel and its intermediate terms, computed
/// without branches (so loops over pixels vectorise); `valid` says whether to use it.
struct Solved {
    m: [f64; 2],
    n: [f64; 2],
    mm: f64,
    d: f64,
    iz: f64,
    proj: [f64; 2],
    e: [f64; 2],
    eps: f64,
    valid: bool,
}

#[inline(always)]
fn solve(a: [f64; 3], b: [f64; 3], pu: f64, pv: f64) -> Solved {
    let m = [a[0] - a[2] * pu, a[1] - a[2] * pv];
    let n = [b[2] * pu - b[0], b[2] * pv - b[1]];
    let mm = m[0] * m[0] + m[1] * m[1];
    let d = (m[0] * n[0] + m[1] * n[1]) / mm;
    let x = [d * a[0] + b[0], d * a[1] + b[1], d * a[2] + b[2]];
    // Written so that NaN (unknown flow) fails every test.
    let valid = mm > MIN_MM && d > 0.0 && x[2] > MIN_SOURCE_Z;
    let iz = 1.0 / x[2];
    let proj = [x[0] * iz, x[1] * iz];
    let e = [proj[0] - pu, proj[1] - pv];
    let eps = (e[0] * e[0] + e[1] * e[1]).sqrt();
    Solved { m, n, mm, d, iz, proj, e, eps, valid }
}

/// The flow-to-depth layer over a whole image (paper eq. 3 and the confidence
/// C = exp(-eps / sigma) of sec. III-A), parallel over rows.
pub fn flow_to_depth(flow: &FlowField, view: &TwoView, sigma: f64) -> Proposal {
    let proj = Projection::new(view);
    let (w, h) = (flow.width, flow.height);
    let mut depth = vec![0f32; w * h];
    let mut conf = vec![0f32; w * h];
    if w > 0 {
        depth.par_chunks_mut(w).zip(conf.par_chunks_mut(w)).zip(flow.data.par_chunks(w)).enumerate().for_each(
            |(row, ((depth, conf), flow))| layer_row(&proj, row as f64, 1.0 / sigma, flow, depth, conf),
        );
    }
    Proposal { depth: Grid { width: w, height: h, data: depth }, confidence: Grid { width: w, height: h, data: conf } }
}

multiversion! {
    fn layer_row(proj: &Projection, row: f64, inv_sigma: f64, flow: &[[f32; 2]], depth: &mut [f32], conf: &mut [f32]) {
        let a_row = proj.row(row);
        for (col, ((uv, d_out), c_out)) in flow.iter().zip(depth.iter_mut()).zip(conf.iter_mut()).enumerate() {
            // Through i32: packed i32 -> f64 conversion vectorises, u64 -> f64 does not.
            let c = col as i32 as f64;
            let a = std::array::from_fn(|i| a_row[i] + proj.a_col[i] * c);
            let s = solve(a, proj.b, c + uv[0] as f64, row + uv[1] as f64);
            *d_out = if s.valid { s.d as f32 } else { 0.0 };
            *c_out = if s.valid { exp_neg(s.eps * inv_sigma) as f32 } else { 0.0 };
        }
    }
}

/// The layer at one pixel: (d*, eps) for target pixel (col, row) seen at
/// (col, row) + flow in the source, or `None` where the pixel is invalid.
pub fn triangulate_pixel(view: &TwoView, col: f64, row: f64, flow: [f64; 2]) -> Option<(f64, f64)> {
    let proj = Projection::new(view);
    let s = solve(proj.ray(col, row), proj.b, col + flow[0], row + flow[1]);
    s.valid.then_some((s.d, s.eps))
}

/// Which pixels the objective sums over: every `stride`-th row and column.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Sampling {
    pub stride: usize,
}

impl Sampling {
    pub const ALL: Sampling = Sampling { stride: 1 };

    /// The smallest stride that keeps at most `max_pixels` of a `width` x `height` image.
    pub fn at_most(width: usize, height: usize, max_pixels: usize) -> Sampling {
        let mut stride = 1;
        while width.div_ceil(stride) * height.div_ceil(stride) > max_pixels.max(1) {
            stride += 1;
        }
        Sampling { stride }
    }

    pub fn pixel_count(&self, width: usize, height: usize) -> usize {
        width.div_ceil(self.stride) * height.div_ceil(self.stride)
    }
}

/// The refinement objective L(T) = sum of C over pixels with d* > 0 (paper eq. 4) and its
/// exact gradient with respect to a local perturbation of T_ts:
/// `T(xi) = (Exp([w]) R, t + dt)` with xi = (dt, w), at xi = 0.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ObjectiveGradient {
    pub value: f64,
    /// dL / dt.
    pub grad_translation: Vector3<f64>,
    /// dL / dw for the left rotation perturbation Exp([w]) R.
    pub grad_rotation: Vector3<f64>,
}

impl ObjectiveGradient {
    /// (dL/dt, dL/dw) as one 6-vector.
    pub fn gradient(&self) -> [f64; 6] {
        let (t, w) = (self.grad_translation, self.grad_rotation);
        [t.x, t.y, t.z, w.x, w.y, w.z]
    }
}

/// The pixels an objective sums over, gathered once (the flow does not change while the
/// pose is refined): target coordinates and p' per pixel, structure-of-arrays, padded to a
/// whole number of lane groups with invalid pixels.
#[derive(Debug, Clone)]
pub struct PixelSample {
    col: Vec<f64>,
    row: Vec<f64>,
    pu: Vec<f64>,
    pv: Vec<f64>,
    len: usize,
}

impl PixelSample {
    pub fn new(flow: &FlowField, sampling: Sampling) -> Self {
        let n = sampling.pixel_count(flow.width, flow.height);
        let padded = n.next_multiple_of(LANES);
        let mut s = PixelSample {
            col: Vec::with_capacity(padded),
            row: Vec::with_capacity(padded),
            pu: Vec::with_capacity(padded),
            pv: Vec::with_capacity(padded),
            len: n,
        };
        for r in (0..flow.height).step_by(sampling.stride) {
            for c in (0..flow.width).step_by(sampling.stride) {
                let uv = flow.get(r, c);
                let (c, r) = (c as f64, r as f64);
                s.col.push(c);
                s.row.push(r);
                s.pu.push(c + uv[0] as f64);
                s.pv.push(r + uv[1] as f64);
            }
        }
        for v in [&mut s.col, &mut s.row] {
            v.resize(padded, 0.0);
        }
        for v in [&mut s.pu, &mut s.pv] {
            v.resize(padded, f64::NAN); // NaN flow: an invalid pixel.
        }
        s
    }

    /// Number of sampled pixels (without the padding).
    pub fn len(&self) -> usize {
        self.len
    }

    pub fn is_empty(&self) -> bool {
        self.len == 0
    }

    /// Runs `kernel` over blocks of pixels in parallel; results in block order.
    fn blocks<T: Send>(&self, kernel: impl Fn(&[f64], &[f64], &[f64], &[f64]) -> T + Sync) -> Vec<T> {
        const BLOCK: usize = 64 * LANES;
        self.col
            .par_chunks(BLOCK)
            .zip(self.row.par_chunks(BLOCK))
            .zip(self.pu.par_chunks(BLOCK).zip(self.pv.par_chunks(BLOCK)))
            .map(|((c, r), (u, v))| kernel(c, r, u, v))
            .collect()
    }
}

/// L(T) alone over the sampled pixels.
pub fn objective(pixels: &PixelSample, view: &TwoView, sigma: f64) -> f64 {
    let k = KernelConsts::new(view, sigma);
    // Summed in block order, so the result does not depend on the thread count.
    pixels.blocks(|c, r, u, v| objective_block(&k, c, r, u, v)).iter().sum()
}

/// L(T) and its exact gradient (see [`ObjectiveGradient`]) over the sampled pixels.
pub fn objective_gradient(pixels: &PixelSample, view: &TwoView, sigma: f64) -> ObjectiveGradient {
    let k = KernelConsts::new(view, sigma);
    let blocks = pixels.blocks(|c, r, u, v| gradient_block(&k, c, r, u, v));
    let total = blocks.iter().fold([0.0; 7], |acc, b| std::array::from_fn(|q| acc[q] + b[q]));
    // b = K_s t, so dL/dt = K_s^T dL/db.
    let grad_b = Vector3::new(total[4], total[5], total[6]);
    ObjectiveGradient {
        value: total[0],
        grad_translation: view.k_source.matrix().transpose() * grad_b,
        grad_rotation: Vector3::new(total[1], total[2], total[3]),
    }
}

/// Pixels per accumulator group: sums are kept per lane so that they vectorise
/// (floating-point sums cannot be reordered by the compiler).
const LANES: usize = 8;

/// Constants of the objective and gradient kernels.
struct KernelConsts {
    proj: Projection,
    /// r(p) = R K_t^-1 p, so that a = K_s r and da/dw = -K_s [r]x.
    ray: Matrix3<f64>,
    ks: Intrinsics,
    inv_sigma: f64,
}

impl KernelConsts {
    fn new(view: &TwoView, sigma: f64) -> Self {
        KernelConsts {
            proj: Projection::new(view),
            ray: view.t_ts.rotation.matrix() * view.k_target.inverse_matrix(),
            ks: *view.k_source,
            inv_sigma: 1.0 / sigma,
        }
    }
}

multiversion! {
    fn objective_block(k: &KernelConsts, col: &[f64], row: &[f64], pu: &[f64], pv: &[f64]) -> f64 {
        let mut acc = [0.0f64; LANES];
        for (((c, r), u), v) in col.chunks_exact(LANES).zip(row.chunks_exact(LANES)).zip(pu.chunks_exact(LANES)).zip(pv.chunks_exact(LANES)) {
            for j in 0..LANES {
                let s = solve(k.proj.ray(c[j], r[j]), k.proj.b, u[j], v[j]);
                acc[j] += if s.valid { exp_neg(s.eps * k.inv_sigma) } else { 0.0 };
            }
        }
        acc.iter().sum()
    }
}

multiversion! {
    /// [L, dL/dw (3), dL/db (3)] over a block of pixels.
    fn gradient_block(k: &KernelConsts, col: &[f64], row: &[f64], pu: &[f64], pv: &[f64]) -> [f64; 7] {
        let mut acc = [[0.0f64; LANES]; 7];
        let m = &k.ray;
        for (((c, r), u), v) in col.chunks_exact(LANES).zip(row.chunks_exact(LANES)).zip(pu.chunks_exact(LANES)).zip(pv.chunks_exact(LANES)) {
            for j in 0..LANES {
                let a = k.proj.ray(c[j], r[j]);
                let s = solve(a, k.proj.b, u[j], v[j]);
                let conf = exp_neg(s.eps * k.inv_sigma);
                let (ga, gb) = confidence_gradient(&s, a, u[j], v[j], conf * k.inv_sigma);
                let rp: [f64; 3] = std::array::from_fn(|i| m[(i, 0)] * c[j] + m[(i, 1)] * r[j] + m[(i, 2)]);
                let g_r = [k.ks.fx * ga[0], k.ks.fy * ga[1], k.ks.cx * ga[0] + k.ks.cy * ga[1] + ga[2]];
                let terms = [
                    conf,
                    rp[1] * g_r[2] - rp[2] * g_r[1],
                    rp[2] * g_r[0] - rp[0] * g_r[2],
                    rp[0] * g_r[1] - rp[1] * g_r[0],
                    gb[0],
                    gb[1],
                    gb[2],
                ];
                for q in 0..7 {
                    acc[q][j] += if s.valid { terms[q] } else { 0.0 };
                }
            }
        }
        std::array::from_fn(|q| acc[q].iter().sum())
    }
}

/// dC/da and dC/db for one pixel; `scale` = C / sigma. At eps = 0, where |e| has no
/// derivative, this is the zero subgradient.
#[inline(always)]
fn confidence_gradient(t: &Solved, a: [f64; 3], pu: f64, pv: f64, scale: f64) -> ([f64; 3], [f64; 3]) {
    // dC/de = -(C / sigma) e / eps, through the projection x -> x_xy / x_z.
    let inv_eps = 1.0 / t.eps.max(1e-300);
    let ge = [-scale * t.e[0] * inv_eps, -scale * t.e[1] * inv_eps];
    let gx = [ge[0] * t.iz, ge[1] * t.iz, -(ge[0] * t.proj[0] + ge[1] * t.proj[1]) * t.iz];
    // x = d a + b: the d-path, with dd/dm = (n - 2 d m) / m.m and dd/dn = m / m.m.
    let s = gx[0] * a[0] + gx[1] * a[1] + gx[2] * a[2];
    let k = [(t.n[0] - 2.0 * t.d * t.m[0]) / t.mm, (t.n[1] - 2.0 * t.d * t.m[1]) / t.mm];
    let l = [t.m[0] / t.mm, t.m[1] / t.mm];
    let ga = [t.d * gx[0] + s * k[0], t.d * gx[1] + s * k[1], t.d * gx[2] - s * (k[0] * pu + k[1] * pv)];
    let gb = [gx[0] - s * l[0], gx[1] - s * l[1], gx[2] + s * (l[0] * pu + l[1] * pv)];
    (ga, gb)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn sampling_keeps_at_most_the_budget() {
        let s = Sampling::at_most(1241, 376, 20_000);
        assert!(s.pixel_count(1241, 376) <= 20_000);
        assert!(Sampling { stride: s.stride - 1 }.pixel_count(1241, 376) > 20_000);
        assert_eq!(Sampling::at_most(10, 10, 1000), Sampling::ALL);
    }

    #[test]
    fn nan_flow_is_invalid() {
        let k = Intrinsics { fx: 100.0, fy: 100.0, cx: 2.0, cy: 2.0 };
        let pose = Pose::new(Vector3::new(-0.5, 0.0, 0.0), Vector3::zeros());
        let flow = Grid::filled(4, 4, [f32::NAN, 0.0]);
        let p = flow_to_depth(&flow, &TwoView { k_target: &k, k_source: &k, t_ts: &pose }, 20.0);
        assert!(p.depth.data.iter().chain(&p.confidence.data).all(|&v| v == 0.0));
    }

    #[test]
    fn empty_image() {
        let k = Intrinsics { fx: 100.0, fy: 100.0, cx: 2.0, cy: 2.0 };
        let pose = Pose::identity();
        let flow: FlowField = Grid { width: 0, height: 0, data: vec![] };
        let view = TwoView { k_target: &k, k_source: &k, t_ts: &pose };
        assert!(flow_to_depth(&flow, &view, 20.0).depth.is_empty());
        assert_eq!(objective(&PixelSample::new(&flow, Sampling::ALL), &view, 20.0), 0.0);
    }
}
