//! `robofl parity`: run the InternVLA-A1 port on an upstream checkpoint and write its
//! named intermediates, to compare against upstream PyTorch on the same inputs.

use std::path::PathBuf;

use anyhow::{bail, Context, Result};
use robofl_adapters::AdapterKind;
use robofl_data::atomic_file::write_atomically;
use robofl_model::internvla::parity::{self, Output};
use robofl_model::internvla::peft;
use robofl_model::internvla::{checkpoint, InternVlaA1};
use robofl_model::ModelConfig;

/// Run one training forward and one sampling of an upstream InternVLA-A1 checkpoint on
/// given inputs and write every named intermediate (docs/internvla.md).
#[derive(clap::Args)]
pub struct ParityArgs {
    /// Upstream checkpoint directory (model.safetensors, or shards with their index).
    #[arg(long)]
    base: PathBuf,
    /// Model sizes: a preset or a TOML file with a [backbone] section.
    #[arg(long, default_value = "internvla-a1-3b")]
    model: String,
    /// Inputs: a safetensors file with the documented names.
    #[arg(long)]
    inputs: PathBuf,
    /// Where to write the intermediates (safetensors).
    #[arg(long)]
    out: PathBuf,
    /// A PEFT LoRA adapter (upstream module names) to attach first.
    #[arg(long)]
    peft: Option<PathBuf>,
    /// How the frozen base is held: f32, or bf16 (the checkpoint's bf16 matrices kept as
    /// stored and widened per product; the intermediates are the same).
    #[arg(long, default_value = "f32")]
    base_storage: checkpoint::BaseStorage,
    /// Upstream's intermediates for the same inputs: print each tensor's relative error
    /// and fail when one exceeds --tolerance.
    #[arg(long)]
    expected: Option<PathBuf>,
    /// Largest accepted `max |ours − upstream| / max |upstream|` per tensor.
    #[arg(long, default_value_t = 1e-4, value_parser = super::flags::positive_f32)]
    tolerance: f32,
}

pub fn parity(args: ParityArgs) -> Result<()> {
    let config = ModelConfig::load(&args.model)?;
    if config.backbone.is_none() {
        bail!(
            "--model {}: no [backbone] section, so it describes the stand-in model, not InternVLA-A1",
            args.model
        );
    }
    let expected = args.expected.as_deref().map(parity::read_outputs).transpose()?;
    checkpoint::check(&config, &args.base)?;
    let device = robofl_model::default_device();
    let model = InternVlaA1::new(&config, &AdapterKind::None, 0, &device)?;
    let mut model = checkpoint::load_stored(model, &args.base, args.base_storage)?;
    if let Some(dir) = &args.peft {
        let adapter = peft::read(dir, &config)?;
        model = peft::attach(model, &adapter, 0).map_err(|e| anyhow::anyhow!("{}: {e}", dir.display()))?;
    }
    let outputs = parity::run(&model, &args.inputs, &device)?;
    let bytes = parity::to_bytes(&outputs).map_err(anyhow::Error::msg)?;
    write_atomically(&args.out, &bytes).with_context(|| format!("{}", args.out.display()))?;
    println!("wrote {} intermediates to {}", outputs.len(), args.out.display());
    let Some(expected) = expected else { return Ok(()) };
    let mut failures = Vec::new();
    for (name, want) in &expected {
        let Some(got) = outputs.get(name) else {
            failures.push(format!("{name}: robofl computes no such intermediate"));
            continue;
        };
        if got.shape() != want.shape() {
            failures.push(format!("{name}: shape {:?}, upstream {:?}", got.shape(), want.shape()));
            continue;
        }
        let error = match (got, want) {
            (Output::Float { values: a, .. }, Output::Float { values: b, .. }) => {
                parity::relative_error(a, b)
            }
            (Output::Int { values: a, .. }, Output::Int { values: b, .. }) if a == b => 0.0,
            _ => f32::INFINITY,
        };
        println!("{name:<28} {error:.2e}");
        if error > args.tolerance {
            failures.push(format!("{name}: relative error {error:.2e}"));
        }
    }
    if !failures.is_empty() {
        bail!(
            "{} of {} intermediates differ from upstream beyond {:e}: {}",
            failures.len(),
            expected.len(),
            args.tolerance,
            failures.join("; ")
        );
    }
    println!("all {} intermediates within {:e} of upstream", expected.len(), args.tolerance);
    Ok(())
}
