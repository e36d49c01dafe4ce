//! Dataset readers on real files: their poses must make real frame pairs consistent.

mod common;

use std::path::{Path, PathBuf};

use flowdepth::camera::{Pose, relative_pose};
use flowdepth::eval::datasets::{Sequence, deepvideomvs, icl_nuim, kitti_odometry, kitti_raw, middlebury_stereo, scannet, seven_scenes, tum};
use flowdepth::grid::ScalarMap;
use nalgebra::Point3;



/// Median relative difference between frame j's depth and frame i's depth warped into
/// frame j with the relative pose `t_ji` (frame i camera -> frame j camera).
fn depth_consistency(seq: &Sequence, i: usize, j: usize, t_ji: &Pose) -> f64 {
    depth_consistency_at(seq, i, j, t_ji, 640, 480)
}

fn depth_consistency_at(seq: &Sequence, i: usize, j: usize, t_ji: &Pose, width: usize, height: usize) -> f64 {
    let (fi, fj) = (&seq.frames[i], &seq.frames[j]);
    let di: ScalarMap = fi.ground_truth(width, height).unwrap().unwrap();
    let dj: ScalarMap = fj.ground_truth(width, height).unwrap().unwrap();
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
        if u < 0.0 || v < 0.0 || u >= width as f64 || v >= height as f64 {
            continue;
        }
        let zj = *dj.get(v as usize, u as usize) as f64;
        if zj > 0.0 {
            rel.push(((zj - y.z) / zj).abs());
        }
    }
    assert!(rel.len() > 200, "only {} pixels overlap", rel.len());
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
    let Some(root) = common::shared_data("seven_scenes/redkitchen") else { return };
    let seq = seven_scenes::load(&root, 200..215).unwrap();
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
    let Some(root) = common::shared_data("middlebury_stereo_2014/trainingQ/Motorcycle") else { return };
    let pair = middlebury_stereo::load(&root).unwrap();
    let valid: Vec<f32> = pair.depth.data.iter().copied().filter(|&d| d > 0.0).collect();
    let (lo, hi) = valid.iter().fold((f32::MAX, 0f32), |(a, b), &d| (a.min(d), b.max(d)));
    assert!((1.9..2.1).contains(&lo) && (4.4..4.7).contains(&hi), "{lo}..{hi}");
    assert!((pair.baseline_m - 0.193001).abs() < 1e-9);
    assert!((pair.right.intrinsics.cx - pair.left.intrinsics.cx - 32.778).abs() < 1e-6);
}

// ---- KITTI raw: the real calibration and OXTS files of drive 0001 (tests/data/kitti_raw) ----

fn kitti_drive() -> PathBuf {
    common::data_dir().join("kitti_raw/2011_09_26/2011_09_26_drive_0001_sync")
}

#[test]
fn kitti_raw_oxts_poses_move_at_the_recorded_speed() {
    let drive = kitti_drive();
    let seq = kitti_raw::load_drive(&drive, 2, &Default::default()).unwrap();
    assert_eq!(seq.frames.len(), 108);
    let k = seq.frames[0].intrinsics;
    assert!((k.fx - 721.5377).abs() < 1e-9 && (k.cx - 609.5593).abs() < 1e-9 && (k.cy - 172.854).abs() < 1e-9);
    assert!(seq.frames[0].image.ends_with("image_02/data/0000000000.png"));
    // No velodyne scans or proj_depth in the fixture: no ground truth.
    assert!(seq.frames.iter().all(|f| f.depth.is_none()));
    let stamps = kitti_raw::read_timestamps(&drive.join("oxts/timestamps.txt")).unwrap();
    let centres: Vec<_> = seq.frames.iter().map(|f| flowdepth::camera::centre(&f.c2w)).collect();
    let length: f64 = centres.windows(2).map(|w| (w[1] - w[0]).norm()).sum();
    let duration = stamps[107] - stamps[0];
    let speed = length / duration;
    let packets = kitti_raw::read_oxts(&drive).unwrap();
    let vf = packets.iter().map(|p| p[kitti_raw::oxts::VF]).sum::<f64>() / packets.len() as f64;
    println!("camera 02 moved {length:.1} m in {duration:.2} s: {speed:.2} m/s; OXTS forward velocity {vf:.2} m/s");
    assert!((9.5..10.5).contains(&speed), "{speed} m/s");
    assert!((speed - vf).abs() / vf < 0.05, "track {speed} m/s vs recorded vf {vf} m/s");
    // The camera looks where it goes: +z (optical axis) along the motion, frame to frame.
    for i in (0..100).step_by(9) {
        let r = seq.frames[i].c2w.rotation.matrix();
        assert!(((r * r.transpose()) - nalgebra::Matrix3::identity()).abs().max() < 1e-9);
        let motion = (centres[i + 5] - centres[i]).normalize();
        let forward = r.column(2).into_owned();
        assert!(forward.dot(&motion) > 0.98, "frame {i}: optical axis . motion = {}", forward.dot(&motion));
        // Image y (down) points down in the world (IMU z up).
        assert!(r.column(1)[2] < -0.95);
    }
    // The first IMU pose is the world origin: camera 02 sits at -inv(T_cam_imu) there.
    let calib = kitti_raw::Calibration::load(drive.parent().unwrap()).unwrap();
    let t_imu_cam = calib.t_cam_imu(2).try_inverse().unwrap();
    assert!((centres[0] - t_imu_cam.fixed_view::<3, 1>(0, 3).into_owned()).norm() < 1e-9);
    // Camera 02 is about 6 cm left of camera 0 in rectified coordinates (P_rect_02's baseline).
    assert!((calib.p_rect[2][(0, 3)] / calib.p_rect[2][(0, 0)] - 0.0599).abs() < 0.005);
}

/// Copies the drive's calibration and OXTS files into `dir` (the same layout).
fn copy_kitti_drive(dir: &Path) -> PathBuf {
    let src_date = common::data_dir().join("kitti_raw/2011_09_26");
    let date = dir.join("2011_09_26");
    let drive = date.join("2011_09_26_drive_0001_sync");
    std::fs::create_dir_all(drive.join("oxts/data")).unwrap();
    for f in ["calib_cam_to_cam.txt", "calib_velo_to_cam.txt", "calib_imu_to_velo.txt"] {
        std::fs::copy(src_date.join(f), date.join(f)).unwrap();
    }
    for i in 0..3 {
        let name = format!("oxts/data/{i:010}.txt");
        std::fs::copy(src_date.join("2011_09_26_drive_0001_sync").join(&name), drive.join(&name)).unwrap();
    }
    drive
}

#[test]
fn kitti_raw_ground_truth_from_proj_depth_pngs_or_velodyne_scans() {
    // Written here (the fixture has neither): a velodyne scan of a few points for frame 0,
    // and a depth-benchmark PNG for frame 1, with the real calibration.
    let dir = tempfile::tempdir().unwrap();
    let drive = copy_kitti_drive(dir.path());
    std::fs::create_dir_all(drive.join("velodyne_points/data")).unwrap();
    let points: [[f32; 4]; 3] = [[10.0, 0.0, 0.0, 0.5], [20.0, 2.0, -0.5, 0.5], [-5.0, 0.0, 0.0, 0.5]];
    let bytes: Vec<u8> = points.iter().flatten().flat_map(|v| v.to_le_bytes()).collect();
    std::fs::write(drive.join("velodyne_points/data/0000000000.bin"), bytes).unwrap();
    let gt_dir = drive.join("proj_depth/groundtruth/image_02");
    std::fs::create_dir_all(&gt_dir).unwrap();
    let mut png = image::ImageBuffer::<image::Luma<u16>, Vec<u16>>::new(1242, 375);
    png.put_pixel(600, 200, image::Luma([256 * 12 + 128])); // 12.5 m
    png.save(gt_dir.join("0000000001.png")).unwrap();
    let seq = kitti_raw::load_drive(&drive, 2, &Default::default()).unwrap();
    assert_eq!(seq.frames.len(), 3);
    assert!(seq.frames[2].depth.is_none());
    let scan = seq.frames[0].ground_truth(1242, 375).unwrap().unwrap();
    let hits: Vec<(usize, f32)> = scan.data.iter().enumerate().filter(|(_, z)| **z > 0.0).map(|(i, z)| (i, *z)).collect();
    // The point behind the sensor is dropped; the two ahead land in the image at about their
    // range (the velodyne sits ~0.27 m behind the camera).
    assert_eq!(hits.len(), 2, "{hits:?}");
    let (i, z) = hits.iter().copied().find(|h| h.1 < 15.0).unwrap();
    assert!((z - 9.73).abs() < 0.1, "{z}");
    let (r, c) = (i / 1242, i % 1242);
    assert!((c as f64 - 609.6).abs() < 25.0 && (150..260).contains(&r), "({r}, {c})");
    let png = seq.frames[1].ground_truth(1242, 375).unwrap().unwrap();
    assert_eq!(*png.get(200, 600), 12.5);
    assert_eq!(png.data.iter().filter(|&&z| z > 0.0).count(), 1);
}

// ---- TUM RGB-D, ScanNet and DeepVideoMVS: no real files of these here, so the tests
// write a small synthetic sequence (flowdepth's procedural room with exact depth) in each
// layout, read it back and check poses, intrinsics and depth, and that the depth of one
// frame warped by the poses read back lands on the next frame's depth. ----

fn synthetic(width: usize, height: usize) -> (Vec<flowdepth::pipeline::Frame>, Vec<ScalarMap>) {
    use rand::SeedableRng;
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(3);
    flowdepth::eval::fusion_data::synthetic_sequence(&mut rng, flowdepth::select::ScenePreset::Indoor, width, height, 6)
}

fn save_rgb(path: &Path, img: &flowdepth::grid::RgbImage) {
    std::fs::create_dir_all(path.parent().unwrap()).unwrap();
    flowdepth::io::image::write_png_rgb(path, img).unwrap();
}

fn save_depth(path: &Path, depth: &ScalarMap, scale: f32) {
    std::fs::create_dir_all(path.parent().unwrap()).unwrap();
    flowdepth::io::depth::write_depth_png16(path, depth, scale).unwrap();
}

fn rows_text(p: &Pose) -> String {
    flowdepth::camera::pose_to_rows(p).iter().flatten().map(|v| format!("{v:.12e}")).collect::<Vec<_>>().join(" ")
}

fn assert_same_pose(a: &Pose, b: &Pose) {
    assert!((a.to_homogeneous() - b.to_homogeneous()).abs().max() < 1e-9, "{a} vs {b}");
}

/// Depth read back equals the written depth to the PNG's quantisation.
fn assert_depth_round_trips(seq: &Sequence, depths: &[ScalarMap], scale: f32) {
    for (f, d) in seq.frames.iter().zip(depths) {
        let gt = f.ground_truth(d.width, d.height).unwrap().unwrap();
        for (a, b) in gt.data.iter().zip(&d.data) {
            assert!((a - b).abs() <= 0.51 / scale + 1e-6 || *b * scale > 65535.0, "{a} vs {b}");
        }
    }
}

#[test]
fn tum_layout_associates_timestamps_and_reads_quaternion_poses() {
    let (frames, depths) = synthetic(160, 120);
    let dir = tempfile::tempdir().unwrap();
    let root = dir.path();
    let (mut rgb, mut depth, mut gt) = (String::from("# color images\n"), String::from("# depth maps\n"), String::from("# timestamp tx ty tz qx qy qz qw\n"));
    for (i, (f, d)) in frames.iter().zip(&depths).enumerate() {
        let t = 1305031102.0 + i as f64 / 30.0;
        save_rgb(&root.join(format!("rgb/{t:.6}.png")), &f.image);
        save_depth(&root.join(format!("depth/{:.6}.png", t + 0.004)), d, 5000.0);
        rgb += &format!("{t:.6} rgb/{t:.6}.png\n");
        depth += &format!("{:.6} depth/{:.6}.png\n", t + 0.004, t + 0.004);
        // Ground truth at 100 Hz: the sample nearest the frame carries its pose.
        for k in -1i32..=1 {
            let q = nalgebra::UnitQuaternion::from_rotation_matrix(&f.c2w.rotation);
            let p = f.c2w.translation.vector;
            let (tk, pk) = (t + f64::from(k) * 0.01 + 0.001, if k == 0 { p } else { p + nalgebra::Vector3::new(9.0, 9.0, 9.0) });
            gt += &format!("{tk:.4} {} {} {} {} {} {} {}\n", pk.x, pk.y, pk.z, q.i, q.j, q.k, q.w);
        }
    }
    // A colour image without depth within 20 ms is dropped.
    rgb += "1305031200.000000 rgb/missing.png\n";
    for (name, text) in [("rgb.txt", rgb), ("depth.txt", depth), ("groundtruth.txt", gt)] {
        std::fs::write(root.join(name), text).unwrap();
    }
    let k = frames[0].intrinsics;
    let seq = tum::load_with_intrinsics(root, k).unwrap();
    assert_eq!(seq.frames.len(), 6);
    for (a, b) in seq.frames.iter().zip(&frames) {
        assert!((a.c2w.translation.vector - b.c2w.translation.vector).norm() < 1e-6, "translation");
        assert!(flowdepth::camera::rotation_error_deg(&a.c2w, &b.c2w) < 1e-4);
    }
    assert_depth_round_trips(&seq, &depths, 5000.0);
    assert_eq!(seq.frames[0].load().unwrap().image, frames[0].image);
    assert_eq!(tum::intrinsics_for(Path::new("/data/rgbd_dataset_freiburg1_desk")), tum::FREIBURG1);
    let (a, b) = (seq.frames[1].c2w, seq.frames[4].c2w);
    let as_c2w = depth_consistency_at(&seq, 1, 4, &relative_pose(&a, &b), 160, 120);
    let as_w2c = depth_consistency_at(&seq, 1, 4, &relative_pose(&a.inverse(), &b.inverse()), 160, 120);
    assert!(as_c2w < 0.01 && as_w2c > 2.0 * as_c2w, "{as_c2w} vs {as_w2c}");
}

#[test]
fn scannet_layout_is_evaluated_at_depth_resolution_with_registered_depth() {
    let (frames, depths) = synthetic(160, 120);
    let dir = tempfile::tempdir().unwrap();
    let root = dir.path();
    let k = frames[0].intrinsics;
    // Colour at twice the depth's resolution (nearest-neighbour upscaled), as in ScanNet.
    let up = |img: &flowdepth::grid::RgbImage| flowdepth::grid::Grid {
        width: img.width * 2,
        height: img.height * 2,
        data: (0..img.width * img.height * 4).map(|i| *img.get(i / (img.width * 2) / 2, i % (img.width * 2) / 2)).collect(),
    };
    let k_color = [k.fx * 2.0, 0.0, (k.cx + 0.5) * 2.0 - 0.5, 0.0, 0.0, k.fy * 2.0, (k.cy + 0.5) * 2.0 - 0.5, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 1.0];
    let k_depth = [k.fx, 0.0, k.cx, 0.0, 0.0, k.fy, k.cy, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 1.0];
    std::fs::create_dir_all(root.join("intrinsic")).unwrap();
    let text = |v: &[f64]| v.chunks(4).map(|r| r.iter().map(|x| x.to_string()).collect::<Vec<_>>().join(" ")).collect::<Vec<_>>().join("\n");
    std::fs::write(root.join("intrinsic/intrinsic_color.txt"), text(&k_color)).unwrap();
    std::fs::write(root.join("intrinsic/intrinsic_depth.txt"), text(&k_depth)).unwrap();
    std::fs::create_dir_all(root.join("pose")).unwrap();
    for (i, (f, d)) in frames.iter().zip(&depths).enumerate() {
        let color = up(&f.image);
        let path = root.join(format!("color/{i}.jpg"));
        std::fs::create_dir_all(path.parent().unwrap()).unwrap();
        image::RgbImage::from_raw(color.width as u32, color.height as u32, color.data.iter().flatten().copied().collect()).unwrap().save(&path).unwrap();
        save_depth(&root.join(format!("depth/{i}.png")), d, 1000.0);
        std::fs::write(root.join(format!("pose/{i}.txt")), rows_text(&f.c2w)).unwrap();
    }
    // A frame that lost tracking.
    std::fs::write(root.join("pose/6.txt"), "-inf -inf -inf -inf\n-inf -inf -inf -inf\n-inf -inf -inf -inf\n-inf -inf -inf -inf\n").unwrap();
    let seq = scannet::load(root).unwrap();
    assert_eq!(seq.frames.len(), 6);
    let got = seq.frames[0].intrinsics;
    assert!((got.fx - k.fx).abs() < 1e-9 && (got.cx - k.cx).abs() < 1e-9 && (got.cy - k.cy).abs() < 1e-9, "{got:?} vs {k:?}");
    // Same intrinsics after scaling: nothing to register.
    assert!(seq.frames[0].depth.as_ref().unwrap().depth_intrinsics.is_none());
    for (a, b) in seq.frames.iter().zip(&frames) {
        assert_same_pose(&a.c2w, &b.c2w);
    }
    let img = seq.frames[2].load().unwrap().image;
    assert_eq!((img.width, img.height), (160, 120));
    assert_depth_round_trips(&seq, &depths, 1000.0);
    let (a, b) = (seq.frames[0].c2w, seq.frames[3].c2w);
    let as_c2w = depth_consistency_at(&seq, 0, 3, &relative_pose(&a, &b), 160, 120);
    assert!(as_c2w < 0.01, "{as_c2w}");
    // A depth camera with another focal length is registered to the colour camera.
    let mut other = k_depth;
    other[0] *= 1.1;
    other[5] *= 1.1;
    std::fs::write(root.join("intrinsic/intrinsic_depth.txt"), text(&other)).unwrap();
    let seq = scannet::load(root).unwrap();
    let from = seq.frames[0].depth.as_ref().unwrap().depth_intrinsics.unwrap();
    assert!((from.fx - k.fx * 1.1).abs() < 1e-9);
}

#[test]
fn deepvideomvs_layout_reads_poses_k_and_depth() {
    let (frames, depths) = synthetic(160, 120);
    let dir = tempfile::tempdir().unwrap();
    let root = dir.path();
    let k = frames[0].intrinsics;
    std::fs::write(root.join("K.txt"), format!("{} 0 {}\n0 {} {}\n0 0 1\n", k.fx, k.cx, k.fy, k.cy)).unwrap();
    let mut poses = String::new();
    for (i, (f, d)) in frames.iter().zip(&depths).enumerate() {
        save_rgb(&root.join(format!("images/{i:06}.png")), &f.image);
        save_depth(&root.join(format!("depth/{i:06}.png")), d, 1000.0);
        poses += &(rows_text(&f.c2w) + "\n");
    }
    std::fs::write(root.join("poses.txt"), &poses).unwrap();
    let seq = deepvideomvs::load(root).unwrap();
    assert_eq!(seq.frames.len(), 6);
    assert_eq!(seq.frames[0].intrinsics, k);
    for (a, b) in seq.frames.iter().zip(&frames) {
        assert_same_pose(&a.c2w, &b.c2w);
    }
    assert_depth_round_trips(&seq, &depths, 1000.0);
    let (a, b) = (seq.frames[1].c2w, seq.frames[5].c2w);
    let as_c2w = depth_consistency_at(&seq, 1, 5, &relative_pose(&a, &b), 160, 120);
    let as_w2c = depth_consistency_at(&seq, 1, 5, &relative_pose(&a.inverse(), &b.inverse()), 160, 120);
    assert!(as_c2w < 0.01 && as_w2c > 2.0 * as_c2w, "{as_c2w} vs {as_w2c}");
    // One pose line too few is refused with the file's name.
    std::fs::write(root.join("poses.txt"), poses.lines().take(5).collect::<Vec<_>>().join("\n")).unwrap();
    let e = deepvideomvs::load(root).err().unwrap().to_string();
    assert!(e.contains("poses.txt") && e.contains("5 poses for 6 images"), "{e}");
}

#[test]
fn whole_sequence_loaders_find_every_frame() {
    let root = common::data_dir().join("icl_nuim_augmented/livingroom1_clean_micro");
    assert_eq!(icl_nuim::find_trajectory(&root).unwrap().file_name().unwrap(), "trajectory_open3d_estimated.log");
    let seq = icl_nuim::load_all(&root).unwrap();
    assert_eq!(seq.frames.len(), 40);
    assert_eq!(seq.frames[39].number(), Some(39));
    let Some(data) = common::shared_data("") else { return };
    let seq = seven_scenes::load_all(&data.join("seven_scenes/redkitchen")).unwrap();
    assert_eq!((seq.frames.len(), seq.frames[0].number(), seq.frames[299].number()), (300, Some(0), Some(299)));
    let seq = seven_scenes::load_all(&data.join("seven_scenes/redkitchen_png")).unwrap();
    assert_eq!((seq.frames.len(), seq.frames[0].number()), (50, Some(150)));
    let seq = icl_nuim::load_all(&data.join("icl_nuim_augmented/livingroom1_first5")).unwrap();
    assert_eq!(seq.frames.len(), 5);
    assert!(seq.frames[0].image.to_string_lossy().contains("color/"));
}

// ---- TUM RGB-D, ScanNet and DeepVideoMVS on real frames: no files of these datasets are
// available here, so the real Augmented ICL-NUIM frames of the fixture (colour JPEGs copied
// byte for byte, the real depth PNGs, the real trajectory) are written in each layout: TUM
// (timestamped lists, depth re-scaled to 5000 per metre, quaternion ground truth at 100 Hz),
// ScanNet (N.jpg, N.png in mm, 4x4 pose files, 4x4 intrinsics) and DeepVideoMVS (images/,
// depth/ in mm, poses.txt, K.txt). Read back, each must give the ICL-NUIM reader's frames,
// and its poses must make the real depth of frame 0 land on the real depth of frame 10 (read
// as w2c they must not). ----

const REAL_FRAMES: usize = 11;

fn icl_fixture() -> (PathBuf, Sequence) {
    let root = common::data_dir().join("icl_nuim_augmented/livingroom1_clean_micro");
    let seq = icl_nuim::load(&root, &root.join("trajectory_open3d_estimated.log"), 0..REAL_FRAMES).unwrap();
    (root, seq)
}

/// The layout's reading of the real frames agrees with the ICL-NUIM reader's.
fn assert_same_real_frames(seq: &Sequence, icl: &Sequence) {
    assert_eq!(seq.frames.len(), REAL_FRAMES);
    for (a, b) in seq.frames.iter().zip(&icl.frames) {
        assert!((a.c2w.to_homogeneous() - b.c2w.to_homogeneous()).abs().max() < 1e-6, "{}: {} vs {}", a.name, a.c2w, b.c2w);
        assert_eq!(a.intrinsics, b.intrinsics);
    }
    for i in [0, 7] {
        assert_eq!(seq.frames[i].load().unwrap().image, icl.frames[i].load().unwrap().image, "frame {i}");
        let (a, b) = (seq.frames[i].ground_truth(640, 480).unwrap().unwrap(), icl.frames[i].ground_truth(640, 480).unwrap().unwrap());
        assert!(a.data.iter().zip(&b.data).all(|(x, y)| (x - y).abs() <= 1e-6), "frame {i}: depth differs");
        assert!(a.data.iter().filter(|&&z| z > 0.0).count() > a.len() / 2);
    }
    let (p, q) = (seq.frames[0].c2w, seq.frames[10].c2w);
    let as_c2w = depth_consistency(seq, 0, 10, &relative_pose(&p, &q));
    let as_w2c = depth_consistency(seq, 0, 10, &relative_pose(&p.inverse(), &q.inverse()));
    println!("real frames 0 -> 10: median relative depth difference {as_c2w:.4} as c2w, {as_w2c:.4} as w2c");
    assert!(as_c2w < 0.01 && as_w2c > 2.0 * as_c2w, "{as_c2w} vs {as_w2c}");
}

fn depth_mm(path: &Path) -> image::ImageBuffer<image::Luma<u16>, Vec<u16>> {
    image::open(path).unwrap().into_luma16()
}

#[test]
fn tum_layout_of_real_frames_reads_back_the_real_poses_and_depth() {
    let (src, icl) = icl_fixture();
    let dir = tempfile::tempdir().unwrap();
    // A folder name without freiburg1/2/3: the ROS default intrinsics (525, 319.5, 239.5),
    // which are ICL-NUIM's here.
    let root = dir.path().join("icl_livingroom1");
    std::fs::create_dir_all(root.join("rgb")).unwrap();
    std::fs::create_dir_all(root.join("depth")).unwrap();
    let (mut rgb, mut depth, mut gt) = (String::from("# color images\n"), String::from("# depth maps\n"), String::from("# timestamp tx ty tz qx qy qz qw\n"));
    for (i, f) in icl.frames.iter().enumerate() {
        let t = 1311868164.0 + i as f64 / 30.0;
        std::fs::copy(&f.image, root.join(format!("rgb/{t:.6}.jpg"))).unwrap();
        let mm = depth_mm(&src.join(format!("depth/{i:05}.png")));
        assert!(mm.as_raw().iter().all(|&v| u32::from(v) * 5 <= 65535), "frame {i}: depth beyond 13.1 m");
        let scaled = image::ImageBuffer::<image::Luma<u16>, Vec<u16>>::from_raw(mm.width(), mm.height(), mm.as_raw().iter().map(|&v| v * 5).collect()).unwrap();
        let td = t + 0.007;
        scaled.save(root.join(format!("depth/{td:.6}.png"))).unwrap();
        rgb += &format!("{t:.6} rgb/{t:.6}.jpg\n");
        depth += &format!("{td:.6} depth/{td:.6}.png\n");
        let q = nalgebra::UnitQuaternion::from_rotation_matrix(&f.c2w.rotation);
        for k in -1i32..=1 {
            let p = f.c2w.translation.vector + nalgebra::Vector3::new(0.3, 0.0, 0.0) * f64::from(k.abs());
            gt += &format!("{:.4} {:.9} {:.9} {:.9} {:.9} {:.9} {:.9} {:.9}\n", t + 0.002 + f64::from(k) * 0.01, p.x, p.y, p.z, q.i, q.j, q.k, q.w);
        }
    }
    for (name, text) in [("rgb.txt", rgb), ("depth.txt", depth), ("groundtruth.txt", gt)] {
        std::fs::write(root.join(name), text).unwrap();
    }
    let seq = tum::load(&root).unwrap();
    assert!(seq.frames.iter().all(|f| f.timestamp.is_some()));
    assert_same_real_frames(&seq, &icl);
}

#[test]
fn scannet_layout_of_real_frames_reads_back_the_real_poses_and_depth() {
    let (src, icl) = icl_fixture();
    let dir = tempfile::tempdir().unwrap();
    let root = dir.path();
    for d in ["color", "depth", "pose", "intrinsic"] {
        std::fs::create_dir_all(root.join(d)).unwrap();
    }
    let k = icl_nuim::INTRINSICS;
    let k4 = format!("{} 0 {} 0\n0 {} {} 0\n0 0 1 0\n0 0 0 1\n", k.fx, k.cx, k.fy, k.cy);
    std::fs::write(root.join("intrinsic/intrinsic_color.txt"), &k4).unwrap();
    std::fs::write(root.join("intrinsic/intrinsic_depth.txt"), &k4).unwrap();
    for (i, f) in icl.frames.iter().enumerate() {
        std::fs::copy(&f.image, root.join(format!("color/{i}.jpg"))).unwrap();
        std::fs::copy(src.join(format!("depth/{i:05}.png")), root.join(format!("depth/{i}.png"))).unwrap();
        let rows = flowdepth::camera::pose_to_rows(&f.c2w);
        std::fs::write(root.join(format!("pose/{i}.txt")), rows.iter().map(|r| r.map(|v| format!("{v:.12}")).join(" ") + "\n").collect::<String>()).unwrap();
    }
    // A frame that lost tracking is left out.
    std::fs::copy(&icl.frames[0].image, root.join(format!("color/{REAL_FRAMES}.jpg"))).unwrap();
    std::fs::write(root.join(format!("pose/{REAL_FRAMES}.txt")), "-inf -inf -inf -inf\n".repeat(4)).unwrap();
    let seq = scannet::load(root).unwrap();
    assert!(seq.frames.iter().all(|f| f.resize_to.is_none() && f.depth.as_ref().unwrap().depth_intrinsics.is_none()));
    assert_same_real_frames(&seq, &icl);
}

#[test]
fn deepvideomvs_layout_of_real_frames_reads_back_the_real_poses_and_depth() {
    let (src, icl) = icl_fixture();
    let dir = tempfile::tempdir().unwrap();
    let root = dir.path();
    std::fs::create_dir_all(root.join("images")).unwrap();
    std::fs::create_dir_all(root.join("depth")).unwrap();
    let k = icl_nuim::INTRINSICS;
    std::fs::write(root.join("K.txt"), format!("{} 0 {}\n0 {} {}\n0 0 1\n", k.fx, k.cx, k.fy, k.cy)).unwrap();
    let mut poses = String::new();
    for (i, f) in icl.frames.iter().enumerate() {
        std::fs::copy(&f.image, root.join(format!("images/{i:06}.jpg"))).unwrap();
        std::fs::copy(src.join(format!("depth/{i:05}.png")), root.join(format!("depth/{i:06}.png"))).unwrap();
        poses += &(flowdepth::camera::pose_to_rows(&f.c2w).iter().flatten().map(|v| format!("{v:.12}")).collect::<Vec<_>>().join(" ") + "\n");
    }
    std::fs::write(root.join("poses.txt"), poses).unwrap();
    let seq = deepvideomvs::load(root).unwrap();
    assert_same_real_frames(&seq, &icl);
}

#[test]
fn the_16_bit_maximum_is_no_depth() {
    // 7-Scenes marks invalid depth with 65535 as well as 0; no dataset here stores a real
    // depth at the 16-bit maximum.
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("d.png");
    image::ImageBuffer::<image::Luma<u16>, Vec<u16>>::from_raw(3, 1, vec![0, 1500, 65535]).unwrap().save(&path).unwrap();
    let frame = flowdepth::eval::datasets::SequenceFrame {
        name: "0".into(),
        image: dir.path().join("none.png"),
        intrinsics: icl_nuim::INTRINSICS,
        c2w: Pose::identity(),
        depth: Some(flowdepth::eval::datasets::DepthFile::png(path, 1000.0)),
        resize_to: None,
        timestamp: None,
    };
    assert_eq!(frame.ground_truth(3, 1).unwrap().unwrap().data, vec![0.0, 1.5, 0.0]);
}
