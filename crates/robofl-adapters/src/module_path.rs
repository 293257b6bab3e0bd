//! The one key of an adapted module (architecture: "a module path is the one key that
//! ties a linear in the model, its LoRA factors, its expert slots, its router, its
//! evidence and its tensors in a checkpoint together").
//!
//! A [`ModulePath`] is either a projection of one of the three paths of one layer,
//! `layers.{l}.{und|gen|act}.{self_attn.q_proj|…|mlp.down_proj}`, or the state projection
//! `state_proj`. Every tensor name of that module is the path plus a [`Part`] suffix
//! (`layers.3.act.self_attn.q_proj.lora.lora_a`), and the module's triplet (the same
//! layer and projection in the three paths, paper §FARD/§PCEA) and routing group (one
//! layer of one path) derive from it. Nothing else formats or parses these names.

use std::fmt;
use std::str::FromStr;

/// One of the model's three paths (paper, "Three-Path World-Action Architecture").
#[derive(Clone, Copy, Debug, PartialEq, Eq, PartialOrd, Ord, Hash)]
pub enum PathKind {
    /// Understanding: instruction and image patch tokens.
    Und,
    /// Generation: image-tokenizer latents.
    Gen,
    /// Action: the state token and the noisy action chunk.
    Act,
}

impl PathKind {
    pub const ALL: [PathKind; 3] = [PathKind::Und, PathKind::Gen, PathKind::Act];

    /// The path's module-path segment.
    pub const fn segment(self) -> &'static str {
        match self {
            PathKind::Und => "und",
            PathKind::Gen => "gen",
            PathKind::Act => "act",
        }
    }

    /// 0, 1, 2 for U, G, A (the order of `q^U, q^G, q^A`).
    pub const fn index(self) -> usize {
        self as usize
    }

    fn parse(segment: &str) -> Option<Self> {
        Self::ALL.into_iter().find(|p| p.segment() == segment)
    }
}

/// The adaptable projections of one path block, in module-path order.
#[derive(Clone, Copy, Debug, PartialEq, Eq, PartialOrd, Ord, Hash)]
pub enum Projection {
    Q,
    K,
    V,
    O,
    Gate,
    Up,
    Down,
}

impl Projection {
    pub const ALL: [Projection; 7] = [
        Projection::Q,
        Projection::K,
        Projection::V,
        Projection::O,
        Projection::Gate,
        Projection::Up,
        Projection::Down,
    ];

    /// The projection's field path inside a path block.
    pub const fn name(self) -> &'static str {
        match self {
            Projection::Q => "self_attn.q_proj",
            Projection::K => "self_attn.k_proj",
            Projection::V => "self_attn.v_proj",
            Projection::O => "self_attn.o_proj",
            Projection::Gate => "mlp.gate_proj",
            Projection::Up => "mlp.up_proj",
            Projection::Down => "mlp.down_proj",
        }
    }

    fn parse(name: &str) -> Option<Self> {
        Self::ALL.into_iter().find(|p| p.name() == name)
    }
}

/// The state projection's module path.
pub const STATE_PROJ: &str = "state_proj";

/// An adapted module of the model.
#[derive(Clone, Copy, Debug, PartialEq, Eq, PartialOrd, Ord, Hash)]
pub enum ModulePath {
    /// `layers.{layer}.{path}.{projection}`.
    Layer { layer: usize, path: PathKind, projection: Projection },
    /// `state_proj`: the action path's state token; it has no U/G partners.
    StateProj,
}

/// A tensor of an adapted module, by its suffix after the module path.
#[derive(Clone, Copy, Debug, PartialEq, Eq, PartialOrd, Ord, Hash)]
pub enum Part {
    /// The frozen base weight `W⁰`, `(d_out, d_in)`.
    BaseWeight,
    BaseBias,
    /// LoRA `A`, `(r, d_in)`.
    LoraA,
    /// LoRA `B`, `(d_out, r)`.
    LoraB,
    /// Expert bank `A`, `(E, r, d_in)`.
    ExpertsA,
    /// Expert bank `B`, `(E, d_out, r)`.
    ExpertsB,
    /// Router `W_r`, `(E, d_in)`.
    Router,
    /// The dual gate's per-expert thresholds `g`, `(E,)` (FedVLA-style).
    ExpertGate,
    /// A router's weight on the sample's task evidence `W_c`, `(E, d_context)` (routers
    /// that read it only).
    RouterContext,
}

impl Part {
    pub const ALL: [Part; 9] = [
        Part::BaseWeight,
        Part::BaseBias,
        Part::LoraA,
        Part::LoraB,
        Part::ExpertsA,
        Part::ExpertsB,
        Part::Router,
        Part::ExpertGate,
        Part::RouterContext,
    ];

    /// The field path of this tensor inside an adapted linear.
    pub const fn suffix(self) -> &'static str {
        match self {
            Part::BaseWeight => "base.weight",
            Part::BaseBias => "base.bias",
            Part::LoraA => "lora.lora_a",
            Part::LoraB => "lora.lora_b",
            Part::ExpertsA => "experts.lora_a",
            Part::ExpertsB => "experts.lora_b",
            Part::Router => "experts.router.weight",
            Part::ExpertGate => "experts.router.expert_gate",
            Part::RouterContext => "experts.router.context",
        }
    }

    /// LoRA factors, expert factors, routers and gates: what adaptation trains.
    pub fn is_adapter(self) -> bool {
        !matches!(self, Part::BaseWeight | Part::BaseBias)
    }
}

#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("'{given}' names no adapted module (expected `layers.L.{{und|gen|act}}.{{self_attn.q_proj|…|mlp.down_proj}}` or `{STATE_PROJ}`)")]
pub struct ModulePathError {
    pub given: String,
}

impl ModulePath {
    pub const fn layer(layer: usize, path: PathKind, projection: Projection) -> Self {
        ModulePath::Layer { layer, path, projection }
    }

    /// The path this module belongs to (the state projection feeds the action path).
    pub fn path(self) -> PathKind {
        match self {
            ModulePath::Layer { path, .. } => path,
            ModulePath::StateProj => PathKind::Act,
        }
    }

    /// The full name of one of this module's tensors.
    pub fn key(self, part: Part) -> String {
        format!("{self}.{}", part.suffix())
    }

    /// The module and part a tensor name belongs to; `None` for tensors outside adapted
    /// modules (embeddings, norms, the action head).
    pub fn parse_key(key: &str) -> Option<(ModulePath, Part)> {
        Part::ALL.into_iter().find_map(|part| {
            let module = key.strip_suffix(part.suffix())?.strip_suffix('.')?;
            Some((module.parse().ok()?, part))
        })
    }

    /// Whether `key` is an adapter tensor (LoRA, experts, router, gate) of some module.
    pub fn is_adapter_key(key: &str) -> bool {
        Self::parse_key(key).is_some_and(|(_, part)| part.is_adapter())
    }

    /// The module's triplet (the same layer and projection in U, G and A, written
    /// `layers.{l}.{projection}`) and its path; `None` for the state projection, which
    /// has no partners.
    pub fn triplet(self) -> Option<(String, PathKind)> {
        match self {
            ModulePath::Layer { layer, path, projection } => {
                Some((format!("layers.{layer}.{}", projection.name()), path))
            }
            ModulePath::StateProj => None,
        }
    }

    /// Where routing statistics of this module are gathered: its layer and path
    /// (`layers.3.act`); the state projection is a group of its own.
    pub fn routing_group(self) -> String {
        match self {
            ModulePath::Layer { layer, path, .. } => format!("layers.{layer}.{}", path.segment()),
            ModulePath::StateProj => STATE_PROJ.to_string(),
        }
    }
}

impl fmt::Display for ModulePath {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            ModulePath::Layer { layer, path, projection } => {
                write!(f, "layers.{layer}.{}.{}", path.segment(), projection.name())
            }
            ModulePath::StateProj => f.write_str(STATE_PROJ),
        }
    }
}

impl FromStr for ModulePath {
    type Err = ModulePathError;

    fn from_str(s: &str) -> Result<Self, Self::Err> {
        if s == STATE_PROJ {
            return Ok(ModulePath::StateProj);
        }
        let err = || ModulePathError { given: s.to_string() };
        let rest = s.strip_prefix("layers.").ok_or_else(err)?;
        let (layer, rest) = rest.split_once('.').ok_or_else(err)?;
        let (path, projection) = rest.split_once('.').ok_or_else(err)?;
        // Decimal digits only: "+3" or "03" would name the same layer twice.
        if layer.is_empty()
            || !layer.bytes().all(|b| b.is_ascii_digit())
            || (layer.len() > 1 && layer.starts_with('0'))
        {
            return Err(err());
        }
        Ok(ModulePath::Layer {
            layer: layer.parse().map_err(|_| err())?,
            path: PathKind::parse(path).ok_or_else(err)?,
            projection: Projection::parse(projection).ok_or_else(err)?,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_module_formats_and_parses_back() {
        let mut modules = vec![ModulePath::StateProj];
        for layer in [0, 7, 27] {
            for path in PathKind::ALL {
                for projection in Projection::ALL {
                    modules.push(ModulePath::layer(layer, path, projection));
                }
            }
        }
        for m in modules {
            assert_eq!(m.to_string().parse::<ModulePath>(), Ok(m));
            for part in Part::ALL {
                assert_eq!(ModulePath::parse_key(&m.key(part)), Some((m, part)));
            }
        }
    }

    #[test]
    fn names_derive_from_the_module() {
        let m: ModulePath = "layers.3.act.mlp.up_proj".parse().unwrap();
        assert_eq!(m.key(Part::LoraA), "layers.3.act.mlp.up_proj.lora.lora_a");
        assert_eq!(m.key(Part::Router), "layers.3.act.mlp.up_proj.experts.router.weight");
        assert_eq!(m.triplet(), Some(("layers.3.mlp.up_proj".to_string(), PathKind::Act)));
        assert_eq!(m.routing_group(), "layers.3.act");
        assert_eq!(ModulePath::StateProj.triplet(), None);
        assert_eq!(ModulePath::StateProj.key(Part::ExpertsB), "state_proj.experts.lora_b");
    }

    #[test]
    fn malformed_names_are_refused() {
        for bad in [
            "",
            "layers",
            "layers.3",
            "layers.3.act",
            "layers.x.act.mlp.up_proj",
            "layers.-1.act.mlp.up_proj",
            "layers.+1.act.mlp.up_proj",
            "layers.03.act.mlp.up_proj",
            "layers.3.vis.mlp.up_proj",
            "layers.3.act.mlp.side_proj",
            "layers.3.act.mlp.up_proj.extra",
            "state_proj.base",
            "blocks.3.act.mlp.up_proj",
        ] {
            assert!(bad.parse::<ModulePath>().is_err(), "{bad}");
        }
        assert_eq!(ModulePath::parse_key("layers.3.act.mlp.up_proj.lora.lora_c"), None);
        assert_eq!(ModulePath::parse_key("action_in_proj.weight"), None);
        assert!(!ModulePath::is_adapter_key("layers.0.und.self_attn.q_proj.base.weight"));
        assert!(ModulePath::is_adapter_key("state_proj.lora.lora_b"));
    }
}
