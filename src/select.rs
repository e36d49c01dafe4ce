//! Source-frame selection (paper sec. IV-A): for target t the sources are t - k1 and
//! t + k2 for the smallest k1, k2 >= 1 with camera baseline |O_s - O_t| > T.

use nalgebra::Vector3;
use serde::{Deserialize, Serialize};

/// The paper's thresholds by kind of scene.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ScenePreset {
    /// KITTI, Waymo: T = 0.8 m.
    Outdoor,
    /// ScanNet: T = 0.12 m.
    Indoor,
}

impl ScenePreset {
    pub fn min_baseline_m(self) -> f64 {
        match self {
            ScenePreset::Outdoor => 0.8,
            ScenePreset::Indoor => 0.12,
        }
    }
}

/// The frames chosen as sources for one target: the nearest one behind and ahead whose
/// baseline exceeds the threshold, where the window has one.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
pub struct Sources {
    pub back: Option<usize>,
    pub fwd: Option<usize>,
}

impl Sources {
    pub fn is_empty(&self) -> bool {
        self.back.is_none() && self.fwd.is_none()
    }

    /// The chosen frames, backward source first.
    pub fn frames(self) -> impl Iterator<Item = usize> {
        self.back.into_iter().chain(self.fwd)
    }
}

/// Applies the rule to the camera centres of a window; `threshold_m` is strict (> T).
pub fn select_sources(centres: &[Vector3<f64>], target: usize, threshold_m: f64) -> Sources {
    let origin = centres[target];
    let far_enough = |&i: &usize| (centres[i] - origin).norm() > threshold_m;
    Sources { back: (0..target).rev().find(far_enough), fwd: (target + 1..centres.len()).find(far_enough) }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn line(xs: &[f64]) -> Vec<Vector3<f64>> {
        xs.iter().map(|&x| Vector3::new(x, 0.0, 0.0)).collect()
    }

    #[test]
    fn nearest_frame_beyond_the_threshold_each_way() {
        let c = line(&[0.0, 0.5, 0.9, 1.0, 1.7, 2.5]);
        assert_eq!(select_sources(&c, 3, 0.8), Sources { back: Some(0), fwd: Some(5) });
        assert_eq!(select_sources(&c, 0, 0.8), Sources { back: None, fwd: Some(2) });
        assert!(select_sources(&c, 3, 10.0).is_empty());
        // Strictly greater: a baseline equal to T does not qualify.
        assert_eq!(select_sources(&line(&[0.0, 1.0]), 0, 1.0), Sources::default());
        assert_eq!(select_sources(&c, 3, 0.8).frames().collect::<Vec<_>>(), vec![0, 5]);
    }
}
