//! An adapted projection: frozen base `W⁰` plus nothing, one LoRA, or a routed expert bank.

use burn::module::Module;
use burn::tensor::{Device, Tensor};
use serde::{Deserialize, Serialize};

use crate::{
    context::ForwardContext,
    dense::Dense,
    expert_bank::ExpertBank,
    init,
    lora::Lora,
    lora::LoraConfig,
    module_path::ModulePath,
    router::{Gating, RoutingConfig},
};

/// What an adapted projection carries.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "kebab-case", deny_unknown_fields)]
pub enum AdapterKind {
    /// The frozen base alone.
    None,
    /// One LoRA adapter (a client's, or centralized LoRA).
    Lora(LoraConfig),
    /// E LoRA experts and one router (the MoSAIC server, FedMoE clients).
    Experts {
        #[serde(flatten)]
        lora: LoraConfig,
        /// E.
        experts: usize,
        /// k_route.
        top_k: usize,
        /// Top-k unless the FedVLA-style dual gate is asked for; absent in JSON = top-k.
        #[serde(default, skip_serializing_if = "Gating::is_top_k")]
        gating: Gating,
        /// Width of the sample-level task evidence the routers also read (see
        /// [`crate::router`]); 0, or absent in JSON: the paper's router, the token alone.
        #[serde(default, skip_serializing_if = "is_zero")]
        router_context: usize,
    },
}

fn is_zero(n: &usize) -> bool {
    *n == 0
}

/// An adapter kind that cannot be built (from a file or a peer, never trusted).
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum AdapterKindError {
    #[error("{0}")]
    Lora(#[from] crate::lora::LoraConfigError),
    #[error("experts: {0} must be at least 1")]
    Experts(usize),
    #[error("top_k: {top_k} must be in 1..={experts}")]
    TopK { top_k: usize, experts: usize },
    #[error(
        "router_context: {given} is not the width of the task evidence this model provides ({provided})"
    )]
    RouterContext { given: usize, provided: String },
}

impl AdapterKind {
    /// Whether this kind can be attached to modules no narrower than `narrowest`.
    pub fn check(&self, narrowest: usize) -> Result<(), AdapterKindError> {
        match self {
            AdapterKind::None => Ok(()),
            AdapterKind::Lora(lora) => Ok(lora.check(narrowest)?),
            AdapterKind::Experts { lora, experts, top_k, .. } => {
                lora.check(narrowest)?;
                if *experts == 0 {
                    return Err(AdapterKindError::Experts(*experts));
                }
                if *top_k == 0 || top_k > experts {
                    return Err(AdapterKindError::TopK { top_k: *top_k, experts: *experts });
                }
                Ok(())
            }
        }
    }

    /// Whether this kind's routers read task evidence of a width the model provides
    /// (`evidence`: that width, `None` for a model that provides none).
    pub fn check_router_context(&self, evidence: Option<usize>) -> Result<(), AdapterKindError> {
        let given = self.router_context();
        if given == 0 || Some(given) == evidence {
            return Ok(());
        }
        let provided = evidence.map_or_else(|| "none".to_string(), |w| w.to_string());
        Err(AdapterKindError::RouterContext { given, provided })
    }

    /// Width of the task evidence this kind's routers read (0: none).
    pub fn router_context(&self) -> usize {
        match self {
            AdapterKind::Experts { router_context, .. } => *router_context,
            _ => 0,
        }
    }
}

#[derive(Module, Debug)]
pub struct AdaptedLinear {
    pub base: Dense,
    pub lora: Option<Lora>,
    pub experts: Option<ExpertBank>,
    /// This projection's module path.
    #[module(skip)]
    pub path: ModulePath,
}

impl AdaptedLinear {
    /// Build the base from `seed` and the adapter from a seed derived from the path, so
    /// attaching adapters never changes base weights.
    pub fn new(
        path: ModulePath,
        d_in: usize,
        d_out: usize,
        bias: bool,
        kind: &AdapterKind,
        seed: u64,
        device: &Device,
    ) -> Self {
        let base = Dense::new(d_in, d_out, bias, init::derive_seed(seed, &path.to_string()), device);
        Self::with_base(path, base, kind, seed, device)
    }

    /// A projection whose base a checkpoint will overwrite: zero base, adapter as [`Self::new`].
    pub fn zeroed(
        path: ModulePath,
        d_in: usize,
        d_out: usize,
        bias: bool,
        kind: &AdapterKind,
        seed: u64,
        device: &Device,
    ) -> Self {
        Self::with_base(path, Dense::zeros(d_in, d_out, bias, device), kind, seed, device)
    }

    fn with_base(path: ModulePath, base: Dense, kind: &AdapterKind, seed: u64, device: &Device) -> Self {
        let mut out = AdaptedLinear { base, lora: None, experts: None, path };
        out.attach(kind, seed, device);
        out
    }

    /// Replace whatever adapter this projection carries by a fresh one of `kind`.
    pub fn attach(&mut self, kind: &AdapterKind, seed: u64, device: &Device) {
        let (d_in, d_out) = (self.base.d_in(), self.base.d_out());
        let adapter_seed = init::derive_seed(seed, &format!("{}#adapter", self.path));
        self.lora = None;
        self.experts = None;
        match kind {
            AdapterKind::None => {}
            AdapterKind::Lora(c) => self.lora = Some(Lora::new(c, d_in, d_out, adapter_seed, device)),
            AdapterKind::Experts { lora, experts, top_k, gating, router_context } => {
                let routing = RoutingConfig {
                    experts: *experts,
                    top_k: *top_k,
                    gating: *gating,
                    context: *router_context,
                };
                self.experts = Some(ExpertBank::new(lora, routing, d_in, d_out, adapter_seed, device))
            }
        }
    }

    pub fn d_in(&self) -> usize {
        self.base.d_in()
    }

    pub fn d_out(&self) -> usize {
        self.base.d_out()
    }

    /// `W⁰ z (+ b) + adapter(z)` for `z: (B, T, d_in)`. An expert bank records its dense
    /// router probabilities in `ctx` under this module's path.
    pub fn forward(&self, z: Tensor<3>, ctx: &mut ForwardContext) -> Tensor<3> {
        let [b, t, d_in] = z.dims();
        let base = self.base.forward(z.clone());
        if self.lora.is_none() && self.experts.is_none() {
            return base;
        }
        let rows = z.reshape([b * t, d_in]);
        let mut delta = Tensor::<2>::zeros([b * t, self.d_out()], &rows.device());
        if let Some(lora) = &self.lora {
            delta = delta + lora.delta(rows.clone(), ctx);
        }
        if let Some(bank) = &self.experts {
            // each token reads its own sample's evidence: (B, d_c) -> (B·T, d_c)
            let evidence = match (&ctx.route_evidence, bank.router.context_width()) {
                (Some(c), w) if w > 0 && c.dims() == [b, w] => {
                    Some(c.clone().unsqueeze_dim::<3>(1).expand([b, t, w]).reshape([b * t, w]))
                }
                _ => None,
            };
            let (d, route) = bank.delta(rows, evidence, self.path, ctx);
            let e = route.probs.dims()[1];
            ctx.record_route(
                self.path,
                route.probs.reshape([b, t, e]),
                route.active.reshape([b, t, e]),
                route.weights.reshape([b, t, e]),
            );
            delta = delta + d;
        }
        base + delta.reshape([b, t, self.d_out()])
    }
}
