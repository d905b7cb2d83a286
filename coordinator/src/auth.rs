//! Bearer-token authentication of the job API. Reflection stays open (it reveals only the
//! schema, which is in the repository anyway), so grpcurl can list and describe services
//! without a token; every `metahrl.v1.Coordinator` call needs `authorization: Bearer <token>`.

use tonic::{Request, Status};

#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Auth {
    Token(String),
    /// Explicitly disabled (`--no-auth`).
    Disabled,
}

impl Auth {
    pub fn describe(&self) -> &'static str {
        match self {
            Auth::Token(_) => "bearer token",
            Auth::Disabled => "DISABLED",
        }
    }
}

/// Compares in time independent of where the first difference is.
fn same(a: &[u8], b: &[u8]) -> bool {
    a.len() == b.len() && a.iter().zip(b).fold(0u8, |acc, (x, y)| acc | (x ^ y)) == 0
}

#[derive(Debug, Clone)]
pub struct Interceptor {
    expected: Option<Vec<u8>>,
}

impl Interceptor {
    pub fn new(auth: Auth) -> Self {
        match auth {
            Auth::Token(t) => Interceptor { expected: Some(t.into_bytes()) },
            Auth::Disabled => Interceptor { expected: None },
        }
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
        let Some(expected) = &self.expected else { return Ok(request) };
        match request.metadata().get("authorization") {
            None => Err(Status::unauthenticated("missing authorization: Bearer <token>")),
            Some(v) => match bearer_token(v.as_bytes()) {
                Some(token) if same(token, expected) => Ok(request),
                Some(_) => Err(Status::unauthenticated("invalid token")),
                None => Err(Status::unauthenticated("authorization: expected the Bearer scheme (Bearer <token>)")),
            },
        }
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
}
