//! Optical flow target -> source, behind one trait with several backends.

pub mod builtin;
pub mod onnx;
pub mod supplied;

use crate::camera::{Intrinsics, Pose};
use crate::error::{Error, Result};
use crate::grid::{FlowField, RgbImage};
use crate::pipeline::Frame;

/// What the window already knows about the two views: a backend may use it to start its
/// search near the rigid-motion flow, but the flow it returns stays a free 2-D estimate.
#[derive(Debug, Clone, Copy)]
pub struct PosePrior {
    pub k_target: Intrinsics,
    pub k_source: Intrinsics,
    /// Maps target-camera points to source-camera points.
    pub t_ts: Pose,
}

/// Dense optical flow from `target` to `source` (same size): target pixel p is seen at
/// p + flow(p) in the source.
pub trait FlowEstimator: Send + Sync {
    fn name(&self) -> &str;
    fn estimate(&self, target: &RgbImage, source: &RgbImage, prior: Option<&PosePrior>) -> Result<FlowField>;
}

/// What every estimator checks first: the two images have one size and hold its pixels.
pub fn check_pair(target: &RgbImage, source: &RgbImage) -> Result<()> {
    let (w, h) = (target.width, target.height);
    if !target.same_size(source) {
        return Err(Error::invalid("source", format!("source image is {}x{} but the target is {w}x{h}", source.width, source.height)));
    }
    for (name, image) in [("target", target), ("source", source)] {
        if image.data.len() != w * h {
            return Err(Error::invalid(name, format!("{w}x{h} image holds {} pixels", image.data.len())));
        }
    }
    Ok(())
}

impl<E: FlowEstimator + ?Sized> FlowEstimator for Box<E> {
    fn name(&self) -> &str {
        (**self).name()
    }

    fn estimate(&self, target: &RgbImage, source: &RgbImage, prior: Option<&PosePrior>) -> Result<FlowField> {
        (**self).estimate(target, source, prior)
    }
}

/// Where the pipeline gets the flow target -> source of a pair: a flow estimator (every
/// [`FlowEstimator`] is one, run on the two frames' images) or the client's own flows
/// ([`supplied`]).
pub trait FlowProvider: Sync {
    /// Flow from `frames[target]` to `frames[source]`; `prior` is what the window's poses
    /// say about the two views.
    fn flow(&self, frames: &[Frame], target: usize, source: usize, prior: &PosePrior) -> Result<FlowField>;

    /// Told, before any flow is computed, every (target, source) pair the pipeline will ask
    /// for: the targets' `sources` (a failed one fails its target) and the `further` frames
    /// fitting their poses' scale (a failed one only leaves the fit). A provider holding
    /// flows no pair takes, or missing a source's, says so ([`supplied`]).
    fn check_pairs(&self, _frames: &[Frame], _sources: &[(usize, usize)], _further: &[(usize, usize)]) -> Result<()> {
        Ok(())
    }
}

impl<E: FlowEstimator + ?Sized> FlowProvider for E {
    fn flow(&self, frames: &[Frame], target: usize, source: usize, prior: &PosePrior) -> Result<FlowField> {
        self.estimate(&frames[target].image, &frames[source].image, Some(prior))
    }
}
