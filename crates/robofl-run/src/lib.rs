//! The run layer of robofl: everything between the command line and the federation
//! algorithms.
//!
//! - [`config`]: the run config (`configs/simulate/builtin.toml` is its default);
//! - [`corpus`]: what a run trains and evaluates on — the built-in suite or a LeRobot
//!   dataset — and the task silos of its manifest;
//! - [`base`]: the frozen base, loaded or pretrained;
//! - [`evaluation`]: what each task owner's deployment achieves;
//! - [`run_dir`]: the run directory — round logs, server MoE checkpoints, round state for
//!   resuming, deployments;
//! - [`parts`]: the strategy and clients of a method, built the same way for every
//!   transport;
//! - [`federation`]: [`run_federation`], the one round loop of `robofl simulate` (in
//!   memory) and `robofl server` (over gRPC);
//! - [`driver`]: [`simulate`], every configured method side by side;
//! - [`probe`]: what a finished run's server routers do (`robofl probe`);
//! - [`limits`]: the bounds on counts that size a run's memory.

use std::path::PathBuf;

use robofl_data::manifest::ManifestError;
use robofl_federation::strategy::FederationError;

pub mod base;
pub mod config;
pub mod corpus;
pub mod driver;
pub mod evaluation;
pub mod federation;
pub mod limits;
pub mod parts;
pub mod probe;
pub mod run_dir;

pub use config::RunConfig;
pub use driver::{simulate, Progress, SimulationReport};
pub use evaluation::MethodResult;
pub use federation::{run_federation, FederationOutcome};
pub use parts::FederationParts;

#[derive(Debug, thiserror::Error)]
pub enum RunError {
    #[error("{file}: {message}")]
    Config { file: String, message: String },
    #[error(transparent)]
    Manifest(#[from] ManifestError),
    #[error(transparent)]
    Federation(#[from] FederationError),
    #[error("{0}")]
    Model(#[from] robofl_model::config::ConfigError),
    #[error(transparent)]
    Checkpoint(#[from] robofl_model::checkpoint::CheckpointError),
    #[error("{file}: {source}")]
    Io { file: PathBuf, source: std::io::Error },
    #[error(transparent)]
    Dataset(#[from] robofl_lerobot::LeRobotError),
    #[error(transparent)]
    PolicyIo(#[from] robofl_data::io::PolicyIoError),
    #[error("base pretraining: {0}")]
    Pretraining(#[from] robofl_model::trainer::FitError),
}
