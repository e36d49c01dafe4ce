//! `flowdepth bench load`: drives `flowdepth serve` over REST and gRPC with concurrent
//! clients for a fixed time and prints throughput, latency percentiles, error counts and
//! the server's peak RSS (sampled from /proc when the bench starts the server itself).
//!
//! Every request is the same window: a window manifest (`--window`, e.g. the bundled
//! KITTI sample, with `--targets`), or by default a small synthetic one; always PNG frames,
//! the `fast` built-in flow and classical fusion. A client that gets 429 /
//! RESOURCE_EXHAUSTED waits `--backoff-ms` and sends again; anything else but success is
//! an error.

use std::path::PathBuf;
use std::process::{Child, Command, Stdio};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use base64::Engine as _;
use base64::engine::general_purpose::STANDARD as BASE64;
use clap::{Args, ValueEnum};
use rand::SeedableRng;

use crate::api::pb;
use crate::error::{Error, Result};
use crate::io::image::encode_png_rgb;
use crate::select::ScenePreset;

#[derive(Clone, Copy, Debug, PartialEq, Eq, ValueEnum)]
pub enum Protocol {
    Rest,
    Grpc,
    Both,
}

#[derive(Args, Debug, Clone)]
pub struct LoadArgs {
    /// The server (http://HOST:PORT); without it, `flowdepth serve` is started on a free
    /// loopback port with --workers and --queue, and stopped (SIGTERM) at the end.
    #[arg(long, env = "FLOWDEPTH_LOAD_URL")]
    pub url: Option<String>,
    /// gRPC address when the server splits it from REST (default: --url).
    #[arg(long, env = "FLOWDEPTH_LOAD_GRPC_URL")]
    pub grpc_url: Option<String>,
    /// Which API to drive; `both` splits the clients between REST and gRPC.
    #[arg(long, default_value = "both")]
    pub protocol: Protocol,
    /// Concurrent clients in all.
    #[arg(long, value_parser = crate::api::config::at_least(1usize), default_value_t = 8)]
    pub concurrency: usize,
    /// How long to drive the server, seconds.
    #[arg(long, value_parser = crate::api::config::at_least(1u64), default_value_t = 60)]
    pub duration_s: u64,
    /// The first seconds, left out of the RSS-flatness figure.
    #[arg(long, default_value_t = 10)]
    pub warmup_s: u64,
    /// A window manifest (as for `flowdepth estimate`) to send instead of the synthetic
    /// window; its `options` are sent too (with classical fusion, `fast` flow).
    #[arg(long, env = "FLOWDEPTH_LOAD_WINDOW")]
    pub window: Option<PathBuf>,
    /// Target frames of each request, by name (comma-separated); default: the manifest's
    /// targets, else every frame with a source.
    #[arg(long, env = "FLOWDEPTH_LOAD_TARGETS", value_delimiter = ',')]
    pub targets: Vec<String>,
    /// Size and number of the synthetic frames of each request (without --window).
    #[arg(long, default_value_t = 96)]
    pub width: usize,
    #[arg(long, default_value_t = 72)]
    pub height: usize,
    #[arg(long, default_value_t = 3)]
    pub frames: usize,
    /// Workers and queue of the server the bench starts.
    #[arg(long, default_value_t = 2)]
    pub workers: usize,
    #[arg(long, default_value_t = 8)]
    pub queue: usize,
    /// Wait after a 429 before the next request, ms.
    #[arg(long, default_value_t = 20)]
    pub backoff_ms: u64,
    /// Bearer token to send.
    #[arg(long, env = "FLOWDEPTH_AUTH_TOKEN", hide_env_values = true)]
    pub auth_token: Option<String>,
    /// Also write the figures as JSON here.
    #[arg(long)]
    pub json: Option<PathBuf>,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Outcome {
    Ok,
    Overloaded,
    Error,
}

#[derive(Default)]
struct Tally {
    ok: Vec<f64>,
    overloaded: Vec<f64>,
    errors: Vec<String>,
}

fn percentile(sorted: &[f64], p: f64) -> f64 {
    if sorted.is_empty() {
        return f64::NAN;
    }
    let i = ((p / 100.0) * (sorted.len() - 1) as f64).round() as usize;
    sorted[i.min(sorted.len() - 1)]
}

/// The server the bench started: its process and RSS samples.
struct Started {
    child: Child,
    url: String,
}

fn start_server(args: &LoadArgs) -> Result<Started> {
    let exe = std::env::current_exe().map_err(|e| Error::Internal(format!("cannot find the flowdepth executable: {e}")))?;
    let mut cmd = Command::new(exe);
    cmd.args(["serve", "--listen", "127.0.0.1:0", "--flow-preset", "fast", "--fusion", "classical"])
        .args(["--workers", &args.workers.to_string(), "--queue", &args.queue.to_string()])
        .stdout(Stdio::piped())
        .stderr(Stdio::null());
    if let Some(t) = &args.auth_token {
        cmd.args(["--auth-token", t]);
    }
    let mut child = cmd.spawn().map_err(|e| Error::Internal(format!("cannot start flowdepth serve: {e}")))?;
    let stdout = child.stdout.take().expect("piped");
    let mut lines = std::io::BufRead::lines(std::io::BufReader::new(stdout));
    let url = loop {
        match lines.next() {
            Some(Ok(line)) => {
                if let Some(rest) = line.strip_prefix("listening rest=") {
                    break rest.split_whitespace().next().unwrap_or_default().to_string();
                }
            }
            _ => {
                let _ = child.kill();
                return Err(Error::Internal("flowdepth serve exited before listening".into()));
            }
        }
    };
    std::thread::spawn(move || for _ in lines {});
    Ok(Started { child, url })
}

fn rss_kib(pid: u32) -> Option<u64> {
    let status = std::fs::read_to_string(format!("/proc/{pid}/status")).ok()?;
    status.lines().find(|l| l.starts_with("VmRSS:"))?.split_whitespace().nth(1)?.parse().ok()
}

async fn wait_ready(client: &reqwest::Client, url: &str) -> Result<()> {
    let started = Instant::now();
    while started.elapsed() < Duration::from_secs(120) {
        if let Ok(r) = client.get(format!("{url}/readyz")).send().await
            && r.status().is_success()
        {
            return Ok(());
        }
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
    Err(Error::Internal(format!("{url} did not become ready in 120 s")))
}

/// The request every client sends, as REST JSON and as protobuf, and a one-line
/// description of it.
fn requests(args: &LoadArgs) -> Result<(Vec<u8>, pb::EstimateRequest, String)> {
    let (frames, mut options, mut targets) = match &args.window {
        Some(path) => {
            let w = crate::manifest::load_window(path)?;
            (w.frames, w.options, w.targets.unwrap_or_default())
        }
        None => {
            let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(7);
            let (frames, _) = crate::eval::fusion_data::synthetic_sequence(&mut rng, ScenePreset::Indoor, args.width, args.height, args.frames.max(2));
            (frames, crate::pipeline::Options { scene: ScenePreset::Indoor, ..Default::default() }, Vec::new())
        }
    };
    options.fusion = Some(crate::fusion::FusionMode::Classical);
    if !args.targets.is_empty() {
        targets = args
            .targets
            .iter()
            .map(|name| {
                frames.iter().position(|f| &f.name == name).ok_or_else(|| Error::invalid("--targets", format!("no frame is named '{name}'")))
            })
            .collect::<Result<Vec<_>>>()?;
    }
    let (w, h) = frames.first().map_or((0, 0), |f| (f.image.width, f.image.height));
    let described = format!(
        "{} frames of {w}x{h} ({}), targets {}, refine {}",
        frames.len(),
        args.window.as_ref().map_or("synthetic".to_string(), |p| p.display().to_string()),
        if targets.is_empty() { "every frame with a source".to_string() } else { targets.iter().map(|&t| frames[t].name.clone()).collect::<Vec<_>>().join(",") },
        if options.refine { "on" } else { "off" },
    );
    // A manifest's image files go as they are (PNG/JPEG bytes); synthetic frames as PNG.
    let files: Vec<Vec<u8>> = match &args.window {
        Some(path) => {
            let manifest: serde_json::Value = serde_json::from_slice(&std::fs::read(path).map_err(|e| Error::file(path, e))?)
                .map_err(|e| Error::file(path, e.to_string()))?;
            let base = path.parent().unwrap_or(std::path::Path::new("."));
            manifest["frames"]
                .as_array()
                .map(|a| a.iter().filter_map(|f| f["image"].as_str()).map(|p| base.join(p)).collect::<Vec<_>>())
                .unwrap_or_default()
                .iter()
                .map(|p| std::fs::read(p).map_err(|e| Error::file(p, e)))
                .collect::<Result<_>>()?
        }
        None => frames.iter().map(|f| encode_png_rgb(&f.image).map_err(Error::Internal)).collect::<Result<_>>()?,
    };
    let mut json_frames = Vec::new();
    let mut pb_frames = Vec::new();
    for (f, png) in frames.iter().zip(files) {
        let rows = crate::camera::pose_to_rows(&f.c2w);
        let k = f.intrinsics;
        json_frames.push(serde_json::json!({
            "name": f.name, "image": {"data": BASE64.encode(&png)},
            "intrinsics": {"fx": k.fx, "fy": k.fy, "cx": k.cx, "cy": k.cy}, "c2w": rows,
        }));
        pb_frames.push(pb::Frame {
            name: f.name.clone(),
            image: Some(pb::Image { kind: Some(pb::image::Kind::Encoded(png.into())) }),
            intrinsics: Some(pb::Intrinsics { fx: k.fx, fy: k.fy, cx: k.cx, cy: k.cy }),
            pose: Some(pb::Pose { matrix: rows.iter().flatten().copied().collect(), convention: pb::PoseConvention::CameraToWorld as i32 }),
        });
    }
    let mut json = serde_json::json!({
        "frames": json_frames,
        "options": options,
        "flow": {"preset": "fast"},
    });
    if !targets.is_empty() {
        json["targets"] = serde_json::json!(targets);
    }
    let r = options.refine_options;
    let request = pb::EstimateRequest {
        frames: pb_frames,
        targets: targets.iter().map(|&t| t as u32).collect(),
        options: Some(pb::Options {
            min_baseline_m: options.min_baseline_m,
            scene: match options.scene {
                ScenePreset::Indoor => pb::ScenePreset::Indoor,
                ScenePreset::Outdoor => pb::ScenePreset::Outdoor,
            } as i32,
            sigma: options.sigma,
            refine: Some(options.refine),
            refine_options: Some(pb::RefineOptions {
                max_pixels: r.max_pixels as u32,
                max_rounds: r.max_rounds as u32,
                max_iterations: r.max_iterations as u32,
                rotation_prior_deg: r.rotation_prior_deg,
                align_scales: Some(r.align_scales),
            }),
            fusion: pb::FusionMode::Classical as i32,
            flow_preset: pb::FlowPreset::Fast as i32,
            ..Default::default()
        }),
        ..Default::default()
    };
    Ok((serde_json::to_vec(&json).expect("serialisable"), request, described))
}

/// Runs the bench and prints its table.
pub fn run(args: &LoadArgs) -> Result<()> {
    let runtime = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .enable_all()
        .build()
        .map_err(|e| Error::Internal(format!("cannot start the async runtime: {e}")))?;
    runtime.block_on(drive(args))
}

async fn drive(args: &LoadArgs) -> Result<()> {
    let mut started = match &args.url {
        Some(_) => None,
        None => Some(start_server(args)?),
    };
    let url = args.url.clone().or_else(|| started.as_ref().map(|s| s.url.clone())).expect("a url");
    let grpc_url = args.grpc_url.clone().unwrap_or_else(|| url.clone());
    let http = reqwest::Client::builder().pool_max_idle_per_host(args.concurrency.max(1)).build().map_err(|e| Error::Internal(e.to_string()))?;
    wait_ready(&http, &url).await?;
    let (json, request, described) = requests(args)?;
    let json = bytes::Bytes::from(json);
    let channel = tonic::transport::Endpoint::from_shared(grpc_url.clone())
        .map_err(|e| Error::invalid("--grpc-url", e.to_string()))?
        .connect()
        .await
        .map_err(|e| Error::Internal(format!("cannot connect to {grpc_url}: {e}")))?;

    // RSS sampler (the started server only).
    let samples: Arc<Mutex<Vec<(f64, u64)>>> = Arc::default();
    let stop = Arc::new(AtomicBool::new(false));
    let sampler = started.as_ref().map(|s| {
        let (pid, samples, stop) = (s.child.id(), samples.clone(), stop.clone());
        std::thread::spawn(move || {
            let t0 = Instant::now();
            while !stop.load(Ordering::Relaxed) {
                if let Some(kib) = rss_kib(pid) {
                    samples.lock().unwrap_or_else(|p| p.into_inner()).push((t0.elapsed().as_secs_f64(), kib));
                }
                std::thread::sleep(Duration::from_millis(250));
            }
        })
    });

    let t0 = Instant::now();
    let end = t0 + Duration::from_secs(args.duration_s);
    let backoff = Duration::from_millis(args.backoff_ms);
    let mut tasks = Vec::new();
    for i in 0..args.concurrency.max(1) {
        let rest = match args.protocol {
            Protocol::Rest => true,
            Protocol::Grpc => false,
            Protocol::Both => i % 2 == 0,
        };
        let (http, url, json, request, channel, token) = (http.clone(), url.clone(), json.clone(), request.clone(), channel.clone(), args.auth_token.clone());
        tasks.push(tokio::spawn(async move {
            let mut tally = Tally::default();
            let mut grpc = pb::depth_service_client::DepthServiceClient::new(channel).max_decoding_message_size(usize::MAX).max_encoding_message_size(usize::MAX);
            while Instant::now() < end {
                let t = Instant::now();
                let (outcome, what) = if rest {
                    let mut req = http.post(format!("{url}/v1/estimate")).header("content-type", "application/json").body(json.clone());
                    if let Some(t) = &token {
                        req = req.bearer_auth(t);
                    }
                    match req.send().await {
                        Ok(r) if r.status().is_success() => match r.bytes().await {
                            Ok(_) => (Outcome::Ok, String::new()),
                            Err(e) => (Outcome::Error, format!("body: {e}")),
                        },
                        Ok(r) if r.status().as_u16() == 429 => (Outcome::Overloaded, String::new()),
                        Ok(r) => (Outcome::Error, format!("HTTP {}", r.status().as_u16())),
                        Err(e) => (Outcome::Error, format!("transport: {e}")),
                    }
                } else {
                    let mut req = tonic::Request::new(request.clone());
                    if let Some(t) = &token
                        && let Ok(v) = format!("Bearer {t}").parse()
                    {
                        req.metadata_mut().insert("authorization", v);
                    }
                    match grpc.estimate(req).await {
                        Ok(_) => (Outcome::Ok, String::new()),
                        Err(s) if s.code() == tonic::Code::ResourceExhausted => (Outcome::Overloaded, String::new()),
                        Err(s) => (Outcome::Error, format!("gRPC {:?}", s.code())),
                    }
                };
                let ms = t.elapsed().as_secs_f64() * 1e3;
                match outcome {
                    Outcome::Ok => tally.ok.push(ms),
                    Outcome::Overloaded => {
                        tally.overloaded.push(ms);
                        tokio::time::sleep(backoff).await;
                    }
                    Outcome::Error => {
                        tally.errors.push(what);
                        tokio::time::sleep(backoff).await;
                    }
                }
            }
            (rest, tally)
        }));
    }
    let mut by_protocol = [("REST", Tally::default()), ("gRPC", Tally::default())];
    for t in tasks {
        let (rest, tally) = t.await.map_err(|e| Error::Internal(e.to_string()))?;
        let slot = &mut by_protocol[if rest { 0 } else { 1 }].1;
        slot.ok.extend(tally.ok);
        slot.overloaded.extend(tally.overloaded);
        slot.errors.extend(tally.errors);
    }
    let elapsed = t0.elapsed().as_secs_f64();
    stop.store(true, Ordering::Relaxed);
    if let Some(s) = sampler {
        let _ = s.join();
    }
    // Stop the started server the way an orchestrator would: SIGTERM, then wait.
    let mut exit = None;
    if let Some(s) = started.as_mut() {
        let _ = Command::new("kill").args(["-TERM", &s.child.id().to_string()]).status();
        exit = s.child.wait().ok().and_then(|st| st.code());
    }

    let mut report = serde_json::json!({
        "concurrency": args.concurrency, "duration_s": elapsed, "workers": args.workers, "queue": args.queue,
        "request": described, "protocol": format!("{:?}", args.protocol).to_lowercase(),
    });
    println!(
        "flowdepth bench load: {} clients ({:?}) for {:.0} s; each request: {described}; server workers {} queue {}",
        args.concurrency, args.protocol, elapsed, args.workers, args.queue
    );
    println!();
    println!("| API | ok | 429 | other errors | ok/s | p50 ms | p95 ms | p99 ms | 429 p50 ms | 429 p99 ms |");
    println!("|---|---|---|---|---|---|---|---|---|---|");
    let mut total_errors = 0;
    for (name, tally) in &mut by_protocol {
        if tally.ok.is_empty() && tally.overloaded.is_empty() && tally.errors.is_empty() {
            continue;
        }
        tally.ok.sort_by(f64::total_cmp);
        tally.overloaded.sort_by(f64::total_cmp);
        total_errors += tally.errors.len();
        let row = serde_json::json!({
            "ok": tally.ok.len(), "overloaded": tally.overloaded.len(), "errors": tally.errors.len(),
            "throughput_per_s": tally.ok.len() as f64 / elapsed,
            "p50_ms": percentile(&tally.ok, 50.0), "p95_ms": percentile(&tally.ok, 95.0), "p99_ms": percentile(&tally.ok, 99.0),
            "overloaded_p50_ms": percentile(&tally.overloaded, 50.0), "overloaded_p99_ms": percentile(&tally.overloaded, 99.0),
        });
        println!(
            "| {name} | {} | {} | {} | {:.1} | {:.1} | {:.1} | {:.1} | {:.2} | {:.2} |",
            tally.ok.len(),
            tally.overloaded.len(),
            tally.errors.len(),
            tally.ok.len() as f64 / elapsed,
            percentile(&tally.ok, 50.0),
            percentile(&tally.ok, 95.0),
            percentile(&tally.ok, 99.0),
            percentile(&tally.overloaded, 50.0),
            percentile(&tally.overloaded, 99.0)
        );
        if !tally.errors.is_empty() {
            let mut kinds: Vec<&String> = tally.errors.iter().collect();
            kinds.sort();
            kinds.dedup();
            println!("|  errors: {} |", kinds.iter().map(|s| s.as_str()).collect::<Vec<_>>().join("; "));
        }
        report[name.to_lowercase()] = row;
    }
    let samples = samples.lock().unwrap_or_else(|p| p.into_inner()).clone();
    if !samples.is_empty() {
        let peak = samples.iter().map(|s| s.1).max().unwrap_or(0);
        let after: Vec<u64> = samples.iter().filter(|s| s.0 >= args.warmup_s as f64).map(|s| s.1).collect();
        let (lo, hi) = (after.iter().min().copied().unwrap_or(0), after.iter().max().copied().unwrap_or(0));
        let spread = if lo > 0 { (hi - lo) as f64 / lo as f64 * 100.0 } else { f64::NAN };
        // Instantaneous RSS swings with the requests in flight (their buffers are mapped and
        // unmapped); a leak shows as a rising peak. So: the peak of each 10 s window after
        // the warm-up, and how far the highest window peak is above the lowest.
        let window_s = 10.0;
        let mut peaks: Vec<u64> = Vec::new();
        for &(t, kib) in samples.iter().filter(|s| s.0 >= args.warmup_s as f64) {
            let w = ((t - args.warmup_s as f64) / window_s) as usize;
            if peaks.len() <= w {
                peaks.resize(w + 1, 0);
            }
            peaks[w] = peaks[w].max(kib);
        }
        // A last window shorter than half of one is left out (too few samples).
        let covered = samples.last().map_or(0.0, |s| s.0) - args.warmup_s as f64;
        if peaks.len() > 1 && covered - (peaks.len() - 1) as f64 * window_s < window_s / 2.0 {
            peaks.pop();
        }
        let (plo, phi) = (peaks.iter().copied().filter(|&p| p > 0).min().unwrap_or(0), peaks.iter().copied().max().unwrap_or(0));
        let growth = if plo > 0 { (phi - plo) as f64 / plo as f64 * 100.0 } else { f64::NAN };
        println!();
        println!(
            "server RSS: peak {:.1} MiB; after the first {} s: min {:.1} MiB, max {:.1} MiB (instantaneous spread {:.1}%)",
            peak as f64 / 1024.0,
            args.warmup_s,
            lo as f64 / 1024.0,
            hi as f64 / 1024.0,
            spread,
        );
        println!(
            "server RSS peak per {window_s:.0} s window after the warm-up, MiB: [{}]; highest vs lowest window peak: {growth:+.1}%",
            peaks.iter().map(|p| format!("{:.1}", *p as f64 / 1024.0)).collect::<Vec<_>>().join(", ")
        );
        println!("server exit code after SIGTERM: {}", exit.map_or("?".to_string(), |c| c.to_string()));
        report["rss"] = serde_json::json!({"peak_mib": peak as f64 / 1024.0, "min_after_warmup_mib": lo as f64 / 1024.0,
            "max_after_warmup_mib": hi as f64 / 1024.0, "spread_percent": spread,
            "window_peaks_mib": peaks.iter().map(|p| *p as f64 / 1024.0).collect::<Vec<_>>(), "window_peak_growth_percent": growth,
            "exit_code": exit});
    }
    println!("{total_errors} errors other than 429");
    if let Some(path) = &args.json {
        std::fs::write(path, serde_json::to_vec_pretty(&report).expect("serialisable")).map_err(|e| Error::file(path, e))?;
    }
    Ok(())
}
