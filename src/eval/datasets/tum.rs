//! TUM RGB-D (Sturm et al., IROS 2012): a sequence folder with
//!
//! ```text
//! rgb.txt          "timestamp filename" per line (# comments), e.g. rgb/1305031102.175304.png
//! depth.txt        likewise, depth/....png: 16-bit PNG, 5000 per metre, 0 = no depth
//! groundtruth.txt  "timestamp tx ty tz qx qy qz qw": the colour camera's optical centre
//!                  and orientation in the world (camera-to-world; Hamilton quaternion)
//! ```
//!
//! Frames are the colour images, in order, that have a depth image and a pose: the
//! timestamps are associated as the benchmark's `associate.py` does (every pair closer
//! than 20 ms is a candidate; the closest pairs are taken first, each timestamp at most
//! once): colour with depth, then those colour timestamps with the ground truth. The depth
//! images are registered to the colour camera by the recording driver, so the colour
//! intrinsics serve both: the benchmark's calibration by sensor (freiburg1, 2, 3, found in
//! the folder's name), else the ROS default fx = fy = 525, c = (319.5, 239.5). Lens
//! distortion (fr1, fr2) is not undone.

use std::path::Path;

use nalgebra::{Quaternion, Translation3, UnitQuaternion, Vector3};

use super::{DepthFile, Sequence, SequenceFrame};
use crate::camera::{Intrinsics, Pose};
use crate::error::{Error, Result};
use crate::select::ScenePreset;

/// Largest timestamp difference of an association, seconds (`associate.py`'s default).
pub const MAX_DIFFERENCE_S: f64 = 0.02;

/// The benchmark's depth scale: 5000 values per metre.
pub const DEPTH_SCALE: f32 = 5000.0;

/// Colour intrinsics of the benchmark's sensors.
pub const FREIBURG1: Intrinsics = Intrinsics { fx: 517.3, fy: 516.5, cx: 318.6, cy: 255.3 };
pub const FREIBURG2: Intrinsics = Intrinsics { fx: 520.9, fy: 521.0, cx: 325.1, cy: 249.7 };
pub const FREIBURG3: Intrinsics = Intrinsics { fx: 535.4, fy: 539.2, cx: 320.1, cy: 247.6 };
/// The ROS default the benchmark recommends for registered depth when unsure.
pub const ROS_DEFAULT: Intrinsics = Intrinsics { fx: 525.0, fy: 525.0, cx: 319.5, cy: 239.5 };

/// The intrinsics for a sequence folder, by the sensor its name says.
pub fn intrinsics_for(root: &Path) -> Intrinsics {
    let name = root.canonicalize().unwrap_or_else(|_| root.to_path_buf()).to_string_lossy().to_lowercase();
    if name.contains("freiburg1") || name.contains("fr1") {
        FREIBURG1
    } else if name.contains("freiburg2") || name.contains("fr2") {
        FREIBURG2
    } else if name.contains("freiburg3") || name.contains("fr3") {
        FREIBURG3
    } else {
        ROS_DEFAULT
    }
}

/// The non-comment lines of a TUM list: (timestamp, its text, the other fields).
fn read_list(path: &Path, fields: usize) -> Result<Vec<(f64, String, Vec<String>)>> {
    let text = std::fs::read_to_string(path).map_err(|e| Error::read(path, e))?;
    text.lines()
        .enumerate()
        .filter(|(_, l)| !l.trim().is_empty() && !l.trim_start().starts_with('#'))
        .map(|(i, l)| {
            let parts: Vec<String> = l.replace(',', " ").split_whitespace().map(str::to_owned).collect();
            let bad = |why: &str| Error::file(path, format!("line {}: {why}", i + 1));
            if parts.len() != fields + 1 {
                return Err(bad(&format!("expected a timestamp and {fields} fields, got {} fields", parts.len())));
            }
            let t: f64 = parts[0].parse().map_err(|_| bad(&format!("{:?} is not a timestamp", parts[0])))?;
            Ok((t, parts[0].clone(), parts[1..].to_vec()))
        })
        .collect()
}

/// `associate.py`: index pairs (i, j) with |first[i] - second[j]| < `max_difference`,
/// closest first, each index at most once; sorted by i.
pub fn associate(first: &[f64], second: &[f64], max_difference: f64) -> Vec<(usize, usize)> {
    let mut order: Vec<usize> = (0..second.len()).collect();
    order.sort_by(|&a, &b| second[a].total_cmp(&second[b]));
    let sorted: Vec<f64> = order.iter().map(|&j| second[j]).collect();
    let mut candidates: Vec<(f64, usize, usize)> = Vec::new();
    for (i, &a) in first.iter().enumerate() {
        let start = sorted.partition_point(|&b| b <= a - max_difference);
        for (k, &b) in sorted.iter().enumerate().skip(start) {
            if b >= a + max_difference {
                break;
            }
            candidates.push(((a - b).abs(), i, order[k]));
        }
    }
    candidates.sort_by(|x, y| x.0.total_cmp(&y.0).then(x.1.cmp(&y.1)).then(x.2.cmp(&y.2)));
    let (mut used_first, mut used_second) = (vec![false; first.len()], vec![false; second.len()]);
    let mut pairs = Vec::new();
    for (_, i, j) in candidates {
        if !used_first[i] && !used_second[j] {
            used_first[i] = true;
            used_second[j] = true;
            pairs.push((i, j));
        }
    }
    pairs.sort_unstable();
    pairs
}

/// A TUM sequence folder, with the intrinsics its name implies ([`intrinsics_for`]).
pub fn load(root: &Path) -> Result<Sequence> {
    load_with_intrinsics(root, intrinsics_for(root))
}

/// A TUM sequence folder with the given colour intrinsics.
pub fn load_with_intrinsics(root: &Path, k: Intrinsics) -> Result<Sequence> {
    let rgb = read_list(&root.join("rgb.txt"), 1)?;
    let depth = read_list(&root.join("depth.txt"), 1)?;
    let gt_path = root.join("groundtruth.txt");
    let gt = read_list(&gt_path, 7)?;
    let times = |v: &[(f64, String, Vec<String>)]| v.iter().map(|e| e.0).collect::<Vec<f64>>();
    let rgb_depth = associate(&times(&rgb), &times(&depth), MAX_DIFFERENCE_S);
    let matched: Vec<f64> = rgb_depth.iter().map(|&(i, _)| rgb[i].0).collect();
    let with_pose = associate(&matched, &times(&gt), MAX_DIFFERENCE_S);
    let frames = with_pose
        .into_iter()
        .map(|(m, g)| {
            let (i, j) = rgb_depth[m];
            let v: Vec<f64> = gt[g].2.iter().map(|t| t.parse::<f64>()).collect::<std::result::Result<_, _>>().map_err(|_| Error::file(&gt_path, format!("pose at {} is not 7 numbers", gt[g].1)))?;
            Ok(SequenceFrame {
                name: rgb[i].1.clone(),
                image: root.join(&rgb[i].2[0]),
                intrinsics: k,
                c2w: quaternion_pose(&v, &gt_path, &gt[g].1)?,
                depth: Some(DepthFile::png(root.join(&depth[j].2[0]), DEPTH_SCALE)),
                resize_to: None,
                timestamp: Some(rgb[i].0),
            })
        })
        .collect::<Result<Vec<_>>>()?;
    if frames.is_empty() {
        return Err(Error::file(root, "no colour image has both a depth image and a pose within 20 ms"));
    }
    Ok(Sequence { frames, scene: ScenePreset::Indoor, max_depth_m: 10.0 })
}

/// c2w from `tx ty tz qx qy qz qw` (the quaternion is normalised; it must not be ~0).
pub fn quaternion_pose(v: &[f64], path: &Path, at: &str) -> Result<Pose> {
    let [tx, ty, tz, qx, qy, qz, qw] = v else { return Err(Error::file(path, format!("pose at {at}: expected 7 numbers"))) };
    let q = Quaternion::new(*qw, *qx, *qy, *qz);
    if !(q.norm() > 1e-6) || v.iter().any(|x| !x.is_finite()) {
        return Err(Error::file(path, format!("pose at {at}: not a finite pose with a unit quaternion")));
    }
    Ok(Pose::from_parts(Translation3::from(Vector3::new(*tx, *ty, *tz)), UnitQuaternion::from_quaternion(q).to_rotation_matrix()))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn association_takes_the_closest_pairs_first_each_once() {
        let rgb = [1.000, 1.033, 1.066, 2.0];
        let depth = [1.005, 1.030, 1.050, 1.070];
        // 1.000-1.005 (5 ms), 1.033-1.030 (3 ms), 1.066-1.070 (4 ms); 1.050 is left over (16 ms
        // from 1.066 but that one is taken); 2.0 has no partner.
        assert_eq!(associate(&rgb, &depth, 0.02), vec![(0, 0), (1, 1), (2, 3)]);
        assert_eq!(associate(&[1.0], &[1.02], 0.02), vec![]);
    }
}
