//! The one place where [`crate::Error`] becomes an HTTP status with a JSON body and a gRPC
//! status with a message.
//!
//! | error | HTTP | gRPC |
//! | --- | --- | --- |
//! | `InvalidInput` (names the field) | 400 | INVALID_ARGUMENT |
//! | `UnsupportedMediaType` | 415 | INVALID_ARGUMENT |
//! | `TooLarge` (a limit: body, frames, pixels, targets) | 413 | OUT_OF_RANGE |
//! | `Unauthenticated` | 401 (+ `WWW-Authenticate: Bearer`) | UNAUTHENTICATED |
//! | `Overloaded` | 429 (+ `Retry-After`) | RESOURCE_EXHAUSTED (+ `retry-after` metadata) |
//! | `DeadlineExceeded` | 504 | DEADLINE_EXCEEDED |
//! | `Cancelled` (the client went away: nobody reads it, metrics count it) | 499 | CANCELLED |
//! | `Unavailable` (warming up, shutting down) | 503 | UNAVAILABLE |
//! | `File`, `Internal` (a bug, a panic) | 500 | INTERNAL |

use axum::Json;
use axum::http::{HeaderValue, StatusCode, header};
use axum::response::{IntoResponse, Response};
use serde::Serialize;
use utoipa::ToSchema;

use crate::error::Error;

/// The JSON body of every REST error.
#[derive(Debug, Serialize, ToSchema)]
pub struct ErrorBody {
    pub error: ErrorDetail,
}

#[derive(Debug, Serialize, ToSchema)]
pub struct ErrorDetail {
    /// The gRPC code name in snake case: `invalid_argument`, `out_of_range`,
    /// `resource_exhausted`, `deadline_exceeded`, `unauthenticated`, `unavailable`,
    /// `internal`.
    pub code: &'static str,
    /// The offending field, e.g. `frames[3].pose`, where the error is about one.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub field: Option<String>,
    /// One line: the field and what is wrong with it.
    pub message: String,
    /// Seconds to wait before retrying (429 only).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub retry_after_s: Option<u64>,
}

/// HTTP status of an error.
pub fn http_status(e: &Error) -> StatusCode {
    match e {
        Error::InvalidInput { .. } => StatusCode::BAD_REQUEST,
        Error::UnsupportedMediaType(_) => StatusCode::UNSUPPORTED_MEDIA_TYPE,
        Error::TooLarge { .. } => StatusCode::PAYLOAD_TOO_LARGE,
        Error::Unauthenticated(_) => StatusCode::UNAUTHORIZED,
        Error::Overloaded { .. } => StatusCode::TOO_MANY_REQUESTS,
        Error::DeadlineExceeded(_) => StatusCode::GATEWAY_TIMEOUT,
        // nginx's "client closed request"; no client reads it.
        Error::Cancelled(_) => StatusCode::from_u16(499).expect("a valid status code"),
        Error::Unavailable(_) => StatusCode::SERVICE_UNAVAILABLE,
        Error::File { .. } | Error::Internal(_) => StatusCode::INTERNAL_SERVER_ERROR,
    }
}

/// gRPC code of an error.
pub fn grpc_code(e: &Error) -> tonic::Code {
    match e {
        Error::InvalidInput { .. } | Error::UnsupportedMediaType(_) => tonic::Code::InvalidArgument,
        Error::TooLarge { .. } => tonic::Code::OutOfRange,
        Error::Unauthenticated(_) => tonic::Code::Unauthenticated,
        Error::Overloaded { .. } => tonic::Code::ResourceExhausted,
        Error::DeadlineExceeded(_) => tonic::Code::DeadlineExceeded,
        Error::Cancelled(_) => tonic::Code::Cancelled,
        Error::Unavailable(_) => tonic::Code::Unavailable,
        Error::File { .. } | Error::Internal(_) => tonic::Code::Internal,
    }
}

/// `invalid_argument`, ...: the code's name as REST bodies and metrics labels spell it.
pub fn code_name(code: tonic::Code) -> &'static str {
    use tonic::Code::*;
    match code {
        Ok => "ok",
        Cancelled => "cancelled",
        Unknown => "unknown",
        InvalidArgument => "invalid_argument",
        DeadlineExceeded => "deadline_exceeded",
        NotFound => "not_found",
        AlreadyExists => "already_exists",
        PermissionDenied => "permission_denied",
        ResourceExhausted => "resource_exhausted",
        FailedPrecondition => "failed_precondition",
        Aborted => "aborted",
        OutOfRange => "out_of_range",
        Unimplemented => "unimplemented",
        Internal => "internal",
        Unavailable => "unavailable",
        DataLoss => "data_loss",
        Unauthenticated => "unauthenticated",
    }
}

fn field(e: &Error) -> Option<String> {
    match e {
        Error::InvalidInput { field, .. } | Error::TooLarge { field, .. } => Some(field.clone()),
        _ => None,
    }
}

fn retry_after(e: &Error) -> Option<u64> {
    match e {
        Error::Overloaded { retry_after_s, .. } => Some(*retry_after_s),
        _ => None,
    }
}

/// The error as a gRPC status: its code, and the one-line message.
pub fn to_status(e: &Error) -> tonic::Status {
    let mut status = tonic::Status::new(grpc_code(e), e.to_string());
    if let Some(s) = retry_after(e)
        && let Ok(v) = s.to_string().parse()
    {
        status.metadata_mut().insert("retry-after", v);
    }
    status
}

/// An [`Error`] as an axum response.
#[derive(Debug)]
pub struct ApiError(pub Error);

impl From<Error> for ApiError {
    fn from(e: Error) -> Self {
        ApiError(e)
    }
}

impl IntoResponse for ApiError {
    fn into_response(self) -> Response {
        let e = self.0;
        let status = http_status(&e);
        let body = ErrorBody {
            error: ErrorDetail { code: code_name(grpc_code(&e)), field: field(&e), message: e.to_string(), retry_after_s: retry_after(&e) },
        };
        let mut response = (status, Json(body)).into_response();
        let headers = response.headers_mut();
        if let Some(s) = retry_after(&e) {
            headers.insert(header::RETRY_AFTER, HeaderValue::from(s));
        }
        if matches!(e, Error::Unauthenticated(_)) {
            headers.insert(header::WWW_AUTHENTICATE, HeaderValue::from_static("Bearer"));
        }
        response
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_error_has_a_4xx_or_5xx_and_a_code() {
        let cases = [
            (Error::invalid("frames[3].pose", "rotation is not orthonormal"), 400, tonic::Code::InvalidArgument),
            (Error::too_large("frames", "17 frames"), 413, tonic::Code::OutOfRange),
            (Error::Overloaded { message: "queue full".into(), retry_after_s: 2 }, 429, tonic::Code::ResourceExhausted),
            (Error::DeadlineExceeded("60 s".into()), 504, tonic::Code::DeadlineExceeded),
            (Error::Cancelled("the client went away".into()), 499, tonic::Code::Cancelled),
            (Error::Unauthenticated("bad token".into()), 401, tonic::Code::Unauthenticated),
            (Error::Unavailable("warming up".into()), 503, tonic::Code::Unavailable),
            (Error::UnsupportedMediaType("text/plain".into()), 415, tonic::Code::InvalidArgument),
            (Error::Internal("panic".into()), 500, tonic::Code::Internal),
        ];
        for (e, http, grpc) in cases {
            assert_eq!(http_status(&e).as_u16(), http, "{e}");
            assert_eq!(to_status(&e).code(), grpc, "{e}");
            assert_eq!(to_status(&e).message(), e.to_string());
        }
        let s = to_status(&Error::Overloaded { message: "q".into(), retry_after_s: 3 });
        assert_eq!(s.metadata().get("retry-after").unwrap(), "3");
    }
}
