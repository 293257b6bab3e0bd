//! The client side: pull rounds from the server, train them with the same
//! [`robofl_federation::client::Client`] as `simulate`, upload.

use robofl_federation::client::Client;
use tonic::metadata::MetadataValue;
use tonic::transport::Channel;
use tonic::Request;

use crate::proto::federation_client::FederationClient;
use crate::proto::{AwaitRequest, DownloadRequest, RegisterRequest};
use crate::wire::{chunks, decode_download, encode_upload, Assembler};
use crate::CLIENT_HEADER;

#[derive(Debug, thiserror::Error)]
pub enum NetClientError {
    #[error("server {server}: {message}")]
    Server { server: String, message: String },
    #[error("client {client}: {source}")]
    Train { client: usize, source: robofl_federation::client::ClientError },
}

fn tagged<T>(message: T, id: usize) -> Request<T> {
    let mut r = Request::new(message);
    r.metadata_mut().insert(CLIENT_HEADER, MetadataValue::from(id as u64));
    r
}

/// Attempts at reaching the server before a client gives up, and the first pause (doubled
/// after every failure, at most 5 s): about 40 s in all.
pub const CONNECT_ATTEMPTS: u32 = 12;
const FIRST_BACKOFF: std::time::Duration = std::time::Duration::from_millis(100);

/// Connect, retrying with exponential backoff while the server is not (yet) reachable.
async fn connect(url: &str, log: &impl Fn(&str)) -> Result<Channel, String> {
    let endpoint = Channel::from_shared(url.to_string()).map_err(|e| e.to_string())?;
    let mut pause = FIRST_BACKOFF;
    let mut attempt = 1;
    loop {
        match endpoint.connect().await {
            Ok(channel) => return Ok(channel),
            Err(e) if attempt < CONNECT_ATTEMPTS => {
                log(&format!("server {url} not reachable ({e}); retrying in {} ms", pause.as_millis()));
                tokio::time::sleep(pause).await;
                pause = (pause * 2).min(std::time::Duration::from_secs(5));
                attempt += 1;
            }
            Err(e) => return Err(format!("not reachable after {CONNECT_ATTEMPTS} attempts: {e}")),
        }
    }
}

/// Run `client` against the server at `url` until the federation ends; `log` sees one
/// line per event. Returns the rounds this client trained.
pub async fn run_client(url: &str, mut client: Client, log: impl Fn(&str)) -> Result<usize, NetClientError> {
    let err = |e: &dyn std::fmt::Display| NetClientError::Server {
        server: url.to_string(),
        message: e.to_string(),
    };
    let channel = connect(url, &log).await.map_err(|e| err(&e))?;
    let mut rpc = FederationClient::new(channel).max_decoding_message_size(64 << 20);
    let id = client.id;
    let reg = rpc.register(tagged(RegisterRequest {}, id)).await.map_err(|e| err(&e))?.into_inner();
    log(&format!("client {id}: registered for '{}', {} rounds", reg.method, reg.rounds));
    let (mut last, mut trained) = (0u32, 0usize);
    loop {
        let ticket = rpc
            .await_round(tagged(AwaitRequest { after_round: last }, id))
            .await
            .map_err(|e| err(&e))?
            .into_inner();
        if ticket.finished {
            log(&format!("client {id}: the federation is over"));
            return Ok(trained);
        }
        if ticket.waiting {
            continue;
        }
        let round = ticket.round;
        let mut stream = rpc
            .download(tagged(DownloadRequest { round, offset: 0 }, id))
            .await
            .map_err(|e| err(&e))?
            .into_inner();
        let mut assembler = Assembler::new(usize::MAX);
        while let Some(chunk) = stream.message().await.map_err(|e| err(&e))? {
            assembler.push(chunk).map_err(|e| err(&e))?;
        }
        let bytes = assembler.finish().map_err(|e| err(&e))?;
        let download = decode_download(&bytes, &format!("round {round} download")).map_err(|e| err(&e))?;
        let upload =
            client.run_round(&download).map_err(|source| NetClientError::Train { client: id, source })?;
        let object = encode_upload(&upload);
        let reply = rpc
            .upload(tagged(tokio_stream::iter(chunks(round as usize, &object, 0)), id))
            .await
            .map_err(|e| err(&e))?
            .into_inner();
        if reply.accepted {
            log(&format!("client {id}: round {round} uploaded ({} bytes)", object.len()));
            trained += 1;
        } else {
            log(&format!("client {id}: round {round} upload refused: {}", reply.reason));
        }
        last = round;
    }
}
