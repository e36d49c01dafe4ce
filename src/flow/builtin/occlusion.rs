//! Occlusion handling by forward-backward consistency (as in Sundaram, Brox and Keutzer,
//! ECCV 2010): a target pixel whose flow leaves the image, or whose backward flow at the
//! landing point does not lead back to it, has no trustworthy match. Such pixels take
//! the flow of the nearest consistent pixel on their row, on whichever side looks more
//! like them (an occluded patch of background is more like the background than like the
//! occluder), and are then refined with smoothness alone.

use rayon::prelude::*;

use super::image::{Flow, Plane};

/// Tolerances of the consistency test |F(p) + B(p + F(p))|^2 <= REL (|F|^2 + |B|^2) + ABS.
const REL: f32 = 0.01;
const ABS: f32 = 0.5;

/// 1 where the forward flow is consistent with the backward flow, 0 where not.
pub(super) fn consistency(fwd: &Flow, bwd: &Flow) -> Vec<f32> {
    let (w, h) = (fwd.w, fwd.h);
    let (xmax, ymax) = ((w - 1) as f32, (h - 1) as f32);
    let mut mask = vec![0.0f32; w * h];
    mask.par_chunks_mut(w).enumerate().for_each(|(y, row)| {
        for (x, m) in row.iter_mut().enumerate() {
            let (u, v) = (fwd.u[y * w + x], fwd.v[y * w + x]);
            let (sx, sy) = (x as f32 + u, y as f32 + v);
            if !(sx >= 0.0 && sx <= xmax && sy >= 0.0 && sy <= ymax) {
                continue;
            }
            let [bu, bv] = bwd.sample(sx, sy);
            let (du, dv) = (u + bu, v + bv);
            let ok = du * du + dv * dv <= REL * (u * u + v * v + bu * bu + bv * bv) + ABS;
            *m = if ok { 1.0 } else { 0.0 };
        }
    });
    mask
}

/// Replaces the flow of inconsistent pixels (mask 0) by that of the nearest consistent
/// pixel to the left or right whose grey level in `target` is closer to theirs.
pub(super) fn fill(flow: &mut Flow, mask: &[f32], target: &Plane) {
    let w = flow.w;
    flow.u.par_chunks_mut(w).zip(flow.v.par_chunks_mut(w)).enumerate().for_each(|(y, (u, v))| {
        let grey = &target.data[target.index(0, y as isize)..][..w];
        let m = &mask[y * w..][..w];
        let mut x = 0;
        while x < w {
            if m[x] != 0.0 {
                x += 1;
                continue;
            }
            let start = x;
            while x < w && m[x] == 0.0 {
                x += 1;
            }
            let left = start.checked_sub(1);
            let right = (x < w).then_some(x);
            for p in start..x {
                let pick = match (left, right) {
                    (Some(l), Some(r)) => {
                        if (grey[p] - grey[l]).abs() <= (grey[p] - grey[r]).abs() { l } else { r }
                    }
                    (Some(l), None) => l,
                    (None, Some(r)) => r,
                    (None, None) => continue,
                };
                u[p] = u[pick];
                v[p] = v[pick];
            }
        }
    });
}
