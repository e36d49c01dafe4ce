//! Codecs for images, depth maps and flow fields.
//!
//! Every format has a bytes-level decoder/encoder, used by the REST and gRPC front ends,
//! that returns `Result<T, String>` with a one-line message saying what is wrong, and
//! path-level `read_*` / `write_*` wrappers that return [`crate::Result`] with the message
//! wrapped in [`Error::file`] (a missing file reads "file not found").
//!
//! | module | format |
//! | --- | --- |
//! | [`image`] | PNG (8/16-bit) and JPEG colour images, raw RGB8/gray8 buffers |
//! | [`depth`] | 16-bit PNG depth with a scale (KITTI x256, 7-Scenes x1000, TUM x5000) |
//! | [`npy`] | NumPy `.npy` float maps (H, W) and flows (H, W, 2) |
//! | [`flo`] | Middlebury `.flo` optical flow |
//! | [`kitti_flow`] | KITTI 16-bit flow PNG with a validity channel |
//! | [`pfm`] | grayscale PFM (Middlebury stereo disparities) |
//! | [`viz`] | colourised depth (TURBO on inverse depth) and flow (Middlebury wheel) |
//!
//! Conventions shared by all codecs: rasters are row-major with row 0 at the top; depth
//! is metres with 0 = no depth; flow is target -> source in pixels, (du, dv) = (columns,
//! rows). Decoders reject sizes of 0 or more than [`MAX_SIDE`] pixels per side.

pub mod depth;
pub mod flo;
pub mod image;
pub mod kitti_flow;
pub mod npy;
pub mod pfm;
pub mod viz;

use std::path::Path;

use ::image::{DynamicImage, EncodableLayout, ImageBuffer, ImageFormat, Pixel, PixelWithColorType};

use crate::error::{Error, Result};
use crate::grid::{FlowField, Grid};

/// The largest width or height (in pixels) any decoder accepts: 2^15.
pub const MAX_SIDE: usize = 1 << 15;

/// `Ok` when `width` x `height` is a plausible raster size (both in 1..=[`MAX_SIDE`]).
fn check_size(width: usize, height: usize) -> Result<(), String> {
    if (1..=MAX_SIDE).contains(&width) && (1..=MAX_SIDE).contains(&height) {
        Ok(())
    } else {
        Err(format!("absurd size {width}x{height} (each side must be 1..={MAX_SIDE})"))
    }
}

/// `Ok` when a buffer of `got` bytes holds exactly the `expected` bytes of its format.
fn check_len(expected: usize, got: usize) -> Result<(), String> {
    match got.cmp(&expected) {
        std::cmp::Ordering::Less => Err(format!("truncated: expected {expected} bytes, got {got}")),
        std::cmp::Ordering::Greater => {
            Err(format!("{} trailing bytes: expected {expected} bytes, got {got}", got - expected))
        }
        std::cmp::Ordering::Equal => Ok(()),
    }
}

/// Decodes consecutive 4-byte floats, little- or big-endian.
fn f32s(bytes: &[u8], little_endian: bool) -> impl Iterator<Item = f32> + '_ {
    bytes.chunks_exact(4).map(move |b| {
        let b = [b[0], b[1], b[2], b[3]];
        if little_endian { f32::from_le_bytes(b) } else { f32::from_be_bytes(b) }
    })
}

/// Reads the file at `path` and decodes it; every failure becomes [`Error::file`].
fn read_with<T>(path: &Path, decode: impl FnOnce(&[u8]) -> Result<T, String>) -> Result<T> {
    let bytes = std::fs::read(path).map_err(|e| Error::read(path, e))?;
    decode(&bytes).map_err(|message| Error::file(path, message))
}

/// Writes already encoded bytes to `path` (created or truncated); every failure becomes
/// [`Error::file`].
fn write_with(path: &Path, encoded: Result<Vec<u8>, String>) -> Result<()> {
    let bytes = encoded.map_err(|message| Error::file(path, message))?;
    std::fs::write(path, bytes).map_err(|e| Error::file(path, e))
}

/// Decodes PNG bytes (any colour type and bit depth).
fn decode_png(bytes: &[u8]) -> Result<DynamicImage, String> {
    ::image::load_from_memory_with_format(bytes, ImageFormat::Png).map_err(not_png)
}

/// The message for bytes the PNG decoder refused.
fn not_png(e: ::image::ImageError) -> String {
    format!("not a valid PNG: {e}")
}

/// Encodes `width` x `height` pixels of type `P` (row-major samples) as PNG.
fn encode_png<P>(width: usize, height: usize, samples: Vec<P::Subpixel>) -> Result<Vec<u8>, String>
where
    P: Pixel + PixelWithColorType,
    [P::Subpixel]: EncodableLayout,
{
    check_size(width, height)?;
    let buffer = ImageBuffer::<P, _>::from_raw(width as u32, height as u32, samples).ok_or_else(|| {
        format!("{width}x{height} image needs {} samples", width * height * P::CHANNEL_COUNT as usize)
    })?;
    let mut png = Vec::new();
    buffer
        .write_with_encoder(::image::codecs::png::PngEncoder::new(&mut png))
        .map_err(|e| format!("PNG encoding failed: {e}"))?;
    Ok(png)
}

/// Flow file formats, chosen by extension: `.flo`, `.npy`, `.png` (KITTI).
pub const FLOW_EXTENSIONS: [&str; 3] = ["flo", "npy", "png"];

/// Reads a flow file by its extension (see [`FLOW_EXTENSIONS`]); KITTI pixels marked
/// invalid and `.flo` unknowns read as NaN.
pub fn read_flow(path: impl AsRef<Path>) -> Result<FlowField> {
    let path = path.as_ref();
    match extension(path).as_str() {
        "flo" => flo::read_flo(path),
        "npy" => npy::read_npy_flow(path),
        "png" => kitti_flow::read_kitti_flow_png(path).map(|(flow, _)| flow),
        _ => Err(unknown_flow_extension(path)),
    }
}

/// The (width, height) of a flow file (see [`read_flow`]) from its header and length alone,
/// with every check [`read_flow`] makes but those on the values: cheap enough to check a
/// folder of flows before any is used.
pub fn read_flow_size(path: impl AsRef<Path>) -> Result<(usize, usize)> {
    use std::io::Read;
    let path = path.as_ref();
    let file = std::fs::File::open(path).map_err(|e| Error::read(path, e))?;
    let file_len = file.metadata().map_err(|e| Error::read(path, e))?.len() as usize;
    // The longest header read: an NPY dict or a PNG's chunks before its pixels.
    const HEAD: u64 = 1 << 20;
    let mut head = Vec::new();
    file.take(HEAD).read_to_end(&mut head).map_err(|e| Error::read(path, e))?;
    match extension(path).as_str() {
        "flo" => flo::flo_size(&head, file_len),
        "npy" => npy::npy_flow_size(&head, file_len),
        "png" => kitti_flow::kitti_flow_png_size(&head),
        _ => return Err(unknown_flow_extension(path)),
    }
    .map_err(|message| Error::file(path, message))
}

/// Writes a flow file by its extension (see [`FLOW_EXTENSIONS`]); in a KITTI PNG the
/// non-finite pixels are marked invalid.
pub fn write_flow(path: impl AsRef<Path>, flow: &FlowField) -> Result<()> {
    let path = path.as_ref();
    match extension(path).as_str() {
        "flo" => flo::write_flo(path, flow),
        "npy" => npy::write_npy_flow(path, flow),
        "png" => {
            let valid = Grid { width: flow.width, height: flow.height, data: flow.data.iter().map(|uv| uv.iter().all(|v| v.is_finite())).collect() };
            kitti_flow::write_kitti_flow_png(path, flow, &valid)
        }
        _ => Err(unknown_flow_extension(path)),
    }
}

fn extension(path: &Path) -> String {
    path.extension().and_then(|e| e.to_str()).unwrap_or("").to_ascii_lowercase()
}

fn unknown_flow_extension(path: &Path) -> Error {
    Error::file(path, format!("unknown flow format: expected one of .{}", FLOW_EXTENSIONS.join(", .")))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn flow_files_round_trip_by_extension() {
        let dir = tempfile::tempdir().unwrap();
        let flow = Grid { width: 3, height: 2, data: vec![[1.5, -2.0], [0.25, 3.0], [-7.0, 0.0], [1.0, 1.0], [2.0, -0.5], [0.0, 0.125]] };
        for ext in FLOW_EXTENSIONS {
            let p = dir.path().join(format!("f.{ext}"));
            write_flow(&p, &flow).unwrap();
            assert_eq!(read_flow(&p).unwrap(), flow, "{ext}");
        }
        let e = write_flow(dir.path().join("f.txt"), &flow).unwrap_err().to_string();
        assert!(e.ends_with("unknown flow format: expected one of .flo, .npy, .png"), "{e}");
    }

    #[test]
    fn sizes_outside_one_to_max_side_are_rejected() {
        assert!(check_size(1, MAX_SIDE).is_ok());
        assert_eq!(check_size(0, 5).unwrap_err(), "absurd size 0x5 (each side must be 1..=32768)");
        assert!(check_size(MAX_SIDE + 1, 1).is_err());
    }

    #[test]
    fn length_messages_say_truncated_or_trailing() {
        assert_eq!(check_len(2457612, 100).unwrap_err(), "truncated: expected 2457612 bytes, got 100");
        assert_eq!(check_len(10, 12).unwrap_err(), "2 trailing bytes: expected 10 bytes, got 12");
        assert!(check_len(7, 7).is_ok());
    }

    #[test]
    fn f32s_reads_both_byte_orders() {
        let x = 1.5f32;
        let le = x.to_le_bytes();
        let be = x.to_be_bytes();
        assert_eq!(f32s(&le, true).collect::<Vec<_>>(), [x]);
        assert_eq!(f32s(&be, false).collect::<Vec<_>>(), [x]);
    }

    #[test]
    fn path_wrappers_name_the_file() {
        let dir = tempfile::tempdir().unwrap();
        let missing = dir.path().join("missing.bin");
        let err = read_with(&missing, |b| Ok(b.len())).unwrap_err();
        assert_eq!(err.to_string(), format!("{}: file not found", missing.display()));

        let file = dir.path().join("x.bin");
        write_with(&file, Ok(vec![1, 2, 3])).unwrap();
        assert_eq!(read_with(&file, |b| Ok(b.to_vec())).unwrap(), [1, 2, 3]);
        let err = read_with(&file, |_| Err::<(), _>("bad".to_string())).unwrap_err();
        assert_eq!(err.to_string(), format!("{}: bad", file.display()));

        let err = write_with(&dir.path().join("no/such/dir.bin"), Ok(vec![])).unwrap_err();
        assert!(err.to_string().contains("dir.bin: "), "{err}");
        let err = write_with(&file, Err("cannot encode".into())).unwrap_err();
        assert_eq!(err.to_string(), format!("{}: cannot encode", file.display()));
    }
}
