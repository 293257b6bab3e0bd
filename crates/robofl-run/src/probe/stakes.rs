//! What each action-path router's choice is worth to the clients' families.
//!
//! The owner share of a layer and path averages routers whose choice decides the action
//! with routers whose experts hardly differ (or that cannot tell the family from the
//! token they read). Forcing one router at a time to the owner's expert, and to each other
//! one, prices every router's choice for every family; weighting the owner share by that
//! price asks "where the choice matters, do the family's tokens go to its owner?".
//!
//! The advantage averages over the other experts; a family whose owner has a near-equal
//! rival at a router (another family's expert that serves it as well there) has a stake
//! in that router without preferring its owner. The owner margin, the owner's lead over
//! its best rival, and the owner gain, what the family would win if this router alone
//! sent it to its owner instead of routing it, separate "the routers miss a better
//! choice" from "the objective has no preference".

use std::collections::BTreeMap;

use rayon::prelude::*;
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
    /// `owner_margin[router][family]`: the loss with this router alone on the family's
    /// best other expert, minus with it alone on the owner's. Positive: the owner is the
    /// best single choice at this router.
    pub owner_margin: BTreeMap<String, Vec<f64>>,
    /// `best_rival[router][family]`: that best other expert's slot.
    pub best_rival: BTreeMap<String, Vec<usize>>,
    /// `owner_gain[router][family]`: the family's loss with every router routing, minus
    /// with this router alone sending its tokens to the owner's expert. Positive: the
    /// routers leave loss on the table at this router.
    pub owner_gain: BTreeMap<String, Vec<f64>>,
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
        owner_advantage: per_router(routers),
        owner_margin: per_router(routers),
        best_rival: per_router(routers),
        owner_gain: per_router(routers),
    };
    for (index, (name, slot, frames)) in owners.iter().enumerate() {
        let Some(slot) = slot.filter(|s| *s < experts && experts > 1) else { continue };
        let batches = flow_batches(model, batcher, frames, batch_size, derive_seed(seed, name));
        let routed = action_loss(model, &batches, None);
        // Every router's forced forwards are independent of the others': across the cores,
        // collected in router order (the same numbers on one core or many).
        let forced_losses: Vec<(f64, Vec<(usize, f64)>)> = routers
            .par_iter()
            .map(|router| {
                let forced = |e: usize| {
                    action_loss(
                        model,
                        &batches,
                        Some((InterventionScope::Bank(*router), RouteIntervention::Expert(e))),
                    )
                };
                (forced(slot), (0..experts).filter(|&e| e != slot).map(|e| (e, forced(e))).collect())
            })
            .collect();
        for (router, (owner, others)) in routers.iter().zip(forced_losses) {
            let mean_other = others.iter().map(|(_, l)| l).sum::<f64>() / others.len() as f64;
            let (rival, rival_loss) =
                others.iter().copied().min_by(|a, b| a.1.total_cmp(&b.1)).expect("at least one other expert");
            let key = router.to_string();
            row(&mut stakes.owner_advantage, &key).push(mean_other - owner);
            row(&mut stakes.owner_margin, &key).push(rival_loss - owner);
            row(&mut stakes.owner_gain, &key).push(routed - owner);
            row(&mut stakes.best_rival, &key).push(rival);
        }
        stakes.families.push(name.clone());
        stakes.owner_index.push(index);
        stakes.slots.push(slot);
    }
    stakes
}

/// One empty row per router.
fn per_router<T>(routers: &[ModulePath]) -> BTreeMap<String, Vec<T>> {
    routers.iter().map(|r| (r.to_string(), Vec::new())).collect()
}

fn row<'a, T>(table: &'a mut BTreeMap<String, Vec<T>>, router: &str) -> &'a mut Vec<T> {
    table.get_mut(router).expect("one row per router")
}

/// The owner share weighted by the stakes.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct StakeWeightedOwnerShare {
    /// Over every router and family with a positive weight (its owner advantage, or its
    /// owner margin): the share of the family's tokens whose most probable expert at that
    /// router is its owner's, weighted by that weight. `None`: no weight is positive.
    pub overall: Option<f64>,
    /// The same per family, in [`RouterStakes::families`] order.
    pub by_family: Vec<Option<f64>>,
}

impl RouterStakes {
    /// Mean over the families of `router`'s owner advantage.
    pub fn mean_advantage(&self, router: &str) -> Option<f64> {
        family_mean(&self.owner_advantage, router)
    }

    /// Mean over the families of `router`'s owner margin.
    pub fn mean_margin(&self, router: &str) -> Option<f64> {
        family_mean(&self.owner_margin, router)
    }

    /// The owner top-1 share of `profile`'s per-router routing, weighted by the owner
    /// advantages.
    pub fn weighted_owner_share(&self, profile: &RoutingProfile) -> StakeWeightedOwnerShare {
        self.owner_share_weighted_by(&self.owner_advantage, profile)
    }

    /// The same, weighted by the owner margins: where the owner is the best single choice
    /// at a router, do the family's tokens go to it?
    pub fn margin_weighted_owner_share(&self, profile: &RoutingProfile) -> StakeWeightedOwnerShare {
        self.owner_share_weighted_by(&self.owner_margin, profile)
    }

    /// Per family, the router where sending it to its owner alone would lower its loss the
    /// most, and by how much (`None`: no router has a positive owner gain for it).
    pub fn largest_owner_gain(&self) -> Vec<Option<(String, f64)>> {
        (0..self.families.len())
            .map(|family| {
                self.owner_gain
                    .iter()
                    .filter_map(|(router, row)| Some((router.clone(), *row.get(family)?)))
                    .filter(|(_, gain)| *gain > 0.0)
                    .max_by(|a, b| a.1.total_cmp(&b.1))
            })
            .collect()
    }

    fn owner_share_weighted_by(
        &self,
        weights: &BTreeMap<String, Vec<f64>>,
        profile: &RoutingProfile,
    ) -> StakeWeightedOwnerShare {
        let cells = |family: usize| {
            weights.iter().filter_map(move |(router, row)| {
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

fn family_mean(table: &BTreeMap<String, Vec<f64>>, router: &str) -> Option<f64> {
    let row = table.get(router).filter(|r| !r.is_empty())?;
    Some(row.iter().sum::<f64>() / row.len() as f64)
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
            owner_margin: BTreeMap::from([
                ("r1".to_string(), vec![-0.1, 0.2]),
                ("r2".to_string(), vec![0.4, 0.0]),
            ]),
            best_rival: BTreeMap::from([("r1".to_string(), vec![1, 0]), ("r2".to_string(), vec![1, 0])]),
            owner_gain: BTreeMap::from([
                ("r1".to_string(), vec![0.05, -0.01]),
                ("r2".to_string(), vec![0.02, 0.0]),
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
        assert!((stakes.mean_margin("r2").unwrap() - 0.2).abs() < 1e-12);
        // By margin: family a counts r2 alone (0.2), family b r1 alone (0.6); overall
        // (0.4·0.2 + 0.2·0.6) / 0.6
        let by_margin = stakes.margin_weighted_owner_share(&profile);
        assert!((by_margin.by_family[0].unwrap() - 0.2).abs() < 1e-12);
        assert!((by_margin.by_family[1].unwrap() - 0.6).abs() < 1e-12);
        assert!((by_margin.overall.unwrap() - 0.2 / 0.6).abs() < 1e-12);
        // Family a would gain most at r1; family b nowhere.
        assert_eq!(stakes.largest_owner_gain(), vec![Some(("r1".to_string(), 0.05)), None]);
        // No positive advantage anywhere: no weighted share.
        let flat =
            RouterStakes { owner_advantage: BTreeMap::from([("r1".to_string(), vec![0.0, -0.1])]), ..stakes };
        assert_eq!(flat.weighted_owner_share(&profile).overall, None);
    }
}
