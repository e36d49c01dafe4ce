//! The built-in CPU optical flow: Dense Inverse Search (DIS; Kroeger, Timofte, Dai and
//! Van Gool, "Fast Optical Flow using Dense Inverse Search", ECCV 2016), written from the
//! paper in pure Rust.
//!
//! Coarse to fine over a grey-level pyramid, each level: (1) patch flows on a regular
//! grid by inverse-compositional Gauss-Newton search of mean-normalised patches, started
//! from the best of the coarser level's flow and, with spatial propagation, the flows of
//! already-searched neighbours (`search`); (2) a dense flow as the robustly weighted
//! average of the patches covering each pixel (`densify`); (3) variational refinement
//! (`variational`). The result at the finest level searched is upsampled bilinearly.
//!
//! Where this departs from the paper, for accuracy on real pairs with occlusions: the
//! patch search is damped (Levenberg-Marquardt), the densification weights fall with the
//! squared residual, the refinement's smoothness is edge-aware and ignores the data
//! where the flow leaves the image, and [`Preset::Accurate`] also estimates the backward
//! flow to find occlusions and fill them from their consistent neighbours
//! (`occlusion`).
//!
//! With a [`PosePrior`] the patch search on the [`Params::epipolar_levels`] coarsest
//! levels also starts from the rotation-compensated (infinite-depth) flow and from points
//! along the epipolar line (`prior`), which recovers the large flows of strong camera
//! rotation and long baselines. Finer levels refine the coarser flow as without a prior:
//! there a jump to a prior candidate is more often a false match in weak or repetitive
//! texture than a correction (with the infinite-depth candidate on every level, patches
//! of distant, small-disparity structure snapped to infinite depth: stereo abs_rel 0.16
//! instead of 0.09 on KITTI, 0.10 instead of 0.04 on Middlebury). Candidates that land
//! outside the source image are not tried. The returned flow is refined freely in 2-D,
//! so off-epipolar motion (moving objects, a wrong pose) stays visible.
//!
//! Parallel over rows and stripes of patch rows with rayon, cut by image size only: the
//! flow is bit-identical whatever the number of threads. The hot loops are vectorised
//! (AVX2 where the CPU has it, chosen at run time, with the same result), and the large
//! buffers are reused across calls.

mod densify;
mod image;
mod occlusion;
mod pool;
mod prior;
mod search;
mod variational;

use std::str::FromStr;

pub use variational::RefineParams;

use self::image::{Flow, Plane};
use self::pool::Pool;
use self::prior::LevelPrior;
use self::search::{Level, PatchGrid, SearchParams};
use super::{FlowEstimator, PosePrior, check_pair};
use crate::error::{Error, Result};
use crate::grid::{FlowField, Grid, RgbImage};

/// Side of the square patches, in pixels of the level searched.
pub const PATCH: usize = 8;

/// Speed/accuracy presets of [`BuiltinFlow`].
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum Preset {
    Fast,
    #[default]
    Medium,
    Accurate,
}

impl Preset {
    pub const ALL: [Preset; 3] = [Preset::Fast, Preset::Medium, Preset::Accurate];

    pub fn name(self) -> &'static str {
        match self {
            Preset::Fast => "fast",
            Preset::Medium => "medium",
            Preset::Accurate => "accurate",
        }
    }

    pub fn params(self) -> Params {
        let refine = |fixed_point_iterations, sor_iterations, omega| RefineParams {
            fixed_point_iterations,
            sor_iterations,
            alpha: 20.0,
            gamma: 10.0,
            delta: 5.0,
            omega,
            edge: 8.0,
        };
        match self {
            Preset::Fast => Params {
                finest_scale: 2,
                patch_stride: 4,
                patch_iterations: 12,
                propagation: true,
                refine: refine(3, 3, 1.6),
                epipolar_levels: 2,
                occlusion_fill: false,
            },
            Preset::Medium => Params {
                finest_scale: 1,
                patch_stride: 4,
                patch_iterations: 16,
                propagation: true,
                refine: refine(5, 5, 1.8),
                epipolar_levels: 2,
                occlusion_fill: false,
            },
            Preset::Accurate => Params {
                finest_scale: 0,
                patch_stride: 3,
                patch_iterations: 16,
                propagation: true,
                refine: refine(5, 5, 1.8),
                epipolar_levels: 2,
                occlusion_fill: true,
            },
        }
    }
}

impl FromStr for Preset {
    type Err = Error;

    fn from_str(s: &str) -> Result<Preset> {
        Preset::ALL
            .into_iter()
            .find(|p| p.name().eq_ignore_ascii_case(s))
            .ok_or_else(|| Error::invalid("preset", format!("unknown flow preset {s:?} (expected fast, medium or accurate)")))
    }
}

impl std::fmt::Display for Preset {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

/// Tuning of [`BuiltinFlow`]; [`Preset::params`] gives the presets'.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Params {
    /// Finest pyramid level searched (0 = full resolution); coarser is faster, and the
    /// flow there is upsampled to full resolution.
    pub finest_scale: usize,
    /// Spacing of the patch grid, in pixels of each level (patches are [`PATCH`] wide).
    pub patch_stride: usize,
    /// Gauss-Newton iterations per patch.
    pub patch_iterations: usize,
    /// DIS spatial propagation between neighbouring patches.
    pub propagation: bool,
    /// Variational refinement on every level.
    pub refine: RefineParams,
    /// With a pose prior: how many of the coarsest levels also try the prior's
    /// infinite-depth flow and points along the epipolar line as starting points (0: the
    /// prior is ignored).
    pub epipolar_levels: usize,
    /// Also estimate the backward flow, and re-estimate the pixels where the two disagree
    /// (occlusions) from their consistent neighbours (about 2x the time).
    pub occlusion_fill: bool,
}

/// The built-in pure-Rust flow backend (see the module documentation).
#[derive(Debug, Clone)]
pub struct BuiltinFlow {
    params: Params,
    pool: Pool,
}

impl Default for BuiltinFlow {
    fn default() -> Self {
        BuiltinFlow::new(Preset::default())
    }
}

impl BuiltinFlow {
    pub fn new(preset: Preset) -> BuiltinFlow {
        BuiltinFlow { params: preset.params(), pool: Pool::default() }
    }

    /// A backend with custom tuning; fails on a zero stride or an SOR factor outside (0, 2).
    pub fn with_params(params: Params) -> Result<BuiltinFlow> {
        if params.patch_stride == 0 {
            return Err(Error::invalid("patch_stride", "must be at least 1"));
        }
        let r = &params.refine;
        if !(r.omega > 0.0 && r.omega < 2.0) {
            return Err(Error::invalid("refine.omega", format!("SOR factor must be in (0, 2), got {}", r.omega)));
        }
        if !(r.edge.is_finite() && r.edge > 0.0) {
            return Err(Error::invalid("refine.edge", format!("must be positive, got {}", r.edge)));
        }
        for (name, v) in [("alpha", r.alpha), ("gamma", r.gamma), ("delta", r.delta)] {
            if !(v.is_finite() && v >= 0.0) {
                return Err(Error::invalid(format!("refine.{name}"), format!("must be finite and >= 0, got {v}")));
            }
        }
        Ok(BuiltinFlow { params, pool: Pool::default() })
    }

    pub fn params(&self) -> &Params {
        &self.params
    }
}

/// DIS's coarsest level for a `w` x `h` image: the patches still span about a quarter of
/// the longer side, and the shorter side holds at least one patch (0 for tiny images).
fn coarsest_scale(w: usize, h: usize) -> usize {
    let (long, short) = (w.max(h) as f64, w.min(h) as f64);
    let by_long = (long / (4.0 * PATCH as f64)).log2().round();
    let by_short = (short / PATCH as f64).log2().floor();
    by_long.min(by_short).max(0.0) as usize
}

impl FlowEstimator for BuiltinFlow {
    fn name(&self) -> &str {
        "builtin"
    }

    fn estimate(&self, target: &RgbImage, source: &RgbImage, prior: Option<&PosePrior>) -> Result<FlowField> {
        let (w, h) = (target.width, target.height);
        check_pair(target, source)?;
        if w == 0 || h == 0 {
            return Ok(Grid { width: w, height: h, data: Vec::new() });
        }
        let p = &self.params;
        let pool = &self.pool;
        let coarsest = coarsest_scale(w, h);
        let finest = p.finest_scale.min(coarsest);
        let levels = pyramid(target, source, finest, coarsest, pool);
        let flow = if p.occlusion_fill {
            // The backward flow on the swapped pair, with the inverse prior.
            let inverse = prior.map(|pr| PosePrior { k_target: pr.k_source, k_source: pr.k_target, t_ts: pr.t_ts.inverse() });
            let back_levels = pyramid(source, target, finest, coarsest, pool);
            let (mut fwd, bwd) = rayon::join(
                || self.coarse_to_fine(&levels, finest, prior),
                || self.coarse_to_fine(&back_levels, finest, inverse.as_ref()),
            );
            let mask = occlusion::consistency(&fwd, &bwd);
            occlusion::fill(&mut fwd, &mask, &levels[0].target);
            variational::refine(&levels[0], &p.refine, &mut fwd, Some(&mask), pool);
            bwd.recycle(pool);
            back_levels.into_iter().for_each(|l| l.recycle(pool));
            fwd
        } else {
            self.coarse_to_fine(&levels, finest, prior)
        };
        let field = if finest == 0 { flow.to_field() } else { flow.upsample(finest, w, h) };
        flow.recycle(pool);
        levels.into_iter().for_each(|l| l.recycle(pool));
        Ok(field)
    }
}

impl BuiltinFlow {
    /// The dense flow at the finest of `levels` (levels `finest..`, finest first), coarse
    /// to fine: patch search, densification and refinement on each level.
    fn coarse_to_fine(&self, levels: &[Level], finest: usize, prior: Option<&PosePrior>) -> Flow {
        let (p, pool) = (&self.params, &self.pool);
        let coarsest = finest + levels.len() - 1;
        let search_params = SearchParams { iterations: p.patch_iterations, propagation: p.propagation };
        let mut flow: Option<Flow> = None;
        for (l, level) in levels.iter().enumerate().rev().map(|(i, level)| (finest + i, level)) {
            let (lw, lh) = (level.target.w, level.target.h);
            let grid = PatchGrid::new(lw, lh, p.patch_stride);
            let level_prior = prior
                .filter(|_| coarsest - l < p.epipolar_levels)
                .map(|pr| LevelPrior::new(pr, l, lw, lh));
            let coarse = flow.take();
            let candidates = |x: f32, y: f32, out: &mut Vec<[f32; 2]>| {
                out.push(match &coarse {
                    // Level l pixel x sits at (x - 0.5) / 2 on level l + 1.
                    Some(c) => {
                        let [u, v] = c.sample((x - 0.5) * 0.5, (y - 0.5) * 0.5);
                        [2.0 * u, 2.0 * v]
                    }
                    None => [0.0, 0.0],
                });
                if let Some(lp) = &level_prior {
                    lp.candidates(x, y, out);
                }
            };
            let patches = search::search(level, &grid, &search_params, &candidates);
            if let Some(c) = coarse {
                c.recycle(pool);
            }
            let mut dense = densify::densify(level, &grid, &patches, pool);
            variational::refine(level, &p.refine, &mut dense, None, pool);
            flow = Some(dense);
        }
        flow.expect("at least one level")
    }
}

/// The levels `finest..=coarsest` of both images' pyramids, with the target's gradients.
fn pyramid(target: &RgbImage, source: &RgbImage, finest: usize, coarsest: usize, pool: &Pool) -> Vec<Level> {
    let pad = 2 * PATCH;
    let first = finest.min(1);
    let (mut t, mut s) = rayon::join(|| Plane::grey(target, first, pad, pool), || Plane::grey(source, first, pad, pool));
    let mut levels = Vec::with_capacity(coarsest + 1 - finest);
    for l in first..=coarsest {
        let next = (l < coarsest).then(|| rayon::join(|| t.downsample(pool), || s.downsample(pool)));
        if l >= finest {
            let (gx, gy) = t.gradients(pool);
            levels.push(Level { target: t, gx, gy, source: s });
        } else {
            pool.give(t.data);
            pool.give(s.data);
        }
        match next {
            Some((nt, ns)) => (t, s) = (nt, ns),
            None => break,
        }
    }
    levels
}
