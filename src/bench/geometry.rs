//! `flowdepth bench geometry`: the flow-to-depth layer and one pose refinement at KITTI
//! size (376 x 1241) on a synthetic street with exact flow, timed on a fixed thread count.

use std::fmt;
use std::time::Instant;

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use crate::camera::{rotation_error_deg, translation_direction_error_deg};
use crate::error::{Error, Result};
use crate::proposal::{TwoView, default_sigma, flow_to_depth};
use crate::refine::{RefineOptions, refine_pose};
use crate::select::ScenePreset;
use crate::synthetic::{Motion, perturbed_pose, two_view_scene};

use super::median;

pub const WIDTH: usize = 1241;
pub const HEIGHT: usize = 376;

/// Timings (milliseconds, over `runs` repetitions) and refinement accuracy.
#[derive(Debug, Clone)]
pub struct Report {
    pub threads: usize,
    pub runs: usize,
    pub layer_ms: Vec<f64>,
    pub refine_ms: Vec<f64>,
    pub refine_pixels: usize,
    /// Per refinement: (rotation error deg, translation direction error deg) from the truth.
    pub refine_errors: Vec<(f64, f64)>,
}

/// Runs the layer `runs` times and `runs` refinements, each from the true pose perturbed
/// by up to 3 deg rotation and 10 deg translation direction, on `threads` threads.
pub fn run(threads: usize, runs: usize) -> Result<Report> {
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(threads)
        .build()
        .map_err(|e| Error::Internal(format!("thread pool: {e}")))?;
    pool.install(|| {
        let mut rng = ChaCha8Rng::seed_from_u64(2020);
        let scene = two_view_scene(&mut rng, WIDTH, HEIGHT, Motion::Forward, ScenePreset::Outdoor);
        let view = TwoView { k_target: &scene.k_target, k_source: &scene.k_source, t_ts: &scene.t_ts };
        let sigma = default_sigma(WIDTH);
        flow_to_depth(&scene.flow, &view, sigma); // warm-up
        let layer_ms = (0..runs)
            .map(|_| {
                let start = Instant::now();
                std::hint::black_box(flow_to_depth(&scene.flow, &view, sigma));
                start.elapsed().as_secs_f64() * 1e3
            })
            .collect();
        let options = RefineOptions::default();
        let mut refine_ms = Vec::with_capacity(runs);
        let mut refine_errors = Vec::with_capacity(runs);
        let mut refine_pixels = 0;
        for _ in 0..runs {
            let (rot, dir, scale) = (rng.random_range(0.0..3.0), rng.random_range(0.0..10.0), rng.random_range(0.8..1.25));
            let initial = perturbed_pose(&scene.t_ts, rot, dir, scale, &mut rng);
            let start = Instant::now();
            let r = refine_pose(&scene.flow, &scene.k_target, &scene.k_source, &initial, sigma, &options)?;
            refine_ms.push(start.elapsed().as_secs_f64() * 1e3);
            refine_errors.push((rotation_error_deg(&r.t_ts, &scene.t_ts), translation_direction_error_deg(&r.t_ts, &scene.t_ts)));
            refine_pixels = r.sampled_pixels;
        }
        Ok(Report { threads, runs, layer_ms, refine_ms, refine_pixels, refine_errors })
    })
}

impl fmt::Display for Report {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let pixels = (WIDTH * HEIGHT) as f64;
        let row = |f: &mut fmt::Formatter<'_>, name: &str, ms: &[f64], px: f64| {
            let med = median(ms);
            let (min, max) = ms.iter().fold((f64::INFINITY, 0.0f64), |(a, b), &v| (a.min(v), b.max(v)));
            writeln!(f, "| {name} | {WIDTH}x{HEIGHT} | {med:.2} | {min:.2} | {max:.2} | {:.1} |", px / med / 1e3)
        };
        writeln!(f, "geometry bench: {} threads, {} runs each, synthetic street, exact flow", self.threads, self.runs)?;
        writeln!(f, "| stage | size | median ms | min ms | max ms | Mpixel/s |")?;
        writeln!(f, "|---|---|---|---|---|---|")?;
        row(f, "flow-to-depth layer (depth + confidence)", &self.layer_ms, pixels)?;
        row(f, &format!("pose refinement ({} sampled px)", self.refine_pixels), &self.refine_ms, pixels)?;
        let rot: Vec<f64> = self.refine_errors.iter().map(|e| e.0).collect();
        let dir: Vec<f64> = self.refine_errors.iter().map(|e| e.1).collect();
        let ok = self.refine_errors.iter().filter(|(r, d)| *r <= 0.1 && *d <= 1.0).count();
        writeln!(
            f,
            "refinement from up to 3 deg / 10 deg off: {ok}/{} within 0.1 deg and 1 deg; median error {:.2e} deg rotation, {:.2e} deg direction",
            self.refine_errors.len(),
            median(&rot),
            median(&dir)
        )
    }
}
