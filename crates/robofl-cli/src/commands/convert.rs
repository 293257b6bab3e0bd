//! `robofl convert`: a server MoE checkpoint into the global and personalized adapters,
//! offline (paper, §MoSAIC "Global Adapter Conversion" and §PCEA).

use std::path::PathBuf;

use anyhow::Result;
use clap::ValueEnum;
use robofl_adapters::TensorMap;
use robofl_federation::conversion::{convert_checkpoint, CheckpointConversionError, CheckpointWeights};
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
    let choice = match weights {
        WeightsChoice::Pcea => CheckpointWeights::Pcea,
        WeightsChoice::Uniform => CheckpointWeights::Uniform,
    };
    let converted = convert_checkpoint(&ckpt, rank, choice).map_err(|e| match e {
        CheckpointConversionError::Rank { rank, narrowest } => anyhow::anyhow!(
            "--rank {rank}: at most {narrowest} (the narrowest adapted module of {})",
            moe.display()
        ),
        CheckpointConversionError::NoEvidence => {
            anyhow::anyhow!("{}: {e} (--weights uniform)", moe.display())
        }
        e => anyhow::anyhow!("{}: {e}", moe.display()),
    })?;
    let write = |dir: PathBuf, adapter: &TensorMap| -> Result<()> {
        let all = robofl_adapters::tensor_store::merged(adapter, &converted.head);
        save_adapter_tensors(&dir.join(ADAPTER_FILE), &all, &converted.kind, &ckpt.model_config)?;
        println!("wrote {}", dir.join(ADAPTER_FILE).display());
        Ok(())
    };
    write(out.join("global"), &converted.global)?;
    for (k, personal) in converted.personalized.iter().enumerate() {
        write(out.join(format!("client_{k}")), personal)?;
    }
    let rank = converted.rank;
    println!(
        "converted {} (method {}, round {}) with {} weights at rank {rank}",
        moe.display(),
        ckpt.method,
        ckpt.round,
        if weights == WeightsChoice::Pcea { "PCEA" } else { "uniform" }
    );
    Ok(())
}
