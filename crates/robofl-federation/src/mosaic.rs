//! MoSAIC: Mixture of Slotted Adapters (paper, Method §MoSAIC), with FARD and PCEA.
//!
//! Each round: install every upload into its client's slot (no averaging), average the
//! shared action head, refine routers, both expert factors and the head on the server's
//! residual data under `L_action + λ_gen L_gen + λ_aux L_aux + λ_FARD^(τ) L_FARD`
//! (routers and the server optimizer persist across rounds and expert replacement),
//! save the server MoE checkpoint, convert the experts into one rank-r global adapter
//! (PCEA or uniform weights), and send client k `Π_r(½ ΔW^srv_k + ½ ΔW^glob)`.

use std::collections::BTreeMap;

use robofl_adapters::fard::{lambda_fard, FARD_WARMUP_ROUNDS, LAMBDA_FARD};
use robofl_adapters::init::derive_seed;
use robofl_adapters::load_balance::LAMBDA_AUX;
use robofl_adapters::pcea::{pcea_weights, Evidence};
use robofl_adapters::{tensor_store, AdapterKind, ExpertMixing, Gating, LoraConfig, RouterInput, TensorMap};
use serde::{Deserialize, Serialize};

use crate::conversion::{convert_experts, ConversionWeights};
use crate::learner::{fresh_adapter, Learner, ServerSetup};
use crate::messages::{ClientId, Download, Upload};
use crate::moe_checkpoint::MoeCheckpoint;
use crate::objective::{RoutedObjective, RoutingStats};
use crate::router_assignment::RouterAssignment;
use crate::slot::install_slot;
use crate::state::StateBlob;
use crate::strategy::{
    average_heads, check_strategy_name, downloads_for, server_state, AggregateReport, ArtifactSink,
    DeployedAdapter, Deployment, FederationError, Strategy,
};

/// The Gumbel-softmax temperature of router exploration: at 1 the soft sample's gradient
/// is on the scale of the router's own softmax.
pub const ROUTER_EXPLORATION_TEMPERATURE: f32 = 1.0;

/// MoSAIC's settings (paper, "MoSAIC Configuration"); E = K is the client count.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct MosaicConfig {
    /// k_route: top-k server-side routing.
    pub top_k: usize,
    /// Distil U/G routing agreement into the action router (FARD).
    pub fard: bool,
    /// Convert with path-consensus weights (PCEA) instead of uniform weights.
    pub pcea: bool,
    /// λ_aux.
    pub lambda_aux: f32,
    /// λ_FARD.
    pub lambda_fard: f32,
    /// Rounds of λ_FARD warm-up.
    pub fard_warmup_rounds: usize,
    /// Of each round's server steps, how many first train the routers alone (experts and
    /// head held): the routers learn which installed expert serves which tokens before
    /// the joint refinement can blur the experts' task identity. 0 is the paper's
    /// schedule.
    pub router_warmup_steps: usize,
    /// Of the router warm-up steps, how many first explore: every token is served by one
    /// expert sampled from its router's distribution, the routers learning through the
    /// straight-through Gumbel-softmax gradient ([`ExpertMixing::SampledTop1`] at
    /// [`ROUTER_EXPLORATION_TEMPERATURE`]), so that each expert is judged on tokens it serves
    /// alone and a slot that holds little probability keeps serving some. 0: none (a study
    /// knob outside the paper).
    pub router_exploration_steps: usize,
    /// Of the router warm-up steps, how many come first and also train the routers to
    /// predict each sample's best single expert ([`crate::router_assignment`]), a term added
    /// to the routed loss. 0: none (a study knob outside the paper).
    pub router_assignment_steps: usize,
    /// λ_assign, the weight of router assignment's term against the routed loss in those
    /// steps.
    pub router_assignment_weight: f32,
    /// What the server's routers read: the token (the paper) or also the sample's task
    /// evidence (a study knob; the base must provide it).
    pub router_input: RouterInput,
}

impl Default for MosaicConfig {
    fn default() -> Self {
        MosaicConfig {
            top_k: 2,
            fard: true,
            pcea: true,
            lambda_aux: LAMBDA_AUX,
            lambda_fard: LAMBDA_FARD,
            fard_warmup_rounds: FARD_WARMUP_ROUNDS,
            router_warmup_steps: 0,
            router_exploration_steps: 0,
            router_assignment_steps: 0,
            router_assignment_weight: 1.0,
            router_input: RouterInput::Token,
        }
    }
}

pub struct Mosaic {
    name: String,
    config: MosaicConfig,
    lora: LoraConfig,
    clients: usize,
    server: Learner,
    server_steps: usize,
    /// Round-1 adapter of every client (fresh LoRA from the run seed).
    initial: TensorMap,
    head: TensorMap,
    personalized: Vec<Option<TensorMap>>,
    global: Option<TensorMap>,
    seed: u64,
}

impl Mosaic {
    pub fn new(
        name: &str,
        config: MosaicConfig,
        lora: LoraConfig,
        clients: usize,
        setup: ServerSetup<'_>,
    ) -> Result<Self, FederationError> {
        let kind = AdapterKind::Experts {
            lora: lora.clone(),
            experts: clients,
            top_k: config.top_k.min(clients),
            gating: Gating::TopK,
            router_context: match config.router_input {
                RouterInput::Token => 0,
                RouterInput::TokenAndTask => setup.base.config.task_evidence_width().ok_or_else(|| {
                    robofl_model::config::ConfigError::Invalid {
                        file: setup.base.config.name.clone(),
                        field: "routing.router_input",
                        message: "this model provides no task evidence for its routers".into(),
                    }
                })?,
            },
        };
        let server = setup.learner(&kind)?;
        let (server_steps, seed) = (setup.steps, setup.seed);
        let (initial, head) = fresh_adapter(setup.base, &AdapterKind::Lora(lora.clone()), seed);
        Ok(Mosaic {
            name: name.to_string(),
            config,
            lora,
            clients,
            server,
            server_steps,
            initial,
            head,
            personalized: vec![None; clients],
            global: None,
            seed,
        })
    }

    fn client_kind(&self) -> AdapterKind {
        AdapterKind::Lora(self.lora.clone())
    }
}

impl Strategy for Mosaic {
    fn name(&self) -> &str {
        &self.name
    }

    fn configure_round(
        &mut self,
        round: usize,
        clients: &[ClientId],
    ) -> Result<Vec<Download>, FederationError> {
        let kind = self.client_kind();
        Ok(downloads_for(round, clients, &kind, &self.head, |k| {
            (self.personalized[k].clone().unwrap_or_else(|| self.initial.clone()), None)
        }))
    }

    fn aggregate(
        &mut self,
        round: usize,
        uploads: &[Upload],
        artifacts: &mut dyn ArtifactSink,
    ) -> Result<AggregateReport, FederationError> {
        let mut report = AggregateReport::default();
        // 1. slot installation: upload k overwrites slot k, nothing is averaged
        let (mut experts, _) = self.server.exchanged();
        for u in uploads {
            install_slot(&mut experts, u.client, &u.adapter)?;
        }
        // 2. the shared action head: uniform average of the uploads
        let head = if uploads.is_empty() { self.head.clone() } else { average_heads(uploads) };
        self.server.load(&experts, &head)?;
        // 3. server refinement of routers, experts and head
        let experts_count = self.clients;
        let mut objective = RoutedObjective {
            lambda_aux: self.config.lambda_aux,
            lambda_fard: if self.config.fard {
                lambda_fard(round, self.config.lambda_fard, self.config.fard_warmup_rounds)
            } else {
                0.0
            },
            top_k: self.config.top_k.min(experts_count),
            chunk: self.server.config().chunk_size,
            evidence: self.config.pcea.then(|| Evidence::new(experts_count)),
            usage: None,
            routing: Some(RoutingStats::default()),
        };
        let failed =
            |source| FederationError::Training { who: format!("round {round} server refinement"), source };
        let warmup = self.config.router_warmup_steps.min(self.server_steps);
        let assigning = self.config.router_assignment_steps.min(warmup);
        if assigning > 0 {
            let seed = derive_seed(self.seed, &format!("server/round{round}/router-assignment"));
            let chunk = self.server.config().chunk_size;
            let mut assignment = RouterAssignment::new(
                experts_count,
                chunk,
                self.config.router_assignment_weight,
                &mut objective,
            );
            report.server_logs = self
                .server
                .train_routers(assigning, seed, ExpertMixing::Routed, &mut assignment)
                .map_err(failed)?;
            let counts: Vec<String> = assignment.target_counts.iter().map(usize::to_string).collect();
            report.notes.push(("router_assignment_targets".into(), counts.join(" ")));
        }
        let exploring = self.config.router_exploration_steps.min(warmup - assigning);
        if exploring > 0 {
            let seed = derive_seed(self.seed, &format!("server/round{round}/router-exploration"));
            let sampled = ExpertMixing::SampledTop1 { temperature: ROUTER_EXPLORATION_TEMPERATURE };
            let logs = self.server.train_routers(exploring, seed, sampled, &mut objective).map_err(failed)?;
            report.server_logs.extend(logs);
        }
        if warmup > assigning + exploring {
            let seed = derive_seed(self.seed, &format!("server/round{round}/routers"));
            let logs = self
                .server
                .train_routers(warmup - assigning - exploring, seed, ExpertMixing::Routed, &mut objective)
                .map_err(failed)?;
            report.server_logs.extend(logs);
        }
        let seed = derive_seed(self.seed, &format!("server/round{round}"));
        report
            .server_logs
            .extend(self.server.train(self.server_steps - warmup, seed, &mut objective).map_err(failed)?);
        if let Some(stats) = objective.routing.take() {
            let summary = stats.summary();
            let entropy: BTreeMap<&String, f64> = summary.iter().map(|(k, (_, h))| (k, *h)).collect();
            let usage: BTreeMap<&String, &Vec<f64>> = summary.iter().map(|(k, (u, _))| (k, u)).collect();
            report
                .notes
                .push(("routing_entropy".into(), serde_json::to_string(&entropy).expect("serializable")));
            report.notes.push(("expert_usage".into(), serde_json::to_string(&usage).expect("serializable")));
        }
        let (moe, head) = self.server.exchanged();
        // 4. the server MoE checkpoint, before conversion
        artifacts.save_moe(&MoeCheckpoint {
            method: self.name.clone(),
            round,
            adapter_kind: self.server.kind().clone(),
            model_config: self.server.config().clone(),
            tensors: tensor_store::merged(&moe, &head),
            evidence: objective.evidence.clone(),
        })?;
        // 5. conversion and personalized redistribution
        let weights = match objective.evidence {
            Some(ev) => ConversionWeights::Pcea(pcea_weights(&ev)?),
            None => ConversionWeights::Uniform,
        };
        if let ConversionWeights::Pcea(w) = &weights {
            let fmt: Vec<String> = w.global.iter().map(|v| format!("{v:.3}")).collect();
            report.notes.push(("pcea_global_weights".into(), fmt.join(" ")));
        }
        let (global, personalized) =
            convert_experts(&moe, self.lora.scale() as f64, self.lora.rank, &weights)?;
        self.personalized = personalized.into_iter().map(Some).collect();
        self.global = Some(global);
        self.head = head;
        report.notes.push((
            "slots_installed".into(),
            uploads.iter().map(|u| u.client.to_string()).collect::<Vec<_>>().join(","),
        ));
        Ok(report)
    }

    fn deployment(&self) -> Deployment {
        let lora = |a: &TensorMap| DeployedAdapter {
            kind: self.client_kind(),
            adapter: a.clone(),
            head: self.head.clone(),
        };
        Deployment {
            clients: (0..self.clients)
                .map(|k| lora(self.personalized[k].as_ref().unwrap_or(&self.initial)))
                .collect(),
            server: lora(self.global.as_ref().unwrap_or(&self.initial)),
        }
    }

    fn save_state(&self) -> StateBlob {
        let mut maps: Vec<(String, &TensorMap)> = vec![("head".into(), &self.head)];
        maps.extend(self.global.iter().map(|g| ("global".to_string(), g)));
        for (k, p) in self.personalized.iter().enumerate() {
            maps.extend(p.iter().map(|p| (format!("personalized.{k}"), p)));
        }
        let named: Vec<(&str, &TensorMap)> = maps.iter().map(|(n, m)| (n.as_str(), *m)).collect();
        server_state(&self.name, &self.server, &named)
    }

    fn restore_state(&mut self, state: &StateBlob) -> Result<(), FederationError> {
        check_strategy_name(state, &self.name)?;
        let head = state.required_tensors("head")?;
        let present = |m: TensorMap| (!m.is_empty()).then_some(m);
        let global = present(state.tensors_under("global"));
        let personalized: Vec<Option<TensorMap>> =
            (0..self.clients).map(|k| present(state.tensors_under(&format!("personalized.{k}")))).collect();
        self.server.restore_state(state, "server")?;
        (self.head, self.global, self.personalized) = (head, global, personalized);
        Ok(())
    }
}
