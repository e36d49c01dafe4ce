//! The same window through `flowdepth estimate`, REST (JSON and multipart, base64 float32
//! and bare NPY / PNG16 files) and gRPC gives bit-identical depth and confidence, and the
//! same sources, refined poses and poses' scale (`scale_from: poses`, with further frames).

mod api_support;

use api_support::*;
use flowdepth::api::pb;
use flowdepth::io::depth::decode_depth_png;
use flowdepth::io::npy::decode_npy_map;
use serde_json::{Value, json};

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn cli_rest_and_grpc_give_bit_identical_depth() {
    let frames = frames(64, 48, 4, 11);
    // The CLI on a manifest of the same frames.
    let dir = tempfile::tempdir().unwrap();
    let mut manifest_frames = Vec::new();
    for f in &frames {
        std::fs::write(dir.path().join(format!("{}.png", f.name)), png(f)).unwrap();
        let k = f.intrinsics;
        manifest_frames.push(json!({
            "name": f.name, "image": format!("{}.png", f.name),
            "intrinsics": {"fx": k.fx, "fy": k.fy, "cx": k.cx, "cy": k.cy},
            "c2w": flowdepth::camera::pose_to_rows(&f.c2w),
        }));
    }
    let manifest = json!({"frames": manifest_frames, "options": {"scene": "indoor", "scale_from": "poses"}});
    std::fs::write(dir.path().join("window.json"), serde_json::to_vec(&manifest).unwrap()).unwrap();
    let out = dir.path().join("out");
    let status = std::process::Command::new(env!("CARGO_BIN_EXE_flowdepth"))
        .args(["estimate", "--window"])
        .arg(dir.path().join("window.json"))
        .arg("--out")
        .arg(&out)
        .args(["--flow-preset", "fast", "--fusion", "classical"])
        .status()
        .unwrap();
    assert!(status.success());
    let cli: Value = serde_json::from_slice(&std::fs::read(out.join("results.json")).unwrap()).unwrap();
    let cli_targets = cli["targets"].as_array().unwrap();
    assert!(cli_targets.len() >= 2, "{cli}");
    assert!(cli_targets.iter().any(|t| !t["scale_sources"].as_array().unwrap().is_empty() && t["scale_factor"].is_f64()), "no target fitted the poses' scale: {cli}");
    let request_json = |frames: &[flowdepth::pipeline::Frame]| {
        let mut body = request_json(frames);
        body["options"]["scale_from"] = json!("poses");
        body
    };
    let mut grpc_request = request_pb(&frames);
    grpc_request.options.as_mut().unwrap().scale_from = pb::ScaleFrom::Poses as i32;

    let server = start().await;
    // REST, JSON with base64 float32.
    let response = server.post_json(&request_json(&frames)).await;
    assert_eq!(response.status(), 200);
    let rest: Value = response.json().await.unwrap();
    let maps = rest["maps"].as_array().unwrap();
    // gRPC.
    let mut grpc = server.grpc().await;
    let reply = grpc.estimate(server.request(grpc_request)).await.unwrap().into_inner();
    assert_eq!(maps.len(), cli_targets.len());
    assert_eq!(reply.results.len(), cli_targets.len());

    for (k, t) in cli_targets.iter().enumerate() {
        let name = t["name"].as_str().unwrap();
        let cli_depth = decode_npy_map(&std::fs::read(out.join(format!("{name}.depth.npy"))).unwrap()).unwrap();
        let cli_conf = decode_npy_map(&std::fs::read(out.join(format!("{name}.conf.npy"))).unwrap()).unwrap();
        assert!(cli_depth.data.iter().filter(|&&d| d > 0.0).count() > cli_depth.len() / 2, "target {name} has depth");

        let m = &maps[k];
        assert_eq!(m["name"], name);
        assert_eq!(m["depth"]["encoding"], "float32");
        assert_eq!(bits(&f32s(&b64(&m["depth"]["data"]))), bits(&cli_depth.data), "REST depth of {name}");
        assert_eq!(bits(&f32s(&b64(&m["confidence"]["data"]))), bits(&cli_conf.data), "REST confidence of {name}");

        let g = &reply.results[k];
        assert_eq!(g.name, name);
        let (gd, gc) = (g.depth.as_ref().unwrap(), g.confidence.as_ref().unwrap());
        assert_eq!(gd.encoding, pb::MapEncoding::Float32 as i32);
        assert_eq!((gd.width, gd.height), (64, 48));
        assert_eq!(bits(&f32s(&gd.data)), bits(&cli_depth.data), "gRPC depth of {name}");
        assert_eq!(bits(&f32s(&gc.data)), bits(&cli_conf.data), "gRPC confidence of {name}");

        // Same sources and refined poses: REST's summary is the CLI's results.json.
        let rest_t = &rest["summary"]["targets"][k];
        for (field, cli_v) in t.as_object().unwrap() {
            if field != "timings" {
                let cli_sources = if field == "sources" { strip_timings(cli_v) } else { cli_v.clone() };
                assert_eq!(strip_timings(&rest_t[field]), cli_sources, "summary field {field} of {name}");
            }
        }
        assert_eq!(g.scale_factor, t["scale_factor"].as_f64(), "gRPC scale factor of {name}");
        let further: Vec<&str> = t["scale_sources"].as_array().unwrap().iter().map(|v| v.as_str().unwrap()).collect();
        assert_eq!(g.scale_sources, further, "gRPC further frames of {name}");
        for (s, cs) in g.sources.iter().zip(t["sources"].as_array().unwrap()) {
            let used: Vec<f64> = cs["t_ts_used"].as_array().unwrap().iter().flat_map(|r| r.as_array().unwrap().iter().map(|v| v.as_f64().unwrap())).collect();
            assert_eq!(s.t_ts_used, used, "gRPC refined pose of {name}");
            assert_eq!(s.name, cs["name"].as_str().unwrap());
        }
    }

    // Bare files for one target: NPY is the CLI's file byte for byte; PNG16 decodes to the
    // quantised depth.
    let first = cli_targets[0]["index"].as_u64().unwrap();
    let name = cli_targets[0]["name"].as_str().unwrap();
    let npy = server.post(&format!("/v1/estimate?target={first}&format=npy")).json(&request_json(&frames)).send().await.unwrap();
    assert_eq!(npy.status(), 200);
    assert_eq!(npy.bytes().await.unwrap().to_vec(), std::fs::read(out.join(format!("{name}.depth.npy"))).unwrap());
    let conf = server.post(&format!("/v1/estimate?target={first}&format=npy&map=confidence")).json(&request_json(&frames)).send().await.unwrap();
    assert_eq!(conf.bytes().await.unwrap().to_vec(), std::fs::read(out.join(format!("{name}.conf.npy"))).unwrap());
    let png16 = server.post(&format!("/v1/estimate?target={first}&format=png16")).json(&request_json(&frames)).send().await.unwrap();
    assert_eq!(png16.headers()["content-type"], "image/png");
    assert_eq!(png16.headers()["x-flowdepth-scale"], "256");
    assert_eq!(png16.headers()["x-flowdepth-saturated"], "0");
    let depth16 = decode_depth_png(&png16.bytes().await.unwrap(), 256.0).unwrap();
    let cli_depth = decode_npy_map(&std::fs::read(out.join(format!("{name}.depth.npy"))).unwrap()).unwrap();
    for (a, b) in depth16.data.iter().zip(&cli_depth.data) {
        assert!((a - b).abs() <= 0.5 / 256.0 + 1e-6 || (*b > 0.0 && *a == 1.0 / 256.0), "{a} vs {b}");
    }
    // At a scale whose range ends inside the scene, the far pixels are stored as the
    // largest value and counted.
    let mut sorted = cli_depth.data.clone();
    sorted.sort_by(f32::total_cmp);
    let scale = 65534.0 / sorted[sorted.len() / 2];
    let largest = 65534.0 / scale;
    let mut fine = request_json(&frames);
    fine["output"] = json!({"depth_scale": scale});
    let fine16 = server.post(&format!("/v1/estimate?target={first}&format=png16")).json(&fine).send().await.unwrap();
    assert_eq!(fine16.status(), 200);
    let beyond = cli_depth.data.iter().filter(|&&d| d > largest).count();
    assert!(beyond > 0 && beyond < cli_depth.data.len(), "{beyond} depths beyond {largest} m");
    assert_eq!(fine16.headers()["x-flowdepth-saturated"], beyond.to_string().as_str());
    let depth16 = decode_depth_png(&fine16.bytes().await.unwrap(), scale).unwrap();
    for (a, b) in depth16.data.iter().zip(&cli_depth.data) {
        assert!((a - b.min(largest)).abs() <= 0.5 / scale + 1e-5, "{a} vs {b}");
    }
    let viz = server.post(&format!("/v1/estimate?target={first}&format=viz")).json(&request_json(&frames)).send().await.unwrap();
    assert_eq!(viz.status(), 200);
    assert_eq!(&viz.bytes().await.unwrap()[1..4], b"PNG");

    // Multipart: the JSON part refers to the PNGs by part name; same bits.
    let mut body = request_json(&frames);
    let mut form = reqwest::multipart::Form::new();
    for (i, f) in frames.iter().enumerate() {
        body["frames"][i]["image"] = json!({"part": format!("img{i}")});
        form = form.part(format!("img{i}"), reqwest::multipart::Part::bytes(png(f)).mime_str("image/png").unwrap());
    }
    form = form.part("request", reqwest::multipart::Part::text(body.to_string()).mime_str("application/json").unwrap());
    let multipart = server.post("/v1/estimate").multipart(form).send().await.unwrap();
    assert_eq!(multipart.status(), 200);
    let multipart: Value = multipart.json().await.unwrap();
    for (a, b) in multipart["maps"].as_array().unwrap().iter().zip(maps) {
        assert_eq!(a["depth"]["data"], b["depth"]["data"]);
        assert_eq!(a["confidence"]["data"], b["confidence"]["data"]);
    }
    server.stop().await;
}

/// A summary value without its (run-dependent) timings.
fn strip_timings(v: &Value) -> Value {
    match v {
        Value::Object(m) => Value::Object(m.iter().filter(|(k, _)| k.as_str() != "timings").map(|(k, v)| (k.clone(), strip_timings(v))).collect()),
        Value::Array(a) => Value::Array(a.iter().map(strip_timings).collect()),
        other => other.clone(),
    }
}
