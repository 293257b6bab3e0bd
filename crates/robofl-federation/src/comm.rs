//! Communication and resource accounting per client and round (paper, "Client
//! Resources and Communication", Table 3): trainable client parameters and logical MiB
//! exchanged, fp32, up plus down — `params × 8 bytes` per round — and the parameter
//! memory of each role.
//!
//! The memory figures count weights and training state only (fp32 values, gradients and
//! the two AdamW moments of every trainable parameter, the frozen base once); they
//! leave out activations, which depend on batch size and sequence length.

use robofl_adapters::LoraConfig;
use robofl_model::ModelConfig;
use serde::{Deserialize, Serialize};

use crate::method::Method;

const MIB: f64 = 1024.0 * 1024.0;

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Resources {
    pub method: Method,
    pub trainable_client_params: usize,
    pub up_params: usize,
    pub down_params: usize,
    /// Up plus down, fp32.
    pub mib_per_round: f64,
    pub client_memory_mib: f64,
    pub server_memory_mib: f64,
}

/// Accounting for `model` with LoRA `lora`: `experts` on the server (E = K), and
/// `client_experts` on each FedMoE client.
pub fn resources(
    model: &ModelConfig,
    method: Method,
    lora: &LoraConfig,
    experts: usize,
    client_experts: usize,
) -> Resources {
    let adapter = model.lora_client_params(lora) - model.action_head_params();
    let head = model.action_head_params();
    let router = model.router_params_per_expert();
    let bank = |e: usize| e * (adapter + router);
    // FedVLA's dual gate adds one learned threshold per expert per adapted module.
    let dual_gated_bank = bank(experts) + experts * model.adapted_modules().len();
    // Every MoSAIC variant's client holds one LoRA, whatever its server does.
    let trainable = match method {
        Method::FedMoe => bank(client_experts) + head,
        Method::FedVla => dual_gated_bank + head,
        _ => adapter + head,
    };
    let exchanged = if method.is_federated() { trainable } else { 0 };
    let state = |trainable: usize| (model.base_params() * 4 + trainable * 16) as f64 / MIB;
    let server_trainable = match method {
        Method::FedVla => dual_gated_bank + head,
        m if m.is_mosaic() || m == Method::FedMoe => bank(experts) + head,
        _ => adapter + head,
    };
    Resources {
        method,
        trainable_client_params: trainable,
        up_params: exchanged,
        down_params: exchanged,
        mib_per_round: (2 * exchanged) as f64 * 4.0 / MIB,
        client_memory_mib: state(trainable),
        server_memory_mib: state(server_trainable),
    }
}
