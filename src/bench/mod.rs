//! Benchmarks that compare flowdepth's components with outside baselines on the real
//! data in `shared/data`.

pub mod flow;
pub mod depth;
pub mod fusion;
pub mod geometry;
pub mod load;
pub mod pipeline;
pub mod refine;

/// Median of a non-empty list of timings (mean of the two middle values for an even count).
pub fn median(values: &[f64]) -> f64 {
    let mut v = values.to_vec();
    v.sort_by(f64::total_cmp);
    let n = v.len();
    if n == 0 {
        return f64::NAN;
    }
    if n % 2 == 1 { v[n / 2] } else { 0.5 * (v[n / 2 - 1] + v[n / 2]) }
}

/// The medians of the first and of the second members of a list of pairs.
pub fn medians(values: &[(f64, f64)]) -> (f64, f64) {
    (median(&values.iter().map(|v| v.0).collect::<Vec<_>>()), median(&values.iter().map(|v| v.1).collect::<Vec<_>>()))
}
