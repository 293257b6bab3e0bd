//! The methods robofl runs side by side (paper, Experiments "Baselines" and the MoSAIC
//! ablations): one name each, everywhere — configs, command lines, run directories, seeds.

use std::fmt;
use std::str::FromStr;

use serde::{Deserialize, Deserializer, Serialize, Serializer};

/// A federated method, or the pooled-data reference.
#[derive(Clone, Copy, Debug, PartialEq, Eq, PartialOrd, Ord, Hash)]
pub enum Method {
    /// One LoRA trained on every silo's data pooled (the upper reference; no federation).
    Centralized,
    /// FL-LoRA: one adapter averaged by frames.
    FedAvg,
    /// Client-side routed sub-MoE of `client_experts` experts, averaged per expert.
    FedMoe,
    /// FedVLA-style: dual-gated MoE on every client, expert-driven aggregation.
    FedVla,
    /// ForgeVLA-style: FL-LoRA with angle-based adaptive aggregation.
    ForgeVla,
    /// Vanilla MoSAIC: slotting, server refinement, uniform conversion.
    Mosaic,
    /// MoSAIC + FARD.
    MosaicFard,
    /// MoSAIC + FARD + PCEA: the full method, RoboFL.
    MosaicFardPcea,
}

/// `robofl` names the full method in every command that takes a method.
pub const ROBOFL_ALIAS: &str = "robofl";

#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("unknown method '{given}' (known: {}, and '{ROBOFL_ALIAS}' for {})", Method::names().join(", "), Method::MosaicFardPcea)]
pub struct UnknownMethod {
    pub given: String,
}

/// A name that is not one of the methods a server and its clients can run.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("'{given}' is not a federated method ({}, or {ROBOFL_ALIAS})", Method::federated().map(Method::name).collect::<Vec<_>>().join(", "))]
pub struct NotFederated {
    pub given: String,
}

impl Method {
    /// Every method, in the order reports list them.
    pub const ALL: [Method; 8] = [
        Method::Centralized,
        Method::FedAvg,
        Method::FedMoe,
        Method::FedVla,
        Method::ForgeVla,
        Method::Mosaic,
        Method::MosaicFard,
        Method::MosaicFardPcea,
    ];

    /// The method's one name. Seeds derive from it, so it never changes.
    pub const fn name(self) -> &'static str {
        match self {
            Method::Centralized => "centralized",
            Method::FedAvg => "fedavg",
            Method::FedMoe => "fedmoe",
            Method::FedVla => "fedvla",
            Method::ForgeVla => "forgevla",
            Method::Mosaic => "mosaic",
            Method::MosaicFard => "mosaic-fard",
            Method::MosaicFardPcea => "mosaic-fard-pcea",
        }
    }

    pub fn names() -> Vec<&'static str> {
        Self::ALL.iter().map(|m| m.name()).collect()
    }

    /// Every method that runs as a federation (all but `centralized`).
    pub fn federated() -> impl Iterator<Item = Method> {
        Self::ALL.into_iter().filter(|m| m.is_federated())
    }

    pub fn is_federated(self) -> bool {
        self != Method::Centralized
    }

    /// Clients exchange expert banks and router rows, not one LoRA adapter.
    pub fn exchanges_experts(self) -> bool {
        matches!(self, Method::FedMoe | Method::FedVla)
    }

    /// The server installs uploads as expert slots (a MoSAIC variant).
    pub fn is_mosaic(self) -> bool {
        matches!(self, Method::Mosaic | Method::MosaicFard | Method::MosaicFardPcea)
    }

    /// FARD distils U/G routing into the action router.
    pub fn uses_fard(self) -> bool {
        matches!(self, Method::MosaicFard | Method::MosaicFardPcea)
    }

    /// PCEA weights the global conversion (its evidence is the server's routing).
    pub fn uses_pcea(self) -> bool {
        self == Method::MosaicFardPcea
    }
}

impl Method {
    /// The federated method `name` names (`robofl` is mosaic-fard-pcea).
    pub fn federated_by_name(name: &str) -> Result<Method, NotFederated> {
        match name.parse::<Method>() {
            Ok(m) if m.is_federated() => Ok(m),
            _ => Err(NotFederated { given: name.to_string() }),
        }
    }
}

impl fmt::Display for Method {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

impl FromStr for Method {
    type Err = UnknownMethod;

    fn from_str(s: &str) -> Result<Self, Self::Err> {
        if s == ROBOFL_ALIAS {
            return Ok(Method::MosaicFardPcea);
        }
        Self::ALL.into_iter().find(|m| m.name() == s).ok_or_else(|| UnknownMethod { given: s.to_string() })
    }
}

impl Serialize for Method {
    fn serialize<S: Serializer>(&self, serializer: S) -> Result<S::Ok, S::Error> {
        serializer.serialize_str(self.name())
    }
}

impl<'de> Deserialize<'de> for Method {
    fn deserialize<D: Deserializer<'de>>(deserializer: D) -> Result<Self, D::Error> {
        let name = String::deserialize(deserializer)?;
        name.parse().map_err(serde::de::Error::custom)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_name_parses_back_and_robofl_is_the_full_method() {
        for m in Method::ALL {
            assert_eq!(m.name().parse::<Method>(), Ok(m));
            assert_eq!(m.to_string(), m.name());
        }
        assert_eq!("robofl".parse::<Method>(), Ok(Method::MosaicFardPcea));
        let err = "fedprox".parse::<Method>().unwrap_err().to_string();
        assert!(err.contains("'fedprox'") && err.contains("mosaic-fard-pcea"), "{err}");
        assert_eq!(Method::federated_by_name("robofl"), Ok(Method::MosaicFardPcea));
        let not = Method::federated_by_name("centralized").unwrap_err().to_string();
        assert!(
            not.starts_with("'centralized' is not a federated method (fedavg, ")
                && not.ends_with(", or robofl)"),
            "{not}"
        );
    }

    #[test]
    fn serde_uses_the_name_and_refuses_unknown_methods() {
        let json = serde_json::to_string(&vec![Method::FedAvg, Method::MosaicFardPcea]).unwrap();
        assert_eq!(json, r#"["fedavg","mosaic-fard-pcea"]"#);
        let back: Vec<Method> = serde_json::from_str(r#"["robofl","forgevla"]"#).unwrap();
        assert_eq!(back, vec![Method::MosaicFardPcea, Method::ForgeVla]);
        assert!(serde_json::from_str::<Method>(r#""nope""#).is_err());
    }
}
