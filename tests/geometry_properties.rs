//! Properties of the flow-to-depth layer and the refinement over random synthetic
//! two-view configurations with exact flow.

use flowdepth::camera::{Pose, rotation_error_deg, translation_direction_error_deg};
use flowdepth::proposal::{PixelSample, Sampling, TwoView, default_sigma, flow_to_depth, objective, objective_gradient, triangulate_pixel};
use flowdepth::refine::{RefineOptions, refine_pose};
use flowdepth::select::ScenePreset;
use flowdepth::synthetic::{Motion, TwoViewScene, perturbed_pose, two_view_scene};
use nalgebra::{Rotation3, Translation3, Vector3};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

fn view(s: &TwoViewScene) -> TwoView<'_> {
    TwoView { k_target: &s.k_target, k_source: &s.k_source, t_ts: &s.t_ts }
}

/// Relative change of d* per pixel of error in p' (f64, central differences), or None
/// where a probe is invalid.
fn depth_sensitivity(s: &TwoViewScene, row: usize, col: usize) -> Option<f64> {
    let h = 1e-3;
    let uv = s.flow.get(row, col).map(f64::from);
    let depth = |du: f64, dv: f64| triangulate_pixel(&view(s), col as f64, row as f64, [uv[0] + du, uv[1] + dv]).map(|t| t.0);
    let gu = (depth(h, 0.0)? - depth(-h, 0.0)?) / (2.0 * h);
    let gv = (depth(0.0, h)? - depth(0.0, -h)?) / (2.0 * h);
    Some(gu.hypot(gv) / *s.depth.get(row, col) as f64)
}

/// Half an ulp of the largest flow component: the rounding of the f32 flow.
fn flow_rounding(uv: [f32; 2]) -> f64 {
    let m = uv[0].abs().max(uv[1].abs()).max(1.0);
    (m * f32::EPSILON) as f64
}

/// Over 240 random configurations, exact flow gives the exact depth (1e-6 relative)
/// wherever the triangulation is well-conditioned, i.e. wherever the f32 rounding of the
/// flow cannot move d* by more than half that tolerance.
#[test]
fn exact_flow_gives_exact_depth() {
    // Per motion: (pixels checked, pixels with geometry).
    let mut coverage = [(0usize, 0usize); 3];
    for seed in 0..240u64 {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let motion = Motion::ALL[seed as usize % 3];
        let (w, h) = (rng.random_range(96..192), rng.random_range(64..144));
        let setting = setting(&mut rng);
        let s = two_view_scene(&mut rng, w, h, motion, setting);
        let sigma = default_sigma(w);
        let p = flow_to_depth(&s.flow, &view(&s), sigma);
        let stats = &mut coverage[seed as usize % 3];
        for row in 0..h {
            for col in 0..w {
                let gt = *s.depth.get(row, col) as f64;
                let uv = *s.flow.get(row, col);
                if gt <= 0.0 || !uv[0].is_finite() {
                    continue;
                }
                stats.1 += 1;
                let Some(kappa) = depth_sensitivity(&s, row, col) else { continue };
                if kappa * flow_rounding(uv) * std::f64::consts::SQRT_2 > 0.5e-6 {
                    continue;
                }
                stats.0 += 1;
                let d = *p.depth.get(row, col) as f64;
                assert!((d - gt).abs() <= 1e-6 * gt, "seed {seed} {motion:?} pixel ({row},{col}): {d} vs {gt}");
                // The reprojection error is at most the rounding of the flow.
                let floor = (-2.0 * flow_rounding(uv) / sigma).exp() - 1e-6;
                assert!(*p.confidence.get(row, col) as f64 >= floor, "seed {seed} ({row},{col}): confidence {}", p.confidence.get(row, col));
            }
        }
    }
    println!("well-conditioned pixels checked (forward, sideways, rotating): {coverage:?}");
    // The property must not hold vacuously.
    for (motion, (checked, geometric)) in Motion::ALL.iter().zip(coverage) {
        assert!(checked * 4 >= geometric, "{motion:?}: only {checked} of {geometric} pixels were well-conditioned");
    }
}

fn setting(rng: &mut ChaCha8Rng) -> ScenePreset {
    if rng.random_bool(0.5) { ScenePreset::Outdoor } else { ScenePreset::Indoor }
}

/// `pose` moved by xi = (dt, w): (Exp([w]) R, t + dt).
fn perturbed(pose: &Pose, xi: &[f64; 6]) -> Pose {
    let rotation = Rotation3::new(Vector3::new(xi[3], xi[4], xi[5])) * pose.rotation;
    Pose::from_parts(Translation3::from(pose.translation.vector + Vector3::new(xi[0], xi[1], xi[2])), rotation)
}

/// Adds smooth sub-pixel noise so that every pixel has a non-zero reprojection error
/// (|e| has no derivative at e = 0).
fn noisy(s: &mut TwoViewScene, rng: &mut ChaCha8Rng) {
    for uv in &mut s.flow.data {
        uv[0] += rng.random_range(-0.6f32..0.6);
        uv[1] += rng.random_range(-0.6f32..0.6);
    }
}

#[test]
fn pose_gradient_matches_central_differences() {
    let mut checked = 0;
    for seed in 0..12u64 {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let motion = [Motion::Sideways, Motion::Rotating][seed as usize % 2];
        let setting = setting(&mut rng);
        let mut s = two_view_scene(&mut rng, 64, 48, motion, setting);
        noisy(&mut s, &mut rng);
        let sigma = 3.0;
        let all = PixelSample::new(&s.flow, Sampling::ALL);
        let og = objective_gradient(&all, &view(&s), sigma);
        assert!((og.value - objective(&all, &view(&s), sigma)).abs() < 1e-9 * og.value);
        let valid = |pose: &Pose| {
            flow_to_depth(&s.flow, &TwoView { t_ts: pose, ..view(&s) }, sigma).depth.data.iter().map(|&d| d > 0.0).collect::<Vec<_>>()
        };
        let base_validity = valid(&s.t_ts);
        // |e| is not differentiable at e = 0: skip configurations with a pixel near it.
        let conf = flow_to_depth(&s.flow, &view(&s), sigma).confidence;
        if conf.data.iter().any(|&c| c > 1.0 - 1e-5) {
            continue;
        }
        let grad = og.gradient();
        let h = 1e-7;
        let mut fd = [0.0; 6];
        let mut smooth = true;
        for i in 0..6 {
            let mut xi = [0.0; 6];
            xi[i] = h;
            let plus = perturbed(&s.t_ts, &xi);
            xi[i] = -h;
            let minus = perturbed(&s.t_ts, &xi);
            // Central differences only mean something where no pixel changes validity.
            smooth &= valid(&plus) == base_validity && valid(&minus) == base_validity;
            let l = |pose: &Pose| objective(&all, &TwoView { t_ts: pose, ..view(&s) }, sigma);
            fd[i] = (l(&plus) - l(&minus)) / (2.0 * h);
        }
        if !smooth {
            continue;
        }
        let scale = grad.iter().fold(0.0f64, |m, g| m.max(g.abs()));
        for i in 0..6 {
            assert!(
                (grad[i] - fd[i]).abs() <= 1e-4 * grad[i].abs().max(1e-2 * scale),
                "seed {seed} {motion:?} component {i}: exact {} vs central {}",
                grad[i],
                fd[i]
            );
        }
        checked += 1;
    }
    assert!(checked >= 8, "only {checked} configurations were smooth enough to compare");
}

#[test]
fn refinement_recovers_perturbed_poses() {
    let (mut ok, mut total) = (0, 0);
    let mut worst = Vec::new();
    for seed in 0..200u64 {
        let mut rng = ChaCha8Rng::seed_from_u64(1000 + seed);
        let motion = Motion::ALL[seed as usize % 3];
        let (w, h) = (160, 96);
        let setting = setting(&mut rng);
        let s = two_view_scene(&mut rng, w, h, motion, setting);
        let rot = rng.random_range(0.0..3.0);
        let dir = rng.random_range(0.0..10.0);
        let initial = perturbed_pose(&s.t_ts, rot, dir, rng.random_range(0.7..1.4), &mut rng);
        let r = refine_pose(&s.flow, &s.k_target, &s.k_source, &initial, default_sigma(w), &RefineOptions::default()).unwrap();
        let (er, ed) = (rotation_error_deg(&r.t_ts, &s.t_ts), translation_direction_error_deg(&r.t_ts, &s.t_ts));
        total += 1;
        if er <= 0.1 && ed <= 1.0 {
            ok += 1;
        } else {
            worst.push((seed, motion, rot, dir, er, ed));
        }
    }
    println!("refined {ok}/{total}; failures: {worst:?}");
    assert!(ok * 100 >= total * 95, "only {ok} of {total} refinements reached 0.1 deg / 1 deg: {worst:?}");
}
