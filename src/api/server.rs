//! Binding, warm-up, readiness, auth and graceful shutdown: what `flowdepth serve` runs,
//! and what tests start in-process with [`Server::start`].

use std::net::SocketAddr;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

use hyper_util::rt::{TokioExecutor, TokioIo, TokioTimer};
use hyper_util::server::conn::auto;
use hyper_util::server::graceful::GracefulShutdown;
use hyper_util::service::TowerToHyperService;
use tokio::net::TcpListener;
use tokio::sync::{Semaphore, watch};
use tonic_health::ServingStatus;
use tonic_health::server::HealthReporter;

use super::config::{FlowBackend, enum_name};
use super::metrics::Metrics;
use super::rest::InfoJson;
use super::service::{Engine, Inference, Place};
use super::{LogFormat, ServeArgs, grpc, pb, rest};
use crate::error::{Error, Result};

/// The Retry-After of a Track stream refused for `--max-track-streams` (how long the
/// open ones last is up to their clients).
const TRACK_STREAM_RETRY_S: u64 = 5;

/// What every handler shares.
pub struct AppState {
    pub inference: Arc<Inference>,
    pub metrics: Arc<Metrics>,
    ready: AtomicBool,
    draining: AtomicBool,
    auth_token: Option<String>,
    health: HealthReporter,
    /// One permit per Track stream that may be open at once (`--max-track-streams`).
    track_streams: Arc<Semaphore>,
}

/// Decrements the in-flight gauge when dropped.
pub struct InFlight(Arc<Metrics>);

impl Drop for InFlight {
    fn drop(&mut self) {
        self.0.in_flight.dec();
    }
}

impl AppState {
    pub fn is_ready(&self) -> bool {
        self.ready.load(Ordering::SeqCst) && !self.draining.load(Ordering::SeqCst)
    }

    pub fn is_draining(&self) -> bool {
        self.draining.load(Ordering::SeqCst)
    }

    pub fn in_flight(&self) -> InFlight {
        self.metrics.in_flight.inc();
        InFlight(self.metrics.clone())
    }

    /// A place for one more Track stream, held until it is dropped; an error when
    /// `--max-track-streams` are open.
    pub fn open_track_stream(&self) -> Result<Place> {
        self.track_streams.clone().try_acquire_owned().map_err(|_| Error::Overloaded {
            message: format!("all {} Track stream places are taken (--max-track-streams)", self.inference.limits().max_track_streams),
            retry_after_s: TRACK_STREAM_RETRY_S,
        })
    }

    pub fn auth_required(&self) -> bool {
        self.auth_token.is_some()
    }

    /// Checks an `Authorization` value against the bearer token, when one is set.
    pub fn authorize(&self, authorization: Option<&str>) -> Result<()> {
        let Some(token) = &self.auth_token else { return Ok(()) };
        let Some(value) = authorization else {
            return Err(Error::Unauthenticated("missing bearer token: send the header 'Authorization: Bearer <token>'".into()));
        };
        let given = value.strip_prefix("Bearer ").or_else(|| value.strip_prefix("bearer ")).unwrap_or("");
        if given.is_empty() {
            return Err(Error::Unauthenticated("the Authorization header is not of the form 'Bearer <token>'".into()));
        }
        if !constant_time_eq(given.as_bytes(), token.as_bytes()) {
            return Err(Error::Unauthenticated("wrong bearer token".into()));
        }
        Ok(())
    }

    /// Readiness (warmed up, not draining), then [`AppState::authorize`].
    pub fn admit(&self, authorization: Option<&str>) -> Result<()> {
        if self.draining.load(Ordering::SeqCst) {
            return Err(Error::Unavailable("the server is shutting down".into()));
        }
        if !self.ready.load(Ordering::SeqCst) {
            return Err(Error::Unavailable("the server is warming up; retry when /readyz answers 200".into()));
        }
        self.authorize(authorization)
    }

    /// Version, backends, models, limits.
    pub fn info(&self) -> InfoJson {
        let engine = self.inference.engine();
        let limits = engine.limits;
        let mut flow_backends = vec!["builtin".to_string()];
        if engine.default_backend == FlowBackend::Onnx {
            flow_backends.push("onnx".into());
        }
        let mut fusion_modes = vec!["none".to_string(), "classical".into()];
        if engine.fusions.network().is_some() {
            fusion_modes.push("onnx".into());
        }
        InfoJson {
            version: env!("CARGO_PKG_VERSION").into(),
            flow_backends,
            default_flow_backend: engine.default_backend.name().into(),
            default_flow_preset: engine.default_preset.name().into(),
            fusion_modes,
            default_fusion: enum_name(&engine.default_fusion()),
            models: engine.models.clone(),
            limits: rest::LimitsJson {
                max_request_bytes: limits.max_request_bytes as u64,
                max_frames: limits.max_frames as u32,
                max_pixels_per_frame: limits.max_pixels as u64,
                max_targets: limits.max_targets as u32,
                workers: limits.workers as u32,
                queue_capacity: limits.queue as u32,
                deadline_ms: limits.deadline.as_millis() as u64,
                track_window_frames: limits.track_window_frames as u32,
                track_window_bytes: limits.track_window_bytes as u64,
                max_track_streams: limits.max_track_streams as u32,
            },
            auth_required: self.auth_required(),
        }
    }
}

fn constant_time_eq(a: &[u8], b: &[u8]) -> bool {
    if a.len() != b.len() {
        return false;
    }
    a.iter().zip(b).fold(0u8, |acc, (x, y)| acc | (x ^ y)) == 0
}

/// Where and how to serve.
#[derive(Debug, Clone)]
pub struct ServerConfig {
    pub listen: SocketAddr,
    /// Serve gRPC here instead of on `listen`.
    pub grpc_listen: Option<SocketAddr>,
    pub auth_token: Option<String>,
    pub drain_timeout: Duration,
    /// How long a connection may take to send a request's headers ([`serve_http`]).
    pub header_timeout: Duration,
}

/// A running server.
pub struct Server {
    pub rest_addr: SocketAddr,
    pub grpc_addr: SocketAddr,
    pub state: Arc<AppState>,
    stop: watch::Sender<bool>,
    tasks: Vec<tokio::task::JoinHandle<()>>,
    drain_timeout: Duration,
}

const SERVICE_NAME: &str = "flowdepth.v1.DepthService";

impl Server {
    /// Binds, starts the workers and the warm-up (readiness follows it), and serves.
    pub async fn start(engine: Engine, config: ServerConfig) -> Result<Server> {
        let metrics = Arc::new(Metrics::new());
        let limits = engine.limits;
        let inference = Inference::start(engine, metrics.clone())?;
        let (health, health_service) = tonic_health::server::health_reporter();
        health.set_service_status("", ServingStatus::NotServing).await;
        health.set_service_status(SERVICE_NAME, ServingStatus::NotServing).await;
        let state = Arc::new(AppState {
            inference: inference.clone(),
            metrics: metrics.clone(),
            ready: AtomicBool::new(false),
            draining: AtomicBool::new(false),
            auth_token: config.auth_token.clone().filter(|t| !t.is_empty()),
            health,
            track_streams: Arc::new(Semaphore::new(limits.max_track_streams)),
        });
        let reflection = tonic_reflection::server::Builder::configure()
            .register_encoded_file_descriptor_set(pb::FILE_DESCRIPTOR_SET)
            .build_v1()
            .map_err(|e| Error::Internal(format!("gRPC reflection: {e}")))?;
        let depth = pb::depth_service_server::DepthServiceServer::new(grpc::GrpcApi { state: state.clone() })
            .max_decoding_message_size(limits.max_request_bytes)
            .max_encoding_message_size(usize::MAX);
        // tonic's router answers unknown paths as an unimplemented gRPC call (HTTP 200);
        // the fallback keeps that for gRPC requests and gives REST clients a 404.
        let grpc_router = tonic::service::Routes::new(depth)
            .add_service(health_service)
            .add_service(reflection)
            .into_axum_router()
            .layer(axum::middleware::from_fn_with_state(state.clone(), grpc::hold_place));
        let rest_router = rest::router(state.clone());
        let bind = |addr: SocketAddr| async move { TcpListener::bind(addr).await.map_err(|e| Error::Internal(format!("cannot listen on {addr}: {e}"))) };
        let (stop, stopped) = watch::channel(false);
        let serve = |listener, app| tokio::spawn(serve_http(listener, app, config.header_timeout, stopped.clone()));
        let mut tasks = Vec::new();
        let listener = bind(config.listen).await?;
        let rest_addr = listener.local_addr().map_err(|e| Error::Internal(e.to_string()))?;
        let grpc_addr = match config.grpc_listen {
            None => {
                let app = rest_router.merge(grpc_router).fallback(rest::fallback);
                tasks.push(serve(listener, app));
                rest_addr
            }
            Some(addr) => {
                let grpc_listener = bind(addr).await?;
                let grpc_addr = grpc_listener.local_addr().map_err(|e| Error::Internal(e.to_string()))?;
                let (rest_router, grpc_router) = (rest_router.fallback(rest::fallback), grpc_router.fallback(rest::fallback));
                tasks.push(serve(listener, rest_router));
                tasks.push(serve(grpc_listener, grpc_router));
                grpc_addr
            }
        };
        // Warm-up: one small estimate through the loaded flow and fusion on a worker.
        let warm = state.clone();
        tokio::spawn(async move {
            let started = Instant::now();
            let deadline = Instant::now() + Duration::from_secs(600);
            let warmed = loop {
                match warm.inference.run(deadline, |engine, _| engine.warm_up()).await {
                    // Under --queue 0 a job is taken only by a worker already waiting for one,
                    // and at start the workers may not be yet.
                    Err(Error::Overloaded { .. }) if Instant::now() < deadline => tokio::time::sleep(Duration::from_millis(10)).await,
                    warmed => break warmed,
                }
            };
            match warmed {
                Ok(()) => {
                    if !warm.draining.load(Ordering::SeqCst) {
                        warm.ready.store(true, Ordering::SeqCst);
                        warm.metrics.ready.set(1);
                        warm.health.set_service_status("", ServingStatus::Serving).await;
                        warm.health.set_service_status(SERVICE_NAME, ServingStatus::Serving).await;
                    }
                    tracing::info!(ms = started.elapsed().as_millis() as u64, "warm-up done: ready");
                }
                Err(e) => tracing::error!(error = %e, "warm-up failed: the server stays not ready"),
            }
        });
        Ok(Server { rest_addr, grpc_addr, state, stop, tasks, drain_timeout: config.drain_timeout })
    }

    /// Stops taking connections and requests; in-flight ones finish within the drain
    /// timeout. Returns true when everything finished in time.
    pub async fn shutdown(self) -> bool {
        let state = self.state.clone();
        state.draining.store(true, Ordering::SeqCst);
        state.metrics.ready.set(0);
        state.health.set_service_status("", ServingStatus::NotServing).await;
        state.health.set_service_status(SERVICE_NAME, ServingStatus::NotServing).await;
        let _ = self.stop.send(true);
        let deadline = Instant::now() + self.drain_timeout;
        let mut clean = true;
        for task in self.tasks {
            match tokio::time::timeout_at(deadline.into(), task).await {
                Ok(Ok(())) => {}
                Ok(Err(e)) => {
                    tracing::error!(error = %e, "server task failed");
                    clean = false;
                }
                Err(_) => {
                    tracing::warn!("drain timeout: connections still open are dropped");
                    clean = false;
                }
            }
        }
        let left = deadline.saturating_duration_since(Instant::now());
        let inference = state.inference.clone();
        let workers_done = tokio::task::spawn_blocking(move || inference.shutdown(left)).await.unwrap_or(false);
        clean && workers_done
    }
}

/// Serves `app` (HTTP/1.1 and HTTP/2) on `listener` until `stopped` turns true, then lets
/// the open connections finish. A connection must send each request's headers (and a new
/// one its first bytes) within `header_timeout`, or it is closed: `axum::serve` gives hyper
/// no timer, so hyper's header timeout never fired and a client sending its headers a byte
/// at a time held its connection and buffers for ever.
async fn serve_http(listener: TcpListener, app: axum::Router, header_timeout: Duration, mut stopped: watch::Receiver<bool>) {
    let mut builder = auto::Builder::new(TokioExecutor::new());
    builder.http1().timer(TokioTimer::new()).header_read_timeout(header_timeout);
    // An HTTP/2 stream moves at most one flow-control window per round trip: with hyper's
    // 1 MiB, a 32 MiB gRPC message took 1.8 s to arrive over a 50 ms round trip, with 8 MiB
    // 0.36 s (`scripts/probe-grpc-upload`). The window is also what a client may send ahead
    // of the server's reading: an Estimate's message is read at once, and a Track stream's
    // next messages wait while its frame is computed.
    builder.http2().initial_stream_window_size(8 << 20).initial_connection_window_size(16 << 20);
    let connections = GracefulShutdown::new();
    loop {
        let accepted = tokio::select! {
            accepted = listener.accept() => accepted,
            _ = stopped.wait_for(|s| *s) => break,
        };
        let stream = match accepted {
            Ok((stream, _)) => stream,
            Err(e) if matches!(e.kind(), std::io::ErrorKind::ConnectionAborted | std::io::ErrorKind::ConnectionReset | std::io::ErrorKind::ConnectionRefused) => continue,
            // Such as too many open files: wait for some to close (as axum::serve does).
            Err(e) => {
                tracing::error!(error = %e, "accept failed");
                tokio::time::sleep(Duration::from_secs(1)).await;
                continue;
            }
        };
        // Small writes go out at once: with Nagle's algorithm a gRPC answer's last one
        // could wait for the client's delayed ACK, about 40 ms (README "Load").
        let _ = stream.set_nodelay(true);
        let connection = builder.serve_connection_with_upgrades(TokioIo::new(stream), TowerToHyperService::new(app.clone())).into_owned();
        let connection = connections.watch(connection);
        tokio::spawn(async move {
            if let Err(e) = connection.await {
                tracing::debug!(error = %e, "connection closed");
            }
        });
    }
    drop(listener);
    connections.shutdown().await;
}

/// Resolves on SIGTERM or SIGINT.
async fn termination() {
    let ctrl_c = tokio::signal::ctrl_c();
    #[cfg(unix)]
    {
        let mut term = match tokio::signal::unix::signal(tokio::signal::unix::SignalKind::terminate()) {
            Ok(s) => s,
            Err(_) => {
                let _ = ctrl_c.await;
                return;
            }
        };
        tokio::select! {
            _ = term.recv() => {}
            _ = ctrl_c => {}
        }
    }
    #[cfg(not(unix))]
    {
        let _ = ctrl_c.await;
    }
}

fn init_logging(format: LogFormat) {
    let filter = tracing_subscriber::EnvFilter::try_from_env("FLOWDEPTH_LOG").unwrap_or_else(|_| tracing_subscriber::EnvFilter::new("info"));
    let builder = tracing_subscriber::fmt().with_env_filter(filter).with_writer(std::io::stderr);
    let _ = match format {
        LogFormat::Json => builder.json().flatten_event(true).try_init(),
        LogFormat::Text => builder.try_init(),
    };
}

/// `flowdepth serve`: loads the flow and fusion (the same flags and code as
/// `flowdepth estimate`), serves until SIGTERM/SIGINT, drains, returns.
pub fn serve(args: ServeArgs, threads: usize) -> Result<()> {
    init_logging(args.log_format);
    let limits = args.limits();
    let default_flow = args.flow.estimator_with_sessions(threads, limits.workers)?;
    let fusions = args.fusion.fusions_with_sessions(threads, args.flow.onnxruntime_lib.as_deref(), limits.workers)?;
    let mut models = Vec::new();
    if args.flow.backend == FlowBackend::Onnx {
        models.extend(args.flow.flow_model.as_ref().map(|p| p.display().to_string()));
    }
    if let Some(n) = fusions.network() {
        models.push(n.model_path().display().to_string());
        tracing::info!(model = %n.model_path().display(), downsample = n.config().downsample, flip_average = args.fusion.fusion_flip_average, "fusion network loaded");
    }
    let engine = Engine::new(default_flow, args.flow.backend, args.flow.flow_preset, fusions, limits, models);
    let config = ServerConfig {
        listen: args.listen,
        grpc_listen: args.grpc_listen,
        auth_token: args.auth_token.clone(),
        drain_timeout: Duration::from_secs(args.drain_timeout_s),
        header_timeout: Duration::from_millis(args.header_timeout_ms),
    };
    let runtime = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .thread_name("flowdepth-io")
        .enable_all()
        .build()
        .map_err(|e| Error::Internal(format!("cannot start the async runtime: {e}")))?;
    runtime.block_on(async move {
        let server = Server::start(engine, config).await?;
        let split = server.rest_addr != server.grpc_addr;
        tracing::info!(rest = %server.rest_addr, grpc = %server.grpc_addr, split, "listening");
        // A plain line on stdout for scripts (tests, clients) that start the server on port 0.
        println!("listening rest=http://{} grpc=http://{}", server.rest_addr, server.grpc_addr);
        use std::io::Write;
        let _ = std::io::stdout().flush();
        termination().await;
        tracing::info!("signal received: draining (new requests are refused)");
        if server.shutdown().await {
            tracing::info!("drained: bye");
        } else {
            tracing::warn!("drain timeout reached; exiting anyway");
        }
        Ok(())
    })
}
