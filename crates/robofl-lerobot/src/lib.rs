//! LeRobot datasets (codebase versions v3.0 and v2.1) as robofl demonstrations.
//!
//! - [`meta`]: `meta/info.json` (features, fps, path templates, chunking), normalization
//!   statistics (`meta/stats.json`, or v2.1's `meta/episodes_stats.jsonl` aggregated),
//!   tasks (`meta/tasks.parquet` / `meta/tasks.jsonl`) and episode metadata
//!   (`meta/episodes/…parquet` / `meta/episodes.jsonl`);
//! - [`stats`]: normalization statistics, pooled from per-episode ones where needed;
//! - [`frames`]: an episode's raw frames from its data file(s);
//! - [`table`]: parquet frames through the record API (numeric columns, fixed-size lists,
//!   images stored as encoded PNG/JPEG bytes);
//! - [`sampler`]: what the model trains on — view slots, normalized states, delta or
//!   absolute actions, task-silo selection — as [`robofl_data::Demonstration`]s plus the
//!   [`robofl_data::io::PolicyIo`] a server needs to undo it.
//!
//! - [`video`]: MP4 camera streams (AV1 in-process, H.264 through the `ffmpeg` program);
//! - [`views`]: an episode's camera frames as RGB, from parquet images or video files
//!   (frames located by timestamp as lerobot does).

pub mod frames;
pub mod inspect;
pub mod meta;
pub mod sampler;
pub mod stats;
pub mod table;
pub mod video;
pub mod views;

use std::path::PathBuf;

pub use meta::{DatasetInfo, EpisodeMeta, Feature, LeRobotDataset};
pub use sampler::{load_demonstrations, DatasetConfig, LoadedDataset};

/// Everything that can be wrong with a dataset; each names the file (and field) at fault.
#[derive(Debug, thiserror::Error)]
pub enum LeRobotError {
    #[error("{file}: {source}")]
    Io { file: PathBuf, source: std::io::Error },
    #[error("{file}: {message}")]
    Json { file: PathBuf, message: String },
    #[error("{file}: not a readable parquet file: {message}")]
    Parquet { file: PathBuf, message: String },
    #[error("{file}: field '{field}': {message}")]
    Field { file: PathBuf, field: String, message: String },
    #[error("{file}: feature '{feature}' has dtype '{dtype}', which robofl does not read (known: {known})")]
    UnknownDtype { file: PathBuf, feature: String, dtype: String, known: &'static str },
    #[error("{file}: feature '{feature}': {message}")]
    Video { file: PathBuf, feature: String, message: String },
    #[error("{file}: codebase_version '{found}' is not supported (robofl reads v2.1 and v3.0)")]
    Version { file: PathBuf, found: String },
    #[error("{file}: {message}")]
    Invalid { file: PathBuf, message: String },
    /// A dataset setting (`[dataset]` key or data flag) out of range, whatever the dataset.
    #[error("dataset setting {message}")]
    Config { message: String },
}

impl LeRobotError {
    pub(crate) fn field(
        file: impl Into<PathBuf>,
        field: impl Into<String>,
        message: impl Into<String>,
    ) -> Self {
        LeRobotError::Field { file: file.into(), field: field.into(), message: message.into() }
    }
}
