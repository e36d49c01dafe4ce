//! The transport-neutral request both front ends build ([`EstimateInput`]), its
//! validation and decoding into the core's types ([`prepare`]), and the encoding of the
//! results ([`answer_target`]). Every error names its field the same way for REST and
//! gRPC: `frames[3].pose`, `frames[0].image`, `proposals[1].depth`, `flows[0].flow`,
//! `targets[2]`, `options.fusion`.

use std::collections::BTreeMap;
use std::io::Cursor;

use bytes::Bytes;

use super::Limits;
use super::config::FlowBackend;
use crate::camera::{Intrinsics, PoseConvention, pose_from_rows, to_camera_to_world};
use crate::error::{Error, Result};
use crate::flow::builtin::Preset;
use crate::grid::{FlowField, Grid, ScalarMap};
use crate::io::{depth, flo, image as img, kitti_flow, npy, viz};
use crate::outputs::{OutputOptions, TargetSummary, target_summary};
use crate::pipeline::{ExternalProposal, Frame, Options, TargetResult, ms_since};

/// Image bytes: PNG/JPEG, or raw pixels.
#[derive(Debug, Clone)]
pub enum ImageInput {
    Encoded(Bytes),
    /// `channels` 3 (RGB8) or 1 (gray8).
    Raw { data: Bytes, width: usize, height: usize, channels: usize },
}

/// A 4x4 pose as the client sent it.
#[derive(Debug, Clone)]
pub struct PoseInput {
    /// Row-major; must hold 16 numbers.
    pub matrix: Vec<f64>,
    pub convention: PoseConvention,
}

/// One frame as the client sent it; missing parts are errors (or defaults) in [`prepare`].
#[derive(Debug, Clone, Default)]
pub struct FrameInput {
    pub name: Option<String>,
    pub image: Option<ImageInput>,
    pub intrinsics: Option<Intrinsics>,
    pub pose: Option<PoseInput>,
}

/// How a dense scalar map travels.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Serialize, serde::Deserialize, utoipa::ToSchema)]
#[serde(rename_all = "snake_case")]
pub enum MapEncoding {
    /// float32 little-endian, row-major, with width and height.
    #[default]
    Float32,
    /// 16-bit grayscale PNG of round(value * scale).
    Png16,
    /// NumPy .npy float32 (height, width).
    Npy,
}

/// How a flow field travels.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Serialize, serde::Deserialize, utoipa::ToSchema)]
#[serde(rename_all = "snake_case")]
pub enum FlowEncoding {
    /// float32 little-endian (du, dv) pairs, row-major, with width and height.
    #[default]
    Float32,
    /// Middlebury .flo.
    Flo,
    /// NumPy .npy float32 (height, width, 2).
    Npy,
    /// KITTI 16-bit flow PNG.
    KittiPng,
}

/// A dense map as the client sent it.
#[derive(Debug, Clone)]
pub struct MapInput {
    pub encoding: MapEncoding,
    pub width: usize,
    pub height: usize,
    pub scale: Option<f32>,
    pub data: Bytes,
}

/// A flow field as the client sent it.
#[derive(Debug, Clone)]
pub struct FlowInput {
    pub encoding: FlowEncoding,
    pub width: usize,
    pub height: usize,
    pub data: Bytes,
}

#[derive(Debug, Clone)]
pub struct ProposalInput {
    pub target: usize,
    pub depth: MapInput,
    pub confidence: Option<MapInput>,
}

#[derive(Debug, Clone)]
pub struct FlowPairInput {
    pub target: usize,
    pub source: usize,
    pub flow: FlowInput,
}

/// A target by frame index or by name.
#[derive(Debug, Clone, PartialEq, Eq, serde::Deserialize, utoipa::ToSchema)]
#[serde(untagged)]
pub enum TargetRef {
    Index(usize),
    Name(String),
}

/// Which flow a request asks for; `None`: the server's default.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct FlowChoice {
    pub backend: Option<FlowBackend>,
    pub preset: Option<Preset>,
}

/// How the results are encoded (checked: build it with [`OutputSpec::new`]).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct OutputSpec {
    pub encoding: MapEncoding,
    /// PNG16 depth: stored value per metre.
    pub depth_scale: f32,
    pub viz: bool,
}

impl OutputSpec {
    /// Checks the PNG16 depth scale (`field` names it): finite and at least 1, so that a
    /// step is at most 1 m (below that every depth under a metre would be stored as one
    /// step, and far depths too as the same few values).
    pub fn new(encoding: MapEncoding, depth_scale: f32, field: &'static str, viz: bool) -> Result<OutputSpec> {
        if !(depth_scale.is_finite() && depth_scale >= 1.0) {
            return Err(Error::invalid(field, format!("must be a finite number >= 1 (stored values per metre), got {depth_scale}")));
        }
        Ok(OutputSpec { encoding, depth_scale, viz })
    }
}

/// Default PNG16 depth scale (KITTI's 256 per metre: up to 255.99 m).
pub const DEFAULT_DEPTH_SCALE: f32 = 256.0;
/// PNG16 confidence scale: 1.0 is stored as 65534.
pub const CONFIDENCE_SCALE: f32 = 65534.0;

/// One estimate request, whichever transport it came by.
#[derive(Debug, Clone)]
pub struct EstimateInput {
    pub frames: Vec<FrameInput>,
    /// Intrinsics of the frames that give none.
    pub intrinsics: Option<Intrinsics>,
    pub targets: Option<Vec<TargetRef>>,
    pub proposals: Vec<ProposalInput>,
    pub flows: Vec<FlowPairInput>,
    pub options: Options,
    pub flow: FlowChoice,
    pub output: OutputSpec,
}

/// A decoded, validated request, ready for [`super::service::Engine::estimate`].
#[derive(Debug, Clone)]
pub struct Prepared {
    pub frames: Vec<Frame>,
    pub targets: Option<Vec<usize>>,
    pub external: BTreeMap<usize, Vec<ExternalProposal>>,
    pub supplied: BTreeMap<(usize, usize), FlowField>,
    pub options: Options,
    pub flow: FlowChoice,
    pub output: OutputSpec,
}

/// The width and height of PNG/JPEG bytes from their header, without decoding.
fn encoded_size(bytes: &[u8]) -> Option<(usize, usize)> {
    let reader = ::image::ImageReader::new(Cursor::new(bytes)).with_guessed_format().ok()?;
    let (w, h) = reader.into_dimensions().ok()?;
    Some((w as usize, h as usize))
}

fn check_pixels(width: usize, height: usize, field: &str, limits: &Limits) -> Result<()> {
    let pixels = width.saturating_mul(height);
    if pixels > limits.max_pixels {
        return Err(Error::too_large(
            field,
            format!("{width}x{height} = {pixels} pixels exceeds the limit of {} pixels per frame (--max-pixels)", limits.max_pixels),
        ));
    }
    Ok(())
}

/// Decodes one frame's image (after checking its size against the limit).
pub fn decode_image(image: &ImageInput, field: &str, limits: &Limits) -> Result<Grid<[u8; 3]>> {
    match image {
        ImageInput::Encoded(bytes) => {
            if bytes.is_empty() {
                return Err(Error::invalid(field, "image is empty (0 bytes)"));
            }
            if let Some((w, h)) = encoded_size(bytes) {
                check_pixels(w, h, field, limits)?;
            }
            img::decode_image(bytes).map_err(|m| Error::invalid(field, m))
        }
        ImageInput::Raw { data, width, height, channels } => {
            check_pixels(*width, *height, field, limits)?;
            img::rgb_from_raw(data, *width, *height, *channels).map_err(|m| Error::invalid(field, format!("raw image: {m}")))
        }
    }
}

/// Decodes and validates frame `i`: image, intrinsics (its own, else `default`), pose.
pub fn decode_frame(i: usize, frame: &FrameInput, default: Option<&Intrinsics>, limits: &Limits) -> Result<Frame> {
    let field = |name: &str| format!("frames[{i}].{name}");
    let image = frame.image.as_ref().ok_or_else(|| Error::invalid(field("image"), "missing: every frame needs an image"))?;
    let k = frame
        .intrinsics
        .or(default.copied())
        .ok_or_else(|| Error::invalid(field("intrinsics"), "missing: give intrinsics for the frame or for the whole window"))?;
    // Their own numbers before the image is decoded; against its size after.
    k.validate(&field("intrinsics"))?;
    let pose = frame.pose.as_ref().ok_or_else(|| Error::invalid(field("pose"), "missing: every frame needs a 4x4 pose"))?;
    if pose.matrix.len() != 16 {
        return Err(Error::invalid(field("pose"), format!("expected 16 numbers (a 4x4 matrix row by row), got {}", pose.matrix.len())));
    }
    let rows: [[f64; 4]; 4] = std::array::from_fn(|r| std::array::from_fn(|c| pose.matrix[r * 4 + c]));
    let c2w = to_camera_to_world(pose_from_rows(&rows, &field("pose"))?, pose.convention);
    let image = decode_image(image, &field("image"), limits)?;
    k.validate_for_image(image.width, image.height, &field("intrinsics"))?;
    let name = frame.name.clone().filter(|n| !n.is_empty()).unwrap_or_else(|| format!("{i:03}"));
    Ok(Frame { name, image, intrinsics: k, c2w })
}

/// Checks a raw little-endian float32 buffer of `width` x `height` pixels with `channels`
/// floats each (`what` names it in errors) and yields its floats.
fn raw_f32s<'a>(data: &'a [u8], w: usize, h: usize, channels: usize, what: &str, field: &str) -> Result<impl Iterator<Item = f32> + 'a> {
    let bad = |m: String| Error::invalid(field, m);
    if w == 0 || h == 0 {
        return Err(bad(format!("float32 {what}s need a width and height, got {w}x{h}")));
    }
    let want = w.checked_mul(h).and_then(|n| n.checked_mul(4 * channels)).ok_or_else(|| bad(format!("absurd size {w}x{h}")))?;
    if data.len() != want {
        return Err(bad(format!("{w}x{h} float32 {what} needs {want} bytes, got {}", data.len())));
    }
    Ok(data.chunks_exact(4).map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]])))
}

/// A map or flow of `what` for `frame` must have the frame's size.
fn check_frame_size((width, height): (usize, usize), frame: &Frame, what: &str, field: &str) -> Result<()> {
    let (w, h) = (frame.image.width, frame.image.height);
    if (width, height) != (w, h) {
        return Err(Error::invalid(field, format!("{what} is {width}x{height} but frame '{}' is {w}x{h}", frame.name)));
    }
    Ok(())
}

/// Checks a PNG's size from its header against `frame` before it is decoded: a PNG of a
/// few hundred kilobytes can declare gigabytes of pixels. (The other encodings carry every
/// value in their bytes, which the request size bounds.)
fn check_png_header(bytes: &[u8], frame: &Frame, what: &str, field: &str) -> Result<()> {
    encoded_size(bytes).map_or(Ok(()), |size| check_frame_size(size, frame, what, field))
}

/// Decodes a dense map (depth or confidence) for `frame`.
pub fn decode_map(map: &MapInput, frame: &Frame, field: &str) -> Result<ScalarMap> {
    let bad = |m: String| Error::invalid(field, m);
    match map.encoding {
        MapEncoding::Float32 => {
            let data = raw_f32s(&map.data, map.width, map.height, 1, "map", field)?.collect();
            Ok(Grid { width: map.width, height: map.height, data })
        }
        MapEncoding::Png16 => {
            let scale = map.scale.ok_or_else(|| Error::invalid(format!("{field}.scale"), "a 16-bit PNG map needs its scale (stored value per unit)"))?;
            check_png_header(&map.data, frame, "map", field)?;
            depth::decode_depth_png(&map.data, scale).map_err(bad)
        }
        MapEncoding::Npy => npy::decode_npy_map(&map.data).map_err(bad),
    }
}

/// Decodes a flow field from `frame`, of its size; KITTI pixels marked invalid become NaN
/// (and are then rejected: the pipeline needs a dense flow).
pub fn decode_flow(flow: &FlowInput, frame: &Frame, field: &str) -> Result<FlowField> {
    let bad = |m: String| Error::invalid(field, m);
    let decoded = match flow.encoding {
        FlowEncoding::Float32 => {
            let mut v = raw_f32s(&flow.data, flow.width, flow.height, 2, "flow", field)?;
            let data = std::iter::from_fn(|| Some([v.next()?, v.next()?])).collect();
            Ok(Grid { width: flow.width, height: flow.height, data })
        }
        FlowEncoding::Flo => flo::decode_flo(&flow.data).map_err(bad),
        FlowEncoding::Npy => npy::decode_npy_flow(&flow.data).map_err(bad),
        FlowEncoding::KittiPng => {
            check_png_header(&flow.data, frame, "flow", field)?;
            let (mut f, valid) = kitti_flow::decode_kitti_flow_png(&flow.data).map_err(bad)?;
            for (uv, ok) in f.data.iter_mut().zip(&valid.data) {
                if !ok {
                    *uv = [f32::NAN; 2];
                }
            }
            Ok(f)
        }
    }?;
    check_frame_size((decoded.width, decoded.height), frame, "flow", field)?;
    Ok(decoded)
}

/// Validates and decodes a request within `limits`.
pub fn prepare(input: EstimateInput, limits: &Limits) -> Result<Prepared> {
    let n = input.frames.len();
    if n == 0 {
        return Err(Error::invalid("frames", "the window has no frames"));
    }
    if n > limits.max_frames {
        return Err(Error::too_large("frames", format!("{n} frames exceed the limit of {} per window (--max-frames)", limits.max_frames)));
    }
    if let Some(k) = &input.intrinsics {
        k.validate("intrinsics")?;
    }
    let frames = input.frames.iter().enumerate().map(|(i, f)| decode_frame(i, f, input.intrinsics.as_ref(), limits)).collect::<Result<Vec<_>>>()?;
    let targets = input
        .targets
        .map(|refs| {
            if refs.len() > limits.max_targets {
                return Err(Error::too_large("targets", format!("{} targets exceed the limit of {} per request (--max-targets)", refs.len(), limits.max_targets)));
            }
            refs.iter()
                .enumerate()
                .map(|(i, r)| match r {
                    TargetRef::Index(t) => Ok(*t),
                    TargetRef::Name(name) => frames
                        .iter()
                        .position(|f| &f.name == name)
                        .ok_or_else(|| Error::invalid(format!("targets[{i}]"), format!("no frame is named '{name}'"))),
                })
                .collect::<Result<Vec<_>>>()
        })
        .transpose()?;
    let in_range = |field: String, t: usize| {
        if t < n { Ok(t) } else { Err(Error::invalid(field, format!("frame {t} is out of range (the window has {n} frames)"))) }
    };
    let mut external: BTreeMap<usize, Vec<ExternalProposal>> = BTreeMap::new();
    for (k, p) in input.proposals.iter().enumerate() {
        let t = in_range(format!("proposals[{k}].target"), p.target)?;
        let depth = decode_map(&p.depth, &frames[t], &format!("proposals[{k}].depth"))?;
        let confidence = p.confidence.as_ref().map(|c| decode_map(c, &frames[t], &format!("proposals[{k}].confidence"))).transpose()?;
        external.entry(t).or_default().push(ExternalProposal { depth, confidence });
    }
    let mut supplied = BTreeMap::new();
    for (k, f) in input.flows.iter().enumerate() {
        let t = in_range(format!("flows[{k}].target"), f.target)?;
        let s = in_range(format!("flows[{k}].source"), f.source)?;
        if t == s {
            return Err(Error::invalid(format!("flows[{k}]"), format!("target and source are both frame {t}")));
        }
        let flow = decode_flow(&f.flow, &frames[t], &format!("flows[{k}].flow"))?;
        if supplied.insert((t, s), flow).is_some() {
            return Err(Error::invalid(format!("flows[{k}]"), format!("a second flow for target {t} and source {s}")));
        }
    }
    Ok(Prepared { frames, targets, external, supplied, options: input.options, flow: input.flow, output: input.output })
}

/// A map encoded for the response.
#[derive(Debug, Clone)]
pub struct EncodedMap {
    pub encoding: MapEncoding,
    pub width: usize,
    pub height: usize,
    /// PNG16: stored value per unit.
    pub scale: Option<f32>,
    /// PNG16 depth: pixels beyond the largest storable depth (65534 / scale), stored as it.
    pub saturated: usize,
    pub data: Vec<u8>,
}

/// One target's maps encoded for the response.
#[derive(Debug, Clone)]
pub struct EncodedTarget {
    pub depth: EncodedMap,
    pub confidence: EncodedMap,
    pub viz_png: Option<Vec<u8>>,
}

/// Encodes a map (depth in metres or confidence in [0, 1]); under PNG16 a depth beyond the
/// largest the format holds at `scale` is stored as that largest value (KITTI's 256 holds
/// up to 255.99 m: a far sky pixel can be beyond), and counted in `saturated`.
fn encode_map(map: &ScalarMap, encoding: MapEncoding, scale: f32) -> Result<EncodedMap> {
    let (data, scale, saturated) = match encoding {
        MapEncoding::Float32 => (map.data.iter().flat_map(|v| v.to_le_bytes()).collect(), None, 0),
        MapEncoding::Npy => (npy::encode_npy_map(map), None, 0),
        MapEncoding::Png16 => {
            let largest = depth::largest_png16_depth(scale);
            let saturated = map.data.iter().filter(|&&d| d > largest).count();
            // (Not `f32::min`, which would turn a NaN into the largest depth.)
            let clamped = Grid { width: map.width, height: map.height, data: map.data.iter().map(|&d| if d > largest { largest } else { d }).collect() };
            let png = depth::encode_depth_png16(&clamped, scale).map_err(|m| Error::Internal(format!("cannot encode as PNG16: {m}")))?;
            (png, Some(scale), saturated)
        }
    };
    Ok(EncodedMap { encoding, width: map.width, height: map.height, scale, saturated, data })
}

/// One target of an answer: its summary and its maps encoded, made as soon as it is fused
/// (so that its maps, and its proposals', go before the next target is computed).
#[derive(Debug)]
pub struct AnsweredTarget {
    pub summary: TargetSummary,
    pub encoded: EncodedTarget,
    /// Time taken to encode it, ms.
    pub encode_ms: f64,
}

/// Summarises a target of the window `frames` and encodes its depth, confidence and (when
/// asked) colourised depth.
pub fn answer_target(r: &TargetResult, frames: &[Frame], output: &OutputSpec) -> Result<AnsweredTarget> {
    let clock = std::time::Instant::now();
    let encoded = EncodedTarget {
        depth: encode_map(&r.depth, output.encoding, output.depth_scale)?,
        confidence: encode_map(&r.confidence, output.encoding, CONFIDENCE_SCALE)?,
        viz_png: if output.viz {
            Some(img::encode_png_rgb(&viz::depth_to_rgb(&r.depth, None)).map_err(|m| Error::Internal(format!("viz PNG: {m}")))?)
        } else {
            None
        },
    };
    Ok(AnsweredTarget { summary: target_summary(r, frames, &OutputOptions::default()), encoded, encode_ms: ms_since(clock) })
}

/// Stage times of one request on its worker, ms.
#[derive(Debug, Clone, Copy, Default, PartialEq, serde::Serialize, utoipa::ToSchema)]
pub struct ServiceTimings {
    pub queue_ms: f64,
    pub decode_ms: f64,
    pub flow_ms: f64,
    pub refine_ms: f64,
    pub proposal_ms: f64,
    pub fusion_ms: f64,
    pub encode_ms: f64,
    pub total_ms: f64,
}

impl ServiceTimings {
    /// Sums the core's per-target timings and their encoding into the request's.
    pub fn add_targets(&mut self, targets: &[AnsweredTarget]) {
        for t in targets {
            self.flow_ms += t.summary.timings.flow_ms;
            self.refine_ms += t.summary.timings.refine_ms;
            self.proposal_ms += t.summary.timings.proposal_ms;
            self.fusion_ms += t.summary.timings.fusion_ms;
            self.encode_ms += t.encode_ms;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn png16_depth_beyond_its_range_is_the_largest_value_and_a_nan_is_an_error() {
        let map = Grid::from_vec(3, 1, vec![1.0, 300.0, 0.0]).unwrap();
        let e = encode_map(&map, MapEncoding::Png16, 256.0).unwrap();
        assert_eq!((e.saturated, e.scale), (1, Some(256.0)));
        assert_eq!(depth::decode_depth_png(&e.data, 256.0).unwrap().data, [1.0, 65534.0 / 256.0, 0.0]);
        let nan = Grid::from_vec(2, 1, vec![1.0, f32::NAN]).unwrap();
        assert!(matches!(encode_map(&nan, MapEncoding::Png16, 256.0), Err(Error::Internal(m)) if m.contains("NaN")));
        assert_eq!(encode_map(&map, MapEncoding::Float32, 256.0).unwrap().saturated, 0);
    }
}
