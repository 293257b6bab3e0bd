//! Adapter slotting (paper, Method §MoSAIC, "Adapter Slotting"):
//!
//! `(A_{m,k}, B_{m,k}) ← (A^loc_{m,k}, B^loc_{m,k})` at every adapted module m.
//!
//! Client k's upload overwrites slot k of every expert bank, bit for bit; nothing is
//! averaged, other slots and the routers are untouched.

use std::collections::BTreeSet;

use robofl_adapters::lowrank::LoraFactors;
use robofl_adapters::{HostTensor, ModulePath, Part, TensorMap};

use crate::messages::ClientId;

#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum SlotError {
    #[error("client {client}: upload has no LoRA factors for module '{module}'")]
    MissingModule { client: ClientId, module: String },
    #[error("client {client}: module '{module}' is not an expert module of the server")]
    UnknownModule { client: ClientId, module: String },
    #[error("client {client}: '{key}' has shape {found:?}, slot expects {expected:?}")]
    Shape { client: ClientId, key: String, expected: Vec<usize>, found: Vec<usize> },
    #[error("client {client} has no slot: the server holds {experts} experts")]
    NoSlot { client: ClientId, experts: usize },
}

/// The modules whose `part` tensor is in `tensors`.
fn modules_with(tensors: &TensorMap, part: Part) -> BTreeSet<ModulePath> {
    tensors
        .keys()
        .filter_map(|k| ModulePath::parse_key(k))
        .filter(|(_, p)| *p == part)
        .map(|(m, _)| m)
        .collect()
}

/// Modules carrying a LoRA adapter in `tensors`.
pub fn lora_modules(tensors: &TensorMap) -> BTreeSet<ModulePath> {
    modules_with(tensors, Part::LoraA)
}

/// Modules carrying an expert bank in `tensors`.
pub fn expert_modules(tensors: &TensorMap) -> BTreeSet<ModulePath> {
    modules_with(tensors, Part::ExpertsA)
}

/// E of the expert bank at `module`.
pub fn expert_count(experts: &TensorMap, module: ModulePath) -> Option<usize> {
    experts.get(&module.key(Part::ExpertsA)).and_then(|a| a.shape.first().copied())
}

fn slice_len(t: &HostTensor) -> usize {
    t.shape[1..].iter().product()
}

/// Expert `slot`'s factors at `module`.
pub fn slot_factors(experts: &TensorMap, module: ModulePath, slot: usize) -> Option<LoraFactors> {
    let a = experts.get(&module.key(Part::ExpertsA))?;
    let b = experts.get(&module.key(Part::ExpertsB))?;
    if slot >= a.shape[0] || slot >= b.shape[0] {
        return None;
    }
    let take = |t: &HostTensor| {
        let n = slice_len(t);
        HostTensor::new(t.shape[1..].to_vec(), t.data[slot * n..(slot + 1) * n].to_vec())
    };
    Some(LoraFactors { a: take(a), b: take(b) })
}

/// Overwrite slot `client` of every expert bank in `experts` with the client's LoRA
/// factors. Everything is checked before anything is written: on error `experts` is
/// unchanged.
pub fn install_slot(experts: &mut TensorMap, client: ClientId, upload: &TensorMap) -> Result<(), SlotError> {
    let server = expert_modules(experts);
    let uploaded = lora_modules(upload);
    let lora_part = |k: &String| matches!(ModulePath::parse_key(k), Some((_, Part::LoraA | Part::LoraB)));
    if let Some(key) = upload.keys().find(|k| !lora_part(k)) {
        return Err(SlotError::UnknownModule { client, module: key.clone() });
    }
    if let Some(m) = uploaded.difference(&server).next() {
        return Err(SlotError::UnknownModule { client, module: m.to_string() });
    }
    if let Some(m) = server.difference(&uploaded).next() {
        return Err(SlotError::MissingModule { client, module: m.to_string() });
    }
    let mut writes = Vec::new();
    for &module in &server {
        for (from, to) in [(Part::LoraA, Part::ExpertsA), (Part::LoraB, Part::ExpertsB)] {
            let key = module.key(from);
            let src = upload
                .get(&key)
                .ok_or_else(|| SlotError::MissingModule { client, module: module.to_string() })?;
            let dst = &experts[&module.key(to)];
            if client >= dst.shape[0] {
                return Err(SlotError::NoSlot { client, experts: dst.shape[0] });
            }
            if src.shape != dst.shape[1..] {
                return Err(SlotError::Shape {
                    client,
                    key,
                    expected: dst.shape[1..].to_vec(),
                    found: src.shape.clone(),
                });
            }
            writes.push((module.key(to), src));
        }
    }
    for (key, src) in writes {
        let dst = experts.get_mut(&key).expect("checked above");
        let n = slice_len(dst);
        dst.data[client * n..(client + 1) * n].copy_from_slice(&src.data);
    }
    Ok(())
}
