//! Middlebury `.flo` optical flow (Baker et al., IJCV 2011).
//!
//! Layout, all little-endian: float32 tag 202021.25 ("PIEH"), int32 width, int32 height,
//! then height x width x 2 float32 (u, v) row-major. Middlebury marks unknown flow with
//! |u| or |v| > 1e9: such a pixel decodes to (NaN, NaN), and a non-finite (e.g. NaN)
//! component is written as 1e10 in both, so unknown round-trips as unknown. Every finite
//! value up to 1e9 in magnitude round-trips bit-exactly. The file length must match the size exactly.

use std::path::Path;

use super::{check_len, check_size, f32s, read_with, write_with};
use crate::grid::{FlowField, Grid};

const TAG: f32 = 202021.25;
const HEADER: usize = 12;
/// |u| or |v| above this means "unknown" (Middlebury's UNKNOWN_FLOW_THRESH).
const UNKNOWN_THRESHOLD: f32 = 1e9;
/// What unknown flow is written as (Middlebury's UNKNOWN_FLOW).
const UNKNOWN: f32 = 1e10;

/// The (width, height) of a `.flo` file of `file_len` bytes from its first bytes `head`
/// (the header; the data need not be there), with the checks of [`decode_flo`] but on the
/// values.
pub fn flo_size(head: &[u8], file_len: usize) -> Result<(usize, usize), String> {
    if head.len() < HEADER {
        return Err(format!("truncated: expected at least {HEADER} bytes of .flo header, got {}", head.len()));
    }
    let word = |i: usize| [head[i], head[i + 1], head[i + 2], head[i + 3]];
    let tag = f32::from_le_bytes(word(0));
    if tag != TAG {
        return Err(format!("not a .flo file: bad tag {tag}"));
    }
    let (width, height) = (i32::from_le_bytes(word(4)), i32::from_le_bytes(word(8)));
    let (Ok(w), Ok(h)) = (usize::try_from(width), usize::try_from(height)) else {
        return Err(format!("absurd size {width}x{height}"));
    };
    check_size(w, h)?;
    check_len(HEADER + w * h * 8, file_len)?;
    Ok((w, h))
}

/// Decodes `.flo` bytes; unknown flow (|u| or |v| > 1e9) becomes (NaN, NaN).
pub fn decode_flo(bytes: &[u8]) -> Result<FlowField, String> {
    let (w, h) = flo_size(bytes, bytes.len())?;
    let values: Vec<f32> = f32s(&bytes[HEADER..], true).collect();
    let flow = values
        .chunks_exact(2)
        .map(|uv| {
            if uv[0].abs() > UNKNOWN_THRESHOLD || uv[1].abs() > UNKNOWN_THRESHOLD {
                [f32::NAN; 2]
            } else {
                [uv[0], uv[1]]
            }
        })
        .collect();
    Ok(Grid { width: w, height: h, data: flow })
}

/// Encodes a flow field as `.flo`; a pixel with a non-finite component is written as
/// unknown (1e10, 1e10). Fails for sizes the decoder would reject.
pub fn encode_flo(flow: &FlowField) -> Result<Vec<u8>, String> {
    check_size(flow.width, flow.height)?;
    let mut bytes = Vec::with_capacity(HEADER + flow.len() * 8);
    bytes.extend_from_slice(&TAG.to_le_bytes());
    bytes.extend_from_slice(&(flow.width as i32).to_le_bytes());
    bytes.extend_from_slice(&(flow.height as i32).to_le_bytes());
    for &uv in &flow.data {
        let uv = if uv.iter().all(|c| c.is_finite()) { uv } else { [UNKNOWN; 2] };
        bytes.extend(uv.iter().flat_map(|c| c.to_le_bytes()));
    }
    Ok(bytes)
}

/// Reads a `.flo` file (see [`decode_flo`]).
pub fn read_flo(path: impl AsRef<Path>) -> crate::Result<FlowField> {
    read_with(path.as_ref(), decode_flo)
}

/// Writes a `.flo` file (see [`encode_flo`]).
pub fn write_flo(path: impl AsRef<Path>, flow: &FlowField) -> crate::Result<()> {
    write_with(path.as_ref(), encode_flo(flow))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn sample() -> FlowField {
        let data = (0..12).map(|i| [f32::from_bits(0x4000_0003 + 977 * i), -(i as f32) / 3.0]).collect();
        Grid::from_vec(4, 3, data).unwrap()
    }

    fn header(tag: f32, width: i32, height: i32) -> Vec<u8> {
        [tag.to_le_bytes(), width.to_le_bytes(), height.to_le_bytes()].concat()
    }

    #[test]
    fn round_trip_is_bit_exact() {
        let flow = sample();
        let bytes = encode_flo(&flow).unwrap();
        assert_eq!(&bytes[..4], b"PIEH");
        assert_eq!(bytes.len(), 12 + 12 * 8);
        let back = decode_flo(&bytes).unwrap();
        let bits = |f: &FlowField| f.data.iter().flatten().map(|v| v.to_bits()).collect::<Vec<_>>();
        assert_eq!((back.width, back.height), (4, 3));
        assert_eq!(bits(&back), bits(&flow));
    }

    #[test]
    fn unknown_flow_is_nan() {
        let mut bytes = header(TAG, 3, 1);
        for v in [1.0f32, 2.0, 1e10, 0.0, 0.0, -2e9] {
            bytes.extend_from_slice(&v.to_le_bytes());
        }
        let flow = decode_flo(&bytes).unwrap();
        assert_eq!(flow.data[0], [1.0, 2.0]);
        assert!(flow.data[1..].iter().flatten().all(|v| v.is_nan()));
        let again = decode_flo(&encode_flo(&flow).unwrap()).unwrap();
        assert_eq!(again.data[0], [1.0, 2.0]);
        assert!(again.data[1][0].is_nan() && again.data[2][1].is_nan());
    }

    #[test]
    fn bad_tag_size_and_length_are_errors() {
        assert_eq!(decode_flo(&header(1.5, 2, 2)).unwrap_err(), "not a .flo file: bad tag 1.5");
        assert_eq!(decode_flo(&header(TAG, 0, 2)).unwrap_err(), "absurd size 0x2 (each side must be 1..=32768)");
        assert_eq!(decode_flo(&header(TAG, -3, 2)).unwrap_err(), "absurd size -3x2");
        assert!(decode_flo(&header(TAG, 40000, 2)).unwrap_err().starts_with("absurd size 40000x2"));
        assert_eq!(decode_flo(&header(TAG, 640, 480)).unwrap_err(), "truncated: expected 2457612 bytes, got 12");
        assert_eq!(decode_flo(&[0; 5]).unwrap_err(), "truncated: expected at least 12 bytes of .flo header, got 5");
        let mut long = encode_flo(&sample()).unwrap();
        long.extend_from_slice(&[0; 8]);
        assert!(decode_flo(&long).unwrap_err().starts_with("8 trailing bytes"));
        assert!(encode_flo(&FlowField::filled(0, 0, [0.0; 2])).is_err());
    }

    #[test]
    fn path_round_trip() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("f.flo");
        write_flo(&path, &sample()).unwrap();
        assert_eq!(read_flo(&path).unwrap(), sample());
    }
}
