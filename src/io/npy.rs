//! NumPy `.npy` arrays: scalar maps of shape (H, W) and flows of shape (H, W, 2).
//!
//! Written as format version 1.0, dtype `'<f4'` (float32 little-endian), C order, with
//! the header padded to a multiple of 64 bytes as NumPy does. Read: versions 1.0-3.0,
//! dtypes `'<f4'` and `'>f4'` (exact) and `'<f8'` / `'>f8'` (rounded to f32), C order only
//! (Fortran order and every other dtype are rejected with a message). A flow's last axis
//! is (du, dv). The data must be exactly H * W * channels values long.
//!
//! The header parser is hand-written rather than npyz's: it never panics on hostile shapes
//! (npyz multiplies the shape unchecked) and checks the shape before touching the data.

use std::path::Path;

use super::{check_len, check_size, f32s, read_with, write_with};
use crate::grid::{FlowField, Grid, ScalarMap};

const MAGIC: &[u8] = b"\x93NUMPY";

/// A floating-point dtype the reader accepts.
#[derive(Clone, Copy)]
struct Dtype {
    bytes: usize,
    little_endian: bool,
}

impl Dtype {
    fn parse(descr: &str) -> Result<Dtype, String> {
        let little_endian = match descr.as_bytes().first() {
            Some(b'<') => true,
            Some(b'>') => false,
            _ => return Err(unsupported(descr)),
        };
        match &descr[1..] {
            "f4" => Ok(Dtype { bytes: 4, little_endian }),
            "f8" => Ok(Dtype { bytes: 8, little_endian }),
            _ => Err(unsupported(descr)),
        }
    }

    fn values(self, data: &[u8]) -> Vec<f32> {
        match self.bytes {
            4 => f32s(data, self.little_endian).collect(),
            _ => data
                .chunks_exact(8)
                .map(|b| {
                    let b: [u8; 8] = b.try_into().expect("chunks of 8");
                    (if self.little_endian { f64::from_le_bytes(b) } else { f64::from_be_bytes(b) }) as f32
                })
                .collect(),
        }
    }
}

fn unsupported(descr: &str) -> String {
    format!("unsupported dtype {descr}: expected float32 '<f4' (also read: '>f4', '<f8', '>f8')")
}

/// Splits a file into its header dictionary text and its data bytes.
fn split_header(bytes: &[u8]) -> Result<(&str, &[u8]), String> {
    if bytes.len() < 10 {
        return Err(format!("truncated: expected at least 10 bytes of NPY preamble, got {}", bytes.len()));
    }
    if &bytes[..6] != MAGIC {
        return Err("not an NPY file: bad magic".into());
    }
    let (start, len) = match (bytes[6], bytes[7]) {
        (1, _) => (10, u16::from_le_bytes([bytes[8], bytes[9]]) as usize),
        (2 | 3, _) if bytes.len() >= 12 => {
            (12, u32::from_le_bytes([bytes[8], bytes[9], bytes[10], bytes[11]]) as usize)
        }
        (2 | 3, _) => {
            return Err(format!("truncated: expected at least 12 bytes of NPY preamble, got {}", bytes.len()));
        }
        (major, minor) => return Err(format!("unsupported NPY version {major}.{minor}")),
    };
    let data = start + len;
    if bytes.len() < data {
        return Err(format!("truncated: NPY header needs {data} bytes, got {}", bytes.len()));
    }
    let header = std::str::from_utf8(&bytes[start..data]).map_err(|_| "NPY header is not text".to_string())?;
    Ok((header, &bytes[data..]))
}

/// The text after `'key':` in a Python dict literal.
fn dict_value<'a>(dict: &'a str, key: &str) -> Result<&'a str, String> {
    ['\'', '"']
        .iter()
        .find_map(|q| dict.find(&format!("{q}{key}{q}")).map(|i| &dict[i + key.len() + 2..]))
        .and_then(|rest| rest.trim_start().strip_prefix(':'))
        .map(str::trim_start)
        .ok_or_else(|| format!("NPY header has no '{key}' entry"))
}

/// Parses the header dict: dtype, and shape (C order is required).
fn parse_header(dict: &str) -> Result<(Dtype, Vec<usize>), String> {
    if !dict.trim_start().starts_with('{') {
        return Err("NPY header is not a dict".into());
    }
    let descr = dict_value(dict, "descr")?;
    let dtype = match descr.chars().next() {
        Some(q @ ('\'' | '"')) => Dtype::parse(descr[1..].split(q).next().unwrap_or_default())?,
        _ => return Err(unsupported(descr.split(['}', ',']).next().unwrap_or_default().trim())),
    };
    let fortran = dict_value(dict, "fortran_order")?;
    if fortran.starts_with("True") {
        return Err("Fortran-order arrays are not supported (save a C-order array, e.g. np.ascontiguousarray)".into());
    }
    if !fortran.starts_with("False") {
        return Err("NPY header: fortran_order is not True or False".into());
    }
    let shape = dict_value(dict, "shape")?;
    let bad_shape = || format!("NPY header: bad shape {}", shape.split(')').next().unwrap_or_default());
    let dims = shape.strip_prefix('(').and_then(|s| s.split_once(')')).ok_or_else(bad_shape)?.0;
    let shape = dims
        .split(',')
        .map(str::trim)
        .filter(|d| !d.is_empty())
        .map(|d| d.parse::<usize>().map_err(|_| bad_shape()))
        .collect::<Result<_, _>>()?;
    Ok((dtype, shape))
}

/// A shape as Python prints it: `(480, 640)`, `(5,)`.
fn py_shape(dims: &[String]) -> String {
    match dims {
        [one] => format!("({one},)"),
        _ => format!("({})", dims.join(", ")),
    }
}

/// The width, height and dtype of an array of shape (H, W, *trailing) from its header (in
/// `bytes`, which may end before the data), checked against `file_len`, the whole file's
/// length; and the header's length.
fn raster_layout(bytes: &[u8], file_len: usize, trailing: &[usize]) -> Result<(usize, usize, Dtype, usize), String> {
    let (dict, data) = split_header(bytes)?;
    let header_len = bytes.len() - data.len();
    let (dtype, shape) = parse_header(dict)?;
    let (height, width) = match shape.as_slice() {
        [h, w, rest @ ..] if rest == trailing => (*h, *w),
        _ => {
            let expected: Vec<String> =
                ["H", "W"].into_iter().map(String::from).chain(trailing.iter().map(usize::to_string)).collect();
            let got: Vec<String> = shape.iter().map(usize::to_string).collect();
            return Err(format!("shape {} is not {}", py_shape(&got), py_shape(&expected)));
        }
    };
    check_size(width, height)?;
    let channels: usize = trailing.iter().product();
    check_len(width * height * channels * dtype.bytes, file_len.saturating_sub(header_len))?;
    Ok((width, height, dtype, header_len))
}

/// Decodes an array of shape (H, W, *trailing) to (width, height, values).
fn decode_raster(bytes: &[u8], trailing: &[usize]) -> Result<(usize, usize, Vec<f32>), String> {
    let (width, height, dtype, header_len) = raster_layout(bytes, bytes.len(), trailing)?;
    Ok((width, height, dtype.values(&bytes[header_len..])))
}

/// The (width, height) of an (H, W, 2) flow file of `file_len` bytes from its first bytes
/// `head` (the header; the data need not be there), with the checks of [`decode_npy_flow`]
/// but on the values.
pub fn npy_flow_size(head: &[u8], file_len: usize) -> Result<(usize, usize), String> {
    raster_layout(head, file_len, &[2]).map(|(w, h, _, _)| (w, h))
}

/// A version 1.0 file: preamble, the header `dict` padded to a multiple of 64 bytes, data.
fn with_header(dict: &str, data: impl IntoIterator<Item = u8>) -> Vec<u8> {
    let unpadded = MAGIC.len() + 4 + dict.len() + 1;
    let header = format!("{dict}{}\n", " ".repeat(unpadded.next_multiple_of(64) - unpadded));
    let mut bytes = [MAGIC, &[1, 0], &(header.len() as u16).to_le_bytes(), header.as_bytes()].concat();
    bytes.extend(data);
    bytes
}

/// Encodes `values` as a float32 little-endian C-order array of the given shape.
fn encode_raster(shape: &[usize], values: impl Iterator<Item = f32>) -> Vec<u8> {
    let dims: Vec<String> = shape.iter().map(usize::to_string).collect();
    let dict = format!("{{'descr': '<f4', 'fortran_order': False, 'shape': {}, }}", py_shape(&dims));
    with_header(&dict, values.flat_map(f32::to_le_bytes))
}

/// Decodes an (H, W) float array.
pub fn decode_npy_map(bytes: &[u8]) -> Result<ScalarMap, String> {
    let (width, height, data) = decode_raster(bytes, &[])?;
    Ok(Grid { width, height, data })
}

/// Encodes a scalar map as an (H, W) `'<f4'` array.
pub fn encode_npy_map(map: &ScalarMap) -> Vec<u8> {
    encode_raster(&[map.height, map.width], map.data.iter().copied())
}

/// Reads an (H, W) float `.npy` file.
pub fn read_npy_map(path: impl AsRef<Path>) -> crate::Result<ScalarMap> {
    read_with(path.as_ref(), decode_npy_map)
}

/// Writes a scalar map as an (H, W) `'<f4'` `.npy` file.
pub fn write_npy_map(path: impl AsRef<Path>, map: &ScalarMap) -> crate::Result<()> {
    write_with(path.as_ref(), Ok(encode_npy_map(map)))
}

/// Decodes an (H, W, 2) float array of (du, dv).
pub fn decode_npy_flow(bytes: &[u8]) -> Result<FlowField, String> {
    let (width, height, data) = decode_raster(bytes, &[2])?;
    Ok(Grid { width, height, data: data.chunks_exact(2).map(|uv| [uv[0], uv[1]]).collect() })
}

/// Encodes a flow field as an (H, W, 2) `'<f4'` array.
pub fn encode_npy_flow(flow: &FlowField) -> Vec<u8> {
    encode_raster(&[flow.height, flow.width, 2], flow.data.iter().flatten().copied())
}

/// Reads an (H, W, 2) float `.npy` file.
pub fn read_npy_flow(path: impl AsRef<Path>) -> crate::Result<FlowField> {
    read_with(path.as_ref(), decode_npy_flow)
}

/// Writes a flow field as an (H, W, 2) `'<f4'` `.npy` file.
pub fn write_npy_flow(path: impl AsRef<Path>, flow: &FlowField) -> crate::Result<()> {
    write_with(path.as_ref(), Ok(encode_npy_flow(flow)))
}

#[cfg(test)]
mod tests {
    use super::*;

    /// An NPY file with any header dict and data.
    fn npy(dict: &str, data: &[u8]) -> Vec<u8> {
        with_header(dict, data.iter().copied())
    }

    fn odd_floats(n: usize) -> Vec<f32> {
        (0..n).map(|i| f32::from_bits(0x3f80_0001 + 7919 * i as u32) * if i % 2 == 0 { 1.0 } else { -1.0 }).collect()
    }

    #[test]
    fn map_round_trip_is_bit_exact() {
        let mut data = odd_floats(15);
        data[3] = f32::NAN;
        data[4] = f32::INFINITY;
        data[5] = 0.0;
        let map = Grid::from_vec(5, 3, data).unwrap();
        let bytes = encode_npy_map(&map);
        assert_eq!(bytes.len(), 128 + 15 * 4);
        assert!(
            bytes.starts_with(b"\x93NUMPY\x01\x00\x76\x00{'descr': '<f4', 'fortran_order': False, 'shape': (3, 5), }")
        );
        let back = decode_npy_map(&bytes).unwrap();
        assert_eq!((back.width, back.height), (5, 3));
        let bits = |g: &ScalarMap| g.data.iter().map(|v| v.to_bits()).collect::<Vec<_>>();
        assert_eq!(bits(&back), bits(&map));
    }

    #[test]
    fn flow_round_trip_is_bit_exact() {
        let data = odd_floats(24).chunks(2).map(|uv| [uv[0], uv[1]]).collect();
        let flow = Grid::from_vec(4, 3, data).unwrap();
        let bytes = encode_npy_flow(&flow);
        assert!(std::str::from_utf8(&bytes[10..128]).unwrap().contains("'shape': (3, 4, 2)"));
        assert_eq!(decode_npy_flow(&bytes).unwrap(), flow);
    }

    #[test]
    fn big_endian_and_f64_are_converted() {
        let be: Vec<u8> = [1.5f32, -2.25].iter().flat_map(|v| v.to_be_bytes()).collect();
        let map = decode_npy_map(&npy("{'descr': '>f4', 'fortran_order': False, 'shape': (1, 2), }", &be)).unwrap();
        assert_eq!(map.data, [1.5, -2.25]);
        let f8: Vec<u8> = [0.1f64, 3.0].iter().flat_map(|v| v.to_le_bytes()).collect();
        let map = decode_npy_map(&npy("{'descr': '<f8', 'fortran_order': False, 'shape': (2, 1), }", &f8)).unwrap();
        assert_eq!((map.width, map.height, map.data), (1, 2, vec![0.1f32, 3.0]));
    }

    #[test]
    fn wrong_shapes_are_named() {
        let data = vec![0u8; 10 * 20 * 4];
        let bytes = npy("{'descr': '<f4', 'fortran_order': False, 'shape': (10, 20), }", &data);
        assert_eq!(decode_npy_flow(&bytes).unwrap_err(), "shape (10, 20) is not (H, W, 2)");
        assert!(decode_npy_map(&bytes).is_ok());
        let bytes = npy("{'descr': '<f4', 'fortran_order': False, 'shape': (800,), }", &data);
        assert_eq!(decode_npy_map(&bytes).unwrap_err(), "shape (800,) is not (H, W)");
        let bytes = npy("{'descr': '<f4', 'fortran_order': False, 'shape': (0, 5), }", &[]);
        assert!(decode_npy_map(&bytes).unwrap_err().starts_with("absurd size 5x0"));
        let huge = npy("{'descr': '<f4', 'fortran_order': False, 'shape': (18446744073709551615, 2, 2), }", &[]);
        assert!(decode_npy_flow(&huge).unwrap_err().starts_with("absurd size"));
    }

    #[test]
    fn truncated_and_trailing_data_are_errors() {
        let bytes = encode_npy_map(&ScalarMap::filled(4, 4, 1.0));
        assert_eq!(decode_npy_map(&bytes[..bytes.len() - 4]).unwrap_err(), "truncated: expected 64 bytes, got 60");
        let mut longer = bytes.clone();
        longer.push(0);
        assert_eq!(decode_npy_map(&longer).unwrap_err(), "1 trailing bytes: expected 64 bytes, got 65");
        assert_eq!(decode_npy_map(&bytes[..50]).unwrap_err(), "truncated: NPY header needs 128 bytes, got 50");
        assert_eq!(
            decode_npy_map(&bytes[..5]).unwrap_err(),
            "truncated: expected at least 10 bytes of NPY preamble, got 5"
        );
        assert_eq!(decode_npy_map(b"PK\x03\x04 not npy at all").unwrap_err(), "not an NPY file: bad magic");
    }

    #[test]
    fn other_dtypes_and_fortran_order_are_rejected() {
        let data = [0u8; 16];
        let err =
            decode_npy_map(&npy("{'descr': '<i4', 'fortran_order': False, 'shape': (2, 2), }", &data)).unwrap_err();
        assert_eq!(err, "unsupported dtype <i4: expected float32 '<f4' (also read: '>f4', '<f8', '>f8')");
        let err = decode_npy_map(&npy("{'descr': [('a', '<f4')], 'fortran_order': False, 'shape': (2, 2), }", &data))
            .unwrap_err();
        assert!(err.starts_with("unsupported dtype [('a'"), "{err}");
        let err =
            decode_npy_map(&npy("{'descr': '<f4', 'fortran_order': True, 'shape': (2, 2), }", &data)).unwrap_err();
        assert!(err.starts_with("Fortran-order arrays are not supported"), "{err}");
        let err = decode_npy_map(&npy("{'descr': '<f4', 'shape': (2, 2), }", &data)).unwrap_err();
        assert_eq!(err, "NPY header has no 'fortran_order' entry");
        let err =
            decode_npy_map(&npy("{'descr': '<f4', 'fortran_order': False, 'shape': (2, x), }", &data)).unwrap_err();
        assert_eq!(err, "NPY header: bad shape (2, x");
    }

    #[test]
    fn version_2_headers_are_read() {
        let mut bytes = b"\x93NUMPY\x02\x00".to_vec();
        let header = "{'descr': '<f4', 'fortran_order': False, 'shape': (1, 1), }\n";
        bytes.extend_from_slice(&(header.len() as u32).to_le_bytes());
        bytes.extend_from_slice(header.as_bytes());
        bytes.extend_from_slice(&7.0f32.to_le_bytes());
        assert_eq!(decode_npy_map(&bytes).unwrap().data, [7.0]);
        bytes[6] = 4;
        assert_eq!(decode_npy_map(&bytes).unwrap_err(), "unsupported NPY version 4.0");
    }

    #[test]
    fn path_round_trip() {
        let dir = tempfile::tempdir().unwrap();
        let (map_path, flow_path) = (dir.path().join("m.npy"), dir.path().join("f.npy"));
        let map = Grid::from_vec(2, 1, vec![1.0, 2.0]).unwrap();
        let flow = Grid::from_vec(1, 2, vec![[1.0, -1.0], [0.5, 0.25]]).unwrap();
        write_npy_map(&map_path, &map).unwrap();
        write_npy_flow(&flow_path, &flow).unwrap();
        assert_eq!(read_npy_map(&map_path).unwrap(), map);
        assert_eq!(read_npy_flow(&flow_path).unwrap(), flow);
        let err = read_npy_flow(&map_path).unwrap_err().to_string();
        assert!(err.ends_with("m.npy: shape (1, 2) is not (H, W, 2)"), "{err}");
    }
}
