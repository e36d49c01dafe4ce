//! Track: 40 frames of the ICL-NUIM fixture streamed over gRPC give one result per frame,
//! in order (depth once an earlier frame of the window is far enough, a skip reason
//! before), and the window never holds more than its bounds.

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
