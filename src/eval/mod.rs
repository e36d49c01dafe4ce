//! Depth evaluation: metrics, dataset readers and reports.
pub mod metrics;
pub mod datasets;
pub mod fusion_data;
