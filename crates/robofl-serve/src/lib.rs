//! `robofl serve`: an openpi-compatible policy server, so that an unmodified
//! `openpi-client` (`WebsocketClientPolicy`) drives a robofl checkpoint.
//!
//! - [`msgpack_numpy`]: numpy arrays in msgpack as openpi-client encodes them;
//! - [`request`]: an observation read and checked against the policy's I/O contract;
//! - [`policy`]: a checkpoint (base + adapter) under its I/O contract, sampling a batch
//!   of requests at once;
//! - [`batching`]: concurrent requests gathered into one forward;
//! - [`server`]: the websocket protocol (metadata frame, observation → action chunk,
//!   openpi's error convention, `/healthz`).

pub mod batching;
pub mod msgpack_numpy;
pub mod policy;
pub mod request;
pub mod server;

pub use policy::{ServedPolicy, POLICY_IO_FILE};
pub use request::{RequestError, ViewHistory};
pub use server::{serve, ServerConfig};
