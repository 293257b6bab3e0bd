//! FedAvg (McMahan et al., 2017) as federated LoRA: one adapter, its factors A and B
//! averaged separately, weighted by each client's training frames n_k. Like every
//! federated method here, the server then refines the averaged adapter and head on its
//! residual task group for the same server steps as MoSAIC (paper, appendix
//! "Configuration": all FL baselines follow the same training procedure); set
//! `server_steps = 0` for the textbook algorithm.
//!
//! The same strategy runs the **ForgeVLA-style** baseline ([`FedAvg::forgevla`]; Zhou et
//! al., 2026): FL-LoRA with a server-side adaptive aggregation. ForgeVLA's paper leaves the
//! aggregation rule to its appendix, which we do not have; we use FedAdp (Wu & Wang, 2021),
//! the standard adaptive weighting of that family: client k's update Δ_k = θ_sent − θ_k is
//! compared with the frame-weighted mean update Δ by its angle, smoothed over the rounds k
//! took part in, and weighted ψ_k ∝ n_k · exp(f(θ̃_k)) with the Gompertz f(θ) = α(1 −
//! e^{−e^{−α(θ−1)}}), α = 5: clients whose update agrees with the federation count more.
//! What remains of ForgeVLA's method: its instruction recovery is moot (every dataset here
//! carries instructions) and its client-side contrastive planning loss is not reproduced.

use robofl_adapters::init::derive_seed;
use std::collections::BTreeMap;

use robofl_adapters::{AdapterKind, LoraConfig, TensorMap};
use robofl_model::trainer::FlowMatchingOnly;

use crate::learner::{fresh_adapter, Learner, ServerSetup};
use crate::messages::{ClientId, Download, Upload};
use crate::state::StateBlob;
use crate::strategy::{
    downloads_for, restore_server_state, server_state, weighted_average, AggregateReport, ArtifactSink,
    DeployedAdapter, Deployment, FederationError, Strategy,
};

/// How the server combines the uploaded adapters.
#[derive(Clone, Debug, PartialEq)]
pub enum Aggregation {
    /// Weighted by training frames n_k (FedAvg).
    Frames,
    /// FedAdp's angle-based adaptive weights (the ForgeVLA-style baseline), with each
    /// client's smoothed angle and the rounds it took part in.
    Adaptive(BTreeMap<ClientId, (f64, usize)>),
}

/// FedAdp's Gompertz steepness (Wu & Wang, 2021).
pub const GOMPERTZ_ALPHA: f64 = 5.0;

fn gompertz(theta: f64) -> f64 {
    GOMPERTZ_ALPHA * (1.0 - (-(-GOMPERTZ_ALPHA * (theta - 1.0)).exp()).exp())
}

fn flat(maps: &[&TensorMap]) -> Vec<f64> {
    maps.iter().flat_map(|m| m.values().flat_map(|t| t.data.iter().map(|&v| v as f64))).collect()
}

/// FedAdp weights of `uploads` against the adapter and head they were sent; updates each
/// participant's smoothed angle in `history`. Returns (client, smoothed angle, weight).
pub fn adaptive_weights(
    sent: (&TensorMap, &TensorMap),
    uploads: &[Upload],
    history: &mut BTreeMap<ClientId, (f64, usize)>,
) -> Vec<(ClientId, f64, f64)> {
    let origin = flat(&[sent.0, sent.1]);
    let deltas: Vec<Vec<f64>> = uploads
        .iter()
        .map(|u| origin.iter().zip(flat(&[&u.adapter, &u.head])).map(|(o, x)| o - x).collect())
        .collect();
    let total: f64 = uploads.iter().map(|u| u.frames as f64).sum::<f64>().max(f64::MIN_POSITIVE);
    let mut mean = vec![0.0; origin.len()];
    for (u, d) in uploads.iter().zip(&deltas) {
        for (m, v) in mean.iter_mut().zip(d) {
            *m += u.frames as f64 / total * v;
        }
    }
    let norm = |v: &[f64]| v.iter().map(|x| x * x).sum::<f64>().sqrt();
    let raw: Vec<(ClientId, f64, f64)> = uploads
        .iter()
        .zip(&deltas)
        .map(|(u, d)| {
            let dot: f64 = mean.iter().zip(d).map(|(a, b)| a * b).sum();
            let denom = norm(&mean) * norm(d);
            // An update of zero length has no direction: count it as orthogonal.
            let angle =
                if denom > 0.0 { (dot / denom).clamp(-1.0, 1.0).acos() } else { std::f64::consts::FRAC_PI_2 };
            let (smoothed, count) = history.get(&u.client).copied().unwrap_or((0.0, 0));
            let t = (count + 1) as f64;
            let smoothed = (t - 1.0) / t * smoothed + angle / t;
            history.insert(u.client, (smoothed, count + 1));
            (u.client, smoothed, u.frames as f64 * gompertz(smoothed).exp())
        })
        .collect();
    let sum: f64 = raw.iter().map(|r| r.2).sum();
    raw.into_iter().map(|(k, a, w)| (k, a, w / sum)).collect()
}

pub struct FedAvg {
    name: &'static str,
    aggregation: Aggregation,
    kind: AdapterKind,
    server: Learner,
    server_steps: usize,
    global: TensorMap,
    head: TensorMap,
    seed: u64,
}

impl FedAvg {
    pub fn new(lora: LoraConfig, setup: ServerSetup<'_>) -> Result<Self, FederationError> {
        let kind = AdapterKind::Lora(lora);
        let server = setup.learner(&kind)?;
        let (global, head) = fresh_adapter(setup.base, &kind, setup.seed);
        Ok(FedAvg {
            name: "fedavg",
            aggregation: Aggregation::Frames,
            kind,
            server,
            server_steps: setup.steps,
            global,
            head,
            seed: setup.seed,
        })
    }

    /// The ForgeVLA-style baseline: FL-LoRA with FedAdp's adaptive aggregation.
    pub fn forgevla(lora: LoraConfig, setup: ServerSetup<'_>) -> Result<Self, FederationError> {
        Ok(FedAvg {
            name: "forgevla",
            aggregation: Aggregation::Adaptive(BTreeMap::new()),
            ..Self::new(lora, setup)?
        })
    }
}

impl Strategy for FedAvg {
    fn name(&self) -> &str {
        self.name
    }

    fn configure_round(
        &mut self,
        round: usize,
        clients: &[ClientId],
    ) -> Result<Vec<Download>, FederationError> {
        Ok(downloads_for(round, clients, &self.kind, &self.head, |_| (self.global.clone(), None)))
    }

    fn aggregate(
        &mut self,
        round: usize,
        uploads: &[Upload],
        _: &mut dyn ArtifactSink,
    ) -> Result<AggregateReport, FederationError> {
        let mut report = AggregateReport::default();
        if !uploads.is_empty() {
            let weights: Vec<f64> = match &mut self.aggregation {
                Aggregation::Frames => uploads.iter().map(|u| u.frames as f64).collect(),
                Aggregation::Adaptive(history) => {
                    let w = adaptive_weights((&self.global, &self.head), uploads, history);
                    report.notes.push((
                        "adaptive_weights".into(),
                        w.iter()
                            .map(|(k, a, w)| format!("{k}:{w:.4}(angle {a:.3})"))
                            .collect::<Vec<_>>()
                            .join(" "),
                    ));
                    w.iter().map(|r| r.2).collect()
                }
            };
            let adapters: Vec<(&TensorMap, f64)> =
                uploads.iter().zip(&weights).map(|(u, &w)| (&u.adapter, w)).collect();
            let heads: Vec<(&TensorMap, f64)> =
                uploads.iter().zip(&weights).map(|(u, &w)| (&u.head, w)).collect();
            self.global = weighted_average(&adapters);
            self.head = weighted_average(&heads);
        }
        if self.server_steps > 0 {
            self.server.load(&self.global, &self.head)?;
            let seed = derive_seed(self.seed, &format!("server/round{round}"));
            report.server_logs =
                self.server.train(self.server_steps, seed, &mut FlowMatchingOnly).map_err(|source| {
                    FederationError::Training { who: format!("round {round} server refinement"), source }
                })?;
            (self.global, self.head) = self.server.exchanged();
        }
        Ok(report)
    }

    fn deployment(&self) -> Deployment {
        let global = DeployedAdapter {
            kind: self.kind.clone(),
            adapter: self.global.clone(),
            head: self.head.clone(),
        };
        Deployment { clients: Vec::new(), server: global }
    }

    fn save_state(&self) -> StateBlob {
        let mut state =
            server_state(self.name(), &self.server, &[("global", &self.global), ("head", &self.head)]);
        if let Aggregation::Adaptive(history) = &self.aggregation {
            state.put_json("adaptive_history", &history.iter().collect::<Vec<_>>());
        }
        state
    }

    fn restore_state(&mut self, state: &StateBlob) -> Result<(), FederationError> {
        [self.global, self.head] =
            restore_server_state(state, self.name, &mut self.server, ["global", "head"])?;
        if let Aggregation::Adaptive(history) = &mut self.aggregation {
            let saved: Vec<(ClientId, (f64, usize))> = state.json("adaptive_history")?;
            *history = saved.into_iter().collect();
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::messages::ClientMetrics;
    use robofl_adapters::HostTensor;

    /// A 3-value adapter tensor and a 1-value head, as FedAdp sees them flattened.
    fn maps(v: [f64; 4]) -> (TensorMap, TensorMap) {
        let t = |d: &[f64]| HostTensor::new(vec![d.len()], d.iter().map(|&x| x as f32).collect());
        ([("a".to_string(), t(&v[..3]))].into(), [("h".to_string(), t(&v[3..]))].into())
    }

    fn upload(client: ClientId, frames: usize, v: [f64; 4]) -> Upload {
        let (adapter, head) = maps(v);
        Upload {
            round: 1,
            client,
            adapter,
            head,
            frames,
            expert_usage: None,
            metrics: ClientMetrics::default(),
        }
    }

    fn close(got: &[f64], want: &[f64]) {
        assert_eq!(got.len(), want.len());
        for (g, w) in got.iter().zip(want) {
            assert!((g - w).abs() < 1e-5, "got {got:?}, want {want:?}");
        }
    }

    /// Against `tests/reference/baselines.py` (printed values in `baselines.out`): two
    /// rounds, the second without client 1, so the smoothed angles and the weights follow
    /// each client's own history.
    #[test]
    fn adaptive_weights_match_the_reference() {
        let (ga, gh) = maps([0.5, -0.25, 1.0, 0.0]);
        let locals = [[0.4, -0.2, 0.9, 0.1], [0.45, -0.3, 1.2, -0.1], [0.7, 0.1, 0.6, 0.3]];
        let uploads: Vec<Upload> =
            [10, 30, 20].iter().zip(locals).enumerate().map(|(k, (&n, v))| upload(k, n, v)).collect();
        let mut history = BTreeMap::new();
        let r1 = adaptive_weights((&ga, &gh), &uploads, &mut history);
        close(
            &r1.iter().map(|r| r.1).collect::<Vec<_>>(),
            &[0.9361994249334158, 2.3997277313660432, 0.34898246168703156],
        );
        close(
            &r1.iter().map(|r| r.2).collect::<Vec<_>>(),
            &[0.12276611017841328, 0.008817164586700087, 0.8684167252348867],
        );
        let adapters: Vec<(&TensorMap, f64)> =
            uploads.iter().zip(&r1).map(|(u, r)| (&u.adapter, r.2)).collect();
        let global = weighted_average(&adapters);
        close(
            &global["a"].data.iter().map(|&v| v as f64).collect::<Vec<_>>(),
            &[0.6609658757998009, 0.059643301111796, 0.6421201318055441],
        );

        let (ga, gh) = maps([0.6609658757998009, 0.059643301111796, 0.6421201318055441, 0.2719199121296373]);
        let shifted = |v: [f64; 4], by: f64| v.map(|x| x + by);
        let round2 = [upload(0, 10, shifted(locals[0], 0.05)), upload(2, 20, shifted(locals[2], -0.1))];
        let r2 = adaptive_weights((&ga, &gh), &round2, &mut history);
        close(&r2.iter().map(|r| r.1).collect::<Vec<_>>(), &[0.8324967466256767, 0.6554593016497422]);
        close(&r2.iter().map(|r| r.2).collect::<Vec<_>>(), &[0.23673759788837484, 0.7632624021116252]);
        assert_eq!(history[&1].1, 1, "a silent client's history stays where it was");
        assert_eq!(history[&0].1, 2);
    }
}
