//! The frozen base every method adapts: a checkpoint, or pretrained into `<run>/base/`
//! with every weight trainable on a noisier corpus (the pretrain-then-adapt protocol of
//! the paper's experiments, at the scale of this machine).

use std::path::{Path, PathBuf};

use burn::tensor::Device;
use robofl_adapters::init::derive_seed;
use robofl_adapters::AdapterKind;
use robofl_data::io::save_policy_io;
use robofl_model::checkpoint::{load_base, save_base, BASE_FILE};
use robofl_model::optim::OptimConfig;
use robofl_model::trainer::{fit, TrainConfig};
use robofl_model::{ModelConfig, TrainScope, WorldActionModel};

use crate::corpus::Corpus;
use crate::driver::Progress;
use crate::{RunConfig, RunError};

/// Where a run's base lives: `config.base.checkpoint`, or `<run>/base/` when it is empty.
pub fn base_dir(config: &RunConfig, run_dir: &Path) -> PathBuf {
    if config.base.checkpoint.is_empty() {
        run_dir.join("base")
    } else {
        PathBuf::from(&config.base.checkpoint)
    }
}

/// The base model: loaded from `config.base.checkpoint`, or from `<run>/base/` if an
/// earlier run pretrained it there, or pretrained there now.
pub fn base_model(
    config: &RunConfig,
    corpus: &Corpus,
    run_dir: &Path,
    device: &Device,
    progress: &mut dyn FnMut(Progress),
) -> Result<WorldActionModel, RunError> {
    let dir = base_dir(config, run_dir);
    let file = dir.join(BASE_FILE);
    if file.exists() {
        progress(Progress::Stage(format!("base: loading {}", file.display())));
        return Ok(load_base(&file, device)?);
    }
    if !config.base.checkpoint.is_empty() {
        return Err(RunError::Io {
            file,
            source: std::io::Error::new(std::io::ErrorKind::NotFound, "base checkpoint not found"),
        });
    }
    let b = &config.base;
    progress(Progress::Stage(format!(
        "base: pretraining {} steps (all weights, action noise {})",
        b.pretrain_steps, b.pretrain_noise
    )));
    let model_config = ModelConfig::load(&config.model)?;
    let demos =
        corpus.pretraining(b.pretrain_episodes, derive_seed(config.seed, "pretrain"), b.pretrain_noise);
    let model = WorldActionModel::new(&model_config, &AdapterKind::None, config.seed, device)
        .with_scope(TrainScope::Full);
    let optim = OptimConfig {
        lr: b.pretrain_lr,
        warmup_steps: b.pretrain_steps / 20,
        decay_steps: b.pretrain_steps,
        ..OptimConfig::default()
    };
    let train = TrainConfig::new(b.pretrain_steps, b.pretrain_batch_size, config.seed);
    let (model, _, _) = fit(model, demos, optim, &train, |_| {})?;
    std::fs::create_dir_all(&dir).map_err(|source| RunError::Io { file: dir.clone(), source })?;
    save_base(&file, &model)?;
    save_policy_io(&dir, corpus.io())?;
    Ok(load_base(&file, device)?)
}
