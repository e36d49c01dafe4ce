//! Depth evaluation: metrics, dataset readers, batch evaluation (`flowdepth eval`, with
//! sharding and `eval merge`) and its reports.
pub mod cli;
pub mod datasets;
pub mod fusion_data;
pub mod merge;
pub mod metrics;
pub mod plots;
pub mod progress;
pub mod report;
pub mod rows;
pub mod run;
