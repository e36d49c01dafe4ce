//! The `supplied` backend: flows the client computed itself, read from files named
//! `<target>_<source>.flo` or `<target>_<source>.npy` (float32, H x W x 2) in a folder.

use std::path::PathBuf;

use super::{FlowProvider, PosePrior};
use crate::error::{Error, Result};
use crate::grid::FlowField;
use crate::io::{flo, npy};
use crate::pipeline::Frame;

/// A folder of client-supplied flows, one file per (target, source) pair.
#[derive(Debug, Clone)]
pub struct FlowDir {
    pub dir: PathBuf,
}

impl FlowDir {
    /// The files tried for a pair, in order.
    pub fn candidates(&self, target: &str, source: &str) -> [PathBuf; 2] {
        [self.dir.join(format!("{target}_{source}.flo")), self.dir.join(format!("{target}_{source}.npy"))]
    }
}

impl FlowProvider for FlowDir {
    fn flow(&self, frames: &[Frame], target: usize, source: usize, _prior: &PosePrior) -> Result<FlowField> {
        let [flo_path, npy_path] = self.candidates(&frames[target].name, &frames[source].name);
        if flo_path.is_file() {
            flo::read_flo(&flo_path)
        } else if npy_path.is_file() {
            npy::read_npy_flow(&npy_path)
        } else {
            Err(Error::file(
                &flo_path,
                format!("no flow for {} -> {} (neither this file nor {} exists)", frames[target].name, frames[source].name, npy_path.display()),
            ))
        }
    }
}
