//! PEFT LoRA adapters both ways, in upstream module names.
//!
//! A PEFT directory holds `adapter_config.json` (`peft_type = "LORA"`, `r`, `lora_alpha`,
//! `lora_dropout`, `target_modules`, `modules_to_save`) and `adapter_model.safetensors`
//! with `base_model.model.{module}.lora_A.weight` `(r, d_in)` and `….lora_B.weight`
//! `(d_out, r)`, and the shared action head's weights under
//! `base_model.model.{module}.weight|bias` when it is a module to save. `{module}` is the
//! upstream name of the adapted projection, as [`super::checkpoint`] maps it
//! (`model.qwen3_vl_with_expert.act_expert.layers.3.self_attn.q_proj`), which is what
//! `peft.get_peft_model` on upstream's `QwenA1Policy` produces. PEFT's scale is
//! `lora_alpha / r`, robofl's `α / r`: the same adapter.

use std::collections::{BTreeMap, BTreeSet};
use std::path::{Path, PathBuf};

use robofl_adapters::tensor_store::{self, HostTensor, TensorMap};
use robofl_adapters::{AdapterKind, LoraConfig, ModulePath, Part};
use serde_json::{json, Value};

use super::checkpoint::{self, Destination};
use super::InternVlaA1;
use crate::config::{ModelConfig, ACTION_HEAD};
use robofl_data::atomic_file::write_atomically;

pub const CONFIG_FILE: &str = "adapter_config.json";
pub const WEIGHTS_FILE: &str = "adapter_model.safetensors";
const PEFT_PREFIX: &str = "base_model.model.";

#[derive(Debug, thiserror::Error)]
pub enum PeftError {
    #[error("{file}: {source}")]
    Io { file: PathBuf, source: std::io::Error },
    #[error("{file}: field '{field}': {message}")]
    Config { file: PathBuf, field: &'static str, message: String },
    #[error("{file}: {reason}")]
    Format { file: PathBuf, reason: String },
    #[error("{file}: the adapter does not fit the model: {}", checkpoint::describe_mismatch(&[], .unexpected, .misshaped))]
    Keys { file: PathBuf, unexpected: Vec<String>, misshaped: Vec<(String, Vec<usize>, Vec<usize>)> },
    #[error("model '{0}' has no [backbone] section: PEFT adapters are written for InternVLA-A1 only")]
    NotInternVla(String),
}

/// A LoRA adapter under our parameter names: factors of the modules it targets and,
/// optionally, the shared action head.
#[derive(Clone, Debug, PartialEq)]
pub struct PeftAdapter {
    pub lora: LoraConfig,
    pub tensors: TensorMap,
}

/// Upstream's module name of an adapted module.
pub fn upstream_module(path: ModulePath) -> String {
    let weight = checkpoint::upstream_name(&path.key(Part::BaseWeight)).expect("every adapted module maps");
    weight.trim_end_matches(".weight").to_string()
}

fn head_shapes(config: &ModelConfig) -> BTreeMap<String, Vec<usize>> {
    checkpoint::expected_shapes(config)
        .into_iter()
        .filter(|(k, _)| ACTION_HEAD.iter().any(|h| k.starts_with(&format!("{h}."))))
        .collect()
}

/// Our name and expected shape for every tensor an adapter of `lora` on `config` may hold.
fn adapter_shapes(config: &ModelConfig, rank: usize) -> BTreeMap<String, Vec<usize>> {
    let mut out = head_shapes(config);
    for m in config.adapted_modules() {
        out.insert(m.path.key(Part::LoraA), vec![rank, m.d_in]);
        out.insert(m.path.key(Part::LoraB), vec![m.d_out, rank]);
    }
    out
}

fn our_name(peft_key: &str) -> Option<String> {
    let name = peft_key.strip_prefix(PEFT_PREFIX)?;
    for (suffix, part) in [(".lora_A.weight", Part::LoraA), (".lora_B.weight", Part::LoraB)] {
        if let Some(module) = name.strip_suffix(suffix) {
            let Destination::Parameter(base) = checkpoint::destination(&format!("{module}.weight")) else {
                return None;
            };
            let path: ModulePath = base.strip_suffix(".base.weight")?.parse().ok()?;
            return Some(path.key(part));
        }
    }
    match checkpoint::destination(name) {
        Destination::Parameter(ours) if ACTION_HEAD.iter().any(|h| ours.starts_with(&format!("{h}."))) => {
            Some(ours)
        }
        _ => None,
    }
}

fn peft_name(ours: &str) -> Option<String> {
    for part in [Part::LoraA, Part::LoraB] {
        if let Some(module) = ours.strip_suffix(&format!(".{}", part.suffix())) {
            let path: ModulePath = module.parse().ok()?;
            let tag = if part == Part::LoraA { "lora_A" } else { "lora_B" };
            return Some(format!("{PEFT_PREFIX}{}.{tag}.weight", upstream_module(path)));
        }
    }
    checkpoint::upstream_name(ours).map(|u| format!("{PEFT_PREFIX}{u}"))
}

/// Writes `adapter` as a PEFT directory for upstream's model of `config` (files written to
/// temporaries and renamed).
pub fn write(dir: &Path, adapter: &PeftAdapter, config: &ModelConfig) -> Result<(), PeftError> {
    if config.backbone.is_none() {
        return Err(PeftError::NotInternVla(config.name.clone()));
    }
    check_tensors(dir, &adapter.tensors, config, adapter.lora.rank)?;
    let io = |file: PathBuf| move |source| PeftError::Io { file: file.clone(), source };
    std::fs::create_dir_all(dir).map_err(io(dir.to_path_buf()))?;
    let mut targets = BTreeSet::new();
    let mut heads = BTreeSet::new();
    let mut renamed = TensorMap::new();
    for (ours, tensor) in &adapter.tensors {
        let name = peft_name(ours).expect("checked above");
        let module = name.trim_start_matches(PEFT_PREFIX);
        if let Some(m) = module.strip_suffix(".lora_A.weight").or(module.strip_suffix(".lora_B.weight")) {
            targets.insert(m.to_string());
        } else {
            heads.insert(module.rsplit_once('.').map_or(module, |(m, _)| m).to_string());
        }
        renamed.insert(name, tensor.clone());
    }
    let config_json = json!({
        "peft_type": "LORA",
        "task_type": null,
        "base_model_name_or_path": null,
        "r": adapter.lora.rank,
        "lora_alpha": adapter.lora.alpha,
        "lora_dropout": adapter.lora.dropout,
        "target_modules": targets,
        "modules_to_save": if heads.is_empty() { Value::Null } else { json!(heads) },
        "bias": "none",
        "fan_in_fan_out": false,
        "use_rslora": false,
        "use_dora": false,
        "init_lora_weights": true,
        "inference_mode": true,
        "rank_pattern": {},
        "alpha_pattern": {},
    });
    let weights = dir.join(WEIGHTS_FILE);
    tensor_store::save(&weights, &renamed, &BTreeMap::from([("format".to_string(), "pt".to_string())]))
        .map_err(|e| PeftError::Format { file: weights.clone(), reason: e.to_string() })?;
    let config_file = dir.join(CONFIG_FILE);
    let text = serde_json::to_string_pretty(&config_json).expect("json serializes");
    write_atomically(&config_file, text.as_bytes()).map_err(io(config_file.clone()))?;
    Ok(())
}

fn check_tensors(
    file: &Path,
    tensors: &TensorMap,
    config: &ModelConfig,
    rank: usize,
) -> Result<(), PeftError> {
    let shapes = adapter_shapes(config, rank);
    let mut unexpected = Vec::new();
    let mut misshaped = Vec::new();
    for (k, t) in tensors {
        match shapes.get(k) {
            None => unexpected.push(k.clone()),
            Some(want) if want != &t.shape => misshaped.push((k.clone(), t.shape.clone(), want.clone())),
            Some(_) => {}
        }
    }
    if unexpected.is_empty() && misshaped.is_empty() {
        return Ok(());
    }
    Err(PeftError::Keys { file: file.to_path_buf(), unexpected, misshaped })
}

/// Reads a PEFT directory written for upstream's model of `config`.
pub fn read(dir: &Path, config: &ModelConfig) -> Result<PeftAdapter, PeftError> {
    if config.backbone.is_none() {
        return Err(PeftError::NotInternVla(config.name.clone()));
    }
    let config_file = dir.join(CONFIG_FILE);
    let text = std::fs::read_to_string(&config_file)
        .map_err(|source| PeftError::Io { file: config_file.clone(), source })?;
    let lora = read_config(&config_file, &text, config)?;
    let weights = dir.join(WEIGHTS_FILE);
    // peft saves in the model's dtype: F32, BF16 or F16, widened and checked finite here.
    let stored = checkpoint::read_widened(&weights, |_| true)
        .map_err(|e| PeftError::Format { file: weights.clone(), reason: e.to_string() })?;
    let shapes = adapter_shapes(config, lora.rank);
    let mut unexpected = Vec::new();
    let mut misshaped = Vec::new();
    let mut tensors = TensorMap::new();
    for (key, tensor) in stored {
        let Some(ours) = our_name(&key) else {
            unexpected.push(key);
            continue;
        };
        let want = &shapes[&ours];
        if want != &tensor.shape {
            misshaped.push((key, tensor.shape, want.clone()));
            continue;
        }
        tensors.insert(ours, tensor);
    }
    if !(unexpected.is_empty() && misshaped.is_empty()) {
        return Err(PeftError::Keys { file: weights, unexpected, misshaped });
    }
    // A module's factors come in pairs.
    for key in tensors.keys() {
        for (this, other) in [(Part::LoraA, Part::LoraB), (Part::LoraB, Part::LoraA)] {
            if let Some(module) = key.strip_suffix(&format!(".{}", this.suffix())) {
                let pair = format!("{module}.{}", other.suffix());
                if !tensors.contains_key(&pair) {
                    return Err(PeftError::Format {
                        file: weights,
                        reason: format!(
                            "{} has {} but not {}",
                            peft_name(key).unwrap_or_default(),
                            this.suffix(),
                            other.suffix()
                        ),
                    });
                }
            }
        }
    }
    Ok(PeftAdapter { lora, tensors })
}

fn read_config(file: &Path, text: &str, model: &ModelConfig) -> Result<LoraConfig, PeftError> {
    let bad =
        |field: &'static str, message: String| PeftError::Config { file: file.to_path_buf(), field, message };
    let value: Value = serde_json::from_str(text)
        .map_err(|e| PeftError::Format { file: file.to_path_buf(), reason: format!("not JSON: {e}") })?;
    let field = |name: &str| value.get(name).filter(|v| !v.is_null());
    match field("peft_type").and_then(Value::as_str) {
        Some("LORA") => {}
        other => return Err(bad("peft_type", format!("{other:?}: only LORA adapters are read"))),
    }
    for flag in ["use_rslora", "use_dora", "fan_in_fan_out", "lora_bias"] {
        if field(flag).and_then(Value::as_bool).unwrap_or(false) {
            return Err(bad(flag, "true is not supported (plain LoRA, PyTorch layout)".into()));
        }
    }
    for pattern in ["rank_pattern", "alpha_pattern"] {
        if field(pattern).and_then(Value::as_object).is_some_and(|m| !m.is_empty()) {
            return Err(bad(pattern, "per-module ranks or alphas are not supported".into()));
        }
    }
    if let Some(b) = field("bias").and_then(Value::as_str).filter(|b| *b != "none") {
        return Err(bad("bias", format!("'{b}': only 'none' is supported")));
    }
    let rank = field("r")
        .and_then(Value::as_u64)
        .ok_or_else(|| bad("r", "must be a positive integer".into()))? as usize;
    let alpha = field("lora_alpha")
        .and_then(Value::as_f64)
        .ok_or_else(|| bad("lora_alpha", "must be a number".into()))? as f32;
    let dropout = field("lora_dropout")
        .map_or(Some(0.0), Value::as_f64)
        .ok_or_else(|| bad("lora_dropout", "must be a number".into()))? as f32;
    let lora = LoraConfig { rank, alpha, dropout };
    lora.check(model.narrowest_adapted_width()).map_err(|e| {
        let name: &'static str = match e {
            robofl_adapters::LoraConfigError::Rank { .. } => "r",
            robofl_adapters::LoraConfigError::Alpha(_) => "lora_alpha",
            robofl_adapters::LoraConfigError::Dropout(_) => "lora_dropout",
        };
        bad(name, e.to_string())
    })?;
    Ok(lora)
}

/// `model` with `adapter` attached: LoRA on every adapted module (modules the adapter does
/// not target keep a fresh LoRA whose `B = 0`, so they add nothing), the adapter's
/// factors and action head applied.
pub fn attach(model: InternVlaA1, adapter: &PeftAdapter, seed: u64) -> Result<InternVlaA1, String> {
    let model = model.with_adapters(&AdapterKind::Lora(adapter.lora.clone()), seed);
    tensor_store::apply(model, &adapter.tensors, |_| false).map_err(|e| e.to_string())
}

/// The LoRA factors and action head of `model` (what [`write`] exports).
pub fn collect(model: &InternVlaA1, lora: &LoraConfig) -> PeftAdapter {
    let tensors = tensor_store::collect(model, |k| {
        k.ends_with(Part::LoraA.suffix())
            || k.ends_with(Part::LoraB.suffix())
            || ACTION_HEAD.iter().any(|h| k.starts_with(&format!("{h}.")))
    });
    PeftAdapter {
        lora: lora.clone(),
        tensors: tensors.into_iter().map(|(k, t)| (k, HostTensor::new(t.shape, t.data))).collect(),
    }
}

pub const ROUTER_FILE: &str = "router.safetensors";
pub const BANK_FILE: &str = "expert_bank.json";

/// Writes a MoSAIC expert bank as one PEFT adapter per expert (`expert_{e}/`, each with
/// the shared action head as modules to save, so each loads alone onto upstream's
/// model), the routers as `router.safetensors` under `{upstream module}.router.weight`
/// (and `.router.expert_gate` for the dual gate), and `expert_bank.json` describing the
/// bank (experts, top_k, gating, rank, alpha).
pub fn write_expert_bank(
    dir: &Path,
    tensors: &TensorMap,
    kind: &AdapterKind,
    config: &ModelConfig,
) -> Result<(), PeftError> {
    let AdapterKind::Experts { lora, experts, top_k, gating, .. } = kind else {
        return Err(PeftError::Format { file: dir.to_path_buf(), reason: "not an expert bank".into() });
    };
    if config.backbone.is_none() {
        return Err(PeftError::NotInternVla(config.name.clone()));
    }
    let io = |file: &Path| {
        let file = file.to_path_buf();
        move |source| PeftError::Io { file: file.clone(), source }
    };
    let head: TensorMap = tensors
        .iter()
        .filter(|(k, _)| ACTION_HEAD.iter().any(|h| k.starts_with(&format!("{h}."))))
        .map(|(k, t)| (k.clone(), t.clone()))
        .collect();
    let mut routers = TensorMap::new();
    let mut per_expert: Vec<TensorMap> = vec![head; *experts];
    for m in config.adapted_modules() {
        let bank = [(Part::ExpertsA, Part::LoraA), (Part::ExpertsB, Part::LoraB)];
        for (stacked, single) in bank {
            let key = m.path.key(stacked);
            let t = tensors.get(&key).ok_or_else(|| PeftError::Keys {
                file: dir.to_path_buf(),
                unexpected: vec![],
                misshaped: vec![(key.clone(), vec![], vec![*experts])],
            })?;
            if t.shape.first() != Some(experts) {
                return Err(PeftError::Keys {
                    file: dir.to_path_buf(),
                    unexpected: vec![],
                    misshaped: vec![(key, t.shape.clone(), vec![*experts])],
                });
            }
            let each = t.data.len() / experts;
            for (e, slot) in per_expert.iter_mut().enumerate() {
                let values = t.data[e * each..(e + 1) * each].to_vec();
                slot.insert(m.path.key(single), HostTensor::new(t.shape[1..].to_vec(), values));
            }
        }
        let module = upstream_module(m.path);
        for (part, suffix) in [(Part::Router, "router.weight"), (Part::ExpertGate, "router.expert_gate")] {
            if let Some(t) = tensors.get(&m.path.key(part)) {
                routers.insert(format!("{module}.{suffix}"), t.clone());
            }
        }
    }
    std::fs::create_dir_all(dir).map_err(io(dir))?;
    for (e, expert) in per_expert.into_iter().enumerate() {
        write(
            &dir.join(format!("expert_{e}")),
            &PeftAdapter { lora: lora.clone(), tensors: expert },
            config,
        )?;
    }
    let router_file = dir.join(ROUTER_FILE);
    tensor_store::save(&router_file, &routers, &BTreeMap::new())
        .map_err(|e| PeftError::Format { file: router_file.clone(), reason: e.to_string() })?;
    let bank = json!({
        "experts": experts,
        "top_k": top_k,
        "gating": serde_json::to_value(gating).expect("gating serializes"),
        "r": lora.rank,
        "lora_alpha": lora.alpha,
        "expert_dirs": (0..*experts).map(|e| format!("expert_{e}")).collect::<Vec<_>>(),
    });
    let bank_file = dir.join(BANK_FILE);
    write_atomically(&bank_file, serde_json::to_string_pretty(&bank).expect("json").as_bytes())
        .map_err(io(&bank_file))?;
    Ok(())
}
