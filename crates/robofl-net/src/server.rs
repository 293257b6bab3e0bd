//! The server side: the gRPC service and the engine's [`NetTransport`]. The engine runs
//! on a blocking thread and publishes each round's downloads on a shared board; the
//! service hands them out, validates uploads and wakes the engine when the round is in.

use std::collections::BTreeMap;
use std::pin::Pin;
use std::sync::{Arc, Condvar, Mutex};
use std::time::{Duration, Instant};

use robofl_federation::engine::{validate_upload, PeerFailure, Transport};
use robofl_federation::messages::{ClientId, Download, Upload};
use tokio::sync::Notify;
use tokio_stream::Stream;
use tonic::{Request, Response, Status, Streaming};

use crate::proto::federation_server::Federation;
use crate::proto::{
    AwaitRequest, Chunk, DownloadRequest, RegisterReply, RegisterRequest, RoundTicket, UploadReply,
};
use crate::wire::{chunks, decode_upload, encode_download, Assembler};
use crate::CLIENT_HEADER;

#[derive(Default)]
struct Board {
    round: usize,
    finished: bool,
    downloads: BTreeMap<ClientId, (Download, Arc<Vec<u8>>)>,
    uploads: BTreeMap<ClientId, Upload>,
    rejections: Vec<PeerFailure>,
}

/// What the service and the engine share.
pub struct Shared {
    board: Mutex<Board>,
    upload_arrived: Condvar,
    round_opened: Notify,
    pub clients: usize,
    pub rounds: usize,
    pub method: String,
    /// How long a round waits for uploads before it goes on with those that arrived.
    pub deadline: Duration,
    /// Log lines (round, peer, event).
    pub log: Box<dyn Fn(&str) + Send + Sync>,
}

impl Shared {
    pub fn new(
        clients: usize,
        rounds: usize,
        method: &str,
        deadline: Duration,
        log: impl Fn(&str) + Send + Sync + 'static,
    ) -> Arc<Self> {
        Arc::new(Shared {
            board: Mutex::new(Board::default()),
            upload_arrived: Condvar::new(),
            round_opened: Notify::new(),
            clients,
            rounds,
            method: method.to_string(),
            deadline,
            log: Box::new(log),
        })
    }

    /// The federation is over: waiting clients are told so.
    pub fn finish(&self) {
        self.board.lock().expect("board").finished = true;
        self.round_opened.notify_waiters();
    }
}

/// The engine's transport over the network.
pub struct NetTransport(pub Arc<Shared>);

impl Transport for NetTransport {
    fn exchange(&mut self, downloads: &[Download]) -> Vec<Result<Upload, PeerFailure>> {
        let shared = &self.0;
        let mut board = shared.board.lock().expect("board");
        board.round = downloads.first().map_or(0, |d| d.round);
        board.uploads.clear();
        board.rejections.clear();
        board.downloads =
            downloads.iter().map(|d| (d.client, (d.clone(), Arc::new(encode_download(d))))).collect();
        (shared.log)(&format!("round {}: open for {} clients", board.round, downloads.len()));
        shared.round_opened.notify_waiters();
        let until = Instant::now() + shared.deadline;
        while board.uploads.len() < downloads.len() {
            let left = until.saturating_duration_since(Instant::now());
            if left.is_zero() {
                break;
            }
            board = shared.upload_arrived.wait_timeout(board, left).expect("board").0;
        }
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
                            None => format!("no upload for round {round} before the deadline"),
                        },
                    }
                })
            })
            .collect();
        for r in out.iter().filter_map(|r| r.as_ref().err()) {
            (shared.log)(&format!("round {round}: client {}: {}", r.client, r.reason));
        }
        board.downloads.clear();
        out
    }
}

pub struct Service(pub Arc<Shared>);

fn identity<T>(request: &Request<T>, clients: usize) -> Result<ClientId, Status> {
    let value = request
        .metadata()
        .get(CLIENT_HEADER)
        .ok_or_else(|| Status::unauthenticated(format!("no '{CLIENT_HEADER}' header")))?;
    let id: ClientId = value
        .to_str()
        .ok()
        .and_then(|s| s.parse().ok())
        .ok_or_else(|| Status::unauthenticated(format!("'{CLIENT_HEADER}' is not a client number")))?;
    if id >= clients {
        return Err(Status::permission_denied(format!(
            "client {id} has no slot (the federation has {clients})"
        )));
    }
    Ok(id)
}

type ChunkStream = Pin<Box<dyn Stream<Item = Result<Chunk, Status>> + Send>>;

#[tonic::async_trait]
impl Federation for Service {
    async fn register(&self, request: Request<RegisterRequest>) -> Result<Response<RegisterReply>, Status> {
        let id = identity(&request, self.0.clients)?;
        (self.0.log)(&format!("client {id}: registered"));
        Ok(Response::new(RegisterReply {
            slot: id as u32,
            clients: self.0.clients as u32,
            rounds: self.0.rounds as u32,
            method: self.0.method.clone(),
        }))
    }

    async fn await_round(&self, request: Request<AwaitRequest>) -> Result<Response<RoundTicket>, Status> {
        let id = identity(&request, self.0.clients)?;
        let after = request.get_ref().after_round as usize;
        let until = tokio::time::Instant::now() + Duration::from_secs(20);
        loop {
            let opened = self.0.round_opened.notified();
            {
                let board = self.0.board.lock().expect("board");
                if board.finished {
                    return Ok(Response::new(RoundTicket {
                        round: board.round as u32,
                        finished: true,
                        waiting: false,
                    }));
                }
                if board.round > after
                    && board.downloads.contains_key(&id)
                    && !board.uploads.contains_key(&id)
                {
                    return Ok(Response::new(RoundTicket {
                        round: board.round as u32,
                        finished: false,
                        waiting: false,
                    }));
                }
            }
            if tokio::time::timeout_at(until, opened).await.is_err() {
                return Ok(Response::new(RoundTicket { round: 0, finished: false, waiting: true }));
            }
        }
    }

    type DownloadStream = ChunkStream;

    async fn download(&self, request: Request<DownloadRequest>) -> Result<Response<ChunkStream>, Status> {
        let id = identity(&request, self.0.clients)?;
        let DownloadRequest { round, offset } = *request.get_ref();
        let bytes =
            {
                let board = self.0.board.lock().expect("board");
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
        let items: Vec<Result<Chunk, Status>> =
            chunks(round as usize, &bytes, offset as usize).into_iter().map(Ok).collect();
        Ok(Response::new(Box::pin(tokio_stream::iter(items))))
    }

    async fn upload(&self, request: Request<Streaming<Chunk>>) -> Result<Response<UploadReply>, Status> {
        let id = identity(&request, self.0.clients)?;
        let limit = {
            let board = self.0.board.lock().expect("board");
            // An upload holds the tensors it was sent, so its size is bounded by the download's.
            board.downloads.get(&id).map_or(1 << 20, |(_, b)| 2 * b.len() + (1 << 20))
        };
        let mut stream = request.into_inner();
        let mut assembler = Assembler::new(limit);
        let refuse = |reason: String| {
            (self.0.log)(&format!("client {id}: upload refused: {reason}"));
            Ok(Response::new(UploadReply { accepted: false, reason }))
        };
        while let Some(chunk) = stream.message().await? {
            if let Err(reason) = assembler.push(chunk) {
                return refuse(reason);
            }
        }
        let bytes = match assembler.finish() {
            Ok(b) => b,
            Err(reason) => return refuse(reason),
        };
        let upload = match decode_upload(&bytes, &format!("upload from client {id}")) {
            Ok(u) => u,
            Err(reason) => return refuse(reason),
        };
        let mut board = self.0.board.lock().expect("board");
        let verdict = if upload.client != id {
            Err(format!("client {id} cannot upload for slot {}", upload.client))
        } else if upload.round != board.round || !board.downloads.contains_key(&id) {
            Err(format!("round {} is not open for client {id} (round {} is)", upload.round, board.round))
        } else if board.uploads.contains_key(&id) {
            Err(format!("a second upload for round {}; the first one stands", board.round))
        } else {
            validate_upload(&board.downloads[&id].0, &upload)
        };
        match verdict {
            Ok(()) => {
                (self.0.log)(&format!(
                    "round {}: client {id}: upload accepted ({} bytes)",
                    board.round,
                    bytes.len()
                ));
                board.uploads.insert(id, upload);
                self.0.upload_arrived.notify_all();
                Ok(Response::new(UploadReply { accepted: true, reason: String::new() }))
            }
            Err(reason) => {
                board.rejections.push(PeerFailure { client: id, reason: reason.clone() });
                drop(board);
                refuse(reason)
            }
        }
    }
}
