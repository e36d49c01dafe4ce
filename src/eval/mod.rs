//! Depth evaluation: metrics, dataset readers and reports.
pub mod metrics;
pub mod datasets;
