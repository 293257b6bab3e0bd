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

/// Run `client` against the server at `url` until the federation ends; `log` sees one
/// line per event. Returns the rounds this client trained.
pub async fn run_client(url: &str, mut client: Client, log: impl Fn(&str)) -> Result<usize, NetClientError> {
    let err = |e: &dyn std::fmt::Display| NetClientError::Server {
        server: url.to_string(),
        message: e.to_string(),
    };
    let channel =
        Channel::from_shared(url.to_string()).map_err(|e| err(&e))?.connect().await.map_err(|e| err(&e))?;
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
