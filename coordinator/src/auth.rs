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
            Auth::Token(t) => Interceptor { expected: Some(format!("Bearer {t}").into_bytes()) },
            Auth::Disabled => Interceptor { expected: None },
        }
    }
}

impl tonic::service::Interceptor for Interceptor {
    fn call(&mut self, request: Request<()>) -> Result<Request<()>, Status> {
        let Some(expected) = &self.expected else { return Ok(request) };
        match request.metadata().get("authorization") {
            None => Err(Status::unauthenticated("missing authorization: Bearer <token>")),
            Some(v) if same(v.as_bytes(), expected) => Ok(request),
            Some(_) => Err(Status::unauthenticated("invalid token")),
        }
    }
}
