//! The paper's route-to-action coupling probes ("Routing Coupling and Intervention":
//! instruction substitution; uniformized and scrambled action routers) and FARD's
//! teacher reliability on the probe frames.

use std::collections::BTreeMap;

use burn::tensor::Tensor;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use robofl_adapters::fard::teacher_and_reliability;
use robofl_adapters::init::derive_seed;
use robofl_adapters::{ForwardContext, InterventionScope, PathKind, RouteIntervention};
use robofl_data::TrainingFrame;
use robofl_model::batch::Batcher;
use robofl_model::flow_matching;
use robofl_model::routing::PoolingMasks;
use robofl_model::WorldActionModel;
use serde::Serialize;

use super::{flow_batches, Owner};

/// One coupling probe's displacements (paper, "Routing Coupling and Intervention").
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct Coupling {
    /// `instruction-swap`, `uniform-action-router` or `scrambled-action-router`.
    pub probe: String,
    /// Route displacement per layer and path: the mean total-variation distance
    /// `½ Σ_e |π_e − π'_e|` between the mixing weights of the unchanged and the probed
    /// forward, over the tokens the paper pools (A: the action tokens of every Euler step).
    pub route: BTreeMap<String, f64>,
    /// Action displacement: RMS difference of the sampled chunks (same noise), over the
    /// real action dimensions, in normalized action units.
    pub action: f64,
}

/// One route record of a sampled chunk: its group, the mixing weights of every token
/// (row-major, E per token) and which tokens count (`None`: all).
type SampledRoute = (String, Vec<f32>, Option<Vec<bool>>);

/// What one sampled chunk recorded: the chunk and its route records.
struct Sampled {
    chunk: Vec<f32>,
    routes: Vec<SampledRoute>,
}

/// Sample chunks for `obs` from `x1` with the prefix encoded once, as the policy does,
/// keeping each route's mixing weights and the tokens the paper pools (the prefix's
/// action-path records hold only the state token, which it does not pool: dropped).
fn sample_recorded(
    model: &WorldActionModel,
    obs: &robofl_model::batch::ObservationBatch,
    x1: Tensor<3>,
    intervention: Option<RouteIntervention>,
    seed: u64,
) -> Sampled {
    let mut ctx = ForwardContext::train(seed);
    ctx.training = false;
    ctx.intervention = intervention.map(|i| (InterventionScope::Path(PathKind::Act), i));
    let prefix = model.encode_prefix(obs, &mut ctx);
    let in_prefix = ctx.routes.len();
    let b = obs.batch;
    let chunk = flow_matching::euler_integrate(x1, model.config.inference_steps, |x, t| {
        model.velocity_with_prefix(&prefix, x, &vec![t; b], &mut ctx)
    });
    let masks = PoolingMasks::new(obs, model.config.chunk_size);
    let mut routes = Vec::new();
    for (i, r) in ctx.routes.iter().enumerate() {
        let keep = if i >= in_prefix {
            None
        } else if r.module.triplet().is_some_and(|(_, p)| p == PathKind::Act) {
            continue;
        } else {
            Some(masks.pooled_tokens(r.module))
        };
        let w: Vec<f32> =
            r.weights.clone().into_data().convert::<f32>().try_to_vec::<f32>().expect("f32 weights");
        routes.push((r.module.routing_group(), w, keep));
    }
    Sampled { chunk: chunk.into_data().convert::<f32>().try_to_vec::<f32>().expect("f32 actions"), routes }
}

/// The three coupling probes over every owner's frames (batches of `batch_size`), each
/// against the unchanged forward with the same noise. Instruction substitution gives each
/// frame the instruction of the next owner's first frame (owners in order, cyclically).
pub fn coupling_probes(
    model: &WorldActionModel,
    batcher: &Batcher,
    owners: &[Owner<TrainingFrame>],
    real_action_dims: usize,
    experts: usize,
    batch_size: usize,
    seed: u64,
) -> Vec<Coupling> {
    let device = model.und_token_embed.val().device();
    let (h, a) = (model.config.chunk_size, model.config.action_dim);
    let probes = ["instruction-swap", "uniform-action-router", "scrambled-action-router"];
    // per probe: per group (sum of TV, tokens); (sum of squared action differences, count)
    let mut route: Vec<BTreeMap<String, (f64, usize)>> = vec![BTreeMap::new(); probes.len()];
    let mut action = vec![(0.0f64, 0usize); probes.len()];
    let mut rng = ChaCha8Rng::seed_from_u64(derive_seed(seed, "probe/coupling"));
    let e = experts.max(1);
    for (index, (_, _, frames)) in owners.iter().enumerate() {
        let Some(swap) = owners
            .get((index + 1) % owners.len())
            .and_then(|(_, _, f)| f.first())
            .map(|f| f.observation.instruction.clone())
        else {
            continue;
        };
        for chunk in frames.chunks(batch_size.max(1)) {
            let observations: Vec<&robofl_data::Observation> = chunk.iter().map(|f| &f.observation).collect();
            let swapped: Vec<robofl_data::Observation> = chunk
                .iter()
                .map(|f| robofl_data::Observation { instruction: swap.clone(), ..f.observation.clone() })
                .collect();
            let obs = batcher.observations(&observations, &device);
            let obs_swapped = batcher.observations(&swapped.iter().collect::<Vec<_>>(), &device);
            let x1 = flow_matching::sample_noise([chunk.len(), h, a], &mut rng, &device);
            let draw = rand::Rng::gen::<u64>(&mut rng);
            let plain = sample_recorded(model, &obs, x1.clone(), None, draw);
            let probed = [
                sample_recorded(model, &obs_swapped, x1.clone(), None, draw),
                sample_recorded(model, &obs, x1.clone(), Some(RouteIntervention::Uniform), draw),
                sample_recorded(model, &obs, x1, Some(RouteIntervention::Scrambled), draw),
            ];
            for (p, s) in probed.iter().enumerate() {
                // Tokens are compared position by position over the unchanged forward's
                // pooled tokens (a swapped instruction may pad differently).
                for ((group, w0, keep), (_, w1, _)) in plain.routes.iter().zip(&s.routes) {
                    let entry = route[p].entry(group.clone()).or_insert((0.0, 0));
                    for (i, (r0, r1)) in w0.chunks(e).zip(w1.chunks(e)).enumerate() {
                        if keep.as_ref().is_some_and(|k| !k.get(i).copied().unwrap_or(false)) {
                            continue;
                        }
                        entry.0 += 0.5 * r0.iter().zip(r1).map(|(x, y)| (*x - *y).abs() as f64).sum::<f64>();
                        entry.1 += 1;
                    }
                }
                for (i, (x, y)) in plain.chunk.iter().zip(&s.chunk).enumerate() {
                    if i % a < real_action_dims {
                        action[p].0 += ((*x - *y) as f64).powi(2);
                        action[p].1 += 1;
                    }
                }
            }
        }
    }
    probes
        .iter()
        .enumerate()
        .map(|(p, name)| Coupling {
            probe: name.to_string(),
            route: route[p].iter().map(|(g, (sum, n))| (g.clone(), sum / (*n).max(1) as f64)).collect(),
            action: (action[p].0 / action[p].1.max(1) as f64).sqrt(),
        })
        .collect()
}

/// FARD's teacher reliability `r = Σ_e √(q^U_e q^G_e) · (1 − H(q^UG)/ln E)` of one server
/// MoE on the probe frames: its mean over valid samples, per module triplet.
pub fn fard_reliability(
    model: &WorldActionModel,
    batcher: &Batcher,
    owners: &[Owner<TrainingFrame>],
    top_k: usize,
    batch_size: usize,
    seed: u64,
) -> BTreeMap<String, f64> {
    let mut sums: BTreeMap<String, (f64, usize)> = BTreeMap::new();
    for (name, _, frames) in owners {
        for fb in flow_batches(model, batcher, frames, batch_size, derive_seed(seed, name)) {
            let mut ctx = ForwardContext::eval();
            model.forward(&fb.batch.obs, fb.x_t, &fb.t, &mut ctx);
            let masks = PoolingMasks::new(&fb.batch.obs, model.config.chunk_size);
            let summary = robofl_model::routing::summarize(&ctx.routes, &masks, top_k, true);
            for (triplet, routes) in summary.triplets {
                let (_, reliability) = teacher_and_reliability(routes.und, routes.gen);
                let r: Vec<f32> =
                    reliability.into_data().convert::<f32>().try_to_vec::<f32>().expect("f32 reliability");
                let entry = sums.entry(triplet).or_insert((0.0, 0));
                for (v, valid) in r.iter().zip(&routes.valid) {
                    if *valid {
                        entry.0 += *v as f64;
                        entry.1 += 1;
                    }
                }
            }
        }
    }
    sums.into_iter().map(|(k, (s, n))| (k, s / n.max(1) as f64)).collect()
}
