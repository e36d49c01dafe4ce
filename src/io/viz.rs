//! Colourised previews of depth maps and flow fields (8-bit RGB, encode with
//! [`super::image::encode_png_rgb`]).
//!
//! Depth: the TURBO colormap (Mikhailov, Google 2019) over inverse depth, near = warm
//! (red), far = cool (blue); no depth (0, negative, NaN, inf) is black. Only TURBO's
//! 0.05..0.95 part is used: its ends are nearly black and would pass for "no depth". Flow: the
//! Middlebury colour wheel (Baker et al., IJCV 2011; 55 colours, RY=15, YG=6, GC=4,
//! CB=11, BM=13, MR=6): hue = direction (right = red, down = orange-yellow, left =
//! cyan-blue, up = violet), saturation = magnitude / max magnitude (zero flow is white, flow
//! beyond the maximum is darkened to 75%); unknown (NaN or inf) flow is black.

use std::f32::consts::PI;

use crate::grid::{FlowField, Grid, RgbImage, ScalarMap};

/// Lower and upper percentiles of valid inverse depth that span the default colour range.
const ROBUST_PERCENTILES: (f64, f64) = (0.02, 0.98);
/// The part of TURBO used, far end first.
const TURBO_SPAN: (f64, f64) = (0.05, 0.95);

/// Inverse depth of a pixel that has a depth.
fn inverse_depth(depth: f32) -> Option<f32> {
    let inverse = 1.0 / depth;
    (inverse.is_finite() && inverse > 0.0).then_some(inverse)
}

/// The value at `fraction` of the sorted `values` (nearest rank).
fn percentile(sorted: &[f32], fraction: f64) -> f32 {
    sorted[((sorted.len() - 1) as f64 * fraction).round() as usize]
}

/// (low, high) inverse depth mapped to the two ends of the colormap.
fn inverse_range(inverse: &[Option<f32>], range: Option<(f32, f32)>) -> (f32, f32) {
    if let Some((near, far)) = range.filter(|&(near, far)| near.is_finite() && near > 0.0 && far > near) {
        return (1.0 / far, 1.0 / near);
    }
    let mut valid: Vec<f32> = inverse.iter().flatten().copied().collect();
    if valid.is_empty() {
        return (0.0, 1.0);
    }
    valid.sort_unstable_by(f32::total_cmp);
    (percentile(&valid, ROBUST_PERCENTILES.0), percentile(&valid, ROBUST_PERCENTILES.1))
}

/// Colourises depth (metres, 0 = none) with TURBO on inverse depth. `range` is
/// (near, far) in metres, clamped beyond; by default (or when it is not
/// 0 < near < far) the 2nd..98th percentiles of the valid inverse depths.
pub fn depth_to_rgb(depth: &ScalarMap, range: Option<(f32, f32)>) -> RgbImage {
    let inverse: Vec<Option<f32>> = depth.data.iter().map(|&d| inverse_depth(d)).collect();
    let (low, high) = inverse_range(&inverse, range);
    let span = high - low;
    let colour = |x: f32| {
        let t = if span > 0.0 { ((x - low) / span).clamp(0.0, 1.0) as f64 } else { 0.5 };
        colorous::TURBO.eval_continuous(TURBO_SPAN.0 + t * (TURBO_SPAN.1 - TURBO_SPAN.0)).into_array()
    };
    let data = inverse.into_iter().map(|x| x.map_or([0; 3], colour)).collect();
    Grid { width: depth.width, height: depth.height, data }
}

/// Segments of the Middlebury wheel: length, start colour, ramped channel, rising?
const WHEEL: [(usize, [u8; 3], usize, bool); 6] = [
    (15, [255, 0, 0], 1, true),    // red -> yellow
    (6, [255, 255, 0], 0, false),  // yellow -> green
    (4, [0, 255, 0], 2, true),     // green -> cyan
    (11, [0, 255, 255], 1, false), // cyan -> blue
    (13, [0, 0, 255], 0, true),    // blue -> magenta
    (6, [255, 0, 255], 2, false),  // magenta -> red
];

/// The 55 colours of the Middlebury wheel, as in its `makecolorwheel`.
fn colour_wheel() -> Vec<[f32; 3]> {
    WHEEL
        .iter()
        .flat_map(|&(n, start, channel, rising)| {
            (0..n).map(move |i| {
                let ramp = (255 * i / n) as u8;
                let mut c = start;
                c[channel] = if rising { ramp } else { 255 - ramp };
                c.map(f32::from)
            })
        })
        .collect()
}

/// Middlebury `computeColor` of a flow already divided by the maximum magnitude.
fn wheel_colour(wheel: &[[f32; 3]], u: f32, v: f32) -> [u8; 3] {
    let n = wheel.len();
    let radius = u.hypot(v);
    let angle = (-v).atan2(-u) / PI;
    let fk = (angle + 1.0) / 2.0 * (n - 1) as f32;
    let k0 = (fk as usize).min(n - 1);
    let k1 = (k0 + 1) % n;
    let f = fk - k0 as f32;
    std::array::from_fn(|b| {
        let col = ((1.0 - f) * wheel[k0][b] + f * wheel[k1][b]) / 255.0;
        let col = if radius <= 1.0 { 1.0 - radius * (1.0 - col) } else { col * 0.75 };
        (255.0 * col) as u8
    })
}

/// Colourises flow with the Middlebury wheel. `max_magnitude` (pixels) is the flow that
/// gets full saturation; by default (or when not positive) the largest known magnitude.
pub fn flow_to_rgb(flow: &FlowField, max_magnitude: Option<f32>) -> RgbImage {
    let known = |uv: &[f32; 2]| uv.iter().all(|c| c.is_finite());
    let largest = || flow.data.iter().filter(|uv| known(uv)).map(|[u, v]| u.hypot(*v)).fold(0.0, f32::max);
    let max = max_magnitude.filter(|m| m.is_finite() && *m > 0.0).unwrap_or_else(largest);
    let max = if max > 0.0 { max } else { 1.0 };
    let wheel = colour_wheel();
    let data = flow
        .data
        .iter()
        .map(|uv| if known(uv) { wheel_colour(&wheel, uv[0] / max, uv[1] / max) } else { [0; 3] })
        .collect();
    Grid { width: flow.width, height: flow.height, data }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn close(a: [u8; 3], b: [u8; 3]) -> bool {
        a.iter().zip(b).all(|(x, y)| (*x as i32 - y as i32).abs() <= 1)
    }

    #[test]
    fn near_is_warm_far_is_cool_and_no_depth_is_black() {
        let depth = Grid::from_vec(5, 1, vec![1.0, 10.0, 0.0, f32::NAN, -3.0]).unwrap();
        let rgb = depth_to_rgb(&depth, None);
        let ([nr, _, nb], [fr, _, fb]) = (rgb.data[0], rgb.data[1]);
        assert!(nr > 100 && nr > nb, "near {:?}", rgb.data[0]);
        assert!(fb > 100 && fb > fr, "far {:?}", rgb.data[1]);
        assert_eq!(&rgb.data[2..], [[0; 3]; 3]);
    }

    #[test]
    fn explicit_range_clamps_and_bad_range_falls_back() {
        let depth = Grid::from_vec(4, 1, vec![0.5, 2.0, 8.0, 50.0]).unwrap();
        let rgb = depth_to_rgb(&depth, Some((2.0, 8.0)));
        assert_eq!(rgb.data[0], rgb.data[1]);
        assert_eq!(rgb.data[2], rgb.data[3]);
        assert_eq!(rgb.data[1], colorous::TURBO.eval_continuous(0.95).into_array());
        assert_eq!(rgb.data[2], colorous::TURBO.eval_continuous(0.05).into_array());
        assert_eq!(depth_to_rgb(&depth, Some((8.0, 2.0))), depth_to_rgb(&depth, None));
    }

    #[test]
    fn robust_range_ignores_outliers() {
        let mut data = vec![5.0f32; 100];
        data[0] = 0.01;
        data[1] = 1000.0;
        let mid = colorous::TURBO.eval_continuous(0.5).into_array();
        assert!(depth_to_rgb(&Grid::from_vec(10, 10, data).unwrap(), None).data[2..].iter().all(|&c| c == mid));
    }

    #[test]
    fn wheel_has_55_colours_starting_red() {
        let wheel = colour_wheel();
        assert_eq!(wheel.len(), 55);
        assert_eq!(wheel[0], [255.0, 0.0, 0.0]);
        assert_eq!(wheel[15], [255.0, 255.0, 0.0]);
        assert_eq!(wheel[54], [255.0, 0.0, 43.0]);
    }

    #[test]
    fn flow_colours_follow_the_middlebury_wheel() {
        let flow =
            Grid::from_vec(6, 1, vec![[0.0, 0.0], [4.0, 0.0], [-4.0, 0.0], [0.0, 4.0], [8.0, 0.0], [f32::NAN, 1.0]])
                .unwrap();
        let rgb = flow_to_rgb(&flow, Some(4.0));
        assert_eq!(rgb.data[0], [255; 3]);
        assert_eq!(rgb.data[1], [255, 0, 0], "right");
        assert!(close(rgb.data[2], [0, 209, 255]), "left {:?}", rgb.data[2]);
        assert!(close(rgb.data[3], [255, 229, 0]), "down {:?}", rgb.data[3]);
        assert!(
            close(flow_to_rgb(&Grid::from_vec(1, 1, vec![[0.0, -1.0]]).unwrap(), None).data[0], [88, 0, 255]),
            "up"
        );
        assert_eq!(rgb.data[4], [191, 0, 0], "beyond max");
        assert_eq!(rgb.data[5], [0; 3]);
        assert_eq!(flow_to_rgb(&flow, None).data[4], rgb.data[1]);
        assert!(flow_to_rgb(&FlowField::filled(2, 2, [0.0; 2]), None).data.iter().all(|&c| c == [255; 3]));
    }
}
