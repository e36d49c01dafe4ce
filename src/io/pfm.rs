//! Portable Float Map (PFM) scalar maps, e.g. Middlebury stereo disparities.
//!
//! Header: `Pf` (grayscale), width, height and a scale, separated by whitespace, then
//! exactly one whitespace byte and width x height float32. A negative scale means
//! little-endian, a positive one big-endian; its magnitude is ignored (values are
//! returned as stored). Rows are stored bottom-to-top and are flipped to the top-down
//! [`Grid`] order. Values are returned untouched: Middlebury's `inf` ("unknown
//! disparity") stays `inf`, so the caller decides what invalid means. Colour PFMs (`PF`,
//! 3 channels) are rejected: no single channel of them is a scalar map.

use std::path::Path;

use super::{check_len, check_size, f32s, read_with};
use crate::grid::{Grid, ScalarMap};

/// Longest header token accepted (keeps messages about garbage short).
const MAX_TOKEN: usize = 32;

/// Splits the four header tokens (tag, width, height, scale) from the data.
fn split_header(bytes: &[u8]) -> Result<([&str; 4], &[u8]), String> {
    let mut tokens = [""; 4];
    let mut pos = 0;
    for token in &mut tokens {
        while bytes.get(pos).is_some_and(u8::is_ascii_whitespace) {
            pos += 1;
        }
        let start = pos;
        while bytes.get(pos).is_some_and(|b| !b.is_ascii_whitespace()) && pos - start < MAX_TOKEN {
            pos += 1;
        }
        if !bytes.get(pos).is_some_and(u8::is_ascii_whitespace) {
            return Err(format!("not a PFM file: bad header near byte {start}"));
        }
        *token = std::str::from_utf8(&bytes[start..pos])
            .map_err(|_| format!("not a PFM file: bad header near byte {start}"))?;
    }
    Ok((tokens, &bytes[pos + 1..]))
}

/// Decodes a grayscale (`Pf`) PFM, rows flipped to top-down order.
pub fn decode_pfm(bytes: &[u8]) -> Result<ScalarMap, String> {
    match bytes.get(..2) {
        Some(b"Pf") => {}
        Some(b"PF") => return Err("colour PFM (PF, 3 channels) is not a scalar map; only grayscale Pf is read".into()),
        _ => return Err("not a PFM file: bad magic (expected Pf)".into()),
    }
    let ([tag, width, height, scale], data) = split_header(bytes)?;
    if tag != "Pf" {
        return Err(format!("not a PFM file: bad magic {tag}"));
    }
    let parse = |s: &str| s.parse::<usize>().map_err(|_| format!("PFM header: bad size {width} {height}"));
    let (width, height) = (parse(width)?, parse(height)?);
    check_size(width, height)?;
    let scale: f32 = scale.parse().map_err(|_| format!("PFM header: bad scale {scale}"))?;
    if scale == 0.0 || !scale.is_finite() {
        return Err(format!("PFM header: bad scale {scale} (its sign gives the byte order)"));
    }
    check_len(width * height * 4, data.len())?;
    let values: Vec<f32> = f32s(data, scale < 0.0).collect();
    let flipped = values.chunks_exact(width).rev().flatten().copied().collect();
    Ok(Grid { width, height, data: flipped })
}

/// Reads a grayscale PFM file (see [`decode_pfm`]).
pub fn read_pfm(path: impl AsRef<Path>) -> crate::Result<ScalarMap> {
    read_with(path.as_ref(), decode_pfm)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A PFM file with the given header text and values (stored order, bottom row first).
    fn pfm(header: &str, values: &[f32], little_endian: bool) -> Vec<u8> {
        let mut bytes = header.as_bytes().to_vec();
        for v in values {
            bytes.extend_from_slice(&if little_endian { v.to_le_bytes() } else { v.to_be_bytes() });
        }
        bytes
    }

    #[test]
    fn rows_are_flipped_and_both_byte_orders_read() {
        // Stored bottom-to-top: the file's first row (1, 2, 3) is the image's last row.
        let stored = [1.0, 2.0, 3.0, 4.0, 5.0, f32::INFINITY];
        for (header, le) in [("Pf\n3 2\n-1.0\n", true), ("Pf\n3 2\n1.0\n", false), ("Pf 3 2 -4 ", true)] {
            let map = decode_pfm(&pfm(header, &stored, le)).unwrap();
            assert_eq!((map.width, map.height), (3, 2));
            assert_eq!(map.data, [4.0, 5.0, f32::INFINITY, 1.0, 2.0, 3.0], "{header:?}");
        }
    }

    #[test]
    fn data_may_start_with_a_whitespace_byte_value() {
        // 0x20 (space) as the first data byte must not be eaten as header whitespace.
        let value = f32::from_le_bytes([0x20, 0, 0, 0x3f]);
        assert_eq!(decode_pfm(&pfm("Pf\n1 1\n-1\n", &[value], true)).unwrap().data, [value]);
    }

    #[test]
    fn malformed_files_are_rejected() {
        let err = decode_pfm(&pfm("PF\n1 1\n-1\n", &[0.0; 3], true)).unwrap_err();
        assert_eq!(err, "colour PFM (PF, 3 channels) is not a scalar map; only grayscale Pf is read");
        assert_eq!(decode_pfm(b"P6\n1 1\n255\n").unwrap_err(), "not a PFM file: bad magic (expected Pf)");
        assert_eq!(decode_pfm(b"Pfx\n1 1\n-1\n").unwrap_err(), "not a PFM file: bad magic Pfx");
        assert_eq!(decode_pfm(b"Pf\n1 1\n-1").unwrap_err(), "not a PFM file: bad header near byte 7");
        assert_eq!(decode_pfm(b"Pf\n2 a\n-1\n").unwrap_err(), "PFM header: bad size 2 a");
        assert_eq!(decode_pfm(b"Pf\n2 1\n0\n").unwrap_err(), "PFM header: bad scale 0 (its sign gives the byte order)");
        assert_eq!(decode_pfm(b"Pf\n0 1\n-1\n").unwrap_err(), "absurd size 0x1 (each side must be 1..=32768)");
        assert_eq!(
            decode_pfm(&pfm("Pf\n2 2\n-1\n", &[0.0; 3], true)).unwrap_err(),
            "truncated: expected 16 bytes, got 12"
        );
    }

    #[test]
    fn read_pfm_names_the_file() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("d.pfm");
        std::fs::write(&path, pfm("Pf\n1 2\n-1\n", &[1.0, 2.0], true)).unwrap();
        assert_eq!(read_pfm(&path).unwrap().data, [2.0, 1.0]);
        std::fs::write(&path, b"junk").unwrap();
        assert!(read_pfm(&path).unwrap_err().to_string().ends_with("d.pfm: not a PFM file: bad magic (expected Pf)"));
    }
}
