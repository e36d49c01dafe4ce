//! Depth-map error metrics, per image and averaged over images.
//!
//! The protocol is the one of the SfMLearner (Zhou et al., CVPR 2017) and Monodepth
//! evaluation code, with the error measures of Eigen et al. (NIPS 2014); the `*_devkit`
//! variants are the units and definitions of the KITTI depth benchmark devkit (Uhrig et
//! al., 3DV 2017). A pixel counts when it lies inside the crop, its ground truth is in
//! (`min_depth`, `max_depth`) and its prediction is > 0. The prediction is optionally
//! multiplied by median(gt) / median(pred) over those pixels, then clipped to
//! `[min_depth, max_depth]`. Errors are pooled over the pixels of an image and then
//! averaged over images ([`mean_metrics`]). All arithmetic is f64 from the f32 maps.

use std::ops::Range;

use serde::{Deserialize, Serialize};

use crate::error::{Error, Result};
use crate::grid::ScalarMap;

/// Smallest ground-truth depth that counts (metres), as in SfMLearner and Monodepth.
pub const MIN_DEPTH: f64 = 1e-3;

/// δ thresholds of `a1`, `a2`, `a3`: 1.25, 1.25², 1.25³ (exact in binary).
const THRESHOLDS: [f64; 3] = [1.25, 1.25 * 1.25, 1.25 * 1.25 * 1.25];

/// The image region whose pixels count.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum Crop {
    /// The whole image.
    #[default]
    None,
    /// Garg et al. (ECCV 2016), the usual crop of the KITTI Eigen split.
    Garg,
    /// Eigen et al. (NIPS 2014), as reproduced by SfMLearner.
    Eigen,
}

impl Crop {
    /// The rows and columns of a `width` x `height` image inside the crop: fractions of the
    /// size, truncated as the Monodepth/SfMLearner code's `astype(np.int32)` does.
    pub fn window(self, width: usize, height: usize) -> (Range<usize>, Range<usize>) {
        let [top, bottom, left, right] = match self {
            Crop::None => return (0..height, 0..width),
            Crop::Garg => [0.40810811, 0.99189189, 0.03594771, 0.96405229],
            Crop::Eigen => [0.3324324, 0.91351351, 0.0359477, 0.96405229],
        };
        let at = |fraction: f64, size: usize| (fraction * size as f64) as usize;
        (at(top, height)..at(bottom, height), at(left, width)..at(right, width))
    }
}

/// Which pixels count and how the prediction is treated.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct EvalSettings {
    /// Ground truth must exceed it (metres); the lower clip of the prediction.
    pub min_depth: f64,
    /// Ground truth must be below this cap (metres); the upper clip of the prediction.
    pub max_depth: f64,
    /// Where pixels count.
    pub crop: Crop,
    /// Multiply the prediction by median(gt) / median(pred) before clipping, as the
    /// paper's code does.
    pub median_scaling: bool,
}

impl EvalSettings {
    /// KITTI: 80 m cap, Garg crop, metric (no median scaling).
    pub fn kitti() -> Self {
        EvalSettings { min_depth: MIN_DEPTH, max_depth: 80.0, crop: Crop::Garg, median_scaling: false }
    }

    /// Indoor datasets (ScanNet, 7-Scenes): 10 m cap, no crop, metric.
    pub fn indoor() -> Self {
        EvalSettings { min_depth: MIN_DEPTH, max_depth: 10.0, crop: Crop::None, median_scaling: false }
    }

    pub fn validate(&self) -> Result<()> {
        if !(self.min_depth > 0.0 && self.min_depth.is_finite()) {
            return Err(Error::invalid("min_depth", format!("must be a positive number, got {}", self.min_depth)));
        }
        if !(self.max_depth > self.min_depth && self.max_depth.is_finite()) {
            return Err(Error::invalid(
                "max_depth",
                format!("must be finite and above min_depth {}, got {}", self.min_depth, self.max_depth),
            ));
        }
        Ok(())
    }
}

/// The metrics of one image, or their mean over images (see [`MeanMetrics`]). The
/// serialized keys are those of the golden `result.json`; `eval merge` reads them back.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct DepthMetrics {
    /// mean(|gt - pred| / gt).
    pub abs_rel: f64,
    /// mean((gt - pred)² / gt), SfMLearner's squared relative error.
    pub sq_rel: f64,
    /// sqrt(mean((gt - pred)²)), metres.
    pub rmse: f64,
    /// sqrt(mean((ln gt - ln pred)²)).
    pub rmse_log: f64,
    /// sqrt(mean((1/gt - 1/pred)²)), 1/m.
    pub irmse: f64,
    /// sqrt(mean(d²) - mean(d)²) with d = ln pred - ln gt (no x100).
    pub silog: f64,
    /// Fraction of pixels with max(gt/pred, pred/gt) < 1.25.
    pub a1: f64,
    /// Likewise < 1.25².
    pub a2: f64,
    /// Likewise < 1.25³.
    pub a3: f64,
    /// 1000 * `irmse`, 1/km (devkit units).
    pub irmse_devkit: f64,
    /// 100 * `silog` (devkit units).
    pub silog_devkit: f64,
    /// mean((gt - pred)² / gt²), the devkit's squared relative error.
    pub sq_rel_devkit: f64,
    /// Pixels used.
    pub n: usize,
    /// median(gt) / median(pred), present only when median-scaled.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub scale: Option<f64>,
}

/// An evaluation without scaling (`raw`: the prediction taken as metric) beside the
/// median-scaled one (comparable with the paper).
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct Report<M = DepthMetrics> {
    pub raw: M,
    pub median_scaled: M,
}

/// Per-image metrics averaged over images.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct MeanMetrics {
    /// Images averaged.
    pub images: usize,
    /// The mean over images of every metric except `n`, which is the total of pixels used;
    /// `scale` is the mean per-image scale, present only when every image has one.
    #[serde(flatten)]
    pub mean: DepthMetrics,
}

/// Metrics of `pred` against `gt` (same size), median-scaled when `settings` says so;
/// `Ok(None)` when no pixel counts.
pub fn image_metrics(pred: &ScalarMap, gt: &ScalarMap, settings: &EvalSettings) -> Result<Option<DepthMetrics>> {
    let pixels = used_pixels(pred, gt, settings)?;
    Ok(pooled_metrics(&pixels, settings, settings.median_scaling))
}

/// Both evaluations of `pred` against `gt`, whatever `settings.median_scaling` says;
/// `Ok(None)` when no pixel counts.
pub fn image_report(pred: &ScalarMap, gt: &ScalarMap, settings: &EvalSettings) -> Result<Option<Report>> {
    let pixels = used_pixels(pred, gt, settings)?;
    let raw = pooled_metrics(&pixels, settings, false);
    let median_scaled = pooled_metrics(&pixels, settings, true);
    Ok(raw.zip(median_scaled).map(|(raw, median_scaled)| Report { raw, median_scaled }))
}

/// The median over the used pixels of gt / pred; `Ok(None)` when no pixel counts. Beside
/// the median-scaled metrics' median(gt) / median(pred): where an image's depths fall in
/// two modes and its median pixel sits at the edge of one, a small shift of the share of
/// pixels between the modes moves that factor far from this one.
pub fn median_ratio(pred: &ScalarMap, gt: &ScalarMap, settings: &EvalSettings) -> Result<Option<f64>> {
    let pixels = used_pixels(pred, gt, settings)?;
    Ok(median(pixels.iter().map(|&(g, p)| g / p).collect()))
}

/// The mean of per-image metrics; `None` for no image.
pub fn mean_metrics<'a>(images: impl IntoIterator<Item = &'a DepthMetrics>) -> Option<MeanMetrics> {
    let images: Vec<&DepthMetrics> = images.into_iter().collect();
    if images.is_empty() {
        return None;
    }
    let count = images.len() as f64;
    let mean = |metric: fn(&DepthMetrics) -> f64| images.iter().map(|m| metric(m)).sum::<f64>() / count;
    let mean = DepthMetrics {
        abs_rel: mean(|m| m.abs_rel),
        sq_rel: mean(|m| m.sq_rel),
        rmse: mean(|m| m.rmse),
        rmse_log: mean(|m| m.rmse_log),
        irmse: mean(|m| m.irmse),
        silog: mean(|m| m.silog),
        a1: mean(|m| m.a1),
        a2: mean(|m| m.a2),
        a3: mean(|m| m.a3),
        irmse_devkit: mean(|m| m.irmse_devkit),
        silog_devkit: mean(|m| m.silog_devkit),
        sq_rel_devkit: mean(|m| m.sq_rel_devkit),
        n: images.iter().map(|m| m.n).sum(),
        scale: images.iter().map(|m| m.scale).sum::<Option<f64>>().map(|sum| sum / count),
    };
    Some(MeanMetrics { images: images.len(), mean })
}

/// The mean of per-image reports, each side averaged on its own; `None` for no report.
pub fn mean_report(reports: &[Report]) -> Option<Report<MeanMetrics>> {
    Some(Report {
        raw: mean_metrics(reports.iter().map(|r| &r.raw))?,
        median_scaled: mean_metrics(reports.iter().map(|r| &r.median_scaled))?,
    })
}

/// The (gt, pred) pairs of the pixels that count, row-major, prediction untouched.
fn used_pixels(pred: &ScalarMap, gt: &ScalarMap, settings: &EvalSettings) -> Result<Vec<(f64, f64)>> {
    settings.validate()?;
    for (field, map) in [("pred", pred), ("gt", gt)] {
        if map.len() != map.width * map.height {
            let message = format!("holds {} values, not {}x{}", map.len(), map.width, map.height);
            return Err(Error::invalid(field, message));
        }
    }
    if !pred.same_size(gt) {
        let message = format!("is {}x{} but the ground truth is {}x{}", pred.width, pred.height, gt.width, gt.height);
        return Err(Error::invalid("pred", message));
    }
    Ok(counted_gt(gt, settings).map(|(i, g)| (g, f64::from(pred.data[i]))).filter(|&(_, p)| p > 0.0).collect())
}

/// The ground-truth pixels that count: inside the crop, depth in (min_depth, max_depth);
/// their row-major indices and depths. A pixel is then used where the prediction is > 0.
pub(crate) fn counted_gt<'a>(gt: &'a ScalarMap, settings: &'a EvalSettings) -> impl Iterator<Item = (usize, f64)> + 'a {
    let (rows, cols) = settings.crop.window(gt.width, gt.height);
    rows.flat_map(move |r| cols.clone().map(move |c| r * gt.width + c))
        .map(|i| (i, f64::from(gt.data[i])))
        .filter(|&(_, g)| g > settings.min_depth && g < settings.max_depth)
}

/// Metrics of one image from its used pixels; `None` when there are none.
fn pooled_metrics(pixels: &[(f64, f64)], settings: &EvalSettings, median_scaling: bool) -> Option<DepthMetrics> {
    let scale = if median_scaling { Some(median_scale(pixels)?) } else { None };
    let factor = scale.unwrap_or(1.0);
    let sums = pixels.iter().fold(ErrorSums::default(), |sums, &(g, p)| {
        sums.add(g, (p * factor).clamp(settings.min_depth, settings.max_depth))
    });
    sums.metrics(scale)
}

/// median(gt) / median(pred); `None` for no pixel.
fn median_scale(pixels: &[(f64, f64)]) -> Option<f64> {
    let gt = median(pixels.iter().map(|&(g, _)| g).collect())?;
    let pred = median(pixels.iter().map(|&(_, p)| p).collect())?;
    Some(gt / pred)
}

/// The median as numpy computes it: the mean of the two middle values for an even count;
/// `None` when empty.
fn median(mut values: Vec<f64>) -> Option<f64> {
    if values.is_empty() {
        return None;
    }
    let (mid, odd) = (values.len() / 2, values.len() % 2 == 1);
    let (below, &mut upper, _) = values.select_nth_unstable_by(mid, f64::total_cmp);
    if odd {
        return Some(upper);
    }
    let lower = below.iter().copied().fold(f64::NEG_INFINITY, f64::max);
    Some((lower + upper) / 2.0)
}

/// Running sums of the per-pixel errors behind [`DepthMetrics`].
#[derive(Debug, Default)]
struct ErrorSums {
    n: usize,
    abs_rel: f64,
    sq_rel: f64,
    sq_rel_devkit: f64,
    sq: f64,
    inv_sq: f64,
    log: f64,
    log_sq: f64,
    within: [usize; 3],
}

impl ErrorSums {
    /// Adds a pixel with ground truth `gt` and the scaled, clipped prediction `pred`.
    fn add(mut self, gt: f64, pred: f64) -> Self {
        let diff = gt - pred;
        let log = pred.ln() - gt.ln();
        let ratio = (gt / pred).max(pred / gt);
        self.n += 1;
        self.abs_rel += diff.abs() / gt;
        self.sq_rel += diff * diff / gt;
        self.sq_rel_devkit += diff * diff / (gt * gt);
        self.sq += diff * diff;
        self.inv_sq += (1.0 / gt - 1.0 / pred).powi(2);
        self.log += log;
        self.log_sq += log * log;
        for (count, threshold) in self.within.iter_mut().zip(THRESHOLDS) {
            *count += usize::from(ratio < threshold);
        }
        self
    }

    fn metrics(&self, scale: Option<f64>) -> Option<DepthMetrics> {
        if self.n == 0 {
            return None;
        }
        let n = self.n as f64;
        let irmse = (self.inv_sq / n).sqrt();
        let silog = (self.log_sq / n - (self.log / n).powi(2)).max(0.0).sqrt();
        let [a1, a2, a3] = self.within.map(|count| count as f64 / n);
        Some(DepthMetrics {
            abs_rel: self.abs_rel / n,
            sq_rel: self.sq_rel / n,
            rmse: (self.sq / n).sqrt(),
            rmse_log: (self.log_sq / n).sqrt(),
            irmse,
            silog,
            a1,
            a2,
            a3,
            irmse_devkit: 1000.0 * irmse,
            silog_devkit: 100.0 * silog,
            sq_rel_devkit: self.sq_rel_devkit / n,
            n: self.n,
            scale,
        })
    }
}

#[cfg(test)]
mod tests {
    use std::collections::BTreeSet;

    use proptest::prelude::*;

    use super::*;
    use crate::grid::Grid;

    fn map(width: usize, height: usize, values: &[f32]) -> ScalarMap {
        Grid::from_vec(width, height, values.to_vec()).unwrap()
    }

    fn no_crop(max_depth: f64, median_scaling: bool) -> EvalSettings {
        EvalSettings { min_depth: MIN_DEPTH, max_depth, crop: Crop::None, median_scaling }
    }

    fn metrics(pred: &ScalarMap, gt: &ScalarMap, settings: &EvalSettings) -> DepthMetrics {
        image_metrics(pred, gt, settings).unwrap().expect("some pixel counts")
    }

    fn close(a: f64, b: f64) -> bool {
        (a - b).abs() <= 1e-12 + 1e-9 * b.abs()
    }

    /// The protocol as numpy evaluation code spells it: masks, a sorted median, one pass per metric.
    fn reference(pred: &ScalarMap, gt: &ScalarMap, s: &EvalSettings) -> Option<DepthMetrics> {
        let (rows, cols) = s.crop.window(gt.width, gt.height);
        let (mut g, mut p) = (Vec::new(), Vec::new());
        for r in 0..gt.height {
            for c in 0..gt.width {
                let (gv, pv) = (f64::from(*gt.get(r, c)), f64::from(*pred.get(r, c)));
                if rows.contains(&r) && cols.contains(&c) && gv > s.min_depth && gv < s.max_depth && pv > 0.0 {
                    g.push(gv);
                    p.push(pv);
                }
            }
        }
        if g.is_empty() {
            return None;
        }
        let sorted_median = |v: &[f64]| {
            let mut v = v.to_vec();
            v.sort_by(f64::total_cmp);
            let k = v.len();
            if k % 2 == 1 { v[k / 2] } else { (v[k / 2 - 1] + v[k / 2]) / 2.0 }
        };
        let scale = s.median_scaling.then(|| sorted_median(&g) / sorted_median(&p));
        let p: Vec<f64> = p.iter().map(|&v| (v * scale.unwrap_or(1.0)).max(s.min_depth).min(s.max_depth)).collect();
        let mean = |f: &dyn Fn(f64, f64) -> f64| g.iter().zip(&p).map(|(&a, &b)| f(a, b)).sum::<f64>() / g.len() as f64;
        let within = |t: f64| mean(&|a, b| if (a / b).max(b / a) < t { 1.0 } else { 0.0 });
        let silog = (mean(&|a, b| (b.ln() - a.ln()).powi(2)) - mean(&|a, b| b.ln() - a.ln()).powi(2)).max(0.0).sqrt();
        let irmse = mean(&|a, b| (1.0 / a - 1.0 / b).powi(2)).sqrt();
        Some(DepthMetrics {
            abs_rel: mean(&|a, b| (a - b).abs() / a),
            sq_rel: mean(&|a, b| (a - b).powi(2) / a),
            rmse: mean(&|a, b| (a - b).powi(2)).sqrt(),
            rmse_log: mean(&|a, b| (a.ln() - b.ln()).powi(2)).sqrt(),
            irmse,
            silog,
            a1: within(1.25),
            a2: within(1.25f64.powi(2)),
            a3: within(1.25f64.powi(3)),
            irmse_devkit: irmse * 1000.0,
            silog_devkit: silog * 100.0,
            sq_rel_devkit: mean(&|a, b| (a - b).powi(2) / (a * a)),
            n: g.len(),
            scale,
        })
    }

    fn assert_close(ours: &DepthMetrics, want: &DepthMetrics) {
        let fields = |m: &DepthMetrics| {
            [m.abs_rel, m.sq_rel, m.rmse, m.rmse_log, m.irmse, m.silog, m.a1, m.a2, m.a3].into_iter().chain([
                m.irmse_devkit,
                m.silog_devkit,
                m.sq_rel_devkit,
                m.scale.unwrap_or(-1.0),
            ])
        };
        assert_eq!(ours.n, want.n);
        assert_eq!(ours.scale.is_some(), want.scale.is_some());
        assert!(fields(ours).zip(fields(want)).all(|(a, b)| close(a, b)), "{ours:?}\n!=\n{want:?}");
    }

    fn depth() -> impl Strategy<Value = f32> {
        prop_oneof![1 => Just(0.0f32), 1 => Just(f32::NAN), 1 => Just(80.0f32), 1 => -5.0f32..0.0, 12 => 1e-4f32..120.0]
    }

    fn maps() -> impl Strategy<Value = (ScalarMap, ScalarMap)> {
        (1usize..12, 1usize..12).prop_flat_map(|(w, h)| {
            let grid = move |v: Vec<f32>| Grid::from_vec(w, h, v).unwrap();
            (prop::collection::vec(depth(), w * h).prop_map(grid), prop::collection::vec(depth(), w * h).prop_map(grid))
        })
    }

    proptest! {
        #[test]
        fn matches_the_reference(
            (pred, gt) in maps(),
            crop in prop_oneof![Just(Crop::None), Just(Crop::Garg), Just(Crop::Eigen)],
            median_scaling: bool,
            indoor: bool,
        ) {
            let base = if indoor { EvalSettings::indoor() } else { EvalSettings::kitti() };
            let settings = EvalSettings { crop, median_scaling, ..base };
            let ours = image_metrics(&pred, &gt, &settings).unwrap();
            match (ours, reference(&pred, &gt, &settings)) {
                (Some(ours), Some(want)) => assert_close(&ours, &want),
                (ours, want) => prop_assert_eq!(ours, want),
            }
        }
    }

    #[test]
    fn hand_computed_example() {
        let m = metrics(&map(2, 1, &[1.0, 4.0]), &map(2, 1, &[2.0, 4.0]), &no_crop(80.0, false));
        let ln2 = std::f64::consts::LN_2;
        let want = [
            (m.abs_rel, 0.25),
            (m.sq_rel, 0.25),
            (m.sq_rel_devkit, 0.125),
            (m.rmse, 0.5f64.sqrt()),
            (m.rmse_log, ln2 / 2f64.sqrt()),
            (m.silog, ln2 / 2.0),
            (m.silog_devkit, 50.0 * ln2),
            (m.irmse, 0.125f64.sqrt()),
            (m.irmse_devkit, 1000.0 * 0.125f64.sqrt()),
            (m.a1, 0.5),
        ];
        for (i, (got, want)) in want.into_iter().enumerate() {
            assert!((got - want).abs() < 1e-12, "entry {i}: {got} != {want}");
        }
        assert_eq!((m.n, m.scale), (2, None));
    }

    #[test]
    fn thresholds_are_strict_and_symmetric() {
        let m = metrics(&map(5, 1, &[1.0, 1.25, 1.5, 1.9, 0.5]), &map(5, 1, &[1.0; 5]), &no_crop(80.0, false));
        assert_eq!([m.a1, m.a2, m.a3], [0.2, 0.6, 0.8]);
    }

    #[test]
    fn pixels_need_gt_inside_the_range_and_a_positive_prediction() {
        let gt = map(8, 1, &[0.0005, 80.0, f32::NAN, 5.0, 5.0, 5.0, 5.0, 79.5]);
        let pred = map(8, 1, &[5.0, 5.0, 5.0, 0.0, -1.0, f32::NAN, 5.0, 5.0]);
        assert_eq!(metrics(&pred, &gt, &no_crop(80.0, false)).n, 2);
        assert_eq!(metrics(&pred, &gt, &no_crop(10.0, false)).n, 1);
    }

    #[test]
    fn prediction_is_clipped_to_the_depth_range() {
        let m = metrics(&map(2, 1, &[100.0, 1e-6]), &map(2, 1, &[40.0, 1.0]), &no_crop(80.0, false));
        assert!((m.abs_rel - (1.0 + 0.999) / 2.0).abs() < 1e-12);
    }

    #[test]
    fn clipping_follows_median_scaling() {
        let m = metrics(&map(3, 1, &[1.0, 1.0, 100.0]), &map(3, 1, &[50.0, 60.0, 70.0]), &no_crop(80.0, true));
        assert_eq!(m.scale, Some(60.0));
        assert!((m.abs_rel - (10.0 / 50.0 + 10.0 / 70.0) / 3.0).abs() < 1e-12);
    }

    #[test]
    fn median_of_an_even_count_is_the_mean_of_the_middle_two() {
        assert_eq!(median(vec![]), None);
        assert_eq!(median(vec![3.0, 1.0, 2.0]), Some(2.0));
        assert_eq!(median(vec![4.0, 1.0, 10.0, 2.0]), Some(3.0));
        let m = metrics(&map(2, 2, &[1.0; 4]), &map(2, 2, &[1.0, 2.0, 3.0, 10.0]), &no_crop(80.0, true));
        assert_eq!(m.scale, Some(2.5));
    }

    #[test]
    fn median_ratio_follows_the_typical_pixel_where_the_ratio_of_medians_does_not() {
        // Two modes, 1 and 3 m; the one pixel between them is predicted in the far mode.
        let (gt, pred) = (map(5, 1, &[1.0, 1.0, 2.0, 3.0, 3.0]), map(5, 1, &[1.0, 1.0, 3.0, 3.0, 3.0]));
        let settings = no_crop(80.0, true);
        assert_eq!(metrics(&pred, &gt, &settings).scale, Some(2.0 / 3.0));
        assert_eq!(median_ratio(&pred, &gt, &settings).unwrap(), Some(1.0));
        assert_eq!(median_ratio(&map(2, 1, &[2.0, 0.0]), &map(2, 1, &[1.0, 5.0]), &settings).unwrap(), Some(0.5));
        assert_eq!(median_ratio(&map(1, 1, &[0.0]), &map(1, 1, &[1.0]), &settings).unwrap(), None);
    }

    #[test]
    fn crop_windows_on_kitti_size() {
        assert_eq!(Crop::None.window(1242, 375), (0..375, 0..1242));
        assert_eq!(Crop::Garg.window(1242, 375), (153..371, 44..1197));
        assert_eq!(Crop::Eigen.window(1242, 375), (124..342, 44..1197));
    }

    #[test]
    fn crop_boundaries() {
        // Garg on 28 x 10 keeps rows 4..9 and columns 1..26.
        let settings = EvalSettings { crop: Crop::Garg, ..no_crop(80.0, false) };
        let gt = Grid::filled(28, 10, 1.0f32);
        let mut pred = gt.clone();
        for r in 0..10 {
            for c in 0..28 {
                if [3, 9].contains(&r) || [0, 26].contains(&c) {
                    pred.data[r * 28 + c] = 2.0;
                }
            }
        }
        let m = metrics(&pred, &gt, &settings);
        assert_eq!((m.n, m.abs_rel), (5 * 25, 0.0));
        pred.data[4 * 28 + 1] = 2.0;
        pred.data[8 * 28 + 25] = 2.0;
        assert_eq!(metrics(&pred, &gt, &settings).abs_rel, 2.0 / 125.0);
    }

    #[test]
    fn no_pixel_gives_none() {
        let zeros = Grid::filled(4, 3, 0.0f32);
        let ones = Grid::filled(4, 3, 1.0f32);
        assert_eq!(image_metrics(&ones, &zeros, &no_crop(80.0, true)).unwrap(), None);
        assert_eq!(image_report(&zeros, &ones, &no_crop(80.0, false)).unwrap(), None);
        let tiny = map(1, 1, &[1.0]);
        assert_eq!(image_metrics(&tiny, &tiny, &EvalSettings::kitti()).unwrap(), None);
    }

    #[test]
    fn bad_input_is_named() {
        let field = |r: Result<Option<DepthMetrics>>| match r {
            Err(Error::InvalidInput { field, .. }) => field,
            other => panic!("expected invalid input, got {other:?}"),
        };
        let (wide, tall) = (Grid::filled(2, 1, 1.0f32), Grid::filled(1, 2, 1.0f32));
        assert_eq!(field(image_metrics(&wide, &tall, &EvalSettings::kitti())), "pred");
        let broken = Grid { width: 2, height: 2, data: vec![1.0f32] };
        assert_eq!(field(image_metrics(&wide, &broken, &EvalSettings::kitti())), "gt");
        let zero_min = EvalSettings { min_depth: 0.0, ..EvalSettings::kitti() };
        assert_eq!(field(image_metrics(&wide, &wide, &zero_min)), "min_depth");
        let inverted = EvalSettings { max_depth: 1e-4, ..EvalSettings::kitti() };
        assert_eq!(field(image_metrics(&wide, &wide, &inverted)), "max_depth");
    }

    #[test]
    fn report_means_average_images_and_sum_pixels() {
        let gt = map(2, 1, &[2.0, 4.0]);
        let first = image_report(&map(2, 1, &[1.0, 4.0]), &gt, &no_crop(80.0, false)).unwrap().unwrap();
        let second = image_report(&map(1, 2, &[4.0, 8.0]), &map(1, 2, &[4.0, 8.0]), &no_crop(80.0, false));
        let second = second.unwrap().unwrap();
        assert_eq!(
            (first.raw.scale, first.median_scaled.scale, second.median_scaled.scale),
            (None, Some(1.2), Some(1.0))
        );
        let mean = mean_report(&[first, second]).unwrap();
        assert_eq!((mean.raw.images, mean.raw.mean.n), (2, 4));
        assert_eq!(mean.raw.mean.abs_rel, 0.125);
        assert_eq!(mean.raw.mean.scale, None);
        assert_eq!(mean.median_scaled.mean.scale, Some((1.2 + 1.0) / 2.0));
        assert_eq!(mean_report(&[]), None);
    }

    #[test]
    fn serialized_keys() {
        let report = image_report(&map(2, 1, &[1.0, 4.0]), &map(2, 1, &[2.0, 4.0]), &no_crop(80.0, false));
        let value = serde_json::to_value(mean_report(&[report.unwrap().unwrap()]).unwrap()).unwrap();
        let keys = |v: &serde_json::Value| v.as_object().unwrap().keys().cloned().collect::<BTreeSet<_>>();
        let metrics =
            "abs_rel sq_rel rmse rmse_log irmse silog a1 a2 a3 irmse_devkit silog_devkit sq_rel_devkit n images";
        let mut want: BTreeSet<String> = metrics.split(' ').map(String::from).collect();
        assert_eq!(keys(&value["raw"]), want);
        want.insert("scale".into());
        assert_eq!(keys(&value["median_scaled"]), want);
    }
}
