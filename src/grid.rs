//! Dense row-major rasters: images, depth and confidence maps, flow fields.

/// A `width` x `height` raster, element (row r, col c) at `data[r * width + c]`.
#[derive(Debug, Clone, PartialEq)]
pub struct Grid<T> {
    pub width: usize,
    pub height: usize,
    pub data: Vec<T>,
}

/// Depth (metres, 0 = no depth) or confidence in [0, 1].
pub type ScalarMap = Grid<f32>;
/// Optical flow target -> source: pixel p is seen at p + (du, dv) in the source.
pub type FlowField = Grid<[f32; 2]>;
/// 8-bit RGB image.
pub type RgbImage = Grid<[u8; 3]>;

impl<T: Clone> Grid<T> {
    pub fn filled(width: usize, height: usize, value: T) -> Self {
        Grid { width, height, data: vec![value; width * height] }
    }
}

impl<T> Grid<T> {
    /// Wraps `data`; `None` unless it holds exactly `width * height` elements.
    pub fn from_vec(width: usize, height: usize, data: Vec<T>) -> Option<Self> {
        (data.len() == width * height).then_some(Grid { width, height, data })
    }

    pub fn len(&self) -> usize {
        self.data.len()
    }

    pub fn is_empty(&self) -> bool {
        self.data.is_empty()
    }

    pub fn get(&self, row: usize, col: usize) -> &T {
        &self.data[row * self.width + col]
    }

    pub fn rows(&self) -> std::slice::Chunks<'_, T> {
        self.data.chunks(self.width.max(1))
    }

    pub fn same_size<U>(&self, other: &Grid<U>) -> bool {
        self.width == other.width && self.height == other.height
    }
}

/// One coordinate of a bilinear resize from `n_in` to `n_out` samples with half-pixel
/// centres: output `i` reads input position (i + 0.5) * n_in / n_out - 0.5, clamped.
#[derive(Debug, Clone, Copy)]
pub struct Tap {
    pub i0: usize,
    pub i1: usize,
    pub f: f32,
}

impl Tap {
    pub fn new(i: usize, n_out: usize, n_in: usize) -> Tap {
        let pos = ((i as f64 + 0.5) * n_in as f64 / n_out as f64 - 0.5).clamp(0.0, (n_in - 1) as f64);
        let i0 = pos.floor() as usize;
        Tap { i0, i1: (i0 + 1).min(n_in - 1), f: (pos - i0 as f64) as f32 }
    }
}

/// Bilinear resize (half-pixel centres, edges clamped) of a `w` x `h` plane to `nw` x `nh`.
pub fn resize_bilinear(plane: &[f32], w: usize, h: usize, nw: usize, nh: usize) -> Vec<f32> {
    let xs: Vec<Tap> = (0..nw).map(|x| Tap::new(x, nw, w)).collect();
    let mut out = Vec::with_capacity(nw * nh);
    for y in 0..nh {
        let ty = Tap::new(y, nh, h);
        let (r0, r1) = (&plane[ty.i0 * w..(ty.i0 + 1) * w], &plane[ty.i1 * w..(ty.i1 + 1) * w]);
        out.extend(xs.iter().map(|tx| {
            let top = r0[tx.i0] + (r0[tx.i1] - r0[tx.i0]) * tx.f;
            let bottom = r1[tx.i0] + (r1[tx.i1] - r1[tx.i0]) * tx.f;
            top + (bottom - top) * ty.f
        }));
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn taps_are_half_pixel_centred_and_clamped() {
        let t = Tap::new(0, 4, 8); // output 0 of 4 reads input 0.5
        assert_eq!((t.i0, t.i1, t.f), (0, 1, 0.5));
        let t = Tap::new(0, 8, 4); // output 0 of 8 reads input -0.25 -> 0
        assert_eq!((t.i0, t.i1, t.f), (0, 1, 0.0));
        let t = Tap::new(7, 8, 4); // reads 3.25 -> 3
        assert_eq!((t.i0, t.i1, t.f), (3, 3, 0.0));
        let t = Tap::new(3, 5, 5);
        assert_eq!((t.i0, t.f), (3, 0.0));
    }

    #[test]
    fn bilinear_resize_keeps_constants_and_interpolates() {
        assert_eq!(resize_bilinear(&[2.0; 6], 3, 2, 7, 5), vec![2.0; 35]);
        // 2 -> 4 samples: outputs read 0.25 * ... positions -0.25, 0.25, 0.75, 1.25 (clamped).
        assert_eq!(resize_bilinear(&[0.0, 4.0], 2, 1, 4, 1), vec![0.0, 1.0, 3.0, 4.0]);
    }
}
