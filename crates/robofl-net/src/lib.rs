//! A networked federation: `robofl server` runs the round engine with [`server::NetTransport`]
//! (the strategies do not know it is not the in-memory one), and each `robofl client`
//! pulls its rounds over gRPC ([`client::run_client`]). Protocol: `proto/robofl_federation.proto`.
//!
//! Done: register / await round / chunked download and upload with a SHA-256 per object,
//! resumable download offsets, per-upload validation before anything touches server state
//! (identity → slot, round, replay, tensor names, shapes, finiteness, size limit), a
//! per-round deadline with minimum participation, connection retry with backoff.
//!
//! Not done yet: TLS and per-client certificates (the transport is plain text and runs
//! only behind `--insecure`; the client identity is the `x-robofl-client` header), crash
//! recovery of the server mid-round, retry of a broken stream mid-round, metrics endpoint.

pub mod client;
pub mod server;
pub mod wire;

pub mod proto {
    tonic::include_proto!("robofl.v1");
}

/// The header naming the client in insecure mode.
pub const CLIENT_HEADER: &str = "x-robofl-client";
