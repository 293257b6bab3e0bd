//! A routed bank of E LoRA experts on one projection (paper, "Routed Expert Integration"):
//!
//! `h(z) = W⁰ z + γ Σ_e π_e(z) B_e A_e z`, `γ = α / r`,
//!
//! with π the router's renormalised top-k weights. Expert `e` is slot `e`: MoSAIC installs
//! client `e`'s upload there.

use burn::module::{Module, Param};
use burn::tensor::{Device, Tensor, TensorData};

use crate::{
    context::{ForwardContext, RouteIntervention},
    init,
    lora::LoraConfig,
    module_path::ModulePath,
    router::{sampled_top1, top_k_gated, Router, RouterOutput, RoutingConfig},
};

#[derive(Module, Debug)]
pub struct ExpertBank {
    /// A_e stacked, `(E, r, d_in)`.
    pub lora_a: Param<Tensor<3>>,
    /// B_e stacked, `(E, d_out, r)`.
    pub lora_b: Param<Tensor<3>>,
    pub router: Router,
    #[module(skip)]
    pub scale: f32,
    #[module(skip)]
    pub dropout: f32,
}

impl ExpertBank {
    /// Fresh experts (A Kaiming-uniform, B zero) and router.
    pub fn new(
        config: &LoraConfig,
        routing: RoutingConfig,
        d_in: usize,
        d_out: usize,
        seed: u64,
        device: &Device,
    ) -> Self {
        let r = config.rank;
        let experts = routing.experts;
        let a = init::uniform(experts * r * d_in, init::kaiming_uniform_bound(d_in), seed);
        ExpertBank {
            lora_a: Param::from_tensor(init::tensor(a, [experts, r, d_in], device)),
            lora_b: Param::from_tensor(Tensor::zeros([experts, d_out, r], device)),
            router: Router::new(d_in, routing, seed ^ 0x5eed_0f70_07e5, device),
            scale: config.scale(),
            dropout: config.dropout,
        }
    }

    pub fn experts(&self) -> usize {
        self.lora_a.val().dims()[0]
    }

    /// `(γ Σ_e π_e B_e A_e dropout(z), route)` for rows `z: (N, d_in)` (and their task
    /// evidence `(N, d_context)`, which a router with a context weight reads); the route holds
    /// the dense router probabilities and which experts each row used. A probe's
    /// intervention on `module`'s path replaces π (never the recorded probabilities), and
    /// so does training under [`crate::ExpertMixing::SampledTop1`].
    pub fn delta(
        &self,
        z: Tensor<2>,
        evidence: Option<Tensor<2>>,
        module: ModulePath,
        ctx: &mut ForwardContext,
    ) -> (Tensor<2>, RouterOutput) {
        let [e, r, d_in] = self.lora_a.val().dims();
        let d_out = self.lora_b.val().dims()[1];
        let n = z.dims()[0];
        let mut route = self.router.forward(z.clone(), evidence);
        if let Some(intervention) = ctx.intervention_for(module) {
            let (weights, active) = intervened_weights(&route.probs, intervention, self.router.top_k, ctx);
            (route.weights, route.active) = (weights, active);
        } else if let Some(temperature) = ctx.sampling_temperature() {
            let noise = ctx.gumbel_noise([n, e], &z.device());
            (route.weights, route.active) = sampled_top1(route.probs.clone(), noise, temperature);
        }
        let z = ctx.dropout(z, self.dropout);
        // 1. every expert's A at once: (N, d_in) x (d_in, E·r) -> (N, E, r)
        let a_all = self.lora_a.val().reshape([e * r, d_in]).transpose();
        let h = z.matmul(a_all).reshape([n, e, r]);
        // 2. weight each expert's rank-r code by π_e: (N, E, r)
        let h = h * route.weights.clone().unsqueeze_dim::<3>(2);
        // 3. every expert's B at once: (N, E·r) x (E·r, d_out)
        let b_all = self.lora_b.val().swap_dims(1, 2).reshape([e * r, d_out]);
        let delta = h.reshape([n, e * r]).matmul(b_all).mul_scalar(self.scale);
        (delta, route)
    }
}

/// π and its mask under a probe's intervention, from the router's dense `probs: (N, E)`.
fn intervened_weights(
    probs: &Tensor<2>,
    intervention: RouteIntervention,
    top_k: usize,
    ctx: &mut ForwardContext,
) -> (Tensor<2>, Tensor<2>) {
    let [n, e] = probs.dims();
    let device = probs.device();
    let table = |values: Vec<f32>| Tensor::<2>::from_data(TensorData::new(values, [n, e]), &device);
    match intervention {
        RouteIntervention::Uniform => {
            (Tensor::ones([n, e], &device).div_scalar(e as f32), Tensor::ones([n, e], &device))
        }
        RouteIntervention::Expert(slot) => {
            let one_hot: Vec<f32> = (0..n * e).map(|i| if i % e == slot { 1.0 } else { 0.0 }).collect();
            (table(one_hot.clone()), table(one_hot))
        }
        RouteIntervention::Scrambled => {
            let p: Vec<f32> = probs
                .clone()
                .detach()
                .into_data()
                .convert::<f32>()
                .try_to_vec::<f32>()
                .expect("f32 probabilities");
            let mut scrambled = Vec::with_capacity(n * e);
            for row in p.chunks(e) {
                // Fisher–Yates from the forward's RNG
                let mut order: Vec<usize> = (0..e).collect();
                for i in (1..e).rev() {
                    let j = ((ctx.uniform_draw() * (i + 1) as f32) as usize).min(i);
                    order.swap(i, j);
                }
                scrambled.extend(order.iter().map(|&j| row[j]));
            }
            top_k_gated(table(scrambled), top_k)
        }
    }
}
