//! Client helpers shared by the roles: connect with retries (TCP no-delay), over TLS when the
//! environment asks for it ([`crate::tls`]), attach the bearer token from `TPSP_TOKEN` to every
//! call, and move policy snapshots in chunks.

use crate::tls::{TlsError, TlsFiles};
use crate::v1;
use std::time::{Duration, Instant};
use tonic::service::interceptor::InterceptedService;
use tonic::transport::{Channel, Endpoint};
use tonic::{Request, Status};

/// Adds `authorization: Bearer <TPSP_TOKEN>` when the variable is set.
#[derive(Clone, Debug, Default)]
pub struct Auth {
    header: Option<tonic::metadata::MetadataValue<tonic::metadata::Ascii>>,
}

impl Auth {
    pub fn from_env() -> Auth {
        let header = std::env::var(crate::config::TOKEN_ENV)
            .ok()
            .filter(|t| !t.is_empty())
            .and_then(|t| format!("Bearer {t}").parse().ok());
        Auth { header }
    }
}

impl tonic::service::Interceptor for Auth {
    fn call(&mut self, mut req: Request<()>) -> Result<Request<()>, Status> {
        if let Some(h) = &self.header {
            req.metadata_mut().insert("authorization", h.clone());
        }
        Ok(req)
    }
}

/// The coordinator client every role uses.
pub type CoordinatorClient = v1::coordinator_client::CoordinatorClient<InterceptedService<Channel, Auth>>;

/// The perturber client actors use.
pub type PerturberClient = v1::perturber_client::PerturberClient<InterceptedService<Channel, Auth>>;

/// The endpoint for `url`: TCP no-delay, a 2 s connect timeout, and TLS when `tls` has a CA
/// (an `http://` address is then taken as `https://`). No call timeout: callers set their own.
pub(crate) fn endpoint_for(url: &str, tls: Option<&TlsFiles>) -> Result<Endpoint, ClientError> {
    let tls = match tls {
        Some(f) => f.client_config()?,
        None => None,
    };
    let url = if tls.is_some() { crate::tls::https(url) } else { url.to_string() };
    let mut ep = Endpoint::from_shared(url.clone())
        .map_err(|e| ClientError::Address(url.clone(), e.to_string()))?
        .tcp_nodelay(true)
        .connect_timeout(Duration::from_secs(2));
    if let Some(c) = tls {
        ep = ep.tls_config(c).map_err(|e| ClientError::Tls(TlsError::Tonic(e.to_string())))?;
    }
    Ok(ep)
}

/// A channel to `url` once (no retries), over TLS when the environment asks for it: for callers
/// of services other than the roles' own (gRPC health).
pub async fn connect_channel(url: &str, timeout: Duration) -> Result<Channel, ClientError> {
    let ep = endpoint_for(url, TlsFiles::from_env()?.as_ref())?.timeout(timeout);
    ep.connect().await.map_err(|e| ClientError::Unreachable(url.into(), Duration::from_secs(2), chain(&e)))
}

/// Connect to a perturber at `url` once (no retries: callers fall back and try again later),
/// over TLS when the environment asks for it.
pub async fn connect_perturber(url: &str) -> Result<PerturberClient, ClientError> {
    let ep = endpoint_for(url, TlsFiles::from_env()?.as_ref())?.timeout(Duration::from_secs(30));
    let ch = ep.connect().await.map_err(|e| ClientError::Unreachable(url.into(), Duration::from_secs(2), chain(&e)))?;
    Ok(v1::perturber_client::PerturberClient::with_interceptor(ch, Auth::from_env()).max_decoding_message_size(8 << 20))
}

/// A client error.
#[derive(Debug, thiserror::Error)]
pub enum ClientError {
    #[error("bad coordinator address {0:?}: {1}")]
    Address(String, String),
    #[error("cannot reach the coordinator at {0} within {1:?}: {2}")]
    Unreachable(String, Duration, String),
    #[error(transparent)]
    Status(#[from] Status),
    #[error("policy snapshot: {0}")]
    Snapshot(String),
    #[error(transparent)]
    Tls(#[from] TlsError),
}

/// An error with its sources ("transport error: … : invalid peer certificate: UnknownIssuer"):
/// tonic's transport error alone says only "transport error".
pub fn chain(e: &dyn std::error::Error) -> String {
    let mut s = e.to_string();
    let mut src = e.source();
    while let Some(x) = src {
        s.push_str(": ");
        s.push_str(&x.to_string());
        src = x.source();
    }
    s
}

/// Connect to `url`, retrying until `timeout`, over TLS when the environment asks for it.
pub async fn connect(url: &str, timeout: Duration) -> Result<CoordinatorClient, ClientError> {
    connect_with(url, timeout, TlsFiles::from_env()?.as_ref()).await
}

/// [`connect`] with the TLS settings given (`None`: plain text).
pub async fn connect_with(
    url: &str,
    timeout: Duration,
    tls: Option<&TlsFiles>,
) -> Result<CoordinatorClient, ClientError> {
    let ep = endpoint_for(url, tls)?;
    let deadline = Instant::now() + timeout;
    loop {
        match ep.connect().await {
            Ok(ch) => {
                return Ok(v1::coordinator_client::CoordinatorClient::with_interceptor(ch, Auth::from_env())
                    .max_decoding_message_size(8 << 20));
            }
            Err(e) if Instant::now() >= deadline => {
                return Err(ClientError::Unreachable(url.into(), timeout, chain(&e)));
            }
            Err(_) => tokio::time::sleep(Duration::from_millis(200)).await,
        }
    }
}

/// Snapshot pieces of this size go over the wire.
pub const CHUNK_BYTES: usize = 256 << 10;

/// Upload a snapshot as a client stream of chunks, as learner `worker_id`.
pub async fn publish_policy(
    client: &mut CoordinatorClient,
    worker_id: u64,
    version: u64,
    env_steps: u64,
    bytes: &[u8],
    ppo: Option<v1::PpoStats>,
) -> Result<u64, ClientError> {
    let total = bytes.len() as u64;
    let chunks: Vec<v1::PolicyChunk> = bytes
        .chunks(CHUNK_BYTES)
        .enumerate()
        .map(|(i, d)| v1::PolicyChunk {
            version,
            total_bytes: total,
            offset: (i * CHUNK_BYTES) as u64,
            data: d.to_vec(),
            env_steps,
            ppo: if i == 0 { ppo } else { None },
            worker_id,
        })
        .collect();
    let reply = client.publish_policy(tokio_stream::iter(chunks)).await?;
    Ok(reply.into_inner().version)
}

/// Download snapshot `version` (0 = latest): (version, bytes).
pub async fn fetch_policy(client: &mut CoordinatorClient, version: u64) -> Result<(u64, Vec<u8>), ClientError> {
    let mut stream = client.fetch_policy(v1::FetchPolicyRequest { version }).await?.into_inner();
    let mut bytes = Vec::new();
    let mut got_version = 0;
    let mut total = 0;
    while let Some(c) = stream.message().await? {
        if c.offset != bytes.len() as u64 {
            return Err(ClientError::Snapshot(format!("chunk offset {} where {} was expected", c.offset, bytes.len())));
        }
        got_version = c.version;
        total = c.total_bytes;
        bytes.extend_from_slice(&c.data);
    }
    if bytes.is_empty() || bytes.len() as u64 != total {
        return Err(ClientError::Snapshot(format!("received {} of {total} bytes", bytes.len())));
    }
    Ok((got_version, bytes))
}

/// Follow policy versions newer than `after`: every new version is fetched and handed to
/// `on_version(version, env_steps, bytes)`, which returns `false` to stop. Reconnects after a
/// lost stream; a version that cannot be fetched is logged and skipped, and one the callback
/// refuses (`Err`) is logged and fetched again with the next announcement.
pub async fn follow_policies<F, Fut>(mut client: CoordinatorClient, mut after: u64, mut on_version: F)
where
    F: FnMut(u64, u64, Vec<u8>) -> Fut,
    Fut: std::future::Future<Output = Result<bool, String>>,
{
    loop {
        let stream = client.watch_policy(v1::WatchPolicyRequest { after_version: after }).await;
        let Ok(stream) = stream else {
            tokio::time::sleep(Duration::from_secs(1)).await;
            continue;
        };
        let mut stream = stream.into_inner();
        while let Ok(Some(v)) = stream.message().await {
            if v.version <= after {
                continue;
            }
            match fetch_policy(&mut client, v.version).await {
                Ok((ver, bytes)) => match on_version(ver, v.env_steps, bytes).await {
                    Ok(true) => after = ver,
                    Ok(false) => return,
                    Err(e) => tracing::error!("policy version {ver} refused: {e}"),
                },
                Err(e) => tracing::warn!("fetching version {}: {e}", v.version),
            }
        }
        tokio::time::sleep(Duration::from_millis(200)).await;
    }
}

/// The server side of the bearer token: `Ok` when no token is configured or the request carries
/// `authorization: Bearer <token>`, `UNAUTHENTICATED` otherwise.
pub fn check_bearer<T>(token: Option<&str>, req: &Request<T>) -> Result<(), Status> {
    let Some(token) = token else { return Ok(()) };
    let got = req.metadata().get("authorization").and_then(|v| v.to_str().ok());
    match got.and_then(|v| v.strip_prefix("Bearer ")) {
        Some(t) if t == token => Ok(()),
        Some(_) => Err(Status::unauthenticated("authorization: wrong bearer token")),
        None => Err(Status::unauthenticated("authorization: this call needs `Bearer <token>`")),
    }
}
