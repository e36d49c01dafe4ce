//! The `io` codecs on real files: fixtures copied under `tests/data/` (see its README)
//! and, when the folder exists, non-redistributable data read from `../shared/data`.

mod common;

use std::path::PathBuf;

use common::shared_data as shared;
use flowdepth::grid::{FlowField, Grid, RgbImage, ScalarMap};
use flowdepth::io::{depth, flo, image, kitti_flow, npy, pfm, viz};

fn fixture(relative: &str) -> PathBuf {
    PathBuf::from(concat!(env!("CARGO_MANIFEST_DIR"), "/tests/data")).join(relative)
}


/// (fraction of pixels with a finite positive value, min, max of those).
fn valid_stats(values: impl Iterator<Item = f32>) -> (f64, f32, f32) {
    let (mut n, mut valid, mut lo, mut hi) = (0usize, 0usize, f32::INFINITY, f32::NEG_INFINITY);
    for v in values {
        n += 1;
        if v.is_finite() && v > 0.0 {
            valid += 1;
            lo = lo.min(v);
            hi = hi.max(v);
        }
    }
    (valid as f64 / n as f64, lo, hi)
}

fn assert_near(what: &str, got: f64, want: f64, tolerance: f64) {
    assert!((got - want).abs() <= tolerance, "{what}: got {got}, want {want} +- {tolerance}");
}

fn kitti_disparity() -> ScalarMap {
    depth::read_depth_png(fixture("kitti_stereo_2015/training/disp_occ_0/000046_10.png"), 256.0).unwrap()
}

#[test]
fn middlebury_flo_decodes_and_round_trips_bit_exactly() {
    let path = fixture("middlebury_flow/Urban/flow10.flo");
    let flow = flo::read_flo(&path).unwrap();
    assert_eq!((flow.width, flow.height), (640, 480));
    let components = || flow.data.iter().flatten().copied();
    assert!(components().all(f32::is_finite), "the file has no unknown flow");
    let lo = components().fold(f32::INFINITY, f32::min);
    let hi = components().fold(f32::NEG_INFINITY, f32::max);
    assert_near("min u/v", lo as f64, -21.3, 0.05);
    assert_near("max u/v", hi as f64, 8.5, 0.05);

    assert_eq!(flo::encode_flo(&flow).unwrap(), std::fs::read(&path).unwrap(), ".flo re-encodes to the same bytes");
    let npy = npy::encode_npy_flow(&flow);
    assert_eq!(npy::decode_npy_flow(&npy).unwrap(), flow, "NPY round trip");

    let rgb = viz::flow_to_rgb(&flow, None);
    assert!(rgb.data.iter().all(|&c| c != [0; 3]), "known flow is never black");
    assert!(image::decode_image(&image::encode_png_rgb(&rgb).unwrap()).unwrap() == rgb);
}

#[test]
fn middlebury_flo_cut_short_is_rejected_with_its_sizes() {
    let bytes = std::fs::read(fixture("middlebury_flow/Urban/flow10.flo")).unwrap();
    assert_eq!(flo::decode_flo(&bytes[..100]).unwrap_err(), "truncated: expected 2457612 bytes, got 100");
}

#[test]
fn middlebury_2014_pfm_disparity() {
    let disparity = pfm::read_pfm(fixture("middlebury_stereo_2014/trainingQ/Motorcycle/disp0GT.pfm")).unwrap();
    assert_eq!((disparity.width, disparity.height), (741, 497));
    let (valid, lo, hi) = valid_stats(disparity.data.iter().copied());
    assert_near("valid fraction", valid, 0.979, 0.002);
    assert_near("min disparity", lo as f64, 9.2, 0.05);
    assert_near("max disparity", hi as f64, 62.9, 0.05);
    assert!(disparity.data.iter().all(|d| d.is_finite() || *d == f32::INFINITY), "invalid is +inf");
}

/// Mean absolute gray difference between `left` and `right` shifted by `disparity`
/// (left (x, y) ~ right (x - d, y)), over pixels with a finite disparity that lands inside.
fn stereo_error(left: &RgbImage, right: &RgbImage, disparity: &ScalarMap) -> f64 {
    let gray = |img: &RgbImage, r: usize, c: usize| img.get(r, c).iter().map(|&v| v as f64).sum::<f64>() / 3.0;
    let (mut sum, mut n) = (0.0, 0usize);
    for r in 0..left.height {
        for c in 0..left.width {
            let d = *disparity.get(r, c) as f64;
            let x = c as f64 - d;
            if d.is_finite() && x >= 0.0 && x < (left.width - 1) as f64 {
                let (x0, f) = (x.floor() as usize, x.fract());
                let warped = (1.0 - f) * gray(right, r, x0) + f * gray(right, r, x0 + 1);
                sum += (gray(left, r, c) - warped).abs();
                n += 1;
            }
        }
    }
    sum / n as f64
}

#[test]
fn middlebury_2014_pfm_rows_are_top_down() {
    let (Some(im0), Some(im1)) = (
        shared("middlebury_stereo_2014/trainingQ/Motorcycle/im0.png"),
        shared("middlebury_stereo_2014/trainingQ/Motorcycle/im1.png"),
    ) else {
        return;
    };
    let (left, right) = (image::read_image(im0).unwrap(), image::read_image(im1).unwrap());
    let disparity = pfm::read_pfm(fixture("middlebury_stereo_2014/trainingQ/Motorcycle/disp0GT.pfm")).unwrap();
    let upside_down = Grid { data: disparity.rows().rev().flatten().copied().collect(), ..disparity.clone() };
    let zero = ScalarMap::filled(disparity.width, disparity.height, 0.0);
    let (warped, flipped, none) = (
        stereo_error(&left, &right, &disparity),
        stereo_error(&left, &right, &upside_down),
        stereo_error(&left, &right, &zero),
    );
    eprintln!("Motorcycle photometric error: GT disparity {warped:.1}, upside-down {flipped:.1}, zero {none:.1}");
    assert!(warped < 0.4 * none && warped < 0.5 * flipped);
}

#[test]
fn kitti_2015_disparity_png() {
    let disparity = kitti_disparity();
    assert_eq!((disparity.width, disparity.height), (1242, 375));
    let (valid, lo, hi) = valid_stats(disparity.data.iter().copied());
    assert_near("valid fraction", valid, 0.118, 0.001);
    assert_near("min disparity", lo as f64, 4.9, 0.05);
    assert_near("max disparity", hi as f64, 65.7, 0.05);
    let png = depth::encode_depth_png16(&disparity, 256.0).unwrap();
    assert_eq!(depth::decode_depth_png(&png, 256.0).unwrap(), disparity, "values k/256 round-trip exactly");
    let npy = npy::encode_npy_map(&disparity);
    assert_eq!(npy::decode_npy_map(&npy).unwrap(), disparity);
}

#[test]
fn kitti_flow_png_from_real_disparity() {
    let disparity = kitti_disparity();
    let flow: FlowField = Grid {
        data: disparity.data.iter().map(|&d| [-d, 0.0]).collect(),
        ..Grid::filled(disparity.width, disparity.height, [0.0; 2])
    };
    let valid = Grid {
        data: disparity.data.iter().map(|&d| d > 0.0).collect(),
        ..Grid::filled(disparity.width, disparity.height, false)
    };

    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("000046_10_flow.png");
    kitti_flow::write_kitti_flow_png(&path, &flow, &valid).unwrap();
    let (back, back_valid) = kitti_flow::read_kitti_flow_png(&path).unwrap();
    assert_eq!(back_valid, valid);
    for ((a, b), ok) in flow.data.iter().zip(&back.data).zip(&valid.data) {
        if *ok {
            assert!((a[0] - b[0]).abs() <= 1.0 / 64.0 && b[1] == 0.0, "{a:?} vs {b:?}");
        } else {
            assert!(b[0].is_nan() && b[1].is_nan());
        }
    }
}

#[test]
fn seven_scenes_depth_png_from_shared_data() {
    let Some(path) = shared("seven_scenes/redkitchen/frame-000000.depth.png") else { return };
    let depth = depth::read_depth_png(&path, 1000.0).unwrap();
    assert_eq!((depth.width, depth.height), (640, 480));
    let (valid, lo, hi) = valid_stats(depth.data.iter().copied());
    eprintln!("7-Scenes frame 0: {:.1}% valid, {lo:.3}-{hi:.3} m", 100.0 * valid);
    assert_near("valid fraction", valid, 0.892, 0.005);
    assert_near("min depth", lo as f64, 0.80, 0.01);
    assert_near("max depth", hi as f64, 3.49, 0.01);
    let viz = viz::depth_to_rgb(&depth, None);
    let black = viz.data.iter().filter(|&&c| c == [0; 3]).count();
    assert_eq!(black, depth.data.iter().filter(|&&d| d == 0.0).count(), "exactly the pixels without depth are black");
}

#[test]
fn real_images_decode_to_rgb() {
    let cases = [
        ("middlebury_flow/Urban/frame10.png", (640, 480)),
        ("kitti_odometry/KITTI_sequence_1/image_l/000000.png", (1226, 370)),
        ("seven_scenes/redkitchen/frame-000000.color.jpg", (640, 480)),
    ];
    for (relative, size) in cases {
        let Some(path) = shared(relative) else { continue };
        let rgb = image::read_image(&path).unwrap();
        assert_eq!((rgb.width, rgb.height), size, "{relative}");
        if relative.contains("kitti_odometry") {
            assert!(rgb.data.iter().all(|[r, g, b]| r == g && g == b), "gray is replicated");
        }
    }
}

#[test]
fn missing_and_malformed_files_name_the_path() {
    let missing = fixture("does/not/exist.flo");
    assert_eq!(flo::read_flo(&missing).unwrap_err().to_string(), format!("{}: file not found", missing.display()));
    let png = fixture("kitti_stereo_2015/training/disp_occ_0/000046_10.png");
    let err = flo::read_flo(&png).unwrap_err().to_string();
    assert!(err.starts_with(&format!("{}: not a .flo file: bad tag", png.display())), "{err}");
    let err = kitti_flow::read_kitti_flow_png(&png).unwrap_err().to_string();
    assert!(err.ends_with("KITTI flow PNG must be 16-bit RGB, got L16"), "{err}");
}

/// `read_flow_size` reads only a flow file's header and length, and gives the size and the
/// refusals (truncated data, wrong format, wrong colour type) that decoding the file gives.
#[test]
fn flow_sizes_from_headers_agree_with_the_decoders() {
    let dir = tempfile::tempdir().unwrap();
    let flow: FlowField = Grid { width: 7, height: 5, data: (0..35).map(|i| [i as f32 * 0.25, -(i as f32)]).collect() };
    for ext in ["flo", "npy", "png"] {
        let path = dir.path().join(format!("a_b.{ext}"));
        flowdepth::io::write_flow(&path, &flow).unwrap();
        assert_eq!(flowdepth::io::read_flow_size(&path).unwrap(), (7, 5), "{ext}");
        let bytes = std::fs::read(&path).unwrap();
        // Cut short: flo and npy know their data length from the header; a PNG's pixels are
        // only checked when decoded, so its cut is within the header chunk.
        let cut = if ext == "png" { 20 } else { bytes.len() - 8 };
        std::fs::write(&path, &bytes[..cut]).unwrap();
        let sized = flowdepth::io::read_flow_size(&path).unwrap_err().to_string();
        let decoded = flowdepth::io::read_flow(&path).unwrap_err().to_string();
        assert!(sized.starts_with(&format!("{}: ", path.display())), "{sized}");
        if ext == "png" {
            assert!(sized.contains("not a valid PNG") && decoded.contains("not a valid PNG"), "{sized} / {decoded}");
        } else {
            assert_eq!(sized, decoded, "{ext}: the same refusal");
        }
    }
    let depth = fixture("kitti_stereo_2015/training/disp_occ_0/000046_10.png");
    let err = flowdepth::io::read_flow_size(&depth).unwrap_err().to_string();
    assert!(err.ends_with("KITTI flow PNG must be 16-bit RGB, got L16"), "{err}");
    let urban = fixture("middlebury_flow/Urban/flow10.flo");
    assert_eq!(flowdepth::io::read_flow_size(&urban).unwrap(), (640, 480));
}
