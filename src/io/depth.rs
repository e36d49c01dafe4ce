//! 16-bit grayscale PNG depth maps with a scale: stored value = round(depth * scale).
//!
//! Common scales: KITTI 256 (also its disparity PNGs, in pixels), 7-Scenes and ScanNet
//! 1000 (millimetres), TUM RGB-D 5000. Stored 0 means "no depth"; when reading, 65535 is
//! invalid too (7-Scenes marks missing depth with it), so both decode to 0. When writing,
//! 0 stays 0, every positive depth is stored as at least 1 (a valid depth never becomes
//! "no depth"), and the largest storable depth is 65534 / scale.

use std::path::Path;

use ::image::{DynamicImage, Luma};

use super::{decode_png, encode_png, read_with, write_with};
use crate::grid::{Grid, ScalarMap};

/// The stored value that also means "no depth" on reading (besides 0).
const INVALID: u16 = u16::MAX;

fn check_scale(scale: f32) -> Result<(), String> {
    if scale.is_finite() && scale > 0.0 {
        Ok(())
    } else {
        Err(format!("depth scale must be positive and finite, got {scale}"))
    }
}

/// Decodes a 16-bit grayscale PNG to depth = value / `scale` (0 and 65535 -> 0).
pub fn decode_depth_png(bytes: &[u8], scale: f32) -> Result<ScalarMap, String> {
    check_scale(scale)?;
    let image = match decode_png(bytes)? {
        DynamicImage::ImageLuma16(image) => image,
        other => return Err(format!("depth PNG must be 16-bit grayscale, got {:?}", other.color())),
    };
    let depth = image.pixels().map(|&Luma([v])| if v == INVALID { 0.0 } else { v as f32 / scale }).collect();
    Ok(Grid { width: image.width() as usize, height: image.height() as usize, data: depth })
}

/// Reads a 16-bit depth PNG file (see [`decode_depth_png`]).
pub fn read_depth_png(path: impl AsRef<Path>, scale: f32) -> crate::Result<ScalarMap> {
    read_with(path.as_ref(), |bytes| decode_depth_png(bytes, scale))
}

/// The largest depth a 16-bit PNG holds at `scale`: 65534 / scale.
pub fn largest_png16_depth(scale: f32) -> f32 {
    (INVALID - 1) as f32 / scale
}

/// The stored 16-bit value of one depth, or why it cannot be stored.
fn quantise(depth: f32, scale: f32) -> Result<u16, String> {
    if depth.is_nan() || depth < 0.0 {
        return Err(format!("depth {depth} is negative or NaN"));
    }
    let value = (depth as f64 * scale as f64).round();
    if value > (INVALID - 1) as f64 {
        return Err(format!(
            "depth {depth} overflows 16 bits at scale {scale} (max {} m)",
            largest_png16_depth(scale)
        ));
    }
    Ok(if depth > 0.0 { (value as u16).max(1) } else { 0 })
}

/// Encodes depth (metres, 0 = none) as a 16-bit grayscale PNG of round(depth * `scale`).
/// Fails on a negative or NaN depth, or one above 65534 / `scale`.
pub fn encode_depth_png16(depth: &ScalarMap, scale: f32) -> Result<Vec<u8>, String> {
    check_scale(scale)?;
    let values = depth
        .data
        .iter()
        .enumerate()
        .map(|(i, &d)| {
            quantise(d, scale).map_err(|e| format!("{e} at row {}, col {}", i / depth.width, i % depth.width))
        })
        .collect::<Result<Vec<u16>, String>>()?;
    encode_png::<Luma<u16>>(depth.width, depth.height, values)
}

/// Writes depth as a 16-bit grayscale PNG file (see [`encode_depth_png16`]).
pub fn write_depth_png16(path: impl AsRef<Path>, depth: &ScalarMap, scale: f32) -> crate::Result<()> {
    write_with(path.as_ref(), encode_depth_png16(depth, scale))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn png16(width: u32, height: u32, values: Vec<u16>) -> Vec<u8> {
        encode_png::<Luma<u16>>(width as usize, height as usize, values).unwrap()
    }

    #[test]
    fn round_trip_is_within_one_over_scale() {
        for scale in [256.0, 1000.0, 5000.0] {
            let max = 65534.0 / scale;
            let data: Vec<f32> = (0..200).map(|i| if i % 7 == 0 { 0.0 } else { max * i as f32 / 199.0 }).collect();
            let depth = Grid::from_vec(20, 10, data).unwrap();
            let back = decode_depth_png(&encode_depth_png16(&depth, scale).unwrap(), scale).unwrap();
            assert_eq!((back.width, back.height), (20, 10));
            for (a, b) in depth.data.iter().zip(&back.data) {
                assert!((a - b).abs() <= 1.0 / scale, "{a} vs {b} at scale {scale}");
                assert_eq!(*a == 0.0, *b == 0.0);
            }
        }
    }

    #[test]
    fn zero_and_65535_are_no_depth() {
        let depth = decode_depth_png(&png16(3, 1, vec![0, 1000, 65535]), 1000.0).unwrap();
        assert_eq!(depth.data, [0.0, 1.0, 0.0]);
    }

    #[test]
    fn tiny_positive_depth_stays_valid() {
        let depth = Grid::from_vec(2, 1, vec![1e-6, 0.0]).unwrap();
        let back = decode_depth_png(&encode_depth_png16(&depth, 256.0).unwrap(), 256.0).unwrap();
        assert_eq!(back.data, [1.0 / 256.0, 0.0]);
    }

    #[test]
    fn unstorable_depths_are_errors() {
        let at = |d: f32| Grid::from_vec(2, 2, vec![1.0, 1.0, 1.0, d]).unwrap();
        let err = encode_depth_png16(&at(300.0), 256.0).unwrap_err();
        assert_eq!(err, "depth 300 overflows 16 bits at scale 256 (max 255.99219 m) at row 1, col 1");
        assert!(encode_depth_png16(&at(f32::INFINITY), 256.0).unwrap_err().contains("overflows"));
        assert_eq!(encode_depth_png16(&at(-1.0), 256.0).unwrap_err(), "depth -1 is negative or NaN at row 1, col 1");
        assert!(encode_depth_png16(&at(f32::NAN), 256.0).unwrap_err().contains("negative or NaN"));
        assert!(encode_depth_png16(&at(65534.0 / 256.0), 256.0).is_ok());
    }

    #[test]
    fn bad_scale_and_wrong_png_type_are_errors() {
        let png = png16(1, 1, vec![5]);
        assert_eq!(decode_depth_png(&png, 0.0).unwrap_err(), "depth scale must be positive and finite, got 0");
        let rgb = encode_png::<::image::Rgb<u8>>(1, 1, vec![1, 2, 3]).unwrap();
        assert_eq!(decode_depth_png(&rgb, 256.0).unwrap_err(), "depth PNG must be 16-bit grayscale, got Rgb8");
        assert!(decode_depth_png(&png[..png.len() - 20], 256.0).unwrap_err().starts_with("not a valid PNG"));
    }

    #[test]
    fn path_round_trip() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("d.png");
        let depth = Grid::from_vec(2, 1, vec![1.5, 0.0]).unwrap();
        write_depth_png16(&path, &depth, 1000.0).unwrap();
        assert_eq!(read_depth_png(&path, 1000.0).unwrap(), depth);
        let err = write_depth_png16(&path, &Grid::from_vec(1, 1, vec![-2.0]).unwrap(), 1000.0).unwrap_err();
        assert!(err.to_string().ends_with("d.png: depth -2 is negative or NaN at row 0, col 0"), "{err}");
    }
}
