//! FedMoE (Mei et al., 2024) adapted as the paper does (Experiments, "Baselines";
//! Table 3: "4 of 8 experts on each client"): the server holds a routed bank of E
//! experts per adapted module; client k receives a sub-MoE of E_c of them with the
//! matching router rows, trains it locally (top-k_c routing, load balancing), and
//! uploads it. Each global expert (and router row) becomes the uniform average of the
//! clients that trained it; experts nobody trained keep their value. The server then
//! refines the whole bank and head on its residual data, as every method here does.
//!
//! Choices the adaptation leaves open, fixed here: the assignment is static,
//! client k holding experts `(k·E/K + j) mod E` for `j < E_c` (neighbouring clients
//! share experts); clients route top-`max(1, E_c/2)`.
//!
//! The same engine runs the **FedVLA-style** baseline ([`FedMoe::fedvla`]; Miao et al.,
//! 2025, as the paper adapts it: "8 / 8" experts on every client, Table 3): every client
//! trains the whole routed bank behind a dual gate ([`Gating::Dual`]: the tokens pick
//! top-k candidates, each expert's learned threshold decides whether it takes them — see
//! `robofl_adapters::router::dual_gated` for the rule, our reading of DGMoE) and the
//! server aggregates expert-driven — each expert's factors and threshold become the
//! average of the clients' copies weighted by how often each client activated that expert
//! (its measured activation frequency, times its frame count); router rows are averaged
//! by frame count. FedVLA's instruction-oriented scene parsing is not reproduced.

use robofl_adapters::init::derive_seed;
use robofl_adapters::load_balance::LAMBDA_AUX;
use robofl_adapters::{AdapterKind, Gating, HostTensor, LoraConfig, ModulePath, Part, TensorMap};

use crate::learner::{fresh_adapter, Learner, ServerSetup};
use crate::messages::{ClientId, Download, Upload};
use crate::objective::RoutedObjective;
use crate::state::StateBlob;
use crate::strategy::{
    average_heads, downloads_for, restore_server_state, server_state, AggregateReport, ArtifactSink,
    DeployedAdapter, Deployment, FederationError, Strategy,
};

/// How the server merges the clients' copies of one expert.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum ExpertAggregation {
    /// Uniform mean over the clients that hold it (FedMoE).
    HolderMean,
    /// Mean weighted by each client's activation frequency of it × its frames
    /// (FedVLA-style); router rows by frames.
    UsageWeighted,
}

pub struct FedMoe {
    name: &'static str,
    lora: LoraConfig,
    experts: usize,
    client_experts: usize,
    client_top_k: usize,
    gating: Gating,
    aggregation: ExpertAggregation,
    top_k: usize,
    assignment: Vec<Vec<usize>>,
    server: Learner,
    server_steps: usize,
    bank: TensorMap,
    head: TensorMap,
    seed: u64,
}

/// Client k's experts: `(k·E/K + j) mod E`, `j < E_c`.
pub fn static_assignment(clients: usize, experts: usize, client_experts: usize) -> Vec<Vec<usize>> {
    (0..clients)
        .map(|k| (0..client_experts).map(|j| (k * experts / clients + j) % experts).collect())
        .collect()
}

/// Rows `ids` of the leading axis of every tensor.
fn select_rows(bank: &TensorMap, ids: &[usize]) -> TensorMap {
    bank.iter()
        .map(|(k, t)| {
            let n: usize = t.shape[1..].iter().product();
            let data = ids.iter().flat_map(|&i| t.data[i * n..(i + 1) * n].iter().copied()).collect();
            let mut shape = t.shape.clone();
            shape[0] = ids.len();
            (k.clone(), HostTensor::new(shape, data))
        })
        .collect()
}

impl FedMoe {
    pub fn new(
        lora: LoraConfig,
        clients: usize,
        experts: usize,
        client_experts: usize,
        top_k: usize,
        setup: ServerSetup<'_>,
    ) -> Result<Self, FederationError> {
        let client_experts = client_experts.clamp(1, experts);
        let client_top_k = (client_experts / 2).max(1);
        Self::build(
            "fedmoe",
            lora,
            clients,
            experts,
            client_experts,
            client_top_k,
            top_k,
            Gating::TopK,
            setup,
        )
    }

    /// The FedVLA-style baseline: every client trains all `experts` behind the dual gate
    /// (the server's top-k as the token side); expert-driven (activation-weighted)
    /// aggregation.
    pub fn fedvla(
        lora: LoraConfig,
        clients: usize,
        experts: usize,
        top_k: usize,
        setup: ServerSetup<'_>,
    ) -> Result<Self, FederationError> {
        let k = top_k.min(experts);
        let mut s = Self::build("fedvla", lora, clients, experts, experts, k, top_k, Gating::Dual, setup)?;
        s.aggregation = ExpertAggregation::UsageWeighted;
        // Aligned experts: every client's expert e is the server's expert e.
        s.assignment = vec![(0..experts).collect(); clients];
        Ok(s)
    }

    #[allow(clippy::too_many_arguments)]
    fn build(
        name: &'static str,
        lora: LoraConfig,
        clients: usize,
        experts: usize,
        client_experts: usize,
        client_top_k: usize,
        top_k: usize,
        gating: Gating,
        setup: ServerSetup<'_>,
    ) -> Result<Self, FederationError> {
        let kind = AdapterKind::Experts {
            lora: lora.clone(),
            experts,
            top_k: top_k.min(experts),
            gating,
            router_context: 0,
        };
        let server = setup.learner(&kind)?;
        let (server_steps, seed) = (setup.steps, setup.seed);
        let (bank, head) = fresh_adapter(setup.base, &kind, seed);
        Ok(FedMoe {
            name,
            lora,
            experts,
            client_experts,
            client_top_k,
            gating,
            aggregation: ExpertAggregation::HolderMean,
            top_k: top_k.min(experts),
            assignment: static_assignment(clients, experts, client_experts),
            server,
            server_steps,
            bank,
            head,
            seed,
        })
    }

    fn client_kind(&self) -> AdapterKind {
        AdapterKind::Experts {
            lora: self.lora.clone(),
            experts: self.client_experts,
            top_k: self.client_top_k,
            gating: self.gating,
            router_context: 0,
        }
    }

    fn server_kind(&self) -> AdapterKind {
        AdapterKind::Experts {
            lora: self.lora.clone(),
            experts: self.experts,
            top_k: self.top_k,
            gating: self.gating,
            router_context: 0,
        }
    }
}

impl Strategy for FedMoe {
    fn name(&self) -> &str {
        self.name
    }

    fn configure_round(
        &mut self,
        round: usize,
        clients: &[ClientId],
    ) -> Result<Vec<Download>, FederationError> {
        let kind = self.client_kind();
        Ok(downloads_for(round, clients, &kind, &self.head, |k| {
            (select_rows(&self.bank, &self.assignment[k]), Some(self.assignment[k].clone()))
        }))
    }

    fn aggregate(
        &mut self,
        round: usize,
        uploads: &[Upload],
        _: &mut dyn ArtifactSink,
    ) -> Result<AggregateReport, FederationError> {
        let mut report = AggregateReport::default();
        // 1. each global expert: the (weighted) mean of the clients that held it
        for (key, global) in self.bank.iter_mut() {
            let n: usize = global.shape[1..].iter().product();
            let router = matches!(ModulePath::parse_key(key), Some((_, Part::Router)));
            let mut acc = vec![0f64; global.data.len()];
            let mut weight = vec![0f64; self.experts];
            for u in uploads {
                let local = u.adapter.get(key).expect("the engine checked upload keys against the download");
                for (j, &e) in self.assignment[u.client].iter().enumerate() {
                    let w = match self.aggregation {
                        ExpertAggregation::HolderMean => 1.0,
                        ExpertAggregation::UsageWeighted if router => u.frames as f64,
                        ExpertAggregation::UsageWeighted => {
                            let usage =
                                u.expert_usage.as_ref().and_then(|v| v.get(j)).copied().unwrap_or(1.0);
                            usage * u.frames as f64
                        }
                    };
                    weight[e] += w;
                    for (a, v) in acc[e * n..(e + 1) * n].iter_mut().zip(&local.data[j * n..(j + 1) * n]) {
                        *a += w * *v as f64;
                    }
                }
            }
            for (e, &w) in weight.iter().enumerate() {
                if w > 0.0 {
                    for (dst, a) in global.data[e * n..(e + 1) * n].iter_mut().zip(&acc[e * n..(e + 1) * n]) {
                        *dst = (a / w) as f32;
                    }
                }
            }
        }
        if !uploads.is_empty() {
            self.head = average_heads(uploads);
        }
        // 2. server refinement of the whole bank
        if self.server_steps > 0 {
            self.server.load(&self.bank, &self.head)?;
            let mut objective = RoutedObjective {
                lambda_aux: LAMBDA_AUX,
                lambda_fard: 0.0,
                top_k: self.top_k,
                chunk: self.server.config().chunk_size,
                evidence: None,
                usage: None,
                routing: None,
            };
            let seed = derive_seed(self.seed, &format!("server/round{round}"));
            report.server_logs =
                self.server.train(self.server_steps, seed, &mut objective).map_err(|source| {
                    FederationError::Training { who: format!("round {round} server refinement"), source }
                })?;
            (self.bank, self.head) = self.server.exchanged();
        }
        let usage: Vec<String> = uploads
            .iter()
            .filter_map(|u| u.expert_usage.as_ref().map(|v| (u.client, v)))
            .map(|(k, v)| {
                format!("{k}:{}", v.iter().map(|x| format!("{x:.2}")).collect::<Vec<_>>().join("/"))
            })
            .collect();
        report.notes.push(("client_expert_usage".into(), usage.join(" ")));
        Ok(report)
    }

    fn deployment(&self) -> Deployment {
        let global =
            DeployedAdapter { kind: self.server_kind(), adapter: self.bank.clone(), head: self.head.clone() };
        Deployment { clients: Vec::new(), server: global }
    }

    fn save_state(&self) -> StateBlob {
        server_state(self.name, &self.server, &[("bank", &self.bank), ("head", &self.head)])
    }

    fn restore_state(&mut self, state: &StateBlob) -> Result<(), FederationError> {
        [self.bank, self.head] = restore_server_state(state, self.name, &mut self.server, ["bank", "head"])?;
        Ok(())
    }
}
