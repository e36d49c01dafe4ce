//! The `supplied` backend: flows the client computed itself, one per (target, source)
//! pair, either read from files named `<target>_<source>.<ext>` in a folder ([`FlowDir`];
//! `ext` one of `flo`, `npy` (float32, H x W x 2) or `png` (KITTI 16-bit)), or sent with
//! a request and held in memory ([`SuppliedFlows`], the REST and gRPC front ends), with
//! the pairs the client left out computed by a fallback provider.

use std::collections::BTreeMap;
use std::path::PathBuf;

use super::{FlowProvider, PosePrior};
use crate::error::{Error, Result};
use crate::grid::FlowField;
use crate::io::{FLOW_EXTENSIONS, read_flow, read_flow_size};
use crate::pipeline::{Frame, flow_size_mismatch};

/// A folder of client-supplied flows, one file per (target, source) pair.
#[derive(Debug, Clone)]
pub struct FlowDir {
    pub dir: PathBuf,
}

impl FlowDir {
    /// The file of the pair's flow, or an error naming the files it looked for.
    fn file(&self, frames: &[Frame], target: usize, source: usize) -> Result<PathBuf> {
        let stem = format!("{}_{}", frames[target].name, frames[source].name);
        let candidates = FLOW_EXTENSIONS.map(|ext| self.dir.join(format!("{stem}.{ext}")));
        candidates.into_iter().find(|p| p.is_file()).ok_or_else(|| {
            Error::file(
                self.dir.join(&stem),
                format!(
                    "no flow for {} -> {}: expected {stem}.flo, {stem}.npy or {stem}.png in this folder",
                    frames[target].name, frames[source].name
                ),
            )
        })
    }
}

impl FlowProvider for FlowDir {
    fn flow(&self, frames: &[Frame], target: usize, source: usize, _prior: &PosePrior) -> Result<FlowField> {
        read_flow(&self.file(frames, target, source)?)
    }

    /// Every source's file is there, and every file found (a further frame's may be
    /// missing) is a flow of its target's size by its header, before any is read (a bad
    /// one would otherwise end the run after the targets before it were computed).
    fn check_pairs(&self, frames: &[Frame], sources: &[(usize, usize)], further: &[(usize, usize)]) -> Result<()> {
        let check = |t: usize, path: PathBuf| -> Result<()> {
            let (width, height) = read_flow_size(&path)?;
            flow_size_mismatch(width, height, &frames[t]).map_or(Ok(()), |message| Err(Error::file(&path, message)))
        };
        sources.iter().try_for_each(|&(t, s)| check(t, self.file(frames, t, s)?))?;
        further.iter().filter_map(|&(t, s)| Some((t, self.file(frames, t, s).ok()?))).try_for_each(|(t, path)| check(t, path))
    }
}

/// Client-supplied flows in memory, by (target, source) frame index; pairs without one
/// go to `fallback` (the server's estimator).
pub struct SuppliedFlows<'a> {
    flows: BTreeMap<(usize, usize), FlowField>,
    fallback: &'a dyn FlowProvider,
}

impl<'a> SuppliedFlows<'a> {
    pub fn new(flows: BTreeMap<(usize, usize), FlowField>, fallback: &'a dyn FlowProvider) -> Self {
        SuppliedFlows { flows, fallback }
    }
}

impl FlowProvider for SuppliedFlows<'_> {
    fn flow(&self, frames: &[Frame], target: usize, source: usize, prior: &PosePrior) -> Result<FlowField> {
        match self.flows.get(&(target, source)) {
            Some(flow) => Ok(flow.clone()),
            None => self.fallback.flow(frames, target, source, prior),
        }
    }

    /// A flow the client sent for a pair the pipeline will not compute would be lost: the
    /// first one (in pair order) is an error.
    fn check_pairs(&self, frames: &[Frame], sources: &[(usize, usize)], further: &[(usize, usize)]) -> Result<()> {
        let Some(&(t, s)) = self.flows.keys().find(|pair| !sources.contains(pair) && !further.contains(pair)) else {
            return Ok(());
        };
        let name = |i: usize| &frames[i].name;
        let of_t = |pairs: &[(usize, usize)]| -> Vec<String> { pairs.iter().filter(|p| p.0 == t).map(|p| format!("'{}'", name(p.1))).collect() };
        let (own, fitting) = (of_t(sources), of_t(further));
        let why = if own.is_empty() {
            format!("'{}' is not a target of this request", name(t))
        } else if fitting.is_empty() {
            format!("the sources of target '{}' are {}", name(t), own.join(", "))
        } else {
            format!("the sources of target '{}' are {}, and the frames fitting its poses' scale {}", name(t), own.join(", "), fitting.join(", "))
        };
        Err(Error::invalid("flows", format!("the flow '{}' -> '{}' would not be used: {why}", name(t), name(s))))
    }
}
