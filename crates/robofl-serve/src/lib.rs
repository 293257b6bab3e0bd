//! `robofl serve`: an openpi-compatible policy server, so that an unmodified
//! `openpi-client` (`WebsocketClientPolicy`) drives a robofl checkpoint.
//!
//! - [`msgpack_numpy`]: numpy arrays in msgpack as openpi-client encodes them;
//! - [`policy`]: a checkpoint (base + adapter) under its I/O contract;
//! - [`server`]: the websocket protocol (metadata frame, observation → action chunk,
//!   openpi's error convention, `/healthz`).

pub mod msgpack_numpy;
pub mod policy;
pub mod server;

pub use policy::{ServedPolicy, POLICY_IO_FILE};
pub use server::{serve, ServerConfig};
