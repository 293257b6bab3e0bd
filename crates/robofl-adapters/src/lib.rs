//! Adapter layer of robofl.
//!
//! Every adapted projection of the model is an [`AdaptedLinear`]: a frozen base weight
//! `W⁰` plus, by configuration, nothing, one [`Lora`] adapter, or a routed
//! [`ExpertBank`] of LoRA experts with one [`Router`] (paper Eq. "Routed Expert
//! Integration"). Each carries its module path (`layers.3.act.self_attn.q_proj`), the one
//! key that names it in checkpoints, adapters, expert slots, routers and evidence.
//!
//! [`fard`], [`pcea`] and [`load_balance`] hold the routing math of the MoSAIC server
//! (paper, Method §FARD, §PCEA and the MoSAIC objective); [`lowrank`] holds `Π_r`.
//!
//! [`tensor_store`] moves module-path-keyed tensors between burn modules and safetensors
//! files.

pub mod adapted_linear;
pub mod context;
pub mod dense;
pub mod expert_bank;
pub mod fard;
pub mod init;
pub mod load_balance;
pub mod lora;
pub mod lowrank;
pub mod module_path;
pub mod pcea;
pub mod router;
pub mod tensor_store;

pub use adapted_linear::{AdaptedLinear, AdapterKind, AdapterKindError};
pub use context::{ExpertMixing, ForwardContext, InterventionScope, RouteIntervention, RouteRecord};
pub use dense::Dense;
pub use expert_bank::ExpertBank;
pub use lora::{Lora, LoraConfig, LoraConfigError};
pub use module_path::{ModulePath, ModulePathError, Part, PathKind, Projection};
pub use router::{Gating, Router, RouterInput, RouterOutput, RoutingConfig};
pub use tensor_store::{HostTensor, TensorMap, TensorStoreError};
