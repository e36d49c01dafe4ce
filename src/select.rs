//! Source-frame selection (paper sec. IV-A): for target t the sources are t - k1 and
//! t + k2 for the smallest k1, k2 >= 1 with camera baseline |O_s - O_t| > T.
//!
//! With more than one source per side (an extension beyond the paper, to fill the
//! fusion network's proposal slots), the j-th source on a side is the nearest frame past
//! the (j-1)-th whose baseline exceeds j T.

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

/// The frames chosen as sources for one target, behind and ahead, each side nearest
/// first, where the window has them.
#[derive(Debug, Clone, PartialEq, Eq, Default, Serialize, Deserialize)]
pub struct Sources {
    pub back: Vec<usize>,
    pub fwd: Vec<usize>,
}

impl Sources {
    pub fn is_empty(&self) -> bool {
        self.back.is_empty() && self.fwd.is_empty()
    }

    pub fn len(&self) -> usize {
        self.back.len() + self.fwd.len()
    }

    /// The chosen frames, backward sources first (nearest first on each side).
    pub fn frames(&self) -> impl Iterator<Item = usize> + '_ {
        self.back.iter().chain(&self.fwd).copied()
    }

    /// Drops the farthest extra sources (never the nearest one of a side) until at most
    /// `max` remain, ahead first on a tie; returns whether that many fit.
    pub fn limit(&mut self, max: usize) -> bool {
        while self.len() > max && (self.back.len() > 1 || self.fwd.len() > 1) {
            let side = if self.fwd.len() >= self.back.len() { &mut self.fwd } else { &mut self.back };
            side.pop();
        }
        self.len() <= max
    }
}

/// Applies the rule to the camera centres of a window, with up to `per_side` sources on
/// each side; `threshold_m` is strict (> T).
pub fn select_sources(centres: &[Vector3<f64>], target: usize, threshold_m: f64, per_side: usize) -> Sources {
    let origin = centres[target];
    let side = |order: &mut dyn Iterator<Item = usize>| {
        let mut chosen = Vec::new();
        for i in order {
            if chosen.len() == per_side {
                break;
            }
            if (centres[i] - origin).norm() > threshold_m * (chosen.len() + 1) as f64 {
                chosen.push(i);
            }
        }
        chosen
    };
    Sources { back: side(&mut (0..target).rev()), fwd: side(&mut (target + 1..centres.len())) }
}

/// Up to `max` frames of a window, besides the target and its `sources`, whose baseline
/// exceeds `threshold_m`, evenly spaced over them in window order (first and last
/// included): the frames that only measure the poses' scale of the target's proposals
/// ([`crate::scale::align_scales`]).
pub fn scale_sources(centres: &[Vector3<f64>], target: usize, threshold_m: f64, sources: &Sources, max: usize) -> Vec<usize> {
    let origin = centres[target];
    let candidates: Vec<usize> = (0..centres.len())
        .filter(|&i| i != target && !sources.frames().any(|s| s == i) && (centres[i] - origin).norm() > threshold_m)
        .collect();
    if candidates.len() <= max {
        return candidates;
    }
    match max {
        0 => Vec::new(),
        1 => vec![candidates[candidates.len() / 2]],
        _ => (0..max).map(|k| candidates[k * (candidates.len() - 1) / (max - 1)]).collect(),
    }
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
        assert_eq!(select_sources(&c, 3, 0.8, 1), Sources { back: vec![0], fwd: vec![5] });
        assert_eq!(select_sources(&c, 0, 0.8, 1), Sources { back: vec![], fwd: vec![2] });
        assert!(select_sources(&c, 3, 10.0, 1).is_empty());
        // Strictly greater: a baseline equal to T does not qualify.
        assert_eq!(select_sources(&line(&[0.0, 1.0]), 0, 1.0, 1), Sources::default());
        assert_eq!(select_sources(&c, 3, 0.8, 1).frames().collect::<Vec<_>>(), vec![0, 5]);
    }

    #[test]
    fn scale_sources_are_further_frames_past_the_threshold_evenly_spaced() {
        let c = line(&[0.0, 0.3, 0.7, 1.0, 1.3, 1.5, 2.1, 2.4, 3.2]);
        let sources = select_sources(&c, 3, 0.4, 1);
        assert_eq!(sources, Sources { back: vec![1], fwd: vec![5] });
        // Past 0.4 m from frame 3 and not sources: 0, 6, 7, 8.
        assert_eq!(scale_sources(&c, 3, 0.4, &sources, 8), vec![0, 6, 7, 8]);
        assert_eq!(scale_sources(&c, 3, 0.4, &sources, 3), vec![0, 6, 8]);
        assert_eq!(scale_sources(&c, 3, 0.4, &sources, 2), vec![0, 8]);
        assert_eq!(scale_sources(&c, 3, 0.4, &sources, 1), vec![7]);
        assert!(scale_sources(&c, 3, 0.4, &sources, 0).is_empty());
    }

    #[test]
    fn the_jth_source_of_a_side_is_beyond_j_thresholds() {
        let c = line(&[0.0, 0.3, 0.7, 1.0, 1.3, 1.5, 2.1, 2.4, 3.2]);
        // Ahead of 3: 5 is the first beyond 0.4, then 6 the first past it beyond 0.8, then
        // 7 beyond 1.2; behind: 1 beyond 0.4, then 0 beyond 0.8.
        assert_eq!(select_sources(&c, 3, 0.4, 2), Sources { back: vec![1, 0], fwd: vec![5, 6] });
        assert_eq!(select_sources(&c, 3, 0.4, 3), Sources { back: vec![1, 0], fwd: vec![5, 6, 7] });
        assert_eq!(select_sources(&c, 0, 0.4, 2), Sources { back: vec![], fwd: vec![2, 3] });
        let mut s = select_sources(&c, 3, 0.4, 2);
        assert!(s.limit(3));
        assert_eq!(s, Sources { back: vec![1, 0], fwd: vec![5] });
        assert!(s.limit(2));
        assert_eq!(s, Sources { back: vec![1], fwd: vec![5] });
        assert!(!s.limit(1));
        assert_eq!(s.len(), 2);
    }
}
