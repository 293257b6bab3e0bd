//! The routed training objective of the MoSAIC server (paper, Method §FARD):
//!
//! `L_MoSAIC = L_action + λ_gen L_gen + λ_aux L_aux + λ_FARD^(τ) L_FARD`,
//!
//! plus, while it trains, the detached PCEA evidence of every valid sample. FedMoE
//! clients and server use the same objective without FARD and evidence.

use std::collections::BTreeMap;

use burn::tensor::Tensor;
use robofl_adapters::fard::fard_loss;
use robofl_adapters::pcea::Evidence;
use robofl_adapters::ForwardContext;
use robofl_model::batch::TrainingBatch;
use robofl_model::routing::{summarize, PoolingMasks};
use robofl_model::trainer::{ExtraLoss, Objective};

pub struct RoutedObjective {
    /// λ_aux.
    pub lambda_aux: f32,
    /// λ_FARD^(τ) of this round; 0 turns FARD off.
    pub lambda_fard: f32,
    pub top_k: usize,
    /// H, the action chunk (the A segment is the state token plus H actions).
    pub chunk: usize,
    /// Collected when present (PCEA).
    pub evidence: Option<Evidence>,
    /// Sum over steps of each expert's mean dense probability, and the step count
    /// (FedMoE's expert-usage report).
    pub usage: Option<(Vec<f64>, usize)>,
}

fn host_rows(t: &Tensor<2>) -> Vec<Vec<f64>> {
    let [_, e] = t.dims();
    let v: Vec<f32> =
        t.clone().detach().into_data().convert::<f32>().try_to_vec::<f32>().expect("f32 probabilities");
    v.chunks(e).map(|r| r.iter().map(|x| *x as f64).collect()).collect()
}

impl Objective for RoutedObjective {
    fn extra(&mut self, batch: &TrainingBatch, ctx: &ForwardContext) -> Option<ExtraLoss> {
        if ctx.routes.is_empty() {
            return None;
        }
        let masks = PoolingMasks::new(&batch.obs, self.chunk);
        let pool_triplets = self.lambda_fard > 0.0 || self.evidence.is_some();
        let summary = summarize(&ctx.routes, &masks, self.top_k, pool_triplets);
        let device = batch.actions.device();
        let mut terms = BTreeMap::new();
        let aux = summary.load_balance.clone();
        terms.insert("aux".to_string(), aux.clone().into_scalar::<f32>() as f64);
        let mut weighted = aux.mul_scalar(self.lambda_aux);
        if self.lambda_fard > 0.0 {
            let triplets: Vec<_> = summary.triplets.values().cloned().collect();
            let fard = fard_loss(&triplets, &device);
            terms.insert("fard".to_string(), fard.clone().into_scalar::<f32>() as f64);
            weighted = weighted + fard.mul_scalar(self.lambda_fard);
        }
        if let Some(evidence) = &mut self.evidence {
            for (name, t) in &summary.triplets {
                let (u, g, a) = (host_rows(&t.und), host_rows(&t.gen), host_rows(&t.act));
                for (b, valid) in t.valid.iter().enumerate() {
                    if *valid {
                        evidence.add(name, &u[b], &g[b], &a[b]);
                    }
                }
            }
        }
        if let Some((sums, steps)) = &mut self.usage {
            let mut per_expert = vec![0.0; sums.len()];
            let mut records = 0.0;
            for r in &ctx.routes {
                let [b, t, e] = r.probs.dims();
                let mean = r.probs.clone().detach().reshape([b * t, e]).mean_dim(0);
                for (acc, v) in per_expert.iter_mut().zip(host_rows(&mean).remove(0)) {
                    *acc += v;
                }
                records += 1.0;
            }
            for (s, v) in sums.iter_mut().zip(per_expert) {
                *s += v / records;
            }
            *steps += 1;
        }
        Some(ExtraLoss { weighted, terms })
    }
}
