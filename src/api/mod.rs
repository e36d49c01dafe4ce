//! The service: REST ([`rest`], axum) and gRPC ([`grpc`], tonic) front ends over one
//! inference handle ([`service::Inference`]) that runs the core [`crate::pipeline`] on
//! dedicated worker threads fed by a bounded queue.
//!
//! ```text
//!   REST (axum) ─┐                    ┌─ worker thread ─┐
//!                ├─ service::Inference ─ bounded queue ─┤   decode → pipeline::estimate → encode
//!   gRPC (tonic) ┘  (limits, deadline)  └─ worker thread ─┘   (catch_unwind per request)
//! ```
//!
//! Both front ends turn their wire format into the same transport-neutral
//! [`convert::EstimateInput`], which [`convert`] validates and decodes with the same field
//! names (`frames[3].pose`, ...); every failure is one [`crate::Error`], mapped once to an
//! HTTP status and a gRPC code in [`error`].

pub mod config;
pub mod convert;
pub mod error;
pub mod grpc;
pub mod metrics;
pub mod rest;
pub mod server;
pub mod service;
pub mod track;

use std::net::SocketAddr;
use std::time::Duration;

use clap::{Args, ValueEnum};

pub use server::{Server, serve};

use self::config::{FlowArgs, FusionArgs, at_least};

/// The generated protobuf types and tonic service of `proto/flowdepth/v1/flowdepth.proto`.
pub mod pb {
    #![allow(clippy::all, missing_docs)]
    tonic::include_proto!("flowdepth.v1");

    /// The encoded file descriptor set of the proto (served by gRPC reflection).
    pub const FILE_DESCRIPTOR_SET: &[u8] = include_bytes!(concat!(env!("OUT_DIR"), "/flowdepth_descriptor.bin"));
}

/// `flowdepth serve`: every flag is also an environment variable.
#[derive(Args, Debug, Clone)]
pub struct ServeArgs {
    /// Address of the REST API, and of gRPC too unless --grpc-listen splits them (port 0:
    /// any free port; the bound addresses are logged as `listening`).
    #[arg(long, env = "FLOWDEPTH_LISTEN", default_value = "0.0.0.0:8080")]
    pub listen: SocketAddr,
    /// Serve gRPC on this address instead of on --listen.
    #[arg(long, env = "FLOWDEPTH_GRPC_LISTEN")]
    pub grpc_listen: Option<SocketAddr>,
    /// Inference worker threads: requests computed at once.
    #[arg(long, env = "FLOWDEPTH_WORKERS", value_parser = at_least(1usize), default_value_t = 2)]
    pub workers: usize,
    /// Requests waiting for a worker; beyond, HTTP 429 / RESOURCE_EXHAUSTED with Retry-After.
    #[arg(long, env = "FLOWDEPTH_QUEUE", default_value_t = 8)]
    pub queue: usize,
    /// Per-request deadline in milliseconds (504 / DEADLINE_EXCEEDED); a shorter gRPC
    /// client deadline (grpc-timeout) wins. Also the longest a REST body may take to
    /// arrive and a Track stream may send nothing.
    #[arg(long, env = "FLOWDEPTH_DEADLINE_MS", value_parser = at_least(1u64), default_value_t = 60_000)]
    pub deadline_ms: u64,
    /// Largest request: REST body and gRPC message, bytes.
    #[arg(long, env = "FLOWDEPTH_MAX_REQUEST_BYTES", value_parser = at_least(1usize), default_value_t = 64 << 20)]
    pub max_request_bytes: usize,
    /// Most frames in one window (at least 2: a target and a source).
    #[arg(long, env = "FLOWDEPTH_MAX_FRAMES", value_parser = at_least(2usize), default_value_t = 16)]
    pub max_frames: usize,
    /// Most pixels (width x height) of one frame.
    #[arg(long, env = "FLOWDEPTH_MAX_PIXELS", value_parser = at_least(1usize), default_value_t = 1 << 22)]
    pub max_pixels: usize,
    /// Most targets in one request.
    #[arg(long, env = "FLOWDEPTH_MAX_TARGETS", value_parser = at_least(1usize), default_value_t = 16)]
    pub max_targets: usize,
    /// Track: most frames held in a stream's sliding window (at least 2).
    #[arg(long, env = "FLOWDEPTH_TRACK_WINDOW_FRAMES", value_parser = at_least(2usize), default_value_t = 8)]
    pub track_window_frames: usize,
    /// Track: most decoded image bytes (width x height x 3 per frame) held per stream.
    #[arg(long, env = "FLOWDEPTH_TRACK_WINDOW_BYTES", value_parser = at_least(1usize), default_value_t = 64 << 20)]
    pub track_window_bytes: usize,
    /// Track: most streams open at once (each holds up to --track-window-bytes); a stream
    /// beyond is refused with RESOURCE_EXHAUSTED.
    #[arg(long, env = "FLOWDEPTH_MAX_TRACK_STREAMS", value_parser = at_least(1usize), default_value_t = 16)]
    pub max_track_streams: usize,
    /// Require `Authorization: Bearer TOKEN` (gRPC metadata `authorization`) on the API;
    /// health, readiness, metrics and docs stay open.
    #[arg(long, env = "FLOWDEPTH_AUTH_TOKEN", hide_env_values = true)]
    pub auth_token: Option<String>,
    /// Log format on stderr.
    #[arg(long, env = "FLOWDEPTH_LOG_FORMAT", default_value = "text")]
    pub log_format: LogFormat,
    /// How long a connection may take to send a request's headers, milliseconds (then it
    /// is closed).
    #[arg(long, env = "FLOWDEPTH_HEADER_TIMEOUT_MS", value_parser = at_least(1u64), default_value_t = 30_000)]
    pub header_timeout_ms: u64,
    /// After SIGTERM/SIGINT: how long in-flight requests may take to finish, seconds.
    #[arg(long, env = "FLOWDEPTH_DRAIN_TIMEOUT_S", default_value_t = 30)]
    pub drain_timeout_s: u64,
    #[command(flatten)]
    pub flow: FlowArgs,
    #[command(flatten)]
    pub fusion: FusionArgs,
}

#[derive(Clone, Copy, Debug, PartialEq, Eq, ValueEnum)]
pub enum LogFormat {
    Text,
    Json,
}

/// What the service enforces (from [`ServeArgs`]).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Limits {
    pub max_request_bytes: usize,
    pub max_frames: usize,
    pub max_pixels: usize,
    pub max_targets: usize,
    pub workers: usize,
    pub queue: usize,
    pub deadline: Duration,
    pub track_window_frames: usize,
    pub track_window_bytes: usize,
    pub max_track_streams: usize,
}

/// A list of a request that is counted before the request is decoded.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum List {
    Frames,
    Targets,
    Proposals,
    Flows,
    /// The parts of a multipart REST body.
    Parts,
}

impl Limits {
    /// The most entries a valid request has in `list`: `max_frames` frames, `max_targets`
    /// targets, `SLOTS` external proposals per frame, one client flow per ordered pair of
    /// frames, and as multipart parts the request and one part for each of those that
    /// can refer to one (an image, a proposal's depth and confidence, a flow). An entry
    /// takes a few bytes on the wire or in JSON (`{"image":{}},`, `0,`) and some hundred
    /// decoded, so a request within the byte limit could decode to gigabytes: the front
    /// ends count these lists before decoding a request.
    pub fn list_cap(&self, list: List) -> usize {
        let n = self.max_frames;
        match list {
            List::Frames => n,
            List::Targets => self.max_targets,
            List::Proposals => n.saturating_mul(crate::fusion::SLOTS),
            List::Flows => n.saturating_mul(n - 1),
            List::Parts => self.list_cap(List::Proposals).saturating_mul(2).saturating_add(self.list_cap(List::Frames)).saturating_add(self.list_cap(List::Flows)).saturating_add(1),
        }
    }

    /// The error for a request with more than [`Limits::list_cap`] entries in `list`.
    pub fn too_many(&self, list: List) -> crate::Error {
        let frames = |why: &str| format!("{why} of a window of at most {} frames, --max-frames", self.max_frames);
        let (field, noun, why) = match list {
            List::Frames => ("frames", "frames", format!("a window holds at most {} frames, --max-frames", self.max_frames)),
            List::Targets => ("targets", "targets", "--max-targets".to_string()),
            List::Proposals => ("proposals", "proposals", frames(&format!("at most {} per frame", crate::fusion::SLOTS))),
            List::Flows => ("flows", "flows", frames("one per ordered pair")),
            List::Parts => ("body", "multipart parts", frames("the request and one for each image, proposal depth and confidence, and flow")),
        };
        crate::Error::too_large(field, format!("more than {} {noun} in the request ({why}; counted before it is decoded)", self.list_cap(list)))
    }
}

impl ServeArgs {
    pub fn limits(&self) -> Limits {
        Limits {
            max_request_bytes: self.max_request_bytes,
            max_frames: self.max_frames,
            max_pixels: self.max_pixels,
            max_targets: self.max_targets,
            workers: self.workers,
            queue: self.queue,
            deadline: Duration::from_millis(self.deadline_ms),
            track_window_frames: self.track_window_frames,
            track_window_bytes: self.track_window_bytes,
            max_track_streams: self.max_track_streams,
        }
    }
}
