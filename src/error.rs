//! The one error type of the core. Front ends (CLI, REST, gRPC) map it once each.

use std::path::PathBuf;

/// Everything that can go wrong in flowdepth, by who has to act on it.
#[derive(Debug, thiserror::Error)]
pub enum Error {
    /// The caller sent something invalid; `field` names it (e.g. `frames[3].pose`).
    #[error("{field}: {message}")]
    InvalidInput { field: String, message: String },
    /// A file named by the caller is missing, unreadable or malformed.
    #[error("{}: {message}", path.display())]
    File { path: PathBuf, message: String },
    /// A bug or an environment failure; never the caller's fault.
    #[error("internal error: {0}")]
    Internal(String),
    /// The request exceeds a limit of the service (body bytes, frames, pixels, targets);
    /// `field` names what is too large.
    #[error("{field}: {message}")]
    TooLarge { field: String, message: String },
    /// The service is at capacity (every worker busy, the queue full): retry after
    /// `retry_after_s` seconds.
    #[error("overloaded: {message} (retry after {retry_after_s} s)")]
    Overloaded { message: String, retry_after_s: u64 },
    /// The request's deadline passed before its result was ready.
    #[error("deadline exceeded: {0}")]
    DeadlineExceeded(String),
    /// Nobody waits for the result any more (the client went away): the computation stops.
    #[error("cancelled: {0}")]
    Cancelled(String),
    /// A missing or wrong credential.
    #[error("unauthenticated: {0}")]
    Unauthenticated(String),
    /// The service cannot take requests now (warming up, shutting down).
    #[error("unavailable: {0}")]
    Unavailable(String),
    /// The request body is not of a media type the endpoint accepts.
    #[error("unsupported media type: {0}")]
    UnsupportedMediaType(String),
}

impl Error {
    pub fn invalid(field: impl Into<String>, message: impl Into<String>) -> Self {
        Error::InvalidInput { field: field.into(), message: message.into() }
    }

    pub fn too_large(field: impl Into<String>, message: impl Into<String>) -> Self {
        Error::TooLarge { field: field.into(), message: message.into() }
    }

    pub fn file(path: impl Into<PathBuf>, message: impl std::fmt::Display) -> Self {
        Error::File { path: path.into(), message: message.to_string() }
    }

    /// A failure to read `path`: "file not found" where it is missing.
    pub fn read(path: impl Into<PathBuf>, e: std::io::Error) -> Self {
        match e.kind() {
            std::io::ErrorKind::NotFound => Error::file(path, "file not found"),
            _ => Error::file(path, e),
        }
    }
}

pub type Result<T, E = Error> = std::result::Result<T, E>;
