//! `robofl comm`: communication and resource accounting (paper, Table 3).

use anyhow::Result;
use robofl_adapters::LoraConfig;
use robofl_federation::comm::resources;
use robofl_federation::method::Method;
use robofl_model::ModelConfig;

/// Communication and resource accounting per client and round.
#[derive(clap::Args)]
pub struct CommArgs {
    /// Model preset or TOML file.
    #[arg(long, default_value = "internvla-a1-3b")]
    model: String,
    /// A method (`robofl` names mosaic-fard-pcea), or `all`.
    #[arg(long, default_value = "all")]
    method: String,
    /// E, server experts (= clients).
    #[arg(long, default_value_t = 8, value_parser = super::flags::experts)]
    experts: usize,
    /// Experts per FedMoE client (at most E).
    #[arg(long, default_value_t = 4, value_parser = super::flags::experts)]
    client_experts: usize,
    /// LoRA rank r (at most the narrowest adapted module's width).
    #[arg(long, default_value_t = 16, value_parser = super::flags::at_least_one)]
    rank: usize,
}

pub fn comm(args: CommArgs) -> Result<()> {
    let CommArgs { model, method, experts, client_experts, rank } = args;
    let config = ModelConfig::load(&model)?;
    let lora = LoraConfig { rank, alpha: 2.0 * rank as f32, dropout: 0.05 };
    lora.check(config.narrowest_adapted_width())
        .map_err(|e| anyhow::anyhow!("--{e} of model '{}'", config.name))?;
    if client_experts > experts {
        anyhow::bail!("--client-experts {client_experts}: at most --experts {experts}");
    }
    let methods: Vec<Method> = if method == "all" {
        Method::ALL.to_vec()
    } else {
        vec![method.parse().map_err(|e| anyhow::anyhow!("--method: {e}"))?]
    };
    println!(
        "model '{}' ({} frozen base parameters), LoRA r = {rank} on {} adapted modules, E = {experts}, FedMoE E_c = {client_experts}",
        config.name,
        config.base_params(),
        config.adapted_modules().len()
    );
    println!(
        "{:<18} {:>16} {:>12} {:>14} {:>16} {:>16}",
        "method", "client params", "M params", "MiB/round", "client mem MiB", "server mem MiB"
    );
    for m in methods {
        let r = resources(&config, m, &lora, experts, client_experts);
        println!(
            "{:<18} {:>16} {:>12.2} {:>14.2} {:>16.0} {:>16.0}",
            m.name(),
            r.trainable_client_params,
            r.trainable_client_params as f64 / 1e6,
            r.mib_per_round,
            r.client_memory_mib,
            r.server_memory_mib
        );
    }
    println!("MiB/round = (up + down) × fp32; memory = fp32 base + 16 bytes per trainable parameter, activations excluded");
    Ok(())
}
