//! `flowdepth bench load` end to end, briefly: it starts `flowdepth serve`, drives it over
//! REST and gRPC with the bundled ICL-NUIM window, and reports both protocols' answers,
//! no errors, the server's RSS and its exit code 0 after SIGTERM. (The 60 s runs of the
//! README are made by hand with the same command.)

use std::process::Command;

use serde_json::Value;

#[test]
fn bench_load_drives_rest_and_grpc_and_reports() {
    let root = env!("CARGO_MANIFEST_DIR");
    let dir = tempfile::tempdir().unwrap();
    let json = dir.path().join("load.json");
    let out = Command::new(env!("CARGO_BIN_EXE_flowdepth"))
        .current_dir(root)
        .args(["bench", "load", "--window", "samples/icl_nuim_livingroom/window.json", "--workers", "1", "--queue", "1"])
        .args(["--concurrency", "4", "--duration-s", "4", "--warmup-s", "1", "--json"])
        .arg(&json)
        .output()
        .unwrap();
    let text = String::from_utf8_lossy(&out.stdout).to_string() + &String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "{text}");
    let report: Value = serde_json::from_slice(&std::fs::read(&json).unwrap()).unwrap();
    for api in ["rest", "grpc"] {
        let row = &report[api];
        assert!(row["ok"].as_u64().unwrap() >= 1, "{api}: {report}");
        assert_eq!(row["errors"], 0, "{api}: {text}");
        assert!(row["p50_ms"].as_f64().unwrap() > 0.0 && row["p99_ms"].as_f64().unwrap() >= row["p50_ms"].as_f64().unwrap());
    }
    // 4 clients on 1 worker + 1 queue place: some are refused.
    let refused = report["rest"]["overloaded"].as_u64().unwrap() + report["grpc"]["overloaded"].as_u64().unwrap();
    assert!(refused >= 1, "{report}");
    assert!(report["rss"]["peak_mib"].as_f64().unwrap() > 1.0, "{report}");
    assert_eq!(report["rss"]["exit_code"], 0, "{report}");
    assert!(text.contains("0 errors other than 429"), "{text}");
    assert!(text.contains("| REST |") && text.contains("| gRPC |"), "{text}");
}
