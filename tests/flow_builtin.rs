//! The built-in DIS flow on synthetic pairs with known flow: translations, an affine
//! warp, a camera rotation with and without a pose prior; thread-count determinism; odd
//! sizes; invalid input.

mod common;

use flowdepth::camera::{Intrinsics, Pose};
use flowdepth::flow::builtin::{BuiltinFlow, Preset};
use flowdepth::flow::{FlowEstimator, PosePrior};
use flowdepth::grid::{FlowField, Grid, RgbImage};
use flowdepth::Error;
use nalgebra::{Matrix3, Rotation3, Translation3, Vector3};

/// A smooth, non-periodic grey texture: a sum of sinusoids with pseudo-random
/// directions, frequencies and phases, in about 20..235.
fn texture(x: f64, y: f64) -> f64 {
    let mut state = 0x2545_f491_u64;
    let mut next = || {
        state = state.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
        (state >> 11) as f64 / (1u64 << 53) as f64
    };
    let mut v = 0.0;
    for i in 0..12 {
        let angle = next() * std::f64::consts::TAU;
        let freq = 0.06 + 0.5 * next() / (1.0 + 0.25 * i as f64);
        let phase = next() * std::f64::consts::TAU;
        v += (freq * (angle.cos() * x + angle.sin() * y) + phase).sin() / (1.0 + 0.2 * i as f64);
    }
    128.0 + 30.0 * v
}

fn render(w: usize, h: usize, f: impl Fn(f64, f64) -> f64) -> RgbImage {
    let data = (0..w * h)
        .map(|i| {
            let g = f((i % w) as f64, (i / w) as f64).round().clamp(0.0, 255.0) as u8;
            [g, g, g]
        })
        .collect();
    Grid { width: w, height: h, data }
}

/// A target and source where target pixel p is seen at `map(p)` in the source, given
/// `inverse` (source pixel -> target coordinates); returns the true flow too.
fn warped_pair(
    w: usize,
    h: usize,
    map: impl Fn(f64, f64) -> (f64, f64),
    inverse: impl Fn(f64, f64) -> (f64, f64),
) -> (RgbImage, RgbImage, Vec<Option<[f64; 2]>>) {
    let target = render(w, h, texture);
    let source = render(w, h, |x, y| {
        let (tx, ty) = inverse(x, y);
        texture(tx, ty)
    });
    let truth = (0..w * h)
        .map(|i| {
            let (x, y) = ((i % w) as f64, (i / w) as f64);
            let (sx, sy) = map(x, y);
            // Only pixels still seen in the source have a meaningful flow.
            (sx >= 0.0 && sx <= (w - 1) as f64 && sy >= 0.0 && sy <= (h - 1) as f64).then_some([sx - x, sy - y])
        })
        .collect();
    (target, source, truth)
}

#[derive(Debug)]
struct Errors {
    mean: f64,
    median: f64,
}

/// End-point errors over the pixels with truth at least `margin` from the border.
fn errors(flow: &FlowField, truth: &[Option<[f64; 2]>], margin: usize) -> Errors {
    let (w, h) = (flow.width, flow.height);
    let mut e: Vec<f64> = (margin..h - margin)
        .flat_map(|y| (margin..w - margin).map(move |x| y * w + x))
        .filter_map(|i| truth[i].map(|t| (flow.data[i][0] as f64 - t[0]).hypot(flow.data[i][1] as f64 - t[1])))
        .collect();
    assert!(!e.is_empty());
    e.sort_by(f64::total_cmp);
    Errors { mean: e.iter().sum::<f64>() / e.len() as f64, median: e[e.len() / 2] }
}

/// Mean end-point error over the pixels with truth at least `margin` from the border.
fn epe(flow: &FlowField, truth: &[Option<[f64; 2]>], margin: usize) -> f64 {
    errors(flow, truth, margin).mean
}

fn in_pool<T: Send>(threads: usize, f: impl FnOnce() -> T + Send) -> T {
    rayon::ThreadPoolBuilder::new().num_threads(threads).build().unwrap().install(f)
}

#[test]
fn recovers_subpixel_translations_with_every_preset() {
    for (du, dv) in [(2.3, -1.6), (-6.7, 4.2)] {
        let (target, source, truth) = warped_pair(128, 96, |x, y| (x + du, y + dv), |x, y| (x - du, y - dv));
        // `fast` works at 1/4 resolution (32 x 24 pixels here, where this texture is
        // close to aliasing): 0.3 px at full resolution is 0.075 px at its level.
        for (preset, tolerance) in [(Preset::Fast, 0.3), (Preset::Medium, 0.15), (Preset::Accurate, 0.15)] {
            let flow = BuiltinFlow::new(preset).estimate(&target, &source, None).unwrap();
            assert_eq!((flow.width, flow.height), (128, 96));
            let e = epe(&flow, &truth, 8);
            assert!(e < tolerance, "{preset}: translation ({du}, {dv}): EPE {e:.3}");
        }
    }
}

#[test]
fn recovers_an_affine_warp() {
    // Zoom by 4% and rotate by 3 degrees about the image centre, plus a shift.
    let (w, h) = (128usize, 96usize);
    let (cx, cy) = (63.5, 47.5);
    let (s, a) = (1.04f64, 3f64.to_radians());
    let m = Matrix3::new(s * a.cos(), -s * a.sin(), 0.0, s * a.sin(), s * a.cos(), 0.0, 0.0, 0.0, 1.0);
    let inv = m.try_inverse().unwrap();
    let apply = |m: &Matrix3<f64>, x: f64, y: f64, shift: (f64, f64)| {
        let p = m * Vector3::new(x - cx, y - cy, 1.0);
        (p.x + cx + shift.0, p.y + cy + shift.1)
    };
    let (target, source, truth) = warped_pair(
        w,
        h,
        |x, y| apply(&m, x, y, (1.5, -0.5)),
        |x, y| apply(&inv, x - 1.5, y + 0.5, (0.0, 0.0)),
    );
    for preset in [Preset::Medium, Preset::Accurate] {
        let flow = BuiltinFlow::new(preset).estimate(&target, &source, None).unwrap();
        let e = epe(&flow, &truth, 8);
        assert!(e < 0.25, "{preset}: affine warp EPE {e:.3}");
    }
}

#[test]
fn identical_images_give_zero_flow() {
    let image = render(64, 48, texture);
    let flow = BuiltinFlow::default().estimate(&image, &image, None).unwrap();
    let max = flow.data.iter().map(|f| f[0].abs().max(f[1].abs())).fold(0.0f32, f32::max);
    assert!(max < 0.05, "max |flow| {max}");
}

#[test]
fn flow_is_bit_identical_for_one_and_two_threads() {
    let (target, source, _) = warped_pair(150, 101, |x, y| (x + 3.3, y - 1.2), |x, y| (x - 3.3, y + 1.2));
    for preset in Preset::ALL {
        let estimator = BuiltinFlow::new(preset);
        let one = in_pool(1, || estimator.estimate(&target, &source, None).unwrap());
        let two = in_pool(2, || estimator.estimate(&target, &source, None).unwrap());
        // Again, now with the estimator's reused buffers.
        let again = in_pool(2, || estimator.estimate(&target, &source, None).unwrap());
        let bits = |f: &FlowField| f.data.iter().flat_map(|p| [p[0].to_bits(), p[1].to_bits()]).collect::<Vec<_>>();
        assert!(bits(&one) == bits(&two), "{preset}: 1 and 2 threads differ");
        assert!(bits(&two) == bits(&again), "{preset}: a repeated call differs");
    }
    // With a pose prior too (its candidates on the coarse levels).
    let k = Intrinsics { fx: 150.0, fy: 150.0, cx: 79.5, cy: 59.5 };
    let (target, source, _, prior) = rotated_scene(160, 120, k, 12f64.to_radians(), Vector3::new(0.05, 0.0, 0.0), 5.0);
    for preset in Preset::ALL {
        let estimator = BuiltinFlow::new(preset);
        let one = in_pool(1, || estimator.estimate(&target, &source, Some(&prior)).unwrap());
        let two = in_pool(2, || estimator.estimate(&target, &source, Some(&prior)).unwrap());
        let bits = |f: &FlowField| f.data.iter().flat_map(|p| [p[0].to_bits(), p[1].to_bits()]).collect::<Vec<_>>();
        assert!(bits(&one) == bits(&two), "{preset} with a prior: 1 and 2 threads differ");
    }
}

#[test]
fn tiny_and_odd_sizes_do_not_panic() {
    for (w, h) in [(1, 1), (2, 2), (7, 5), (5, 7), (1, 50), (50, 1), (9, 9), (17, 3), (33, 17), (65, 31)] {
        let target = render(w, h, texture);
        let source = render(w, h, |x, y| texture(x - 1.0, y));
        for preset in Preset::ALL {
            let flow = BuiltinFlow::new(preset).estimate(&target, &source, None).unwrap();
            assert_eq!((flow.width, flow.height), (w, h), "{preset} {w}x{h}");
            assert!(flow.data.iter().all(|f| f[0].is_finite() && f[1].is_finite()), "{preset} {w}x{h}: non-finite flow");
        }
    }
    let empty: RgbImage = Grid { width: 0, height: 0, data: vec![] };
    assert!(BuiltinFlow::default().estimate(&empty, &empty, None).unwrap().is_empty());
}

#[test]
fn mismatched_or_malformed_inputs_are_invalid() {
    let a = render(32, 24, texture);
    let b = render(24, 32, texture);
    let err = BuiltinFlow::default().estimate(&a, &b, None).unwrap_err();
    assert!(matches!(err, Error::InvalidInput { ref field, .. } if field == "source"), "{err}");
    let broken: RgbImage = Grid { width: 32, height: 24, data: vec![[0; 3]; 10] };
    let err = BuiltinFlow::default().estimate(&a, &broken, None).unwrap_err();
    assert!(matches!(err, Error::InvalidInput { .. }), "{err}");
}

#[test]
fn presets_parse_by_name() {
    for preset in Preset::ALL {
        assert_eq!(preset.name().parse::<Preset>().unwrap(), preset);
    }
    assert_eq!("MEDIUM".parse::<Preset>().unwrap(), Preset::Medium);
    assert_eq!(Preset::default(), Preset::Medium);
    assert!("slow".parse::<Preset>().is_err());
    let mut params = Preset::Fast.params();
    params.patch_stride = 0;
    assert!(BuiltinFlow::with_params(params).is_err());
}

/// A camera turning by `yaw` (about its y axis) and moving by `t` in front of a textured
/// plane at depth `depth`: the flow is the plane's homography K (R + t n^T / depth) K^-1.
fn rotated_scene(w: usize, h: usize, k: Intrinsics, yaw: f64, t: Vector3<f64>, depth: f64) -> (RgbImage, RgbImage, Vec<Option<[f64; 2]>>, PosePrior) {
    let rotation = Rotation3::from_axis_angle(&Vector3::y_axis(), yaw);
    let n = Vector3::new(0.0, 0.0, 1.0);
    let hmat = k.matrix() * (rotation.matrix() + t * n.transpose() / depth) * k.inverse_matrix();
    let hinv = hmat.try_inverse().unwrap();
    let project = |m: &Matrix3<f64>, x: f64, y: f64| {
        let q = m * Vector3::new(x, y, 1.0);
        (q.x / q.z, q.y / q.z)
    };
    let (target, source, truth) = warped_pair(w, h, |x, y| project(&hmat, x, y), |x, y| project(&hinv, x, y));
    let prior = PosePrior { k_target: k, k_source: k, t_ts: Pose::from_parts(Translation3::from(t), rotation) };
    (target, source, truth, prior)
}

#[test]
fn pose_prior_recovers_a_large_rotation_that_plain_coarse_to_fine_misses() {
    // 20 degrees of yaw at f = 150: about 55 px of flow on a 160 px wide image.
    let (w, h) = (160, 120);
    let k = Intrinsics { fx: 150.0, fy: 150.0, cx: 79.5, cy: 59.5 };
    let (target, source, truth, prior) = rotated_scene(w, h, k, 20f64.to_radians(), Vector3::new(0.05, 0.0, 0.0), 5.0);
    let mean_truth = truth.iter().flatten().map(|t| t[0].hypot(t[1])).sum::<f64>() / truth.iter().flatten().count() as f64;
    assert!(mean_truth > 45.0, "the scene's flow should be large, got {mean_truth:.1} px");
    let estimator = BuiltinFlow::default();
    let with_prior = errors(&estimator.estimate(&target, &source, Some(&prior)).unwrap(), &truth, 8);
    let without = errors(&estimator.estimate(&target, &source, None).unwrap(), &truth, 8);
    // Pixels whose source position is near where the rotated view cuts off are the
    // hardest; most of the image is recovered to a fraction of a pixel.
    assert!(with_prior.median < 0.5 && with_prior.mean < 2.0, "with the prior: {with_prior:?}");
    assert!(without.mean > 5.0, "without the prior the flow should fail: {without:?}");
}

#[test]
fn a_wrong_pose_prior_does_not_force_its_flow() {
    // The images are a small translation; the prior claims a 10 degree turn. The final
    // flow is refined freely in 2-D, so it follows the images, not the prior.
    let (target, source, truth) = warped_pair(128, 96, |x, y| (x + 2.5, y - 1.0), |x, y| (x - 2.5, y + 1.0));
    let k = Intrinsics { fx: 120.0, fy: 120.0, cx: 63.5, cy: 47.5 };
    let rotation = Rotation3::from_axis_angle(&Vector3::y_axis(), 10f64.to_radians());
    let prior = PosePrior { k_target: k, k_source: k, t_ts: Pose::from_parts(Translation3::new(0.1, 0.0, 0.0), rotation) };
    let flow = BuiltinFlow::default().estimate(&target, &source, Some(&prior)).unwrap();
    let e = epe(&flow, &truth, 8);
    assert!(e < 0.2, "EPE {e:.3} with a wrong prior");
}


/// A flow estimator that drops the pose prior it is given.
struct WithoutPrior(BuiltinFlow);

impl FlowEstimator for WithoutPrior {
    fn name(&self) -> &str {
        "builtin without prior"
    }

    fn estimate(&self, target: &RgbImage, source: &RgbImage, _prior: Option<&PosePrior>) -> flowdepth::Result<FlowField> {
        self.0.estimate(target, source, None)
    }
}

#[test]
fn a_correct_prior_does_not_hurt_real_stereo_depth() {
    // The rectified stereo pairs of shared/data as two-view windows (pure x baseline, the
    // infinite-depth flow 0 on KITTI and +33 px on Middlebury, whose principal points
    // differ): the prior's candidates must not pull patches away from the true disparity.
    let (Some(data), Some(_), Some(_)) = (common::shared_data(""), common::shared_data("middlebury_stereo_2014"), common::shared_data("kitti_stereo_2015")) else { return };
    use flowdepth::bench::depth::{score_stereo, stereo_pairs, stereo_proposal};
    for (name, pair) in stereo_pairs(&data).unwrap() {
        let with = score_stereo(name, &pair, &stereo_proposal(&pair, &BuiltinFlow::default()).unwrap());
        let without = score_stereo(name, &pair, &stereo_proposal(&pair, &WithoutPrior(BuiltinFlow::default())).unwrap());
        assert!(with.coverage >= 0.7, "{name}: coverage {:.3}", with.coverage);
        for (w, n) in [(with.abs_rel_metric, without.abs_rel_metric), (with.abs_rel_median_scaled, without.abs_rel_median_scaled)] {
            assert!(w <= 1.1 * n + 0.005, "{name}: abs_rel {w:.4} with the prior, {n:.4} without ({with:?} / {without:?})");
        }
    }
}

#[test]
fn kitti_odometry_poses_perturbed_by_1_and_5_deg_are_refined_back() {
    // The flow issue's refinement criterion on the committed frames 20-27 of KITTI_sequence_1
    // (`flowdepth bench depth` gives the figure over 51 pairs of the whole sequence).
    let seq = flowdepth::eval::datasets::kitti_odometry::load(&common::data_dir().join("kitti_odometry/KITTI_sequence_1")).unwrap();
    // poses.txt holds all 50 poses; only these frames' images are committed.
    let frames = seq.frames.iter().filter(|f| f.image.exists()).map(|f| f.load()).collect::<flowdepth::Result<Vec<_>>>().unwrap();
    let r = flowdepth::bench::depth::refine_from_perturbed(&frames, seq.scene.min_baseline_m(), 1.0, 5.0, &BuiltinFlow::default(), 7).unwrap();
    assert!(r.pairs >= 6, "{} pairs", r.pairs);
    let (rot, dir) = flowdepth::bench::medians(&r.errors);
    println!("{} pairs: median {rot:.3} deg rotation, {dir:.3} deg translation direction ({:?})", r.pairs, r.errors);
    assert!(rot <= 0.1 && dir <= 1.0, "median {rot:.3} deg / {dir:.3} deg over {:?}", r.errors);
}
