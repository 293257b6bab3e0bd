//! Why an upload is refused: one enum for the round engine and the network server alike.
//! Each variant's [`UploadRejection::label`] is the `reason` label the server counts it
//! under on `/metrics`.

use crate::messages::ClientId;

#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum UploadRejection {
    /// The peer could not be tied to a client slot.
    #[error("{0}")]
    Identity(String),
    /// A stream resumed at a byte the server does not hold.
    #[error("a stream resuming at byte {at}, but the server holds {held}")]
    Resume { at: u64, held: u64 },
    /// Chunks that do not assemble into one object.
    #[error("{0}")]
    Stream(String),
    /// The stream ended early; its bytes are kept for resuming.
    #[error("the stream ended after {received} of {total} bytes; resume from byte {received}")]
    Incomplete { received: u64, total: u64 },
    /// The assembled object's digest differs from the one announced.
    #[error("{0}")]
    Digest(String),
    /// The object is not an upload (not safetensors, or its metadata is missing).
    #[error("{0}")]
    Malformed(String),
    #[error("client {client} cannot upload for slot {claimed}")]
    Slot { client: ClientId, claimed: ClientId },
    #[error("a second upload for round {round}; the first one stands")]
    Replay { round: usize },
    #[error("round {round} is not open (round {open} is)")]
    RoundNotOpen { round: usize, open: usize },
    #[error("round {round} is closed")]
    RoundClosed { round: usize },
    #[error("round {round} does not include client {client}")]
    NotIncluded { round: usize, client: ClientId },
    #[error("{group} tensor '{key}' is missing")]
    MissingTensor { group: &'static str, key: String },
    #[error("{group} tensor '{key}' has shape {found:?}, expected {expected:?}")]
    Shape { group: &'static str, key: String, found: Vec<usize>, expected: Vec<usize> },
    #[error("{group} tensor '{key}' holds a non-finite value")]
    NonFinite { group: &'static str, key: String },
    #[error("{group} tensor '{key}' was not sent")]
    Unsent { group: &'static str, key: String },
}

impl UploadRejection {
    /// The `/metrics` label of this kind of refusal.
    pub fn label(&self) -> &'static str {
        use UploadRejection::*;
        match self {
            Identity(_) => "identity",
            Resume { .. } => "resume",
            Stream(_) => "stream",
            Incomplete { .. } => "incomplete",
            Digest(_) => "digest",
            Malformed(_) => "malformed",
            Slot { .. } => "slot",
            Replay { .. } => "replay",
            RoundNotOpen { .. } | RoundClosed { .. } | NotIncluded { .. } => "round",
            MissingTensor { .. } | Shape { .. } | NonFinite { .. } | Unsent { .. } => "validation",
        }
    }
}
