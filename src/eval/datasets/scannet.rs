//! ScanNet (Dai et al., CVPR 2017) scenes as exported by its `SensReader`:
//!
//! ```text
//! color/N.jpg                      colour, 1296x968
//! depth/N.png                      16-bit PNG, millimetres, 640x480, 0 = no depth
//! pose/N.txt                       4x4 camera-to-world of the colour camera (-inf rows: lost tracking)
//! intrinsic/intrinsic_color.txt    4x4, K of the colour camera in its top-left 3x3
//! intrinsic/intrinsic_depth.txt    4x4, K of the depth camera
//! ```
//!
//! Frames are those with a finite pose, in order of N. Like the usual ScanNet protocols
//! the evaluation runs at the depth resolution: the colour image is resized to the depth
//! map's size on load (bilinear) with its intrinsics scaled to match (half-pixel
//! centres: c' = (c + 0.5) s - 0.5); where the scaled colour intrinsics differ from the
//! depth camera's, the depth is registered to them as for 7-Scenes (shared centre and
//! axes, nearest depth wins).

use std::path::Path;

use super::{DepthFile, Sequence, SequenceFrame, numbered_files, numbers, pose_from_numbers};
use crate::camera::Intrinsics;
use crate::error::{Error, Result};
use crate::select::ScenePreset;

/// K from a 4x4 (or 3x3) intrinsics file.
pub fn read_intrinsics(path: &Path) -> Result<Intrinsics> {
    let v = numbers(path)?;
    let n = match v.len() {
        16 => 4,
        9 => 3,
        len => return Err(Error::file(path, format!("{len} numbers: expected a 4x4 or 3x3 matrix"))),
    };
    Ok(Intrinsics { fx: v[0], fy: v[n + 1], cx: v[2], cy: v[n + 2] })
}

fn image_size(path: &Path) -> Result<(usize, usize)> {
    let (w, h) = image::image_dimensions(path).map_err(|e| Error::file(path, e))?;
    Ok((w as usize, h as usize))
}

/// Intrinsics of an image resized from `from` to `to` pixels (half-pixel centres).
pub fn scale_intrinsics(k: &Intrinsics, from: (usize, usize), to: (usize, usize)) -> Intrinsics {
    let (sx, sy) = (to.0 as f64 / from.0 as f64, to.1 as f64 / from.1 as f64);
    Intrinsics { fx: k.fx * sx, fy: k.fy * sy, cx: (k.cx + 0.5) * sx - 0.5, cy: (k.cy + 0.5) * sy - 0.5 }
}

/// An exported scene folder.
pub fn load(root: &Path) -> Result<Sequence> {
    let k_color = read_intrinsics(&root.join("intrinsic/intrinsic_color.txt"))?;
    let k_depth = read_intrinsics(&root.join("intrinsic/intrinsic_depth.txt"))?;
    let ids = numbered_files(&root.join("pose"), "", ".txt")?;
    let mut frames = Vec::new();
    let mut sizes: Option<((usize, usize), (usize, usize))> = None;
    for n in ids {
        let pose_path = root.join(format!("pose/{n}.txt"));
        let v = numbers(&pose_path)?;
        if v.len() != 16 {
            return Err(Error::file(&pose_path, format!("{} numbers: expected a 4x4 matrix", v.len())));
        }
        if v.iter().any(|x| !x.is_finite()) {
            continue; // ScanNet marks frames without tracking with -inf
        }
        let image = root.join(format!("color/{n}.jpg"));
        let depth = root.join(format!("depth/{n}.png"));
        let (color_size, depth_size) = match sizes {
            Some(s) => s,
            None => *sizes.insert((image_size(&image)?, image_size(&depth)?)),
        };
        let k = scale_intrinsics(&k_color, color_size, depth_size);
        let same = [(k.fx, k_depth.fx), (k.fy, k_depth.fy), (k.cx, k_depth.cx), (k.cy, k_depth.cy)].iter().all(|(a, b)| (a - b).abs() < 1e-6);
        frames.push(SequenceFrame {
            name: n.to_string(),
            image,
            intrinsics: k,
            c2w: pose_from_numbers(&v, &pose_path, "pose")?,
            depth: Some(DepthFile { depth_intrinsics: (!same).then_some(k_depth), ..DepthFile::png(depth, 1000.0) }),
            resize_to: (color_size != depth_size).then_some(depth_size),
            timestamp: None,
        });
    }
    if frames.is_empty() {
        return Err(Error::file(root.join("pose"), "no frame with a finite pose"));
    }
    Ok(Sequence { frames, scene: ScenePreset::Indoor, max_depth_m: 10.0 })
}
