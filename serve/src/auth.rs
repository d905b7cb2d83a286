//! The one token rule of every metahrl server.
//!
//! A server runs with a token or with authentication explicitly disabled (`no_auth`), never
//! by default without one: [`Auth::new`] is the only place that rule is written. Presented
//! tokens are compared in time independent of where the first difference is ([`Auth::accepts`]).
//! The gRPC APIs (job API, learner service) take `authorization: Bearer <token>` through
//! [`Interceptor`]; the actor gateway checks its own header with [`Auth::accepts`]. Reflection
//! and `grpc.health.v1` stay open: they reveal only the schema and whether a server is up.

use tonic::{Request, Status};

#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Auth {
    Token(String),
    /// Explicitly disabled (`--no-auth`).
    Disabled,
}

/// A token configuration that is not valid; the caller names its own fields.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum AuthError {
    #[error("a token and no_auth: choose one")]
    Both,
    #[error("a token is required (or disable authentication explicitly with no_auth)")]
    Missing,
    #[error("the token must not be empty")]
    Empty,
    #[error("the token must be printable ASCII (it travels in an HTTP/2 header)")]
    NotPrintable,
}

impl Auth {
    /// The rule: exactly one of a non-empty printable token and `no_auth`.
    pub fn new(token: Option<&str>, no_auth: bool) -> Result<Auth, AuthError> {
        match (token, no_auth) {
            (Some(_), true) => Err(AuthError::Both),
            (None, true) => Ok(Auth::Disabled),
            (None, false) => Err(AuthError::Missing),
            (Some(t), false) if t.trim().is_empty() => Err(AuthError::Empty),
            (Some(t), false) if !t.bytes().all(|b| b.is_ascii_graphic()) => Err(AuthError::NotPrintable),
            (Some(t), false) => Ok(Auth::Token(t.to_owned())),
        }
    }

    pub fn describe(&self) -> &'static str {
        match self {
            Auth::Token(_) => "bearer token",
            Auth::Disabled => "DISABLED",
        }
    }

    /// Whether `presented` (absent: no credentials) gets in.
    pub fn accepts(&self, presented: Option<&[u8]>) -> bool {
        match self {
            Auth::Disabled => true,
            Auth::Token(t) => presented.is_some_and(|p| same(p, t.as_bytes())),
        }
    }
}

/// Compares in time independent of where the first difference is.
fn same(a: &[u8], b: &[u8]) -> bool {
    a.len() == b.len() && a.iter().zip(b).fold(0u8, |acc, (x, y)| acc | (x ^ y)) == 0
}

/// The Bearer check of a gRPC API, as a tonic interceptor; each refusal is logged and, with
/// [`Interceptor::with_refusals`], counted (`metahrl_auth_refused_total{api=...}`).
#[derive(Debug, Clone)]
pub struct Interceptor {
    auth: Auth,
    refused: Option<crate::telemetry::RefusalCounter>,
}

impl Interceptor {
    pub fn new(auth: Auth) -> Self {
        Interceptor { auth, refused: None }
    }

    /// Counts every refused request on `counter` (from [`crate::Telemetry::refusals`]).
    pub fn with_refusals(mut self, counter: crate::telemetry::RefusalCounter) -> Self {
        self.refused = Some(counter);
        self
    }

    fn refuse(&self, request: &Request<()>, status: Status) -> Status {
        if let Some(c) = &self.refused {
            c.inc();
        }
        let peer = request.remote_addr().map(|a| a.to_string()).unwrap_or_default();
        tracing::warn!(%peer, reason = status.message(), "request refused: authentication");
        status
    }
}

/// The credentials of an `authorization` value of the Bearer scheme. The scheme name is
/// case-insensitive (RFC 7235 section 2.1), so `bearer` and `BEARER` are accepted too; the
/// token itself is compared exactly.
fn bearer_token(value: &[u8]) -> Option<&[u8]> {
    const SCHEME: &[u8] = b"bearer ";
    let (scheme, token) = (value.get(..SCHEME.len())?, &value[SCHEME.len()..]);
    scheme.eq_ignore_ascii_case(SCHEME).then_some(token)
}

impl tonic::service::Interceptor for Interceptor {
    fn call(&mut self, request: Request<()>) -> Result<Request<()>, Status> {
        // A connection that passed the check may use the places kept for authenticated
        // clients, and when idle it is closed to make room only after every idle anonymous one
        // (see `crate::listen::Connections`).
        let admit = |request: Request<()>| {
            if let Some(c) = request.extensions().get::<crate::listen::Connection>() {
                c.authenticated();
            }
            Ok(request)
        };
        if self.auth == Auth::Disabled {
            return admit(request);
        }
        let refused = match request.metadata().get("authorization") {
            None => Status::unauthenticated("missing authorization: Bearer <token>"),
            Some(v) => match bearer_token(v.as_bytes()) {
                Some(token) if self.auth.accepts(Some(token)) => return admit(request),
                Some(_) => Status::unauthenticated("invalid token"),
                None => Status::unauthenticated("authorization: expected the Bearer scheme (Bearer <token>)"),
            },
        };
        Err(self.refuse(&request, refused))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use tonic::service::Interceptor as _;

    fn call(value: Option<&str>) -> Result<(), tonic::Code> {
        let mut i = Interceptor::new(Auth::Token("s3cret".into()));
        let mut r = Request::new(());
        if let Some(v) = value {
            r.metadata_mut().insert("authorization", v.parse().unwrap());
        }
        i.call(r).map(drop).map_err(|s| s.code())
    }

    #[test]
    fn the_scheme_is_case_insensitive_and_the_token_is_not() {
        for ok in ["Bearer s3cret", "bearer s3cret", "BEARER s3cret", "BeArEr s3cret"] {
            assert_eq!(call(Some(ok)), Ok(()), "{ok}");
        }
        for bad in ["Bearer S3CRET", "Bearer s3cre", "Basic s3cret", "Bearers3cret", "s3cret", "Bearer"] {
            assert_eq!(call(Some(bad)), Err(tonic::Code::Unauthenticated), "{bad}");
        }
        assert_eq!(call(None), Err(tonic::Code::Unauthenticated));
    }

    #[test]
    fn refusals_are_counted_and_admissions_are_not() {
        let counter = crate::telemetry::RefusalCounter::default();
        let mut i = Interceptor::new(Auth::Token("s3cret".into())).with_refusals(counter.clone());
        for value in [Some("Bearer s3cret"), Some("Bearer nope"), None, Some("Basic s3cret"), Some("bearer s3cret")] {
            let mut r = Request::new(());
            if let Some(v) = value {
                r.metadata_mut().insert("authorization", v.parse().unwrap());
            }
            let _ = i.call(r);
        }
        assert_eq!(counter.get(), 3);
    }

    #[test]
    fn a_token_or_no_auth_never_neither() {
        assert_eq!(Auth::new(Some("t"), false), Ok(Auth::Token("t".into())));
        assert_eq!(Auth::new(None, true), Ok(Auth::Disabled));
        assert_eq!(Auth::new(Some("t"), true), Err(AuthError::Both));
        assert_eq!(Auth::new(None, false), Err(AuthError::Missing));
        assert_eq!(Auth::new(Some(" "), false), Err(AuthError::Empty));
        assert_eq!(Auth::new(Some("a b"), false), Err(AuthError::NotPrintable));
        assert!(Auth::Disabled.accepts(None));
        assert!(!Auth::Token("t".into()).accepts(None));
        assert!(!Auth::Token("t".into()).accepts(Some(b"u")));
    }
}
