//! SIGTERM during load: `flowdepth serve` finishes the requests it has (in flight and
//! queued), refuses new ones, and exits 0.

mod api_support;

use std::io::BufRead;
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use api_support::*;
use serde_json::json;

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn sigterm_drains_in_flight_requests_refuses_new_ones_and_exits_zero() {
    let mut child = Command::new(env!("CARGO_BIN_EXE_flowdepth"))
        .args(["serve", "--listen", "127.0.0.1:0", "--workers", "1", "--queue", "8", "--flow-preset", "fast", "--fusion", "classical"])
        .args(["--drain-timeout-s", "60", "--log-format", "json"])
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let stdout = child.stdout.take().unwrap();
    let mut lines = std::io::BufReader::new(stdout).lines();
    let url = loop {
        let line = lines.next().expect("a listening line").unwrap();
        if let Some(rest) = line.strip_prefix("listening rest=") {
            break rest.split_whitespace().next().unwrap().to_string();
        }
    };
    let stderr = child.stderr.take().unwrap();
    let logs = std::thread::spawn(move || std::io::BufReader::new(stderr).lines().map_while(Result::ok).collect::<Vec<_>>());
    let http = reqwest::Client::new();
    let started = Instant::now();
    while http.get(format!("{url}/readyz")).send().await.map(|r| r.status() != 200).unwrap_or(true) {
        assert!(started.elapsed() < Duration::from_secs(60), "not ready");
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
    // Four requests of about a second each on one worker: one runs, three wait.
    let mut body = request_json(&frames(192, 144, 4, 21));
    body["options"]["refine"] = json!(true);
    let mut tasks = Vec::new();
    for _ in 0..4 {
        let (http, url, body) = (http.clone(), url.clone(), body.clone());
        tasks.push(tokio::spawn(async move { http.post(format!("{url}/v1/estimate")).json(&body).send().await.map(|r| r.status().as_u16()) }));
    }
    // Wait until the server holds all four.
    let started = Instant::now();
    loop {
        let metrics = http.get(format!("{url}/metrics")).send().await.unwrap().text().await.unwrap();
        let held: f64 = metrics.lines().find(|l| l.starts_with("flowdepth_in_flight ")).and_then(|l| l.split(' ').nth(1)).unwrap().parse().unwrap();
        if held >= 4.0 {
            break;
        }
        assert!(started.elapsed() < Duration::from_secs(30), "requests did not arrive");
        tokio::time::sleep(Duration::from_millis(5)).await;
    }
    assert!(Command::new("kill").args(["-TERM", &child.id().to_string()]).status().unwrap().success());
    tokio::time::sleep(Duration::from_millis(300)).await;
    // New requests are refused: the listener is closed (or, on a kept-alive connection, 503).
    let fresh = reqwest::Client::new();
    match fresh.post(format!("{url}/v1/estimate")).json(&body).send().await {
        Err(e) => assert!(e.is_connect() || e.is_request(), "{e}"),
        Ok(r) => assert_eq!(r.status(), 503),
    }
    // The four complete.
    for t in tasks {
        assert_eq!(t.await.unwrap().unwrap(), 200);
    }
    let status = child.wait().unwrap();
    assert_eq!(status.code(), Some(0), "exit code");
    let logs = logs.join().unwrap();
    assert!(logs.iter().any(|l| l.contains("draining")), "{logs:?}");
    assert!(logs.iter().all(|l| serde_json::from_str::<serde_json::Value>(l).is_ok()), "JSON logs: {logs:?}");
}
