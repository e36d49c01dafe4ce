//! The ONNX Runtime shared library: found, loaded and initialised once per process, for
//! every part of flowdepth that runs an ONNX model (the `onnx` flow backend, the fusion
//! network).
//!
//! flowdepth links ONNX Runtime at run time (`ort`'s `load-dynamic`); nothing is ever
//! downloaded by the build or at run time. `scripts/setup` unpacks the library from the
//! PyPI `onnxruntime` wheel into `.deps/onnxruntime/`. [`init`] looks for it, in order:
//!
//! 1. the path the caller passes (the CLI's `--onnxruntime-lib`);
//! 2. the environment variable `FLOWDEPTH_ONNXRUNTIME_LIB` ([`LIB_ENV`]);
//! 3. the environment variable `ORT_DYLIB_PATH` ([`ORT_ENV`], `ort`'s own);
//! 4. `libonnxruntime.so` (else the newest `libonnxruntime.so.<version>`) in
//!    `.deps/onnxruntime/` of the executable's folder or any folder above it, then of the
//!    current folder or any folder above it, then beside the executable itself.
//!
//! A path named by 1-3 must exist; a library that is absent or cannot be loaded (not a
//! shared library, or older than the 1.31 API `ort` is built for) gives an
//! [`Error`] naming the path and the fix, never a panic. The library is loaded once:
//! a later [`init`] naming another file is an error (the process cannot swap it).

use std::path::{Path, PathBuf};
use std::sync::{Condvar, Mutex, OnceLock};

use ort::environment::Environment;
use ort::session::Session;

use crate::error::{Error, Result};

/// Environment variable naming the library file (the CLI flag's variable).
pub const LIB_ENV: &str = "FLOWDEPTH_ONNXRUNTIME_LIB";
/// `ort`'s own environment variable for the library file, honoured too.
pub const ORT_ENV: &str = "ORT_DYLIB_PATH";
/// Where `scripts/setup` unpacks the library, relative to the crate root.
pub const DEFAULT_DIR: &str = ".deps/onnxruntime";
/// The ONNX Runtime API version `ort` is built for: the library's minor version must be at
/// least this.
pub const MIN_MINOR_VERSION: u32 = ort::MINOR_VERSION;

const FIX: &str = "run scripts/setup (it unpacks libonnxruntime.so from the PyPI onnxruntime wheel into \
                   .deps/onnxruntime/), or name the library with --onnxruntime-lib or FLOWDEPTH_ONNXRUNTIME_LIB";

/// The loaded runtime: the library file and the process's one `ort` environment.
pub struct Runtime {
    path: PathBuf,
    environment: Environment,
}

impl Runtime {
    /// The library file that was loaded.
    pub fn path(&self) -> &Path {
        &self.path
    }

    /// The process's `ort` environment, to build sessions with
    /// (`ort::session::Session::builder(runtime.environment())`).
    pub fn environment(&self) -> &Environment {
        &self.environment
    }

    /// ONNX Runtime's build description (version, commit, flags).
    pub fn build_info(&self) -> &'static str {
        ort::info()
    }
}

impl std::fmt::Debug for Runtime {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Runtime").field("path", &self.path).finish_non_exhaustive()
    }
}

static RUNTIME: OnceLock<Runtime> = OnceLock::new();
static INIT: Mutex<()> = Mutex::new(());

/// The runtime if [`init`] has succeeded in this process.
pub fn get() -> Option<&'static Runtime> {
    RUNTIME.get()
}

/// Finds, loads and initialises ONNX Runtime, once; later calls return the same runtime.
/// `explicit` is the caller's path (the CLI's `--onnxruntime-lib`), `None` to use the
/// environment variables and the default places (module doc). With `None` an already
/// loaded runtime is returned as it is; with a path, the path must exist and be the file
/// that is loaded.
pub fn init(explicit: Option<&Path>) -> Result<&'static Runtime> {
    if let Some(path) = explicit {
        check_exists(path, "--onnxruntime-lib")?;
    }
    if explicit.is_none()
        && let Some(runtime) = RUNTIME.get()
    {
        return Ok(runtime);
    }
    let _serialised = INIT.lock().unwrap_or_else(|poisoned| poisoned.into_inner());
    let path = match explicit {
        Some(p) => p.to_path_buf(),
        None => match RUNTIME.get() {
            Some(runtime) => return Ok(runtime),
            None => locate(None)?,
        },
    };
    if let Some(runtime) = RUNTIME.get() {
        return if same_file(&path, &runtime.path) {
            Ok(runtime)
        } else {
            Err(Error::file(
                &path,
                format!(
                    "cannot load ONNX Runtime from here: this process already loaded it from {}",
                    runtime.path.display()
                ),
            ))
        };
    }
    let path = std::path::absolute(&path).unwrap_or(path);
    let builder = ort::init_from(&path).map_err(|e| {
        Error::file(
            &path,
            format!("cannot load the ONNX Runtime library ({e}); it must be libonnxruntime.so of version >= 1.{MIN_MINOR_VERSION}; {FIX}"),
        )
    })?;
    let environment = builder.with_name("flowdepth").build().map_err(|e| {
        Error::Internal(format!("ONNX Runtime from {}: cannot create its environment: {e}", path.display()))
    })?;
    Ok(RUNTIME.get_or_init(|| Runtime { path, environment }))
}

/// The library file [`init`] would load for `explicit` (module doc for the order), without
/// loading it.
pub fn locate(explicit: Option<&Path>) -> Result<PathBuf> {
    if let Some(path) = explicit {
        check_exists(path, "--onnxruntime-lib")?;
        return Ok(path.to_path_buf());
    }
    for var in [LIB_ENV, ORT_ENV] {
        if let Some(value) = std::env::var_os(var).filter(|v| !v.is_empty()) {
            let path = PathBuf::from(value);
            check_exists(&path, var)?;
            return Ok(path);
        }
    }
    let dirs = default_dirs();
    dirs.iter().find_map(|dir| library_in(dir)).ok_or_else(|| {
        let looked: Vec<String> = dirs.iter().map(|d| d.display().to_string()).collect();
        Error::invalid(
            "onnxruntime_lib",
            format!("no ONNX Runtime library (libonnxruntime.so*) found in {}; {FIX}", looked.join(", ")),
        )
    })
}

fn check_exists(path: &Path, from: &str) -> Result<()> {
    if path.is_file() {
        Ok(())
    } else {
        Err(Error::file(path, format!("ONNX Runtime library not found (named by {from}); {FIX}")))
    }
}

/// `.deps/onnxruntime` in the executable's folder and its ancestors, then in the current
/// folder and its ancestors, then the executable's folder; each once, in that order.
fn default_dirs() -> Vec<PathBuf> {
    let exe_dir = std::env::current_exe().ok().and_then(|e| e.parent().map(Path::to_path_buf));
    let cwd = std::env::current_dir().ok();
    let mut dirs: Vec<PathBuf> = Vec::new();
    for start in [&exe_dir, &cwd].into_iter().flatten() {
        for dir in start.ancestors() {
            dirs.push(dir.join(DEFAULT_DIR));
        }
    }
    dirs.extend(exe_dir);
    let mut unique = Vec::with_capacity(dirs.len());
    for d in dirs {
        if !unique.contains(&d) {
            unique.push(d);
        }
    }
    unique
}

/// `dir/libonnxruntime.so` if it exists, else the `libonnxruntime.so.<version>` with the
/// highest version.
fn library_in(dir: &Path) -> Option<PathBuf> {
    let plain = dir.join("libonnxruntime.so");
    if plain.is_file() {
        return Some(plain);
    }
    let mut versioned: Vec<(Vec<u32>, PathBuf)> = std::fs::read_dir(dir)
        .ok()?
        .filter_map(|entry| {
            let path = entry.ok()?.path();
            let version = path.file_name()?.to_str()?.strip_prefix("libonnxruntime.so.")?;
            let parts: Option<Vec<u32>> = version.split('.').map(|p| p.parse().ok()).collect();
            Some((parts?, path)).filter(|(_, p)| p.is_file())
        })
        .collect();
    versioned.sort();
    versioned.pop().map(|(_, path)| path)
}

fn same_file(a: &Path, b: &Path) -> bool {
    match (a.canonicalize(), b.canonicalize()) {
        (Ok(a), Ok(b)) => a == b,
        _ => a == b,
    }
}

/// Opens `count` sessions of the ONNX model at `model` (`what` names it in errors, e.g.
/// "ONNX flow model"), initialising the runtime first ([`init`] with `lib`);
/// `intra_threads` 0 lets ONNX Runtime choose. The sessions' pool threads sleep when a run
/// ends instead of spinning for the next one: spinning takes the cores from the stages that
/// follow (the built-in flow and the refinement run on rayon), and `bench pipeline` measured
/// the flow of the next target 25% slower with it.
pub fn open_sessions(model: &Path, what: &str, count: usize, intra_threads: usize, lib: Option<&Path>) -> Result<Vec<Session>> {
    let runtime = init(lib)?;
    let bytes = std::fs::read(model).map_err(|e| match e.kind() {
        std::io::ErrorKind::NotFound => Error::file(model, format!("{what} not found")),
        _ => Error::file(model, format!("cannot read the {what}: {e}")),
    })?;
    let ort_err = |e: &dyn std::fmt::Display| Error::file(model, format!("ONNX Runtime cannot open this {what}: {e}"));
    (0..count.max(1))
        .map(|_| {
            let mut builder = Session::builder(runtime.environment()).map_err(|e| ort_err(&e))?;
            if intra_threads > 0 {
                builder = builder.with_intra_threads(intra_threads).map_err(|e| ort_err(&e))?;
            }
            builder = builder.with_intra_op_spinning(false).map_err(|e| ort_err(&e))?;
            builder.commit_from_memory(&bytes).map_err(|e| ort_err(&e))
        })
        .collect()
}

/// A fixed set of sessions; `checkout` waits for a free one and the guard puts it back.
pub struct SessionPool {
    free: Mutex<Vec<Session>>,
    returned: Condvar,
}

impl SessionPool {
    pub fn new(sessions: Vec<Session>) -> Self {
        SessionPool { free: Mutex::new(sessions), returned: Condvar::new() }
    }

    pub fn checkout(&self) -> PooledSession<'_> {
        let mut free = self.free.lock().unwrap_or_else(|p| p.into_inner());
        loop {
            if let Some(session) = free.pop() {
                return PooledSession { pool: self, session: Some(session) };
            }
            free = self.returned.wait(free).unwrap_or_else(|p| p.into_inner());
        }
    }
}

pub struct PooledSession<'p> {
    pool: &'p SessionPool,
    session: Option<Session>,
}

impl std::ops::Deref for PooledSession<'_> {
    type Target = Session;
    fn deref(&self) -> &Session {
        self.session.as_ref().expect("session present until drop")
    }
}

impl std::ops::DerefMut for PooledSession<'_> {
    fn deref_mut(&mut self) -> &mut Session {
        self.session.as_mut().expect("session present until drop")
    }
}

impl Drop for PooledSession<'_> {
    fn drop(&mut self) {
        if let Some(session) = self.session.take() {
            self.pool.free.lock().unwrap_or_else(|p| p.into_inner()).push(session);
            self.pool.returned.notify_one();
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn versioned_library_names_are_ordered_numerically() {
        let dir = tempfile::tempdir().unwrap();
        for name in [
            "libonnxruntime.so.1.9.0",
            "libonnxruntime.so.1.32.0",
            "libonnxruntime.so.1.4.2",
            "libonnxruntime_providers_shared.so",
        ] {
            std::fs::write(dir.path().join(name), b"").unwrap();
        }
        assert_eq!(library_in(dir.path()).unwrap(), dir.path().join("libonnxruntime.so.1.32.0"));
        std::fs::write(dir.path().join("libonnxruntime.so"), b"").unwrap();
        assert_eq!(library_in(dir.path()).unwrap(), dir.path().join("libonnxruntime.so"));
        assert!(library_in(&dir.path().join("absent")).is_none());
    }

    #[test]
    fn an_explicit_missing_library_is_a_clear_error() {
        let err = locate(Some(Path::new("/nonexistent/libonnxruntime.so"))).unwrap_err().to_string();
        assert!(err.contains("/nonexistent/libonnxruntime.so") && err.contains("scripts/setup"), "{err}");
        let err = init(Some(Path::new("/nonexistent/libonnxruntime.so"))).unwrap_err().to_string();
        assert!(err.contains("not found"), "{err}");
    }
}
