//! Dense flow from the patch flows (after the DIS paper, sec. 2.2): each pixel
//! takes the average of the flows of the patches that cover it, each weighted by how well
//! it explains that pixel, 1 / max(1, (r / R)^2) with r = I_s(x + u) - I_t(x) - bias
//! and R = [`RESIDUAL_SCALE`],
//! where `bias` is the patch's mean brightness difference (the search matches
//! mean-normalised patches). DIS weights by 1 / max(1, |r|); the squared, steeper
//! weight lets the patch that matches a pixel win over patches that straddle an
//! occluding edge, which otherwise spread the occluder's flow over the background.

use rayon::prelude::*;

use super::image::{Flow, floor_i, min_rows};
use super::pool::Pool;
use super::search::{Level, PatchFlow, PatchGrid};
use crate::simd::multiversion;
use super::PATCH as P;

/// Rows per parallel task.
const BAND: usize = 8;
/// Residual (grey levels) up to which a patch gets the full weight.
const RESIDUAL_SCALE: f32 = 0.5;

multiversion! {
    /// The dense flow of the rows `y0..` (as many as `u` holds).
    fn densify_band(level: &Level, grid: &PatchGrid, patches: &[PatchFlow], y0: usize, u: &mut [f32], v: &mut [f32]) {
        let w = level.target.w;
        let span = grid.xs.last().map_or(0, |&x| x + P).max(w);
        let (mut aw, mut au, mut av) = (vec![0.0f32; span], vec![0.0f32; span], vec![0.0f32; span]);
        let (src, tgt) = (&level.source, &level.target);
        let nx = grid.xs.len();
        for (r, (urow, vrow)) in u.chunks_mut(w).zip(v.chunks_mut(w)).enumerate() {
            let y = y0 + r;
            aw.fill(0.0);
            au.fill(0.0);
            av.fill(0.0);
            let first = grid.ys.partition_point(|&oy| oy + P <= y);
            for (j, _) in grid.ys.iter().enumerate().skip(first).take_while(|&(_, &oy)| oy <= y) {
                for (i, &ox) in grid.xs.iter().enumerate() {
                    let p = patches[j * nx + i];
                    let (sx, sy) = (ox as f32 + p.u, y as f32 + p.v);
                    let (ix, iy) = (floor_i(sx), floor_i(sy));
                    let (fx, fy) = (sx - ix as f32, sy - iy as f32);
                    let k = src.index(ix, iy);
                    let s0 = &src.data[k..][..P + 1];
                    let s1 = &src.data[k + src.stride..][..P + 1];
                    let t: &[f32; P] = tgt.data[tgt.index(ox as isize, y as isize)..][..P].try_into().unwrap();
                    let aw: &mut [f32; P] = (&mut aw[ox..ox + P]).try_into().unwrap();
                    let au: &mut [f32; P] = (&mut au[ox..ox + P]).try_into().unwrap();
                    let av: &mut [f32; P] = (&mut av[ox..ox + P]).try_into().unwrap();
                    for c in 0..P {
                        let top = s0[c] + fx * (s0[c + 1] - s0[c]);
                        let bottom = s1[c] + fx * (s1[c + 1] - s1[c]);
                        let d = top + fy * (bottom - top) - t[c] - p.bias;
                        let r = d * (1.0 / RESIDUAL_SCALE);
                        let wt = 1.0 / (r * r).max(1.0);
                        aw[c] += wt;
                        au[c] += wt * p.u;
                        av[c] += wt * p.v;
                    }
                }
            }
            for x in 0..w {
                let inv = 1.0 / aw[x];
                urow[x] = au[x] * inv;
                vrow[x] = av[x] * inv;
            }
        }
    }
}

/// The dense flow of `level` from its patches' flows.
pub(super) fn densify(level: &Level, grid: &PatchGrid, patches: &[PatchFlow], pool: &Pool) -> Flow {
    let (w, h) = (level.target.w, level.target.h);
    let mut flow = Flow::new(w, h, pool);
    flow.u
        .par_chunks_mut(BAND * w)
        .zip(flow.v.par_chunks_mut(BAND * w))
        .enumerate()
        .with_min_len(min_rows(BAND * w))
        .for_each(|(b, (u, v))| densify_band(level, grid, patches, b * BAND, u, v));
    flow
}
