//! The round board: what the engine and the gRPC service share — the open round's
//! downloads, the uploads accepted so far, refusals and partial streams — and the
//! server's settings.

use std::collections::BTreeMap;
use std::path::PathBuf;
use std::sync::atomic::AtomicU64;
use std::sync::{Arc, Condvar, Mutex};
use std::time::Duration;

use robofl_federation::engine::{validate_upload, PeerFailure};
use robofl_federation::messages::{ClientId, Download, Upload};
use robofl_federation::rejection::UploadRejection;
use tokio::sync::Notify;
use tracing::{info, warn};

use crate::metrics::Metrics;
use crate::wire::{decode_upload, Assembler};

/// How the service learns which slot a peer holds.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Auth {
    /// The Common Name of the TLS client certificate (`robofl-client-<K>`).
    Certificate,
    /// The `x-robofl-client` header, trusted as is (plain text, `--insecure` only).
    InsecureHeader,
}

#[derive(Default)]
pub(super) struct Board {
    pub(super) round: usize,
    pub(super) finished: bool,
    pub(super) downloads: BTreeMap<ClientId, (Download, Arc<Vec<u8>>)>,
    pub(super) uploads: BTreeMap<ClientId, Upload>,
    /// Clients whose upload for `round` was accepted (kept after the round closes, so a
    /// late replay is still recognised as one).
    pub(super) accepted: std::collections::BTreeSet<ClientId>,
    pub(super) rejections: Vec<PeerFailure>,
    /// Upload objects in transit, kept across broken streams.
    pub(super) partials: BTreeMap<ClientId, Assembler>,
}

/// The server's settings.
pub struct ServerSettings {
    pub clients: usize,
    pub rounds: usize,
    pub method: String,
    /// How long a round waits for uploads before it goes on with those that arrived.
    pub deadline: Duration,
    /// Fewest uploads a round closes with: past the deadline with fewer, the round waits
    /// one more deadline for them, then closes (and the engine stops the run).
    pub min_participants: usize,
    pub auth: Auth,
    /// `<method>/state`: accepted uploads of the open round are persisted under it.
    pub state_dir: Option<PathBuf>,
}

/// What the service and the engine share.
pub struct Shared {
    board: Mutex<Board>,
    pub(super) upload_arrived: Condvar,
    pub(super) round_opened: Notify,
    pub settings: ServerSettings,
    pub metrics: Arc<Metrics>,
    pub(super) object_bytes_sent: AtomicU64,
    pub(super) object_bytes_received: AtomicU64,
}

impl Shared {
    pub fn new(settings: ServerSettings) -> Arc<Self> {
        Arc::new(Shared {
            board: Mutex::new(Board::default()),
            upload_arrived: Condvar::new(),
            round_opened: Notify::new(),
            settings,
            metrics: Metrics::new(),
            object_bytes_sent: AtomicU64::new(0),
            object_bytes_received: AtomicU64::new(0),
        })
    }

    pub(super) fn board(&self) -> std::sync::MutexGuard<'_, Board> {
        // A panic while holding the board leaves plain data behind; carry on with it.
        self.board.lock().unwrap_or_else(|e| e.into_inner())
    }

    /// The federation is over: waiting clients are told so.
    pub fn finish(&self) {
        self.board().finished = true;
        self.metrics.set_phase("finished");
        self.round_opened.notify_waiters();
    }

    pub(super) fn uploads_dir(&self, round: usize) -> Option<PathBuf> {
        self.settings.state_dir.as_ref().map(|d| d.join(format!("uploads_round_{round:03}")))
    }

    /// Uploads of `round` accepted before a restart, checked again against the downloads.
    pub(super) fn restore_uploads(&self, board: &mut Board) {
        let Some(dir) = self.uploads_dir(board.round) else { return };
        let Ok(entries) = std::fs::read_dir(&dir) else { return };
        for path in entries.flatten().map(|e| e.path()) {
            let restored = std::fs::read(&path)
                .map_err(|e| e.to_string())
                .and_then(|bytes| {
                    decode_upload(&bytes, &path.display().to_string()).map_err(|e| e.to_string())
                })
                .and_then(|u| match board.downloads.get(&u.client) {
                    Some((d, _)) => validate_upload(d, &u).map(|()| u).map_err(|e| e.to_string()),
                    None => {
                        Err(UploadRejection::NotIncluded { round: board.round, client: u.client }.to_string())
                    }
                });
            match restored {
                Ok(u) => {
                    info!(round = board.round, client = u.client, file = %path.display(), "accepted upload restored");
                    board.accepted.insert(u.client);
                    board.uploads.insert(u.client, u);
                }
                Err(reason) => {
                    warn!(round = board.round, file = %path.display(), %reason, "persisted upload ignored")
                }
            }
        }
    }
}
