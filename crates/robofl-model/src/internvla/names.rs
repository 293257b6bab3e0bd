//! The one mapping between upstream InternVLA-A1's parameter names (the state dict of its
//! `QwenA1Policy`, `model.qwen3_vl_with_expert.und_expert.model.visual.…`) and ours; the
//! table is documented in `docs/internvla.md`. Convolution kernels map to the linear maps
//! they are (same values, flattened shape).

use robofl_adapters::{ModulePath, Part, PathKind, Projection};

const UPSTREAM_PREFIX: &str = "model.";
const IGNORED_PREFIX: &str = "model.cosmos.";
const COSMOS_ENCODER: &str = "model.cosmos._enc_model.encoder.";
const COSMOS_QUANT: &str = "model.cosmos._enc_model.quant_conv.";
pub(crate) const TIED_EMBEDDING: [&str; 2] = [
    "model.qwen3_vl_with_expert.und_expert.model.language_model.embed_tokens.weight",
    "model.qwen3_vl_with_expert.und_expert.lm_head.weight",
];
/// Parameters of ours with the same name upstream (after `model.`).
const SAME_NAME: [&str; 9] = [
    "cosmos_in_proj",
    "downsample_conv",
    "upsample_conv",
    "cosmos_out_layer_norm",
    "cosmos_out_proj",
    "action_in_proj",
    "action_out_proj",
    "action_time_mlp_in",
    "action_time_mlp_out",
];
const VISION: &str = "model.qwen3_vl_with_expert.und_expert.model.visual.";
const UND_TEXT: &str = "model.qwen3_vl_with_expert.und_expert.model.language_model.";

/// Where an upstream tensor goes in our model.
#[derive(Clone, Debug, PartialEq, Eq)]
pub enum Destination {
    /// Our parameter path; convolution kernels are flattened to the linear map they are.
    Parameter(String),
    /// Read past on purpose (the Cosmos tokenizer).
    Ignored,
    /// Not a parameter of InternVLA-A1.
    Unknown,
}

/// Our name for upstream's `name`.
pub fn destination(name: &str) -> Destination {
    if let Some(rest) = name.strip_prefix(COSMOS_ENCODER) {
        if rest.starts_with("patcher.") {
            return Destination::Ignored;
        }
        return Destination::Parameter(format!(
            "cosmos.{}",
            rest.replace(".downsample.conv.", ".downsample.")
        ));
    }
    if let Some(rest) = name.strip_prefix(COSMOS_QUANT) {
        return Destination::Parameter(format!("cosmos.quant_conv.{rest}"));
    }
    if name.starts_with(IGNORED_PREFIX) {
        return Destination::Ignored;
    }
    let ours = if TIED_EMBEDDING.contains(&name) {
        Some("embed_tokens".to_string())
    } else if let Some(rest) = name.strip_prefix(VISION) {
        vision_name(rest)
    } else if let Some(rest) = name.strip_prefix(UND_TEXT) {
        text_name(rest, PathKind::Und)
    } else if let Some(rest) = name.strip_prefix("model.qwen3_vl_with_expert.gen_expert.") {
        text_name(rest, PathKind::Gen)
    } else if let Some(rest) = name.strip_prefix("model.qwen3_vl_with_expert.act_expert.") {
        text_name(rest, PathKind::Act)
    } else if let Some(rest) = name.strip_prefix(UPSTREAM_PREFIX) {
        head_name(rest)
    } else {
        None
    };
    ours.map_or(Destination::Unknown, Destination::Parameter)
}

/// Upstream's name for our parameter `ours` (the inverse of [`destination`]; the tied
/// embedding is named as upstream's files store it, `lm_head`).
pub fn upstream_name(ours: &str) -> Option<String> {
    if ours == "embed_tokens" {
        return Some(TIED_EMBEDDING[1].to_string());
    }
    upstream_guess(ours).filter(|c| destination(c) == Destination::Parameter(ours.to_string()))
}

/// Upstream's name for `ours` by rewriting it; [`upstream_name`] keeps it only when it maps
/// back.
fn upstream_guess(ours: &str) -> Option<String> {
    if let Some(rest) = ours.strip_prefix("cosmos.") {
        if let Some(field) = rest.strip_prefix("quant_conv.") {
            return Some(format!("{COSMOS_QUANT}{field}"));
        }
        return Some(format!("{COSMOS_ENCODER}{}", rest.replace(".downsample.", ".downsample.conv.")));
    }
    if let Some(rest) = ours.strip_prefix("vision.") {
        let rest = rest
            .replace("patch_embed.", "patch_embed.proj.")
            .replace("deepstack_mergers.", "deepstack_merger_list.")
            .replace(".fc1.", ".linear_fc1.")
            .replace(".fc2.", ".linear_fc2.");
        let in_block = |r: &str| {
            r.replace(".qkv.", ".attn.qkv.")
                .replace(".proj.", ".attn.proj.")
                .replace(".linear_fc", ".mlp.linear_fc")
        };
        let rest = if rest.starts_with("blocks.") { in_block(&rest) } else { rest };
        let rest = if rest == "pos_embed" { "pos_embed.weight".to_string() } else { rest };
        return Some(format!("{VISION}{rest}"));
    }
    for (norm, path) in [("und_norm.", "und"), ("gen_norm.", "gen"), ("act_norm.", "act")] {
        if let Some(rest) = ours.strip_prefix(norm) {
            return Some(format!("{}norm.{rest}", text_root(path)));
        }
    }
    if let Some(rest) = ours.strip_prefix("layers.") {
        let (layer, rest) = rest.split_once('.')?;
        let (path, rest) = rest.split_once('.')?;
        let sub = rest
            .replace("input_norm.", "input_layernorm.")
            .replace("post_attention_norm.", "post_attention_layernorm.")
            .replace(".base.", ".");
        return Some(format!("{}layers.{layer}.{sub}", text_root(path)));
    }
    if let Some(rest) = ours.strip_prefix("state_proj.base.") {
        return Some(format!("{UPSTREAM_PREFIX}state_proj.{rest}"));
    }
    Some(format!("{UPSTREAM_PREFIX}{ours}"))
}

fn text_root(path: &str) -> String {
    match path {
        "und" => UND_TEXT.to_string(),
        other => format!("model.qwen3_vl_with_expert.{other}_expert."),
    }
}

fn vision_name(rest: &str) -> Option<String> {
    let linear = |r: &str| match r {
        "linear_fc1.weight" => Some("fc1.weight"),
        "linear_fc1.bias" => Some("fc1.bias"),
        "linear_fc2.weight" => Some("fc2.weight"),
        "linear_fc2.bias" => Some("fc2.bias"),
        "norm.weight" => Some("norm.weight"),
        "norm.bias" => Some("norm.bias"),
        _ => None,
    };
    let mapped = match rest {
        "patch_embed.proj.weight" => "patch_embed.weight".to_string(),
        "patch_embed.proj.bias" => "patch_embed.bias".to_string(),
        "pos_embed.weight" => "pos_embed".to_string(),
        _ => {
            if let Some(r) = rest.strip_prefix("merger.") {
                format!("merger.{}", linear(r)?)
            } else if let Some(r) = rest.strip_prefix("deepstack_merger_list.") {
                let (k, r) = r.split_once('.')?;
                format!("deepstack_mergers.{}.{}", k.parse::<usize>().ok()?, linear(r)?)
            } else if let Some(r) = rest.strip_prefix("blocks.") {
                let (i, r) = r.split_once('.')?;
                let sub = match r {
                    "norm1.weight" | "norm1.bias" | "norm2.weight" | "norm2.bias" => r.to_string(),
                    "attn.qkv.weight" | "attn.qkv.bias" | "attn.proj.weight" | "attn.proj.bias" => {
                        r.trim_start_matches("attn.").to_string()
                    }
                    "mlp.linear_fc1.weight"
                    | "mlp.linear_fc1.bias"
                    | "mlp.linear_fc2.weight"
                    | "mlp.linear_fc2.bias" => linear(r.trim_start_matches("mlp."))?.to_string(),
                    _ => return None,
                };
                format!("blocks.{}.{sub}", i.parse::<usize>().ok()?)
            } else {
                return None;
            }
        }
    };
    Some(format!("vision.{mapped}"))
}

fn text_name(rest: &str, path: PathKind) -> Option<String> {
    if rest == "norm.weight" {
        return Some(format!("{}_norm.weight", path.segment()));
    }
    let rest = rest.strip_prefix("layers.")?;
    let (layer, sub) = rest.split_once('.')?;
    let layer: usize = layer.parse().ok()?;
    let prefix = format!("layers.{layer}.{}", path.segment());
    let mapped = match sub {
        "input_layernorm.weight" => format!("{prefix}.input_norm.weight"),
        "post_attention_layernorm.weight" => format!("{prefix}.post_attention_norm.weight"),
        "self_attn.q_norm.weight" | "self_attn.k_norm.weight" => format!("{prefix}.{sub}"),
        _ => {
            let module = sub.strip_suffix(".weight")?;
            let projection = Projection::ALL.into_iter().find(|p| p.name() == module)?;
            ModulePath::layer(layer, path, projection).key(Part::BaseWeight)
        }
    };
    Some(mapped)
}

fn head_name(rest: &str) -> Option<String> {
    let (module, field) = rest.split_once('.')?;
    if !matches!(field, "weight" | "bias") {
        return None;
    }
    if module == "state_proj" {
        let part = if field == "weight" { Part::BaseWeight } else { Part::BaseBias };
        return Some(ModulePath::StateProj.key(part));
    }
    SAME_NAME.contains(&module).then(|| rest.to_string())
}
