//! The gRPC front end (tonic): `flowdepth.v1.DepthService` (Estimate, Track, Info) over
//! [`super::service::Inference`]. Protobuf messages become the neutral
//! [`EstimateInput`] here; everything else is shared with REST.

use std::pin::Pin;
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use axum::extract::State;
use axum::middleware::Next;
use tokio_stream::{Stream, StreamExt};
use tonic::{Request, Response, Status, Streaming};

use super::config::FlowBackend;
use super::convert::{
    AnsweredTarget, EncodedMap, EstimateInput, FlowChoice, FlowEncoding, FlowInput, FlowPairInput, FrameInput, ImageInput, MapEncoding, MapInput, OutputSpec,
    PoseInput, ProposalInput, ServiceTimings, TargetRef, DEFAULT_DEPTH_SCALE,
};
use super::error::{code_name, to_status};
use super::pb;
use super::{List, Limits};
use super::server::AppState;
use super::service::estimate_job;
use super::track::{SkipKind, TrackOutcome, TrackWindow};
use crate::camera::{Intrinsics, PoseConvention};
use crate::error::{Error, Result};
use crate::flow::builtin::Preset;
use crate::fusion::FusionMode;
use crate::pipeline::{Direction, Options, ScaleFrom};
use crate::refine::RefineOptions;
use crate::select::ScenePreset;

/// The tonic service.
#[derive(Clone)]
pub struct GrpcApi {
    pub(crate) state: Arc<AppState>,
}

/// An enum field's value, or an error naming the field and the unknown value.
fn enum_value<E: TryFrom<i32>>(field: &str, v: i32) -> Result<E> {
    E::try_from(v).map_err(|_| Error::invalid(field, format!("unknown enum value {v}")))
}

fn intrinsics(k: &pb::Intrinsics) -> Intrinsics {
    Intrinsics { fx: k.fx, fy: k.fy, cx: k.cx, cy: k.cy }
}

/// A protobuf frame as the neutral input (`i` names it in errors).
pub fn frame_input(i: usize, f: pb::Frame) -> Result<FrameInput> {
    let image = match f.image.and_then(|im| im.kind) {
        None => None,
        Some(pb::image::Kind::Encoded(bytes)) => Some(ImageInput::Encoded(bytes)),
        Some(pb::image::Kind::Raw(raw)) => {
            let format: pb::PixelFormat = enum_value(&format!("frames[{i}].image.raw.format"), raw.format)?;
            let channels = match format {
                pb::PixelFormat::Rgb8 => 3,
                pb::PixelFormat::Gray8 => 1,
                pb::PixelFormat::Unspecified => {
                    return Err(Error::invalid(format!("frames[{i}].image.raw.format"), "missing: PIXEL_FORMAT_RGB8 or PIXEL_FORMAT_GRAY8"));
                }
            };
            Some(ImageInput::Raw { data: raw.data, width: raw.width as usize, height: raw.height as usize, channels })
        }
    };
    let pose = match f.pose {
        None => None,
        Some(p) => {
            let convention = match enum_value::<pb::PoseConvention>(&format!("frames[{i}].pose.convention"), p.convention)? {
                pb::PoseConvention::Unspecified | pb::PoseConvention::CameraToWorld => PoseConvention::CameraToWorld,
                pb::PoseConvention::WorldToCamera => PoseConvention::WorldToCamera,
            };
            Some(PoseInput { matrix: p.matrix, convention })
        }
    };
    Ok(FrameInput { name: Some(f.name).filter(|n| !n.is_empty()), image, intrinsics: f.intrinsics.as_ref().map(intrinsics), pose })
}

fn map_encoding(field: &str, value: i32) -> Result<MapEncoding> {
    Ok(match enum_value::<pb::MapEncoding>(field, value)? {
        pb::MapEncoding::Unspecified | pb::MapEncoding::Float32 => MapEncoding::Float32,
        pb::MapEncoding::Png16 => MapEncoding::Png16,
        pb::MapEncoding::Npy => MapEncoding::Npy,
    })
}

fn map_input(m: pb::DenseMap, field: &str) -> Result<MapInput> {
    let encoding = map_encoding(&format!("{field}.encoding"), m.encoding)?;
    Ok(MapInput { encoding, width: m.width as usize, height: m.height as usize, scale: (m.scale != 0.0).then_some(m.scale), data: m.data })
}

fn flow_input(f: pb::FlowField, field: &str) -> Result<FlowInput> {
    let encoding = match enum_value::<pb::FlowEncoding>(&format!("{field}.encoding"), f.encoding)? {
        pb::FlowEncoding::Unspecified | pb::FlowEncoding::Float32 => FlowEncoding::Float32,
        pb::FlowEncoding::Flo => FlowEncoding::Flo,
        pb::FlowEncoding::Npy => FlowEncoding::Npy,
        pb::FlowEncoding::KittiPng => FlowEncoding::KittiPng,
    };
    Ok(FlowInput { encoding, width: f.width as usize, height: f.height as usize, data: f.data })
}

/// Protobuf options as the core's options, the flow choice and the output encoding.
pub fn options(o: Option<pb::Options>) -> Result<(Options, FlowChoice, OutputSpec)> {
    let o = o.unwrap_or_default();
    let defaults = RefineOptions::default();
    let nonzero = |v: u32, d: usize| if v == 0 { d } else { v as usize };
    let r = o.refine_options.unwrap_or_default();
    let options = Options {
        min_baseline_m: o.min_baseline_m,
        scene: match enum_value::<pb::ScenePreset>("options.scene", o.scene)? {
            pb::ScenePreset::Unspecified | pb::ScenePreset::Outdoor => ScenePreset::Outdoor,
            pb::ScenePreset::Indoor => ScenePreset::Indoor,
        },
        sources_per_side: o.sources_per_side.map_or(Options::default().sources_per_side, |n| n as usize),
        pose_smoothing: o.pose_smoothing.map_or(Options::default().pose_smoothing, |n| n as usize),
        scale_sources: o.scale_sources.map_or(Options::default().scale_sources, |n| n as usize),
        sigma: o.sigma,
        refine: o.refine.unwrap_or(true),
        refine_options: RefineOptions {
            max_pixels: nonzero(r.max_pixels, defaults.max_pixels),
            max_rounds: nonzero(r.max_rounds, defaults.max_rounds),
            max_iterations: if r.max_iterations == 0 { defaults.max_iterations } else { r.max_iterations as u64 },
            rotation_prior_deg: r.rotation_prior_deg,
            align_scales: r.align_scales.unwrap_or(defaults.align_scales),
        },
        fusion: match enum_value::<pb::FusionMode>("options.fusion", o.fusion)? {
            pb::FusionMode::Unspecified => None,
            pb::FusionMode::None => Some(FusionMode::None),
            pb::FusionMode::Classical => Some(FusionMode::Classical),
            pb::FusionMode::Onnx => Some(FusionMode::Onnx),
        },
        scale_from: match enum_value::<pb::ScaleFrom>("options.scale_from", o.scale_from)? {
            pb::ScaleFrom::Unspecified | pb::ScaleFrom::Fusion => ScaleFrom::Fusion,
            pb::ScaleFrom::Poses => ScaleFrom::Poses,
            pb::ScaleFrom::Combined => ScaleFrom::Combined,
        },
    };
    let flow = FlowChoice {
        backend: match enum_value::<pb::FlowBackend>("options.flow_backend", o.flow_backend)? {
            pb::FlowBackend::Unspecified => None,
            pb::FlowBackend::Builtin => Some(FlowBackend::Builtin),
            pb::FlowBackend::Onnx => Some(FlowBackend::Onnx),
        },
        preset: match enum_value::<pb::FlowPreset>("options.flow_preset", o.flow_preset)? {
            pb::FlowPreset::Unspecified => None,
            pb::FlowPreset::Fast => Some(Preset::Fast),
            pb::FlowPreset::Medium => Some(Preset::Medium),
            pb::FlowPreset::Accurate => Some(Preset::Accurate),
        },
    };
    let depth_scale = if o.depth_scale == 0.0 { DEFAULT_DEPTH_SCALE } else { o.depth_scale };
    let output = OutputSpec::new(map_encoding("options.output_encoding", o.output_encoding)?, depth_scale, "options.depth_scale", o.include_viz)?;
    Ok((options, flow, output))
}

/// A protobuf request as the neutral input.
pub fn estimate_input(r: pb::EstimateRequest) -> Result<EstimateInput> {
    let frames = r.frames.into_iter().enumerate().map(|(i, f)| frame_input(i, f)).collect::<Result<Vec<_>>>()?;
    let proposals = r
        .proposals
        .into_iter()
        .enumerate()
        .map(|(k, p)| {
            let field = format!("proposals[{k}]");
            Ok(ProposalInput {
                target: p.target as usize,
                depth: map_input(p.depth.ok_or_else(|| Error::invalid(format!("{field}.depth"), "missing"))?, &format!("{field}.depth"))?,
                confidence: p.confidence.map(|c| map_input(c, &format!("{field}.confidence"))).transpose()?,
            })
        })
        .collect::<Result<Vec<_>>>()?;
    let flows = r
        .flows
        .into_iter()
        .enumerate()
        .map(|(k, f)| {
            let field = format!("flows[{k}].flow");
            Ok(FlowPairInput {
                target: f.target as usize,
                source: f.source as usize,
                flow: flow_input(f.flow.ok_or_else(|| Error::invalid(&field, "missing"))?, &field)?,
            })
        })
        .collect::<Result<Vec<_>>>()?;
    let (options, flow, output) = options(r.options)?;
    let targets = (!r.targets.is_empty()).then(|| r.targets.iter().map(|&t| TargetRef::Index(t as usize)).collect());
    Ok(EstimateInput { frames, intrinsics: r.intrinsics.as_ref().map(intrinsics), targets, proposals, flows, options, flow, output })
}

fn dense_map(m: EncodedMap) -> pb::DenseMap {
    let encoding = match m.encoding {
        MapEncoding::Float32 => pb::MapEncoding::Float32,
        MapEncoding::Png16 => pb::MapEncoding::Png16,
        MapEncoding::Npy => pb::MapEncoding::Npy,
    };
    pb::DenseMap { encoding: encoding as i32, width: m.width as u32, height: m.height as u32, data: m.data.into(), scale: m.scale.unwrap_or(0.0), saturated: m.saturated as u64 }
}

fn flat(rows: [[f64; 4]; 4]) -> Vec<f64> {
    rows.iter().flatten().copied().collect()
}

fn fusion_mode(m: FusionMode) -> pb::FusionMode {
    match m {
        FusionMode::None => pb::FusionMode::None,
        FusionMode::Classical => pb::FusionMode::Classical,
        FusionMode::Onnx => pb::FusionMode::Onnx,
    }
}

/// One target's result as protobuf (the fields of its summary, as the REST reply has them).
pub fn target_result(AnsweredTarget { summary: t, encoded: e, .. }: AnsweredTarget) -> pb::TargetResult {
    pb::TargetResult {
        index: t.index as u32,
        name: t.name,
        depth: Some(dense_map(e.depth)),
        confidence: Some(dense_map(e.confidence)),
        fusion: fusion_mode(t.fusion) as i32,
        sources: t
            .sources
            .into_iter()
            .map(|s| pb::SourceResult {
                index: s.index as u32,
                name: s.name,
                direction: match s.direction {
                    Direction::Back => pb::Direction::Back,
                    Direction::Fwd => pb::Direction::Fwd,
                } as i32,
                baseline_m: s.baseline_m,
                t_ts_initial: flat(s.t_ts_initial),
                t_ts_used: flat(s.t_ts_used),
                refinement: s.refinement.map(|f| pb::Refinement {
                    objective_before: f.objective_before,
                    objective_after: f.objective_after,
                    iterations: f.iterations,
                    evaluations: f.evaluations,
                    rounds: f.rounds as u32,
                    sampled_pixels: f.sampled_pixels as u32,
                    rotation_change_deg: f.rotation_change_deg,
                    translation_direction_change_deg: f.translation_direction_change_deg,
                    translation_scale: f.translation_scale,
                }),
                valid_fraction: s.valid_fraction,
            })
            .collect(),
        sigma: t.sigma,
        coverage: t.coverage,
        scale_factor: t.scale_factor,
        scale_sources: t.scale_sources,
        timings: Some(pb::StageTimings {
            flow_ms: t.timings.flow_ms,
            refine_ms: t.timings.refine_ms,
            proposal_ms: t.timings.proposal_ms,
            fusion_ms: t.timings.fusion_ms,
            total_ms: t.timings.total_ms,
            ..Default::default()
        }),
        viz_png: e.viz_png.clone().unwrap_or_default().into(),
    }
}

fn stage_timings(t: &ServiceTimings) -> pb::StageTimings {
    pb::StageTimings {
        queue_ms: t.queue_ms,
        decode_ms: t.decode_ms,
        flow_ms: t.flow_ms,
        refine_ms: t.refine_ms,
        proposal_ms: t.proposal_ms,
        fusion_ms: t.fusion_ms,
        encode_ms: t.encode_ms,
        total_ms: t.total_ms,
    }
}

/// The client's deadline from the `grpc-timeout` header ("<digits><H|M|S|m|u|n>").
pub fn grpc_timeout(metadata: &tonic::metadata::MetadataMap) -> Option<Duration> {
    let v = metadata.get("grpc-timeout")?.to_str().ok()?;
    let (digits, unit) = v.split_at(v.len().checked_sub(1)?);
    let n: u64 = digits.parse().ok()?;
    Some(match unit {
        "H" => Duration::from_secs(n.saturating_mul(3600)),
        "M" => Duration::from_secs(n.saturating_mul(60)),
        "S" => Duration::from_secs(n),
        "m" => Duration::from_millis(n),
        "u" => Duration::from_micros(n),
        "n" => Duration::from_nanos(n),
        _ => return None,
    })
}

const ESTIMATE: &str = "/flowdepth.v1.DepthService/Estimate";
const TRACK: &str = "/flowdepth.v1.DepthService/Track";
const INFO: &str = "/flowdepth.v1.DepthService/Info";

/// Middleware of the gRPC routes: an Estimate call takes its place in the service
/// ([`super::service::Inference::hold`]) before tonic decodes its message, and holds it
/// until the answer is ready; with none free (or not admitted) it is answered at once.
/// The call must end within twice the deadline (its computation has one deadline, so
/// only a message that arrives too slowly meets this one): it cannot hold its place for ever.
/// Its message is read here and its repeated fields counted ([`check_counts`]) before
/// tonic decodes it.
pub async fn hold_place(State(state): State<Arc<AppState>>, request: axum::extract::Request, next: Next) -> axum::response::Response {
    if request.uri().path() != ESTIMATE {
        return next.run(request).await;
    }
    let started = Instant::now();
    let admitted = state.admit(request.headers().get("authorization").and_then(|v| v.to_str().ok()));
    let limits = *state.inference.limits();
    let limit = 2 * limits.deadline;
    let call = async move {
        let (parts, body) = request.into_parts();
        // The gRPC frame: a compression flag, a 4-byte length, the message.
        let mut bytes = bytes::BytesMut::new();
        let mut stream = body.into_data_stream();
        while let Some(chunk) = stream.next().await {
            let chunk = chunk.map_err(|e| Error::invalid("message", format!("the request could not be read: {e}")))?;
            if bytes.len() + chunk.len() > limits.max_request_bytes + 5 {
                return Err(Error::too_large(
                    "message",
                    format!("message length too large: the request exceeds the limit of {} bytes (--max-request-bytes)", limits.max_request_bytes),
                ));
            }
            bytes.extend_from_slice(&chunk);
        }
        let bytes = bytes.freeze();
        if let [0, l0, l1, l2, l3, message @ ..] = &bytes[..]
            && u32::from_be_bytes([*l0, *l1, *l2, *l3]) as usize == message.len()
        {
            check_counts(message, &limits)?;
        }
        Ok(next.run(axum::extract::Request::from_parts(parts, axum::body::Body::from(bytes))).await)
    };
    let result = match admitted.and_then(|_| state.inference.hold()) {
        Ok(_place) => tokio::time::timeout(limit, call).await.unwrap_or_else(|_| {
            Err(Error::DeadlineExceeded(format!("the call did not end within {} ms, twice --deadline-ms: its message arrived too slowly", limit.as_millis())))
        }),
        Err(e) => Err(e),
    };
    result.unwrap_or_else(|e| {
        let status = to_status(&e);
        state.metrics.observe_request(ESTIMATE, code_name(status.code()), started.elapsed());
        status.into_http()
    })
}

/// Counts the frames, targets, external proposals and flows of an encoded
/// `EstimateRequest` from its wire format, without decoding it, against
/// [`Limits::list_cap`] (a packed `targets` record holds one varint per target, each
/// ending in a byte below 0x80). A message that is not valid wire format is left to
/// tonic's decoder.
fn check_counts(mut message: &[u8], limits: &Limits) -> Result<()> {
    let lists = [(1, List::Frames), (2, List::Targets), (4, List::Proposals), (5, List::Flows)];
    let mut counts = [0usize; 4];
    while !message.is_empty() {
        let Ok((tag, wire_type)) = prost::encoding::decode_key(&mut message) else { return Ok(()) };
        if let Some(k) = lists.iter().position(|&(field, _)| field == tag) {
            let list = lists[k].1;
            counts[k] += if list == List::Targets && wire_type == prost::encoding::WireType::LengthDelimited {
                let mut packed = message;
                let Ok(len) = prost::encoding::decode_varint(&mut packed) else { return Ok(()) };
                packed.iter().take(len as usize).filter(|&&b| b < 0x80).count()
            } else {
                1
            };
            if counts[k] > limits.list_cap(list) {
                return Err(limits.too_many(list));
            }
        }
        if prost::encoding::skip_field(wire_type, tag, &mut message, prost::encoding::DecodeContext::default()).is_err() {
            return Ok(());
        }
    }
    Ok(())
}

impl GrpcApi {
    /// Readiness and the bearer token; the deadline (the server's, or the client's if
    /// shorter).
    fn admit(&self, metadata: &tonic::metadata::MetadataMap) -> Result<Instant> {
        self.state.admit(metadata.get("authorization").and_then(|v| v.to_str().ok()))?;
        let mut deadline = self.state.inference.limits().deadline;
        if let Some(client) = grpc_timeout(metadata) {
            // Answer a little before the client gives up, so that it hears DEADLINE_EXCEEDED.
            let margin = (client / 10).min(Duration::from_millis(20));
            deadline = deadline.min(client.saturating_sub(margin));
        }
        Ok(Instant::now() + deadline)
    }

    fn record<T>(&self, route: &str, started: Instant, result: &std::result::Result<T, Status>) {
        let code = match result {
            Ok(_) => tonic::Code::Ok,
            Err(s) => s.code(),
        };
        self.state.metrics.observe_request(route, code_name(code), started.elapsed());
    }
}

type TrackStream = Pin<Box<dyn Stream<Item = std::result::Result<pb::TrackResponse, Status>> + Send>>;

#[tonic::async_trait]
impl pb::depth_service_server::DepthService for GrpcApi {
    async fn estimate(&self, request: Request<pb::EstimateRequest>) -> std::result::Result<Response<pb::EstimateResponse>, Status> {
        let started = Instant::now();
        let _in_flight = self.state.in_flight();
        let result = async {
            let deadline = self.admit(request.metadata())?;
            let request = request.into_inner();
            let metrics = self.state.metrics.clone();
            self.state
                .inference
                .run(deadline, move |engine, ctx| {
                    estimate_job(engine, ctx, &metrics, || estimate_input(request), |done| {
                        Ok(pb::EstimateResponse {
                            results: done.targets.into_iter().map(target_result).collect(),
                            flowdepth_version: env!("CARGO_PKG_VERSION").into(),
                            min_baseline_m: done.prepared.options.threshold_m(),
                            timings: Some(stage_timings(&done.timings)),
                        })
                    })
                })
                .await
        }
        .await
        .map(Response::new)
        .map_err(|e| to_status(&e));
        self.record(ESTIMATE, started, &result);
        result
    }

    type TrackStream = TrackStream;

    async fn track(&self, request: Request<Streaming<pb::TrackRequest>>) -> std::result::Result<Response<TrackStream>, Status> {
        let started = Instant::now();
        let place = match self.admit(request.metadata()).and_then(|_| self.state.open_track_stream()) {
            Ok(place) => place,
            Err(e) => {
                let status = to_status(&e);
                self.state.metrics.observe_request(TRACK, code_name(status.code()), started.elapsed());
                return Err(status);
            }
        };
        let mut inbound = request.into_inner();
        let (tx, rx) = tokio::sync::mpsc::channel::<std::result::Result<pb::TrackResponse, Status>>(2);
        let state = self.state.clone();
        tokio::spawn(async move {
            let _in_flight = state.in_flight();
            let limits = *state.inference.limits();
            // The stream's window and the options of its first message.
            let mut window: Option<(Arc<Mutex<TrackWindow>>, pb::Options)> = None;
            let mut held = (0usize, 0usize);
            let mut sequence = 0u64;
            let mut code = tonic::Code::Ok;
            loop {
                // A stream that sends nothing for --deadline-ms is ended: it would hold
                // one of the --max-track-streams places for ever.
                let message = match tokio::time::timeout(limits.deadline, inbound.message()).await {
                    Ok(Ok(Some(m))) => m,
                    Ok(Ok(None)) => break,
                    Ok(Err(status)) => {
                        code = status.code();
                        break;
                    }
                    Err(_) => {
                        let status = to_status(&Error::DeadlineExceeded(format!(
                            "no message for {} ms (--deadline-ms): the stream is ended, and its place freed",
                            limits.deadline.as_millis()
                        )));
                        code = status.code();
                        let _ = tx.send(Err(status)).await;
                        break;
                    }
                };
                let opened = match &window {
                    Some((w, first)) => match &message.options {
                        Some(o) if o != first => Err(Error::invalid(
                            "options",
                            format!("message {sequence} of the stream sets options that differ from the first message's; a stream keeps its first options (open another stream for others)"),
                        )),
                        _ => Ok(w.clone()),
                    },
                    None => {
                        let first = message.options.unwrap_or_default();
                        options(message.options).and_then(|(options, flow, output)| TrackWindow::new(state.inference.engine(), options, flow, output)).map(|w| {
                            let w = Arc::new(Mutex::new(w));
                            window = Some((w.clone(), first));
                            w
                        })
                    }
                };
                let w = match opened {
                    Ok(w) => w,
                    Err(e) => {
                        let status = to_status(&e);
                        code = status.code();
                        let _ = tx.send(Err(status)).await;
                        break;
                    }
                };
                let seq = sequence;
                sequence += 1;
                let name = message.frame.as_ref().map(|f| f.name.clone()).filter(|n| !n.is_empty()).unwrap_or_else(|| format!("{seq:06}"));
                let deadline = Instant::now() + limits.deadline;
                let metrics = state.metrics.clone();
                let frame = message.frame;
                let job_name = name.clone();
                let computed = state.inference.run(deadline, move |engine, ctx| {
                    let mut w = w.lock().unwrap_or_else(|p| p.into_inner());
                    let input = frame_input(seq as usize, frame.unwrap_or_default()).map(|mut f| {
                        f.name = Some(job_name.clone());
                        f
                    });
                    let step = w.push(engine, seq, input, &metrics, ctx.stop)?;
                    let response = match step.outcome {
                        TrackOutcome::Depth(answered) => pb::track_response::Outcome::Result(target_result(*answered)),
                        TrackOutcome::Skip { kind, message } => pb::track_response::Outcome::Skip(skip(kind, message)),
                    };
                    Ok((response, step.window_frames, step.window_bytes))
                });
                let outcome = tokio::select! {
                    outcome = computed => outcome,
                    // The client went away: dropping the job's future stops its worker.
                    () = tx.closed() => {
                        code = tonic::Code::Cancelled;
                        break;
                    }
                };
                let (outcome, kind) = match outcome {
                    Ok((o, frames, bytes)) => {
                        held = (frames, bytes);
                        let kind = match &o {
                            pb::track_response::Outcome::Result(_) => "depth",
                            pb::track_response::Outcome::Skip(s) => skip_label(s.reason),
                        };
                        (o, kind)
                    }
                    Err(e) => match SkipKind::of(&e) {
                        // Overloaded or past the deadline: this frame is skipped, the stream goes on.
                        Some(reason) => {
                            let skipped = skip(reason, e.to_string());
                            let kind = skip_label(skipped.reason);
                            (pb::track_response::Outcome::Skip(skipped), kind)
                        }
                        None => {
                            let status = to_status(&e);
                            code = status.code();
                            let _ = tx.send(Err(status)).await;
                            break;
                        }
                    },
                };
                metrics_track(&state, kind);
                let response = pb::TrackResponse { sequence: seq, name, outcome: Some(outcome), window_frames: held.0 as u32, window_bytes: held.1 as u64 };
                if tx.send(Ok(response)).await.is_err() {
                    code = tonic::Code::Cancelled;
                    break;
                }
            }
            // The place is free before the client sees the stream end.
            drop(place);
            state.metrics.observe_request(TRACK, code_name(code), started.elapsed());
        });
        Ok(Response::new(Box::pin(tokio_stream::wrappers::ReceiverStream::new(rx))))
    }

    async fn info(&self, request: Request<pb::InfoRequest>) -> std::result::Result<Response<pb::InfoResponse>, Status> {
        let started = Instant::now();
        let result = self
            .state
            .authorize(request.metadata().get("authorization").and_then(|v| v.to_str().ok()))
            .map(|()| Response::new(self.state.info().into()))
            .map_err(|e| to_status(&e));
        self.record(INFO, started, &result);
        result
    }
}

fn metrics_track(state: &AppState, outcome: &str) {
    state.metrics.track_frames.with_label_values(&[outcome]).inc();
}

fn skip(kind: SkipKind, message: String) -> pb::Skip {
    let reason = match kind {
        SkipKind::NoSource => pb::SkipReason::NoSource,
        SkipKind::InvalidFrame => pb::SkipReason::InvalidFrame,
        SkipKind::Overloaded => pb::SkipReason::Overloaded,
        SkipKind::TooLarge => pb::SkipReason::TooLarge,
        SkipKind::DeadlineExceeded => pb::SkipReason::DeadlineExceeded,
    };
    pb::Skip { reason: reason as i32, message }
}

fn skip_label(reason: i32) -> &'static str {
    match pb::SkipReason::try_from(reason) {
        Ok(pb::SkipReason::NoSource) => "no_source",
        Ok(pb::SkipReason::InvalidFrame) => "invalid_frame",
        Ok(pb::SkipReason::Overloaded) => "overloaded",
        Ok(pb::SkipReason::TooLarge) => "too_large",
        Ok(pb::SkipReason::DeadlineExceeded) => "deadline_exceeded",
        _ => "unknown",
    }
}
