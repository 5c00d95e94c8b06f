//! Optional bearer-key authentication: keys from a file (one per line, `#`
//! comments) and/or an environment variable (comma-separated), compared in
//! constant time; `401` with the error body and `WWW-Authenticate: Bearer`
//! otherwise. Keys are never logged: the type's `Debug` prints only their count.

use std::path::Path;
use std::sync::Arc;

use axum::extract::{Request, State};
use axum::http::header::{AUTHORIZATION, WWW_AUTHENTICATE};
use axum::http::{HeaderValue, StatusCode};
use axum::middleware::Next;
use axum::response::{IntoResponse, Response};
use thiserror::Error;

use super::error::ApiError;
use super::AppState;

/// Shortest key accepted: shorter ones are guessable.
pub const MIN_KEY_LEN: usize = 16;
const BEARER: &str = "Bearer ";

#[derive(Debug, Error)]
pub enum AuthError {
    #[error("API key file {path}: {message}")]
    File { path: String, message: String },
    #[error("an API key ({where_}) is shorter than {MIN_KEY_LEN} characters")]
    TooShort { where_: String },
}

/// The accepted keys.
#[derive(Clone, Default)]
pub struct ApiKeys {
    keys: Vec<Vec<u8>>,
}

impl std::fmt::Debug for ApiKeys {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "ApiKeys({} key(s), redacted)", self.keys.len())
    }
}

/// Equal in time that depends only on the lengths, not on where they differ.
fn constant_time_eq(a: &[u8], b: &[u8]) -> bool {
    let mut diff = a.len() ^ b.len();
    for i in 0..a.len().max(b.len()) {
        let x = a.get(i).copied().unwrap_or(0);
        let y = b.get(i).copied().unwrap_or(0);
        diff |= usize::from(x ^ y);
    }
    diff == 0
}

impl ApiKeys {
    /// Keys from `file` (one per line; blank lines and `#` comments skipped) and
    /// from `list` (already split), each at least [`MIN_KEY_LEN`] long.
    pub fn load(file: Option<&Path>, list: &[String]) -> Result<Self, AuthError> {
        let mut keys = Vec::new();
        if let Some(path) = file {
            let text = std::fs::read_to_string(path).map_err(|e| AuthError::File {
                path: path.display().to_string(),
                message: e.to_string(),
            })?;
            for (n, line) in text.lines().enumerate() {
                let key = line.trim();
                if key.is_empty() || key.starts_with('#') {
                    continue;
                }
                if key.len() < MIN_KEY_LEN {
                    return Err(AuthError::TooShort {
                        where_: format!("{} line {}", path.display(), n + 1),
                    });
                }
                keys.push(key.as_bytes().to_vec());
            }
        }
        for (i, key) in list.iter().map(|k| k.trim()).enumerate() {
            if key.is_empty() {
                continue;
            }
            if key.len() < MIN_KEY_LEN {
                return Err(AuthError::TooShort {
                    where_: format!("UPOSE3D_API_KEYS entry {}", i + 1),
                });
            }
            keys.push(key.as_bytes().to_vec());
        }
        Ok(Self { keys })
    }

    pub fn is_empty(&self) -> bool {
        self.keys.is_empty()
    }

    pub fn len(&self) -> usize {
        self.keys.len()
    }

    /// Whether `candidate` is one of the keys; every key is compared, so the time
    /// does not tell which key came closest.
    pub fn accepts(&self, candidate: &[u8]) -> bool {
        self.keys
            .iter()
            .fold(false, |found, key| constant_time_eq(key, candidate) | found)
    }
}

fn unauthorized(message: &str) -> Response {
    let mut response =
        ApiError::new(StatusCode::UNAUTHORIZED, "unauthorized", message).into_response();
    response
        .headers_mut()
        .insert(WWW_AUTHENTICATE, HeaderValue::from_static("Bearer"));
    response
}

/// Why a request that presents `authorization` (the header's or metadata's
/// value) is refused, or `None` when it may pass: no keys configured, or
/// `Bearer <key>` of a known key. Shared by the HTTP middleware and gRPC.
pub fn bearer_refusal(keys: Option<&ApiKeys>, authorization: Option<&str>) -> Option<&'static str> {
    let keys = keys?;
    match authorization.and_then(|v| v.strip_prefix(BEARER)) {
        None => Some("this server needs `Authorization: Bearer <API key>`"),
        Some(key) if keys.accepts(key.trim().as_bytes()) => None,
        Some(_) => Some("unknown API key"),
    }
}

/// Lets a request through only with `Authorization: Bearer <key>` of a known key.
pub async fn require_key(
    State(state): State<Arc<AppState>>,
    request: Request,
    next: Next,
) -> Response {
    let authorization = request
        .headers()
        .get(AUTHORIZATION)
        .and_then(|v| v.to_str().ok());
    match bearer_refusal(state.api_keys(), authorization) {
        None => next.run(request).await,
        Some(reason) => unauthorized(reason),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn keys_load_from_file_and_list_and_compare_exactly() {
        let dir = tempfile::tempdir().expect("tempdir");
        let file = dir.path().join("keys");
        std::fs::write(&file, "# studio keys\n\nstudio-a-0123456789abcdef\n").expect("write");
        let keys = ApiKeys::load(Some(&file), &["pipeline-0123456789abcdef".into()]).expect("keys");
        assert_eq!(keys.len(), 2);
        assert!(keys.accepts(b"studio-a-0123456789abcdef"));
        assert!(keys.accepts(b"pipeline-0123456789abcdef"));
        assert!(!keys.accepts(b"studio-a-0123456789abcdeF"));
        assert!(!keys.accepts(b"studio-a-0123456789abcde"));
        assert!(!keys.accepts(b""));
        assert!(
            !format!("{keys:?}").contains("studio"),
            "Debug redacts the keys"
        );
    }

    #[test]
    fn short_keys_and_missing_files_are_refused() {
        assert!(matches!(
            ApiKeys::load(None, &["short".into()]),
            Err(AuthError::TooShort { .. })
        ));
        assert!(matches!(
            ApiKeys::load(Some(Path::new("/no/such/keys")), &[]),
            Err(AuthError::File { .. })
        ));
        assert!(ApiKeys::load(None, &[]).expect("none").is_empty());
    }

    #[test]
    fn constant_time_comparison_is_plain_equality() {
        assert!(constant_time_eq(b"abc", b"abc"));
        assert!(!constant_time_eq(b"abc", b"abd"));
        assert!(!constant_time_eq(b"abc", b"abcd"));
        assert!(constant_time_eq(b"", b""));
    }
}
