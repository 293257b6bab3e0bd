//! Downloads and uploads as bytes: one safetensors object each (tensors under
//! `adapter.` / `head.`, everything else as JSON metadata), cut into chunks with the
//! object's SHA-256 on the last one.

use std::path::Path;

use robofl_adapters::tensor_store;
use robofl_federation::messages::{ClientMetrics, Download, Upload};
use robofl_federation::state::{StateBlob, StateError};
use sha2::{Digest, Sha256};

use crate::proto::Chunk;

/// Chunks are at most this large (Flower uses 5 MiB); messages never grow with the model.
pub const CHUNK_BYTES: usize = 4 << 20;

pub fn digest(bytes: &[u8]) -> Vec<u8> {
    Sha256::digest(bytes).to_vec()
}

/// A state blob (a strategy's or a client's saved state) as one safetensors object.
pub fn blob_bytes(blob: &StateBlob) -> Vec<u8> {
    tensor_store::to_bytes(&blob.tensors, &blob.meta).expect("tensors serialize")
}

/// Why bytes are not a download or an upload object.
#[derive(Debug, thiserror::Error)]
pub enum ObjectError {
    #[error(transparent)]
    Tensors(#[from] tensor_store::TensorStoreError),
    #[error(transparent)]
    Metadata(#[from] StateError),
}

/// Why chunks do not assemble into one object.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum AssemblyError {
    #[error("chunks disagree on the object's size")]
    SizeChanged,
    #[error("chunks disagree on the round")]
    RoundChanged,
    #[error("object of {total} bytes exceeds the limit of {limit} bytes")]
    TooLarge { total: u64, limit: usize },
    #[error("chunk at offset {offset} after {held} bytes")]
    Gap { offset: u64, held: usize },
    #[error("chunks run past the object's size")]
    Overrun,
    #[error("the last chunk's SHA-256 differs from the one announced")]
    DigestChanged,
    #[error("no chunks")]
    Empty,
    #[error("stream ended after {held} of {total} bytes")]
    Truncated { held: usize, total: u64 },
    #[error("SHA-256 of the object does not match its digest")]
    DigestMismatch,
    #[error("the last chunk carried no digest")]
    NoDigest,
}

/// [`blob_bytes`] read back; `origin` names the object in errors.
pub fn blob_of(bytes: &[u8], origin: &str) -> Result<StateBlob, ObjectError> {
    let (tensors, meta) = tensor_store::from_bytes(bytes, Path::new(origin))?;
    Ok(StateBlob { tensors, meta, source: origin.into() })
}

pub fn encode_download(d: &Download) -> Vec<u8> {
    let mut b = StateBlob::new();
    b.put_tensors("adapter", &d.adapter);
    b.put_tensors("head", &d.head);
    b.put_json("round", &d.round);
    b.put_json("client", &d.client);
    b.put_json("adapter_kind", &d.adapter_kind);
    b.put_json("expert_ids", &d.expert_ids);
    blob_bytes(&b)
}

pub fn decode_download(bytes: &[u8], origin: &str) -> Result<Download, ObjectError> {
    let b = blob_of(bytes, origin)?;
    Ok(Download {
        round: b.json("round")?,
        client: b.json("client")?,
        adapter_kind: b.json("adapter_kind")?,
        adapter: b.tensors_under("adapter"),
        head: b.tensors_under("head"),
        expert_ids: b.json("expert_ids")?,
    })
}

pub fn encode_upload(u: &Upload) -> Vec<u8> {
    let mut b = StateBlob::new();
    b.put_tensors("adapter", &u.adapter);
    b.put_tensors("head", &u.head);
    b.put_json("round", &u.round);
    b.put_json("client", &u.client);
    b.put_json("frames", &u.frames);
    b.put_json("expert_usage", &u.expert_usage);
    b.put_json("metrics", &u.metrics);
    blob_bytes(&b)
}

pub fn decode_upload(bytes: &[u8], origin: &str) -> Result<Upload, ObjectError> {
    let b = blob_of(bytes, origin)?;
    let metrics: ClientMetrics = b.json("metrics")?;
    Ok(Upload {
        round: b.json("round")?,
        client: b.json("client")?,
        adapter: b.tensors_under("adapter"),
        head: b.tensors_under("head"),
        frames: b.json("frames")?,
        expert_usage: b.json("expert_usage")?,
        metrics,
    })
}

/// `bytes` from `offset` as chunks of [`CHUNK_BYTES`]; the last carries the digest of the
/// whole object.
pub fn chunks(round: usize, bytes: &[u8], offset: usize) -> Vec<Chunk> {
    chunks_of(round, bytes, offset, CHUNK_BYTES)
}

/// `bytes` from `offset` as chunks of at most `chunk_bytes`.
pub fn chunks_of(round: usize, bytes: &[u8], offset: usize, chunk_bytes: usize) -> Vec<Chunk> {
    let chunk_bytes = chunk_bytes.max(1);
    let total = bytes.len();
    let mut out = Vec::new();
    let mut at = offset.min(total);
    loop {
        let end = (at + chunk_bytes).min(total);
        let last = end == total;
        out.push(Chunk {
            round: round as u32,
            offset: at as u64,
            total: total as u64,
            data: bytes[at..end].to_vec(),
            sha256: if last { digest(bytes) } else { Vec::new() },
        });
        if last {
            return out;
        }
        at = end;
    }
}

/// Reassembles one object from chunks, refusing gaps, overlaps, size changes, objects
/// over `limit` bytes and a wrong digest. It outlives a broken stream: the next stream
/// continues from [`Assembler::received`].
#[derive(Debug)]
pub struct Assembler {
    bytes: Vec<u8>,
    total: Option<u64>,
    limit: usize,
    round: Option<u32>,
    digest: Option<Vec<u8>>,
}

impl Assembler {
    pub fn new(limit: usize) -> Self {
        Assembler { bytes: Vec::new(), total: None, limit, round: None, digest: None }
    }

    pub fn push(&mut self, c: Chunk) -> Result<(), AssemblyError> {
        if *self.total.get_or_insert(c.total) != c.total {
            return Err(AssemblyError::SizeChanged);
        }
        if *self.round.get_or_insert(c.round) != c.round {
            return Err(AssemblyError::RoundChanged);
        }
        if c.total > self.limit as u64 {
            return Err(AssemblyError::TooLarge { total: c.total, limit: self.limit });
        }
        if c.offset != self.bytes.len() as u64 {
            return Err(AssemblyError::Gap { offset: c.offset, held: self.bytes.len() });
        }
        if (self.bytes.len() + c.data.len()) as u64 > c.total {
            return Err(AssemblyError::Overrun);
        }
        if !c.sha256.is_empty() {
            if self.digest.as_ref().is_some_and(|d| *d != c.sha256) {
                return Err(AssemblyError::DigestChanged);
            }
            self.digest = Some(c.sha256);
        }
        self.bytes.extend_from_slice(&c.data);
        Ok(())
    }

    pub fn round(&self) -> Option<u32> {
        self.round
    }

    pub fn is_complete(&self) -> bool {
        self.total == Some(self.bytes.len() as u64)
    }

    pub fn total(&self) -> Option<u64> {
        self.total
    }

    /// Bytes held so far: where a resumed stream starts.
    pub fn received(&self) -> usize {
        self.bytes.len()
    }

    /// The object is announced in advance (round, size, digest); chunks must agree.
    pub fn announced(limit: usize, round: u32, total: u64, sha256: Vec<u8>) -> Self {
        Assembler { bytes: Vec::new(), total: Some(total), limit, round: Some(round), digest: Some(sha256) }
    }

    /// Whether this assembler is collecting the object `(round, total, sha256)`. A stream
    /// that broke before its last chunk has not told its digest yet: it is the same object
    /// if round and size agree, and it takes the announced digest, which its last chunk
    /// must then carry (so the offset a short stream's reply announced is the one
    /// `UploadStatus` reports).
    pub fn is_collecting(&mut self, round: u32, total: u64, sha256: &[u8]) -> bool {
        if self.round != Some(round) || self.total != Some(total) {
            return false;
        }
        match &self.digest {
            Some(d) => d.as_slice() == sha256,
            None => {
                self.digest = Some(sha256.to_vec());
                true
            }
        }
    }

    /// The object, if complete and its digest matches.
    pub fn finish(self) -> Result<Vec<u8>, AssemblyError> {
        let total = self.total.ok_or(AssemblyError::Empty)?;
        if self.bytes.len() as u64 != total {
            return Err(AssemblyError::Truncated { held: self.bytes.len(), total });
        }
        match self.digest {
            Some(d) if d == digest(&self.bytes) => Ok(self.bytes),
            Some(_) => Err(AssemblyError::DigestMismatch),
            None => Err(AssemblyError::NoDigest),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn reassemble(cs: Vec<Chunk>, limit: usize) -> Result<Vec<u8>, String> {
        let mut a = Assembler::new(limit);
        for c in cs {
            a.push(c).map_err(|e| e.to_string())?;
        }
        a.finish().map_err(|e| e.to_string())
    }

    #[test]
    fn objects_round_trip_through_chunks_and_bad_streams_are_refused() {
        let object: Vec<u8> = (0..(CHUNK_BYTES * 2 + 10)).map(|i| (i % 251) as u8).collect();
        let cs = chunks(3, &object, 0);
        assert_eq!(cs.len(), 3);
        assert!(cs[..2].iter().all(|c| c.sha256.is_empty() && c.data.len() == CHUNK_BYTES));
        assert_eq!(reassemble(cs.clone(), usize::MAX).unwrap(), object);
        // Resuming a download from an offset sends only the rest.
        assert_eq!(chunks(3, &object, CHUNK_BYTES * 2)[0].data.len(), 10);

        let truncated = reassemble(cs[..2].to_vec(), usize::MAX).unwrap_err();
        assert!(truncated.contains("stream ended after"), "{truncated}");
        let mut corrupted = cs.clone();
        corrupted[1].data[0] ^= 1;
        assert!(reassemble(corrupted, usize::MAX).unwrap_err().contains("SHA-256"));
        let mut gap = cs.clone();
        gap.remove(1);
        assert!(reassemble(gap, usize::MAX).unwrap_err().contains("offset"));
        assert!(reassemble(cs, 100).unwrap_err().contains("exceeds the limit"));
    }
}
