//! Track: 40 frames of the ICL-NUIM fixture streamed over gRPC give one result per frame,
//! in order (depth once an earlier frame of the window is far enough, a skip reason
//! before), the window never holds more than its bounds, a stream beyond
//! `--max-track-streams` is refused, and a quiet one is ended.

mod api_support;
mod common;

use api_support::*;
use flowdepth::api::pb;
use flowdepth::eval::datasets::{Sequence, icl_nuim};
use flowdepth::grid::Grid;
use flowdepth::pipeline::Frame;

fn sequence() -> Sequence {
    let root = common::data_dir().join("icl_nuim_augmented/livingroom1_clean_micro");
    icl_nuim::load(&root, &root.join("trajectory_open3d_estimated.log"), 0..40).unwrap()
}

/// The fixture's 640 x 480 frames as the client sends them: the JPEG files' bytes.
fn fixture_jpeg() -> Vec<(Frame, Vec<u8>)> {
    sequence().frames.iter().map(|f| (f.load().unwrap(), std::fs::read(&f.image).unwrap())).collect()
}

/// The fixture's frames, halved to 320 x 240 (box filter; intrinsics scaled to match).
fn fixture() -> Vec<Frame> {
    let sequence = sequence();
    sequence
        .frames
        .iter()
        .map(|f| {
            let mut frame = f.load().unwrap();
            let (w, h) = (frame.image.width / 2, frame.image.height / 2);
            let src = &frame.image;
            let data = (0..h * w)
                .map(|i| {
                    let (r, c) = (i / w, i % w);
                    let mut px = [0u32; 3];
                    for (dr, dc) in [(0, 0), (0, 1), (1, 0), (1, 1)] {
                        let p = src.get(2 * r + dr, 2 * c + dc);
                        for k in 0..3 {
                            px[k] += p[k] as u32;
                        }
                    }
                    px.map(|v| ((v + 2) / 4) as u8)
                })
                .collect();
            frame.image = Grid { width: w, height: h, data };
            let k = &mut frame.intrinsics;
            k.fx /= 2.0;
            k.fy /= 2.0;
            k.cx = (k.cx + 0.5) / 2.0 - 0.5;
            k.cy = (k.cy + 0.5) / 2.0 - 0.5;
            frame
        })
        .collect()
}

async fn stream(server: &TestServer, frames: &[(Frame, Vec<u8>)]) -> Vec<pb::TrackResponse> {
    let mut grpc = server.grpc().await;
    let options = pb::Options { refine: Some(false), ..options_pb() };
    let messages: Vec<pb::TrackRequest> = frames
        .iter()
        .enumerate()
        .map(|(i, (f, jpeg))| {
            let mut frame = frame_pb(f);
            frame.image = Some(pb::Image { kind: Some(pb::image::Kind::Encoded(jpeg.clone().into())) });
            pb::TrackRequest { frame: Some(frame), options: (i == 0).then_some(options) }
        })
        .collect();
    let mut responses = grpc.track(server.request(tokio_stream::iter(messages))).await.unwrap().into_inner();
    let mut out = Vec::new();
    while let Some(r) = responses.message().await.unwrap() {
        out.push(r);
    }
    out
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn track_streams_forty_icl_nuim_frames_with_the_window_bound() {
    let sent = fixture_jpeg();
    assert_eq!(sent.len(), 40);
    let frames: Vec<Frame> = sent.iter().map(|(f, _)| f.clone()).collect();
    let frame_bytes = 640 * 480 * 3;
    let limits = flowdepth::api::Limits { track_window_frames: 8, track_window_bytes: 64 << 20, max_pixels: 640 * 480, max_request_bytes: 16 << 20, ..test_limits() };
    let server = start_with(None, limits, None, true).await;
    let responses = stream(&server, &sent).await;
    assert_eq!(responses.len(), 40, "one result per frame");
    let mut depth = 0;
    let mut skipped = 0;
    for (i, r) in responses.iter().enumerate() {
        assert_eq!(r.sequence, i as u64, "in order");
        assert_eq!(r.name, frames[i].name);
        assert!(r.window_frames <= 8, "frame {i}: window holds {}", r.window_frames);
        assert!(r.window_bytes <= 8 * frame_bytes as u64);
        assert_eq!(r.window_bytes, r.window_frames as u64 * frame_bytes as u64);
        match r.outcome.as_ref().unwrap() {
            pb::track_response::Outcome::Result(t) => {
                depth += 1;
                assert_eq!(t.name, frames[i].name);
                assert_eq!(t.index + 1, r.window_frames, "the newest frame is the target");
                assert_eq!(t.sources.len(), 1);
                assert!(t.sources[0].baseline_m > 0.12);
                let d = f32s(&t.depth.as_ref().unwrap().data);
                assert_eq!(d.len(), 640 * 480);
                assert!(t.coverage > 0.5, "frame {i}: coverage {}", t.coverage);
            }
            pb::track_response::Outcome::Skip(s) => {
                skipped += 1;
                assert_eq!(s.reason, pb::SkipReason::NoSource as i32, "frame {i}: {s:?}");
                assert!(s.message.contains("more than 0.12 m"), "{}", s.message);
            }
        }
    }
    let pattern: String = responses.iter().map(|r| if matches!(r.outcome, Some(pb::track_response::Outcome::Result(_))) { 'D' } else { '.' }).collect();
    println!("track: {depth} depth results, {skipped} skips (NO_SOURCE): {pattern}");
    // Frames 0-4 are within 0.12 m of frame 0; later the camera slows down.
    assert!(depth >= 10, "{depth} depth results");
    assert!(skipped >= 5, "{skipped} skips");
    for (i, r) in responses.iter().take(5).enumerate() {
        assert!(matches!(r.outcome, Some(pb::track_response::Outcome::Skip(_))), "frame {i}");
    }
    // Each depth result's stages are in the metrics, once.
    for stage in ["flow", "refine", "proposal", "fusion", "encode"] {
        metric_line(&server, &format!("flowdepth_stage_seconds_count{{stage=\"{stage}\"}} {depth}")).await;
    }
    server.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn track_window_bytes_bound_and_bad_frames() {
    let frames = fixture();
    let frame_bytes = 320 * 240 * 3;
    // Room for 3 frames by bytes (the count bound is larger).
    let limits = flowdepth::api::Limits {
        track_window_frames: 8,
        track_window_bytes: 3 * frame_bytes + 100,
        max_pixels: 640 * 480,
        max_request_bytes: 16 << 20,
        ..test_limits()
    };
    let server = start_with(None, limits, None, true).await;
    let mut few: Vec<Frame> = frames[..12].to_vec();
    // A broken pose in the middle is a skip for that frame only.
    let mut bad = few[6].clone();
    bad.name = "broken".into();
    few.insert(6, bad);
    let mut messages: Vec<pb::TrackRequest> = few
        .iter()
        .enumerate()
        .map(|(i, f)| pb::TrackRequest { frame: Some(frame_pb(f)), options: (i == 0).then(|| pb::Options { refine: Some(false), ..options_pb() }) })
        .collect();
    messages[6].frame.as_mut().unwrap().pose.as_mut().unwrap().matrix[0] = 3.0;
    let mut grpc = server.grpc().await;
    let mut responses = grpc.track(tokio_stream::iter(messages)).await.unwrap().into_inner();
    let mut n = 0;
    while let Some(r) = responses.message().await.unwrap() {
        assert_eq!(r.sequence, n);
        assert!(r.window_frames <= 3, "{}", r.window_frames);
        assert!(r.window_bytes <= 3 * frame_bytes as u64 + 100);
        if n == 6 {
            let Some(pb::track_response::Outcome::Skip(s)) = &r.outcome else { panic!("frame 6 is skipped") };
            assert_eq!(s.reason, pb::SkipReason::InvalidFrame as i32);
            assert!(s.message.contains("frames[6].pose: rotation is not orthonormal"), "{}", s.message);
        }
        n += 1;
    }
    assert_eq!(n, 13);
    server.stop().await;
}

/// Limits that take the halved fixture's frames.
fn halved_limits() -> flowdepth::api::Limits {
    flowdepth::api::Limits { max_pixels: 320 * 240, max_request_bytes: 16 << 20, ..test_limits() }
}

/// Sends `messages` as one Track stream: the answers, then the status that ended it
/// (`None` for a normal end).
async fn track_all(server: &TestServer, messages: Vec<pb::TrackRequest>) -> (Vec<pb::TrackResponse>, Option<tonic::Status>) {
    let mut grpc = server.grpc().await;
    let mut responses = grpc.track(server.request(tokio_stream::iter(messages))).await.unwrap().into_inner();
    let mut out = Vec::new();
    loop {
        match responses.message().await {
            Ok(Some(r)) => out.push(r),
            Ok(None) => return (out, None),
            Err(status) => return (out, Some(status)),
        }
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn track_options_are_checked_once_and_kept() {
    let frames = fixture();
    let server = start_with(None, halved_limits(), None, true).await;
    let options = pb::Options { refine: Some(false), ..options_pb() };
    let messages = |each: &dyn Fn(usize) -> Option<pb::Options>| -> Vec<pb::TrackRequest> {
        frames[..6].iter().enumerate().map(|(i, f)| pb::TrackRequest { frame: Some(frame_pb(f)), options: each(i) }).collect()
    };
    // A bad option ends the stream at its first message: no frame is computed.
    for (bad, says) in [
        (pb::Options { sigma: Some(-1.0), ..options }, "options.sigma: must be a finite number > 0"),
        (pb::Options { depth_scale: f32::NAN, output_encoding: pb::MapEncoding::Png16 as i32, ..options }, "options.depth_scale: must be a finite number >= 1"),
        (pb::Options { fusion: pb::FusionMode::Onnx as i32, ..options }, "options.fusion: onnx fusion was asked for but no fusion model is loaded"),
    ] {
        let (answers, end) = track_all(&server, messages(&|i| (i == 0).then_some(bad))).await;
        assert!(answers.is_empty(), "{says}: {} answers", answers.len());
        let end = end.expect("the stream ends with an error");
        assert_eq!(end.code(), tonic::Code::InvalidArgument, "{says}");
        assert!(end.message().contains(says), "{}", end.message());
    }
    // The first message's options repeated in every message are fine.
    let (answers, end) = track_all(&server, messages(&|_| Some(options))).await;
    assert!(end.is_none(), "{end:?}");
    assert_eq!(answers.len(), 6);
    assert!(answers.iter().any(|r| matches!(r.outcome, Some(pb::track_response::Outcome::Result(_)))));
    // Other options later in the stream are not silently ignored.
    let classical_then_none = |i: usize| match i {
        0 => Some(options),
        3 => Some(pb::Options { fusion: pb::FusionMode::None as i32, ..options }),
        _ => None,
    };
    let (answers, end) = track_all(&server, messages(&classical_then_none)).await;
    assert_eq!(answers.len(), 3, "the frames before the change are answered");
    let end = end.expect("the stream ends with an error");
    assert_eq!(end.code(), tonic::Code::InvalidArgument);
    assert!(end.message().contains("message 3 of the stream sets options that differ from the first message's"), "{}", end.message());
    server.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_frame_of_another_size_starts_the_track_window_afresh() {
    let frames = fixture();
    let server = start_with(None, halved_limits(), None, true).await;
    let options = pb::Options { refine: Some(false), ..options_pb() };
    // Frame 6 is a 160 x 120 crop of its frame; the frames after it are 320 x 240 again.
    let mut sent: Vec<Frame> = frames[..20].to_vec();
    let crop = &mut sent[6];
    let data = (0..120).flat_map(|r| crop.image.rows().nth(r).unwrap()[..160].to_vec()).collect();
    crop.image = Grid::from_vec(160, 120, data).unwrap();
    crop.intrinsics.cx = 79.5;
    crop.intrinsics.cy = 59.5;
    let messages = sent.iter().enumerate().map(|(i, f)| pb::TrackRequest { frame: Some(frame_pb(f)), options: (i == 0).then_some(options) }).collect();
    let (answers, end) = track_all(&server, messages).await;
    assert!(end.is_none(), "{end:?}");
    assert_eq!(answers.len(), 20);
    let depth = |r: &pb::TrackResponse| matches!(r.outcome, Some(pb::track_response::Outcome::Result(_)));
    assert!(answers[..6].iter().any(depth), "depth before the crop");
    for (i, r) in answers.iter().enumerate() {
        if let Some(pb::track_response::Outcome::Skip(s)) = &r.outcome {
            assert_eq!(s.reason, pb::SkipReason::NoSource as i32, "frame {i}: {}", s.message);
        }
    }
    // The crop and the first frame after it each start the window afresh...
    assert_eq!((answers[6].window_frames, answers[7].window_frames), (1, 1));
    assert!(!depth(&answers[6]) && !depth(&answers[7]));
    // ... and the frames after them pair with each other again.
    assert!(answers[8..].iter().any(depth), "depth after the crop");
    server.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_track_stream_beyond_the_limit_is_refused_until_one_ends() {
    let frames = fixture();
    let server = start_with(None, flowdepth::api::Limits { max_track_streams: 1, ..halved_limits() }, None, true).await;
    let options = pb::Options { refine: Some(false), ..options_pb() };
    let message = |i: usize| pb::TrackRequest { frame: Some(frame_pb(&frames[i])), options: (i == 0).then_some(options) };
    // The first stream stays open: its client has sent one frame and not ended.
    let (sender, receiver) = tokio::sync::mpsc::channel(4);
    let mut grpc = server.grpc().await;
    let mut open = grpc.track(server.request(tokio_stream::wrappers::ReceiverStream::new(receiver))).await.unwrap().into_inner();
    sender.send(message(0)).await.unwrap();
    assert!(open.message().await.unwrap().is_some(), "the open stream answers its frame");
    // A second is refused at once, saying why and when to retry.
    let refused = server.grpc().await.track(server.request(tokio_stream::iter(vec![message(0)]))).await.unwrap_err();
    assert_eq!(refused.code(), tonic::Code::ResourceExhausted);
    assert!(refused.message().contains("all 1 Track stream places are taken (--max-track-streams)"), "{}", refused.message());
    assert!(refused.metadata().get("retry-after").is_some());
    // Once the first has ended, a new stream is taken.
    drop(sender);
    while open.message().await.unwrap().is_some() {}
    let (answers, end) = track_all(&server, (0..3).map(message).collect()).await;
    assert!(end.is_none(), "{end:?}");
    assert_eq!(answers.len(), 3);
    server.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_track_stream_that_sends_nothing_for_the_deadline_is_ended() {
    let frames = fixture();
    let limits = flowdepth::api::Limits { max_track_streams: 1, deadline: std::time::Duration::from_millis(500), ..halved_limits() };
    let server = start_with(None, limits, None, true).await;
    let options = pb::Options { refine: Some(false), ..options_pb() };
    let (sender, receiver) = tokio::sync::mpsc::channel(4);
    let mut grpc = server.grpc().await;
    let mut idle = grpc.track(server.request(tokio_stream::wrappers::ReceiverStream::new(receiver))).await.unwrap().into_inner();
    sender.send(pb::TrackRequest { frame: Some(frame_pb(&frames[0])), options: Some(options) }).await.unwrap();
    assert!(idle.message().await.unwrap().is_some(), "the stream answers its frame");
    // Its client goes quiet (without ending the stream): the server ends it...
    let started = std::time::Instant::now();
    let end = tokio::time::timeout(std::time::Duration::from_secs(10), idle.message())
        .await
        .expect("the server ends the quiet stream within 10 s")
        .expect_err("the stream ends with an error");
    assert_eq!(end.code(), tonic::Code::DeadlineExceeded, "{end:?}");
    assert!(end.message().contains("no message for 500 ms (--deadline-ms)"), "{}", end.message());
    assert!(started.elapsed() >= std::time::Duration::from_millis(250), "{:?}", started.elapsed());
    // ... and its place is free for another.
    let (answers, end) = track_all(&server, vec![pb::TrackRequest { frame: Some(frame_pb(&frames[0])), options: Some(options) }]).await;
    assert!(end.is_none(), "{end:?}");
    assert_eq!(answers.len(), 1);
    drop(sender);
    server.stop().await;
}
