//! The window manifest: a JSON file naming a window's frames (image file, intrinsics,
//! pose), the targets and the options, with paths relative to the manifest. Its schema
//! is `schemas/window.schema.json`.
//!
//! ```json
//! {"frames": [{"name": "000", "image": "img/000.png",
//!              "intrinsics": {"fx": 721.5, "fy": 721.5, "cx": 609.6, "cy": 172.9},
//!              "c2w": [[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]]}],
//!  "targets": ["000"],
//!  "options": {"min_baseline_m": 0.8, "sigma": 20.0, "refine": true}}
//! ```
//!
//! A frame gives its pose either as `c2w` (camera-to-world, X_world = T X_cam) or as
//! `w2c`. `targets` is optional (default: every frame with a source).

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use serde::Deserialize;

use crate::camera::{Intrinsics, PoseConvention, pose_from_rows, to_camera_to_world};
use crate::error::{Error, Result};
use crate::grid::ScalarMap;
use crate::io::{depth::read_depth_png, image::read_image, npy::read_npy_map};
use crate::pipeline::{ExternalProposal, Frame, Options};

/// A loaded window: frames with decoded images, target indices, external proposals by
/// frame index, and options.
#[derive(Debug, Clone)]
pub struct Window {
    pub frames: Vec<Frame>,
    pub targets: Option<Vec<usize>>,
    pub external: BTreeMap<usize, Vec<ExternalProposal>>,
    pub options: Options,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct ManifestFile {
    frames: Vec<FrameEntry>,
    #[serde(default)]
    targets: Option<Vec<String>>,
    #[serde(default)]
    options: Options,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct FrameEntry {
    name: String,
    image: PathBuf,
    intrinsics: Intrinsics,
    #[serde(default)]
    c2w: Option<[[f64; 4]; 4]>,
    #[serde(default)]
    w2c: Option<[[f64; 4]; 4]>,
    #[serde(default)]
    proposals: Vec<ProposalEntry>,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct ProposalEntry {
    depth: PathBuf,
    #[serde(default)]
    depth_scale: Option<f32>,
    #[serde(default)]
    confidence: Option<PathBuf>,
}

/// A depth map file: NPY in metres, or a 16-bit PNG with its scale.
fn read_depth_file(path: &Path, scale: Option<f32>, field: &str) -> Result<ScalarMap> {
    match (path.extension().and_then(|e| e.to_str()), scale) {
        (Some("npy"), None) => read_npy_map(path),
        (Some("png"), Some(scale)) if scale > 0.0 && scale.is_finite() => read_depth_png(path, scale),
        (Some("png"), _) => Err(Error::invalid(format!("{field}.depth_scale"), "a 16-bit PNG depth needs a positive depth_scale (stored value per metre)")),
        (Some("npy"), Some(_)) => Err(Error::invalid(format!("{field}.depth_scale"), "only for PNG depth: an NPY holds metres")),
        _ => Err(Error::file(path, "unknown depth format: expected .npy (float32 metres) or .png (16-bit, with depth_scale)")),
    }
}

/// Reads and validates a manifest and decodes its images. Every error names the file
/// and, inside the manifest, the field.
pub fn load_window(path: &Path) -> Result<Window> {
    let bytes = std::fs::read(path).map_err(|e| Error::read(path, e))?;
    let manifest: ManifestFile = from_json(&bytes).map_err(|e| Error::file(path, e))?;
    let base = path.parent().unwrap_or(Path::new("."));
    let in_manifest = |e: Error| match e {
        Error::InvalidInput { field, message } => Error::file(path, format!("{field}: {message}")),
        other => other,
    };
    let frames = manifest
        .frames
        .iter()
        .enumerate()
        .map(|(i, f)| {
            let field = |name: &str| format!("frames[{i}].{name}");
            let (rows, convention, key) = match (f.c2w, f.w2c) {
                (Some(m), None) => (m, PoseConvention::CameraToWorld, "c2w"),
                (None, Some(m)) => (m, PoseConvention::WorldToCamera, "w2c"),
                (None, None) => return Err(Error::invalid(field("c2w"), "missing: give the pose as c2w or w2c")),
                (Some(_), Some(_)) => return Err(Error::invalid(field("c2w"), "give the pose as c2w or w2c, not both")),
            };
            let pose = pose_from_rows(&rows, &field(key))?;
            let image = read_image(base.join(&f.image))?;
            Ok(Frame { name: f.name.clone(), image, intrinsics: f.intrinsics, c2w: to_camera_to_world(pose, convention) })
        })
        .collect::<Result<Vec<_>>>()
        .map_err(in_manifest)?;
    let mut external = BTreeMap::new();
    for (i, f) in manifest.frames.iter().enumerate() {
        let proposals = f
            .proposals
            .iter()
            .enumerate()
            .map(|(k, p)| {
                let field = format!("frames[{i}].proposals[{k}]");
                Ok(ExternalProposal {
                    depth: read_depth_file(&base.join(&p.depth), p.depth_scale, &field)?,
                    confidence: p.confidence.as_ref().map(|c| read_npy_map(base.join(c))).transpose()?,
                })
            })
            .collect::<Result<Vec<_>>>()
            .map_err(in_manifest)?;
        if !proposals.is_empty() {
            external.insert(i, proposals);
        }
    }
    let targets = manifest
        .targets
        .map(|names| {
            names
                .iter()
                .enumerate()
                .map(|(i, name)| {
                    frames.iter().position(|f| &f.name == name).ok_or_else(|| {
                        Error::file(path, format!("targets[{i}]: no frame is named '{name}'"))
                    })
                })
                .collect::<Result<Vec<_>>>()
        })
        .transpose()?;
    Ok(Window { frames, targets, external, options: manifest.options })
}

/// What is wrong with a JSON document: the field a type error is about
/// (`frames[2].intrinsics`; `None` where the text is not JSON at all, is truncated, goes on
/// after the document, or the error is about the whole document) and serde's message.
#[derive(Debug)]
pub struct JsonError {
    pub field: Option<String>,
    pub message: String,
}

impl std::fmt::Display for JsonError {
    /// "frames[2].intrinsics: unknown field `fz`, expected one of ... at line 4 column 9".
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match &self.field {
            Some(field) => write!(f, "{field}: {}", self.message),
            None => write!(f, "invalid JSON: {}", self.message),
        }
    }
}

/// Parses exactly one JSON document (anything but whitespace after it is an error),
/// naming the field of a type error.
pub fn from_json<T: serde::de::DeserializeOwned>(bytes: &[u8]) -> std::result::Result<T, JsonError> {
    let mut de = serde_json::Deserializer::from_slice(bytes);
    let value = serde_path_to_error::deserialize(&mut de).map_err(|e| {
        let path = e.path().to_string();
        let field = (!(e.inner().is_syntax() || e.inner().is_eof() || path == ".")).then_some(path);
        JsonError { field, message: e.into_inner().to_string() }
    })?;
    de.end().map_err(|e| JsonError { field: None, message: e.to_string() })?;
    Ok(value)
}
