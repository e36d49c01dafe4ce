//! Prometheus metrics, served at `GET /metrics`:
//!
//! - `flowdepth_requests_total{route, status}`: REST routes by HTTP status, gRPC methods
//!   (route `/flowdepth.v1.DepthService/Estimate`, ...) by gRPC code name;
//! - `flowdepth_request_duration_seconds{route}`;
//! - `flowdepth_stage_seconds{stage}`: queue, decode, flow, refine, proposal, fusion, encode;
//! - `flowdepth_queue_depth`, `flowdepth_in_flight`, `flowdepth_ready`,
//!   `flowdepth_panics_total`, `flowdepth_abandoned_total`,
//!   `flowdepth_track_frames_total{outcome}`.

use std::time::Duration;

use prometheus::{Encoder, HistogramOpts, HistogramVec, IntCounter, IntCounterVec, IntGauge, Opts, Registry, TextEncoder};

use super::convert::ServiceTimings;

pub struct Metrics {
    registry: Registry,
    pub requests: IntCounterVec,
    pub duration: HistogramVec,
    pub stages: HistogramVec,
    pub queue_depth: IntGauge,
    pub in_flight: IntGauge,
    pub ready: IntGauge,
    pub panics: IntCounter,
    pub abandoned: IntCounter,
    pub track_frames: IntCounterVec,
}

const BUCKETS: [f64; 16] = [0.0005, 0.001, 0.0025, 0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1.0, 2.5, 5.0, 10.0, 30.0, 60.0];

impl Metrics {
    pub fn new() -> Metrics {
        let registry = Registry::new();
        let requests = IntCounterVec::new(Opts::new("flowdepth_requests_total", "Requests by route and status"), &["route", "status"]).expect("valid metric");
        let duration = HistogramVec::new(
            HistogramOpts::new("flowdepth_request_duration_seconds", "Request latency by route").buckets(BUCKETS.to_vec()),
            &["route"],
        )
        .expect("valid metric");
        let stages = HistogramVec::new(
            HistogramOpts::new("flowdepth_stage_seconds", "Time per stage: queue, decode, flow, refine, proposal, fusion, encode").buckets(BUCKETS.to_vec()),
            &["stage"],
        )
        .expect("valid metric");
        let queue_depth = IntGauge::new("flowdepth_queue_depth", "Requests waiting for a worker").expect("valid metric");
        let in_flight = IntGauge::new("flowdepth_in_flight", "API requests being served").expect("valid metric");
        let ready = IntGauge::new("flowdepth_ready", "1 once warm-up is done, 0 while warming up or draining").expect("valid metric");
        let panics = IntCounter::new("flowdepth_panics_total", "Requests that panicked (answered INTERNAL)").expect("valid metric");
        let abandoned = IntCounter::new(
            "flowdepth_abandoned_total",
            "Requests that nobody waited for any more (the client went away, or its deadline passed) before their computation ended: it stopped there",
        )
        .expect("valid metric");
        let track_frames = IntCounterVec::new(Opts::new("flowdepth_track_frames_total", "Track frames by outcome"), &["outcome"]).expect("valid metric");
        for c in [
            Box::new(requests.clone()) as Box<dyn prometheus::core::Collector>,
            Box::new(duration.clone()),
            Box::new(stages.clone()),
            Box::new(queue_depth.clone()),
            Box::new(in_flight.clone()),
            Box::new(ready.clone()),
            Box::new(panics.clone()),
            Box::new(abandoned.clone()),
            Box::new(track_frames.clone()),
        ] {
            registry.register(c).expect("unique metric");
        }
        for stage in ["queue", "decode", "flow", "refine", "proposal", "fusion", "encode"] {
            stages.with_label_values(&[stage]);
        }
        Metrics { registry, requests, duration, stages, queue_depth, in_flight, ready, panics, abandoned, track_frames }
    }

    pub fn observe_stage(&self, stage: &str, d: Duration) {
        self.stages.with_label_values(&[stage]).observe(d.as_secs_f64());
    }

    pub fn observe_stage_ms(&self, stage: &str, ms: f64) {
        self.stages.with_label_values(&[stage]).observe(ms / 1e3);
    }

    /// The core's stages (flow, refine, proposal, fusion) of a request or of a Track frame.
    pub fn observe_core(&self, t: &ServiceTimings) {
        for (stage, ms) in [("flow", t.flow_ms), ("refine", t.refine_ms), ("proposal", t.proposal_ms), ("fusion", t.fusion_ms)] {
            self.observe_stage_ms(stage, ms);
        }
    }

    pub fn observe_request(&self, route: &str, status: &str, d: Duration) {
        self.requests.with_label_values(&[route, status]).inc();
        self.duration.with_label_values(&[route]).observe(d.as_secs_f64());
    }

    /// The text exposition format.
    pub fn render(&self) -> String {
        let mut out = Vec::new();
        let _ = TextEncoder::new().encode(&self.registry.gather(), &mut out);
        String::from_utf8(out).unwrap_or_default()
    }
}

impl Default for Metrics {
    fn default() -> Self {
        Metrics::new()
    }
}
