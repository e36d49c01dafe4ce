//! The `supplied` backend: flows the client computed itself, read from files named
//! `<target>_<source>.<ext>` in a folder, `ext` one of `flo`, `npy` (float32, H x W x 2)
//! or `png` (KITTI 16-bit flow).

use std::path::PathBuf;

use super::{FlowProvider, PosePrior};
use crate::error::{Error, Result};
use crate::grid::FlowField;
use crate::io::{FLOW_EXTENSIONS, read_flow};
use crate::pipeline::Frame;

/// A folder of client-supplied flows, one file per (target, source) pair.
#[derive(Debug, Clone)]
pub struct FlowDir {
    pub dir: PathBuf,
}

impl FlowProvider for FlowDir {
    fn flow(&self, frames: &[Frame], target: usize, source: usize, _prior: &PosePrior) -> Result<FlowField> {
        let stem = format!("{}_{}", frames[target].name, frames[source].name);
        let candidates = FLOW_EXTENSIONS.map(|ext| self.dir.join(format!("{stem}.{ext}")));
        match candidates.iter().find(|p| p.is_file()) {
            Some(path) => read_flow(path),
            None => Err(Error::file(
                self.dir.join(&stem),
                format!(
                    "no flow for {} -> {}: expected {stem}.flo, {stem}.npy or {stem}.png in this folder",
                    frames[target].name, frames[source].name
                ),
            )),
        }
    }
}
