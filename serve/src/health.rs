//! The client side of `grpc.health.v1` (`metahrl health`): what a compose healthcheck or an
//! operator asks a coordinator or learner. The servers answer it without a token.

use std::time::Duration;

use tonic_health::pb::HealthCheckRequest;
pub use tonic_health::pb::health_check_response::ServingStatus;
use tonic_health::pb::health_client::HealthClient;

#[derive(Debug, thiserror::Error)]
pub enum HealthError {
    #[error("{endpoint}: not a valid endpoint: {reason}")]
    Endpoint { endpoint: String, reason: String },
    #[error("{endpoint}: cannot connect: {reason}")]
    Connect { endpoint: String, reason: String },
    #[error("{endpoint}: health check of {service:?} failed: {status}")]
    Check { endpoint: String, service: String, status: tonic::Status },
}

/// Asks `endpoint` (e.g. `http://127.0.0.1:50051`) for the status of `service` ("" for the
/// whole server), within `timeout`.
pub async fn check(endpoint: &str, service: &str, timeout: Duration) -> Result<ServingStatus, HealthError> {
    let channel = tonic::transport::Endpoint::from_shared(endpoint.to_owned())
        .map_err(|e| HealthError::Endpoint { endpoint: endpoint.into(), reason: e.to_string() })?
        .connect_timeout(timeout)
        .timeout(timeout)
        .connect()
        .await
        .map_err(|e| HealthError::Connect { endpoint: endpoint.into(), reason: e.to_string() })?;
    let reply = HealthClient::new(channel)
        .check(HealthCheckRequest { service: service.into() })
        .await
        .map_err(|status| HealthError::Check { endpoint: endpoint.into(), service: service.into(), status })?;
    Ok(reply.into_inner().status())
}
