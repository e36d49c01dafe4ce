//! The REST front end (axum): `POST /v1/estimate` (JSON with base64, or multipart: a JSON
//! part named `request` plus binary parts it refers to by name), `GET /v1/info`,
//! `/healthz`, `/readyz`, `/metrics`, and the OpenAPI document (`/openapi.json`, generated
//! from these types by utoipa) with Swagger UI at `/docs`.

use std::cell::RefCell;
use std::collections::{HashMap, HashSet};
use std::sync::{Arc, Mutex};
use std::time::Instant;

use axum::Json;
use axum::body::{BodyDataStream, Bytes};
use axum::extract::rejection::QueryRejection;
use axum::extract::{DefaultBodyLimit, FromRequest, MatchedPath, Multipart, Query, Request, State};
use axum::http::{HeaderValue, StatusCode, header};
use axum::middleware::{self, Next};
use axum::response::{IntoResponse, Response};
use base64::Engine as _;
use base64::engine::general_purpose::STANDARD as BASE64;
use serde::{Deserialize, Serialize};
use utoipa::{IntoParams, OpenApi, ToSchema};
use utoipa_axum::router::OpenApiRouter;
use utoipa_axum::routes;
use utoipa_swagger_ui::SwaggerUi;

use super::config::FlowBackend;
use super::convert::{
    EncodedMap, EstimateInput, FlowChoice, FlowEncoding, FlowInput, FlowPairInput, FrameInput, ImageInput, MapEncoding, MapInput, OutputSpec, PoseInput,
    ProposalInput, ServiceTimings, TargetRef, DEFAULT_DEPTH_SCALE,
};
use super::error::{ApiError, ErrorBody};
use super::{List, Limits};
use super::pb;
use super::server::AppState;
use super::service::{Estimated, estimate_job};
use crate::camera::{Intrinsics, PoseConvention};
use crate::error::{Error, Result};
use crate::flow::builtin::Preset;
use crate::outputs::Summary;
use crate::pipeline::Options;

// ---------------------------------------------------------------------------------------
// Request JSON

/// `POST /v1/estimate`: a window of frames and what to do with it.
#[derive(Debug, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct EstimateRequestJson {
    pub frames: Vec<FrameJson>,
    /// Intrinsics of the frames that give none (then they must all have one size).
    #[serde(default)]
    pub intrinsics: Option<IntrinsicsJson>,
    /// Targets by frame index or name; default: every frame that has a source.
    #[serde(default)]
    pub targets: Option<Vec<TargetRef>>,
    /// Depth maps from other methods, per target.
    #[serde(default)]
    pub proposals: Vec<ProposalJson>,
    /// The client's own flows target -> source; other pairs use the server's flow.
    #[serde(default)]
    pub flows: Vec<FlowPairJson>,
    /// The pipeline options, exactly as in a window manifest's `options`.
    #[serde(default)]
    #[schema(value_type = OptionsDoc)]
    pub options: Options,
    /// Which flow runs; default: the server's.
    #[serde(default)]
    pub flow: FlowChoiceJson,
    /// How depth and confidence come back.
    #[serde(default)]
    pub output: OutputJson,
}

/// The pipeline options (the window manifest's `options`; every field optional).
#[derive(Debug, Serialize, ToSchema)]
pub struct OptionsDoc {
    /// Source-selection threshold T in metres (overrides `scene`).
    pub min_baseline_m: Option<f64>,
    /// `outdoor` (T = 0.8 m, default) or `indoor` (0.12 m).
    pub scene: Option<String>,
    /// Sources per side: 1 (the paper, default) or 2 (the second beyond 2 T; it only takes
    /// proposal slots that external proposals leave free).
    pub sources_per_side: Option<usize>,
    /// Half-width in frames of the camera poses' temporal smoothing before source
    /// selection (default 0: the poses as given; 8: a line through 17 frames). The frames
    /// must be a steadily sampled video.
    pub pose_smoothing: Option<usize>,
    /// Confidence scale in pixels at the target's width; default 20 * width / 1242.
    pub sigma: Option<f64>,
    /// Refine each relative pose (default true).
    pub refine: Option<bool>,
    /// `{"max_pixels": 16384, "max_rounds": 6, "max_iterations": 60, "rotation_prior_deg": null, "align_scales": true}`.
    #[schema(value_type = Object)]
    pub refine_options: Option<serde_json::Value>,
    /// `none`, `classical` or `onnx`; default: the network where loaded, else classical.
    pub fusion: Option<String>,
    /// Where the fused depth's metric scale comes from: `fusion` (default: the fusion's
    /// own), `poses` (the flow proposals' scale fitted to the window's camera positions with
    /// `scale_sources` further frames) or `combined` (the two log scales weighted by their
    /// inverse variances).
    pub scale_from: Option<String>,
    /// Under `scale_from` poses or combined, the most further frames of the window (not
    /// sources, baseline > T, evenly spaced) whose proposals only measure the poses' scale
    /// (default 8; 0: the sources alone; at most 64).
    pub scale_sources: Option<usize>,
}

#[derive(Debug, Clone, Copy, Deserialize, Serialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct IntrinsicsJson {
    pub fx: f64,
    pub fy: f64,
    pub cx: f64,
    pub cy: f64,
}

impl From<IntrinsicsJson> for Intrinsics {
    fn from(k: IntrinsicsJson) -> Self {
        Intrinsics { fx: k.fx, fy: k.fy, cx: k.cx, cy: k.cy }
    }
}

/// One frame: image, intrinsics, pose (`c2w` or `w2c`, 4 rows of 4 numbers, metres).
#[derive(Debug, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct FrameJson {
    /// Unique in the window; default: the index as "%03d".
    #[serde(default)]
    pub name: Option<String>,
    pub image: ImageJson,
    #[serde(default)]
    pub intrinsics: Option<IntrinsicsJson>,
    /// Camera-to-world pose (X_world = T X_cam); each translation coordinate within
    /// +-1e10 m.
    #[serde(default)]
    pub c2w: Option<Vec<Vec<f64>>>,
    /// World-to-camera pose, instead of c2w.
    #[serde(default)]
    pub w2c: Option<Vec<Vec<f64>>>,
}

/// Bytes: base64 in `data`, or the name of a multipart `part`.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Deserialize, Serialize, ToSchema)]
#[serde(rename_all = "snake_case")]
pub enum ImageFormatJson {
    /// PNG or JPEG (detected from the content).
    #[default]
    Encoded,
    /// Raw interleaved RGB, 3 bytes per pixel (width and height needed).
    Rgb8,
    /// Raw gray, 1 byte per pixel (width and height needed).
    Gray8,
}

#[derive(Debug, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct ImageJson {
    /// The bytes, base64 (standard alphabet, padded).
    #[serde(default)]
    pub data: Option<String>,
    /// Or: the name of the multipart part holding the bytes.
    #[serde(default)]
    pub part: Option<String>,
    #[serde(default)]
    pub format: ImageFormatJson,
    #[serde(default)]
    pub width: Option<usize>,
    #[serde(default)]
    pub height: Option<usize>,
}

/// A dense map (depth in metres or confidence in [0, 1]).
#[derive(Debug, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct MapJson {
    #[serde(default)]
    pub data: Option<String>,
    #[serde(default)]
    pub part: Option<String>,
    #[serde(default)]
    pub encoding: MapEncoding,
    /// float32 only.
    #[serde(default)]
    pub width: Option<usize>,
    #[serde(default)]
    pub height: Option<usize>,
    /// png16 only: stored value per unit (e.g. 256 per metre).
    #[serde(default)]
    pub scale: Option<f32>,
}

/// A flow field target -> source.
#[derive(Debug, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct FlowFieldJson {
    #[serde(default)]
    pub data: Option<String>,
    #[serde(default)]
    pub part: Option<String>,
    #[serde(default)]
    pub encoding: FlowEncoding,
    #[serde(default)]
    pub width: Option<usize>,
    #[serde(default)]
    pub height: Option<usize>,
}

#[derive(Debug, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct ProposalJson {
    /// Frame index of the target.
    pub target: usize,
    /// Depths in 0-1e6 m (0 = no depth).
    pub depth: MapJson,
    /// Default: 0.5 where the depth is > 0.
    #[serde(default)]
    pub confidence: Option<MapJson>,
}

#[derive(Debug, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct FlowPairJson {
    pub target: usize,
    pub source: usize,
    pub flow: FlowFieldJson,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize, Serialize, ToSchema)]
#[serde(rename_all = "snake_case")]
pub enum FlowBackendJson {
    Builtin,
    Onnx,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize, Serialize, ToSchema)]
#[serde(rename_all = "snake_case")]
pub enum FlowPresetJson {
    Fast,
    Medium,
    Accurate,
}

#[derive(Debug, Default, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct FlowChoiceJson {
    #[serde(default)]
    pub backend: Option<FlowBackendJson>,
    #[serde(default)]
    pub preset: Option<FlowPresetJson>,
}

#[derive(Debug, Default, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct OutputJson {
    /// Encoding of depth and confidence in the JSON (default float32).
    #[serde(default)]
    pub encoding: MapEncoding,
    /// png16: stored value per metre of depth, at least 1 (default 256); confidences use 65534.
    #[serde(default)]
    pub depth_scale: Option<f32>,
    /// Also return a colourised depth PNG per target.
    #[serde(default)]
    pub viz: bool,
}

/// `multipart/form-data`: a part named `request` holding [`EstimateRequestJson`], and
/// any number of binary parts it refers to with `"part": "<name>"`.
#[derive(Debug, ToSchema)]
pub struct MultipartRequest {
    /// The JSON request.
    #[schema(value_type = String)]
    pub request: String,
}

/// Query of `POST /v1/estimate`: with `target` and `format`, the response is that
/// target's bare file instead of JSON.
#[derive(Debug, Default, Deserialize, IntoParams)]
#[serde(deny_unknown_fields)]
#[into_params(parameter_in = Query)]
pub struct EstimateQuery {
    /// Frame index of the target whose file to return (becomes the only target when the
    /// request names none).
    pub target: Option<usize>,
    /// `png16` (16-bit PNG, `X-Flowdepth-Scale` header), `npy`, `float32` (raw
    /// little-endian, `X-Flowdepth-Width`/`-Height` headers) or `viz` (colourised PNG).
    pub format: Option<FileFormat>,
    /// With png16, npy or float32: `depth` (default) or `confidence`.
    pub map: Option<WhichMap>,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize, ToSchema)]
#[serde(rename_all = "snake_case")]
pub enum FileFormat {
    Png16,
    Npy,
    Float32,
    Viz,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize, ToSchema)]
#[serde(rename_all = "snake_case")]
pub enum WhichMap {
    Depth,
    Confidence,
}

// ---------------------------------------------------------------------------------------
// Response JSON

/// The JSON answer of `POST /v1/estimate`.
#[derive(Debug, Serialize, ToSchema)]
pub struct EstimateResponseJson {
    /// Exactly the `results.json` that `flowdepth estimate` writes for this window: per
    /// target its sources, baselines, initial and refined T_ts, refinement objectives and
    /// per-stage timings (`files` are the names the CLI gives the maps).
    #[schema(value_type = Object)]
    pub summary: serde_json::Value,
    /// Per target (same order), depth and confidence.
    pub maps: Vec<TargetMapsJson>,
    /// This request's stages on the server, ms.
    pub timings: ServiceTimings,
}

#[derive(Debug, Serialize, ToSchema)]
pub struct TargetMapsJson {
    pub index: usize,
    pub name: String,
    pub depth: EncodedMapJson,
    pub confidence: EncodedMapJson,
    /// Colourised depth PNG, base64 (with `output.viz`).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub viz_png: Option<String>,
}

#[derive(Debug, Serialize, ToSchema)]
pub struct EncodedMapJson {
    pub encoding: MapEncoding,
    pub width: usize,
    pub height: usize,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub scale: Option<f32>,
    /// PNG16 depth: pixels beyond the largest storable depth (65534 / scale), stored as it.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub saturated: Option<usize>,
    /// base64.
    #[serde(serialize_with = "as_base64")]
    #[schema(value_type = String)]
    pub data: Vec<u8>,
}

/// Bytes as a base64 string, written straight into the response (a 16-target answer at
/// the default limits holds 537 MB of maps; a base64 copy of them took 716 MB more).
fn as_base64<S: serde::Serializer>(bytes: &[u8], serializer: S) -> std::result::Result<S::Ok, S::Error> {
    serializer.collect_str(&base64::display::Base64Display::new(bytes, &BASE64))
}

impl From<EncodedMap> for EncodedMapJson {
    fn from(m: EncodedMap) -> Self {
        let saturated = m.scale.map(|_| m.saturated);
        EncodedMapJson { encoding: m.encoding, width: m.width, height: m.height, scale: m.scale, saturated, data: m.data }
    }
}

/// `GET /v1/info` (and gRPC `Info`).
#[derive(Debug, Clone, Serialize, ToSchema)]
pub struct InfoJson {
    pub version: String,
    pub flow_backends: Vec<String>,
    pub default_flow_backend: String,
    pub default_flow_preset: String,
    pub fusion_modes: Vec<String>,
    pub default_fusion: String,
    /// Loaded ONNX model files.
    pub models: Vec<String>,
    pub limits: LimitsJson,
    pub auth_required: bool,
}

#[derive(Debug, Clone, Serialize, ToSchema)]
pub struct LimitsJson {
    pub max_request_bytes: u64,
    pub max_frames: u32,
    pub max_pixels_per_frame: u64,
    pub max_targets: u32,
    pub workers: u32,
    pub queue_capacity: u32,
    pub deadline_ms: u64,
    pub track_window_frames: u32,
    pub track_window_bytes: u64,
    pub max_track_streams: u32,
}

impl From<InfoJson> for pb::InfoResponse {
    fn from(i: InfoJson) -> Self {
        let l = i.limits;
        pb::InfoResponse {
            version: i.version,
            flow_backends: i.flow_backends,
            default_flow_backend: i.default_flow_backend,
            default_flow_preset: i.default_flow_preset,
            fusion_modes: i.fusion_modes,
            default_fusion: i.default_fusion,
            models: i.models,
            limits: Some(pb::Limits {
                max_request_bytes: l.max_request_bytes,
                max_frames: l.max_frames,
                max_pixels_per_frame: l.max_pixels_per_frame,
                max_targets: l.max_targets,
                workers: l.workers,
                queue_capacity: l.queue_capacity,
                deadline_ms: l.deadline_ms,
                track_window_frames: l.track_window_frames,
                track_window_bytes: l.track_window_bytes,
                max_track_streams: l.max_track_streams,
            }),
            auth_required: i.auth_required,
        }
    }
}

#[derive(Debug, Serialize, ToSchema)]
pub struct StatusJson {
    /// `ok`, `ready`, `warming_up` or `draining`.
    pub status: &'static str,
}

/// Any binary file (PNG, NPY, raw float32).
#[derive(ToSchema)]
#[schema(value_type = String, format = Binary)]
pub struct BinaryFile(pub Vec<u8>);

// ---------------------------------------------------------------------------------------
// JSON -> neutral input

/// A REST body: the JSON request and, for multipart, the named binary parts.
pub struct RestBody {
    pub json: Bytes,
    pub parts: HashMap<String, Bytes>,
}

fn blob(data: &Option<String>, part: &Option<String>, parts: &HashMap<String, Bytes>, field: &str) -> Result<Bytes> {
    match (data, part) {
        (Some(_), Some(_)) => Err(Error::invalid(field, "give data or part, not both")),
        (Some(b64), None) => BASE64
            .decode(b64.as_bytes())
            .map(Bytes::from)
            .map_err(|e| Error::invalid(format!("{field}.data"), format!("bad base64: {e}"))),
        (None, Some(name)) => parts
            .get(name)
            .cloned()
            .ok_or_else(|| Error::invalid(format!("{field}.part"), format!("no multipart part named '{name}' in the request"))),
        (None, None) => Err(Error::invalid(field, "missing bytes: give data (base64) or part (the name of a multipart part)")),
    }
}

fn bad_pose(frame: usize) -> Error {
    Error::invalid(format!("frames[{frame}].pose"), "expected 4 rows of 4 numbers")
}

fn pose_rows(rows: &[Vec<f64>], frame: usize) -> Result<Vec<f64>> {
    if rows.len() != 4 || rows.iter().any(|r| r.len() != 4) {
        return Err(bad_pose(frame));
    }
    Ok(rows.iter().flatten().copied().collect())
}

/// The first (by name) multipart part that no `"part"` of the request refers to.
fn unreferenced_part<'a>(r: &EstimateRequestJson, parts: &'a HashMap<String, Bytes>) -> Option<&'a str> {
    let proposals = r.proposals.iter().flat_map(|p| std::iter::once(&p.depth.part).chain(p.confidence.as_ref().map(|c| &c.part)));
    let referenced: HashSet<&str> = r
        .frames
        .iter()
        .map(|f| &f.image.part)
        .chain(proposals)
        .chain(r.flows.iter().map(|f| &f.flow.part))
        .filter_map(|p| p.as_deref())
        .collect();
    parts.keys().map(String::as_str).filter(|k| !referenced.contains(k)).min()
}

/// A parsed JSON request as the neutral input; `parts` resolve `"part"` references, and
/// each of them must be referred to (a part the request does not name would be lost).
pub fn estimate_input(r: EstimateRequestJson, parts: &HashMap<String, Bytes>) -> Result<EstimateInput> {
    if let Some(name) = unreferenced_part(&r, parts) {
        return Err(Error::invalid("body", format!("the multipart part '{name}' is not referred to by the request (no image, map or flow has \"part\": \"{name}\")")));
    }
    let frames = r
        .frames
        .iter()
        .enumerate()
        .map(|(i, f)| {
            let field = format!("frames[{i}].image");
            let data = blob(&f.image.data, &f.image.part, parts, &field)?;
            let image = match f.image.format {
                ImageFormatJson::Encoded => ImageInput::Encoded(data),
                raw => {
                    let (Some(width), Some(height)) = (f.image.width, f.image.height) else {
                        return Err(Error::invalid(field, "a raw image needs its width and height"));
                    };
                    ImageInput::Raw { data, width, height, channels: if raw == ImageFormatJson::Rgb8 { 3 } else { 1 } }
                }
            };
            let pose = match (&f.c2w, &f.w2c) {
                (Some(m), None) => Some(PoseInput { matrix: pose_rows(m, i)?, convention: PoseConvention::CameraToWorld }),
                (None, Some(m)) => Some(PoseInput { matrix: pose_rows(m, i)?, convention: PoseConvention::WorldToCamera }),
                (Some(_), Some(_)) => return Err(Error::invalid(format!("frames[{i}].pose"), "give the pose as c2w or w2c, not both")),
                (None, None) => None,
            };
            Ok(FrameInput { name: f.name.clone(), image: Some(image), intrinsics: f.intrinsics.map(Intrinsics::from), pose })
        })
        .collect::<Result<Vec<_>>>()?;
    let map = |m: &MapJson, field: &str| -> Result<MapInput> {
        Ok(MapInput {
            encoding: m.encoding,
            width: m.width.unwrap_or(0),
            height: m.height.unwrap_or(0),
            scale: m.scale,
            data: blob(&m.data, &m.part, parts, field)?,
        })
    };
    let proposals = r
        .proposals
        .iter()
        .enumerate()
        .map(|(k, p)| {
            Ok(ProposalInput {
                target: p.target,
                depth: map(&p.depth, &format!("proposals[{k}].depth"))?,
                confidence: p.confidence.as_ref().map(|c| map(c, &format!("proposals[{k}].confidence"))).transpose()?,
            })
        })
        .collect::<Result<Vec<_>>>()?;
    let flows = r
        .flows
        .iter()
        .enumerate()
        .map(|(k, f)| {
            let field = format!("flows[{k}].flow");
            Ok(FlowPairInput {
                target: f.target,
                source: f.source,
                flow: FlowInput {
                    encoding: f.flow.encoding,
                    width: f.flow.width.unwrap_or(0),
                    height: f.flow.height.unwrap_or(0),
                    data: blob(&f.flow.data, &f.flow.part, parts, &field)?,
                },
            })
        })
        .collect::<Result<Vec<_>>>()?;
    let flow = FlowChoice {
        backend: r.flow.backend.map(|b| match b {
            FlowBackendJson::Builtin => FlowBackend::Builtin,
            FlowBackendJson::Onnx => FlowBackend::Onnx,
        }),
        preset: r.flow.preset.map(|p| match p {
            FlowPresetJson::Fast => Preset::Fast,
            FlowPresetJson::Medium => Preset::Medium,
            FlowPresetJson::Accurate => Preset::Accurate,
        }),
    };
    let output = OutputSpec::new(r.output.encoding, r.output.depth_scale.unwrap_or(DEFAULT_DEPTH_SCALE), "output.depth_scale", r.output.viz)?;
    Ok(EstimateInput {
        frames,
        intrinsics: r.intrinsics.map(Intrinsics::from),
        targets: r.targets,
        proposals,
        flows,
        options: r.options,
        flow,
        output,
    })
}

/// Parses the JSON request, naming the field of a type error
/// (`frames[2].intrinsics.fx: invalid type ...`); its lists are counted first
/// ([`check_lists`]).
pub fn parse_json(bytes: &[u8], limits: &Limits) -> Result<EstimateRequestJson> {
    check_lists(bytes, limits)?;
    crate::manifest::from_json(bytes).map_err(|e| match e.field {
        Some(field) => Error::invalid(field, e.message),
        None => Error::invalid("body", e.to_string()),
    })
}

/// Walks the JSON request without building it and holds its top-level `frames`,
/// `targets`, `proposals` and `flows` to [`Limits::list_cap`] and each frame's pose (`c2w`
/// or `w2c`) to 4 rows of 4 numbers: `[],` is 3 bytes of JSON and 24 parsed, `{"image":{}},`
/// 13 and some hundred. The request and a frame may also come as arrays of their fields
/// (serde reads a struct from either), and a target must be a number or a string (the
/// parser buffers a target's whole value before it refuses anything else). A body that is
/// not JSON is left to the parser, which stops at the same place; the walk reads every
/// value, so nothing after a bad one goes uncounted.
fn check_lists(bytes: &[u8], limits: &Limits) -> Result<()> {
    let found = RefCell::new(None);
    let walk = Walk { at: At::Request, limits, found: &found };
    let _ = serde::de::DeserializeSeed::deserialize(walk, &mut serde_json::Deserializer::from_slice(bytes));
    found.into_inner().map_or(Ok(()), Err)
}

/// Where in the request [`Walk`] is.
#[derive(Clone, Copy)]
enum At {
    Request,
    List(List),
    Target(usize),
    Frame(usize),
    Pose(usize),
    PoseRow(usize),
    Other,
}

/// One value of [`check_lists`]'s walk; the first list found too long is left in `found`
/// and the walk stopped.
#[derive(Clone, Copy)]
struct Walk<'a> {
    at: At,
    limits: &'a Limits,
    found: &'a RefCell<Option<Error>>,
}

impl Walk<'_> {
    fn to(self, at: At) -> Self {
        Walk { at, ..self }
    }

    /// Where the value of field `key` of the struct at `self.at` is.
    fn field(self, key: Option<&str>) -> At {
        match (self.at, key) {
            (At::Request, Some("frames")) => At::List(List::Frames),
            (At::Request, Some("targets")) => At::List(List::Targets),
            (At::Request, Some("proposals")) => At::List(List::Proposals),
            (At::Request, Some("flows")) => At::List(List::Flows),
            (At::Frame(i), Some("c2w" | "w2c")) => At::Pose(i),
            _ => At::Other,
        }
    }

    /// A target given as an array or an object.
    fn bad_target<E: serde::de::Error>(self) -> Option<E> {
        match self.at {
            At::Target(k) => Some(self.stop(Error::invalid(format!("targets[{k}]"), "expected a frame index or a frame name"))),
            _ => None,
        }
    }

    fn stop<E: serde::de::Error>(self, error: Error) -> E {
        *self.found.borrow_mut() = Some(error);
        E::custom("stopped")
    }
}

/// The names of `T`'s fields in the order serde reads them from an array (what its derived
/// `Deserialize` hands to `deserialize_struct`).
fn struct_fields<T: serde::de::DeserializeOwned>() -> &'static [&'static str] {
    struct Probe<'a>(&'a mut &'static [&'static str]);
    impl<'de> serde::Deserializer<'de> for Probe<'_> {
        type Error = serde::de::value::Error;
        fn deserialize_any<V: serde::de::Visitor<'de>>(self, _: V) -> std::result::Result<V::Value, Self::Error> {
            Err(serde::de::Error::custom("not a struct"))
        }
        fn deserialize_struct<V: serde::de::Visitor<'de>>(self, _: &'static str, fields: &'static [&'static str], _: V) -> std::result::Result<V::Value, Self::Error> {
            *self.0 = fields;
            Err(serde::de::Error::custom("fields read"))
        }
        serde::forward_to_deserialize_any! {
            bool i8 i16 i32 i64 i128 u8 u16 u32 u64 u128 f32 f64 char str string bytes byte_buf option unit unit_struct newtype_struct seq tuple tuple_struct map enum identifier ignored_any
        }
    }
    let mut fields: &'static [&'static str] = &[];
    let _ = T::deserialize(Probe(&mut fields));
    fields
}

/// The key of a map in [`Walk`], as one of the names it looks for.
struct Key(Option<&'static str>);

impl<'de> Deserialize<'de> for Key {
    fn deserialize<D: serde::Deserializer<'de>>(d: D) -> std::result::Result<Self, D::Error> {
        struct Names;
        impl serde::de::Visitor<'_> for Names {
            type Value = Key;
            fn expecting(&self, f: &mut std::fmt::Formatter) -> std::fmt::Result {
                f.write_str("a key")
            }
            fn visit_str<E>(self, key: &str) -> std::result::Result<Key, E> {
                Ok(Key(["frames", "targets", "proposals", "flows", "c2w", "w2c"].into_iter().find(|&k| k == key)))
            }
        }
        d.deserialize_str(Names)
    }
}

impl<'de> serde::de::DeserializeSeed<'de> for Walk<'_> {
    type Value = ();
    fn deserialize<D: serde::Deserializer<'de>>(self, d: D) -> std::result::Result<(), D::Error> {
        d.deserialize_any(self)
    }
}

impl<'de> serde::de::Visitor<'de> for Walk<'_> {
    type Value = ();
    fn expecting(&self, f: &mut std::fmt::Formatter) -> std::fmt::Result {
        f.write_str("any JSON value")
    }
    fn visit_bool<E>(self, _: bool) -> std::result::Result<(), E> {
        Ok(())
    }
    fn visit_i64<E>(self, _: i64) -> std::result::Result<(), E> {
        Ok(())
    }
    fn visit_u64<E>(self, _: u64) -> std::result::Result<(), E> {
        Ok(())
    }
    fn visit_f64<E>(self, _: f64) -> std::result::Result<(), E> {
        Ok(())
    }
    fn visit_str<E>(self, _: &str) -> std::result::Result<(), E> {
        Ok(())
    }
    fn visit_unit<E>(self) -> std::result::Result<(), E> {
        Ok(())
    }
    fn visit_map<A: serde::de::MapAccess<'de>>(self, mut map: A) -> std::result::Result<(), A::Error> {
        if let Some(e) = self.bad_target() {
            return Err(e);
        }
        while let Some(Key(key)) = map.next_key()? {
            map.next_value_seed(self.to(self.field(key)))?;
        }
        Ok(())
    }
    fn visit_seq<A: serde::de::SeqAccess<'de>>(self, mut seq: A) -> std::result::Result<(), A::Error> {
        let mut cap = match self.at {
            At::List(list) => Some((self.limits.list_cap(list), self.limits.too_many(list))),
            At::Pose(i) | At::PoseRow(i) => Some((4, bad_pose(i))),
            _ => None,
        };
        if let Some(e) = self.bad_target() {
            return Err(e);
        }
        let fields = match self.at {
            At::Request => struct_fields::<EstimateRequestJson>(),
            At::Frame(_) => struct_fields::<FrameJson>(),
            _ => &[],
        };
        let item = |n: usize| match self.at {
            At::Request | At::Frame(_) => self.field(fields.get(n).copied()),
            At::List(List::Frames) => At::Frame(n),
            At::List(List::Targets) => At::Target(n),
            At::Pose(i) => At::PoseRow(i),
            _ => At::Other,
        };
        let mut n = 0;
        while seq.next_element_seed(self.to(item(n)))?.is_some() {
            n += 1;
            if cap.as_ref().is_some_and(|(max, _)| n > *max)
                && let Some((_, error)) = cap.take()
            {
                return Err(self.stop(error));
            }
        }
        Ok(())
    }
}

// ---------------------------------------------------------------------------------------
// Handlers

/// What the worker hands back: a body and its content type and headers.
struct Reply {
    content_type: &'static str,
    headers: Vec<(&'static str, String)>,
    body: Vec<u8>,
}

fn respond(done: Estimated, query: &EstimateQuery) -> Result<Reply> {
    let Estimated { prepared, targets, timings } = done;
    if let Some(format) = query.format {
        let target = query.target.expect("checked before");
        let Some(e) = targets.into_iter().find(|t| t.summary.index == target).map(|t| t.encoded) else {
            return Err(Error::invalid("target", format!("frame {target} is not among the request's targets")));
        };
        if format == FileFormat::Viz {
            return Ok(Reply { content_type: "image/png", headers: vec![], body: e.viz_png.unwrap_or_default() });
        }
        let m = if query.map == Some(WhichMap::Confidence) { e.confidence } else { e.depth };
        let mut headers = vec![("x-flowdepth-width", m.width.to_string()), ("x-flowdepth-height", m.height.to_string())];
        if let Some(s) = m.scale {
            headers.push(("x-flowdepth-scale", s.to_string()));
            headers.push(("x-flowdepth-saturated", m.saturated.to_string()));
        }
        let content_type = match format {
            FileFormat::Png16 => "image/png",
            _ => "application/octet-stream",
        };
        return Ok(Reply { content_type, headers, body: m.data });
    }
    let (summaries, encoded): (Vec<_>, Vec<_>) = targets.into_iter().map(|t| (t.summary, t.encoded)).unzip();
    let maps = summaries
        .iter()
        .zip(encoded)
        .map(|(t, e)| TargetMapsJson {
            index: t.index,
            name: t.name.clone(),
            depth: e.depth.into(),
            confidence: e.confidence.into(),
            viz_png: e.viz_png.map(|p| BASE64.encode(p)),
        })
        .collect();
    let summary = Summary::new(&prepared.options, summaries);
    let response = EstimateResponseJson {
        summary: serde_json::to_value(&summary).map_err(|e| Error::Internal(format!("summary JSON: {e}")))?,
        maps,
        timings,
    };
    let body = serde_json::to_vec(&response).map_err(|e| Error::Internal(format!("response JSON: {e}")))?;
    Ok(Reply { content_type: "application/json", headers: vec![], body })
}

fn body_error(status: StatusCode, text: String, limit: usize) -> Error {
    if status == StatusCode::PAYLOAD_TOO_LARGE {
        Error::too_large("body", format!("the request body exceeds the limit of {limit} bytes (--max-request-bytes)"))
    } else {
        Error::invalid("body", text)
    }
}

/// Reads and drops up to `cap` bytes of a body that will not be used, for at most 5 s,
/// before the error answer: a client still sending it then reads the answer instead of a
/// connection reset (a "lingering close"; beyond the cap the connection closes anyway).
async fn drain(mut stream: BodyDataStream, cap: usize) {
    use tokio_stream::StreamExt;
    let _ = tokio::time::timeout(std::time::Duration::from_secs(5), async {
        let mut seen = 0;
        while seen < cap {
            match stream.next().await {
                Some(Ok(chunk)) => seen += chunk.len(),
                _ => break,
            }
        }
    })
    .await;
}

/// A body's stream shared with whoever may take it back ([`read_body`]'s drain).
struct Reclaimable(Arc<Mutex<Option<BodyDataStream>>>);

impl tokio_stream::Stream for Reclaimable {
    type Item = std::result::Result<Bytes, axum::Error>;

    fn poll_next(self: std::pin::Pin<&mut Self>, cx: &mut std::task::Context<'_>) -> std::task::Poll<Option<Self::Item>> {
        match self.0.lock().unwrap_or_else(|p| p.into_inner()).as_mut() {
            Some(stream) => std::pin::Pin::new(stream).poll_next(cx),
            None => std::task::Poll::Ready(None),
        }
    }
}

async fn read_body(request: Request, limits: &Limits) -> Result<RestBody> {
    let limit = limits.max_request_bytes;
    let content_type = request.headers().get(header::CONTENT_TYPE).and_then(|v| v.to_str().ok()).unwrap_or("").to_ascii_lowercase();
    if let Some(length) = request.headers().get(header::CONTENT_LENGTH).and_then(|v| v.to_str().ok()).and_then(|v| v.parse::<usize>().ok())
        && length > limit
    {
        drain(request.into_body().into_data_stream(), length.min(limit.saturating_mul(2))).await;
        return Err(body_error(StatusCode::PAYLOAD_TOO_LARGE, String::new(), limit));
    }
    if content_type.starts_with("application/json") {
        let json = Bytes::from_request(request, &()).await.map_err(|e| body_error(e.status(), e.body_text(), limit))?;
        return Ok(RestBody { json, parts: HashMap::new() });
    }
    if content_type.starts_with("multipart/form-data") {
        // The parser reads the body through `rest`, so that what it leaves can be drained.
        let (head, body) = request.into_parts();
        let rest = Arc::new(Mutex::new(Some(body.into_data_stream())));
        let request = Request::from_parts(head, axum::body::Body::from_stream(Reclaimable(rest.clone())));
        let mut multipart = Multipart::from_request(request, &()).await.map_err(|e| body_error(e.status(), e.body_text(), limit))?;
        let mut json = None;
        let mut parts = HashMap::new();
        let most = limits.list_cap(List::Parts);
        while let Some(field) = multipart.next_field().await.map_err(|e| body_error(e.status(), format!("bad multipart body: {}", e.body_text()), limit))? {
            // A million empty parts took a 60 MB body to 212 MiB and 2 s of parsing.
            if parts.len() + usize::from(json.is_some()) == most {
                let left = rest.lock().unwrap_or_else(|p| p.into_inner()).take();
                if let Some(left) = left {
                    drain(left, limit.saturating_mul(2)).await;
                }
                return Err(limits.too_many(List::Parts));
            }
            let Some(name) = field.name().map(str::to_string) else {
                return Err(Error::invalid("body", "a multipart part has no name"));
            };
            let data = field.bytes().await.map_err(|e| body_error(e.status(), format!("bad multipart part '{name}': {}", e.body_text()), limit))?;
            let repeated = if name == "request" { json.replace(data).is_some() } else { parts.insert(name.clone(), data).is_some() };
            if repeated {
                return Err(Error::invalid("body", format!("two multipart parts are named '{name}'")));
            }
        }
        let json = json.ok_or_else(|| Error::invalid("request", "missing multipart part 'request' (the JSON request)"))?;
        return Ok(RestBody { json, parts });
    }
    let shown = if content_type.is_empty() { "none".to_string() } else { content_type };
    Err(Error::UnsupportedMediaType(format!("expected application/json or multipart/form-data, got {shown}")))
}

fn authorization(request: &Request) -> Option<String> {
    request.headers().get(header::AUTHORIZATION).and_then(|v| v.to_str().ok()).map(String::from)
}

/// Depth and confidence for the targets of a window.
#[utoipa::path(
    post,
    path = "/v1/estimate",
    tag = "depth",
    params(EstimateQuery),
    request_body(content(
        (EstimateRequestJson = "application/json"),
        (MultipartRequest = "multipart/form-data"),
    )),
    responses(
        (status = 200, description = "Per-target depth and confidence (JSON), or with ?target&format the bare file",
            content((EstimateResponseJson = "application/json"), (BinaryFile = "image/png"), (BinaryFile = "application/octet-stream"))),
        (status = 400, description = "Invalid input; the message names the field", body = ErrorBody),
        (status = 401, description = "Missing or wrong bearer token", body = ErrorBody),
        (status = 413, description = "A limit: body bytes, frames, pixels per frame, targets", body = ErrorBody),
        (status = 415, description = "Not JSON or multipart", body = ErrorBody),
        (status = 429, description = "Queue full; see Retry-After", body = ErrorBody),
        (status = 503, description = "Warming up or shutting down", body = ErrorBody),
        (status = 504, description = "Deadline exceeded", body = ErrorBody),
        (status = 500, description = "Server failure", body = ErrorBody),
    ),
    security((), ("bearer" = [])),
)]
async fn estimate(State(state): State<Arc<AppState>>, query: std::result::Result<Query<EstimateQuery>, QueryRejection>, request: Request) -> Response {
    let _in_flight = state.in_flight();
    let result = async {
        state.admit(authorization(&request).as_deref())?;
        let Query(query) = query.map_err(|e| Error::invalid("query", e.body_text()))?;
        if query.format.is_some() != query.target.is_some() {
            return Err(Error::invalid("query", "target and format go together (?target=<frame index>&format=png16|npy|float32|viz)"));
        }
        if query.map.is_some() && matches!(query.format, None | Some(FileFormat::Viz)) {
            return Err(Error::invalid("query", "map picks the file of ?target&format=png16|npy|float32 (viz is always the colourised depth)"));
        }
        let limits = *state.inference.limits();
        let _place = match state.inference.hold() {
            Ok(place) => place,
            Err(e) => {
                // Read and drop the body first, as for a 413: a client still sending gets
                // the 429 rather than a reset connection.
                drain(request.into_body().into_data_stream(), limits.max_request_bytes.saturating_mul(2)).await;
                return Err(e);
            }
        };
        // A body that stops arriving would hold its place for ever.
        let body = tokio::time::timeout(limits.deadline, read_body(request, &limits))
            .await
            .map_err(|_| Error::DeadlineExceeded(format!("the request body did not arrive within {} ms (--deadline-ms)", limits.deadline.as_millis())))??;
        let deadline = Instant::now() + limits.deadline;
        let metrics = state.metrics.clone();
        state
            .inference
            .run(deadline, move |engine, ctx| {
                let parse = || {
                    let mut input = estimate_input(parse_json(&body.json, &limits)?, &body.parts)?;
                    if let (Some(t), Some(format)) = (query.target, query.format) {
                        if input.targets.is_none() {
                            input.targets = Some(vec![TargetRef::Index(t)]);
                        }
                        match format {
                            FileFormat::Png16 => input.output.encoding = MapEncoding::Png16,
                            FileFormat::Npy => input.output.encoding = MapEncoding::Npy,
                            FileFormat::Float32 => input.output.encoding = MapEncoding::Float32,
                            FileFormat::Viz => input.output.viz = true,
                        }
                    }
                    Ok(input)
                };
                estimate_job(engine, ctx, &metrics, parse, |done| respond(done, &query))
            })
            .await
    }
    .await;
    match result {
        Ok(reply) => {
            let mut response = (StatusCode::OK, reply.body).into_response();
            let headers = response.headers_mut();
            headers.insert(header::CONTENT_TYPE, HeaderValue::from_static(reply.content_type));
            for (k, v) in reply.headers {
                if let Ok(v) = HeaderValue::from_str(&v) {
                    headers.insert(k, v);
                }
            }
            response
        }
        Err(e) => ApiError(e).into_response(),
    }
}

/// Version, backends, loaded models and limits.
#[utoipa::path(get, path = "/v1/info", tag = "service",
    responses((status = 200, body = InfoJson), (status = 401, body = ErrorBody)),
    security((), ("bearer" = [])))]
async fn info(State(state): State<Arc<AppState>>, request: Request) -> std::result::Result<Json<InfoJson>, ApiError> {
    state.authorize(authorization(&request).as_deref())?;
    Ok(Json(state.info()))
}

/// Liveness: 200 while the process serves.
#[utoipa::path(get, path = "/healthz", tag = "service", responses((status = 200, body = StatusJson)))]
async fn healthz() -> Json<StatusJson> {
    Json(StatusJson { status: "ok" })
}

/// Readiness: 200 once warm-up (one small estimate through the loaded flow and fusion)
/// is done; 503 before, and while draining.
#[utoipa::path(get, path = "/readyz", tag = "service", responses((status = 200, body = StatusJson), (status = 503, body = StatusJson)))]
async fn readyz(State(state): State<Arc<AppState>>) -> (StatusCode, Json<StatusJson>) {
    if state.is_ready() {
        (StatusCode::OK, Json(StatusJson { status: "ready" }))
    } else {
        let status = if state.is_draining() { "draining" } else { "warming_up" };
        (StatusCode::SERVICE_UNAVAILABLE, Json(StatusJson { status }))
    }
}

/// Prometheus metrics (text exposition format).
#[utoipa::path(get, path = "/metrics", tag = "service", responses((status = 200, content_type = "text/plain", body = String)))]
async fn metrics(State(state): State<Arc<AppState>>) -> Response {
    let mut response = state.metrics.render().into_response();
    response.headers_mut().insert(header::CONTENT_TYPE, HeaderValue::from_static("text/plain; version=0.0.4"));
    response
}

#[derive(OpenApi)]
#[openapi(
    info(title = "flowdepth", description = "Dense metric video depth from flow-to-depth proposals. The gRPC API (proto/flowdepth/v1/flowdepth.proto) has the same semantics."),
    modifiers(&BearerAuth),
)]
struct ApiDoc;

struct BearerAuth;

impl utoipa::Modify for BearerAuth {
    fn modify(&self, openapi: &mut utoipa::openapi::OpenApi) {
        use utoipa::openapi::security::{HttpAuthScheme, HttpBuilder, SecurityScheme};
        let components = openapi.components.get_or_insert_with(Default::default);
        components.add_security_scheme("bearer", SecurityScheme::Http(HttpBuilder::new().scheme(HttpAuthScheme::Bearer).build()));
    }
}

/// REST routes by HTTP status into `flowdepth_requests_total`.
async fn count(State(state): State<Arc<AppState>>, request: Request, next: Next) -> Response {
    let route = request.extensions().get::<MatchedPath>().map(|p| p.as_str().to_string()).unwrap_or_else(|| "unmatched".into());
    let started = Instant::now();
    let response = next.run(request).await;
    state.metrics.observe_request(&route, response.status().as_str(), started.elapsed());
    response
}

/// Unknown paths: UNIMPLEMENTED for gRPC requests, 404 with a JSON error otherwise.
pub async fn fallback(request: Request) -> Response {
    let grpc = request.headers().get(header::CONTENT_TYPE).and_then(|v| v.to_str().ok()).is_some_and(|v| v.starts_with("application/grpc"));
    if grpc {
        return tonic::Status::unimplemented(format!("no gRPC method {}", request.uri().path())).into_http();
    }
    let body = ErrorBody {
        error: super::error::ErrorDetail { code: "not_found", field: None, message: format!("no route {} {}", request.method(), request.uri().path()), retry_after_s: None },
    };
    (StatusCode::NOT_FOUND, Json(body)).into_response()
}

/// The OpenAPI document of the REST API.
pub fn openapi() -> utoipa::openapi::OpenApi {
    api_router().split_for_parts().1
}

fn api_router() -> OpenApiRouter<Arc<AppState>> {
    OpenApiRouter::with_openapi(ApiDoc::openapi())
        .routes(routes!(estimate))
        .routes(routes!(info))
        .routes(routes!(healthz))
        .routes(routes!(readyz))
        .routes(routes!(metrics))
}

/// The REST router (gRPC routes are merged beside it by the server).
pub fn router(state: Arc<AppState>) -> axum::Router {
    let limit = state.inference.limits().max_request_bytes;
    let (router, openapi) = api_router().split_for_parts();
    router
        .merge(SwaggerUi::new("/docs").url("/openapi.json", openapi))
        .route_layer(middleware::from_fn_with_state(state.clone(), count))
        .layer(DefaultBodyLimit::max(limit))
        .with_state(state)
}
