//! What each action-path router's choice is worth to the clients' families.
//!
//! The owner share of a layer and path averages routers whose choice decides the action
//! with routers whose experts hardly differ (or that cannot tell the family from the
//! token they read). Forcing one router at a time to the owner's expert, and to each other
//! one, prices every router's choice for every family; weighting the owner share by that
//! price asks "where the choice matters, do the family's tokens go to its owner?".

use std::collections::BTreeMap;

use robofl_adapters::init::derive_seed;
use robofl_adapters::{InterventionScope, ModulePath, RouteIntervention};
use robofl_data::TrainingFrame;
use robofl_model::batch::Batcher;
use robofl_model::WorldActionModel;
use serde::Serialize;

use super::{action_loss, flow_batches, Owner, RoutingProfile};

/// Per router, what its choice is worth to each client family.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct RouterStakes {
    /// The client families measured: their names, their index among the probed owners and
    /// their owner's expert slot.
    pub families: Vec<String>,
    pub owner_index: Vec<usize>,
    pub slots: Vec<usize>,
    /// `owner_advantage[router][family]`: the family's action loss with this router alone
    /// sending every token to a non-owner expert (mean over them), minus with it alone
    /// sending every token to the owner's expert; every other router routes as usual.
    /// Positive: the owner's expert is the better choice at this router; near zero: the
    /// choice hardly matters to the family.
    pub owner_advantage: BTreeMap<String, Vec<f64>>,
}

/// [`RouterStakes`] of `routers` on the client families among `owners`, with `experts`
/// slots per bank.
pub fn router_stakes(
    model: &WorldActionModel,
    batcher: &Batcher,
    owners: &[Owner<TrainingFrame>],
    routers: &[ModulePath],
    experts: usize,
    batch_size: usize,
    seed: u64,
) -> RouterStakes {
    let mut stakes = RouterStakes {
        families: Vec::new(),
        owner_index: Vec::new(),
        slots: Vec::new(),
        owner_advantage: routers.iter().map(|r| (r.to_string(), Vec::new())).collect(),
    };
    for (index, (name, slot, frames)) in owners.iter().enumerate() {
        let Some(slot) = slot.filter(|s| *s < experts && experts > 1) else { continue };
        let batches = flow_batches(model, batcher, frames, batch_size, derive_seed(seed, name));
        for router in routers {
            let forced = |e: usize| {
                action_loss(
                    model,
                    &batches,
                    Some((InterventionScope::Bank(*router), RouteIntervention::Expert(e))),
                )
            };
            let owner = forced(slot);
            let others = (0..experts).filter(|&e| e != slot).map(forced).sum::<f64>() / (experts - 1) as f64;
            stakes
                .owner_advantage
                .get_mut(&router.to_string())
                .expect("one row per router")
                .push(others - owner);
        }
        stakes.families.push(name.clone());
        stakes.owner_index.push(index);
        stakes.slots.push(slot);
    }
    stakes
}

/// The owner share weighted by the stakes.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct StakeWeightedOwnerShare {
    /// Over every router and family with a positive owner advantage: the share of the
    /// family's tokens whose most probable expert at that router is its owner's, weighted
    /// by that advantage. `None`: no router's owner is the better choice for any family.
    pub overall: Option<f64>,
    /// The same per family, in [`RouterStakes::families`] order.
    pub by_family: Vec<Option<f64>>,
}

impl RouterStakes {
    /// Mean over the families of `router`'s owner advantage.
    pub fn mean_advantage(&self, router: &str) -> Option<f64> {
        let row = self.owner_advantage.get(router).filter(|r| !r.is_empty())?;
        Some(row.iter().sum::<f64>() / row.len() as f64)
    }

    /// The owner top-1 share of `profile`'s per-router routing, weighted by these stakes.
    pub fn weighted_owner_share(&self, profile: &RoutingProfile) -> StakeWeightedOwnerShare {
        let cells = |family: usize| {
            self.owner_advantage.iter().filter_map(move |(router, row)| {
                let weight = row.get(family).copied().filter(|a| *a > 0.0)?;
                let routing = profile.modules.get(router)?.get(self.owner_index[family])?;
                Some((weight, routing.top1.get(self.slots[family]).copied().unwrap_or(0.0)))
            })
        };
        let weighted = |pairs: Vec<(f64, f64)>| {
            let total: f64 = pairs.iter().map(|(w, _)| w).sum();
            (total > 0.0).then(|| pairs.iter().map(|(w, share)| w * share).sum::<f64>() / total)
        };
        let families = 0..self.families.len();
        StakeWeightedOwnerShare {
            overall: weighted(families.clone().flat_map(cells).collect()),
            by_family: families.map(|f| weighted(cells(f).collect())).collect(),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::probe::owner::routing;

    #[test]
    fn owner_share_is_weighted_by_positive_advantages_only() {
        // Two families (owners 0 and 1 of three; owner 2 is a server task), slots 0 and 1.
        let stakes = RouterStakes {
            families: vec!["a".into(), "b".into()],
            owner_index: vec![0, 1],
            slots: vec![0, 1],
            owner_advantage: BTreeMap::from([
                ("r1".to_string(), vec![0.3, 0.1]),
                ("r2".to_string(), vec![0.1, -0.2]),
            ]),
        };
        let server = routing(vec![0.5, 0.5]);
        let profile = RoutingProfile {
            owners: vec!["a".into(), "b".into(), "server".into()],
            slots: vec![Some(0), Some(1), None],
            experts: 2,
            groups: BTreeMap::new(),
            modules: BTreeMap::from([
                ("r1".to_string(), vec![routing(vec![0.9, 0.1]), routing(vec![0.4, 0.6]), server.clone()]),
                ("r2".to_string(), vec![routing(vec![0.2, 0.8]), routing(vec![0.0, 1.0]), server]),
            ]),
            dependence: BTreeMap::new(),
        };
        let share = stakes.weighted_owner_share(&profile);
        // family a: (0.3·0.9 + 0.1·0.2) / 0.4 = 0.725; family b: r2's advantage is
        // negative, so r1 alone: 0.6; overall: (0.27 + 0.02 + 0.06) / 0.5 = 0.7
        assert!((share.by_family[0].unwrap() - 0.725).abs() < 1e-12);
        assert!((share.by_family[1].unwrap() - 0.6).abs() < 1e-12);
        assert!((share.overall.unwrap() - 0.7).abs() < 1e-12);
        assert!((stakes.mean_advantage("r2").unwrap() + 0.05).abs() < 1e-12);
        assert_eq!(stakes.mean_advantage("r3"), None);
        // No positive advantage anywhere: no weighted share.
        let flat =
            RouterStakes { owner_advantage: BTreeMap::from([("r1".to_string(), vec![0.0, -0.1])]), ..stakes };
        assert_eq!(flat.weighted_owner_share(&profile).overall, None);
    }
}
