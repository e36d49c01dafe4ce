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
}

impl Error {
    pub fn invalid(field: impl Into<String>, message: impl Into<String>) -> Self {
        Error::InvalidInput { field: field.into(), message: message.into() }
    }

    pub fn file(path: impl Into<PathBuf>, message: impl std::fmt::Display) -> Self {
        Error::File { path: path.into(), message: message.to_string() }
    }
}

pub type Result<T, E = Error> = std::result::Result<T, E>;
