//! KITTI raw (Geiger et al., IJRR 2013): a drive folder `<date>/<date>_drive_NNNN_sync/`
//! beside the date's calibration files.
//!
//! ```text
//! <date>/calib_cam_to_cam.txt    K_0c, R_rect_00, P_rect_0c, S_rect_0c (c = 0..3)
//! <date>/calib_velo_to_cam.txt   R, T: velodyne -> (unrectified) camera 0
//! <date>/calib_imu_to_velo.txt   R, T: IMU/GPS -> velodyne
//! <drive>/image_0c/data/NNNNNNNNNN.png, image_0c/timestamps.txt
//! <drive>/oxts/data/NNNNNNNNNN.txt   30 values: lat, lon, alt, roll, pitch, yaw, vn, ve, vf, ...
//! <drive>/velodyne_points/data/NNNNNNNNNN.bin   float32 x, y, z, reflectance
//! <drive>/proj_depth/groundtruth/image_0c/NNNNNNNNNN.png   (KITTI depth benchmark, /256)
//! ```
//!
//! Poses (camera-to-world of rectified camera `c`, the camera whose images are read):
//! each OXTS packet gives the IMU pose by the standard Mercator projection of the KITTI
//! devkit (`convertOxtsToPose`) and pykitti: with the earth radius r = 6378137 m and
//! scale s = cos(lat_0) of the **first** packet, t = (s r lon pi/180,
//! s r ln tan((90 + lat) pi/360), alt), R = Rz(yaw) Ry(pitch) Rx(roll); the first packet's
//! pose is the origin (T_w_imu,i = inv(T_0) T_i, so world = the first IMU frame: x forward,
//! y left, z up). The camera from the calibration chain T_cam_imu = T2 R_rect_00
//! T_cam0_velo T_velo_imu, where T2 is the rectified camera's offset along x from camera 0,
//! P_rect_0c[0][3] / P_rect_0c[0][0] (pykitti's `T_cam2_velo`); then
//! T_w_cam = T_w_imu inv(T_cam_imu). Intrinsics are P_rect_0c's.
//!
//! Ground truth: the depth benchmark's `proj_depth/groundtruth` PNGs where present (in the
//! drive folder, or under a separate `data_depth_annotated` root), else the velodyne scan
//! projected into the image (points with x >= 0 in the velodyne frame; P = P_rect_0c
//! R_rect_00 T_cam0_velo; pixel = the rounded projection, our pixel-centre convention,
//! where Monodepth2's `generate_depth_map` also subtracts 1; the nearest point wins).

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use nalgebra::{Matrix3, Matrix3x4, Matrix4, Rotation3, Vector3};

use super::{DepthFile, Sequence, SequenceFrame};
use crate::camera::{Intrinsics, Pose, pose_from_rows};
use crate::error::{Error, Result};
use crate::grid::{Grid, ScalarMap};
use crate::select::ScenePreset;

/// WGS84 equatorial radius used by the KITTI devkit, metres.
pub const EARTH_RADIUS_M: f64 = 6378137.0;

/// `key: numbers` lines of a KITTI calibration file (lines that are not all numbers, like
/// `calib_time`, are left out).
pub fn read_calib(path: &Path) -> Result<BTreeMap<String, Vec<f64>>> {
    let text = std::fs::read_to_string(path).map_err(|e| Error::read(path, e))?;
    Ok(text
        .lines()
        .filter_map(|line| {
            let (key, rest) = line.split_once(':')?;
            let values: Option<Vec<f64>> = rest.split_whitespace().map(|t| t.parse().ok()).collect();
            values.filter(|v| !v.is_empty()).map(|v| (key.trim().to_owned(), v))
        })
        .collect())
}

fn entry<'a>(calib: &'a BTreeMap<String, Vec<f64>>, key: &str, len: usize, path: &Path) -> Result<&'a [f64]> {
    match calib.get(key) {
        Some(v) if v.len() == len => Ok(v),
        Some(v) => Err(Error::file(path, format!("{key} has {} numbers, expected {len}", v.len()))),
        None => Err(Error::file(path, format!("no {key}"))),
    }
}

fn rigid(r: &[f64], t: &[f64]) -> Matrix4<f64> {
    let mut m = Matrix4::identity();
    for i in 0..3 {
        for j in 0..3 {
            m[(i, j)] = r[i * 3 + j];
        }
        m[(i, 3)] = t[i];
    }
    m
}

/// The calibration of one recording day.
#[derive(Debug, Clone)]
pub struct Calibration {
    /// P_rect_0c, c = 0..3 (3x4).
    pub p_rect: [Matrix3x4<f64>; 4],
    /// S_rect_0c: rectified image size (width, height).
    pub size_rect: [(usize, usize); 4],
    /// R_rect_00 as a 4x4 transform.
    pub r_rect_00: Matrix4<f64>,
    /// Velodyne -> unrectified camera 0.
    pub t_cam0_velo: Matrix4<f64>,
    /// IMU -> velodyne.
    pub t_velo_imu: Matrix4<f64>,
}

impl Calibration {
    /// Reads the three calibration files of a date folder.
    pub fn load(date_dir: &Path) -> Result<Self> {
        let cam_path = date_dir.join("calib_cam_to_cam.txt");
        let cam = read_calib(&cam_path)?;
        let mut p_rect = [Matrix3x4::zeros(); 4];
        let mut size_rect = [(0, 0); 4];
        for c in 0..4 {
            p_rect[c] = Matrix3x4::from_row_slice(entry(&cam, &format!("P_rect_0{c}"), 12, &cam_path)?);
            let s = entry(&cam, &format!("S_rect_0{c}"), 2, &cam_path)?;
            size_rect[c] = (s[0].round() as usize, s[1].round() as usize);
        }
        let r = Matrix3::from_row_slice(entry(&cam, "R_rect_00", 9, &cam_path)?);
        let mut r_rect_00 = Matrix4::identity();
        r_rect_00.fixed_view_mut::<3, 3>(0, 0).copy_from(&r);
        let velo_path = date_dir.join("calib_velo_to_cam.txt");
        let velo = read_calib(&velo_path)?;
        let t_cam0_velo = rigid(entry(&velo, "R", 9, &velo_path)?, entry(&velo, "T", 3, &velo_path)?);
        let imu_path = date_dir.join("calib_imu_to_velo.txt");
        let imu = read_calib(&imu_path)?;
        let t_velo_imu = rigid(entry(&imu, "R", 9, &imu_path)?, entry(&imu, "T", 3, &imu_path)?);
        Ok(Calibration { p_rect, size_rect, r_rect_00, t_cam0_velo, t_velo_imu })
    }

    /// Intrinsics of rectified camera `c` (from P_rect_0c).
    pub fn intrinsics(&self, c: usize) -> Intrinsics {
        let p = &self.p_rect[c];
        Intrinsics { fx: p[(0, 0)], fy: p[(1, 1)], cx: p[(0, 2)], cy: p[(1, 2)] }
    }

    /// Velodyne -> rectified camera `c` (pykitti's `T_cam{c}_velo`).
    pub fn t_cam_velo(&self, c: usize) -> Matrix4<f64> {
        let mut t2 = Matrix4::identity();
        t2[(0, 3)] = self.p_rect[c][(0, 3)] / self.p_rect[c][(0, 0)];
        t2 * self.r_rect_00 * self.t_cam0_velo
    }

    /// IMU -> rectified camera `c`.
    pub fn t_cam_imu(&self, c: usize) -> Matrix4<f64> {
        self.t_cam_velo(c) * self.t_velo_imu
    }

    /// The 3x4 projection of velodyne points into image `c` (Monodepth2's
    /// `P_rect_0c R_rect_00 T_cam0_velo`).
    pub fn velo_to_image(&self, c: usize) -> [[f64; 4]; 3] {
        let m = self.p_rect[c] * self.r_rect_00 * self.t_cam0_velo;
        std::array::from_fn(|r| std::array::from_fn(|k| m[(r, k)]))
    }
}

/// One OXTS packet: the 30 values of `dataformat.txt`.
pub type Oxts = [f64; 30];

/// Indices into an [`Oxts`] packet.
pub mod oxts {
    pub const LAT: usize = 0;
    pub const LON: usize = 1;
    pub const ALT: usize = 2;
    pub const ROLL: usize = 3;
    pub const PITCH: usize = 4;
    pub const YAW: usize = 5;
    /// Forward velocity, m/s.
    pub const VF: usize = 8;
}

/// The OXTS packets of a drive, in frame order.
pub fn read_oxts(drive: &Path) -> Result<Vec<Oxts>> {
    let dir = drive.join("oxts/data");
    let numbers = super::numbered_files(&dir, "", ".txt")?;
    if numbers.is_empty() {
        return Err(Error::file(&dir, "no OXTS packets (NNNNNNNNNN.txt)"));
    }
    numbers
        .iter()
        .enumerate()
        .map(|(i, &n)| {
            let path = dir.join(format!("{n:010}.txt"));
            if n != i {
                return Err(Error::file(&path, format!("packet {n} where {i} was expected: packets must be numbered from 0 without gaps")));
            }
            let v = super::numbers(&path)?;
            v.try_into().map_err(|v: Vec<f64>| Error::file(&path, format!("{} values, expected 30", v.len())))
        })
        .collect()
}

/// IMU poses in the world of the first packet (see the module doc).
pub fn imu_poses(packets: &[Oxts]) -> Vec<Matrix4<f64>> {
    let Some(first) = packets.first() else { return Vec::new() };
    let scale = (first[oxts::LAT] * std::f64::consts::PI / 180.0).cos();
    let pose = |p: &Oxts| {
        let t = Vector3::new(
            scale * p[oxts::LON] * std::f64::consts::PI * EARTH_RADIUS_M / 180.0,
            scale * EARTH_RADIUS_M * ((90.0 + p[oxts::LAT]) * std::f64::consts::PI / 360.0).tan().ln(),
            p[oxts::ALT],
        );
        let r = Rotation3::from_axis_angle(&Vector3::z_axis(), p[oxts::YAW])
            * Rotation3::from_axis_angle(&Vector3::y_axis(), p[oxts::PITCH])
            * Rotation3::from_axis_angle(&Vector3::x_axis(), p[oxts::ROLL]);
        let mut m = Matrix4::identity();
        m.fixed_view_mut::<3, 3>(0, 0).copy_from(r.matrix());
        m.fixed_view_mut::<3, 1>(0, 3).copy_from(&t);
        m
    };
    let origin = pose(first).try_inverse().expect("a rigid transform is invertible");
    packets.iter().map(|p| origin * pose(p)).collect()
}

/// Seconds of a KITTI timestamp `YYYY-MM-DD HH:MM:SS.fffffffff` since 1970-01-01 (UTC
/// calendar arithmetic; only differences matter).
pub fn parse_timestamp(s: &str) -> Option<f64> {
    let (date, time) = s.trim().split_once(' ')?;
    let d: Vec<i64> = date.split('-').map(|t| t.parse().ok()).collect::<Option<_>>()?;
    let t: Vec<&str> = time.split(':').collect();
    let ([y, m, day], [hh, mm, ss]) = (d.as_slice(), t.as_slice()) else { return None };
    // Days from civil (H. Hinnant's algorithm).
    let (y, m) = if *m <= 2 { (y - 1, m + 9) } else { (*y, m - 3) };
    let era = y.div_euclid(400);
    let yoe = y - era * 400;
    let doy = (153 * m + 2) / 5 + day - 1;
    let doe = yoe * 365 + yoe / 4 - yoe / 100 + doy;
    let days = era * 146097 + doe - 719468;
    let (hh, mm, ss): (f64, f64, f64) = (hh.parse().ok()?, mm.parse().ok()?, ss.parse().ok()?);
    Some(days as f64 * 86400.0 + hh * 3600.0 + mm * 60.0 + ss)
}

/// The timestamps of a `timestamps.txt`, seconds.
pub fn read_timestamps(path: &Path) -> Result<Vec<f64>> {
    let text = std::fs::read_to_string(path).map_err(|e| Error::file(path, e))?;
    text.lines()
        .filter(|l| !l.trim().is_empty())
        .enumerate()
        .map(|(i, l)| parse_timestamp(l).ok_or_else(|| Error::file(path, format!("line {}: {l:?} is not a timestamp", i + 1))))
        .collect()
}

/// Where to look for ground truth besides the drive folder.
#[derive(Debug, Clone, Default)]
pub struct Options {
    /// A KITTI depth benchmark root (`data_depth_annotated`): `<root>/{train,val}/<drive>/proj_depth/...`.
    pub depth_root: Option<PathBuf>,
}

/// Camera `camera` (2 = left colour, 3 = right colour) of a drive folder
/// `<date>/<date>_drive_NNNN_sync`; frames are the OXTS packets, images need not exist
/// until they are loaded.
pub fn load_drive(drive: &Path, camera: usize, options: &Options) -> Result<Sequence> {
    if camera > 3 {
        return Err(Error::invalid("camera", format!("KITTI has cameras 0-3, not {camera}")));
    }
    let date_dir = drive.parent().filter(|p| !p.as_os_str().is_empty()).unwrap_or(Path::new("."));
    let calib = Calibration::load(date_dir)?;
    let packets = read_oxts(drive)?;
    let t_imu_cam = calib.t_cam_imu(camera).try_inverse().ok_or_else(|| Error::file(date_dir, "the calibration chain is not invertible"))?;
    let stamps = read_timestamps(&drive.join(format!("image_0{camera}/timestamps.txt"))).ok();
    let drive_name = drive.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default();
    let gt_dirs: Vec<PathBuf> = std::iter::once(drive.to_path_buf())
        .chain(options.depth_root.iter().flat_map(|r| ["train", "val", ""].map(|s| r.join(s).join(&drive_name))))
        .map(|d| d.join(format!("proj_depth/groundtruth/image_0{camera}")))
        .collect();
    let k = calib.intrinsics(camera);
    let velo_to_image = calib.velo_to_image(camera);
    let frames = imu_poses(&packets)
        .into_iter()
        .enumerate()
        .map(|(i, t_w_imu)| {
            let name = format!("{i:010}");
            let m = t_w_imu * t_imu_cam;
            // The product's last row is [0, 0, 0, 1] up to rounding: set it exactly.
            let rows: [[f64; 4]; 4] = std::array::from_fn(|r| std::array::from_fn(|c| if r == 3 { f64::from(u8::from(c == 3)) } else { m[(r, c)] }));
            let c2w: Pose = pose_from_rows(&rows, "pose").map_err(|e| Error::file(drive.join(format!("oxts/data/{name}.txt")), e))?;
            let png = gt_dirs.iter().map(|d| d.join(format!("{name}.png"))).find(|p| p.is_file());
            let scan = drive.join(format!("velodyne_points/data/{name}.bin"));
            let depth = match png {
                Some(path) => Some(DepthFile::png(path, 256.0)),
                None if scan.is_file() => Some(DepthFile { velodyne: Some(velo_to_image), ..DepthFile::png(scan, 1.0) }),
                None => None,
            };
            Ok(SequenceFrame {
                image: drive.join(format!("image_0{camera}/data/{name}.png")),
                name,
                intrinsics: k,
                c2w,
                depth,
                resize_to: None,
                timestamp: stamps.as_ref().and_then(|s| s.get(i).copied()),
            })
        })
        .collect::<Result<_>>()?;
    Ok(Sequence { frames, scene: ScenePreset::Outdoor, max_depth_m: 80.0 })
}

/// The points of a velodyne scan (`.bin`, float32 x, y, z, reflectance).
pub fn read_velodyne(path: &Path) -> Result<Vec<[f32; 4]>> {
    let bytes = std::fs::read(path).map_err(|e| Error::file(path, e))?;
    if bytes.len() % 16 != 0 {
        return Err(Error::file(path, format!("{} bytes is not a whole number of 16-byte points", bytes.len())));
    }
    Ok(bytes
        .chunks_exact(16)
        .map(|p| std::array::from_fn(|k| f32::from_le_bytes(p[k * 4..k * 4 + 4].try_into().expect("4 bytes"))))
        .collect())
}

/// Sparse depth of a `width` x `height` image from velodyne points (see the module doc).
pub fn project_velodyne(points: &[[f32; 4]], p: &[[f64; 4]; 3], width: usize, height: usize) -> ScalarMap {
    let mut depth = Grid::filled(width, height, 0.0f32);
    for q in points.iter().filter(|q| q[0] >= 0.0) {
        let x = [f64::from(q[0]), f64::from(q[1]), f64::from(q[2]), 1.0];
        let [u, v, z] = p.map(|row| row.iter().zip(&x).map(|(a, b)| a * b).sum::<f64>());
        if z <= 0.0 {
            continue;
        }
        let (c, r) = ((u / z).round(), (v / z).round());
        if c < 0.0 || r < 0.0 || c >= width as f64 || r >= height as f64 {
            continue;
        }
        let slot = &mut depth.data[r as usize * width + c as usize];
        if *slot == 0.0 || (z as f32) < *slot {
            *slot = z as f32;
        }
    }
    depth
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn timestamps_parse_to_seconds() {
        let a = parse_timestamp("2011-09-26 13:02:25.964389445").unwrap();
        let b = parse_timestamp("2011-09-26 13:02:26.074347616").unwrap();
        assert!((b - a - 0.109958171).abs() < 1e-6);
        // 1970-01-02 00:00:01 is 86401 s.
        assert_eq!(parse_timestamp("1970-01-02 00:00:01"), Some(86401.0));
        assert_eq!(parse_timestamp("nonsense"), None);
    }

    #[test]
    fn velodyne_points_land_where_the_projection_says_nearest_first() {
        let p = [[100.0, 0.0, 50.0, 0.0], [0.0, 100.0, 20.0, 0.0], [0.0, 0.0, 1.0, 0.0]];
        // Here the "velodyne" frame is a camera frame: z forward (x >= 0 is required).
        let points = [[0.5, 0.2, 10.0, 0.0], [1.0, 0.4, 20.0, 0.0], [-1.0, 0.0, 10.0, 0.0], [0.0, 0.0, -5.0, 0.0]];
        let d = project_velodyne(&points, &p, 100, 40);
        // (0.5, 0.2, 10) -> u = 100 * 0.05 + 50 = 55, v = 100 * 0.02 + 20 = 22; the point twice as
        // far along the same ray lands there too but the nearer wins.
        assert_eq!(*d.get(22, 55), 10.0);
        assert_eq!(d.data.iter().filter(|&&z| z > 0.0).count(), 1);
    }
}
