//! flowdepth: dense metric depth for video frames by fusing flow-to-depth proposals
//! (Xie, Lei, Li, Li, Chen, "Video Depth Estimation by Fusing Flow-to-Depth Proposals",
//! IROS 2020).
//!
//! The core knows nothing of transports: front ends (CLI, REST, gRPC) build a
//! [`pipeline`] request and map [`error::Error`] to their own codes.

// `!(x > 0.0)` is how this crate rejects NaN along with the out-of-range values.
#![allow(clippy::neg_cmp_op_on_partial_ord)]

pub mod api;
pub mod bench;
pub mod camera;
pub mod error;
pub mod eval;
pub mod flow;
pub mod fusion;
pub mod grid;
pub mod io;
pub mod manifest;
pub mod onnx_runtime;
pub mod outputs;
pub mod pipeline;
pub mod proposal;
pub mod refine;
pub mod scale;
pub mod select;
pub mod simd;
pub mod synthetic;
pub mod trajectory;

pub use error::{Error, Result};
