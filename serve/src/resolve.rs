//! One URL, several servers: `http://learner:50052` names every address its host resolves to.
//!
//! Docker's embedded DNS answers a scaled service's name (`--scale learner=2`) with the IP of
//! every replica, and a Swarm service in `dnsrr` mode does the same; the coordinator (units to
//! learners) and the actor (a session per learner's pool) treat each address as a server of its
//! own. Names are resolved again whenever the caller asks, so replicas that come and go are seen.

use std::net::{IpAddr, SocketAddr};
use std::time::Duration;

use tonic::transport::Uri;

/// How long one resolution may take before it counts as failed.
pub const RESOLVE_TIMEOUT: Duration = Duration::from_secs(3);

#[derive(Debug, thiserror::Error)]
pub enum ResolveError {
    #[error("{url:?}: {reason}")]
    Invalid { url: String, reason: String },
    #[error("{url:?}: resolving {host}: {reason}")]
    Lookup { url: String, host: String, reason: String },
}

/// A server URL as the user gave it (`http://host:port`), checked once.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ServerUrl {
    url: String,
    scheme: String,
    host: String,
    port: u16,
}

/// One address of a [`ServerUrl`]: what to connect to, and the URL it came from.
#[derive(Debug, Clone, PartialEq, Eq, PartialOrd, Ord)]
pub struct ServerAddr {
    pub addr: SocketAddr,
    /// `scheme://ip:port`, for `tonic::transport::Endpoint`.
    pub url: String,
}

impl ServerUrl {
    pub fn parse(url: &str) -> Result<Self, ResolveError> {
        let bad = |reason: &str| ResolveError::Invalid { url: url.to_owned(), reason: reason.to_owned() };
        let uri = url.parse::<Uri>().map_err(|e| bad(&e.to_string()))?;
        let scheme = match uri.scheme_str() {
            Some(s @ ("http" | "https")) => s.to_owned(),
            _ => return Err(bad("not a valid URI (e.g. http://127.0.0.1:50061): the scheme must be http or https")),
        };
        let host = uri.host().filter(|h| !h.is_empty()).ok_or_else(|| bad("has no host"))?;
        let host = host.trim_start_matches('[').trim_end_matches(']').to_owned();
        let port = uri.port_u16().unwrap_or(if scheme == "https" { 443 } else { 80 });
        Ok(ServerUrl { url: url.to_owned(), scheme, host, port })
    }

    /// The URL as given.
    pub fn as_str(&self) -> &str {
        &self.url
    }

    /// Every address the host names now, sorted, without duplicates (an IP literal is one).
    pub async fn resolve(&self) -> Result<Vec<ServerAddr>, ResolveError> {
        let addrs: Vec<SocketAddr> = match self.host.parse::<IpAddr>() {
            Ok(ip) => vec![SocketAddr::new(ip, self.port)],
            Err(_) => {
                let failed =
                    |reason: String| ResolveError::Lookup { url: self.url.clone(), host: self.host.clone(), reason };
                let lookup = tokio::net::lookup_host((self.host.as_str(), self.port));
                tokio::time::timeout(RESOLVE_TIMEOUT, lookup)
                    .await
                    .map_err(|_| failed(format!("no answer within {RESOLVE_TIMEOUT:?}")))?
                    .map_err(|e| failed(e.to_string()))?
                    .collect()
            }
        };
        let mut out: Vec<ServerAddr> =
            addrs.into_iter().map(|addr| ServerAddr { addr, url: format!("{}://{addr}", self.scheme) }).collect();
        out.sort();
        out.dedup();
        Ok(out)
    }
}

/// Every address of every URL, sorted and without duplicates; URLs that do not resolve now are
/// left out, and their errors returned beside the addresses.
pub async fn resolve_all(urls: &[ServerUrl]) -> (Vec<ServerAddr>, Vec<ResolveError>) {
    let (mut addrs, mut errors) = (Vec::new(), Vec::new());
    for u in urls {
        match u.resolve().await {
            Ok(a) => addrs.extend(a),
            Err(e) => errors.push(e),
        }
    }
    addrs.sort();
    addrs.dedup_by(|a, b| a.addr == b.addr);
    (addrs, errors)
}

/// Splits `--learner` values: the flag may repeat, and each value may list URLs separated by
/// commas; blanks are dropped.
pub fn split_urls<S: AsRef<str>>(values: &[S]) -> Vec<String> {
    values
        .iter()
        .flat_map(|v| v.as_ref().split(','))
        .map(str::trim)
        .filter(|s| !s.is_empty())
        .map(str::to_owned)
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn parses_urls_and_refuses_bad_ones() {
        let u = ServerUrl::parse("http://learner:50052").unwrap();
        assert_eq!((u.host.as_str(), u.port), ("learner", 50052));
        assert_eq!(ServerUrl::parse("http://[::1]:7").unwrap().host, "::1");
        assert_eq!(ServerUrl::parse("https://h").unwrap().port, 443);
        for bad in ["learner:50052", "ftp://h:1", "", "http://"] {
            assert!(ServerUrl::parse(bad).is_err(), "{bad} accepted");
        }
    }

    #[test]
    fn splits_repeated_and_comma_separated_values() {
        let v = split_urls(&["http://a:1, http://b:2", "", "http://c:3,"]);
        assert_eq!(v, ["http://a:1", "http://b:2", "http://c:3"]);
    }

    #[tokio::test]
    async fn resolves_literals_and_names() {
        let urls = [ServerUrl::parse("http://127.0.0.2:9").unwrap(), ServerUrl::parse("http://127.0.0.1:9").unwrap()];
        let (addrs, errors) = resolve_all(&urls).await;
        assert!(errors.is_empty());
        let got: Vec<&str> = addrs.iter().map(|a| a.url.as_str()).collect();
        assert_eq!(got, ["http://127.0.0.1:9", "http://127.0.0.2:9"]);
        let v6 = ServerUrl::parse("http://[::1]:9").unwrap().resolve().await.unwrap();
        assert_eq!(v6[0].url, "http://[::1]:9");
        let local = ServerUrl::parse("http://localhost:9").unwrap().resolve().await.unwrap();
        assert!(!local.is_empty() && local.iter().all(|a| a.addr.ip().is_loopback()));
        let nowhere = ServerUrl::parse("http://no-such-host.invalid:9").unwrap();
        assert!(matches!(nowhere.resolve().await, Err(ResolveError::Lookup { .. })));
    }
}
