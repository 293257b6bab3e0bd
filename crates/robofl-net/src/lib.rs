//! A networked federation: `robofl server` runs the round engine with [`server::NetTransport`]
//! (the strategies do not know it is not the in-memory one), and each `robofl client`
//! pulls its rounds over gRPC ([`client::run_client`]). Protocol: `proto/robofl_federation.proto`.
//!
//! - Transport: mutual TLS (rustls); a client's slot is the Common Name of its certificate
//!   ([`tls`], `robofl certs`). Plain text only behind `--insecure`.
//! - Objects: one safetensors object per download/upload in chunks of a few MiB with a
//!   SHA-256 per object ([`wire`]); broken streams resume from the bytes held.
//! - Every upload is validated before it touches server state (identity → slot, round,
//!   replay, tensor names, shapes, finiteness, size limit); accepted uploads are
//!   persisted before they are acknowledged ([`server`]).
//! - Clients commit their progress and retry with backoff ([`client`]).
//! - Prometheus metrics ([`metrics`]).

pub mod client;
pub mod client_store;
pub mod metrics;
mod retry;
pub mod server;
pub mod tls;
pub mod wire;

pub mod proto {
    tonic::include_proto!("robofl.v1");
}

/// The header naming the client in insecure mode.
pub const CLIENT_HEADER: &str = "x-robofl-client";
