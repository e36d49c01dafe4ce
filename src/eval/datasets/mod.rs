//! Readers for real dataset layouts: each turns a folder into frames (image file,
//! intrinsics, camera-to-world pose) with their ground-truth depth, in flowdepth's
//! conventions (OpenCV axes, metres, c2w).
//!
//! | reader | layout | depth ground truth |
//! | --- | --- | --- |
//! | [`seven_scenes`] | `frame-NNNNNN.{color.jpg,depth.png,pose.txt}` | 16-bit PNG, mm (0 and 65535 = none), depth camera (f = 585) registered to colour (f = 525) |
//! | [`icl_nuim`] | `image/NNNNN.jpg`, `depth/NNNNN.png`, Redwood `.log` trajectory | 16-bit PNG, mm |
//! | [`kitti_odometry`] | `image_l/NNNNNN.png`, `calib.txt` (P0, P1), `poses.txt` | none |
//! | [`middlebury_stereo`] | `im0.png`, `im1.png`, `disp0GT.pfm`, `calib.txt` | from disparity |
//! | [`kitti_stereo`] | `image_2/`, `image_3/`, `disp_occ_0/` | from disparity (outside f, B) |
//! | [`kitti_raw`] | `<date>/calib_*.txt`, `<drive>/image_02/data/`, `oxts/data/` | `proj_depth/groundtruth` 16-bit PNG (/256) or projected velodyne scans |
//! | [`tum`] | `rgb.txt`, `depth.txt`, `groundtruth.txt` (timestamps associated within 20 ms) | 16-bit PNG, /5000 |
//! | [`scannet`] | `color/N.jpg`, `depth/N.png`, `pose/N.txt`, `intrinsic/` | 16-bit PNG, mm, registered to the colour camera |
//! | [`deepvideomvs`] | `images/NNNNNN.png`, `depth/NNNNNN.png`, `poses.txt`, `K.txt` | 16-bit PNG, mm |
//!
//! Every reader gives poses camera-to-world, metres, OpenCV axes (see DESIGN.md sec. 1).

pub mod deepvideomvs;
pub mod kitti_raw;
pub mod scannet;
pub mod tum;

use std::path::{Path, PathBuf};

use nalgebra::{Translation3, Vector3};

use crate::camera::{Intrinsics, Pose, pose_from_rows};
use crate::error::{Error, Result};
use crate::grid::{Grid, ScalarMap};
use crate::io::{depth::read_depth_png, image::read_image, pfm::read_pfm};
use crate::pipeline::Frame;
use crate::select::ScenePreset;

/// One frame of a sequence, by reference to its files.
#[derive(Debug, Clone)]
pub struct SequenceFrame {
    pub name: String,
    pub image: PathBuf,
    pub intrinsics: Intrinsics,
    pub c2w: Pose,
    pub depth: Option<DepthFile>,
    /// Resize the image to this (width, height) on load (the intrinsics are already those of
    /// the resized image): ScanNet's 1296x968 colour is evaluated at its depth's 640x480.
    pub resize_to: Option<(usize, usize)>,
    /// Capture time in seconds where the dataset records one (KITTI raw, TUM).
    pub timestamp: Option<f64>,
}

/// A 16-bit depth PNG, possibly from a depth camera with other intrinsics than the
/// colour camera's (sharing its centre and axes): then it is registered on load.
#[derive(Debug, Clone)]
pub struct DepthFile {
    pub path: PathBuf,
    /// Stored value per metre (1000 for millimetres).
    pub scale: f32,
    pub depth_intrinsics: Option<Intrinsics>,
    /// When set, `path` is a KITTI velodyne scan (`.bin`: float32 x, y, z, reflectance per
    /// point) and this 3x4 matrix projects its points (homogeneous, velodyne frame) to the
    /// image: depth = the third coordinate (see [`kitti_raw::project_velodyne`]).
    pub velodyne: Option<[[f64; 4]; 3]>,
}

impl DepthFile {
    /// A 16-bit PNG in the colour camera's geometry, `scale` values per metre.
    pub fn png(path: PathBuf, scale: f32) -> Self {
        DepthFile { path, scale, depth_intrinsics: None, velodyne: None }
    }
}

/// A sequence of frames with the evaluation settings of its dataset.
#[derive(Debug, Clone)]
pub struct Sequence {
    pub frames: Vec<SequenceFrame>,
    pub scene: ScenePreset,
    /// Ground truth beyond this is not evaluated (indoor 10 m, KITTI 80 m).
    pub max_depth_m: f64,
}

impl SequenceFrame {
    /// The frame with its decoded image.
    pub fn load(&self) -> Result<Frame> {
        let mut image = read_image(&self.image)?;
        if let Some((w, h)) = self.resize_to.filter(|&(w, h)| (w, h) != (image.width, image.height)) {
            image = resize_rgb(&image, w, h);
        }
        Ok(Frame { name: self.name.clone(), image, intrinsics: self.intrinsics, c2w: self.c2w })
    }

    /// The frame's number where its name is one (`000200`, `0000000005`), else `None`.
    pub fn number(&self) -> Option<usize> {
        self.name.parse().ok()
    }

    /// Ground-truth depth at the colour image's `width` x `height`, or `None`.
    pub fn ground_truth(&self, width: usize, height: usize) -> Result<Option<ScalarMap>> {
        let Some(d) = &self.depth else { return Ok(None) };
        if let Some(p) = &d.velodyne {
            return Ok(Some(kitti_raw::project_velodyne(&kitti_raw::read_velodyne(&d.path)?, p, width, height)));
        }
        let mut depth = read_depth_png(&d.path, d.scale)?;
        // 65535, the 16-bit maximum, marks invalid depth in 7-Scenes (and is no real depth
        // in any of these datasets: 65.5 m in mm, 256 m for KITTI, 13.1 m for TUM).
        let saturated = (65534.5 / f64::from(d.scale)) as f32;
        depth.data.iter_mut().filter(|z| **z >= saturated).for_each(|z| *z = 0.0);
        Ok(Some(match &d.depth_intrinsics {
            Some(from) => register_depth(&depth, from, &self.intrinsics, width, height),
            None => depth,
        }))
    }
}

/// Bilinear resize of an RGB image (half-pixel centres), for datasets evaluated at another
/// size than their images are stored at.
pub fn resize_rgb(image: &crate::grid::RgbImage, width: usize, height: usize) -> crate::grid::RgbImage {
    let planes: Vec<Vec<f32>> = (0..3)
        .map(|c| {
            let plane: Vec<f32> = image.data.iter().map(|p| f32::from(p[c])).collect();
            crate::grid::resize_bilinear(&plane, image.width, image.height, width, height)
        })
        .collect();
    let data = (0..width * height).map(|i| std::array::from_fn(|c| planes[c][i].round().clamp(0.0, 255.0) as u8)).collect();
    Grid { width, height, data }
}

/// Reprojects a depth map from a camera with intrinsics `from` into one with intrinsics
/// `to` that shares its centre and axes (so z is unchanged); where several depth pixels
/// land on one pixel the nearest wins.
pub fn register_depth(depth: &ScalarMap, from: &Intrinsics, to: &Intrinsics, width: usize, height: usize) -> ScalarMap {
    let mut out = Grid::filled(width, height, 0.0f32);
    for (i, &z) in depth.data.iter().enumerate() {
        if z <= 0.0 {
            continue;
        }
        let (r, c) = ((i / depth.width) as f64, (i % depth.width) as f64);
        let u = to.fx * (c - from.cx) / from.fx + to.cx;
        let v = to.fy * (r - from.cy) / from.fy + to.cy;
        let (u, v) = (u.round(), v.round());
        if u < 0.0 || v < 0.0 || u >= width as f64 || v >= height as f64 {
            continue;
        }
        let slot = &mut out.data[v as usize * width + u as usize];
        if *slot == 0.0 || z < *slot {
            *slot = z;
        }
    }
    out
}

/// Whitespace-separated numbers of a text file.
pub(crate) fn numbers(path: &Path) -> Result<Vec<f64>> {
    let text = std::fs::read_to_string(path).map_err(|e| Error::read(path, e))?;
    text.split_whitespace()
        .map(|t| t.parse::<f64>().map_err(|_| Error::file(path, format!("'{t}' is not a number"))))
        .collect()
}

/// A 4x4 pose from 12 (top 3x4) or 16 numbers.
pub(crate) fn pose_from_numbers(v: &[f64], path: &Path, what: &str) -> Result<Pose> {
    let mut rows = [[0.0, 0.0, 0.0, 1.0]; 4];
    for (r, row) in rows.iter_mut().enumerate().take(v.len() / 4) {
        row.copy_from_slice(&v[r * 4..r * 4 + 4]);
    }
    pose_from_rows(&rows, what).map_err(|e| Error::file(path, e))
}

/// Frames `range` of a 7-Scenes sequence folder (`frame-NNNNNN.color.jpg` or `.png`,
/// `.depth.png` in mm, `.pose.txt` c2w). 7-Scenes does not calibrate colour against depth:
/// `camera-intrinsics.txt` (f = 585) is the depth camera's; the colour images fit f = 525,
/// c = (320, 240), and the depth is registered to them (shared centre and axes).
pub mod seven_scenes {
    use super::*;

    pub const COLOR: Intrinsics = Intrinsics { fx: 525.0, fy: 525.0, cx: 320.0, cy: 240.0 };

    pub fn load(root: &Path, range: std::ops::Range<usize>) -> Result<Sequence> {
        let k = numbers(&root.join("camera-intrinsics.txt"))?;
        if k.len() != 9 {
            return Err(Error::file(root.join("camera-intrinsics.txt"), "expected a 3x3 matrix"));
        }
        let depth_k = Intrinsics { fx: k[0], fy: k[4], cx: k[2], cy: k[5] };
        let frames = range
            .map(|i| {
                let stem = root.join(format!("frame-{i:06}"));
                let with = |suffix: &str| PathBuf::from(format!("{}.{suffix}", stem.display()));
                let image = [with("color.png"), with("color.jpg")].into_iter().find(|p| p.is_file()).unwrap_or(with("color.jpg"));
                let pose_path = with("pose.txt");
                let c2w = pose_from_numbers(&numbers(&pose_path)?, &pose_path, "pose")?;
                Ok(SequenceFrame {
                    name: format!("{i:06}"),
                    image,
                    intrinsics: COLOR,
                    c2w,
                    depth: Some(DepthFile { depth_intrinsics: Some(depth_k), ..DepthFile::png(with("depth.png"), 1000.0) }),
                    resize_to: None,
                    timestamp: None,
                })
            })
            .collect::<Result<_>>()?;
        Ok(Sequence { frames, scene: ScenePreset::Indoor, max_depth_m: 10.0 })
    }

    /// Every frame of the folder: the numbers of its `frame-NNNNNN.pose.txt` files, which
    /// must be consecutive.
    pub fn load_all(root: &Path) -> Result<Sequence> {
        let numbers = numbered_files(root, "frame-", ".pose.txt")?;
        let (Some(&first), Some(&last)) = (numbers.first(), numbers.last()) else {
            return Err(Error::file(root, "no frame-NNNNNN.pose.txt files: not a 7-Scenes sequence folder"));
        };
        if last - first + 1 != numbers.len() {
            return Err(Error::file(root, format!("frames {first}..{last} are not consecutive ({} pose files)", numbers.len())));
        }
        load(root, first..last + 1)
    }
}

/// The numbers N of the files `<prefix>N<suffix>` in `dir`, sorted.
pub(crate) fn numbered_files(dir: &Path, prefix: &str, suffix: &str) -> Result<Vec<usize>> {
    let entries = std::fs::read_dir(dir).map_err(|e| match e.kind() {
        std::io::ErrorKind::NotFound => Error::file(dir, "folder not found"),
        _ => Error::file(dir, e),
    })?;
    let mut numbers: Vec<usize> = entries
        .filter_map(|e| e.ok())
        .filter_map(|e| {
            let name = e.file_name().into_string().ok()?;
            name.strip_prefix(prefix)?.strip_suffix(suffix)?.parse().ok()
        })
        .collect();
    numbers.sort_unstable();
    Ok(numbers)
}

/// Augmented ICL-NUIM / Redwood layout: `image/NNNNN.jpg`, `depth/NNNNN.png` (mm) and a
/// `.log` trajectory (per frame a line `i j n`, then 4 rows of the c2w matrix);
/// intrinsics fx = fy = 525, c = (319.5, 239.5).
pub mod icl_nuim {
    use super::*;

    pub const INTRINSICS: Intrinsics = Intrinsics { fx: 525.0, fy: 525.0, cx: 319.5, cy: 239.5 };

    pub fn load(root: &Path, trajectory: &Path, range: std::ops::Range<usize>) -> Result<Sequence> {
        let poses = read_log(trajectory)?;
        let frames = range
            .map(|i| {
                let c2w = *poses.get(i).ok_or_else(|| Error::file(trajectory, format!("no pose for frame {i} ({} poses)", poses.len())))?;
                Ok(SequenceFrame {
                    name: format!("{i:05}"),
                    image: image_dir(root).join(format!("{i:05}.jpg")),
                    intrinsics: INTRINSICS,
                    c2w,
                    depth: Some(DepthFile::png(root.join(format!("depth/{i:05}.png")), 1000.0)),
                    resize_to: None,
                    timestamp: None,
                })
            })
            .collect::<Result<_>>()?;
        Ok(Sequence { frames, scene: ScenePreset::Indoor, max_depth_m: 10.0 })
    }

    /// `image/` (Augmented ICL-NUIM) or `color/` (Open3D's RGBD test data).
    fn image_dir(root: &Path) -> PathBuf {
        let color = root.join("color");
        if !root.join("image").is_dir() && color.is_dir() { color } else { root.join("image") }
    }

    /// The trajectory of a sequence folder: `trajectory.log`, else the one `.log` whose
    /// name says trajectory, else the only `.log` (an `odometry.log` holds relative
    /// poses and is never taken).
    pub fn find_trajectory(root: &Path) -> Result<PathBuf> {
        let mut logs: Vec<PathBuf> = std::fs::read_dir(root)
            .map_err(|e| Error::file(root, e))?
            .filter_map(|e| e.ok().map(|e| e.path()))
            .filter(|p| p.extension().is_some_and(|x| x == "log"))
            .filter(|p| p.file_name().is_some_and(|n| n != "odometry.log"))
            .collect();
        logs.sort();
        if let Some(p) = logs.iter().find(|p| p.file_name().is_some_and(|n| n == "trajectory.log")) {
            return Ok(p.clone());
        }
        let named: Vec<&PathBuf> = logs.iter().filter(|p| p.to_string_lossy().contains("trajectory")).collect();
        match (named.as_slice(), logs.as_slice()) {
            ([one], _) => Ok((*one).clone()),
            ([], [one]) => Ok(one.clone()),
            _ => Err(Error::file(root, format!("expected one .log trajectory in this folder, found {}", logs.len()))),
        }
    }

    /// Every frame of a sequence folder that has both an image and a pose: frames
    /// 0..N where N is the number of consecutive images from 00000.
    pub fn load_all(root: &Path) -> Result<Sequence> {
        let trajectory = find_trajectory(root)?;
        let poses = read_log(&trajectory)?.len();
        let dir = image_dir(root);
        let images = (0..poses).take_while(|i| dir.join(format!("{i:05}.jpg")).is_file()).count();
        if images == 0 {
            return Err(Error::file(dir.join("00000.jpg"), "file not found"));
        }
        load(root, &trajectory, 0..images)
    }

    /// The c2w poses of a Redwood/Open3D `.log` trajectory, in order.
    pub fn read_log(path: &Path) -> Result<Vec<Pose>> {
        let v = numbers(path)?;
        if v.len() % 19 != 0 {
            return Err(Error::file(path, format!("{} numbers is not a whole number of 3 + 16-number records", v.len())));
        }
        v.chunks_exact(19).map(|rec| pose_from_numbers(&rec[3..], path, "pose")).collect()
    }
}

/// KITTI odometry: `image_l/NNNNNN.png` (or `image_0/`), `calib.txt` with P0 and P1 (3x4,
/// labels optional), `poses.txt` with the top 3x4 of each frame's c2w (frame 0 = identity).
pub mod kitti_odometry {
    use super::*;

    pub fn load(root: &Path) -> Result<Sequence> {
        let calib_path = root.join("calib.txt");
        let text = std::fs::read_to_string(&calib_path).map_err(|e| Error::file(&calib_path, e))?;
        let p: Vec<f64> = text.split_whitespace().filter_map(|t| t.parse().ok()).collect();
        if p.len() < 12 {
            return Err(Error::file(&calib_path, "expected P0 (12 numbers)"));
        }
        let k = Intrinsics { fx: p[0], fy: p[5], cx: p[2], cy: p[6] };
        let poses_path = root.join("poses.txt");
        let v = numbers(&poses_path)?;
        let images = ["image_l", "image_0"].into_iter().map(|d| root.join(d)).find(|d| d.is_dir()).unwrap_or(root.join("image_l"));
        let frames = v
            .chunks_exact(12)
            .enumerate()
            .map(|(i, row)| {
                Ok(SequenceFrame {
                    name: format!("{i:06}"),
                    image: images.join(format!("{i:06}.png")),
                    intrinsics: k,
                    c2w: pose_from_numbers(row, &poses_path, &format!("poses[{i}]"))?,
                    depth: None,
                    resize_to: None,
                    timestamp: None,
                })
            })
            .collect::<Result<_>>()?;
        Ok(Sequence { frames, scene: ScenePreset::Outdoor, max_depth_m: 80.0 })
    }
}

/// A rectified stereo pair as a two-view window: target = left, source = right, the right
/// camera `baseline_m` along +x of the left one (no rotation).
#[derive(Debug, Clone)]
pub struct StereoPair {
    pub left: Frame,
    pub right: Frame,
    /// Depth from the ground-truth disparity of the left image (0 = invalid).
    pub depth: ScalarMap,
    pub baseline_m: f64,
}

fn stereo_frames(left: PathBuf, right: PathBuf, k_left: Intrinsics, k_right: Intrinsics, baseline_m: f64) -> Result<(Frame, Frame)> {
    let left = Frame { name: "left".into(), image: read_image(left)?, intrinsics: k_left, c2w: Pose::identity() };
    let right = Frame {
        name: "right".into(),
        image: read_image(right)?,
        intrinsics: k_right,
        c2w: Pose::from_parts(Translation3::from(Vector3::new(baseline_m, 0.0, 0.0)), Default::default()),
    };
    Ok((left, right))
}

/// Middlebury 2014 stereo (`im0.png`, `im1.png`, `disp0GT.pfm`, `calib.txt` with cam0,
/// cam1, doffs, baseline in mm): depth = baseline f / (d + doffs).
pub mod middlebury_stereo {
    use super::*;

    pub fn load(dir: &Path) -> Result<StereoPair> {
        let calib_path = dir.join("calib.txt");
        let text = std::fs::read_to_string(&calib_path).map_err(|e| Error::file(&calib_path, e))?;
        let value = |key: &str| -> Result<String> {
            text.lines()
                .find_map(|l| l.strip_prefix(&format!("{key}=")))
                .map(str::to_owned)
                .ok_or_else(|| Error::file(&calib_path, format!("no {key}=")))
        };
        let matrix = |key: &str| -> Result<Intrinsics> {
            let v: Vec<f64> = value(key)?.replace(['[', ']', ';'], " ").split_whitespace().filter_map(|t| t.parse().ok()).collect();
            (v.len() == 9)
                .then(|| Intrinsics { fx: v[0], fy: v[4], cx: v[2], cy: v[5] })
                .ok_or_else(|| Error::file(&calib_path, format!("{key} is not a 3x3 matrix")))
        };
        let scalar = |key: &str| -> Result<f64> {
            value(key)?.trim().parse().map_err(|_| Error::file(&calib_path, format!("{key} is not a number")))
        };
        let (k0, k1) = (matrix("cam0")?, matrix("cam1")?);
        let (doffs, baseline_m) = (scalar("doffs")?, scalar("baseline")? / 1000.0);
        let (left, right) = stereo_frames(dir.join("im0.png"), dir.join("im1.png"), k0, k1, baseline_m)?;
        let disparity = read_pfm(dir.join("disp0GT.pfm"))?;
        let depth = map_disparity(&disparity, |d| baseline_m * k0.fx / (d + doffs));
        Ok(StereoPair { left, right, depth, baseline_m })
    }
}

/// KITTI 2015 stereo (`image_2/<id>.png` left, `image_3/<id>.png` right, disparity
/// `disp_occ_0/<id>.png` = value / 256): its calibration is not part of the files, so the
/// intrinsics and baseline are the caller's.
pub mod kitti_stereo {
    use super::*;

    pub fn load(root: &Path, id: &str, k: Intrinsics, baseline_m: f64) -> Result<StereoPair> {
        let (left, right) = stereo_frames(root.join(format!("image_2/{id}.png")), root.join(format!("image_3/{id}.png")), k, k, baseline_m)?;
        let disparity = read_depth_png(root.join(format!("disp_occ_0/{id}.png")), 256.0)?;
        let depth = map_disparity(&disparity, |d| baseline_m * k.fx / d);
        Ok(StereoPair { left, right, depth, baseline_m })
    }
}

/// Depth from disparity where the disparity is finite and positive, else 0.
fn map_disparity(disparity: &ScalarMap, depth: impl Fn(f64) -> f64) -> ScalarMap {
    let data = disparity.data.iter().map(|&d| if d.is_finite() && d > 0.0 { depth(d as f64) as f32 } else { 0.0 }).collect();
    Grid { width: disparity.width, height: disparity.height, data }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn registration_keeps_z_and_the_nearest_depth() {
        let from = Intrinsics { fx: 20.0, fy: 20.0, cx: 4.0, cy: 4.0 };
        let to = Intrinsics { fx: 10.0, fy: 10.0, cx: 2.0, cy: 2.0 };
        let mut depth = Grid::filled(9, 9, 0.0f32);
        depth.data[4 * 9 + 4] = 3.0; // the centre maps to the centre
        depth.data[4 * 9 + 5] = 2.0; // (5, 4) -> (2.5, 2) rounds to (3, 2)
        depth.data[4 * 9 + 6] = 2.5; // (6, 4) -> (3, 2) too: the nearer 2.0 wins
        let r = register_depth(&depth, &from, &to, 5, 5);
        assert_eq!(*r.get(2, 2), 3.0);
        assert_eq!(*r.get(2, 3), 2.0);
        assert_eq!(r.data.iter().filter(|&&z| z > 0.0).count(), 2);
    }

    #[test]
    fn disparity_maps_to_depth_where_valid() {
        let d = Grid::from_vec(3, 1, vec![f32::INFINITY, 0.0, 10.0]).unwrap();
        assert_eq!(map_disparity(&d, |x| 100.0 / x).data, vec![0.0, 0.0, 10.0]);
    }
}
