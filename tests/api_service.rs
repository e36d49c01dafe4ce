//! The service's protections and plumbing: readiness and gRPC health until warm-up, panic
//! isolation, overload (429 / RESOURCE_EXHAUSTED with Retry-After, also for clients still
//! sending their bodies), deadlines (server and gRPC client), clients that go away,
//! metrics, OpenAPI against the served routes, Swagger UI, Info,
//! reflection, split ports.

mod api_support;

use std::sync::Arc;
use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};
use std::time::{Duration, Instant};

use api_support::*;
use flowdepth::api::pb;
use flowdepth::api::server::ServerConfig;
use flowdepth::flow::builtin::{BuiltinFlow, Preset};
use flowdepth::flow::{FlowEstimator, PosePrior};
use flowdepth::grid::{FlowField, RgbImage};
use serde_json::{Value, json};

/// The built-in flow with test behaviour: panics on 40-pixel-wide images, sleeps
/// `delay`, waits for `gate` to open, and counts its `calls`.
struct TestFlow {
    inner: BuiltinFlow,
    delay: Duration,
    gate: Arc<AtomicBool>,
    calls: Arc<AtomicUsize>,
}

impl FlowEstimator for TestFlow {
    fn name(&self) -> &str {
        "test"
    }

    fn estimate(&self, target: &RgbImage, source: &RgbImage, prior: Option<&PosePrior>) -> flowdepth::Result<FlowField> {
        self.calls.fetch_add(1, Ordering::SeqCst);
        while !self.gate.load(Ordering::SeqCst) {
            std::thread::sleep(Duration::from_millis(5));
        }
        if target.width == 40 {
            panic!("test flow: 40-pixel images are cursed");
        }
        std::thread::sleep(self.delay);
        self.inner.estimate(target, source, prior)
    }
}

fn test_flow(delay_ms: u64, open: bool) -> (Box<dyn FlowEstimator>, Arc<AtomicBool>, Arc<AtomicUsize>) {
    let (gate, calls) = (Arc::new(AtomicBool::new(open)), Arc::new(AtomicUsize::new(0)));
    let flow = TestFlow { inner: BuiltinFlow::new(Preset::Fast), delay: Duration::from_millis(delay_ms), gate: gate.clone(), calls: calls.clone() };
    (Box::new(flow), gate, calls)
}

fn small() -> Value {
    let mut r = request_json(&frames(48, 36, 3, 1));
    r["options"]["refine"] = json!(false);
    r["targets"] = json!([2]);
    r
}

async fn health(server: &TestServer, service: &str) -> i32 {
    let channel = tonic::transport::Endpoint::from_shared(server.grpc.clone()).unwrap().connect().await.unwrap();
    let mut client = tonic_health::pb::health_client::HealthClient::new(channel);
    client.check(tonic_health::pb::HealthCheckRequest { service: service.into() }).await.unwrap().into_inner().status
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn not_ready_until_warm_up_then_serving() {
    let (flow, gate, _) = test_flow(0, false);
    let server = start_with(Some(flow), test_limits(), None, false).await;
    let r = server.http.get(format!("{}/readyz", server.rest)).send().await.unwrap();
    assert_eq!(r.status(), 503);
    assert_eq!(r.json::<Value>().await.unwrap()["status"], "warming_up");
    assert_eq!(server.http.get(format!("{}/healthz", server.rest)).send().await.unwrap().status(), 200);
    let not_serving = tonic_health::pb::health_check_response::ServingStatus::NotServing as i32;
    assert_eq!(health(&server, "").await, not_serving);
    assert_eq!(health(&server, "flowdepth.v1.DepthService").await, not_serving);
    let r = server.post_json(&small()).await;
    assert_eq!(r.status(), 503);
    let e = server.grpc().await.estimate(request_pb(&frames(48, 36, 3, 1))).await.unwrap_err();
    assert_eq!(e.code(), tonic::Code::Unavailable);
    gate.store(true, Ordering::SeqCst);
    server.wait_ready().await;
    let serving = tonic_health::pb::health_check_response::ServingStatus::Serving as i32;
    assert_eq!(health(&server, "").await, serving);
    assert_eq!(health(&server, "flowdepth.v1.DepthService").await, serving);
    assert_eq!(server.post_json(&small()).await.status(), 200);
    server.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_panic_fails_only_its_own_request() {
    let (flow, ..) = test_flow(0, true);
    let server = start_with(Some(flow), test_limits(), None, true).await;
    let mut cursed = request_json(&frames(40, 30, 3, 2));
    cursed["targets"] = json!([2]);
    let r = server.post_json(&cursed).await;
    assert_eq!(r.status(), 500);
    let body: Value = r.json().await.unwrap();
    assert_eq!(body["error"]["code"], "internal");
    assert!(body["error"]["message"].as_str().unwrap().contains("cursed"), "{body}");
    let e = server.grpc().await.estimate(request_pb(&frames(40, 30, 3, 2))).await.unwrap_err();
    assert_eq!(e.code(), tonic::Code::Internal);
    // Both workers still serve.
    for _ in 0..4 {
        assert_eq!(server.post_json(&small()).await.status(), 200);
    }
    let metrics = server.http.get(format!("{}/metrics", server.rest)).send().await.unwrap().text().await.unwrap();
    assert!(metrics.contains("flowdepth_panics_total 2"), "{metrics}");
    server.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn overload_is_a_fast_429_with_retry_after() {
    let (flow, ..) = test_flow(400, true);
    let limits = flowdepth::api::Limits { workers: 1, queue: 1, ..test_limits() };
    let server = Arc::new(start_with(Some(flow), limits, None, true).await);
    let mut tasks = Vec::new();
    for i in 0..6 {
        let s = server.clone();
        tasks.push(tokio::spawn(async move {
            tokio::time::sleep(Duration::from_millis(i * 20)).await;
            let t = Instant::now();
            let r = s.post_json(&small()).await;
            (r.status().as_u16(), r.headers().get("retry-after").map(|v| v.to_str().unwrap().to_string()), t.elapsed())
        }));
    }
    let mut ok = 0;
    let mut rejected = 0;
    for t in tasks {
        let (status, retry, took) = t.await.unwrap();
        match status {
            200 => ok += 1,
            429 => {
                rejected += 1;
                assert!(retry.unwrap().parse::<u64>().unwrap() >= 1);
                assert!(took < Duration::from_millis(300), "429 took {took:?}");
            }
            other => panic!("unexpected {other}"),
        }
    }
    assert!(ok >= 2 && rejected >= 2, "ok {ok}, 429 {rejected}");
    // gRPC says RESOURCE_EXHAUSTED with retry-after metadata.
    let mut grpc = server.grpc().await;
    let mut calls = Vec::new();
    for _ in 0..4 {
        let mut g = grpc.clone();
        calls.push(tokio::spawn(async move { g.estimate(request_pb(&frames(48, 36, 3, 1))).await }));
    }
    let mut exhausted = 0;
    for c in calls {
        if let Err(s) = c.await.unwrap() {
            assert_eq!(s.code(), tonic::Code::ResourceExhausted, "{s:?}");
            assert!(s.metadata().get("retry-after").is_some());
            exhausted += 1;
        }
    }
    assert!(exhausted >= 1);
    let _ = grpc.info(pb::InfoRequest {}).await.unwrap();
}

/// A request takes its place before its body is read, so clients still sending bodies
/// hold the `workers + queue` places and one more request, REST or gRPC, is refused at
/// once: the bodies the server holds are bounded, however many clients send.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn clients_still_sending_their_bodies_hold_the_places() {
    use tokio::io::AsyncWriteExt;
    let limits = flowdepth::api::Limits { workers: 1, queue: 1, ..test_limits() };
    let server = start_with(None, limits, None, true).await;
    let addr = server.rest.trim_start_matches("http://").to_string();
    let mut sending = Vec::new();
    for _ in 0..2 {
        let mut s = tokio::net::TcpStream::connect(&addr).await.unwrap();
        s.write_all(b"POST /v1/estimate HTTP/1.1\r\nHost: flowdepth\r\nContent-Type: application/json\r\nContent-Length: 1000000\r\n\r\n{\"frames\": [").await.unwrap();
        sending.push(s);
    }
    // Once the server has their headers, a third request is a fast 429.
    let started = Instant::now();
    let refused = loop {
        let t = Instant::now();
        let r = server.post_json(&small()).await;
        if r.status() == 429 {
            break (t.elapsed(), r.headers().get("retry-after").is_some(), r.text().await.unwrap());
        }
        assert_eq!(r.status(), 200);
        assert!(started.elapsed() < Duration::from_secs(10), "the unfinished bodies hold no place");
        tokio::time::sleep(Duration::from_millis(20)).await;
    };
    assert!(refused.0 < Duration::from_millis(300), "429 took {:?}", refused.0);
    assert!(refused.1 && refused.2.contains("all 1 workers are busy and the queue of 1 is full"), "{}", refused.2);
    // A large body refused for want of a place is read first: its client gets the 429,
    // not a reset connection.
    let mut large = small();
    large["frames"][0]["name"] = json!("x".repeat(1_900_000));
    for _ in 0..3 {
        let r = server.post_json(&large).await;
        assert_eq!(r.status(), 429);
    }
    let e = server.grpc().await.estimate(request_pb(&frames(48, 36, 3, 1))).await.unwrap_err();
    assert_eq!(e.code(), tonic::Code::ResourceExhausted, "{e:?}");
    assert!(e.metadata().get("retry-after").is_some());
    // When those clients go away, their places are free again.
    drop(sending);
    let started = Instant::now();
    while server.post_json(&small()).await.status() != 200 {
        assert!(started.elapsed() < Duration::from_secs(10), "the places are not freed");
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
    assert!(server.grpc().await.estimate(request_pb(&frames(48, 36, 3, 1))).await.is_ok());
    server.stop().await;
}

/// A body that stops arriving does not hold its place for ever: REST answers 504 once
/// --deadline-ms has passed without it, gRPC DEADLINE_EXCEEDED at twice that (the limit
/// of the whole call), and the place is free again.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_body_that_stops_arriving_loses_its_place_at_the_deadline() {
    use tokio::io::{AsyncReadExt, AsyncWriteExt};
    let limits = flowdepth::api::Limits { workers: 1, queue: 0, deadline: Duration::from_millis(500), ..test_limits() };
    let server = start_with(None, limits, None, true).await;
    let addr = server.rest.trim_start_matches("http://").to_string();
    let mut s = tokio::net::TcpStream::connect(&addr).await.unwrap();
    let started = Instant::now();
    s.write_all(b"POST /v1/estimate HTTP/1.1\r\nHost: flowdepth\r\nContent-Type: application/json\r\nContent-Length: 1000000\r\n\r\n{\"frames\": [").await.unwrap();
    let mut answer = Vec::new();
    let mut buf = [0u8; 4096];
    while !String::from_utf8_lossy(&answer).contains("(--deadline-ms)") {
        let n = tokio::time::timeout(Duration::from_secs(10), s.read(&mut buf)).await.expect("an answer within 10 s").unwrap();
        assert!(n > 0, "closed without an answer: {}", String::from_utf8_lossy(&answer));
        answer.extend_from_slice(&buf[..n]);
    }
    let answer = String::from_utf8_lossy(&answer);
    assert!(answer.starts_with("HTTP/1.1 504"), "{answer}");
    assert!(answer.contains("the request body did not arrive within 500 ms (--deadline-ms)"), "{answer}");
    assert!(started.elapsed() >= Duration::from_millis(450), "{:?}", started.elapsed());
    // The only place (1 worker, no queue) is free again.
    assert_eq!(server.post_json(&small()).await.status(), 200);

    // gRPC: the message's length prefix says 1000 bytes, and 2 of them arrive.
    let tcp = tokio::net::TcpStream::connect(server.grpc.trim_start_matches("http://")).await.unwrap();
    let (client, connection) = h2::client::handshake(tcp).await.unwrap();
    tokio::spawn(connection);
    let mut client = client.ready().await.unwrap();
    let request = axum::http::Request::post(format!("{}/flowdepth.v1.DepthService/Estimate", server.grpc))
        .header("content-type", "application/grpc")
        .header("te", "trailers")
        .body(())
        .unwrap();
    let started = Instant::now();
    let (response, mut body) = client.send_request(request, false).unwrap();
    body.send_data(bytes::Bytes::from_static(&[0, 0, 0, 3, 232, 10, 0]), false).unwrap();
    let response = tokio::time::timeout(Duration::from_secs(10), response).await.expect("an answer within 10 s").unwrap();
    let header = |name: &str| response.headers().get(name).map(|v| v.to_str().unwrap().to_string());
    assert_eq!(header("grpc-status").as_deref(), Some("4"), "DEADLINE_EXCEEDED: {:?}", response.headers());
    assert!(header("grpc-message").unwrap().contains("did%20not%20end%20within%201000%20ms"), "{:?}", header("grpc-message"));
    assert!(started.elapsed() >= Duration::from_millis(950), "{:?}", started.elapsed());
    assert!(server.grpc().await.estimate(request_pb(&frames(48, 36, 3, 1))).await.is_ok());
    server.stop().await;
}

/// A connection that sends its request's headers too slowly (a byte every 50 ms), or sends
/// nothing, is closed at the header timeout; a kept-alive connection idle beyond it is
/// closed too and the client opens another, and an HTTP/2 (gRPC) connection is not subject
/// to it once it has started.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_connection_that_sends_its_headers_too_slowly_is_closed() {
    use tokio::io::{AsyncReadExt, AsyncWriteExt};
    let config = ServerConfig { header_timeout: Duration::from_millis(500), ..test_config(None) };
    let server = start_configured(None, test_limits(), config, true).await;
    let mut grpc = server.grpc().await;
    assert!(grpc.estimate(request_pb(&frames(48, 36, 3, 1))).await.is_ok());
    assert_eq!(server.http.get(format!("{}/healthz", server.rest)).send().await.unwrap().status(), 200);
    let addr = server.rest.trim_start_matches("http://").to_string();
    let started = Instant::now();
    let (mut slow_read, mut slow_write) = tokio::net::TcpStream::connect(&addr).await.unwrap().into_split();
    let mut silent = tokio::net::TcpStream::connect(&addr).await.unwrap();
    let dribble = tokio::spawn(async move {
        let head = b"GET /healthz HTTP/1.1\r\nHost: flowdepth\r\nX-Slow: ";
        for &b in head.iter().chain(std::iter::repeat(&b'a')) {
            if slow_write.write_all(&[b]).await.is_err() || started.elapsed() > Duration::from_secs(10) {
                return;
            }
            tokio::time::sleep(Duration::from_millis(50)).await;
        }
    });
    async fn until_closed(mut s: impl AsyncReadExt + Unpin, started: Instant) -> (Duration, String) {
        let mut buf = [0u8; 1024];
        let mut got = Vec::new();
        loop {
            match tokio::time::timeout(Duration::from_secs(10), s.read(&mut buf)).await.expect("closed within 10 s") {
                Ok(0) | Err(_) => return (started.elapsed(), String::from_utf8_lossy(&got).to_string()),
                Ok(n) => got.extend_from_slice(&buf[..n]),
            }
        }
    }
    let (silent, said) = until_closed(&mut silent, started).await;
    assert!(silent >= Duration::from_millis(450) && silent < Duration::from_secs(5), "silent connection closed after {silent:?}");
    assert!(!said.contains("200 OK"), "{said}");
    let (slow, said) = until_closed(&mut slow_read, started).await;
    assert!(slow >= Duration::from_millis(450) && slow < Duration::from_secs(5), "slow connection closed after {slow:?}");
    assert!(!said.contains("200 OK"), "{said}");
    dribble.await.unwrap();
    // The pooled REST connection and the gRPC connection have been idle for over 0.5 s.
    assert_eq!(server.http.get(format!("{}/healthz", server.rest)).send().await.unwrap().status(), 200);
    assert!(grpc.estimate(request_pb(&frames(48, 36, 3, 1))).await.is_ok());
    server.stop().await;
}

/// With no waiting room (`--queue 0`) a job is taken only by a worker already waiting for
/// one; the warm-up, sent as the workers start, waits for them rather than failing and
/// leaving the server never ready.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn without_a_queue_the_server_still_warms_up() {
    for _ in 0..20 {
        let server = start_with(None, flowdepth::api::Limits { workers: 1, queue: 0, ..test_limits() }, None, false).await;
        let started = Instant::now();
        while server.http.get(format!("{}/readyz", server.rest)).send().await.unwrap().status() != 200 {
            assert!(started.elapsed() < Duration::from_secs(10), "not ready in 10 s");
            tokio::time::sleep(Duration::from_millis(10)).await;
        }
        server.stop().await;
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn deadlines_give_504_and_deadline_exceeded() {
    let (flow, ..) = test_flow(700, true);
    let limits = flowdepth::api::Limits { deadline: Duration::from_millis(300), ..test_limits() };
    // (The flow takes 700 ms: both deadlines pass first.)
    let server = start_with(Some(flow), limits, None, true).await;
    let t = Instant::now();
    let r = server.post_json(&small()).await;
    assert_eq!(r.status(), 504);
    assert!(t.elapsed() < Duration::from_millis(650), "{:?}", t.elapsed());
    let body: Value = r.json().await.unwrap();
    assert_eq!(body["error"]["code"], "deadline_exceeded");
    // The client's shorter deadline (its grpc-timeout header) wins on the server, which
    // answers a little before it so that the client sees DEADLINE_EXCEEDED.
    let mut grpc = server.grpc().await;
    let mut request = tonic::Request::new(request_pb(&frames(48, 36, 3, 1)));
    request.set_timeout(Duration::from_millis(250));
    let t = Instant::now();
    let e = grpc.estimate(request).await.unwrap_err();
    // (Under load tonic's own client timer can win the race: then it says Cancelled.)
    assert!(matches!(e.code(), tonic::Code::DeadlineExceeded | tonic::Code::Cancelled), "{e:?}");
    assert!(t.elapsed() < Duration::from_millis(450), "{:?}", t.elapsed());
    tokio::time::sleep(Duration::from_millis(100)).await;
    let metrics = server.http.get(format!("{}/metrics", server.rest)).send().await.unwrap().text().await.unwrap();
    assert!(
        metrics.contains(r#"flowdepth_requests_total{route="/flowdepth.v1.DepthService/Estimate",status="deadline_exceeded"} 1"#),
        "{metrics}"
    );
    // ... at the client's 250 ms (less a margin), not at its own 300 ms.
    assert!(
        metrics.contains(r#"flowdepth_request_duration_seconds_bucket{route="/flowdepth.v1.DepthService/Estimate",le="0.25"} 1"#),
        "{metrics}"
    );
    server.stop().await;
}

/// A request whose client goes away (a REST client's timeout closes the connection, a
/// gRPC client's drop resets the stream) stops being computed at its next two-view
/// computation: its worker starts no further flow and is free for the next request.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_request_whose_client_goes_away_stops_being_computed() {
    let (flow, _, calls) = test_flow(300, true);
    let server = start_with(Some(flow), flowdepth::api::Limits { workers: 1, ..test_limits() }, None, true).await;
    let window = frames(48, 36, 6, 1);
    let mut heavy = request_json(&window);
    heavy["options"]["refine"] = json!(false);
    let mut heavy_pb = request_pb(&window);
    heavy_pb.options.get_or_insert_with(Default::default).refine = Some(false);
    let before = calls.load(Ordering::SeqCst);
    assert_eq!(server.post_json(&heavy).await.status(), 200);
    let pairs = calls.load(Ordering::SeqCst) - before;
    assert!(pairs >= 8, "the test needs many flows: {pairs}");
    for (n, protocol) in [(1, "REST"), (2, "gRPC")] {
        let before = calls.load(Ordering::SeqCst);
        let give_up = Duration::from_millis(400);
        if protocol == "REST" {
            let r = server.post("/v1/estimate").json(&heavy).timeout(give_up).send().await;
            assert!(r.as_ref().is_err_and(|e| e.is_timeout()), "{protocol}: {r:?}");
        } else {
            let mut grpc = server.grpc().await;
            let r = tokio::time::timeout(give_up, grpc.estimate(heavy_pb.clone())).await;
            assert!(r.is_err(), "{protocol}: {r:?}");
        }
        metric_line(&server, &format!("flowdepth_abandoned_total {n}")).await;
        let computed = calls.load(Ordering::SeqCst) - before;
        tokio::time::sleep(Duration::from_millis(700)).await;
        assert_eq!(calls.load(Ordering::SeqCst) - before, computed, "{protocol}: flows went on after the request was counted abandoned");
        assert!(computed < pairs, "{protocol}: {computed} of the request's {pairs} flows were computed after its client left");
        assert_eq!(server.post_json(&small()).await.status(), 200, "{protocol}");
    }
    server.stop().await;
}

/// A Track stream whose client goes away while its frame waits for a worker ends at once:
/// its place among `--max-track-streams` is free for the next stream, and the frame is
/// dropped unrun when a worker comes to it.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_track_stream_whose_client_goes_away_frees_its_place_at_once() {
    let (flow, gate, calls) = test_flow(0, true);
    let limits = flowdepth::api::Limits { workers: 1, max_track_streams: 1, ..test_limits() };
    let server = start_with(Some(flow), limits, None, true).await;
    // The one worker is held by a request whose flow waits at the closed gate.
    gate.store(false, Ordering::SeqCst);
    let before = calls.load(Ordering::SeqCst);
    let busy = tokio::spawn({
        let (http, url) = (server.http.clone(), format!("{}/v1/estimate", server.rest));
        async move { http.post(url).json(&small()).send().await.unwrap().status() }
    });
    while calls.load(Ordering::SeqCst) == before {
        tokio::time::sleep(Duration::from_millis(10)).await;
    }
    // A stream's first frame waits in the queue; then its client goes away.
    let (sender, receiver) = tokio::sync::mpsc::channel(4);
    let mut grpc = server.grpc().await;
    let open = grpc.track(server.request(tokio_stream::wrappers::ReceiverStream::new(receiver))).await.unwrap().into_inner();
    sender.send(pb::TrackRequest { frame: Some(frame_pb(&frames(48, 36, 1, 1)[0])), options: Some(options_pb()) }).await.unwrap();
    metric_line(&server, "flowdepth_queue_depth 1").await;
    drop((open, sender));
    // Its place is free while the worker is still held.
    let started = Instant::now();
    while let Err(e) = server.grpc().await.track(server.request(tokio_stream::iter(Vec::<pb::TrackRequest>::new()))).await {
        assert_eq!(e.code(), tonic::Code::ResourceExhausted, "{e:?}");
        assert!(started.elapsed() < Duration::from_secs(10), "the stream's place was not freed in 10 s");
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
    gate.store(true, Ordering::SeqCst);
    assert_eq!(busy.await.unwrap(), 200);
    metric_line(&server, "flowdepth_abandoned_total 1").await;
    server.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn metrics_openapi_docs_info_and_reflection() {
    let server = start_with(None, test_limits(), Some(TOKEN), true).await;
    assert_eq!(server.post_json(&small()).await.status(), 200);
    let mut grpc = server.grpc().await;
    grpc.estimate(server.request(request_pb(&frames(48, 36, 3, 1)))).await.unwrap();
    assert_eq!(grpc.info(pb::InfoRequest {}).await.unwrap_err().code(), tonic::Code::Unauthenticated);

    // Info agrees over both APIs.
    let info: Value = server.http.get(format!("{}/v1/info", server.rest)).bearer_auth(TOKEN).send().await.unwrap().json().await.unwrap();
    let g = grpc.info(server.request(pb::InfoRequest {})).await.unwrap().into_inner();
    assert_eq!(info["version"], g.version);
    assert_eq!(info["limits"]["max_frames"], 6);
    assert_eq!(g.limits.unwrap().max_pixels_per_frame, 128 * 96);
    assert_eq!(info["auth_required"], true);
    assert_eq!(info["default_fusion"], "classical");
    assert_eq!(server.http.get(format!("{}/v1/info", server.rest)).send().await.unwrap().status(), 401);

    // Metrics: requests by route and status, every stage histogram.
    let metrics = server.http.get(format!("{}/metrics", server.rest)).send().await.unwrap().text().await.unwrap();
    assert!(metrics.contains(r#"flowdepth_requests_total{route="/v1/estimate",status="200"} 1"#), "{metrics}");
    assert!(metrics.contains(r#"flowdepth_requests_total{route="/flowdepth.v1.DepthService/Estimate",status="ok"} 1"#), "{metrics}");
    assert!(metrics.contains(r#"flowdepth_requests_total{route="/flowdepth.v1.DepthService/Info",status="unauthenticated"} 1"#), "{metrics}");
    for stage in ["queue", "decode", "flow", "refine", "proposal", "fusion", "encode"] {
        let count = metrics
            .lines()
            .find(|l| l.starts_with(&format!("flowdepth_stage_seconds_count{{stage=\"{stage}\"}}")))
            .unwrap_or_else(|| panic!("no {stage} histogram"));
        let n: f64 = count.rsplit(' ').next().unwrap().parse().unwrap();
        assert!(n >= 2.0, "{count}");
    }

    // OpenAPI: every documented path answers (not 404/405) with its method, and the
    // documented set is exactly the API's routes.
    let openapi: Value = server.http.get(format!("{}/openapi.json", server.rest)).send().await.unwrap().json().await.unwrap();
    let paths = openapi["paths"].as_object().unwrap();
    let mut documented: Vec<&str> = paths.keys().map(String::as_str).collect();
    documented.sort();
    assert_eq!(documented, ["/healthz", "/metrics", "/readyz", "/v1/estimate", "/v1/info"]);
    for (path, item) in paths {
        for method in item.as_object().unwrap().keys() {
            let m = reqwest::Method::from_bytes(method.to_uppercase().as_bytes()).unwrap();
            let r = server.http.request(m.clone(), format!("{}{path}", server.rest)).bearer_auth(TOKEN).json(&small()).send().await.unwrap();
            assert!(![404, 405].contains(&r.status().as_u16()), "{m} {path} -> {}", r.status());
            // A method the document does not list is not served.
            let other = if m == reqwest::Method::GET { reqwest::Method::DELETE } else { reqwest::Method::GET };
            let r = server.http.request(other.clone(), format!("{}{path}", server.rest)).send().await.unwrap();
            assert_eq!(r.status(), 405, "{other} {path}");
        }
    }
    assert_eq!(server.http.get(format!("{}/v1/nothing", server.rest)).send().await.unwrap().status(), 404);
    assert!(openapi["components"]["schemas"]["EstimateRequestJson"].is_object());
    assert!(openapi["components"]["securitySchemes"]["bearer"].is_object());

    // Swagger UI, from the vendored assets.
    let docs = server.http.get(format!("{}/docs/", server.rest)).send().await.unwrap();
    assert_eq!(docs.status(), 200);
    assert!(docs.text().await.unwrap().contains("swagger"), "Swagger UI page");
    let js = server.http.get(format!("{}/docs/swagger-ui-bundle.js", server.rest)).send().await.unwrap();
    assert_eq!(js.status(), 200);

    // Reflection lists the service.
    let channel = tonic::transport::Endpoint::from_shared(server.grpc.clone()).unwrap().connect().await.unwrap();
    let mut reflection = tonic_reflection::pb::v1::server_reflection_client::ServerReflectionClient::new(channel);
    let request = tonic_reflection::pb::v1::ServerReflectionRequest {
        host: String::new(),
        message_request: Some(tonic_reflection::pb::v1::server_reflection_request::MessageRequest::ListServices(String::new())),
    };
    let mut stream = reflection.server_reflection_info(tokio_stream::iter(vec![request])).await.unwrap().into_inner();
    let reply = stream.message().await.unwrap().unwrap();
    let listed = format!("{:?}", reply.message_response);
    assert!(listed.contains("flowdepth.v1.DepthService"), "{listed}");
    server.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn rest_and_grpc_on_split_ports() {
    use flowdepth::api::config::FlowBackend;
    use flowdepth::api::server::Server;
    use flowdepth::api::service::Engine;
    let engine = Engine::new(Box::new(BuiltinFlow::new(Preset::Fast)), FlowBackend::Builtin, Preset::Fast, flowdepth::fusion::Fusions::new(None), test_limits(), vec![]);
    let config = ServerConfig { grpc_listen: Some("127.0.0.1:0".parse().unwrap()), drain_timeout: Duration::from_secs(5), ..test_config(None) };
    let server = Server::start(engine, config).await.unwrap();
    assert_ne!(server.rest_addr, server.grpc_addr);
    let t = TestServer { rest: format!("http://{}", server.rest_addr), grpc: format!("http://{}", server.grpc_addr), server: Some(server), http: reqwest::Client::new(), token: None };
    t.wait_ready().await;
    assert_eq!(t.post_json(&small()).await.status(), 200);
    let mut grpc = t.grpc().await;
    assert!(grpc.info(pb::InfoRequest {}).await.is_ok());
    // gRPC is not on the REST port.
    let channel = tonic::transport::Endpoint::from_shared(t.rest.clone()).unwrap().connect().await.unwrap();
    let mut wrong = pb::depth_service_client::DepthServiceClient::new(channel);
    assert!(wrong.info(pb::InfoRequest {}).await.is_err());
    t.stop().await;
}

/// Every `flowdepth serve` flag is also an environment variable `FLOWDEPTH_*`, and the
/// environment is read (here: FLOWDEPTH_QUEUE and FLOWDEPTH_MAX_FRAMES).
#[test]
fn every_serve_flag_is_also_an_env_var() {
    use clap::{CommandFactory, Parser};
    #[derive(Parser)]
    struct Cli {
        #[command(flatten)]
        serve: flowdepth::api::ServeArgs,
    }
    let command = Cli::command();
    let mut flags = 0;
    for arg in command.get_arguments() {
        let Some(long) = arg.get_long() else { continue };
        flags += 1;
        let env = arg.get_env().unwrap_or_else(|| panic!("--{long} has no env var"));
        let env = env.to_str().unwrap();
        assert!(env.starts_with("FLOWDEPTH_"), "--{long}: {env}");
        assert_eq!(env, format!("FLOWDEPTH_{}", long.to_uppercase().replace('-', "_")), "--{long}");
    }
    assert!(flags >= 15, "{flags} flags");
    // SAFETY: this test's process reads no other env var concurrently that these affect.
    unsafe {
        std::env::set_var("FLOWDEPTH_QUEUE", "3");
        std::env::set_var("FLOWDEPTH_MAX_FRAMES", "5");
    }
    let cli = Cli::try_parse_from(["serve"]).unwrap();
    let limits = cli.serve.limits();
    assert_eq!((limits.queue, limits.max_frames), (3, 5));
    let cli = Cli::try_parse_from(["serve", "--queue", "4"]).unwrap();
    assert_eq!(cli.serve.limits().queue, 4, "a flag beats the env var");
    // Limits that would leave a server ready but unable to answer are refused at start.
    for (flag, value, says) in [("--workers", "0", "must be at least 1"), ("--max-frames", "1", "must be at least 2"), ("--deadline-ms", "0", "must be at least 1"), ("--track-window-frames", "1", "must be at least 2"), ("--max-track-streams", "0", "must be at least 1"), ("--header-timeout-ms", "0", "must be at least 1")] {
        let e = Cli::try_parse_from(["serve", flag, value]).err().unwrap_or_else(|| panic!("{flag} {value} is accepted")).to_string();
        assert!(e.contains(flag) && e.contains(says), "{e}");
    }
    assert!(Cli::try_parse_from(["serve", "--queue", "0"]).is_ok(), "no waiting room: only a free worker takes a request");
}
