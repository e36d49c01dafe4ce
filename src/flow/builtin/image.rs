//! Grey f32 rasters with replicated borders, their pyramids and gradients, and bilinear
//! sampling and upsampling.

use rayon::prelude::*;

use super::pool::Pool;
use crate::simd::multiversion;
use crate::grid::{FlowField, Grid, RgbImage};

/// A single-channel f32 raster of `w` x `h` pixels with a border of `pad` pixels on each
/// side that replicates the outermost pixels: pixel (x, y), for x in -pad..w+pad and
/// y in -pad..h+pad, is `data[(y + pad) * stride + x + pad]`.
#[derive(Debug, Clone)]
pub(super) struct Plane {
    pub w: usize,
    pub h: usize,
    pub pad: usize,
    pub stride: usize,
    pub data: Vec<f32>,
}

/// Grey level of RGB (ITU-R BT.601 weights, as OpenCV's RGB-to-grey).
#[inline(always)]
fn grey(r: f32, g: f32, b: f32) -> f32 {
    0.299 * r + 0.587 * g + 0.114 * b
}

multiversion! {
    /// One row of the half-resolution grey image: the grey level of each 2x2 block of
    /// the RGB rows `r0` and `r1`.
    fn grey_half_row(r0: &[[u8; 3]], r1: &[[u8; 3]], row: &mut [f32]) {
        let (r0, r1) = (&r0[..2 * row.len()], &r1[..2 * row.len()]);
        for (x, o) in row.iter_mut().enumerate() {
            let (a, b, c, d) = (r0[2 * x], r0[2 * x + 1], r1[2 * x], r1[2 * x + 1]);
            let sum = |i: usize| (a[i] as u16 + b[i] as u16 + c[i] as u16 + d[i] as u16) as f32;
            *o = 0.25 * grey(sum(0), sum(1), sum(2));
        }
    }
}

/// Pixels below which a parallel task is not worth splitting further.
const MIN_TASK_PIXELS: usize = 8192;

/// The fewest rows of `w` pixels per parallel task, so that small pyramid levels run in
/// few tasks instead of paying the scheduling cost per row.
pub(super) fn min_rows(w: usize) -> usize {
    (MIN_TASK_PIXELS / w.max(1)).max(1)
}

/// `x.floor()` as an integer, without a libm call on targets lacking SSE4.1.
#[inline(always)]
pub(super) fn floor_i(x: f32) -> isize {
    let i = x as isize;
    if (i as f32) > x { i - 1 } else { i }
}

impl Plane {
    /// A plane from `pool`, contents unspecified.
    pub fn new(w: usize, h: usize, pad: usize, pool: &Pool) -> Plane {
        let stride = w + 2 * pad;
        Plane { w, h, pad, stride, data: pool.take(stride * (h + 2 * pad)) }
    }

    /// Index of pixel (x, y) in `data`; x and y may lie in the border.
    #[inline(always)]
    pub fn index(&self, x: isize, y: isize) -> usize {
        (y + self.pad as isize) as usize * self.stride + (x + self.pad as isize) as usize
    }

    /// Sets the interior from `f(y, row)` (rows in parallel), then the border.
    fn fill(w: usize, h: usize, pad: usize, pool: &Pool, f: impl Fn(usize, &mut [f32]) + Sync) -> Plane {
        let mut plane = Plane::new(w, h, pad, pool);
        let stride = plane.stride;
        plane.data[pad * stride..(pad + h) * stride]
            .par_chunks_mut(stride)
            .enumerate()
            .with_min_len(min_rows(w))
            .for_each(|(y, row)| f(y, &mut row[pad..pad + w]));
        plane.replicate_border();
        plane
    }

    fn replicate_border(&mut self) {
        let (w, h, pad, stride) = (self.w, self.h, self.pad, self.stride);
        for row in self.data[pad * stride..(pad + h) * stride].chunks_mut(stride) {
            let (left, right) = (row[pad], row[pad + w - 1]);
            row[..pad].fill(left);
            row[pad + w..].fill(right);
        }
        let (top, rest) = self.data.split_at_mut(pad * stride);
        let first = &rest[..stride];
        top.chunks_mut(stride).for_each(|row| row.copy_from_slice(first));
        let (body, bottom) = self.data.split_at_mut((pad + h) * stride);
        let last = &body[(pad + h - 1) * stride..];
        bottom.chunks_mut(stride).for_each(|row| row.copy_from_slice(last));
    }

    /// Grey level of `image` at pyramid level `level` (0 or 1: level 1 averages 2x2 blocks,
    /// dropping an odd last row or column).
    pub fn grey(image: &RgbImage, level: usize, pad: usize, pool: &Pool) -> Plane {
        let iw = image.width;
        if level == 0 {
            return Plane::fill(iw, image.height, pad, pool, |y, row| {
                for (o, &[r, g, b]) in row.iter_mut().zip(&image.data[y * iw..(y + 1) * iw]) {
                    *o = grey(r as f32, g as f32, b as f32);
                }
            });
        }
        debug_assert_eq!(level, 1);
        Plane::fill(iw / 2, image.height / 2, pad, pool, |y, row| {
            grey_half_row(&image.data[2 * y * iw..(2 * y + 1) * iw], &image.data[(2 * y + 1) * iw..(2 * y + 2) * iw], row);
        })
    }

    /// The next pyramid level: 2x2 block averages, floor(w/2) x floor(h/2) (w, h >= 2).
    pub fn downsample(&self, pool: &Pool) -> Plane {
        Plane::fill(self.w / 2, self.h / 2, self.pad, pool, |y, row| {
            let r0 = &self.data[self.index(0, 2 * y as isize)..][..2 * row.len()];
            let r1 = &self.data[self.index(0, 2 * y as isize + 1)..][..2 * row.len()];
            for (x, o) in row.iter_mut().enumerate() {
                *o = 0.25 * ((r0[2 * x] + r0[2 * x + 1]) + (r1[2 * x] + r1[2 * x + 1]));
            }
        })
    }

    /// Central-difference gradients (d/dx, d/dy) over the whole padded extent (one-sided
    /// at its outer edge), in the same layout as `self`.
    pub fn gradients(&self, pool: &Pool) -> (Plane, Plane) {
        let (stride, rows) = (self.stride, self.data.len() / self.stride);
        let mut gx = Plane { data: pool.take(self.data.len()), ..*self };
        let mut gy = Plane { data: pool.take(self.data.len()), ..*self };
        let min = min_rows(stride);
        gx.data.par_chunks_mut(stride).zip(gy.data.par_chunks_mut(stride)).enumerate().with_min_len(min).for_each(|(y, (ox, oy))| {
            let row = &self.data[y * stride..(y + 1) * stride];
            let up = &self.data[y.saturating_sub(1) * stride..][..stride];
            let down = &self.data[(y + 1).min(rows - 1) * stride..][..stride];
            for x in 0..stride {
                let (l, r) = (row[x.saturating_sub(1)], row[(x + 1).min(stride - 1)]);
                ox[x] = 0.5 * (r - l);
                oy[x] = 0.5 * (down[x] - up[x]);
            }
        });
        (gx, gy)
    }

    /// Bilinear value at (x, y), the position clamped into the padded extent.
    #[inline(always)]
    pub fn sample(&self, x: f32, y: f32) -> f32 {
        let lo = -(self.pad as f32);
        let x = x.max(lo).min((self.w + self.pad) as f32 - 2.0);
        let y = y.max(lo).min((self.h + self.pad) as f32 - 2.0);
        let (ix, iy) = (floor_i(x), floor_i(y));
        let (fx, fy) = (x - ix as f32, y - iy as f32);
        let i = self.index(ix, iy);
        let d = &self.data;
        let top = d[i] + fx * (d[i + 1] - d[i]);
        let bottom = d[i + self.stride] + fx * (d[i + self.stride + 1] - d[i + self.stride]);
        top + fy * (bottom - top)
    }
}

/// A dense flow at one pyramid level, components in separate row-major planes.
#[derive(Debug, Clone)]
pub(super) struct Flow {
    pub w: usize,
    pub h: usize,
    pub u: Vec<f32>,
    pub v: Vec<f32>,
}

impl Flow {
    /// Bilinear flow at (x, y), clamped to the raster.
    #[inline(always)]
    pub fn sample(&self, x: f32, y: f32) -> [f32; 2] {
        let x = x.max(0.0).min((self.w - 1) as f32);
        let y = y.max(0.0).min((self.h - 1) as f32);
        let (ix, iy) = (floor_i(x) as usize, floor_i(y) as usize);
        let (fx, fy) = (x - ix as f32, y - iy as f32);
        let (ix1, iy1) = ((ix + 1).min(self.w - 1), (iy + 1).min(self.h - 1));
        let at = |c: &[f32]| {
            let top = c[iy * self.w + ix] + fx * (c[iy * self.w + ix1] - c[iy * self.w + ix]);
            let bottom = c[iy1 * self.w + ix] + fx * (c[iy1 * self.w + ix1] - c[iy1 * self.w + ix]);
            top + fy * (bottom - top)
        };
        [at(&self.u), at(&self.v)]
    }

    /// The flow at full resolution `w` x `h` from this one at pyramid level `level`:
    /// bilinear upsampling (pixel centres of level L sit at 2^L x + (2^L - 1) / 2 in
    /// full-resolution pixels) times 2^L.
    pub fn upsample(&self, level: usize, w: usize, h: usize) -> FlowField {
        let f = (1usize << level) as f32;
        let offset = 0.5 * (f - 1.0);
        let coords = |n: usize, len: usize| -> Vec<(usize, usize, f32)> {
            (0..n)
                .map(|i| {
                    let c = ((i as f32 - offset) / f).max(0.0).min((len - 1) as f32);
                    let c0 = floor_i(c) as usize;
                    (c0, (c0 + 1).min(len - 1), c - c0 as f32)
                })
                .collect()
        };
        let (cols, rows) = (coords(w, self.w), coords(h, self.h));
        // Output rows between the same two coarse rows share their horizontal
        // interpolation: bands of consecutive rows with equal (y0, y1).
        let mut bands: Vec<(usize, usize)> = Vec::new();
        for (y, r) in rows.iter().enumerate() {
            match bands.last_mut() {
                Some((start, end)) if rows[*start].0 == r.0 && rows[*start].1 == r.1 => *end = y + 1,
                _ => bands.push((y, y + 1)),
            }
        }
        let mut out = vec![[0.0f32; 2]; w * h];
        let mut chunks: Vec<(usize, &mut [[f32; 2]])> = Vec::with_capacity(bands.len());
        let mut rest = out.as_mut_slice();
        for &(start, end) in &bands {
            let (band, tail) = rest.split_at_mut((end - start) * w);
            chunks.push((start, band));
            rest = tail;
        }
        let scratch = || vec![0.0f32; 4 * w];
        chunks.into_par_iter().with_min_len(min_rows(4 * w)).for_each_init(scratch, |buf, (start, band)| {
            let (y0, y1, _) = rows[start];
            let (u0, rest) = buf.split_at_mut(w);
            let (u1, rest) = rest.split_at_mut(w);
            let (v0, v1) = rest.split_at_mut(w);
            for (out, c, y) in [(&mut *u0, &self.u, y0), (&mut *u1, &self.u, y1), (&mut *v0, &self.v, y0), (&mut *v1, &self.v, y1)] {
                let row = &c[y * self.w..][..self.w];
                for (o, &(x0, x1, fx)) in out.iter_mut().zip(&cols) {
                    *o = f * (row[x0] + fx * (row[x1] - row[x0]));
                }
            }
            for (r, row) in band.chunks_mut(w).enumerate() {
                let fy = rows[start + r].2;
                for x in 0..w {
                    row[x] = [u0[x] + fy * (u1[x] - u0[x]), v0[x] + fy * (v1[x] - v0[x])];
                }
            }
        });
        Grid { width: w, height: h, data: out }
    }

    /// A flow from `pool`, contents unspecified.
    pub fn new(w: usize, h: usize, pool: &Pool) -> Flow {
        Flow { w, h, u: pool.take(w * h), v: pool.take(w * h) }
    }

    pub fn to_field(&self) -> FlowField {
        let data = self.u.iter().zip(&self.v).map(|(&u, &v)| [u, v]).collect();
        Grid { width: self.w, height: self.h, data }
    }

    pub fn recycle(self, pool: &Pool) {
        pool.give(self.u);
        pool.give(self.v);
    }
}
