//! The server's Prometheus metrics (`robofl server --metrics ADDR`, `GET /metrics`, text
//! format): round, phase, bytes per client, wire bytes, rejections by reason, step times.

use std::sync::atomic::AtomicU64;
use std::sync::Arc;

use prometheus_client::encoding::EncodeLabelSet;
use prometheus_client::metrics::counter::Counter;
use prometheus_client::metrics::family::Family;
use prometheus_client::metrics::gauge::Gauge;
use prometheus_client::metrics::histogram::{exponential_buckets, Histogram};
use prometheus_client::registry::Registry;

#[derive(Clone, Debug, Hash, PartialEq, Eq, EncodeLabelSet)]
pub struct ClientLabel {
    pub client: String,
}

#[derive(Clone, Debug, Hash, PartialEq, Eq, EncodeLabelSet)]
pub struct PhaseLabel {
    pub phase: String,
}

#[derive(Clone, Debug, Hash, PartialEq, Eq, EncodeLabelSet)]
pub struct ReasonLabel {
    pub reason: String,
}

#[derive(Clone, Debug, Hash, PartialEq, Eq, EncodeLabelSet)]
pub struct DirectionLabel {
    pub direction: String,
}

/// Where the server is in a round.
pub const PHASES: [&str; 4] = ["starting", "collecting", "aggregating", "finished"];

pub struct Metrics {
    registry: Registry,
    pub round: Gauge,
    phase: Family<PhaseLabel, Gauge>,
    /// Object bytes (chunk payloads) per client.
    pub bytes_sent: Family<ClientLabel, Counter>,
    pub bytes_received: Family<ClientLabel, Counter>,
    /// Everything on the TCP connections (TLS, HTTP/2, protobuf and payload).
    pub wire_bytes: Family<DirectionLabel, Counter>,
    pub uploads_accepted: Family<ClientLabel, Counter>,
    pub rejections: Family<ReasonLabel, Counter>,
    /// Connections dropped before they became a TLS session, by reason (`timeout`,
    /// `refused`, `capacity`).
    pub handshake_failures: Family<ReasonLabel, Counter>,
    pub round_seconds: Histogram,
    pub aggregate_seconds: Gauge<f64, AtomicU64>,
    pub server_step_seconds: Gauge<f64, AtomicU64>,
    pub client_train_seconds: Family<ClientLabel, Gauge<f64, AtomicU64>>,
}

impl Metrics {
    pub fn new() -> Arc<Self> {
        let mut registry = Registry::with_prefix("robofl");
        let m = Metrics {
            round: Gauge::default(),
            phase: Family::default(),
            bytes_sent: Family::default(),
            bytes_received: Family::default(),
            wire_bytes: Family::default(),
            uploads_accepted: Family::default(),
            rejections: Family::default(),
            handshake_failures: Family::default(),
            round_seconds: Histogram::new(exponential_buckets(0.05, 2.0, 16)),
            aggregate_seconds: Gauge::default(),
            server_step_seconds: Gauge::default(),
            client_train_seconds: Family::default(),
            registry: Registry::default(),
        };
        registry.register("round", "The round the server is in (0 before the first)", m.round.clone());
        registry.register("phase", "1 for the phase the server is in", m.phase.clone());
        registry.register("object_bytes_sent", "Download object bytes sent per client", m.bytes_sent.clone());
        registry.register(
            "object_bytes_received",
            "Upload object bytes received per client",
            m.bytes_received.clone(),
        );
        registry.register("wire_bytes", "Bytes on the server's TCP connections", m.wire_bytes.clone());
        registry.register("uploads_accepted", "Uploads accepted per client", m.uploads_accepted.clone());
        registry.register("upload_rejections", "Uploads refused, by reason", m.rejections.clone());
        registry.register(
            "tls_handshake_failures",
            "Connections dropped before a TLS session, by reason",
            m.handshake_failures.clone(),
        );
        registry.register("round_seconds", "Wall time per round", m.round_seconds.clone());
        registry.register(
            "aggregate_seconds",
            "Server-side aggregation and refinement time of the last round",
            m.aggregate_seconds.clone(),
        );
        registry.register(
            "server_step_seconds",
            "Mean time of one server refinement step in the last round",
            m.server_step_seconds.clone(),
        );
        registry.register(
            "client_train_seconds",
            "Local training time each client reported for its last round",
            m.client_train_seconds.clone(),
        );
        let m = Metrics { registry, ..m };
        m.set_phase("starting");
        Arc::new(m)
    }

    pub fn set_phase(&self, phase: &str) {
        for p in PHASES {
            self.phase.get_or_create(&PhaseLabel { phase: p.into() }).set(i64::from(p == phase));
        }
    }

    pub fn client(id: usize) -> ClientLabel {
        ClientLabel { client: id.to_string() }
    }

    pub fn handshake_failed(&self, reason: &str) {
        self.handshake_failures.get_or_create(&ReasonLabel { reason: reason.into() }).inc();
    }

    pub fn reject(&self, reason: &str) {
        self.rejections.get_or_create(&ReasonLabel { reason: reason.into() }).inc();
    }

    /// The registry in Prometheus' text exposition format.
    pub fn render(&self) -> String {
        let mut out = String::new();
        prometheus_client::encoding::text::encode(&mut out, &self.registry).expect("writing to a String");
        out
    }
}

/// Serve `GET /metrics` on `listener` until the process ends.
pub async fn serve_metrics(listener: tokio::net::TcpListener, metrics: Arc<Metrics>) -> std::io::Result<()> {
    use axum::routing::get;
    let app = axum::Router::new().route(
        "/metrics",
        get(move || {
            let metrics = metrics.clone();
            async move {
                (
                    [("content-type", "application/openmetrics-text; version=1.0.0; charset=utf-8")],
                    metrics.render(),
                )
            }
        }),
    );
    axum::serve(listener, app).await
}
