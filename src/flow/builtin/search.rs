//! Sparse patch flow: inverse-compositional search of PATCH x PATCH patches on a regular
//! grid (DIS paper, sec. 2.1), each started from the best of several candidate
//! flows (the coarser level's flow, its already-searched neighbours, pose-prior guesses).

use rayon::prelude::*;

use super::image::{Plane, floor_i};
use super::pool::Pool;
use super::PATCH as P;

const N: f32 = (P * P) as f32;
const INV_N: f32 = 1.0 / N;
/// Damping of the patch Hessian, relative to its trace.
const RIDGE: f32 = 0.5;
/// Damping floor per pixel (grey levels squared per pixel squared).
const RIDGE_FLOOR: f32 = 1e-2;

/// Patch origins along one axis: every `stride` pixels, plus one flush with the far edge
/// so that every pixel is covered; a single patch at 0 when the side is below PATCH.
pub(super) fn origins(len: usize, stride: usize) -> Vec<usize> {
    if len <= P {
        return vec![0];
    }
    let mut o: Vec<usize> = (0..).map(|i| i * stride).take_while(|&o| o + P <= len).collect();
    if o.last().is_some_and(|&last| last + P < len) {
        o.push(len - P);
    }
    o
}

/// The images of one pyramid level: the target, its gradients and the source, all with
/// the same size and border.
pub(super) struct Level {
    pub target: Plane,
    pub gx: Plane,
    pub gy: Plane,
    pub source: Plane,
}

impl Level {
    pub fn recycle(self, pool: &Pool) {
        for p in [self.target, self.gx, self.gy, self.source] {
            pool.give(p.data);
        }
    }
}

/// The patch grid of one level.
pub(super) struct PatchGrid {
    pub xs: Vec<usize>,
    pub ys: Vec<usize>,
}

impl PatchGrid {
    pub fn new(w: usize, h: usize, stride: usize) -> PatchGrid {
        PatchGrid { xs: origins(w, stride), ys: origins(h, stride) }
    }
}

/// One patch's flow and the mean of (warped source - target) over the patch at that flow.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub(super) struct PatchFlow {
    pub u: f32,
    pub v: f32,
    pub bias: f32,
}

#[derive(Debug, Clone, Copy)]
pub(super) struct SearchParams {
    /// Gradient-descent iterations per patch (split between the two passes when
    /// propagating).
    pub iterations: usize,
    /// DIS's spatial propagation: a forward and a backward sweep that also try the
    /// neighbouring patches' flows as starting points.
    pub propagation: bool,
}

/// Per-patch constants of the inverse-compositional search.
struct Template {
    /// Index of the patch's top-left pixel in the target plane (and gradient planes).
    index: usize,
    ox: f32,
    oy: f32,
    sgx: f32,
    sgy: f32,
    /// Inverse of the mean-normalised Gauss-Newton Hessian: [xx, xy, yy].
    inv: [f32; 3],
    /// Flow bounds keeping the warped patch inside the source's padded extent.
    lo: [f32; 2],
    hi: [f32; 2],
}

/// Sums over the patch of d = warped source - target: sum d, sum d^2, sum d gx, sum d gy.
#[derive(Debug, Clone, Copy)]
struct Eval {
    d: f32,
    d2: f32,
    dgx: f32,
    dgy: f32,
}

impl Eval {
    /// Sum of squared mean-normalised differences.
    #[inline(always)]
    fn cost(&self) -> f32 {
        self.d2 - self.d * self.d * INV_N
    }
}

/// Sum of the 8 lanes as ((a0 + a4) + (a2 + a6)) + ((a1 + a5) + (a3 + a7)), the order
/// of the AVX2 reduction in [`evaluate_avx2`].
#[inline(always)]
fn hsum(a: &[f32; P]) -> f32 {
    let h4: [f32; 4] = std::array::from_fn(|i| a[i] + a[i + 4]);
    let h2 = [h4[0] + h4[2], h4[1] + h4[3]];
    h2[0] + h2[1]
}

#[inline(always)]
fn template(level: &Level, ox: usize, oy: usize) -> Template {
    let t = &level.target;
    let index = t.index(ox as isize, oy as isize);
    let (mut sx, mut sy, mut sxx, mut sxy, mut syy) = ([0.0f32; P], [0.0f32; P], [0.0f32; P], [0.0f32; P], [0.0f32; P]);
    for r in 0..P {
        let gx: &[f32; P] = level.gx.data[index + r * t.stride..][..P].try_into().unwrap();
        let gy: &[f32; P] = level.gy.data[index + r * t.stride..][..P].try_into().unwrap();
        for c in 0..P {
            sx[c] += gx[c];
            sy[c] += gy[c];
            sxx[c] += gx[c] * gx[c];
            sxy[c] += gx[c] * gy[c];
            syy[c] += gy[c] * gy[c];
        }
    }
    let (sgx, sgy) = (hsum(&sx), hsum(&sy));
    // Levenberg-Marquardt damping: a ridge of half the gradient energy (plus a floor for
    // flat patches) shortens the steps along weakly textured directions, where plain
    // Gauss-Newton jumps to distant false matches (repetitive facades, aperture).
    let ridge = RIDGE_FLOOR * N + RIDGE * (hsum(&sxx) + hsum(&syy));
    let hxx = hsum(&sxx) - sgx * sgx * INV_N + ridge;
    let hxy = hsum(&sxy) - sgx * sgy * INV_N;
    let hyy = hsum(&syy) - sgy * sgy * INV_N + ridge;
    let det = hxx * hyy - hxy * hxy;
    let inv = [hyy / det, -hxy / det, hxx / det];
    let s = &level.source;
    let lo = [-(s.pad as f32) - ox as f32, -(s.pad as f32) - oy as f32];
    let hi = [(s.w + s.pad - P - 1) as f32 - ox as f32, (s.h + s.pad - P - 1) as f32 - oy as f32];
    Template { index, ox: ox as f32, oy: oy as f32, sgx, sgy, inv, lo, hi }
}

/// Where the warped patch starts in the source plane, and the bilinear weights.
#[inline(always)]
fn warp_origin(level: &Level, t: &Template, u: f32, v: f32) -> (usize, f32, f32) {
    let (x, y) = (t.ox + u, t.oy + v);
    let (ix, iy) = (floor_i(x), floor_i(y));
    (level.source.index(ix, iy), x - ix as f32, y - iy as f32)
}

/// Evaluates the patch at flow (u, v), which must lie within the template's bounds.
#[inline(always)]
fn evaluate(level: &Level, t: &Template, u: f32, v: f32) -> Eval {
    let (base, fx, fy) = warp_origin(level, t, u, v);
    let (st, tst) = (level.source.stride, level.target.stride);
    let src = &level.source.data[base..base + P * st + P + 1];
    let hrow = |r: usize| -> [f32; P] {
        let s = &src[r * st..][..P + 1];
        std::array::from_fn(|c| s[c] + fx * (s[c + 1] - s[c]))
    };
    let (mut ad, mut ad2, mut agx, mut agy) = ([0.0f32; P], [0.0f32; P], [0.0f32; P], [0.0f32; P]);
    let mut top = hrow(0);
    for r in 0..P {
        let bottom = hrow(r + 1);
        let i = t.index + r * tst;
        let tr = &level.target.data[i..][..P];
        let (gx, gy) = (&level.gx.data[i..][..P], &level.gy.data[i..][..P]);
        for c in 0..P {
            let d = (top[c] + fy * (bottom[c] - top[c])) - tr[c];
            ad[c] += d;
            ad2[c] += d * d;
            agx[c] += d * gx[c];
            agy[c] += d * gy[c];
        }
        top = bottom;
    }
    Eval { d: hsum(&ad), d2: hsum(&ad2), dgx: hsum(&agx), dgy: hsum(&agy) }
}

/// [`evaluate`] with AVX2 intrinsics: one register per patch row, the same operations in
/// the same order, so the same result bit for bit.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
#[inline]
fn evaluate_avx2(level: &Level, t: &Template, u: f32, v: f32) -> Eval {
    use std::arch::x86_64::*;
    const _: () = assert!(P == 8, "one AVX register per patch row");
    let (base, fx, fy) = warp_origin(level, t, u, v);
    let (st, tst) = (level.source.stride, level.target.stride);
    // Bounds are checked here once; the loads below stay inside these slices.
    let src = &level.source.data[base..base + P * st + P + 1];
    let span = (P - 1) * tst + P;
    let (tr, gx, gy) = (
        &level.target.data[t.index..t.index + span],
        &level.gx.data[t.index..t.index + span],
        &level.gy.data[t.index..t.index + span],
    );
    let (fxv, fyv) = (_mm256_set1_ps(fx), _mm256_set1_ps(fy));
    // SAFETY: every load reads 8 floats at an offset r * stride + {0, 1} (source, r <= P)
    // or r * stride (target, r < P), inside the slices bounds-checked above.
    let hrow = |r: usize| unsafe {
        let a = _mm256_loadu_ps(src.as_ptr().add(r * st));
        let b = _mm256_loadu_ps(src.as_ptr().add(r * st + 1));
        _mm256_add_ps(a, _mm256_mul_ps(fxv, _mm256_sub_ps(b, a)))
    };
    let (mut ad, mut ad2, mut agx, mut agy) = (_mm256_setzero_ps(), _mm256_setzero_ps(), _mm256_setzero_ps(), _mm256_setzero_ps());
    let mut top = hrow(0);
    for r in 0..P {
        let bottom = hrow(r + 1);
        let o = r * tst;
        // SAFETY: see above.
        let (tv, gxv, gyv) = unsafe {
            (_mm256_loadu_ps(tr.as_ptr().add(o)), _mm256_loadu_ps(gx.as_ptr().add(o)), _mm256_loadu_ps(gy.as_ptr().add(o)))
        };
        let d = _mm256_sub_ps(_mm256_add_ps(top, _mm256_mul_ps(fyv, _mm256_sub_ps(bottom, top))), tv);
        ad = _mm256_add_ps(ad, d);
        ad2 = _mm256_add_ps(ad2, _mm256_mul_ps(d, d));
        agx = _mm256_add_ps(agx, _mm256_mul_ps(d, gxv));
        agy = _mm256_add_ps(agy, _mm256_mul_ps(d, gyv));
        top = bottom;
    }
    let hsum = |a: __m256| {
        let h4 = _mm_add_ps(_mm256_castps256_ps128(a), _mm256_extractf128_ps(a, 1));
        let h2 = _mm_add_ps(h4, _mm_movehl_ps(h4, h4));
        _mm_cvtss_f32(_mm_add_ss(h2, _mm_shuffle_ps(h2, h2, 1)))
    };
    Eval { d: hsum(ad), d2: hsum(ad2), dgx: hsum(agx), dgy: hsum(agy) }
}

/// The patch evaluation of one instruction set.
trait Kernel {
    fn evaluate(level: &Level, t: &Template, u: f32, v: f32) -> Eval;
}

struct Portable;

impl Kernel for Portable {
    #[inline(always)]
    fn evaluate(level: &Level, t: &Template, u: f32, v: f32) -> Eval {
        evaluate(level, t, u, v)
    }
}

#[cfg(target_arch = "x86_64")]
struct Avx2;

#[cfg(target_arch = "x86_64")]
impl Kernel for Avx2 {
    #[inline(always)]
    fn evaluate(level: &Level, t: &Template, u: f32, v: f32) -> Eval {
        // SAFETY: `Avx2` is only used by `search_stripe` after checking the CPU has AVX2.
        unsafe { evaluate_avx2(level, t, u, v) }
    }
}

#[inline(always)]
fn clamp_flow(t: &Template, f: [f32; 2]) -> [f32; 2] {
    [f[0].max(t.lo[0]).min(t.hi[0]), f[1].max(t.lo[1]).min(t.hi[1])]
}

/// The lowest-cost candidate (the first on ties), clamped to the bounds, with its sums.
#[inline(always)]
fn best_start<K: Kernel>(level: &Level, t: &Template, candidates: &[[f32; 2]]) -> ([f32; 2], Eval) {
    let mut best: Option<([f32; 2], Eval)> = None;
    for &c in candidates {
        let c = clamp_flow(t, c);
        if let Some((b, _)) = best {
            // Candidates within 1/20 px of the best one add nothing.
            if (c[0] - b[0]).abs() < 0.05 && (c[1] - b[1]).abs() < 0.05 {
                continue;
            }
        }
        let e = K::evaluate(level, t, c[0], c[1]);
        if best.is_none_or(|(_, be)| e.cost() < be.cost()) {
            best = Some((c, e));
        }
    }
    best.expect("at least one candidate")
}

/// Inverse-compositional Gauss-Newton descent from `start`; returns the lowest-cost flow
/// it visited.
#[inline(always)]
fn descend<K: Kernel>(level: &Level, t: &Template, start: [f32; 2], e0: Eval, iterations: usize) -> PatchFlow {
    let ([mut u, mut v], mut e) = (start, e0);
    let (mut best, mut best_e) = ([u, v], e0);
    for _ in 0..iterations {
        let bx = e.dgx - e.d * t.sgx * INV_N;
        let by = e.dgy - e.d * t.sgy * INV_N;
        let du = t.inv[0] * bx + t.inv[1] * by;
        let dv = t.inv[1] * bx + t.inv[2] * by;
        [u, v] = clamp_flow(t, [u - du, v - dv]);
        e = K::evaluate(level, t, u, v);
        if e.cost() < best_e.cost() {
            (best, best_e) = ([u, v], e);
        }
        // Converged: the step is below 1/100 px.
        if du * du + dv * dv < 1e-4 {
            break;
        }
    }
    PatchFlow { u: best[0], v: best[1], bias: best_e.d * INV_N }
}

/// Candidate starting flows of the patch centred at (x, y): pushes at least one.
pub(super) type Candidates<'a> = &'a (dyn Fn(f32, f32, &mut Vec<[f32; 2]>) + Sync);

/// Searches the patch rows `row0..row0 + out.len() / nx` of the grid into `out`.
#[inline(always)]
fn search_stripe_with<K: Kernel>(level: &Level, grid: &PatchGrid, params: &SearchParams, candidates: Candidates<'_>, row0: usize, out: &mut [PatchFlow]) {
    let nx = grid.xs.len();
    let rows = out.len() / nx;
    let half = (P as f32 - 1.0) * 0.5;
    let mut templates: Vec<Template> = Vec::with_capacity(rows * nx);
    for k in 0..rows * nx {
        templates.push(template(level, grid.xs[k % nx], grid.ys[row0 + k / nx]));
    }
    let mut buf: Vec<[f32; 2]> = Vec::with_capacity(64);
    let (forward, backward) = if params.propagation {
        (params.iterations.div_ceil(2), params.iterations / 2)
    } else {
        (params.iterations, 0)
    };
    for k in 0..rows * nx {
        let t = &templates[k];
        buf.clear();
        candidates(t.ox + half, t.oy + half, &mut buf);
        if params.propagation {
            if k % nx > 0 {
                buf.push([out[k - 1].u, out[k - 1].v]);
            }
            if k >= nx {
                buf.push([out[k - nx].u, out[k - nx].v]);
            }
        }
        let (start, e) = best_start::<K>(level, t, &buf);
        out[k] = descend::<K>(level, t, start, e, forward);
    }
    if params.propagation {
        for k in (0..rows * nx).rev() {
            let t = &templates[k];
            buf.clear();
            buf.push([out[k].u, out[k].v]);
            if k % nx + 1 < nx {
                buf.push([out[k + 1].u, out[k + 1].v]);
            }
            if k + nx < rows * nx {
                buf.push([out[k + nx].u, out[k + nx].v]);
            }
            let (start, e) = best_start::<K>(level, t, &buf);
            out[k] = descend::<K>(level, t, start, e, backward);
        }
    }
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
fn search_stripe_avx2(level: &Level, grid: &PatchGrid, params: &SearchParams, candidates: Candidates<'_>, row0: usize, out: &mut [PatchFlow]) {
    search_stripe_with::<Avx2>(level, grid, params, candidates, row0, out);
}

fn search_stripe(level: &Level, grid: &PatchGrid, params: &SearchParams, candidates: Candidates<'_>, row0: usize, out: &mut [PatchFlow]) {
    #[cfg(target_arch = "x86_64")]
    if crate::simd::has_avx2() {
        // SAFETY: the CPU supports AVX2, checked just above.
        return unsafe { search_stripe_avx2(level, grid, params, candidates, row0, out) };
    }
    search_stripe_with::<Portable>(level, grid, params, candidates, row0, out);
}

/// Flow of every patch of `grid`, row-major. The grid is cut into stripes of patch rows
/// by its size alone (never by the thread count), so the result is the same whatever
/// the number of threads.
pub(super) fn search(level: &Level, grid: &PatchGrid, params: &SearchParams, candidates: Candidates<'_>) -> Vec<PatchFlow> {
    let (nx, ny) = (grid.xs.len(), grid.ys.len());
    let stripe_rows = ny.div_ceil(16).max(3);
    let mut out = vec![PatchFlow::default(); nx * ny];
    out.par_chunks_mut(stripe_rows * nx)
        .enumerate()
        .for_each(|(s, chunk)| search_stripe(level, grid, params, candidates, s * stripe_rows, chunk));
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A level whose planes hold pseudo-random grey levels.
    fn random_level(w: usize, h: usize) -> Level {
        let pool = Pool::default();
        let mut state = 7u32;
        let mut plane = || {
            let mut p = Plane::new(w, h, 2 * P, &pool);
            for v in &mut p.data {
                state = state.wrapping_mul(1664525).wrapping_add(1013904223);
                *v = (state >> 8) as f32 / (1u32 << 24) as f32 * 255.0;
            }
            p
        };
        Level { target: plane(), gx: plane(), gy: plane(), source: plane() }
    }

    #[test]
    fn avx2_evaluation_is_bit_identical_to_the_portable_one() {
        if !crate::simd::has_avx2() {
            return;
        }
        let level = random_level(40, 30);
        for (ox, oy) in [(0, 0), (13, 7), (32, 22)] {
            let t = template(&level, ox, oy);
            for (u, v) in [(0.0, 0.0), (-3.3, 1.7), (5.01, -2.99), (t.lo[0], t.hi[1])] {
                let a = evaluate(&level, &t, u, v);
                // SAFETY: AVX2 is available (checked above).
                let b = unsafe { evaluate_avx2(&level, &t, u, v) };
                let bits = |e: Eval| [e.d.to_bits(), e.d2.to_bits(), e.dgx.to_bits(), e.dgy.to_bits()];
                assert_eq!(bits(a), bits(b), "patch ({ox}, {oy}) flow ({u}, {v})");
            }
        }
    }

    #[test]
    fn origins_cover_every_pixel() {
        assert_eq!(origins(5, 4), [0]);
        assert_eq!(origins(8, 4), [0]);
        assert_eq!(origins(17, 4), [0, 4, 8, 9]);
        assert_eq!(origins(16, 4), [0, 4, 8]);
    }
}
