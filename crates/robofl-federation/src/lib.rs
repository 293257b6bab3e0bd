//! Federation layer of robofl (paper, Method §MoSAIC, §FARD, §PCEA; Experiments
//! "Baselines"; appendix "Shared Implementation Details").
//!
//! - [`messages`]: downloads and uploads, the only things that cross the wire;
//! - [`client`]: a task-silo client's local round;
//! - [`slot`]: adapter slotting (upload k overwrites slot k, no averaging);
//! - [`objective`]: the server objective with L_aux, FARD and PCEA evidence;
//! - [`conversion`]: global adapter conversion (PCEA or uniform) and personalized
//!   redistribution, both through `Π_r`;
//! - [`mosaic`], [`fedavg`], [`fedmoe`]: strategies; [`centralized`]: the pooled-data
//!   reference;
//! - [`engine`]: the round engine and its transport seam;
//! - [`moe_checkpoint`]: the server MoE checkpoint;
//! - [`comm`]: communication and resource accounting;
//! - [`state`]: what a participant carries between rounds, for resuming a run;
//! - [`method`]: the methods by name.
//!
//! Runs (configs, corpora, run directories, the round loop of `robofl simulate` and
//! `robofl server`) live a layer up, in `robofl-run`.

pub mod centralized;
pub mod client;
pub mod comm;
pub mod conversion;
pub mod engine;
pub mod fedavg;
pub mod fedmoe;
pub mod learner;
pub mod messages;
pub mod method;
pub mod moe_checkpoint;
pub mod mosaic;
pub mod objective;
pub mod rejection;
pub mod router_assignment;
pub mod slot;
pub mod state;
pub mod strategy;
