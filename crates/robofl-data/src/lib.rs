//! Data layer of robofl: everything below the model.
//!
//! - [`suite`]: the built-in procedural manipulation suite (a test fixture and the default
//!   run's data, not a benchmark): 16 tasks in 4 skill families, scripted experts and a
//!   closed-loop success check, deterministic by seed.
//! - [`tokenizer`]: the instruction tokenizer of the understanding path.
//! - [`manifest`]: task-silo manifests (which client owns which tasks).
//! - [`io`]: a policy's input/output contract (observation keys, normalization).
//! - [`atomic_file`]: whole-or-absent file writes.
//! - [`frames`]: demonstrations cut into model-ready frames (views, history for the
//!   generation path, action chunks with padding masks, padded state/action).

pub mod atomic_file;
pub mod frames;
pub mod io;
pub mod manifest;
pub mod suite;
pub mod tokenizer;
pub mod toml_file;
pub mod world;

pub use frames::{Demonstration, EpisodeFrames, FrameSpec, Observation, RecordedFrames, TrainingFrame};
pub use manifest::{Manifest, Owner};
pub use suite::{Family, TaskId, TaskSuite, World};
pub use tokenizer::InstructionTokenizer;
