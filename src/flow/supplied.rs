//! The `supplied` backend: flows the client computed itself, one per (target, source)
//! pair, either read from files named `<target>_<source>.<ext>` in a folder ([`FlowDir`];
//! `ext` one of `flo`, `npy` (float32, H x W x 2) or `png` (KITTI 16-bit)), or sent with
//! a request and held in memory ([`SuppliedFlows`], the REST and gRPC front ends), with
//! the pairs the client left out computed by a fallback provider.

use std::collections::{BTreeMap, BTreeSet};
use std::path::PathBuf;
use std::sync::Mutex;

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

/// Client-supplied flows in memory, by (target, source) frame index; pairs without one
/// go to `fallback` (the server's estimator).
pub struct SuppliedFlows<'a> {
    flows: BTreeMap<(usize, usize), FlowField>,
    fallback: &'a dyn FlowProvider,
    /// Every pair asked for so far.
    asked: Mutex<BTreeSet<(usize, usize)>>,
}

impl<'a> SuppliedFlows<'a> {
    pub fn new(flows: BTreeMap<(usize, usize), FlowField>, fallback: &'a dyn FlowProvider) -> Self {
        SuppliedFlows { flows, fallback, asked: Mutex::default() }
    }

    /// The supplied pairs that were never asked for, in order.
    pub fn unused(&self) -> Vec<(usize, usize)> {
        let asked = self.asked.lock().unwrap_or_else(|p| p.into_inner());
        self.flows.keys().filter(|pair| !asked.contains(pair)).copied().collect()
    }
}

impl FlowProvider for SuppliedFlows<'_> {
    fn flow(&self, frames: &[Frame], target: usize, source: usize, prior: &PosePrior) -> Result<FlowField> {
        self.asked.lock().unwrap_or_else(|p| p.into_inner()).insert((target, source));
        match self.flows.get(&(target, source)) {
            Some(flow) => Ok(flow.clone()),
            None => self.fallback.flow(frames, target, source, prior),
        }
    }
}
