//! The coordinator's HTTP side (`coordinator.http_addr`, default a free loopback port, printed
//! at start): Prometheus `/metrics` in the OpenMetrics text format (`prometheus-client`), and
//! the live status page (`/`, see [`crate::status`]).
//!
//! - Run state, read from the coordinator's state at each scrape: policy version, env steps,
//!   km, episodes, env-steps/s, workers alive per role, Δξ (mean and std of the latest row), λ,
//!   |B|, p_B, G_φ updates.
//! - Worker restarts per role, counted by `coordinator up`'s supervisor.
//! - gRPC requests per method and status code, and their latency, from a tower layer on the
//!   gRPC server ([`RpcMetricsLayer`]). The latency is to the response's headers: the whole call
//!   for unary RPCs, the time to the stream's start for streaming ones. The status is the
//!   `grpc-status` of the response headers (where tonic puts an error), `Ok` without one. Only
//!   the served methods get their own label; any other path counts as `other`, so a caller
//!   cannot grow the label set.

use std::future::Future;
use std::pin::Pin;
use std::sync::atomic::AtomicU64;
use std::sync::{Arc, Mutex};
use std::task::{Context, Poll};
use std::time::Instant;

use prometheus_client::encoding::EncodeLabelSet;
use prometheus_client::metrics::counter::Counter;
use prometheus_client::metrics::family::Family;
use prometheus_client::metrics::gauge::Gauge;
use prometheus_client::metrics::histogram::{Histogram, exponential_buckets};
use prometheus_client::registry::Registry;

use crate::state::Core;

/// The Coordinator service's methods, the only gRPC paths with their own label.
const COORDINATOR_METHODS: &[&str] = &[
    "Join",
    "Heartbeat",
    "PublishPolicy",
    "FetchPolicy",
    "WatchPolicy",
    "SampleScenes",
    "ReportEpisodes",
    "GetStats",
    "WatchStats",
    "PushBuffer",
];

#[derive(Clone, Debug, Hash, PartialEq, Eq, EncodeLabelSet)]
struct RpcLabels {
    method: String,
    code: String,
}

#[derive(Clone, Debug, Hash, PartialEq, Eq, EncodeLabelSet)]
struct RoleLabels {
    role: String,
}

/// Every metric the coordinator exports, and the registry that encodes them.
#[derive(Debug)]
pub struct Metrics {
    registry: Registry,
    version: Gauge,
    env_steps: Gauge,
    km: Gauge<f64, AtomicU64>,
    episodes: Gauge,
    sps: Gauge<f64, AtomicU64>,
    workers: Family<RoleLabels, Gauge>,
    restarts: Family<RoleLabels, Counter>,
    delta_xi: Gauge<f64, AtomicU64>,
    delta_xi_std: Gauge<f64, AtomicU64>,
    lambda: Gauge<f64, AtomicU64>,
    buffer_size: Gauge,
    p_buffer: Gauge<f64, AtomicU64>,
    perturber_updates: Gauge,
    rpc_requests: Family<RpcLabels, Counter>,
    rpc_seconds: Family<RpcLabels, Histogram, fn() -> Histogram>,
}

fn rpc_histogram() -> Histogram {
    // 50 µs … ~1.6 s.
    Histogram::new(exponential_buckets(50e-6, 2.0, 16))
}

impl Default for Metrics {
    fn default() -> Self {
        Self::new()
    }
}

impl Metrics {
    pub fn new() -> Metrics {
        let mut registry = Registry::with_prefix("tpsp");
        let m = Metrics {
            version: Gauge::default(),
            env_steps: Gauge::default(),
            km: Gauge::default(),
            episodes: Gauge::default(),
            sps: Gauge::default(),
            workers: Family::default(),
            restarts: Family::default(),
            delta_xi: Gauge::default(),
            delta_xi_std: Gauge::default(),
            lambda: Gauge::default(),
            buffer_size: Gauge::default(),
            p_buffer: Gauge::default(),
            perturber_updates: Gauge::default(),
            rpc_requests: Family::default(),
            rpc_seconds: Family::new_with_constructor(rpc_histogram),
            registry: Registry::default(),
        };
        registry.register("policy_version", "Latest published policy version", m.version.clone());
        registry.register("env_steps", "Environment steps reported so far", m.env_steps.clone());
        registry.register("km", "Kilometres driven by the egos so far", m.km.clone());
        registry.register("episodes", "Episodes reported so far", m.episodes.clone());
        registry.register("env_steps_per_second", "Env steps per second of the latest metrics row", m.sps.clone());
        registry.register("workers", "Workers holding a live lease, by role", m.workers.clone());
        registry.register("worker_restarts", "Worker restarts by the supervisor, by role", m.restarts.clone());
        registry.register("delta_xi", "Mean threat difference of the latest row's paired reports", m.delta_xi.clone());
        registry.register("delta_xi_std", "Std of the threat difference, latest row", m.delta_xi_std.clone());
        registry.register("lambda", "Perturbation strength λ, latest row", m.lambda.clone());
        registry.register("buffer_size", "Scenes in buffer B", m.buffer_size.clone());
        registry.register("p_buffer", "Share of scenes drawn from B", m.p_buffer.clone());
        registry.register("perturber_updates", "G_φ updates so far", m.perturber_updates.clone());
        registry.register("grpc_requests", "gRPC requests by method and status code", m.rpc_requests.clone());
        registry.register(
            "grpc_request_duration_seconds",
            "gRPC latency to the response headers, by method and status code",
            m.rpc_seconds.clone(),
        );
        Metrics { registry, ..m }
    }

    /// Count one restart of a worker of `role` (`learner`, `actor`, `perturber`).
    pub fn restarted(&self, role: &str) {
        self.restarts.get_or_create(&RoleLabels { role: role.to_string() }).inc();
    }

    /// The restarts counted so far per role (learner, actor, perturber).
    pub fn restarts(&self) -> Vec<(String, u64)> {
        ["learner", "actor", "perturber"]
            .iter()
            .map(|r| (r.to_string(), self.restarts.get_or_create(&RoleLabels { role: r.to_string() }).get()))
            .collect()
    }

    fn observe_rpc(&self, path: &str, code: &str, seconds: f64) {
        let labels = RpcLabels { method: method_label(path), code: code.to_string() };
        self.rpc_requests.get_or_create(&labels).inc();
        self.rpc_seconds.get_or_create(&labels).observe(seconds);
    }

    /// Refresh the run-state gauges from `core` and encode everything.
    pub fn render(&self, core: &Core) -> String {
        let row = core.last_row();
        self.version.set(core.latest_version().min(i64::MAX as u64) as i64);
        self.env_steps.set(core.env_steps.min(i64::MAX as u64) as i64);
        self.km.set(core.km);
        self.episodes.set(core.episodes_total.min(i64::MAX as u64) as i64);
        self.sps.set(row.sps);
        for role in ["learner", "actor", "perturber"] {
            let n = core.members.values().filter(|m| role_name(m.role) == role).count();
            self.workers.get_or_create(&RoleLabels { role: role.into() }).set(n as i64);
        }
        if let Some(p) = row.perturber.as_ref().filter(|p| p.reports > 0) {
            self.delta_xi.set(p.delta_xi);
            self.delta_xi_std.set(p.delta_xi_std);
        }
        if let Some(p) = &row.perturber {
            self.lambda.set(p.lambda);
            self.perturber_updates.set(p.updates.min(i64::MAX as u64) as i64);
        }
        self.buffer_size.set(row.buffer_size.min(i64::MAX as u64) as i64);
        self.p_buffer.set(row.p_buffer);
        let mut out = String::new();
        // Writing to a String cannot fail.
        let _ = prometheus_client::encoding::text::encode(&mut out, &self.registry);
        out
    }
}

/// A role's label (`learner`, `actor`, `perturber`; `other` for an unspecified one).
pub(crate) fn role_name(r: tpsp_proto::v1::Role) -> &'static str {
    match r {
        tpsp_proto::v1::Role::Learner => "learner",
        tpsp_proto::v1::Role::Actor => "actor",
        tpsp_proto::v1::Role::Perturber => "perturber",
        _ => "other",
    }
}

/// The `method` label of a gRPC path: `Join` for `/tpsp.v1.Coordinator/Join`, `health` and
/// `reflection` for those services, `other` for anything else.
pub fn method_label(path: &str) -> String {
    if let Some(m) = path.strip_prefix("/tpsp.v1.Coordinator/")
        && COORDINATOR_METHODS.contains(&m)
    {
        return m.to_string();
    }
    if path.starts_with("/grpc.health.v1.Health/") {
        return "health".into();
    }
    if path.starts_with("/grpc.reflection.") {
        return "reflection".into();
    }
    "other".into()
}

/// A tower layer that counts and times every gRPC request into [`Metrics`].
#[derive(Clone, Debug)]
pub struct RpcMetricsLayer(pub Arc<Metrics>);

impl<S> tower::Layer<S> for RpcMetricsLayer {
    type Service = RpcMetricsService<S>;
    fn layer(&self, inner: S) -> Self::Service {
        RpcMetricsService { inner, metrics: self.0.clone() }
    }
}

/// The service of [`RpcMetricsLayer`].
#[derive(Clone, Debug)]
pub struct RpcMetricsService<S> {
    inner: S,
    metrics: Arc<Metrics>,
}

impl<S, B, RB> tower::Service<http::Request<B>> for RpcMetricsService<S>
where
    S: tower::Service<http::Request<B>, Response = http::Response<RB>>,
    S::Future: Send + 'static,
{
    type Response = S::Response;
    type Error = S::Error;
    type Future = Pin<Box<dyn Future<Output = Result<S::Response, S::Error>> + Send>>;

    fn poll_ready(&mut self, cx: &mut Context<'_>) -> Poll<Result<(), S::Error>> {
        self.inner.poll_ready(cx)
    }

    fn call(&mut self, req: http::Request<B>) -> Self::Future {
        let path = req.uri().path().to_string();
        let metrics = self.metrics.clone();
        let t0 = Instant::now();
        let fut = self.inner.call(req);
        Box::pin(async move {
            let res = fut.await;
            let code = match &res {
                Ok(r) => r
                    .headers()
                    .get("grpc-status")
                    .and_then(|v| v.to_str().ok())
                    .and_then(|v| v.parse::<i32>().ok())
                    .map_or_else(|| "Ok".to_string(), |c| format!("{:?}", tonic::Code::from(c))),
                Err(_) => "TransportError".to_string(),
            };
            metrics.observe_rpc(&path, &code, t0.elapsed().as_secs_f64());
            res
        })
    }
}

/// Serve `/metrics`, the status page (`/`, [`crate::status`]), its data (`/api/status`) and
/// B's scene renders (`/scene/{rank}.png`) on `listener` until `shutdown` resolves.
pub async fn serve(
    listener: tokio::net::TcpListener,
    metrics: Arc<Metrics>,
    core: Arc<Mutex<Core>>,
    shutdown: impl Future<Output = ()> + Send + 'static,
) -> std::io::Result<()> {
    use axum::extract::Path;
    use axum::response::IntoResponse;
    use axum::routing::get;
    use http::StatusCode;
    use http::header::{CACHE_CONTROL, CONTENT_TYPE};
    fn lock(core: &Mutex<Core>) -> std::sync::MutexGuard<'_, Core> {
        core.lock().unwrap_or_else(|p| p.into_inner())
    }
    let (m2, c2, c3) = (metrics.clone(), core.clone(), core.clone());
    let app = axum::Router::new()
        .route(
            "/metrics",
            get(move || {
                let (metrics, core) = (metrics.clone(), core.clone());
                async move {
                    let text = metrics.render(&lock(&core));
                    ([(CONTENT_TYPE, "application/openmetrics-text; version=1.0.0; charset=utf-8")], text)
                }
            }),
        )
        .route(
            "/api/status",
            get(move || {
                let (metrics, core) = (m2.clone(), c2.clone());
                async move {
                    let restarts = metrics.restarts();
                    let body = crate::status::status_json(&lock(&core), &restarts).to_string();
                    ([(CONTENT_TYPE, "application/json"), (CACHE_CONTROL, "no-store")], body)
                }
            }),
        )
        .route(
            "/scene/{file}",
            get(move |Path(file): Path<String>| {
                let core = c3.clone();
                async move {
                    let rank = file.strip_suffix(".png").and_then(|r| r.parse::<usize>().ok());
                    let Some(rank) = rank.filter(|&r| r < crate::status::TOP_ENTRIES) else {
                        let msg = format!("no such render: /scene/{file} (ranks 0..{})\n", crate::status::TOP_ENTRIES);
                        return (StatusCode::NOT_FOUND, msg).into_response();
                    };
                    let Some((entry, source)) = crate::status::entry_for_render(&lock(&core), rank) else {
                        return (StatusCode::NOT_FOUND, format!("B holds no entry of rank {rank}\n")).into_response();
                    };
                    // Loading and drawing the scene happens off the runtime and the core's lock.
                    let png = tokio::task::spawn_blocking(move || crate::status::render_entry(&entry, &source)).await;
                    match png {
                        Ok(Ok(bytes)) => {
                            ([(CONTENT_TYPE, "image/png"), (CACHE_CONTROL, "no-store")], bytes).into_response()
                        }
                        Ok(Err(e)) => {
                            (StatusCode::INTERNAL_SERVER_ERROR, format!("render failed: {e:#}\n")).into_response()
                        }
                        Err(e) => {
                            (StatusCode::INTERNAL_SERVER_ERROR, format!("render task failed: {e}\n")).into_response()
                        }
                    }
                }
            }),
        )
        .route("/", get(|| async { ([(CONTENT_TYPE, "text/html; charset=utf-8")], crate::status::PAGE) }));
    axum::serve(listener, app).with_graceful_shutdown(shutdown).await
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn method_labels_are_bounded() {
        assert_eq!(method_label("/tpsp.v1.Coordinator/Join"), "Join");
        assert_eq!(method_label("/tpsp.v1.Coordinator/PushBuffer"), "PushBuffer");
        assert_eq!(method_label("/tpsp.v1.Coordinator/NoSuchCall"), "other");
        assert_eq!(method_label("/tpsp.v1.Perturber/Perturb"), "other");
        assert_eq!(method_label("/grpc.health.v1.Health/Check"), "health");
        assert_eq!(method_label("/grpc.reflection.v1.ServerReflection/ServerReflectionInfo"), "reflection");
        assert_eq!(method_label(&"x".repeat(10_000)), "other");
    }

    #[test]
    fn rpc_counts_and_restarts_are_encoded() {
        let m = Metrics::new();
        m.observe_rpc("/tpsp.v1.Coordinator/Join", "Ok", 0.001);
        m.observe_rpc("/tpsp.v1.Coordinator/Join", "Ok", 0.002);
        m.observe_rpc("/tpsp.v1.Coordinator/Join", "InvalidArgument", 0.0001);
        m.restarted("actor");
        let mut out = String::new();
        prometheus_client::encoding::text::encode(&mut out, &m.registry).unwrap();
        assert!(out.contains("tpsp_grpc_requests_total{method=\"Join\",code=\"Ok\"} 2"), "{out}");
        assert!(out.contains("tpsp_grpc_requests_total{method=\"Join\",code=\"InvalidArgument\"} 1"), "{out}");
        assert!(out.contains("tpsp_grpc_request_duration_seconds_count{method=\"Join\",code=\"Ok\"} 2"), "{out}");
        assert!(out.contains("tpsp_worker_restarts_total{role=\"actor\"} 1"), "{out}");
        assert!(out.trim_end().ends_with("# EOF"), "{out}");
    }
}
