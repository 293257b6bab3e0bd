//! The client side: pull rounds from the server, train them with the same
//! [`robofl_federation::client::Client`] as `simulate`, upload.
//!
//! A client survives its own crash and the server's: after training a round it commits
//! its learner state and the upload object to its state directory before sending, so a
//! restarted client re-sends the very same object (resuming where the server's copy
//! stopped) instead of training again; every call that fails because the server is
//! unreachable is retried with backoff.

use std::path::PathBuf;
use std::time::Duration;

use robofl_federation::client::Client;
use tonic::metadata::MetadataValue;
use tonic::transport::{Channel, ClientTlsConfig};
use tonic::{Code, Request, Status};
use tracing::{info, warn};

use crate::client_store::{ClientStore, Progress, Resumed};
use crate::proto::federation_client::FederationClient;
use crate::proto::{AwaitRequest, Chunk, DownloadRequest, RegisterRequest, UploadStatusRequest};
use crate::retry::{certificate_refused, transient, Backoff, FIRST_BACKOFF};
use crate::wire::{chunks_of, decode_download, digest, encode_upload, Assembler, CHUNK_BYTES};
use crate::CLIENT_HEADER;

#[derive(Debug, thiserror::Error)]
pub enum NetClientError {
    #[error("server {server}: {message}")]
    Server { server: String, message: String },
    #[error("client {client}: {source}")]
    Train { client: usize, source: robofl_federation::client::ClientError },
    #[error("{file}: {message}")]
    State { file: PathBuf, message: String },
}

/// How a client talks to its server.
#[derive(Clone, Debug)]
pub struct ClientOptions {
    /// TLS with this client's certificate; `None` is plain text (`--insecure`), where the
    /// client names itself in the `x-robofl-client` header.
    pub tls: Option<ClientTlsConfig>,
    /// Upload chunk size.
    pub chunk_bytes: usize,
    /// Where the client commits its progress (learner state, pending upload); `None`
    /// keeps it in memory only.
    pub state_dir: Option<PathBuf>,
    /// How long the server may stay unreachable before the client gives up.
    pub patience: Duration,
    /// Fault injection for tests: exit the process after sending this many chunks of the
    /// first upload attempt (a client killed mid-upload).
    pub exit_after_upload_chunks: Option<usize>,
}

impl Default for ClientOptions {
    fn default() -> Self {
        ClientOptions {
            tls: None,
            chunk_bytes: CHUNK_BYTES,
            state_dir: None,
            patience: Duration::from_secs(120),
            exit_after_upload_chunks: None,
        }
    }
}

struct Pending {
    round: u32,
    object: Vec<u8>,
}

/// One client's session with the server: every call retried while the server is away.
struct Session<'a> {
    url: String,
    id: usize,
    rpc: FederationClient<Channel>,
    options: &'a ClientOptions,
    uploads_started: usize,
}

impl Session<'_> {
    fn tagged<T>(&self, message: T) -> Request<T> {
        let mut r = Request::new(message);
        if self.options.tls.is_none() {
            r.metadata_mut().insert(CLIENT_HEADER, MetadataValue::from(self.id as u64));
        }
        r
    }

    fn fail(&self, message: impl std::fmt::Display) -> NetClientError {
        NetClientError::Server { server: self.url.clone(), message: message.to_string() }
    }

    /// Run `call` until it succeeds, fails for good, or the server has been away longer
    /// than the client's patience.
    async fn retry<T, F, Fut>(&mut self, what: &str, mut call: F) -> Result<T, NetClientError>
    where
        F: FnMut(FederationClient<Channel>, &Self) -> Fut,
        Fut: std::future::Future<Output = Result<T, Status>>,
    {
        let mut backoff = Backoff::new(self.options.patience);
        loop {
            match call(self.rpc.clone(), self).await {
                Ok(v) => return Ok(v),
                Err(s) if transient(&s) && backoff.patient() => {
                    warn!(
                        client = self.id,
                        call = what,
                        error = s.message(),
                        code = %s.code(),
                        retry_ms = backoff.pause.as_millis() as u64,
                        "server call failed; retrying"
                    );
                    backoff.wait().await;
                }
                Err(s) => {
                    let why = certificate_refused(&s)
                        .map(|r| format!("TLS: {r}"))
                        .unwrap_or_else(|| s.message().to_string());
                    return Err(self.fail(format!("{what}: {why}")));
                }
            }
        }
    }

    /// The round's download, resumed from the bytes already held when a stream breaks.
    async fn download(&mut self, round: u32) -> Result<Vec<u8>, NetClientError> {
        let mut assembler = Assembler::new(usize::MAX);
        let mut backoff = Backoff::new(self.options.patience);
        loop {
            let offset = assembler.received() as u64;
            let request = self.tagged(DownloadRequest { round, offset });
            let outcome: Result<(), Status> = async {
                let mut stream = self.rpc.download(request).await?.into_inner();
                while let Some(chunk) = stream.message().await? {
                    assembler.push(chunk).map_err(|e| Status::data_loss(e.to_string()))?;
                }
                Ok(())
            }
            .await;
            match outcome {
                Ok(()) if assembler.is_complete() => break,
                Ok(()) => {}
                Err(s) if s.code() == Code::DataLoss => {
                    warn!(client = self.id, round, error = s.message(), "download refused; starting over");
                    assembler = Assembler::new(usize::MAX);
                }
                Err(s) if !transient(&s) || !backoff.patient() => {
                    return Err(self.fail(format!("download of round {round}: {}", s.message())))
                }
                Err(s) => {
                    warn!(client = self.id, round, error = s.message(), "download broke; resuming")
                }
            }
            backoff.wait().await;
        }
        match assembler.finish() {
            Ok(bytes) => Ok(bytes),
            Err(reason) => Err(self.fail(format!("download of round {round}: {reason}"))),
        }
    }

    /// Send `pending` until the server accepts it, refuses it for good, or its round is over.
    /// Returns whether it was accepted.
    async fn upload(&mut self, pending: &Pending) -> Result<bool, NetClientError> {
        let (round, object) = (pending.round, &pending.object);
        let sha256 = digest(object);
        loop {
            let status_request =
                UploadStatusRequest { round, total: object.len() as u64, sha256: sha256.clone() };
            let status = match self
                .retry("upload status", |mut rpc, s| {
                    let r = s.tagged(status_request.clone());
                    async move { rpc.upload_status(r).await }
                })
                .await
            {
                Ok(s) => s.into_inner(),
                // The round closed without this upload.
                Err(e) => {
                    warn!(client = self.id, round, error = %e, "upload abandoned");
                    return Ok(false);
                }
            };
            if status.accepted {
                info!(client = self.id, round, "upload was accepted earlier");
                return Ok(true);
            }
            if status.offset > 0 {
                info!(client = self.id, round, offset = status.offset, "upload resumes");
            }
            let mut parts: Vec<Chunk> =
                chunks_of(round as usize, object, status.offset as usize, self.options.chunk_bytes);
            self.uploads_started += 1;
            let (tx, rx) = tokio::sync::mpsc::channel::<Chunk>(2);
            let exit_after = self.options.exit_after_upload_chunks.filter(|_| self.uploads_started == 1);
            let id = self.id;
            tokio::spawn(async move {
                for (sent, chunk) in parts.drain(..).enumerate() {
                    if exit_after == Some(sent) {
                        // Let the chunks already sent reach the server, then die mid-upload.
                        tokio::time::sleep(Duration::from_millis(500)).await;
                        eprintln!("client {id}: fault injection: exiting after {sent} upload chunks");
                        std::process::exit(75);
                    }
                    if tx.send(chunk).await.is_err() {
                        return;
                    }
                }
            });
            let request = self.tagged(tokio_stream::wrappers::ReceiverStream::new(rx));
            match self.rpc.upload(request).await {
                Ok(reply) => {
                    let reply = reply.into_inner();
                    if reply.accepted {
                        info!(client = self.id, round, bytes = object.len(), "uploaded");
                        return Ok(true);
                    }
                    if reply.received > 0 {
                        warn!(client = self.id, round, reason = %reply.reason, "upload incomplete");
                        continue;
                    }
                    warn!(client = self.id, round, reason = %reply.reason, "upload refused");
                    return Ok(false);
                }
                Err(s) if transient(&s) => {
                    warn!(client = self.id, round, error = s.message(), "upload broke; resuming");
                    tokio::time::sleep(FIRST_BACKOFF).await;
                }
                Err(s) => return Err(self.fail(format!("upload of round {round}: {}", s.message()))),
            }
        }
    }
}

/// Connect, retrying with exponential backoff while the server is not (yet) reachable.
async fn connect(url: &str, options: &ClientOptions) -> Result<Channel, NetClientError> {
    let fail = |message: String| NetClientError::Server { server: url.to_string(), message };
    let mut endpoint = Channel::from_shared(url.to_string()).map_err(|e| fail(e.to_string()))?;
    if let Some(tls) = &options.tls {
        endpoint = endpoint.tls_config(tls.clone()).map_err(|e| fail(format!("TLS settings: {e}")))?;
    }
    let mut backoff = Backoff::new(options.patience);
    loop {
        match endpoint.connect().await {
            Ok(channel) => return Ok(channel),
            Err(e) => {
                if let Some(reason) = certificate_refused(&e) {
                    return Err(fail(format!(
                        "TLS: {reason} (is this the federation's ca.crt, and this client's certificate?)"
                    )));
                }
                if !backoff.patient() {
                    return Err(fail(format!("not reachable for {} s: {e}", options.patience.as_secs())));
                }
                warn!(server = url, error = %e, retry_ms = backoff.pause.as_millis() as u64, "server not reachable; retrying");
                backoff.wait().await;
            }
        }
    }
}

/// Run `client` of `method` against the server at `url` until the federation ends.
/// Events go to `tracing` (fields `client`, `round`). Returns the rounds whose uploads the
/// server accepted.
pub async fn run_client(
    url: &str,
    method: &str,
    mut client: Client,
    options: &ClientOptions,
) -> Result<usize, NetClientError> {
    let id = client.id;
    let store = options.state_dir.clone().map(ClientStore::new);
    let mut pending: Option<Pending> = None;
    let mut last = 0u32;
    if let Some(store) = &store {
        let resumed_at = match store.resume(&mut client, method)? {
            Resumed::Fresh => None,
            Resumed::Settled { round } => {
                last = round;
                Some(round)
            }
            Resumed::Pending { round, object } => {
                pending = Some(Pending { round, object });
                last = round.saturating_sub(1);
                Some(round)
            }
        };
        if let Some(round) = resumed_at {
            info!(client = id, round, dir = %store.dir.display(), "resuming");
        }
    }
    let channel = connect(url, options).await?;
    let rpc = FederationClient::new(channel).max_decoding_message_size(64 << 20);
    let mut session = Session { url: url.to_string(), id, rpc, options, uploads_started: 0 };
    let reg = session
        .retry("register", |mut rpc, s| {
            let r = s.tagged(RegisterRequest {});
            async move { rpc.register(r).await }
        })
        .await?
        .into_inner();
    if reg.slot as usize != id {
        return Err(session.fail(format!("this certificate holds slot {}, not client {id}", reg.slot)));
    }
    info!(client = id, method = reg.method, rounds = reg.rounds, "registered");
    let mut accepted = 0usize;
    let settle = |round: u32| -> Result<(), NetClientError> {
        match &store {
            Some(s) => s.settle(id, method, round),
            None => Ok(()),
        }
    };
    loop {
        let ticket = session
            .retry("await round", |mut rpc, s| {
                let r = s.tagged(AwaitRequest { after_round: last });
                async move { rpc.await_round(r).await }
            })
            .await?
            .into_inner();
        if ticket.finished {
            if accepted == 0 && last == 0 && pending.is_none() {
                return Err(session.fail(format!(
                    "the federation is already over (it ran {} rounds); this client took no part",
                    reg.rounds
                )));
            }
            info!(client = id, "the federation is over");
            return Ok(accepted);
        }
        if ticket.waiting {
            continue;
        }
        let round = ticket.round;
        if let Some(p) = pending.take() {
            if p.round == round {
                if ticket.uploaded || session.upload(&p).await? {
                    accepted += 1;
                }
                settle(round)?;
                last = round;
                continue;
            }
            warn!(client = id, round = p.round, "the round closed before this upload arrived; it is dropped");
            settle(p.round)?;
        }
        if ticket.uploaded {
            // Accepted before this client lost its record of it.
            last = round;
            continue;
        }
        let bytes = session.download(round).await?;
        let download =
            decode_download(&bytes, &format!("round {round} download")).map_err(|e| session.fail(e))?;
        let upload =
            client.run_round(&download).map_err(|source| NetClientError::Train { client: id, source })?;
        let p = Pending { round, object: encode_upload(&upload) };
        if let Some(store) = &store {
            store.save_round(
                &Progress { client: id, method: method.to_string(), round, settled: false },
                &client,
                &p.object,
            )?;
        }
        if session.upload(&p).await? {
            accepted += 1;
        }
        settle(round)?;
        last = round;
    }
}
