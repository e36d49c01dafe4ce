//! Test support for the service tests (`tests/api_*.rs`): an in-process server on port 0,
//! small synthetic windows as REST JSON and protobuf, and clients.
#![allow(dead_code)]

use std::time::{Duration, Instant};

use base64::Engine as _;
use base64::engine::general_purpose::STANDARD as BASE64;
use flowdepth::api::config::FlowBackend;
use flowdepth::api::pb;
use flowdepth::api::server::{Server, ServerConfig};
use flowdepth::api::service::Engine;
use flowdepth::api::Limits;
use flowdepth::camera::pose_to_rows;
use flowdepth::flow::FlowEstimator;
use flowdepth::flow::builtin::{BuiltinFlow, Preset};
use flowdepth::fusion::Fusions;
use flowdepth::io::image::encode_png_rgb;
use flowdepth::pipeline::Frame;
use flowdepth::select::ScenePreset;
use rand::SeedableRng;
use serde_json::{Value, json};

pub const TOKEN: &str = "s3cret";

/// Limits small enough that the limit cases are cheap to hit.
pub fn test_limits() -> Limits {
    Limits {
        max_request_bytes: 2 << 20,
        max_frames: 6,
        max_pixels: 128 * 96,
        max_targets: 4,
        workers: 2,
        queue: 8,
        deadline: Duration::from_secs(60),
        track_window_frames: 8,
        track_window_bytes: 64 << 20,
        max_track_streams: 16,
    }
}

pub struct TestServer {
    pub server: Option<Server>,
    pub rest: String,
    pub grpc: String,
    pub http: reqwest::Client,
    pub token: Option<String>,
}

/// One port on 127.0.0.1, `token` if any, a 10 s drain and the default 30 s header timeout.
pub fn test_config(token: Option<&str>) -> ServerConfig {
    ServerConfig {
        listen: "127.0.0.1:0".parse().unwrap(),
        grpc_listen: None,
        auth_token: token.map(String::from),
        drain_timeout: Duration::from_secs(10),
        header_timeout: Duration::from_secs(30),
    }
}

/// Starts a server with `flow` (default: the built-in `fast` flow) and classical fusion;
/// waits until it is ready unless `wait` is false.
pub async fn start_with(flow: Option<Box<dyn FlowEstimator>>, limits: Limits, token: Option<&str>, wait: bool) -> TestServer {
    start_configured(flow, limits, test_config(token), wait).await
}

/// [`start_with`] with its own server configuration.
pub async fn start_configured(flow: Option<Box<dyn FlowEstimator>>, limits: Limits, config: ServerConfig, wait: bool) -> TestServer {
    let flow = flow.unwrap_or_else(|| Box::new(BuiltinFlow::new(Preset::Fast)));
    let engine = Engine::new(flow, FlowBackend::Builtin, Preset::Fast, Fusions::new(None), limits, vec![]);
    let token = config.auth_token.clone();
    let server = Server::start(engine, config).await.expect("server starts");
    let rest = format!("http://{}", server.rest_addr);
    let grpc = format!("http://{}", server.grpc_addr);
    let t = TestServer { server: Some(server), rest, grpc, http: reqwest::Client::new(), token };
    if wait {
        t.wait_ready().await;
    }
    t
}

pub async fn start() -> TestServer {
    start_with(None, test_limits(), None, true).await
}

impl TestServer {
    pub async fn wait_ready(&self) {
        let started = Instant::now();
        loop {
            if let Ok(r) = self.http.get(format!("{}/readyz", self.rest)).send().await
                && r.status() == 200
            {
                return;
            }
            assert!(started.elapsed() < Duration::from_secs(120), "server not ready in 120 s");
            tokio::time::sleep(Duration::from_millis(20)).await;
        }
    }

    pub fn post(&self, path: &str) -> reqwest::RequestBuilder {
        let r = self.http.post(format!("{}{path}", self.rest));
        match &self.token {
            Some(t) => r.bearer_auth(t),
            None => r,
        }
    }

    pub async fn post_json(&self, body: &Value) -> reqwest::Response {
        self.post("/v1/estimate").json(body).send().await.expect("request sent")
    }

    pub async fn grpc(&self) -> pb::depth_service_client::DepthServiceClient<tonic::transport::Channel> {
        let channel = tonic::transport::Endpoint::from_shared(self.grpc.clone()).unwrap().connect().await.expect("gRPC connects");
        pb::depth_service_client::DepthServiceClient::new(channel).max_decoding_message_size(usize::MAX).max_encoding_message_size(usize::MAX)
    }

    /// A gRPC request with the bearer token (when the server wants one).
    pub fn request<T>(&self, message: T) -> tonic::Request<T> {
        let mut r = tonic::Request::new(message);
        if let Some(t) = &self.token {
            r.metadata_mut().insert("authorization", format!("Bearer {t}").parse().unwrap());
        }
        r
    }

    pub async fn stop(mut self) {
        if let Some(s) = self.server.take() {
            s.shutdown().await;
        }
    }
}

/// A synthetic indoor window: `n` frames of `w` x `h`, every second one has a source.
pub fn frames(w: usize, h: usize, n: usize, seed: u64) -> Vec<Frame> {
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
    flowdepth::eval::fusion_data::synthetic_sequence(&mut rng, ScenePreset::Indoor, w, h, n).0
}

pub fn png(f: &Frame) -> Vec<u8> {
    encode_png_rgb(&f.image).unwrap()
}

pub fn frame_json(f: &Frame) -> Value {
    let k = f.intrinsics;
    json!({
        "name": f.name,
        "image": {"data": BASE64.encode(png(f))},
        "intrinsics": {"fx": k.fx, "fy": k.fy, "cx": k.cx, "cy": k.cy},
        "c2w": pose_to_rows(&f.c2w),
    })
}

/// A REST request for `frames` with indoor selection and classical fusion.
pub fn request_json(frames: &[Frame]) -> Value {
    json!({
        "frames": frames.iter().map(frame_json).collect::<Vec<_>>(),
        "options": {"scene": "indoor", "fusion": "classical"},
    })
}

pub fn frame_pb(f: &Frame) -> pb::Frame {
    let k = f.intrinsics;
    pb::Frame {
        name: f.name.clone(),
        image: Some(pb::Image { kind: Some(pb::image::Kind::Encoded(png(f).into())) }),
        intrinsics: Some(pb::Intrinsics { fx: k.fx, fy: k.fy, cx: k.cx, cy: k.cy }),
        pose: Some(pb::Pose { matrix: pose_to_rows(&f.c2w).iter().flatten().copied().collect(), convention: pb::PoseConvention::CameraToWorld as i32 }),
    }
}

pub fn options_pb() -> pb::Options {
    pb::Options { scene: pb::ScenePreset::Indoor as i32, fusion: pb::FusionMode::Classical as i32, ..Default::default() }
}

pub fn request_pb(frames: &[Frame]) -> pb::EstimateRequest {
    pb::EstimateRequest { frames: frames.iter().map(frame_pb).collect(), options: Some(options_pb()), ..Default::default() }
}

/// float32 little-endian bytes as floats.
pub fn f32s(bytes: &[u8]) -> Vec<f32> {
    bytes.chunks_exact(4).map(|b| f32::from_le_bytes(b.try_into().unwrap())).collect()
}

/// Floats as base64 of their float32 little-endian bytes (a REST FLOAT32 map's `data`).
pub fn f32_b64(v: &[f32]) -> String {
    BASE64.encode(v.iter().flat_map(|x| x.to_le_bytes()).collect::<Vec<u8>>())
}

pub fn b64(s: &Value) -> Vec<u8> {
    BASE64.decode(s.as_str().expect("a base64 string")).expect("valid base64")
}

/// The bit patterns of floats, for exact comparisons (NaN-safe).
pub fn bits(v: &[f32]) -> Vec<u32> {
    v.iter().map(|x| x.to_bits()).collect()
}

/// Waits (up to 30 s) until the server's `/metrics` has the line `line`.
pub async fn metric_line(server: &TestServer, line: &str) {
    let started = Instant::now();
    loop {
        let metrics = server.http.get(format!("{}/metrics", server.rest)).send().await.unwrap().text().await.unwrap();
        if metrics.lines().any(|l| l == line) {
            return;
        }
        assert!(started.elapsed() < Duration::from_secs(30), "no line {line:?} in 30 s:\n{metrics}");
        tokio::time::sleep(Duration::from_millis(10)).await;
    }
}
