//! The Python client test (clients/python/test_client.sh) as part of `cargo test`: a real
//! client in another language (grpcio stubs generated from the proto, requests for REST)
//! against `flowdepth serve` started on a free port, stopped with SIGTERM (exit 0).
//!
//! Needs what scripts/setup installs (.venv with grpcio-tools, requests, numpy). Without
//! it the test fails and says so; set FLOWDEPTH_SKIP_PYTHON_CLIENT=1 to opt out
//! explicitly (the test then prints SKIPPED).

use std::path::Path;
use std::process::Command;

#[test]
fn python_client_against_a_running_server() {
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    let python = root.join(".venv/bin/python");
    if !python.exists() {
        if std::env::var_os("FLOWDEPTH_SKIP_PYTHON_CLIENT").is_some() {
            eprintln!("SKIPPED: {} missing and FLOWDEPTH_SKIP_PYTHON_CLIENT set", python.display());
            return;
        }
        panic!("{} missing: run scripts/setup (or set FLOWDEPTH_SKIP_PYTHON_CLIENT=1 to skip this test)", python.display());
    }
    let out = Command::new("bash")
        .arg(root.join("clients/python/test_client.sh"))
        .env("FLOWDEPTH_BIN", env!("CARGO_BIN_EXE_flowdepth"))
        .current_dir(root)
        .output()
        .expect("bash runs");
    let text = format!("{}{}", String::from_utf8_lossy(&out.stdout), String::from_utf8_lossy(&out.stderr));
    println!("{text}");
    assert!(out.status.success(), "clients/python/test_client.sh failed ({}):\n{text}", out.status);
    assert!(text.contains(" passed, 0 failed"), "no summary line:\n{text}");
    assert!(!text.contains("FAIL "), "{text}");
}
