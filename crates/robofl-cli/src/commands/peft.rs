//! `robofl export --peft` and `robofl import --peft`: LoRA adapters of InternVLA-A1 as
//! PEFT adapter directories in upstream module names (docs/internvla.md).

use std::path::PathBuf;

use anyhow::{bail, Result};
use robofl_adapters::{tensor_store, AdapterKind};
use robofl_federation::moe_checkpoint::MoeCheckpoint;
use robofl_model::checkpoint::{read_adapter, save_adapter_tensors};
use robofl_model::internvla::peft::{self, PeftAdapter};
use robofl_model::model::{is_action_head_path, is_adapter_path};
use robofl_model::ModelConfig;

/// Write a trained adapter (or every expert of a MoSAIC checkpoint) as PEFT adapters.
#[derive(clap::Args)]
#[command(group(clap::ArgGroup::new("source").required(true).args(["adapter", "moe"])))]
pub struct ExportArgs {
    /// The PEFT directory to write (adapter_config.json, adapter_model.safetensors); for
    /// --moe, one expert_<e>/ per expert plus router.safetensors and expert_bank.json.
    #[arg(long)]
    peft: PathBuf,
    /// A robofl adapter.safetensors (one LoRA) of an InternVLA-A1 model.
    #[arg(long)]
    adapter: Option<PathBuf>,
    /// A server_moe.safetensors (expert bank and routers) of an InternVLA-A1 model.
    #[arg(long)]
    moe: Option<PathBuf>,
}

/// Read a PEFT LoRA adapter made for upstream's model into a robofl adapter file.
#[derive(clap::Args)]
pub struct ImportArgs {
    /// The PEFT directory (adapter_config.json, adapter_model.safetensors).
    #[arg(long)]
    peft: PathBuf,
    /// Model sizes: a preset or a TOML file with a [backbone] section.
    #[arg(long, default_value = "internvla-a1-3b")]
    model: String,
    /// The robofl adapter file to write.
    #[arg(long)]
    out: PathBuf,
}

pub fn export(args: ExportArgs) -> Result<()> {
    if let Some(file) = &args.adapter {
        let (tensors, kind, config) = read_adapter(file)?;
        let AdapterKind::Lora(lora) = kind else {
            bail!(
                "{}: holds a {kind:?} adapter; PEFT export takes one LoRA (use --moe for expert banks)",
                file.display()
            );
        };
        let tensors = tensor_store::filtered(&tensors, |k| is_adapter_path(k) || is_action_head_path(k));
        peft::write(&args.peft, &PeftAdapter { lora, tensors }, &config)?;
        println!("wrote PEFT adapter {}", args.peft.display());
    } else if let Some(file) = &args.moe {
        let ckpt = MoeCheckpoint::load(file)?;
        peft::write_expert_bank(&args.peft, &ckpt.tensors, &ckpt.adapter_kind, &ckpt.model_config)?;
        println!(
            "wrote the expert bank of {} as PEFT adapters under {}",
            file.display(),
            args.peft.display()
        );
    }
    Ok(())
}

pub fn import(args: ImportArgs) -> Result<()> {
    let config = ModelConfig::load(&args.model)?;
    let adapter = peft::read(&args.peft, &config)?;
    save_adapter_tensors(&args.out, &adapter.tensors, &AdapterKind::Lora(adapter.lora.clone()), &config)?;
    println!(
        "wrote {} ({} tensors, r = {}, alpha = {})",
        args.out.display(),
        adapter.tensors.len(),
        adapter.lora.rank,
        adapter.lora.alpha
    );
    Ok(())
}
