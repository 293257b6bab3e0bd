//! A client's state directory: the commit point of its progress, whatever carries its
//! rounds (`robofl client` over gRPC, or a Flower SuperNode that starts a fresh process for
//! every message).
//!
//! After training a round the client writes its learner state and the upload object, then
//! `progress.json`; so a client that dies before its upload is settled sends the very same
//! object again instead of training a second time (training twice would move its optimizer
//! and loader past where `robofl simulate` leaves them).

use std::path::{Path, PathBuf};

use robofl_federation::client::Client;
use robofl_federation::state::StateBlob;
use serde::{Deserialize, Serialize};

use crate::client::NetClientError;
use crate::wire::{decode_download, encode_upload};

/// `progress.json`: the last round trained and whether its upload is settled.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct Progress {
    pub client: usize,
    pub method: String,
    /// The last round trained (its state and upload are on disk).
    pub round: u32,
    /// Whether the server acknowledged that round's upload (or refused it for good).
    pub settled: bool,
}

/// Where the client was when its state directory was last committed.
pub enum Resumed {
    /// Nothing committed yet.
    Fresh,
    /// Round `round` trained and settled: the learner is restored.
    Settled { round: u32 },
    /// Round `round` trained but its upload not settled: the learner is restored and the
    /// object is the one to send again.
    Pending { round: u32, object: Vec<u8> },
}

pub struct ClientStore {
    pub dir: PathBuf,
}

impl ClientStore {
    pub fn new(dir: impl Into<PathBuf>) -> Self {
        ClientStore { dir: dir.into() }
    }

    fn error(file: &Path, e: impl std::fmt::Display) -> NetClientError {
        NetClientError::State { file: file.to_path_buf(), message: e.to_string() }
    }

    pub fn progress_file(&self) -> PathBuf {
        self.dir.join("progress.json")
    }

    fn learner_file(&self, round: u32) -> PathBuf {
        self.dir.join(format!("learner_round_{round:03}.safetensors"))
    }

    fn upload_file(&self, round: u32) -> PathBuf {
        self.dir.join(format!("upload_round_{round:03}.safetensors"))
    }

    pub fn read(&self) -> Result<Option<Progress>, NetClientError> {
        let file = self.progress_file();
        match std::fs::read_to_string(&file) {
            Ok(text) => serde_json::from_str(&text).map(Some).map_err(|e| Self::error(&file, e)),
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => Ok(None),
            Err(e) => Err(Self::error(&file, e)),
        }
    }

    pub fn commit(&self, progress: &Progress) -> Result<(), NetClientError> {
        let file = self.progress_file();
        let text = serde_json::to_string_pretty(progress).expect("serializable");
        robofl_data::atomic_file::write_atomically(&file, text.as_bytes()).map_err(|e| Self::error(&file, e))
    }

    /// Mark `round` settled for client `client` of `method`.
    pub fn settle(&self, client: usize, method: &str, round: u32) -> Result<(), NetClientError> {
        self.commit(&Progress { client, method: method.to_string(), round, settled: true })
    }

    /// Restore `client` from the last commit; the directory must belong to it and `method`.
    pub fn resume(&self, client: &mut Client, method: &str) -> Result<Resumed, NetClientError> {
        let Some(p) = self.read()? else { return Ok(Resumed::Fresh) };
        self.check_owner(&p, client.id, method)?;
        self.restore_learner(&p, client)?;
        if p.settled {
            return Ok(Resumed::Settled { round: p.round });
        }
        Ok(Resumed::Pending { round: p.round, object: self.read_upload(p.round)? })
    }

    fn check_owner(&self, p: &Progress, client: usize, method: &str) -> Result<(), NetClientError> {
        if p.client != client || p.method != method {
            return Err(NetClientError::State {
                file: self.progress_file(),
                message: format!(
                    "this state directory belongs to client {} of '{}', not client {client} of '{method}'",
                    p.client, p.method
                ),
            });
        }
        Ok(())
    }

    fn restore_learner(&self, p: &Progress, client: &mut Client) -> Result<(), NetClientError> {
        let file = self.learner_file(p.round);
        let state = StateBlob::load(&file).map_err(|e| Self::error(&file, e))?;
        client.restore_state(&state).map_err(|e| Self::error(&file, e))
    }

    fn read_upload(&self, round: u32) -> Result<Vec<u8>, NetClientError> {
        let file = self.upload_file(round);
        std::fs::read(&file).map_err(|e| Self::error(&file, e))
    }

    /// The learner after training `progress.round` and that round's upload, then the
    /// commit point, then older rounds' files go.
    pub fn save_round(
        &self,
        progress: &Progress,
        client: &Client,
        object: &[u8],
    ) -> Result<(), NetClientError> {
        std::fs::create_dir_all(&self.dir).map_err(|e| Self::error(&self.dir, e))?;
        client
            .save_state()
            .save(&self.learner_file(progress.round))
            .map_err(|e| Self::error(&self.dir, e))?;
        let upload = self.upload_file(progress.round);
        robofl_data::atomic_file::write_atomically(&upload, object).map_err(|e| Self::error(&upload, e))?;
        self.commit(progress)?;
        let keep = [self.learner_file(progress.round), upload, self.progress_file()];
        for path in
            std::fs::read_dir(&self.dir).map_err(|e| Self::error(&self.dir, e))?.flatten().map(|e| e.path())
        {
            if !keep.contains(&path) && path.extension().is_some_and(|x| x == "safetensors") {
                std::fs::remove_file(&path).map_err(|e| Self::error(&path, e))?;
            }
        }
        Ok(())
    }

    /// Answer one download object for a transport that hands the client one message at a
    /// time and may hand it the same round again (a reply lost with a crashed node, a
    /// server that sent again): the round is trained once, and every later request for it
    /// gets the object committed then. A request for a round older than the last trained
    /// one is refused (the client cannot go back).
    pub fn answer(
        &self,
        client: &mut Client,
        method: &str,
        download: &[u8],
    ) -> Result<Vec<u8>, NetClientError> {
        let origin = format!("client {} download", client.id);
        let download = decode_download(download, &origin).map_err(|e| NetClientError::State {
            file: PathBuf::from(origin.clone()),
            message: e.to_string(),
        })?;
        let round = u32::try_from(download.round).unwrap_or(u32::MAX);
        if let Some(p) = self.read()? {
            self.check_owner(&p, client.id, method)?;
            if round == p.round {
                // Settled or not, the committed upload is this round's one answer; the
                // learner need not be restored to send it.
                return self.read_upload(round);
            }
            if round < p.round {
                return Err(NetClientError::State {
                    file: self.progress_file(),
                    message: format!(
                        "round {round} was asked for, but this client already trained round {} and cannot go back",
                        p.round
                    ),
                });
            }
            self.restore_learner(&p, client)?;
        }
        let upload = client
            .run_round(&download)
            .map_err(|source| NetClientError::Train { client: client.id, source })?;
        let object = encode_upload(&upload);
        let progress = Progress { client: client.id, method: method.to_string(), round, settled: false };
        self.save_round(&progress, client, &object)?;
        Ok(object)
    }
}
