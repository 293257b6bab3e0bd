//! `robofl convert`: a server MoE checkpoint into the global and personalized adapters,
//! offline (paper, §MoSAIC "Global Adapter Conversion" and §PCEA).

use std::path::PathBuf;

use anyhow::{bail, Context, Result};
use clap::ValueEnum;
use robofl_adapters::pcea::pcea_weights;
use robofl_adapters::{AdapterKind, LoraConfig, TensorMap};
use robofl_federation::conversion::{convert_experts, ConversionWeights};
use robofl_federation::moe_checkpoint::MoeCheckpoint;
use robofl_model::checkpoint::{save_adapter_tensors, ADAPTER_FILE};

#[derive(Clone, Copy, Debug, PartialEq, Eq, ValueEnum)]
enum WeightsChoice {
    /// PCEA's path-consensus weights from the checkpoint's evidence.
    Pcea,
    /// 1/E (vanilla MoSAIC).
    Uniform,
}

/// Convert a server MoE checkpoint into the global adapter and every client's
/// personalized adapter, offline.
#[derive(clap::Args)]
pub struct ConvertArgs {
    /// A `server_moe.safetensors` written by `simulate` (or the server).
    #[arg(long)]
    moe: PathBuf,
    /// Output directory: `global/` and `client_<k>/`, each with adapter.safetensors.
    #[arg(long)]
    out: PathBuf,
    /// Rank r of the converted adapters (default: the experts' rank).
    #[arg(long, value_parser = super::flags::at_least_one)]
    rank: Option<usize>,
    /// Conversion weights.
    #[arg(long, value_enum, default_value = "pcea")]
    weights: WeightsChoice,
}

pub fn convert(args: ConvertArgs) -> Result<()> {
    let ConvertArgs { moe, out, rank, weights } = args;
    let ckpt = MoeCheckpoint::load(&moe)?;
    let AdapterKind::Experts { lora, .. } = &ckpt.adapter_kind else {
        bail!("{}: not an expert-bank checkpoint", moe.display());
    };
    let rank = rank.unwrap_or(lora.rank);
    let narrowest = ckpt.model_config.narrowest_adapted_width();
    if rank > narrowest {
        bail!("--rank {rank}: at most {narrowest} (the narrowest adapted module of {})", moe.display());
    }
    let conversion = match weights {
        WeightsChoice::Uniform => ConversionWeights::Uniform,
        WeightsChoice::Pcea => match &ckpt.evidence {
            Some(ev) => ConversionWeights::Pcea(pcea_weights(ev).with_context(|| moe.display().to_string())?),
            None => bail!(
                "{}: metadata 'evidence' is empty (the round ran without PCEA); use --weights uniform",
                moe.display()
            ),
        },
    };
    let (experts_only, head) = ckpt.split();
    let (global, personalized) = convert_experts(&experts_only, lora.scale() as f64, rank, &conversion)
        .with_context(|| moe.display().to_string())?;
    // Converted factors of rank r keep the experts' γ = α / r_expert: scale α with the rank.
    let kind = AdapterKind::Lora(LoraConfig {
        rank,
        alpha: lora.alpha * rank as f32 / lora.rank as f32,
        dropout: lora.dropout,
    });
    let write = |dir: PathBuf, adapter: &TensorMap| -> Result<()> {
        let all = robofl_adapters::tensor_store::merged(adapter, &head);
        save_adapter_tensors(&dir.join(ADAPTER_FILE), &all, &kind, &ckpt.model_config)?;
        println!("wrote {}", dir.join(ADAPTER_FILE).display());
        Ok(())
    };
    write(out.join("global"), &global)?;
    for (k, personal) in personalized.iter().enumerate() {
        write(out.join(format!("client_{k}")), personal)?;
    }
    println!(
        "converted {} (method {}, round {}) with {} weights at rank {rank}",
        moe.display(),
        ckpt.method,
        ckpt.round,
        if weights == WeightsChoice::Pcea { "PCEA" } else { "uniform" }
    );
    Ok(())
}
