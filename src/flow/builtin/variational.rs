//! Variational refinement of a dense flow (DIS paper, sec. 2.3, after Brox et
//! al., ECCV 2004): one warp of the source by the current flow, then the increment
//! (du, dv) minimising
//!
//!   E = sum_p delta Psi(e_I^2) + gamma Psi(e_Gx^2 + e_Gy^2) + alpha Psi(|grad U|^2 + |grad V|^2)
//!
//! where e_I is the linearised brightness-constancy residual and e_Gx, e_Gy those of
//! gradient constancy, each normalised by the local gradient magnitude, U = u + du,
//! V = v + dv, and Psi(s^2) = sqrt(s^2 + eps^2). Lagged-nonlinearity fixed-point
//! iterations, each a few sweeps of red-black SOR. The smoothness between two neighbours
//! is weighted down across image edges. Pixels whose warped position leaves the source
//! image get no data term (occluded by the image border), only smoothness.
//!
//! Red-black storage: the pixels of each colour ((x + y) even = red) are packed per row,
//! so each half-sweep is a contiguous, vectorisable loop whose reads (the other colour)
//! and writes (this colour) are disjoint: rows run in parallel with results independent
//! of the thread count.

use rayon::prelude::*;

use super::image::{Flow, Plane, min_rows};
use super::pool::Pool;
use super::search::Level;
use crate::simd::multiversion;

#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RefineParams {
    /// Fixed-point (robust weight) iterations; 0 skips the refinement.
    pub fixed_point_iterations: usize,
    /// SOR sweeps per fixed-point iteration.
    pub sor_iterations: usize,
    /// Smoothness weight.
    pub alpha: f32,
    /// Gradient-constancy weight (0 leaves the term out).
    pub gamma: f32,
    /// Brightness-constancy weight.
    pub delta: f32,
    /// SOR over-relaxation factor, in (0, 2).
    pub omega: f32,
    /// Edge-aware smoothness: the weight between neighbours whose target grey levels
    /// differ by d is 1 / (1 + (d / edge)^2), so flow edges settle on image edges.
    pub edge: f32,
}

/// Squared regulariser of the gradient normalisation (grey levels 0-255).
const ZETA2: f32 = 1.0;
/// Squared Charbonnier epsilon of the data terms (pixels).
const EPS2_DATA: f32 = 1e-4;
/// Squared Charbonnier epsilon of the smoothness term (pixels per pixel).
const EPS2_SMOOTH: f32 = 1e-6;
/// Keeps the per-pixel systems of isolated pixels without data invertible.
const EPS_DIAG: f32 = 1e-6;

// Channels of a packed row block.
const U: usize = 0; // current flow
const V: usize = 1;
const U0: usize = 2; // flow at the warp
const V0: usize = 3;
const WR: usize = 4; // smoothness weight of the edge to the right neighbour
const WD: usize = 5; // ... and to the one below
const A11: usize = 6; // per-pixel data system
const A12: usize = 7;
const A22: usize = 8;
const C1: usize = 9;
const C2: usize = 10;
const MR: usize = 11; // 1 where the right neighbour exists
const MD: usize = 12; // 1 where the one below exists
const K: usize = 13; // 9 normalised data coefficients: brightness (3), x-gradient (3), y-gradient (3)
const CHANNELS: usize = K + 9;

/// The pixels of one colour, row blocks of CHANNELS channels of `stride` floats. Row y's
/// block is at y + 1 (blocks 0 and h + 1 are zero borders), pixel j of a row at index
/// j + 1 (indices 0 and >= n + 1 are zero borders).
struct Packed {
    stride: usize,
    data: Vec<f32>,
}

impl Packed {
    /// Buffers from `pool`, with zero border rows and columns (the rest is written by
    /// the setup before it is read).
    fn new(w: usize, h: usize, pool: &Pool) -> Packed {
        let stride = w.div_ceil(2) + 2;
        let mut data = pool.take((h + 2) * CHANNELS * stride);
        let block = CHANNELS * stride;
        data[..block].fill(0.0);
        data[(h + 1) * block..].fill(0.0);
        for row in data.chunks_exact_mut(stride) {
            row[0] = 0.0;
            row[stride - 1] = 0.0;
        }
        Packed { stride, data }
    }

    fn block_len(&self) -> usize {
        CHANNELS * self.stride
    }

    fn block(&self, y: usize) -> &[f32] {
        &self.data[(y + 1) * self.block_len()..][..self.block_len()]
    }

    /// Mutable row blocks of rows 0..h, in order.
    fn rows_mut(&mut self, h: usize) -> rayon::slice::ChunksMut<'_, f32> {
        let b = self.block_len();
        self.data[b..(h + 1) * b].par_chunks_mut(b)
    }
}

/// Column of the first pixel of `colour` (0 red, 1 black) in row y.
#[inline(always)]
fn first_x(colour: usize, y: usize) -> usize {
    (y + colour) & 1
}

#[inline(always)]
fn ch(block: &[f32], c: usize, stride: usize) -> &[f32] {
    &block[c * stride..(c + 1) * stride]
}

/// Dense per-row inputs of the packed channels, in the order of the channels from U.
const ROW_CHANNELS: [usize; 15] = [U, V, U0, V0, MR, MD, K, K + 1, K + 2, K + 3, K + 4, K + 5, K + 6, K + 7, K + 8];

multiversion! {
    /// Computes the packed channels of row y for all pixels into `dense` (ROW_CHANNELS
    /// rows of w floats): flows, edge-aware neighbour weights and the normalised data
    /// coefficients (zero where the warped position leaves the source image).
    fn setup_dense_row(dense: &mut [f32], y: usize, t: &Plane, warped: &Plane, flow: &Flow, mask: Option<&[f32]>, edge: f32) {
        let (w, h) = (flow.w, flow.h);
        fn row(p: &Plane, y: usize, dy: isize, w: usize) -> &[f32] {
            &p.data[p.index(-1, y as isize + dy)..][..w + 2]
        }
        let (tu, tm, td) = (row(t, y, -1, w), row(t, y, 0, w), row(t, y, 1, w));
        let (wu, wm, wd) = (row(warped, y, -1, w), row(warped, y, 0, w), row(warped, y, 1, w));
        let (u, v) = (&flow.u[y * w..][..w], &flow.v[y * w..][..w]);
        let mut out = dense.chunks_exact_mut(w);
        let mut next = || out.next().expect("ROW_CHANNELS rows");
        let (ou, ov, ou0, ov0, mr, md) = (next(), next(), next(), next(), next(), next());
        let k: [&mut [f32]; 9] = std::array::from_fn(|_| next());
        let [k0, k1, k2, k3, k4, k5, k6, k7, k8] = k;
        let inv_edge2 = 1.0 / (edge * edge);
        let (xmax, ymax) = ((w - 1) as f32, (h - 1) as f32);
        let down = if y + 1 < h { 1.0 } else { 0.0 };
        for x in 0..w {
            let (l, c, r) = (x, x + 1, x + 2);
            ou[x] = u[x];
            ov[x] = v[x];
            ou0[x] = u[x];
            ov0[x] = v[x];
            let gr = tm[r] - tm[c];
            let gd = td[c] - tm[c];
            mr[x] = if x + 1 < w { 1.0 / (1.0 + gr * gr * inv_edge2) } else { 0.0 };
            md[x] = down / (1.0 + gd * gd * inv_edge2);
            let (sx, sy) = (x as f32 + u[x], y as f32 + v[x]);
            let inside = if sx >= 0.0 && sx <= xmax && sy >= 0.0 && sy <= ymax { 1.0 } else { 0.0 };
            let inside = match mask {
                Some(m) => inside * m[x],
                None => inside,
            };
            let (wx, wy) = (0.5 * (wm[r] - wm[l]), 0.5 * (wd[c] - wu[c]));
            let (tx, ty) = (0.5 * (tm[r] - tm[l]), 0.5 * (td[c] - tu[c]));
            let wxx = wm[r] - 2.0 * wm[c] + wm[l];
            let txx = tm[r] - 2.0 * tm[c] + tm[l];
            let wyy = wd[c] - 2.0 * wm[c] + wu[c];
            let tyy = td[c] - 2.0 * tm[c] + tu[c];
            let wxy = 0.25 * ((wd[r] - wd[l]) - (wu[r] - wu[l]));
            let txy = 0.25 * ((td[r] - td[l]) - (tu[r] - tu[l]));
            let (ix, iy, iz) = (0.5 * (wx + tx), 0.5 * (wy + ty), wm[c] - tm[c]);
            let (ixx, ixy, iyy) = (0.5 * (wxx + txx), 0.5 * (wxy + txy), 0.5 * (wyy + tyy));
            let (ixz, iyz) = (wx - tx, wy - ty);
            let bi = inside / (ix * ix + iy * iy + ZETA2).sqrt();
            let bx = inside / (ixx * ixx + ixy * ixy + ZETA2).sqrt();
            let by = inside / (ixy * ixy + iyy * iyy + ZETA2).sqrt();
            k0[x] = ix * bi;
            k1[x] = iy * bi;
            k2[x] = iz * bi;
            k3[x] = ixx * bx;
            k4[x] = ixy * bx;
            k5[x] = ixz * bx;
            k6[x] = ixy * by;
            k7[x] = iyy * by;
            k8[x] = iyz * by;
        }
    }
}

/// Scatters a dense row (see [`setup_dense_row`]) into the packed blocks of both colours.
fn pack_row(dense: &[f32], w: usize, y: usize, red: &mut [f32], black: &mut [f32], stride: usize) {
    for (colour, block) in [red, black].into_iter().enumerate() {
        let x0 = first_x(colour, y);
        for (i, &c) in ROW_CHANNELS.iter().enumerate() {
            let src = &dense[i * w..(i + 1) * w];
            let dst = &mut block[c * stride + 1..(c + 1) * stride - 1];
            for (j, d) in dst.iter_mut().enumerate() {
                *d = src.get(2 * j + x0).copied().unwrap_or(0.0);
            }
        }
    }
}

multiversion! {
    /// Robust weights of one row of one colour: the smoothness edge weights from the
    /// current flow and the per-pixel data system. `own_uv` holds the row's flow channels
    /// and `block` its channels from U0 on; `mid` and `down` the other colour's flow
    /// channels in this row and the next. `shift` is the offset of the right neighbour in
    /// the other colour's row (index j + shift + 1).
    fn weights_row(own_uv: &[f32], block: &mut [f32], mid: &[f32], down: &[f32], stride: usize, shift: usize, p: &RefineParams) {
        let n = stride - 2;
        let (head, rest) = block.split_at_mut((WR - U0) * stride);
        let (wrd, rest) = rest.split_at_mut(2 * stride);
        let (wr, wd) = wrd.split_at_mut(stride);
        let (sys, rest) = rest.split_at_mut(5 * stride);
        let (u, v) = (&own_uv[U * stride + 1..][..n], &own_uv[V * stride + 1..][..n]);
        let (u0, v0) = (&head[1..][..n], &head[(V0 - U0) * stride + 1..][..n]);
        // `rest` starts at channel MR.
        let mr = &rest[1..][..n];
        let md = &rest[(MD - MR) * stride + 1..][..n];
        let kc = |c: usize| &rest[(K + c - MR) * stride + 1..][..n];
        let (k0, k1, k2, k3, k4, k5, k6, k7, k8) = (kc(0), kc(1), kc(2), kc(3), kc(4), kc(5), kc(6), kc(7), kc(8));
        let ur = &ch(mid, U, stride)[shift + 1..][..n];
        let vr = &ch(mid, V, stride)[shift + 1..][..n];
        let ud = &ch(down, U, stride)[1..][..n];
        let vd = &ch(down, V, stride)[1..][..n];
        let (wr, wd) = (&mut wr[1..][..n], &mut wd[1..][..n]);
        let (a11, rest) = sys.split_at_mut(stride);
        let (a12, rest) = rest.split_at_mut(stride);
        let (a22, rest) = rest.split_at_mut(stride);
        let (c1, c2) = rest.split_at_mut(stride);
        let (a11, a12, a22) = (&mut a11[1..][..n], &mut a12[1..][..n], &mut a22[1..][..n]);
        let (c1, c2) = (&mut c1[1..][..n], &mut c2[1..][..n]);
        for j in 0..n {
            let ux = (ur[j] - u[j]) * mr[j];
            let uy = (ud[j] - u[j]) * md[j];
            let vx = (vr[j] - v[j]) * mr[j];
            let vy = (vd[j] - v[j]) * md[j];
            let ps = p.alpha / (ux * ux + uy * uy + vx * vx + vy * vy + EPS2_SMOOTH).sqrt();
            wr[j] = ps * mr[j];
            wd[j] = ps * md[j];
            let (du, dv) = (u[j] - u0[j], v[j] - v0[j]);
            let ei = k0[j] * du + k1[j] * dv + k2[j];
            let pi = p.delta / (ei * ei + EPS2_DATA).sqrt();
            let ex = k3[j] * du + k4[j] * dv + k5[j];
            let ey = k6[j] * du + k7[j] * dv + k8[j];
            let pg = p.gamma / (ex * ex + ey * ey + EPS2_DATA).sqrt();
            let s11 = pi * k0[j] * k0[j] + pg * (k3[j] * k3[j] + k6[j] * k6[j]);
            let s12 = pi * k0[j] * k1[j] + pg * (k3[j] * k4[j] + k6[j] * k7[j]);
            let s22 = pi * k1[j] * k1[j] + pg * (k4[j] * k4[j] + k7[j] * k7[j]);
            let b1 = -(pi * k0[j] * k2[j] + pg * (k3[j] * k5[j] + k6[j] * k8[j]));
            let b2 = -(pi * k1[j] * k2[j] + pg * (k4[j] * k5[j] + k7[j] * k8[j]));
            a11[j] = s11;
            a12[j] = s12;
            a22[j] = s22;
            c1[j] = b1 + s11 * u0[j] + s12 * v0[j];
            c2[j] = b2 + s12 * u0[j] + s22 * v0[j];
        }
    }
}

multiversion! {
    /// One SOR half-sweep over the pixels of one colour in a row: each pixel solves its
    /// 2x2 system given its neighbours (the other colour), u first, then v. `shift`: the
    /// left neighbour is the other row's index j + shift, the right one j + shift + 1.
    fn sor_row(block: &mut [f32], up: &[f32], mid: &[f32], down: &[f32], stride: usize, shift: usize, omega: f32) {
        let n = stride - 2;
        let (uv, rest) = block.split_at_mut(2 * stride);
        let (uc, vc) = uv.split_at_mut(stride);
        let (uc, vc) = (&mut uc[1..][..n], &mut vc[1..][..n]);
        let own = |c: usize| &rest[(c - U0) * stride + 1..][..n];
        let (wr, wd, a11, a12, a22, c1, c2) = (own(WR), own(WD), own(A11), own(A12), own(A22), own(C1), own(C2));
        let wl = &ch(mid, WR, stride)[shift..][..n];
        let wu = &ch(up, WD, stride)[1..][..n];
        let (ul, ur) = (&ch(mid, U, stride)[shift..][..n], &ch(mid, U, stride)[shift + 1..][..n]);
        let (vl, vr) = (&ch(mid, V, stride)[shift..][..n], &ch(mid, V, stride)[shift + 1..][..n]);
        let (uu, vu) = (&ch(up, U, stride)[1..][..n], &ch(up, V, stride)[1..][..n]);
        let (ud, vd) = (&ch(down, U, stride)[1..][..n], &ch(down, V, stride)[1..][..n]);
        for j in 0..n {
            let sw = wl[j] + wr[j] + wu[j] + wd[j];
            let su = wl[j] * ul[j] + wr[j] * ur[j] + wu[j] * uu[j] + wd[j] * ud[j];
            let sv = wl[j] * vl[j] + wr[j] * vr[j] + wu[j] * vu[j] + wd[j] * vd[j];
            let u_gs = (c1[j] - a12[j] * vc[j] + su) / (a11[j] + sw + EPS_DIAG);
            let u = uc[j] + omega * (u_gs - uc[j]);
            uc[j] = u;
            let v_gs = (c2[j] - a12[j] * u + sv) / (a22[j] + sw + EPS_DIAG);
            vc[j] += omega * (v_gs - vc[j]);
        }
    }
}

/// Offset of the right neighbour (in the other colour's packed row) of the pixels of
/// `colour` in row y: the left one is at j + shift, the right one at j + shift + 1.
#[inline(always)]
fn shift(colour: usize, y: usize) -> usize {
    first_x(colour, y)
}

/// Each row block of `packed` split into its flow channels (U, V), shared, and the rest
/// (from U0 on), writable.
fn split_flows(packed: &mut Packed) -> (Vec<&[f32]>, Vec<&mut [f32]>) {
    let (stride, b) = (packed.stride, packed.block_len());
    packed
        .data
        .chunks_exact_mut(b)
        .map(|block| {
            let (uv, rest) = block.split_at_mut(2 * stride);
            (&*uv, rest)
        })
        .unzip()
}

/// The robust weights of both colours: each reads only the flows (its own and the other
/// colour's), which neither changes, so both colours run in one parallel pass.
fn weights_pass(red: &mut Packed, black: &mut Packed, h: usize, p: &RefineParams) {
    let stride = red.stride;
    let (red_uv, red_rest) = split_flows(red);
    let (black_uv, black_rest) = split_flows(black);
    // Row y is block y + 1; blocks 0 and h + 1 are the zero borders.
    let rows = red_rest.into_iter().zip(black_rest).enumerate().skip(1).take(h);
    rows.collect::<Vec<_>>().into_par_iter().with_min_len(min_rows(stride)).for_each(|(b, (r, k))| {
        let y = b - 1;
        weights_row(red_uv[b], r, black_uv[b], black_uv[b + 1], stride, shift(0, y), p);
        weights_row(black_uv[b], k, red_uv[b], red_uv[b + 1], stride, shift(1, y), p);
    });
}

fn sor_pass(this: &mut Packed, other: &Packed, h: usize, colour: usize, omega: f32) {
    let stride = this.stride;
    this.rows_mut(h).enumerate().with_min_len(min_rows(2 * stride)).for_each(|(y, block)| {
        let up = &other.data[y * other.block_len()..][..other.block_len()];
        sor_row(block, up, other.block(y), other.block(y + 1), stride, shift(colour, y), omega);
    });
}

/// Refines `flow` (the dense flow of `level`) in place; `data_mask` (per pixel, 0 or 1)
/// switches the data terms off where it is 0.
pub(super) fn refine(level: &Level, p: &RefineParams, flow: &mut Flow, data_mask: Option<&[f32]>, pool: &Pool) {
    if p.fixed_point_iterations == 0 {
        return;
    }
    let (w, h) = (flow.w, flow.h);
    let src = &level.source;
    let mut warped = Plane::new(w, h, 1, pool);
    let ws = warped.stride;
    warped.data[ws..(h + 1) * ws].par_chunks_mut(ws).enumerate().with_min_len(min_rows(w)).for_each(|(y, row)| {
        for x in 0..w {
            row[x + 1] = src.sample(x as f32 + flow.u[y * w + x], y as f32 + flow.v[y * w + x]);
        }
    });
    fill_border_1(&mut warped);
    let mut colours = [Packed::new(w, h, pool), Packed::new(w, h, pool)];
    let stride = colours[0].stride;
    {
        let [red, black] = &mut colours;
        red.rows_mut(h).zip(black.rows_mut(h)).enumerate().with_min_len(min_rows(w)).for_each_init(
            || vec![0.0f32; ROW_CHANNELS.len() * w],
            |dense, (y, (r, b))| {
                let mask = data_mask.map(|m| &m[y * w..(y + 1) * w]);
                setup_dense_row(dense, y, &level.target, &warped, flow, mask, p.edge);
                pack_row(dense, w, y, r, b, stride);
            },
        );
    }
    let [red, black] = &mut colours;
    for _ in 0..p.fixed_point_iterations {
        weights_pass(red, black, h, p);
        for _ in 0..p.sor_iterations {
            sor_pass(red, black, h, 0, p.omega);
            sor_pass(black, red, h, 1, p.omega);
        }
    }
    let packed_colours = &colours;
    flow.u.par_chunks_mut(w).zip(flow.v.par_chunks_mut(w)).enumerate().with_min_len(min_rows(w)).for_each(|(y, (u, v))| {
        for (colour, packed) in packed_colours.iter().enumerate() {
            let b = packed.block(y);
            let (pu, pv) = (ch(b, U, packed.stride), ch(b, V, packed.stride));
            for (j, x) in (first_x(colour, y)..w).step_by(2).enumerate() {
                u[x] = pu[j + 1];
                v[x] = pv[j + 1];
            }
        }
    });
    pool.give(warped.data);
    let [red, black] = colours;
    pool.give(red.data);
    pool.give(black.data);
}

/// Replicates the outermost pixels into a border of width 1.
fn fill_border_1(p: &mut Plane) {
    let (w, h, s) = (p.w, p.h, p.stride);
    for y in 1..=h {
        p.data[y * s] = p.data[y * s + 1];
        p.data[y * s + w + 1] = p.data[y * s + w];
    }
    p.data.copy_within(s..2 * s, 0);
    p.data.copy_within(h * s..(h + 1) * s, (h + 1) * s);
}
