//! The run's shared bearer token on every gRPC call between roles.
//!
//! Servers wrap each service in [`require`]: a call whose `authorization` metadata is not
//! `Bearer <token>` is refused with `UNAUTHENTICATED` before any handler runs, counted by the
//! callback the server passes in, and logged without the token (neither the expected nor the
//! presented one). Clients attach it with [`Credentials`]. Tokens come from a file or the
//! environment ([`load_token`]), never from a command line, which every user of the host can
//! read in the process list.

use std::path::Path;
use std::sync::Arc;

use legnav_proto::same_secret as same;

use tonic::metadata::MetadataValue;
use tonic::service::Interceptor;
use tonic::{Request, Status};

/// The environment variable that carries the token when no file is given.
pub const TOKEN_ENV: &str = "LEGNAV_TOKEN";

#[derive(Debug, thiserror::Error)]
pub enum TokenError {
    #[error("reading the token file {path}: {source}")]
    Read { path: String, source: std::io::Error },
    #[error("the token in {0} is empty")]
    Empty(String),
    #[error("the token in {0} is not printable ASCII (it travels as gRPC metadata)")]
    NotAscii(String),
}

fn checked(token: &str, origin: &str) -> Result<String, TokenError> {
    let token = token.trim();
    if token.is_empty() {
        return Err(TokenError::Empty(origin.into()));
    }
    if !token.bytes().all(|b| (0x21..0x7f).contains(&b)) {
        return Err(TokenError::NotAscii(origin.into()));
    }
    Ok(token.to_string())
}

/// The token from `file` if given, else from `$LEGNAV_TOKEN` if set; `None` when neither is.
pub fn load_token(file: Option<&Path>) -> Result<Option<String>, TokenError> {
    if let Some(path) = file {
        let text = std::fs::read_to_string(path)
            .map_err(|source| TokenError::Read { path: path.display().to_string(), source })?;
        return checked(&text, &path.display().to_string()).map(Some);
    }
    match std::env::var(TOKEN_ENV) {
        Ok(t) if !t.trim().is_empty() => checked(&t, TOKEN_ENV).map(Some),
        _ => Ok(None),
    }
}

/// A client interceptor that presents the token (or nothing, for runs without one).
#[derive(Clone, Default)]
pub struct Credentials {
    header: Option<MetadataValue<tonic::metadata::Ascii>>,
}

impl Credentials {
    pub fn new(token: Option<&str>) -> Self {
        let header = token.and_then(|t| MetadataValue::try_from(format!("Bearer {t}")).ok());
        Self { header }
    }
}

impl std::fmt::Debug for Credentials {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        // Never print the secret.
        f.debug_struct("Credentials").field("token", &self.header.as_ref().map(|_| "<set>")).finish()
    }
}

impl Interceptor for Credentials {
    fn call(&mut self, mut request: Request<()>) -> Result<Request<()>, Status> {
        if let Some(h) = &self.header {
            request.metadata_mut().insert("authorization", h.clone());
        }
        Ok(request)
    }
}

/// A server interceptor that admits only calls presenting `token` (all calls when `None`).
#[derive(Clone)]
pub struct RequireToken {
    expected: Option<Arc<Vec<u8>>>,
    on_refused: Arc<dyn Fn() + Send + Sync>,
}

/// The interceptor for a server of the run's `token`; `on_refused` counts each refusal.
pub fn require(token: Option<&str>, on_refused: Arc<dyn Fn() + Send + Sync>) -> RequireToken {
    RequireToken { expected: token.map(|t| Arc::new(format!("Bearer {t}").into_bytes())), on_refused }
}

impl Interceptor for RequireToken {
    fn call(&mut self, request: Request<()>) -> Result<Request<()>, Status> {
        let Some(expected) = &self.expected else {
            return Ok(request);
        };
        let presented = request.metadata().get("authorization").map(|v| v.as_bytes());
        if presented.is_some_and(|p| same(p, expected)) {
            return Ok(request);
        }
        (self.on_refused)();
        let peer = request.remote_addr().map_or_else(|| "unknown".to_string(), |a| a.to_string());
        tracing::warn!(
            %peer,
            presented = if presented.is_some() { "a wrong token" } else { "no token" },
            "refused a call without the run's token"
        );
        Err(Status::unauthenticated("missing or wrong run token"))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn only_the_right_bearer_token_passes_and_refusals_are_counted() {
        let refused = Arc::new(std::sync::atomic::AtomicU32::new(0));
        let r = refused.clone();
        let mut server = require(
            Some("s3cret"),
            Arc::new(move || {
                r.fetch_add(1, std::sync::atomic::Ordering::SeqCst);
            }),
        );
        let mut good = Credentials::new(Some("s3cret"));
        let mut bad = Credentials::new(Some("s3cre7"));
        let mut none = Credentials::new(None);
        assert!(server.call(good.call(Request::new(())).unwrap()).is_ok());
        for c in [&mut bad, &mut none] {
            let e = server.call(c.call(Request::new(())).unwrap()).unwrap_err();
            assert_eq!(e.code(), tonic::Code::Unauthenticated);
            assert!(!e.message().contains("s3cret"));
        }
        assert_eq!(refused.load(std::sync::atomic::Ordering::SeqCst), 2);
        // A server without a token admits everyone.
        let mut open = require(None, Arc::new(|| {}));
        assert!(open.call(Request::new(())).is_ok());
        assert!(!format!("{good:?}").contains("s3cret"));
    }

    #[test]
    fn tokens_load_from_a_file_trimmed_and_bad_ones_are_named() {
        let dir = std::env::temp_dir().join(format!("legnav-token-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let f = dir.join("token");
        std::fs::write(&f, "abc-123\n").unwrap();
        assert_eq!(load_token(Some(&f)).unwrap().as_deref(), Some("abc-123"));
        std::fs::write(&f, "  \n").unwrap();
        assert!(matches!(load_token(Some(&f)), Err(TokenError::Empty(_))));
        std::fs::write(&f, "with space").unwrap();
        assert!(matches!(load_token(Some(&f)), Err(TokenError::NotAscii(_))));
        let missing = dir.join("missing");
        let e = load_token(Some(&missing)).unwrap_err().to_string();
        assert!(e.contains("missing"), "{e}");
        assert!(same(b"abc", b"abc") && !same(b"abc", b"abd") && !same(b"abc", b"ab"));
        let _ = std::fs::remove_dir_all(&dir);
    }
}
