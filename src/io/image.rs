//! Colour images: PNG (8- or 16-bit) and JPEG in, 8-bit RGB PNG out, raw buffers.
//!
//! Decoding always yields 8-bit RGB: gray is replicated to three channels, alpha is
//! dropped (not composited), 16-bit samples are scaled to 8 bits (v * 255 / 65535,
//! rounded). Raw buffers are row-major, interleaved RGB8 (3 channels) or gray8 (1).

use std::path::Path;

use ::image::Rgb;

use super::{check_len, check_size, encode_png, read_with, write_with};
use crate::grid::{Grid, RgbImage};

/// Decodes PNG or JPEG bytes (format detected from the content) to 8-bit RGB.
pub fn decode_image(bytes: &[u8]) -> Result<RgbImage, String> {
    let image = ::image::load_from_memory(bytes).map_err(|e| format!("not a valid PNG or JPEG image: {e}"))?;
    let rgb = image.to_rgb8();
    let (width, height) = (rgb.width() as usize, rgb.height() as usize);
    let pixels = rgb.pixels().map(|p| p.0).collect();
    Ok(Grid { width, height, data: pixels })
}

/// Reads a PNG or JPEG file as 8-bit RGB (see [`decode_image`]).
pub fn read_image(path: impl AsRef<Path>) -> crate::Result<RgbImage> {
    read_with(path.as_ref(), decode_image)
}

/// Encodes an RGB image as an 8-bit RGB PNG. Fails only for an empty or oversized image.
pub fn encode_png_rgb(image: &RgbImage) -> Result<Vec<u8>, String> {
    encode_png::<Rgb<u8>>(image.width, image.height, image.data.concat())
}

/// Writes an RGB image as an 8-bit RGB PNG file.
pub fn write_png_rgb(path: impl AsRef<Path>, image: &RgbImage) -> crate::Result<()> {
    write_with(path.as_ref(), encode_png_rgb(image))
}

/// Wraps a raw row-major buffer of `channels` = 3 (RGB8) or 1 (gray8, replicated) bytes
/// per pixel; its length must be exactly `width * height * channels`.
pub fn rgb_from_raw(bytes: &[u8], width: usize, height: usize, channels: usize) -> Result<RgbImage, String> {
    check_size(width, height)?;
    if channels != 1 && channels != 3 {
        return Err(format!("raw images have 1 (gray8) or 3 (RGB8) channels, not {channels}"));
    }
    check_len(width * height * channels, bytes.len())?;
    let pixels = match channels {
        3 => bytes.chunks_exact(3).map(|p| [p[0], p[1], p[2]]).collect(),
        _ => bytes.iter().map(|&g| [g; 3]).collect(),
    };
    Ok(Grid { width, height, data: pixels })
}

#[cfg(test)]
mod tests {
    use ::image::{ImageBuffer, ImageFormat, Luma, LumaA, Rgba};

    use super::*;

    fn encode<P: ::image::PixelWithColorType>(buffer: ImageBuffer<P, Vec<P::Subpixel>>, format: ImageFormat) -> Vec<u8>
    where
        [P::Subpixel]: ::image::EncodableLayout,
    {
        let mut bytes = std::io::Cursor::new(Vec::new());
        buffer.write_to(&mut bytes, format).unwrap();
        bytes.into_inner()
    }

    fn sample_rgb() -> RgbImage {
        let data = (0..12u8).map(|i| [i * 20, 255 - i * 20, i]).collect();
        Grid::from_vec(4, 3, data).unwrap()
    }

    #[test]
    fn rgb_png_round_trips_exactly() {
        let image = sample_rgb();
        assert_eq!(decode_image(&encode_png_rgb(&image).unwrap()).unwrap(), image);
    }

    #[test]
    fn path_round_trip() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("a.png");
        write_png_rgb(&path, &sample_rgb()).unwrap();
        assert_eq!(read_image(&path).unwrap(), sample_rgb());
        let missing = read_image(dir.path().join("b.png")).unwrap_err().to_string();
        assert!(missing.ends_with("b.png: file not found"), "{missing}");
    }

    #[test]
    fn gray_gray_alpha_and_rgba_become_rgb() {
        let gray = ImageBuffer::from_fn(2, 2, |x, y| Luma([(10 * x + 100 * y) as u8]));
        let rgb = decode_image(&encode(gray, ImageFormat::Png)).unwrap();
        assert_eq!(rgb.data, [[0; 3], [10; 3], [100; 3], [110; 3]]);

        let gray_alpha = ImageBuffer::from_fn(1, 1, |_, _| LumaA([7u8, 0]));
        assert_eq!(decode_image(&encode(gray_alpha, ImageFormat::Png)).unwrap().data, [[7; 3]]);

        let rgba = ImageBuffer::from_fn(1, 1, |_, _| Rgba([1u8, 2, 3, 4]));
        assert_eq!(decode_image(&encode(rgba, ImageFormat::Png)).unwrap().data, [[1, 2, 3]]);
    }

    #[test]
    fn sixteen_bit_is_scaled_to_eight() {
        let gray16 = ImageBuffer::from_fn(3, 1, |x, _| Luma([[0u16, 257 * 100, 65535][x as usize]]));
        let rgb = decode_image(&encode(gray16, ImageFormat::Png)).unwrap();
        assert_eq!(rgb.data, [[0; 3], [100; 3], [255; 3]]);
    }

    #[test]
    fn jpeg_decodes_approximately() {
        let flat = ImageBuffer::from_fn(16, 8, |_, _| ::image::Rgb([200u8, 100, 50]));
        let rgb = decode_image(&encode(flat, ImageFormat::Jpeg)).unwrap();
        assert_eq!((rgb.width, rgb.height), (16, 8));
        for p in &rgb.data {
            for (got, want) in p.iter().zip([200i32, 100, 50]) {
                assert!((*got as i32 - want).abs() <= 3, "{p:?}");
            }
        }
    }

    /// Pixels are taken as stored: an EXIF orientation (a phone's portrait JPEG, stored
    /// landscape and tagged "rotate 90") is not applied, so a frame's intrinsics and its
    /// answer's maps refer to the stored pixel grid.
    #[test]
    fn an_exif_orientation_is_not_applied() {
        use ::image::ImageDecoder;
        // TIFF, big-endian: one IFD entry, Orientation (0x0112), SHORT, 1 value: 6.
        let exif = [b"MM\0*\0\0\0\x08\0\x01".as_slice(), &[0x01, 0x12, 0, 3, 0, 0, 0, 1, 0, 6, 0, 0], &[0; 4]].concat();
        let mut jpeg = Vec::new();
        let mut encoder = ::image::codecs::jpeg::JpegEncoder::new(&mut jpeg);
        ::image::ImageEncoder::set_exif_metadata(&mut encoder, exif).unwrap();
        encoder.encode(&[200u8, 100, 50].repeat(16 * 8), 16, 8, ::image::ExtendedColorType::Rgb8).unwrap();
        let mut decoder = ::image::codecs::jpeg::JpegDecoder::new(std::io::Cursor::new(&jpeg)).unwrap();
        assert_eq!(decoder.orientation().unwrap(), ::image::metadata::Orientation::Rotate90);
        let rgb = decode_image(&jpeg).unwrap();
        assert_eq!((rgb.width, rgb.height), (16, 8));
    }

    #[test]
    fn garbage_and_truncated_input_are_rejected() {
        let err = decode_image(b"hello").unwrap_err();
        assert!(err.starts_with("not a valid PNG or JPEG image"), "{err}");
        let png = encode_png_rgb(&sample_rgb()).unwrap();
        assert!(decode_image(&png[..png.len() / 2]).is_err());
    }

    #[test]
    fn empty_image_cannot_be_encoded() {
        let empty = RgbImage::filled(0, 3, [0; 3]);
        assert_eq!(encode_png_rgb(&empty).unwrap_err(), "absurd size 0x3 (each side must be 1..=32768)");
    }

    #[test]
    fn raw_buffers_are_length_checked() {
        let rgb = rgb_from_raw(&[1, 2, 3, 4, 5, 6], 2, 1, 3).unwrap();
        assert_eq!(rgb.data, [[1, 2, 3], [4, 5, 6]]);
        let gray = rgb_from_raw(&[9, 8], 1, 2, 1).unwrap();
        assert_eq!((gray.width, gray.height, gray.data), (1, 2, vec![[9; 3], [8; 3]]));
        assert_eq!(rgb_from_raw(&[0; 5], 2, 1, 3).unwrap_err(), "truncated: expected 6 bytes, got 5");
        assert_eq!(
            rgb_from_raw(&[0; 8], 2, 1, 4).unwrap_err(),
            "raw images have 1 (gray8) or 3 (RGB8) channels, not 4"
        );
        assert!(rgb_from_raw(&[], 0, 0, 3).is_err());
    }
}
