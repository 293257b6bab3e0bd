//! The gRPC service: who a peer is, what it may download, and whether its upload is
//! accepted (persisted before it hears so).

use std::pin::Pin;
use std::sync::atomic::Ordering;
use std::sync::Arc;
use std::time::Duration;

use robofl_federation::engine::{validate_upload, PeerFailure};
use robofl_federation::messages::{ClientId, Upload};
use robofl_federation::rejection::UploadRejection;
use tokio_stream::Stream;
use tonic::{Request, Response, Status, Streaming};
use tracing::{error, info, warn};

use super::board::{Auth, Board, Shared};
use crate::metrics::Metrics;
use crate::proto::federation_server::Federation;
use crate::proto::{
    AwaitRequest, Chunk, DownloadRequest, RegisterReply, RegisterRequest, RoundTicket, UploadReply,
    UploadStatusReply, UploadStatusRequest,
};
use crate::wire::{chunks, decode_upload, Assembler};
use crate::CLIENT_HEADER;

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
            let refusal =
                UploadRejection::Identity(format!("client {id} has no slot (the federation has {clients})"));
            self.0.metrics.reject(refusal.label());
            return Err(Status::permission_denied(refusal.to_string()));
        }
        Ok(id)
    }

    /// One refused upload: logged, counted under its label, answered with the reason.
    fn refuse(&self, id: ClientId, refusal: UploadRejection) -> Result<Response<UploadReply>, Status> {
        let (kind, reason) = (refusal.label(), refusal.to_string());
        warn!(client = id, kind, %reason, "upload refused");
        self.0.metrics.reject(kind);
        Ok(Response::new(UploadReply { accepted: false, reason, received: 0 }))
    }

    /// Whether `round` is open and waits for client `id`'s upload; why not otherwise.
    fn open_for(board: &Board, id: ClientId, round: usize) -> Result<(), UploadRejection> {
        if round != board.round {
            Err(UploadRejection::RoundNotOpen { round, open: board.round })
        } else if board.downloads.is_empty() {
            Err(UploadRejection::RoundClosed { round })
        } else if !board.downloads.contains_key(&id) {
            Err(UploadRejection::NotIncluded { round, client: id })
        } else {
            Ok(())
        }
    }

    /// Whether a whole, decoded upload from client `id` is accepted for the open round.
    fn check_upload(board: &Board, id: ClientId, upload: &Upload) -> Result<(), UploadRejection> {
        if upload.client != id {
            return Err(UploadRejection::Slot { client: id, claimed: upload.client });
        }
        if upload.round == board.round && board.accepted.contains(&id) {
            return Err(UploadRejection::Replay { round: board.round });
        }
        Self::open_for(board, id, upload.round)?;
        validate_upload(&board.downloads[&id].0, upload)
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
        if let Err(refusal) = Self::open_for(&board, id, round as usize) {
            return Err(Status::failed_precondition(refusal.to_string()));
        }
        let limit = Self::upload_limit(&board, id);
        let held =
            board.partials.get_mut(&id).and_then(|a| a.is_collecting(round, total, &sha256).then_some(a));
        let offset = match held {
            Some(a) => a.received() as u64,
            None => {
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
                            let held = other.map_or(0, |a| a.received()) as u64;
                            drop(board);
                            return self.refuse(id, UploadRejection::Resume { at: chunk.offset, held });
                        }
                    };
                    assembler.insert(start)
                }
            };
            if let Err(e) = a.push(chunk) {
                return self.refuse(id, UploadRejection::Stream(e.to_string()));
            }
        }
        self.0.metrics.bytes_received.get_or_create(&Metrics::client(id)).inc_by(streamed);
        self.0.object_bytes_received.fetch_add(streamed, Ordering::Relaxed);
        let Some(assembler) = assembler else {
            return self.refuse(id, UploadRejection::Stream("the upload stream carried no chunks".into()));
        };
        if !assembler.is_complete() {
            let received = assembler.received() as u64;
            let total = assembler.total().unwrap_or(0);
            let refusal = UploadRejection::Incomplete { received, total };
            warn!(client = id, received, total, "upload incomplete; bytes kept for resuming");
            self.0.metrics.reject(refusal.label());
            self.0.board().partials.insert(id, assembler);
            return Ok(Response::new(UploadReply { accepted: false, reason: refusal.to_string(), received }));
        }
        let bytes = match assembler.finish() {
            Ok(b) => b,
            Err(e) => return self.refuse(id, UploadRejection::Digest(e.to_string())),
        };
        let upload = match decode_upload(&bytes, &format!("upload from client {id}")) {
            Ok(u) => u,
            Err(e) => return self.refuse(id, UploadRejection::Malformed(e.to_string())),
        };
        let mut board = self.0.board();
        if let Err(refusal) = Self::check_upload(&board, id, &upload) {
            board.rejections.push(PeerFailure { client: id, reason: refusal.to_string() });
            drop(board);
            return self.refuse(id, refusal);
        }
        // Persist before acknowledging: an upload the client heard "accepted" for survives
        // a crash of this process.
        if let Some(dir) = self.0.uploads_dir(board.round) {
            let file = dir.join(format!("client_{id}.safetensors"));
            let written = std::fs::create_dir_all(&dir)
                .and_then(|()| robofl_data::atomic_file::write_atomically(&file, &bytes));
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
