//! `buf lint` (default STANDARD rules, proto/buf.yaml) is clean on proto/. buf comes from
//! npm (@bufbuild/buf) into .deps/node via scripts/setup (also `scripts/lint-proto`).
//! Without buf the test fails and says so; set FLOWDEPTH_SKIP_BUF_LINT=1 to opt out
//! explicitly (the test then prints SKIPPED).

use std::path::Path;
use std::process::Command;

#[test]
fn buf_lint_is_clean() {
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    let buf = root.join(".deps/node/node_modules/.bin/buf");
    if !buf.exists() {
        if std::env::var_os("FLOWDEPTH_SKIP_BUF_LINT").is_some() {
            eprintln!("SKIPPED: buf not installed ({}) and FLOWDEPTH_SKIP_BUF_LINT set", buf.display());
            return;
        }
        panic!("buf not installed ({}): run scripts/setup (needs npm), or set FLOWDEPTH_SKIP_BUF_LINT=1 to skip", buf.display());
    }
    let out = Command::new(&buf).arg("lint").current_dir(root.join("proto")).output().unwrap();
    assert!(out.status.success(), "buf lint:\n{}{}", String::from_utf8_lossy(&out.stdout), String::from_utf8_lossy(&out.stderr));
}
