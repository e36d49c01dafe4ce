//! Temporal smoothing of a window's camera poses (an extension beyond the paper).
//!
//! Poses from GPS/IMU carry per-frame noise. Source selection (sec. IV-A) takes the first
//! frame whose centre lies past T, so under noise of a size comparable to T it picks
//! frames whose noise points away from the target: baselines shorter than they look, and
//! proposals whose depth (which scales with |t|) is too far by the same factor; rotation
//! noise, which refinement trades against the translation's direction on narrow
//! baselines, scatters the proposals' scale further. Each centre, and each rotation, is
//! replaced by the value at its frame of the least-squares line through those of the
//! frames within `half_width` of it (by frame index: the window is taken to be a video
//! sampled at a steady rate), which averages independent noise over up to
//! 2 `half_width` + 1 frames.

use nalgebra::{Rotation3, Translation3, Vector3};

use crate::camera::{Pose, centre};

/// `poses` with each centre, and each rotation, replaced by its local linear fit over the
/// frames within `half_width` (fewer at the window's ends); `half_width` 0 returns them
/// unchanged. Rotations are fitted in the tangent space at the frame's own rotation.
pub fn smooth_poses(poses: &[Pose], half_width: usize) -> Vec<Pose> {
    if half_width == 0 {
        return poses.to_vec();
    }
    poses
        .iter()
        .enumerate()
        .map(|(i, pose)| {
            let window = i.saturating_sub(half_width)..(i + half_width + 1).min(poses.len());
            let offsets = window.clone().map(|j| j as f64 - i as f64);
            let centre = intercept(offsets.clone().zip(window.clone().map(|j| centre(&poses[j]))));
            let inverse = pose.rotation.inverse();
            let turn = intercept(offsets.zip(window.map(|j| (inverse * poses[j].rotation).scaled_axis())));
            Pose::from_parts(Translation3::from(centre), pose.rotation * Rotation3::new(turn))
        })
        .collect()
}

/// The value at s = 0 of the least-squares line a + b s through `(s, v)` points (the mean
/// where all s are equal).
fn intercept(points: impl Iterator<Item = (f64, Vector3<f64>)>) -> Vector3<f64> {
    let (mut n, mut s1, mut s2) = (0.0, 0.0, 0.0);
    let (mut v0, mut v1) = (Vector3::zeros(), Vector3::zeros());
    for (s, v) in points {
        n += 1.0;
        s1 += s;
        s2 += s * s;
        v0 += v;
        v1 += v * s;
    }
    let det = n * s2 - s1 * s1;
    if det > 0.0 { (v0 * s2 - v1 * s1) / det } else { v0 / n }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::camera::rotation_error_deg;
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    fn poses(centres: &[Vector3<f64>]) -> Vec<Pose> {
        centres.iter().enumerate().map(|(i, c)| Pose::new(*c, Vector3::new(0.0, 0.01 * i as f64, 0.0))).collect()
    }

    #[test]
    fn a_steady_motion_is_kept_exactly() {
        let c: Vec<_> = (0..12).map(|i| Vector3::new(0.1 * i as f64, -0.02 * i as f64, 1.0)).collect();
        let p = poses(&c);
        for k in [0, 1, 3, 20] {
            let s = smooth_poses(&p, k);
            for (a, b) in s.iter().zip(&p) {
                assert!((centre(a) - centre(b)).norm() < 1e-12, "k = {k}");
                assert!(rotation_error_deg(a, b) < 1e-9, "k = {k}");
            }
        }
        // 0 leaves every bit as it was (the default pipeline's outputs do not move).
        assert_eq!(smooth_poses(&p, 0), p);
        // One frame, or none, has nothing to fit.
        assert_eq!(smooth_poses(&p[..1], 5)[0].translation, p[0].translation);
        assert!(smooth_poses(&[], 5).is_empty());
    }

    #[test]
    fn independent_noise_shrinks_and_a_curve_is_followed() {
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        // A circle of radius 1 m, 0.01 rad per frame, with 5 cm of noise on each centre.
        let truth: Vec<_> = (0..200).map(|i| Vector3::new((0.01 * i as f64).cos(), (0.01 * i as f64).sin(), 0.0)).collect();
        let noisy: Vec<_> = truth.iter().map(|c| c + Vector3::from_fn(|_, _| rng.random_range(-0.05..0.05))).collect();
        let rms = |p: &[Pose]| (p.iter().zip(&truth).map(|(p, t)| (centre(p) - t).norm_squared()).sum::<f64>() / truth.len() as f64).sqrt();
        let (before, after) = (rms(&poses(&noisy)), rms(&smooth_poses(&poses(&noisy), 8)));
        assert!(after < 0.4 * before, "rms error {before} -> {after}");
        // Without noise the line cuts the curve's corner: inside the window by the mean of
        // r (w s)^2 / 2 over s = -k..k, r w^2 k (k + 1) / 6 = 1.2 mm; more at its ends.
        let clean = smooth_poses(&poses(&truth), 8);
        let inside = (8..192).map(|i| (centre(&clean[i]) - truth[i]).norm()).fold(0.0, f64::max);
        assert!((inside - 1.2e-3).abs() < 1e-4, "{inside}");
        assert!(rms(&clean) < 3e-3, "{}", rms(&clean));
    }
}
