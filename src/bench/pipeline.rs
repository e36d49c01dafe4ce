//! `flowdepth bench pipeline`: end-to-end latency of one target with two sources (flow,
//! pose refinement, flow-to-depth, fusion) at KITTI size (376 x 1241) and at 640 x 480,
//! on synthetic street and room sequences, with per-stage medians; each size also without
//! bringing the proposals to one scale ([`crate::scale`]), the baseline of that step's cost.

use std::fmt::Write as _;

use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

use super::median;
use crate::error::Result;
use crate::eval::fusion_data::synthetic_sequence;
use crate::flow::FlowEstimator;
use crate::fusion::Fusions;
use crate::pipeline::{Options, Request, Timings, estimate};
use crate::select::ScenePreset;

/// Times `runs` estimates of the middle frame of 3-frame sequences and returns the table.
pub fn run<F: FlowEstimator>(flow: &F, fusions: &Fusions, runs: usize) -> Result<String> {
    let mut out = String::new();
    let fusion = fusions.default_mode();
    let _ = writeln!(out, "end-to-end latency, one target with 2 sources (computed at once: the flow, refine and proposal columns sum the two), flow `{}`, refinement on, fusion `{fusion:?}`, median of {runs} runs\n", flow.name());
    let _ = writeln!(out, "| size | flow ms | refine ms | proposal ms | fusion ms | total ms |\n|---|---|---|---|---|---|");
    for (setting, w, h) in [(ScenePreset::Outdoor, 1241, 376), (ScenePreset::Indoor, 640, 480)] {
        let mut rng = ChaCha8Rng::seed_from_u64(5);
        let (frames, _) = synthetic_sequence(&mut rng, setting, w, h, 3);
        for (align_scales, label) in [(true, ""), (false, ", own scales")] {
            let mut options = Options { scene: setting, min_baseline_m: Some(0.0), ..Options::default() };
            options.refine_options.align_scales = align_scales;
            let external = Default::default();
            let request = Request { frames: &frames, targets: Some(&[1]), options: &options, external: &external, stop: Default::default() };
            estimate(&request, flow, fusions)?; // warm-up
            let timings: Vec<Timings> = (0..runs).map(|_| estimate(&request, flow, fusions).map(|mut r| r.remove(0).timings)).collect::<Result<_>>()?;
            let m = |f: fn(&Timings) -> f64| median(&timings.iter().map(f).collect::<Vec<_>>());
            let _ = writeln!(
                out,
                "| {h}x{w}{label} | {:.1} | {:.1} | {:.1} | {:.1} | {:.1} |",
                m(|t| t.flow_ms),
                m(|t| t.refine_ms),
                m(|t| t.proposal_ms),
                m(|t| t.fusion_ms),
                m(|t| t.total_ms)
            );
        }
    }
    Ok(out)
}
