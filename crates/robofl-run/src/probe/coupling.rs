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
    /// The same two displacements over each owner's frames (every client family, every
    /// server task; the owners' order): the points of the paper's coupling scatter.
    pub by_owner: Vec<OwnerDisplacement>,
    /// Pooled route-to-action coupling per layer and path: the Pearson correlation, over
    /// every probe frame of every owner, of the frame's route displacement (mean TV over its
    /// pooled tokens) with its action displacement (RMS over its chunk). `None` where either
    /// does not vary (a path the intervention leaves alone moves no route).
    pub pooled_correlation: BTreeMap<String, Option<f64>>,
}

/// One owner's displacements under one coupling probe.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct OwnerDisplacement {
    pub owner: String,
    pub route: BTreeMap<String, f64>,
    pub action: f64,
}

/// Running sums of one probe's displacements over some frames: per group the summed TV
/// and its token count; the summed squared action difference and its count.
#[derive(Clone, Default)]
struct Displacement {
    route: BTreeMap<String, (f64, usize)>,
    action: (f64, usize),
}

impl Displacement {
    fn add(&mut self, other: &Displacement) {
        for (group, (sum, n)) in &other.route {
            let entry = self.route.entry(group.clone()).or_insert((0.0, 0));
            entry.0 += sum;
            entry.1 += n;
        }
        self.action.0 += other.action.0;
        self.action.1 += other.action.1;
    }

    fn route_means(&self) -> BTreeMap<String, f64> {
        self.route.iter().map(|(g, (sum, n))| (g.clone(), sum / (*n).max(1) as f64)).collect()
    }

    fn action_rms(&self) -> f64 {
        (self.action.0 / self.action.1.max(1) as f64).sqrt()
    }
}

/// Pearson's correlation of paired values; `None` with fewer than two pairs or where
/// either side does not vary.
pub fn pearson(pairs: &[(f64, f64)]) -> Option<f64> {
    let n = pairs.len() as f64;
    if pairs.len() < 2 {
        return None;
    }
    let (mx, my) = (pairs.iter().map(|p| p.0).sum::<f64>() / n, pairs.iter().map(|p| p.1).sum::<f64>() / n);
    let (mut sxy, mut sxx, mut syy) = (0.0, 0.0, 0.0);
    for (x, y) in pairs {
        sxy += (x - mx) * (y - my);
        sxx += (x - mx).powi(2);
        syy += (y - my).powi(2);
    }
    // Relative to the values' scale, so that rounding noise on a constant is not variation.
    let tiny = |ss: f64, m: f64| ss <= 1e-24 * n * (1.0 + m * m);
    if tiny(sxx, mx) || tiny(syy, my) {
        return None;
    }
    Some((sxy / (sxx * syy).sqrt()).clamp(-1.0, 1.0))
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
    // per probe, per owner: the displacement sums; per probe: every frame's own
    let mut by_owner: Vec<Vec<Displacement>> =
        vec![vec![Displacement::default(); owners.len()]; probes.len()];
    let mut frames_of: Vec<Vec<Displacement>> = vec![Vec::new(); probes.len()];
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
            let b = chunk.len();
            for (p, s) in probed.iter().enumerate() {
                let mut frames = vec![Displacement::default(); b];
                // Tokens are compared position by position over the unchanged forward's
                // pooled tokens (a swapped instruction may pad differently); weights are
                // (batch, token, expert) row-major, so a token's frame is its row / tokens.
                for ((group, w0, keep), (_, w1, _)) in plain.routes.iter().zip(&s.routes) {
                    let tokens_per_frame = (w0.len() / e / b).max(1);
                    for (i, (r0, r1)) in w0.chunks(e).zip(w1.chunks(e)).enumerate() {
                        if keep.as_ref().is_some_and(|k| !k.get(i).copied().unwrap_or(false)) {
                            continue;
                        }
                        let Some(frame) = frames.get_mut(i / tokens_per_frame) else { continue };
                        let entry = frame.route.entry(group.clone()).or_insert((0.0, 0));
                        entry.0 += 0.5 * r0.iter().zip(r1).map(|(x, y)| (*x - *y).abs() as f64).sum::<f64>();
                        entry.1 += 1;
                    }
                }
                for (i, (x, y)) in plain.chunk.iter().zip(&s.chunk).enumerate() {
                    if i % a < real_action_dims {
                        let Some(frame) = frames.get_mut(i / (h * a)) else { continue };
                        frame.action.0 += ((*x - *y) as f64).powi(2);
                        frame.action.1 += 1;
                    }
                }
                for frame in &frames {
                    by_owner[p][index].add(frame);
                }
                frames_of[p].extend(frames);
            }
        }
    }
    probes
        .iter()
        .enumerate()
        .map(|(p, name)| {
            let mut whole = Displacement::default();
            for owner in &by_owner[p] {
                whole.add(owner);
            }
            let pooled_correlation = whole
                .route
                .keys()
                .map(|group| {
                    let pairs: Vec<(f64, f64)> = frames_of[p]
                        .iter()
                        .filter_map(|f| {
                            let (sum, n) = f.route.get(group)?;
                            (*n > 0 && f.action.1 > 0).then(|| (sum / *n as f64, f.action_rms()))
                        })
                        .collect();
                    (group.clone(), pearson(&pairs))
                })
                .collect();
            Coupling {
                probe: name.to_string(),
                route: whole.route_means(),
                action: whole.action_rms(),
                by_owner: owners
                    .iter()
                    .zip(&by_owner[p])
                    .filter(|(_, d)| d.action.1 > 0)
                    .map(|((owner, _, _), d)| OwnerDisplacement {
                        owner: owner.clone(),
                        route: d.route_means(),
                        action: d.action_rms(),
                    })
                    .collect(),
                pooled_correlation,
            }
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

#[cfg(test)]
mod tests {
    use super::pearson;

    #[test]
    fn pooled_coupling_is_pearsons_correlation() {
        // numpy.corrcoef([0.1, 0.4, 0.35, 0.8, 0.6], [0.2, 0.5, 0.3, 0.9, 0.4])[0, 1]
        let pairs = [(0.1, 0.2), (0.4, 0.5), (0.35, 0.3), (0.8, 0.9), (0.6, 0.4)];
        assert!((pearson(&pairs).unwrap() - 0.8743182974883326).abs() < 1e-12);
        let falling = pearson(&[(1.0, 2.0), (2.0, 0.0), (3.0, -2.0)]).unwrap();
        assert!((falling + 1.0).abs() < 1e-12, "{falling}");
        // A route that never moves (a path the intervention leaves alone) couples nothing.
        assert_eq!(pearson(&[(0.3, 1.0), (0.3, 2.0), (0.3, 5.0)]), None);
        assert_eq!(pearson(&[(0.0, 1.0), (0.5, 1.0)]), None);
        assert_eq!(pearson(&[(0.3, 1.0)]), None);
        assert_eq!(pearson(&[]), None);
    }
}
