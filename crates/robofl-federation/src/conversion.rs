//! Global adapter conversion and personalized redistribution (paper, Method §MoSAIC,
//! "Global Adapter Conversion", "Personalized Adapter Redistribution", and §PCEA):
//!
//! `ΔW^glob_m = Π_r(Σ_e w̃_{m,e} ΔW^srv_{m,e})`,
//! `ΔW^init_{m,k} = Π_r(½ ΔW^srv_{m,k} + ½ ΔW^glob_m)`,
//!
//! with `ΔW_e = γ B_e A_e` and `Π_r` the rank-r truncated SVD computed from the stacked
//! factors ([`robofl_adapters::lowrank`]); the dense `d_out × d_in` matrix is never
//! formed. Vanilla MoSAIC converts with uniform weights.

use robofl_adapters::lowrank::{weighted_rank_projection, LoraFactors, LowRankError};
use robofl_adapters::pcea::{uniform_weights, PceaWeights};
use robofl_adapters::{ModulePath, Part, TensorMap};

use rayon::prelude::*;

use crate::slot::{expert_count, expert_modules, slot_factors};

/// How experts are weighted into the global adapter.
#[derive(Clone, Debug)]
pub enum ConversionWeights {
    /// `1/E` everywhere (vanilla MoSAIC).
    Uniform,
    /// PCEA's `w̃` per matched triplet, `w̄` for eligible unobserved ones, uniform for the
    /// unmatched state projection.
    Pcea(PceaWeights),
}

impl ConversionWeights {
    pub fn for_module(&self, module: ModulePath, experts: usize) -> Vec<f64> {
        match (self, module.triplet()) {
            (ConversionWeights::Pcea(w), Some((triplet, _))) => w.for_triplet(&triplet).to_vec(),
            _ => uniform_weights(experts),
        }
    }
}

#[derive(Debug, PartialEq, thiserror::Error)]
pub enum ConversionError {
    #[error("module '{module}': {source}")]
    LowRank { module: String, source: LowRankError },
    #[error("module '{module}': expert factors are missing")]
    Missing { module: String },
    #[error("module '{module}': {weights} conversion weights for {experts} experts")]
    Weights { module: String, weights: usize, experts: usize },
    #[error("tensor '{key}' belongs to no expert bank of an adapted module")]
    UnknownTensor { key: String },
    #[error("PCEA evidence names triplet '{triplet}', which no expert bank of the checkpoint belongs to")]
    UnknownTriplet { triplet: String },
}

/// Every tensor must belong to an expert bank, and PCEA's evidence may only name
/// triplets of those banks: a stray name is a mismatched checkpoint, never a silent
/// fallback to uniform or `w̄` weights.
fn check_names(experts: &TensorMap, weights: &ConversionWeights) -> Result<(), ConversionError> {
    let bank_part = |k: &String| {
        matches!(
            ModulePath::parse_key(k),
            Some((
                _,
                Part::ExpertsA | Part::ExpertsB | Part::Router | Part::ExpertGate | Part::RouterContext
            ))
        )
    };
    if let Some(key) = experts.keys().find(|k| !bank_part(k)) {
        return Err(ConversionError::UnknownTensor { key: key.clone() });
    }
    if let ConversionWeights::Pcea(w) = weights {
        let triplets: std::collections::BTreeSet<String> =
            expert_modules(experts).into_iter().filter_map(|m| m.triplet()).map(|(t, _)| t).collect();
        if let Some(t) = w.triplets.keys().find(|t| !triplets.contains(*t)) {
            return Err(ConversionError::UnknownTriplet { triplet: t.clone() });
        }
    }
    Ok(())
}

fn insert(out: &mut TensorMap, module: ModulePath, f: LoraFactors) {
    out.insert(module.key(Part::LoraA), f.a);
    out.insert(module.key(Part::LoraB), f.b);
}

fn factors(adapter: &TensorMap, module: ModulePath) -> Option<LoraFactors> {
    Some(LoraFactors {
        a: adapter.get(&module.key(Part::LoraA))?.clone(),
        b: adapter.get(&module.key(Part::LoraB))?.clone(),
    })
}

/// `convert(module)` for every module, spread over the cores (modules are independent),
/// gathered in module order; the first failing module's error, in that order, is returned.
fn per_module(
    modules: Vec<ModulePath>,
    convert: impl Fn(ModulePath) -> Result<LoraFactors, ConversionError> + Sync,
) -> Result<TensorMap, ConversionError> {
    let converted: Vec<Result<LoraFactors, ConversionError>> =
        modules.par_iter().map(|m| convert(*m)).collect();
    let mut out = TensorMap::new();
    for (module, factors) in modules.into_iter().zip(converted) {
        insert(&mut out, module, factors?);
    }
    Ok(out)
}

/// The global adapter (LoRA keys) from the server's expert banks.
pub fn global_adapter(
    experts: &TensorMap,
    gamma: f64,
    rank: usize,
    weights: &ConversionWeights,
) -> Result<TensorMap, ConversionError> {
    check_names(experts, weights)?;
    per_module(expert_modules(experts).into_iter().collect(), |module| {
        let missing = || ConversionError::Missing { module: module.to_string() };
        let count = expert_count(experts, module).ok_or_else(missing)?;
        let w = weights.for_module(module, count);
        if w.len() != count {
            return Err(ConversionError::Weights {
                module: module.to_string(),
                weights: w.len(),
                experts: count,
            });
        }
        let slots: Vec<LoraFactors> = (0..count)
            .map(|e| slot_factors(experts, module, e).ok_or_else(missing))
            .collect::<Result<_, _>>()?;
        let terms: Vec<(f64, &LoraFactors)> = w.iter().copied().zip(slots.iter()).collect();
        weighted_rank_projection(&terms, gamma, rank)
            .map_err(|source| ConversionError::LowRank { module: module.to_string(), source })
    })
}

/// Client `slot`'s next starting adapter: `Π_r(½ ΔW^srv_k + ½ ΔW^glob)` per module.
pub fn personalized_adapter(
    experts: &TensorMap,
    global: &TensorMap,
    slot: usize,
    gamma: f64,
    rank: usize,
) -> Result<TensorMap, ConversionError> {
    per_module(expert_modules(experts).into_iter().collect(), |module| {
        let missing = || ConversionError::Missing { module: module.to_string() };
        let own = slot_factors(experts, module, slot).ok_or_else(missing)?;
        let glob = factors(global, module).ok_or_else(missing)?;
        weighted_rank_projection(&[(0.5, &own), (0.5, &glob)], gamma, rank)
            .map_err(|source| ConversionError::LowRank { module: module.to_string(), source })
    })
}

/// The whole conversion of one round: the global adapter, then every slot's
/// personalized adapter (`result.1[k]` is client k's).
pub fn convert_experts(
    experts: &TensorMap,
    gamma: f64,
    rank: usize,
    weights: &ConversionWeights,
) -> Result<(TensorMap, Vec<TensorMap>), ConversionError> {
    let global = global_adapter(experts, gamma, rank, weights)?;
    let slots =
        expert_modules(experts).into_iter().next().and_then(|m| expert_count(experts, m)).unwrap_or(0);
    let personalized = (0..slots)
        .map(|k| personalized_adapter(experts, &global, k, gamma, rank))
        .collect::<Result<Vec<_>, _>>()?;
    Ok((global, personalized))
}

/// Which weights convert a saved server MoE checkpoint ([`convert_checkpoint`]).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum CheckpointWeights {
    /// PCEA's path-consensus weights from the checkpoint's evidence.
    Pcea,
    /// 1/E (vanilla MoSAIC).
    Uniform,
}

/// A server MoE checkpoint converted offline: the global adapter and each slot's
/// personalized one, all of kind `kind`, each to be deployed with the checkpoint's head.
#[derive(Clone, Debug)]
pub struct ConvertedCheckpoint {
    pub rank: usize,
    pub kind: robofl_adapters::AdapterKind,
    pub global: TensorMap,
    pub personalized: Vec<TensorMap>,
    pub head: TensorMap,
}

#[derive(Debug, PartialEq, thiserror::Error)]
pub enum CheckpointConversionError {
    #[error("the checkpoint's adapter is not an expert bank")]
    NotExperts,
    #[error("rank {rank}: at most {narrowest} (the narrowest adapted module of the checkpoint's model)")]
    Rank { rank: usize, narrowest: usize },
    #[error("metadata 'evidence' is empty (the round ran without PCEA); convert with uniform weights")]
    NoEvidence,
    #[error(transparent)]
    Pcea(#[from] robofl_adapters::pcea::PceaError),
    #[error(transparent)]
    Conversion(#[from] ConversionError),
}

/// Convert `checkpoint`'s expert banks at `rank` (default: the experts' rank). Converted
/// factors of rank r keep the experts' `γ = α / r_expert`, so α scales with the rank.
pub fn convert_checkpoint(
    checkpoint: &crate::moe_checkpoint::MoeCheckpoint,
    rank: Option<usize>,
    weights: CheckpointWeights,
) -> Result<ConvertedCheckpoint, CheckpointConversionError> {
    use robofl_adapters::{AdapterKind, LoraConfig};
    // `MoeCheckpoint::load` refuses any other kind, but one built in memory may carry it.
    let AdapterKind::Experts { lora, .. } = &checkpoint.adapter_kind else {
        return Err(CheckpointConversionError::NotExperts);
    };
    let rank = rank.unwrap_or(lora.rank);
    let narrowest = checkpoint.model_config.narrowest_adapted_width();
    if rank == 0 || rank > narrowest {
        return Err(CheckpointConversionError::Rank { rank, narrowest });
    }
    let conversion = match weights {
        CheckpointWeights::Uniform => ConversionWeights::Uniform,
        CheckpointWeights::Pcea => match &checkpoint.evidence {
            Some(ev) => ConversionWeights::Pcea(robofl_adapters::pcea::pcea_weights(ev)?),
            None => return Err(CheckpointConversionError::NoEvidence),
        },
    };
    let (experts_only, head) = checkpoint.split();
    let (global, personalized) = convert_experts(&experts_only, lora.scale() as f64, rank, &conversion)?;
    let kind = AdapterKind::Lora(LoraConfig {
        rank,
        alpha: lora.alpha * rank as f32 / lora.rank as f32,
        dropout: lora.dropout,
    });
    Ok(ConvertedCheckpoint { rank, kind, global, personalized, head })
}
