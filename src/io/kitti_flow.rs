//! KITTI 2012/2015 optical-flow PNGs: 16-bit RGB, as stored in the file R = u, G = v,
//! B = valid (non-zero), with u = (R - 32768) / 64 and v = (G - 32768) / 64 pixels.
//!
//! This is the order the KITTI devkit's png++ code writes and its Python reader gets with
//! `cv2.imread(path, -1)[:, :, ::-1]` (OpenCV loads BGR). The 1/64 px quantisation limits
//! the range to [-512, 511.984] px. Invalid pixels decode to (NaN, NaN) with valid =
//! false, and are written as (0, 0, 0) whatever their flow.

use std::io::Cursor;
use std::path::Path;

use ::image::codecs::png::PngDecoder;
use ::image::{ColorType, DynamicImage, ImageDecoder, Rgb};

use super::{decode_png, encode_png, not_png, read_with, write_with};
use crate::grid::{FlowField, Grid};

const OFFSET: f32 = 32768.0;
const STEPS_PER_PIXEL: f32 = 64.0;

fn not_rgb16(color: ColorType) -> String {
    format!("KITTI flow PNG must be 16-bit RGB, got {color:?}")
}

/// The (width, height) of a KITTI flow PNG from its first bytes `head` (its header chunks;
/// the pixels need not be there), with the checks of [`decode_kitti_flow_png`] but on the
/// pixels.
pub fn kitti_flow_png_size(head: &[u8]) -> Result<(usize, usize), String> {
    let decoder = PngDecoder::new(Cursor::new(head)).map_err(not_png)?;
    if decoder.color_type() != ColorType::Rgb16 {
        return Err(not_rgb16(decoder.color_type()));
    }
    let (width, height) = decoder.dimensions();
    Ok((width as usize, height as usize))
}

/// Decodes a KITTI flow PNG to the flow and its validity mask.
pub fn decode_kitti_flow_png(bytes: &[u8]) -> Result<(FlowField, Grid<bool>), String> {
    let image = match decode_png(bytes)? {
        DynamicImage::ImageRgb16(image) => image,
        other => return Err(not_rgb16(other.color())),
    };
    let (width, height) = (image.width() as usize, image.height() as usize);
    let to_px = |v: u16| (v as f32 - OFFSET) / STEPS_PER_PIXEL;
    let (flow, valid) = image
        .pixels()
        .map(|&Rgb([u, v, ok])| if ok != 0 { ([to_px(u), to_px(v)], true) } else { ([f32::NAN; 2], false) })
        .unzip();
    Ok((Grid { width, height, data: flow }, Grid { width, height, data: valid }))
}

/// Reads a KITTI flow PNG file (see [`decode_kitti_flow_png`]).
pub fn read_kitti_flow_png(path: impl AsRef<Path>) -> crate::Result<(FlowField, Grid<bool>)> {
    read_with(path.as_ref(), decode_kitti_flow_png)
}

/// The stored 16-bit value of one flow component, or why it cannot be stored.
fn quantise(px: f32) -> Result<u16, String> {
    let value = (px * STEPS_PER_PIXEL + OFFSET).round();
    if px.is_nan() {
        Err("flow is NaN".into())
    } else if (0.0..=u16::MAX as f32).contains(&value) {
        Ok(value as u16)
    } else {
        Err(format!("flow {px} px is outside the KITTI range [-512, 511.984]"))
    }
}

/// Encodes flow and validity as a KITTI flow PNG. Fails when the sizes differ or a valid
/// pixel's flow is non-finite or out of range.
pub fn encode_kitti_flow_png(flow: &FlowField, valid: &Grid<bool>) -> Result<Vec<u8>, String> {
    if !flow.same_size(valid) {
        return Err(format!(
            "flow is {}x{} but the valid mask is {}x{}",
            flow.width, flow.height, valid.width, valid.height
        ));
    }
    let mut samples = Vec::with_capacity(flow.len() * 3);
    for (i, (&[u, v], &ok)) in flow.data.iter().zip(&valid.data).enumerate() {
        let pixel = if ok {
            let at = |e: String| format!("{e} at row {}, col {}", i / flow.width, i % flow.width);
            [quantise(u).map_err(at)?, quantise(v).map_err(at)?, 1]
        } else {
            [0; 3]
        };
        samples.extend_from_slice(&pixel);
    }
    encode_png::<Rgb<u16>>(flow.width, flow.height, samples)
}

/// Writes a KITTI flow PNG file (see [`encode_kitti_flow_png`]).
pub fn write_kitti_flow_png(path: impl AsRef<Path>, flow: &FlowField, valid: &Grid<bool>) -> crate::Result<()> {
    write_with(path.as_ref(), encode_kitti_flow_png(flow, valid))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn sample() -> (FlowField, Grid<bool>) {
        let flow = (0..6).map(|i| [i as f32 * 10.3 - 20.0, -(i as f32) * 0.37]).collect();
        let valid = (0..6).map(|i| i != 4).collect();
        (Grid::from_vec(3, 2, flow).unwrap(), Grid::from_vec(3, 2, valid).unwrap())
    }

    #[test]
    fn round_trip_is_within_half_a_step() {
        let (flow, valid) = sample();
        let (back, back_valid) = decode_kitti_flow_png(&encode_kitti_flow_png(&flow, &valid).unwrap()).unwrap();
        assert_eq!(back_valid, valid);
        for ((a, b), ok) in flow.data.iter().zip(&back.data).zip(&valid.data) {
            for (x, y) in a.iter().zip(b) {
                if *ok {
                    assert!((x - y).abs() <= 0.5 / 64.0, "{x} vs {y}");
                } else {
                    assert!(y.is_nan());
                }
            }
        }
    }

    #[test]
    fn channels_are_r_u_g_v_b_valid() {
        let flow = Grid::from_vec(2, 1, vec![[1.0, -0.5], [f32::NAN, 3.0]]).unwrap();
        let valid = Grid::from_vec(2, 1, vec![true, false]).unwrap();
        let png = encode_kitti_flow_png(&flow, &valid).unwrap();
        let DynamicImage::ImageRgb16(image) = decode_png(&png).unwrap() else { panic!("not RGB16") };
        assert_eq!(image.into_raw(), [32768 + 64, 32768 - 32, 1, 0, 0, 0]);
    }

    #[test]
    fn range_size_and_type_errors() {
        let valid = Grid::from_vec(1, 1, vec![true]).unwrap();
        let err = encode_kitti_flow_png(&Grid::from_vec(1, 1, vec![[600.0, 0.0]]).unwrap(), &valid).unwrap_err();
        assert_eq!(err, "flow 600 px is outside the KITTI range [-512, 511.984] at row 0, col 0");
        let err = encode_kitti_flow_png(&Grid::from_vec(1, 1, vec![[0.0, f32::NAN]]).unwrap(), &valid).unwrap_err();
        assert_eq!(err, "flow is NaN at row 0, col 0");
        assert!(encode_kitti_flow_png(&Grid::from_vec(1, 1, vec![[-512.0, 511.98]]).unwrap(), &valid).is_ok());
        let err = encode_kitti_flow_png(&FlowField::filled(2, 1, [0.0; 2]), &valid).unwrap_err();
        assert_eq!(err, "flow is 2x1 but the valid mask is 1x1");
        let gray = encode_png::<::image::Luma<u16>>(1, 1, vec![3]).unwrap();
        assert_eq!(decode_kitti_flow_png(&gray).unwrap_err(), "KITTI flow PNG must be 16-bit RGB, got L16");
    }

    #[test]
    fn path_round_trip() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("flow.png");
        let (flow, valid) = sample();
        write_kitti_flow_png(&path, &flow, &valid).unwrap();
        assert_eq!(read_kitti_flow_png(&path).unwrap().1, valid);
    }
}
