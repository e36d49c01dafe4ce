//! The layout of DeepVideoMVS's preprocessed test scenes (Düzçeker et al., CVPR 2021;
//! ScanNet, 7-Scenes, TUM RGB-D, ICL-NUIM converted alike):
//!
//! ```text
//! images/NNNNNN.png (or .jpg)   colour
//! depth/NNNNNN.png              16-bit PNG, millimetres, 0 = no depth, same size as the image
//! poses.txt                     line i: the 16 numbers of frame i's 4x4 camera-to-world, row-major
//! K.txt                         3x3 intrinsics of the (resized) images
//! ```

use std::path::Path;

use super::{DepthFile, Sequence, SequenceFrame, numbered_files, numbers, pose_from_numbers};
use crate::camera::Intrinsics;
use crate::error::{Error, Result};
use crate::select::ScenePreset;

/// A scene folder; frames are numbered from the image files, which must match the lines
/// of `poses.txt` one to one.
pub fn load(root: &Path) -> Result<Sequence> {
    let k_path = root.join("K.txt");
    let k = numbers(&k_path)?;
    if k.len() != 9 {
        return Err(Error::file(&k_path, format!("{} numbers: expected a 3x3 matrix", k.len())));
    }
    let k = Intrinsics { fx: k[0], fy: k[4], cx: k[2], cy: k[5] };
    let images = root.join("images");
    let (ext, ids) = ["png", "jpg"]
        .into_iter()
        .map(|ext| numbered_files(&images, "", &format!(".{ext}")).map(|ids| (ext, ids)))
        .collect::<Result<Vec<_>>>()?
        .into_iter()
        .max_by_key(|(_, ids)| ids.len())
        .expect("two extensions");
    let poses_path = root.join("poses.txt");
    let text = std::fs::read_to_string(&poses_path).map_err(|e| Error::file(&poses_path, e))?;
    let lines: Vec<&str> = text.lines().filter(|l| !l.trim().is_empty()).collect();
    if ids.is_empty() || lines.len() != ids.len() || ids.iter().enumerate().any(|(i, &n)| i != n) {
        return Err(Error::file(
            &poses_path,
            format!("{} poses for {} images: expected one line per image, images numbered 0..N", lines.len(), ids.len()),
        ));
    }
    let frames = lines
        .iter()
        .enumerate()
        .map(|(i, line)| {
            let v: Vec<f64> = line.split_whitespace().map(|t| t.parse()).collect::<std::result::Result<_, _>>().map_err(|_| Error::file(&poses_path, format!("line {}: not numbers", i + 1)))?;
            if v.len() != 16 {
                return Err(Error::file(&poses_path, format!("line {}: {} numbers, expected 16", i + 1, v.len())));
            }
            Ok(SequenceFrame {
                name: format!("{i:06}"),
                image: images.join(format!("{i:06}.{ext}")),
                intrinsics: k,
                c2w: pose_from_numbers(&v, &poses_path, &format!("line {}", i + 1))?,
                depth: Some(DepthFile::png(root.join(format!("depth/{i:06}.png")), 1000.0)),
                resize_to: None,
                timestamp: None,
            })
        })
        .collect::<Result<_>>()?;
    Ok(Sequence { frames, scene: ScenePreset::Indoor, max_depth_m: 10.0 })
}
