//! [`NetTransport`]: the round engine's transport over the network. The engine runs on a
//! blocking thread, publishes each round's downloads on the board and waits for the
//! service to collect the uploads, up to the deadline.

use std::sync::atomic::Ordering;
use std::sync::Arc;
use std::time::Instant;

use robofl_federation::engine::{PeerFailure, Transport};
use robofl_federation::messages::{Download, Upload};
use tracing::{info, warn};

use super::board::Shared;
use crate::metrics::DirectionLabel;
use crate::wire::encode_download;

/// What one round's exchange cost on the wire against its logical payload (the fp32
/// tensor values that had to move), from the round's opening to its close.
#[derive(Clone, Debug, Default, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct WireRound {
    pub round: usize,
    pub clients: usize,
    /// fp32 tensor bytes of every download and of every accepted upload.
    pub payload_bytes_down: u64,
    pub payload_bytes_up: u64,
    /// safetensors objects as sent and received (headers and metadata included; refused
    /// and repeated uploads too).
    pub object_bytes_down: u64,
    pub object_bytes_up: u64,
    /// Everything on the TCP connections: TLS, HTTP/2, protobuf, long polls, payload.
    pub wire_bytes_in: u64,
    pub wire_bytes_out: u64,
    /// Wire bytes over payload bytes, minus one, in percent.
    pub overhead_percent: f64,
}

#[derive(Clone, Copy, Default)]
struct WireCounters {
    object_down: u64,
    object_up: u64,
    wire_in: u64,
    wire_out: u64,
}

/// The engine's transport over the network.
pub struct NetTransport {
    pub shared: Arc<Shared>,
    /// When the last exchange closed (the rest of a round is the server's own work).
    pub exchange_closed: Option<Instant>,
    /// The last exchange's wire accounting.
    pub last_wire: Option<WireRound>,
}

impl NetTransport {
    pub fn new(shared: Arc<Shared>) -> Self {
        NetTransport { shared, exchange_closed: None, last_wire: None }
    }
}

impl Shared {
    fn wire_counters(&self) -> WireCounters {
        let wire =
            |d: &str| self.metrics.wire_bytes.get_or_create(&DirectionLabel { direction: d.into() }).get();
        WireCounters {
            object_down: self.object_bytes_sent.load(Ordering::Relaxed),
            object_up: self.object_bytes_received.load(Ordering::Relaxed),
            wire_in: wire("in"),
            wire_out: wire("out"),
        }
    }
}

impl Transport for NetTransport {
    fn exchange(&mut self, downloads: &[Download]) -> Vec<Result<Upload, PeerFailure>> {
        let shared = &self.shared;
        let before = shared.wire_counters();
        let mut board = shared.board();
        board.round = downloads.first().map_or(0, |d| d.round);
        board.uploads.clear();
        board.accepted.clear();
        board.rejections.clear();
        board.partials.clear();
        board.downloads =
            downloads.iter().map(|d| (d.client, (d.clone(), Arc::new(encode_download(d))))).collect();
        shared.restore_uploads(&mut board);
        shared.metrics.round.set(board.round as i64);
        shared.metrics.set_phase("collecting");
        info!(round = board.round, clients = downloads.len(), restored = board.uploads.len(), "round open");
        shared.round_opened.notify_waiters();
        let deadline = shared.settings.deadline;
        let mut until = Instant::now() + deadline;
        let mut extended = false;
        while board.uploads.len() < downloads.len() {
            let left = until.saturating_duration_since(Instant::now());
            if left.is_zero() {
                if board.uploads.len() >= shared.settings.min_participants || extended {
                    break;
                }
                warn!(
                    round = board.round,
                    uploads = board.uploads.len(),
                    needed = shared.settings.min_participants,
                    wait_s = deadline.as_secs(),
                    "too few uploads at the deadline; waiting one more deadline"
                );
                until = Instant::now() + deadline;
                extended = true;
                continue;
            }
            board = shared.upload_arrived.wait_timeout(board, left).unwrap_or_else(|e| e.into_inner()).0;
        }
        shared.metrics.set_phase("aggregating");
        self.exchange_closed = Some(Instant::now());
        let round = board.round;
        let rejections = std::mem::take(&mut board.rejections);
        let out: Vec<Result<Upload, PeerFailure>> = downloads
            .iter()
            .map(|d| {
                board.uploads.remove(&d.client).ok_or_else(|| {
                    // A refused upload is the reason a client has none accepted.
                    let refused = rejections.iter().rev().find(|r| r.client == d.client);
                    PeerFailure {
                        client: d.client,
                        reason: match refused {
                            Some(r) => format!("upload refused: {}", r.reason),
                            None => format!(
                                "no upload for round {round} before the deadline; its slot keeps its previous expert"
                            ),
                        },
                    }
                })
            })
            .collect();
        for r in out.iter().filter_map(|r| r.as_ref().err()) {
            warn!(round, client = r.client, reason = %r.reason, "no upload this round");
        }
        board.downloads.clear();
        board.partials.clear();
        drop(board);
        let after = shared.wire_counters();
        let payload = |p: usize| 4 * p as u64;
        let payload_bytes_down: u64 = downloads.iter().map(|d| payload(d.params())).sum();
        let payload_bytes_up: u64 = out.iter().flatten().map(|u| payload(u.params())).sum();
        let (wire_bytes_in, wire_bytes_out) =
            (after.wire_in - before.wire_in, after.wire_out - before.wire_out);
        let logical = (payload_bytes_down + payload_bytes_up).max(1) as f64;
        self.last_wire = Some(WireRound {
            round,
            clients: downloads.len(),
            payload_bytes_down,
            payload_bytes_up,
            object_bytes_down: after.object_down - before.object_down,
            object_bytes_up: after.object_up - before.object_up,
            wire_bytes_in,
            wire_bytes_out,
            overhead_percent: 100.0 * ((wire_bytes_in + wire_bytes_out) as f64 / logical - 1.0),
        });
        out
    }
}
