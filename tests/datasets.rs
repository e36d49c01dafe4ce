//! Dataset readers on real files: their poses must make real frame pairs consistent.

mod common;

use std::path::{Path, PathBuf};

use flowdepth::camera::{Pose, relative_pose};
use flowdepth::eval::datasets::{Sequence, icl_nuim, kitti_odometry, middlebury_stereo, seven_scenes};
use flowdepth::grid::ScalarMap;
use nalgebra::Point3;

fn shared_data() -> Option<PathBuf> {
    let p = Path::new(env!("CARGO_MANIFEST_DIR")).join("../shared/data");
    if p.is_dir() {
        Some(p)
    } else {
        println!("skipped: {} is absent", p.display());
        None
    }
}

/// Median relative difference between frame j's depth and frame i's depth warped into
/// frame j with the relative pose `t_ji` (frame i camera -> frame j camera).
fn depth_consistency(seq: &Sequence, i: usize, j: usize, t_ji: &Pose) -> f64 {
    let (fi, fj) = (&seq.frames[i], &seq.frames[j]);
    let di: ScalarMap = fi.ground_truth(640, 480).unwrap().unwrap();
    let dj: ScalarMap = fj.ground_truth(640, 480).unwrap().unwrap();
    let (ki, kj) = (fi.intrinsics, fj.intrinsics);
    let mut rel = Vec::new();
    for (p, &z) in di.data.iter().enumerate().step_by(7) {
        if z <= 0.0 {
            continue;
        }
        let (r, c) = ((p / di.width) as f64, (p % di.width) as f64);
        let x = Point3::new((c - ki.cx) / ki.fx, (r - ki.cy) / ki.fy, 1.0) * z as f64;
        let y = t_ji * x;
        if y.z <= 0.0 {
            continue;
        }
        let (u, v) = ((kj.fx * y.x / y.z + kj.cx).round(), (kj.fy * y.y / y.z + kj.cy).round());
        if u < 0.0 || v < 0.0 || u >= 640.0 || v >= 480.0 {
            continue;
        }
        let zj = *dj.get(v as usize, u as usize) as f64;
        if zj > 0.0 {
            rel.push(((zj - y.z) / zj).abs());
        }
    }
    assert!(rel.len() > 1000, "only {} pixels overlap", rel.len());
    rel.sort_by(f64::total_cmp);
    rel[rel.len() / 2]
}

/// c2w poses make the depth of one frame agree with the next's; read as w2c they do not.
fn assert_poses_are_c2w(seq: &Sequence, i: usize, j: usize, tolerance: f64) {
    let (a, b) = (seq.frames[i].c2w, seq.frames[j].c2w);
    let as_c2w = depth_consistency(seq, i, j, &relative_pose(&a, &b));
    let as_w2c = depth_consistency(seq, i, j, &relative_pose(&a.inverse(), &b.inverse()));
    println!("frames {i} -> {j}: median relative depth difference {as_c2w:.4} as c2w, {as_w2c:.4} as w2c");
    assert!(as_c2w < tolerance, "{as_c2w}");
    assert!(as_w2c > 2.0 * as_c2w, "w2c {as_w2c} vs c2w {as_c2w}");
}

#[test]
fn icl_nuim_poses_and_depth_are_consistent() {
    let root = common::data_dir().join("icl_nuim_augmented/livingroom1_clean_micro");
    let seq = icl_nuim::load(&root, &root.join("trajectory_open3d_estimated.log"), 0..40).unwrap();
    assert_eq!(seq.frames.len(), 40);
    assert_eq!(icl_nuim::read_log(&root.join("trajectory_open3d_estimated.log")).unwrap().len(), 211);
    assert_poses_are_c2w(&seq, 0, 10, 0.01);
    assert_poses_are_c2w(&seq, 20, 39, 0.01);
    let frame = seq.frames[3].load().unwrap();
    assert_eq!((frame.image.width, frame.image.height), (640, 480));
}

#[test]
fn seven_scenes_registered_depth_is_consistent_with_the_poses() {
    let Some(data) = shared_data() else { return };
    let seq = seven_scenes::load(&data.join("seven_scenes/redkitchen"), 200..215).unwrap();
    // Registered from f = 585 to the colour camera's f = 525: a smaller footprint.
    let gt = seq.frames[0].ground_truth(640, 480).unwrap().unwrap();
    let covered = gt.data.iter().filter(|&&z| z > 0.0).count() as f64 / gt.len() as f64;
    assert!((0.6..0.85).contains(&covered), "coverage {covered}");
    assert_poses_are_c2w(&seq, 0, 14, 0.02);
}

#[test]
fn kitti_odometry_poses_move_about_1_2_m_per_frame_forward() {
    let seq = kitti_odometry::load(&common::data_dir().join("kitti_odometry/KITTI_sequence_1")).unwrap();
    assert_eq!(seq.frames.len(), 51);
    assert!((seq.frames[0].intrinsics.fx - 707.0912).abs() < 1e-9);
    for i in 20..27 {
        let t = relative_pose(&seq.frames[i + 1].c2w, &seq.frames[i].c2w).translation.vector;
        // Frame i + 1's camera sits about 1.2 m straight ahead (+z) of frame i's.
        assert!((1.0..1.4).contains(&t.norm()) && t.z > 0.9 * t.norm(), "{i}: {t:?}");
    }
}

/// Median reprojection error eps (pixels) of the flow-to-depth layer: the distance of
/// the flow's end points from the epipolar lines of the pose.
fn median_epipolar_error(flow: &flowdepth::grid::FlowField, frame: &flowdepth::pipeline::Frame, k_source: &flowdepth::camera::Intrinsics, t_ts: &Pose) -> f64 {
    let view = flowdepth::proposal::TwoView { k_target: &frame.intrinsics, k_source, t_ts };
    let mut eps: Vec<f64> = (0..flow.height)
        .step_by(5)
        .flat_map(|r| (0..flow.width).step_by(5).map(move |c| (r, c)))
        .filter_map(|(r, c)| flowdepth::proposal::triangulate_pixel(&view, c as f64, r as f64, flow.get(r, c).map(f64::from)))
        .map(|(_, e)| e)
        .collect();
    eps.sort_by(f64::total_cmp);
    eps[eps.len() / 2]
}

#[test]
fn kitti_odometry_poses_fit_the_flow_of_a_real_pair() {
    use flowdepth::flow::FlowEstimator;
    let seq = kitti_odometry::load(&common::data_dir().join("kitti_odometry/KITTI_sequence_1")).unwrap();
    let (t, s) = (seq.frames[22].load().unwrap(), seq.frames[23].load().unwrap());
    let flow = flowdepth::flow::builtin::BuiltinFlow::new(flowdepth::flow::builtin::Preset::Fast).estimate(&t.image, &s.image, None).unwrap();
    let as_c2w = median_epipolar_error(&flow, &t, &s.intrinsics, &relative_pose(&t.c2w, &s.c2w));
    let as_w2c = median_epipolar_error(&flow, &t, &s.intrinsics, &relative_pose(&t.c2w.inverse(), &s.c2w.inverse()));
    println!("KITTI 22 -> 23: median epipolar error {as_c2w:.3} px as c2w, {as_w2c:.3} px as w2c");
    assert!(as_c2w < 1.0, "{as_c2w}");
    assert!(as_w2c > 2.0 * as_c2w);
}

#[test]
fn middlebury_calibration_gives_the_documented_depth_range() {
    let Some(data) = shared_data() else { return };
    let pair = middlebury_stereo::load(&data.join("middlebury_stereo_2014/trainingQ/Motorcycle")).unwrap();
    let valid: Vec<f32> = pair.depth.data.iter().copied().filter(|&d| d > 0.0).collect();
    let (lo, hi) = valid.iter().fold((f32::MAX, 0f32), |(a, b), &d| (a.min(d), b.max(d)));
    assert!((1.9..2.1).contains(&lo) && (4.4..4.7).contains(&hi), "{lo}..{hi}");
    assert!((pair.baseline_m - 0.193001).abs() < 1e-9);
    assert!((pair.right.intrinsics.cx - pair.left.intrinsics.cx - 32.778).abs() < 1e-6);
}
