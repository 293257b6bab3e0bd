//! The server side of a networked federation.
//!
//! - [`board`]: the round board the engine and the service share, and the settings;
//! - [`transport`]: [`NetTransport`], the engine's transport;
//! - [`service`]: the gRPC service;
//! - [`counted`]: byte counting on accepted connections.
//!
//! Crash safety: an accepted upload is written to `<state>/uploads_round_XXX/client_K.safetensors`
//! (temporary file, then rename) before the client hears "accepted"; a restarted server
//! that reopens the round reads those files back, so nothing accepted is lost, and the
//! strategy's state is committed per round by the caller (`save_round_state`), which also
//! removes the uploads of committed rounds, so nothing is applied twice.

pub mod board;
pub mod counted;
pub mod service;
pub mod transport;

pub use board::{Auth, ServerSettings, Shared};
pub use counted::{counted_incoming, tls_incoming, CountedStream, HandshakeLimits};
pub use service::Service;
pub use transport::{NetTransport, WireRound};
