//! The server side: the gRPC service and the engine's [`NetTransport`]. The engine runs
//! on a blocking thread and publishes each round's downloads on a shared board; the
//! service hands them out, validates uploads and wakes the engine when the round is in.
//!
//! Crash safety: an accepted upload is written to `<state>/uploads_round_XXX/client_K.safetensors`
//! (temporary file, then rename) before the client hears "accepted"; a restarted server
//! that reopens the round reads those files back, so nothing accepted is lost, and the
//! strategy's state is committed per round by the caller (`save_round_state`), which also
//! removes the uploads of committed rounds, so nothing is applied twice.

use std::collections::BTreeMap;
use std::path::PathBuf;
use std::pin::Pin;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Condvar, Mutex};
use std::task::{Context, Poll};
use std::time::{Duration, Instant};

use robofl_federation::engine::{validate_upload, PeerFailure, Transport};
use robofl_federation::messages::{ClientId, Download, Upload};
use tokio::io::{AsyncRead, AsyncWrite, ReadBuf};
use tokio::sync::Notify;
use tokio_stream::Stream;
use tonic::transport::server::{Connected, TcpConnectInfo};
use tonic::{Request, Response, Status, Streaming};
use tracing::{error, info, warn};

use crate::metrics::{DirectionLabel, Metrics};
use crate::proto::federation_server::Federation;
use crate::proto::{
    AwaitRequest, Chunk, DownloadRequest, RegisterReply, RegisterRequest, RoundTicket, UploadReply,
    UploadStatusReply, UploadStatusRequest,
};
use crate::wire::{chunks, decode_upload, encode_download, Assembler};
use crate::CLIENT_HEADER;

/// How the service learns which slot a peer holds.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Auth {
    /// The Common Name of the TLS client certificate (`robofl-client-<K>`).
    Certificate,
    /// The `x-robofl-client` header, trusted as is (plain text, `--insecure` only).
    InsecureHeader,
}

#[derive(Default)]
struct Board {
    round: usize,
    finished: bool,
    downloads: BTreeMap<ClientId, (Download, Arc<Vec<u8>>)>,
    uploads: BTreeMap<ClientId, Upload>,
    /// Clients whose upload for `round` was accepted (kept after the round closes, so a
    /// late replay is still recognised as one).
    accepted: std::collections::BTreeSet<ClientId>,
    rejections: Vec<PeerFailure>,
    /// Upload objects in transit, kept across broken streams.
    partials: BTreeMap<ClientId, Assembler>,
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
    upload_arrived: Condvar,
    round_opened: Notify,
    pub settings: ServerSettings,
    pub metrics: Arc<Metrics>,
    object_bytes_sent: AtomicU64,
    object_bytes_received: AtomicU64,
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

    fn board(&self) -> std::sync::MutexGuard<'_, Board> {
        // A panic while holding the board leaves plain data behind; carry on with it.
        self.board.lock().unwrap_or_else(|e| e.into_inner())
    }

    /// The federation is over: waiting clients are told so.
    pub fn finish(&self) {
        self.board().finished = true;
        self.metrics.set_phase("finished");
        self.round_opened.notify_waiters();
    }

    fn uploads_dir(&self, round: usize) -> Option<PathBuf> {
        self.settings.state_dir.as_ref().map(|d| d.join(format!("uploads_round_{round:03}")))
    }

    /// Uploads of `round` accepted before a restart, checked again against the downloads.
    fn restore_uploads(&self, board: &mut Board) {
        let Some(dir) = self.uploads_dir(board.round) else { return };
        let Ok(entries) = std::fs::read_dir(&dir) else { return };
        for path in entries.flatten().map(|e| e.path()) {
            let restored = std::fs::read(&path)
                .map_err(|e| e.to_string())
                .and_then(|bytes| decode_upload(&bytes, &path.display().to_string()))
                .and_then(|u| match board.downloads.get(&u.client) {
                    Some((d, _)) => validate_upload(d, &u).map(|()| u),
                    None => Err(format!("client {} is not in this round", u.client)),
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

pub struct Service(pub Arc<Shared>);

impl Service {
    fn identity<T>(&self, request: &Request<T>) -> Result<ClientId, Status> {
        let clients = self.0.settings.clients;
        let id = match self.0.settings.auth {
            Auth::Certificate => {
                let certs = request
                    .peer_certs()
                    .ok_or_else(|| Status::unauthenticated("no client certificate was presented"))?;
                certs.first().and_then(|c| crate::tls::slot_of_certificate(c)).ok_or_else(|| {
                    Status::unauthenticated(
                        "the client certificate names no slot (Common Name robofl-client-<K>)",
                    )
                })?
            }
            Auth::InsecureHeader => request
                .metadata()
                .get(CLIENT_HEADER)
                .ok_or_else(|| Status::unauthenticated(format!("no '{CLIENT_HEADER}' header")))?
                .to_str()
                .ok()
                .and_then(|s| s.parse().ok())
                .ok_or_else(|| {
                    Status::unauthenticated(format!("'{CLIENT_HEADER}' is not a client number"))
                })?,
        };
        if id >= clients {
            self.0.metrics.reject("identity");
            return Err(Status::permission_denied(format!(
                "client {id} has no slot (the federation has {clients})"
            )));
        }
        Ok(id)
    }

    /// One refused upload: logged, counted by `kind`, answered with the reason.
    fn refuse(&self, id: ClientId, kind: &str, reason: String) -> Result<Response<UploadReply>, Status> {
        warn!(client = id, kind, %reason, "upload refused");
        self.0.metrics.reject(kind);
        Ok(Response::new(UploadReply { accepted: false, reason, received: 0 }))
    }

    /// Whether `round` is open and waits for client `id`'s upload; why not otherwise.
    fn open_for(board: &Board, id: ClientId, round: usize) -> Result<(), String> {
        if round != board.round {
            Err(format!("round {round} is not open (round {} is)", board.round))
        } else if board.downloads.is_empty() {
            Err(format!("round {round} is closed"))
        } else if !board.downloads.contains_key(&id) {
            Err(format!("round {round} does not include client {id}"))
        } else {
            Ok(())
        }
    }

    /// The upload's size limit: it holds the tensors it was sent (plus its metadata).
    fn upload_limit(board: &Board, id: ClientId) -> usize {
        board.downloads.get(&id).map_or(1 << 20, |(_, b)| 2 * b.len() + (1 << 20))
    }
}

type ChunkStream = Pin<Box<dyn Stream<Item = Result<Chunk, Status>> + Send>>;

#[tonic::async_trait]
impl Federation for Service {
    async fn register(&self, request: Request<RegisterRequest>) -> Result<Response<RegisterReply>, Status> {
        let id = self.identity(&request)?;
        info!(client = id, "registered");
        let s = &self.0.settings;
        Ok(Response::new(RegisterReply {
            slot: id as u32,
            clients: s.clients as u32,
            rounds: s.rounds as u32,
            method: s.method.clone(),
        }))
    }

    async fn await_round(&self, request: Request<AwaitRequest>) -> Result<Response<RoundTicket>, Status> {
        let id = self.identity(&request)?;
        let after = request.get_ref().after_round as usize;
        let until = tokio::time::Instant::now() + Duration::from_secs(20);
        loop {
            let opened = self.0.round_opened.notified();
            {
                let board = self.0.board();
                if board.finished {
                    return Ok(Response::new(RoundTicket {
                        round: board.round as u32,
                        finished: true,
                        ..Default::default()
                    }));
                }
                if board.round > after && board.downloads.contains_key(&id) {
                    return Ok(Response::new(RoundTicket {
                        round: board.round as u32,
                        uploaded: board.accepted.contains(&id),
                        ..Default::default()
                    }));
                }
            }
            if tokio::time::timeout_at(until, opened).await.is_err() {
                return Ok(Response::new(RoundTicket { waiting: true, ..Default::default() }));
            }
        }
    }

    type DownloadStream = ChunkStream;

    async fn download(&self, request: Request<DownloadRequest>) -> Result<Response<ChunkStream>, Status> {
        let id = self.identity(&request)?;
        let DownloadRequest { round, offset } = *request.get_ref();
        let bytes =
            {
                let board = self.0.board();
                if board.round != round as usize {
                    return Err(Status::failed_precondition(format!(
                        "round {round} is not open (round {} is)",
                        board.round
                    )));
                }
                board.downloads.get(&id).map(|(_, b)| b.clone()).ok_or_else(|| {
                    Status::not_found(format!("no download for client {id} in round {round}"))
                })?
            };
        let sent = bytes.len().saturating_sub(offset as usize) as u64;
        self.0.metrics.bytes_sent.get_or_create(&Metrics::client(id)).inc_by(sent);
        self.0.object_bytes_sent.fetch_add(sent, Ordering::Relaxed);
        if offset > 0 {
            info!(round, client = id, offset, "download resumed");
        }
        let items: Vec<Result<Chunk, Status>> =
            chunks(round as usize, &bytes, offset as usize).into_iter().map(Ok).collect();
        Ok(Response::new(Box::pin(tokio_stream::iter(items))))
    }

    async fn upload_status(
        &self,
        request: Request<UploadStatusRequest>,
    ) -> Result<Response<UploadStatusReply>, Status> {
        let id = self.identity(&request)?;
        let UploadStatusRequest { round, total, sha256 } = request.into_inner();
        let mut board = self.0.board();
        if board.round == round as usize && board.accepted.contains(&id) {
            return Ok(Response::new(UploadStatusReply { offset: 0, accepted: true }));
        }
        if let Err(reason) = Self::open_for(&board, id, round as usize) {
            return Err(Status::failed_precondition(reason));
        }
        let limit = Self::upload_limit(&board, id);
        let offset = match board.partials.get(&id) {
            Some(a) if a.is_collecting(round, total, &sha256) => a.received() as u64,
            _ => {
                board.partials.insert(id, Assembler::announced(limit, round, total, sha256));
                0
            }
        };
        Ok(Response::new(UploadStatusReply { offset, accepted: false }))
    }

    async fn upload(&self, request: Request<Streaming<Chunk>>) -> Result<Response<UploadReply>, Status> {
        let id = self.identity(&request)?;
        let mut stream = request.into_inner();
        let mut assembler: Option<Assembler> = None;
        let mut streamed = 0u64;
        loop {
            let chunk = match stream.message().await {
                Ok(Some(chunk)) => chunk,
                Ok(None) => break,
                Err(status) => {
                    // The peer went away mid-stream: keep what arrived for its resume.
                    if let Some(a) = assembler {
                        warn!(
                            client = id,
                            received = a.received(),
                            error = status.message(),
                            "upload stream broken; bytes kept for resuming"
                        );
                        self.0.board().partials.insert(id, a);
                    }
                    return Err(status);
                }
            };
            streamed += chunk.data.len() as u64;
            let a = match &mut assembler {
                Some(a) => a,
                None => {
                    // The first chunk says where this stream starts: from the beginning, or
                    // where an earlier stream of the same object stopped.
                    let mut board = self.0.board();
                    let limit = Self::upload_limit(&board, id);
                    let held = board.partials.remove(&id);
                    let start = match held {
                        Some(a) if a.received() as u64 == chunk.offset && a.round() == Some(chunk.round) => {
                            if chunk.offset > 0 {
                                info!(
                                    round = chunk.round,
                                    client = id,
                                    offset = chunk.offset,
                                    "upload resumed"
                                );
                            }
                            a
                        }
                        _ if chunk.offset == 0 => Assembler::new(limit),
                        other => {
                            let held = other.map_or(0, |a| a.received());
                            drop(board);
                            return self.refuse(
                                id,
                                "resume",
                                format!(
                                    "a stream resuming at byte {}, but the server holds {held}",
                                    chunk.offset
                                ),
                            );
                        }
                    };
                    assembler.insert(start)
                }
            };
            if let Err(reason) = a.push(chunk) {
                return self.refuse(id, "stream", reason);
            }
        }
        self.0.metrics.bytes_received.get_or_create(&Metrics::client(id)).inc_by(streamed);
        self.0.object_bytes_received.fetch_add(streamed, Ordering::Relaxed);
        let Some(assembler) = assembler else {
            return self.refuse(id, "stream", "the upload stream carried no chunks".into());
        };
        if !assembler.is_complete() {
            let received = assembler.received() as u64;
            let total = assembler.total().unwrap_or(0);
            warn!(client = id, received, total, "upload incomplete; bytes kept for resuming");
            self.0.metrics.reject("incomplete");
            self.0.board().partials.insert(id, assembler);
            return Ok(Response::new(UploadReply {
                accepted: false,
                reason: format!(
                    "the stream ended after {received} of {total} bytes; resume from byte {received}"
                ),
                received,
            }));
        }
        let bytes = match assembler.finish() {
            Ok(b) => b,
            Err(reason) => return self.refuse(id, "digest", reason),
        };
        let upload = match decode_upload(&bytes, &format!("upload from client {id}")) {
            Ok(u) => u,
            Err(reason) => return self.refuse(id, "malformed", reason),
        };
        let mut board = self.0.board();
        let verdict = if upload.client != id {
            Err(("slot", format!("client {id} cannot upload for slot {}", upload.client)))
        } else if upload.round == board.round && board.accepted.contains(&id) {
            Err(("replay", format!("a second upload for round {}; the first one stands", board.round)))
        } else if let Err(reason) = Self::open_for(&board, id, upload.round) {
            Err(("round", reason))
        } else {
            validate_upload(&board.downloads[&id].0, &upload).map_err(|r| ("validation", r))
        };
        if let Err((kind, reason)) = verdict {
            board.rejections.push(PeerFailure { client: id, reason: reason.clone() });
            drop(board);
            return self.refuse(id, kind, reason);
        }
        // Persist before acknowledging: an upload the client heard "accepted" for survives
        // a crash of this process.
        if let Some(dir) = self.0.uploads_dir(board.round) {
            let file = dir.join(format!("client_{id}.safetensors"));
            let written = std::fs::create_dir_all(&dir)
                .and_then(|()| robofl_adapters::tensor_store::write_atomically(&file, &bytes));
            if let Err(e) = written {
                error!(client = id, file = %file.display(), error = %e, "cannot persist an upload");
                return Err(Status::unavailable(format!("the server cannot persist uploads: {e}")));
            }
        }
        info!(round = board.round, client = id, bytes = bytes.len(), "upload accepted");
        self.0.metrics.uploads_accepted.get_or_create(&Metrics::client(id)).inc();
        board.accepted.insert(id);
        board.uploads.insert(id, upload);
        self.0.upload_arrived.notify_all();
        Ok(Response::new(UploadReply { accepted: true, reason: String::new(), received: bytes.len() as u64 }))
    }
}

/// A TCP connection whose bytes in and out are counted in the server's metrics (what a
/// round really costs on the wire: TLS, HTTP/2, protobuf and payload).
pub struct CountedStream {
    inner: tokio::net::TcpStream,
    metrics: Arc<Metrics>,
}

impl CountedStream {
    pub fn new(inner: tokio::net::TcpStream, metrics: Arc<Metrics>) -> Self {
        CountedStream { inner, metrics }
    }

    fn count(&self, direction: &str, n: usize) {
        self.metrics
            .wire_bytes
            .get_or_create(&DirectionLabel { direction: direction.into() })
            .inc_by(n as u64);
    }
}

impl Connected for CountedStream {
    type ConnectInfo = TcpConnectInfo;
    fn connect_info(&self) -> TcpConnectInfo {
        self.inner.connect_info()
    }
}

impl AsyncRead for CountedStream {
    fn poll_read(
        mut self: Pin<&mut Self>,
        cx: &mut Context<'_>,
        buf: &mut ReadBuf<'_>,
    ) -> Poll<std::io::Result<()>> {
        let before = buf.filled().len();
        let poll = Pin::new(&mut self.inner).poll_read(cx, buf);
        let n = buf.filled().len() - before;
        if n > 0 {
            self.count("in", n);
        }
        poll
    }
}

impl AsyncWrite for CountedStream {
    fn poll_write(
        mut self: Pin<&mut Self>,
        cx: &mut Context<'_>,
        data: &[u8],
    ) -> Poll<std::io::Result<usize>> {
        let poll = Pin::new(&mut self.inner).poll_write(cx, data);
        if let Poll::Ready(Ok(n)) = &poll {
            self.count("out", *n);
        }
        poll
    }

    fn poll_flush(mut self: Pin<&mut Self>, cx: &mut Context<'_>) -> Poll<std::io::Result<()>> {
        Pin::new(&mut self.inner).poll_flush(cx)
    }

    fn poll_shutdown(mut self: Pin<&mut Self>, cx: &mut Context<'_>) -> Poll<std::io::Result<()>> {
        Pin::new(&mut self.inner).poll_shutdown(cx)
    }
}

/// The connections accepted on `listener`, counted.
pub fn counted_incoming(
    listener: tokio::net::TcpListener,
    metrics: Arc<Metrics>,
) -> impl Stream<Item = std::io::Result<CountedStream>> {
    use tokio_stream::StreamExt;
    tokio_stream::wrappers::TcpListenerStream::new(listener)
        .map(move |s| s.map(|s| CountedStream::new(s, metrics.clone())))
}
