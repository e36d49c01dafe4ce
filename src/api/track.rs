//! The sliding window behind `Track`: frames arrive one at a time; each is a target as
//! soon as it arrives, with the nearest earlier frame of the window whose baseline exceeds
//! the threshold as its source. The window never holds more than its bounds: a frame
//! count and the decoded image bytes (width x height x 3 per frame); the oldest frames go
//! first.

use std::collections::VecDeque;

use super::convert::{AnsweredTarget, FlowChoice, FrameInput, OutputSpec, ServiceTimings, answer_target, decode_frame};
use super::metrics::Metrics;
use super::service::Engine;
use crate::error::{Error, Result};
use crate::pipeline::{self, Frame, Options, Request, Stop};

/// Why a frame got no depth.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum SkipKind {
    NoSource,
    InvalidFrame,
    Overloaded,
    TooLarge,
    DeadlineExceeded,
}

impl SkipKind {
    /// The skip that a failure of one frame becomes; `None` for a failure of the server.
    pub fn of(e: &Error) -> Option<SkipKind> {
        match e {
            Error::InvalidInput { .. } => Some(SkipKind::InvalidFrame),
            Error::TooLarge { .. } => Some(SkipKind::TooLarge),
            Error::Overloaded { .. } => Some(SkipKind::Overloaded),
            Error::DeadlineExceeded(_) => Some(SkipKind::DeadlineExceeded),
            _ => None,
        }
    }
}

#[derive(Debug)]
pub enum TrackOutcome {
    /// The frame's depth, summarised and encoded.
    Depth(Box<AnsweredTarget>),
    Skip { kind: SkipKind, message: String },
}

/// What one frame led to, and the window after it.
#[derive(Debug)]
pub struct TrackStep {
    pub outcome: TrackOutcome,
    pub window_frames: usize,
    pub window_bytes: usize,
}

/// One stream's window and settings.
pub struct TrackWindow {
    frames: VecDeque<Frame>,
    bytes: usize,
    max_frames: usize,
    max_bytes: usize,
    options: Options,
    flow: FlowChoice,
    output: OutputSpec,
}

fn frame_bytes(f: &Frame) -> usize {
    f.image.width * f.image.height * 3
}

impl TrackWindow {
    /// The window of a stream with these settings, which are checked here: a bad option
    /// ends the stream at its first message instead of failing each of its frames.
    pub fn new(engine: &Engine, options: Options, flow: FlowChoice, output: OutputSpec) -> Result<TrackWindow> {
        options.validate()?;
        engine.flow_for(&flow)?;
        engine.fusions.get(options.fusion)?;
        Ok(TrackWindow {
            frames: VecDeque::new(),
            bytes: 0,
            max_frames: engine.limits.track_window_frames.max(2),
            max_bytes: engine.limits.track_window_bytes,
            options,
            flow,
            output,
        })
    }

    fn step(&self, outcome: TrackOutcome) -> TrackStep {
        TrackStep { outcome, window_frames: self.frames.len(), window_bytes: self.bytes }
    }

    fn skip(&self, kind: SkipKind, message: impl Into<String>) -> TrackStep {
        self.step(TrackOutcome::Skip { kind, message: message.into() })
    }

    /// A frame's failure as its skip, or the server's failure as the error.
    fn skip_or_fail(&self, e: Error) -> Result<TrackStep> {
        match SkipKind::of(&e) {
            Some(kind) => Ok(self.skip(kind, e.to_string())),
            None => Err(e),
        }
    }

    /// Adds frame number `sequence` of the stream and estimates its depth until `stop`,
    /// when it has a source. Bad input is a skip; only a failure of the server is an error.
    pub fn push(&mut self, engine: &Engine, sequence: u64, input: Result<FrameInput>, metrics: &Metrics, stop: Stop) -> Result<TrackStep> {
        let started = std::time::Instant::now();
        let decoded = input.and_then(|f| decode_frame(sequence as usize, &f, None, &engine.limits));
        let frame = match decoded {
            Ok(f) => f,
            Err(e) => return self.skip_or_fail(e),
        };
        metrics.observe_stage("decode", started.elapsed());
        if let Some(held) = self.frames.iter().find(|f| f.name == frame.name) {
            return Ok(self.skip(SkipKind::InvalidFrame, format!("frames[{sequence}].name: '{}' is already in the window", held.name)));
        }
        let size = frame_bytes(&frame);
        if size > self.max_bytes {
            return Ok(self.skip(
                SkipKind::TooLarge,
                format!("frames[{sequence}].image: {size} bytes decoded exceed the window's bound of {} bytes (--track-window-bytes)", self.max_bytes),
            ));
        }
        // A frame of another size cannot pair with the window's frames: it starts the
        // window afresh.
        if self.frames.front().is_some_and(|f| (f.image.width, f.image.height) != (frame.image.width, frame.image.height)) {
            self.frames.clear();
            self.bytes = 0;
        }
        while self.frames.len() >= self.max_frames || self.bytes + size > self.max_bytes {
            let old = self.frames.pop_front().expect("non-empty while over the bound");
            self.bytes -= frame_bytes(&old);
        }
        self.bytes += size;
        self.frames.push_back(frame);
        self.frames.make_contiguous();
        let frames = self.frames.as_slices().0;
        let target = frames.len() - 1;
        let centres = self.options.centres(frames);
        let threshold = self.options.threshold_m();
        if self.options.sources(&centres, target).is_empty() {
            let farthest = centres.iter().map(|c| (c - centres[target]).norm()).fold(0.0f64, f64::max);
            let held = frames.len();
            return Ok(self.skip(
                SkipKind::NoSource,
                format!("no frame of the window ({held} frames) is more than {threshold} m from this one yet (the farthest is {farthest:.3} m)"),
            ));
        }
        let estimator = match engine.flow_for(&self.flow) {
            Ok(e) => e,
            Err(e) => return Ok(self.skip(SkipKind::InvalidFrame, e.to_string())),
        };
        let external = Default::default();
        let request = Request { frames, targets: Some(&[target]), options: &self.options, external: &external, stop };
        let answered = match pipeline::estimate_each(&request, estimator, &engine.fusions, |r| answer_target(&r, frames, &self.output)) {
            Ok(mut a) => a.remove(0),
            Err(e) => return self.skip_or_fail(e),
        };
        let mut timings = ServiceTimings::default();
        timings.add_targets(std::slice::from_ref(&answered));
        metrics.observe_core(&timings);
        metrics.observe_stage_ms("encode", timings.encode_ms);
        Ok(self.step(TrackOutcome::Depth(Box::new(answered))))
    }
}
