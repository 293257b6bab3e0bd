//! What the server's refinement is rewarded for, estimated on the probe frames: the
//! action loss of [`ExpertFit`] weighted by how much of the server's training data each
//! owner's tasks make up. It says whether sending each client family to its owner's
//! expert would serve the server's own objective better than the routing it learned —
//! the question behind "why do the routers not route by owner?".

use serde::Serialize;

use super::ExpertFit;

/// The server's objective under three routings.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct ServerObjective {
    /// Each owner's share of the server's training episodes (sums to 1).
    pub weights: Vec<f64>,
    /// Under the routers' own choice.
    pub routed: f64,
    /// Every client family forced to its owner's expert, every server task to the single
    /// expert that fits it best: the best routing that honours owners one expert per task.
    pub owner_routing: f64,
    /// Every owner forced to the single expert that fits it best.
    pub best_single_expert: f64,
}

impl ExpertFit {
    /// The objective with owner `i` weighted by `server_episodes[i]`, the server's training
    /// episodes of its tasks; `None` if the server holds none of these owners' data.
    pub fn server_objective(&self, server_episodes: &[usize]) -> Option<ServerObjective> {
        let total: usize = server_episodes.iter().sum();
        if total == 0 || server_episodes.len() != self.routed.len() {
            return None;
        }
        let weights: Vec<f64> = server_episodes.iter().map(|&n| n as f64 / total as f64).collect();
        let best = |row: &[f64]| row.iter().copied().fold(f64::INFINITY, f64::min);
        let weighted = |loss: &dyn Fn(usize) -> f64| (0..weights.len()).map(|i| weights[i] * loss(i)).sum();
        let owner = |i: usize| match self.slots[i].and_then(|s| self.forced[i].get(s)) {
            Some(&own) => own,
            None => best(&self.forced[i]),
        };
        Some(ServerObjective {
            routed: weighted(&|i| self.routed[i]),
            owner_routing: weighted(&owner),
            best_single_expert: weighted(&|i| best(&self.forced[i])),
            weights,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn fit() -> ExpertFit {
        ExpertFit {
            owners: vec!["client 0".into(), "client 1".into(), "server: t".into()],
            slots: vec![Some(0), Some(1), None],
            routed: vec![0.5, 0.4, 0.2],
            forced: vec![vec![0.6, 0.9], vec![0.3, 0.8], vec![0.7, 0.4]],
        }
    }

    #[test]
    fn owners_are_weighted_by_the_servers_episodes() {
        // Weights 3/6, 1/6, 2/6. Owner routing: client 0 on e0 (0.6), client 1 on e1 (0.8),
        // the server task on its best expert e1 (0.4); best single: 0.6, 0.3, 0.4.
        let o = fit().server_objective(&[3, 1, 2]).expect("the server holds data");
        let close = |a: f64, b: f64| (a - b).abs() < 1e-12;
        assert!(close(o.routed, (3.0 * 0.5 + 0.4 + 2.0 * 0.2) / 6.0), "{o:?}");
        assert!(close(o.owner_routing, (3.0 * 0.6 + 0.8 + 2.0 * 0.4) / 6.0), "{o:?}");
        assert!(close(o.best_single_expert, (3.0 * 0.6 + 0.3 + 2.0 * 0.4) / 6.0), "{o:?}");
        assert!(close(o.weights.iter().sum::<f64>(), 1.0));
    }

    #[test]
    fn without_server_data_there_is_no_objective() {
        assert_eq!(fit().server_objective(&[0, 0, 0]), None);
        assert_eq!(fit().server_objective(&[1, 1]), None, "one count per owner");
    }
}
