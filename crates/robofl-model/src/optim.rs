//! Training primitives (paper, "Federated Optimization"): AdamW with lr 1e-4, betas
//! (0.9, 0.95), eps 1e-8, weight decay 0.01; global gradient-norm clipping at 1.0; linear
//! warmup then cosine decay from 1e-4 to 1e-5.
//!
//! AdamW is written here rather than taken from burn because its state must be keyed by
//! module path: that is what a safetensors checkpoint stores, and what lets the MoSAIC
//! server's optimizer state persist across expert replacement (an installed upload keeps
//! its slot's path). The update is PyTorch's `torch.optim.AdamW` (decoupled weight decay,
//! bias-corrected moments, per-parameter step counts).

use std::collections::BTreeMap;
use std::path::Path;

use burn::module::{Module, ModuleMapper, ModuleVisitor, Param};
use burn::optim::GradientsParams;
use burn::tensor::{DType, Device, Tensor};
use robofl_adapters::{tensor_store, HostTensor, TensorMap, TensorStoreError};
use serde::{Deserialize, Serialize};

/// A schedule that would train on nothing or on NaN; each names its field.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum OptimConfigError {
    #[error("lr: {0} must be finite and greater than 0")]
    Lr(f64),
    #[error("final_lr: {final_lr} must be finite, greater than 0 and at most lr = {lr}")]
    FinalLr { final_lr: f64, lr: f64 },
}

/// Why saved optimizer state cannot be restored.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum OptimStateError {
    #[error("metadata 'format' is not robofl-adamw-v1")]
    Format,
    #[error("metadata '{0}' missing")]
    Metadata(&'static str),
    #[error("tensor '{0}' missing")]
    Tensor(String),
}

/// Optimizer and schedule settings; defaults are the paper's.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct OptimConfig {
    /// Peak learning rate.
    pub lr: f64,
    /// Final learning rate of the cosine decay.
    pub final_lr: f64,
    pub beta1: f64,
    pub beta2: f64,
    pub eps: f64,
    pub weight_decay: f64,
    /// Global gradient-norm clipping threshold (`None` disables).
    pub max_grad_norm: Option<f64>,
    pub warmup_steps: usize,
    /// Step at which the cosine decay reaches `final_lr` (counted from step 0, warmup
    /// included).
    pub decay_steps: usize,
    /// Learning-rate multiplier of the selection routers (parameters under a `router`
    /// module): 1 trains them at the experts' rate.
    pub router_lr_scale: f64,
}

impl Default for OptimConfig {
    fn default() -> Self {
        OptimConfig {
            lr: 1e-4,
            final_lr: 1e-5,
            beta1: 0.9,
            beta2: 0.95,
            eps: 1e-8,
            weight_decay: 0.01,
            max_grad_norm: Some(1.0),
            warmup_steps: 2_500,
            decay_steps: 50_000,
            router_lr_scale: 1.0,
        }
    }
}

impl OptimConfig {
    /// Learning rate of (0-based) step `step`, as openpi's `CosineDecaySchedule`:
    /// linear warmup from `lr / (warmup + 1)` to `lr` over `warmup_steps`, then cosine
    /// from `lr` to `final_lr` over the remaining `decay_steps − warmup_steps` steps,
    /// constant afterwards.
    pub fn lr_at(&self, step: usize) -> f64 {
        let w = self.warmup_steps as f64;
        let s = step as f64;
        if step < self.warmup_steps {
            let init = self.lr / (w + 1.0);
            return init + (self.lr - init) * s / w;
        }
        let span = (self.decay_steps.saturating_sub(self.warmup_steps)).max(1) as f64;
        let progress = ((s - w) / span).min(1.0);
        let cosine = 0.5 * (1.0 + (std::f64::consts::PI * progress).cos());
        self.final_lr + (self.lr - self.final_lr) * cosine
    }
}

/// Adam moments of one parameter, flattened.
struct Moments {
    step: u64,
    exp_avg: Tensor<1>,
    exp_avg_sq: Tensor<1>,
}

pub struct AdamW {
    pub config: OptimConfig,
    /// Completed optimizer steps (drives the schedule).
    pub step: usize,
    /// While set, steps update the selection routers alone: every other parameter and its
    /// moments stay as they are (the MoSAIC server's router warm-up).
    pub routers_only: bool,
    state: BTreeMap<String, Moments>,
}

/// What one optimizer step did.
#[derive(Clone, Copy, Debug)]
pub struct StepReport {
    pub lr: f64,
    /// Global gradient norm before clipping.
    pub grad_norm: f64,
}

struct PathTracker(Vec<String>);

impl PathTracker {
    fn key(&self) -> String {
        self.0.join(".")
    }
}

/// `‖g‖₂` over every gradient of `module` present in `grads`.
pub fn global_grad_norm<M: Module>(module: &M, grads: &GradientsParams) -> f64 {
    struct Norm<'a> {
        grads: &'a GradientsParams,
        sum_sq: f64,
    }
    impl ModuleVisitor for Norm<'_> {
        fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
            if let Some(g) = self.grads.get::<D>(param.id) {
                self.sum_sq += g.square().sum().into_scalar::<f32>() as f64;
            }
        }
    }
    let mut n = Norm { grads, sum_sq: 0.0 };
    module.visit(&mut n);
    n.sum_sq.sqrt()
}

/// PyTorch's `clip_grad_norm_` factor: `min(1, max_norm / (‖g‖ + 1e-6))`.
pub fn clip_factor(grad_norm: f64, max_norm: Option<f64>) -> f64 {
    match max_norm {
        Some(m) => (m / (grad_norm + 1e-6)).min(1.0),
        None => 1.0,
    }
}

impl OptimConfig {
    pub fn check(&self) -> Result<(), OptimConfigError> {
        if !(self.lr.is_finite() && self.lr > 0.0) {
            return Err(OptimConfigError::Lr(self.lr));
        }
        if !(self.final_lr.is_finite() && self.final_lr > 0.0 && self.final_lr <= self.lr) {
            return Err(OptimConfigError::FinalLr { final_lr: self.final_lr, lr: self.lr });
        }
        Ok(())
    }
}

impl AdamW {
    pub fn new(config: OptimConfig) -> Self {
        AdamW { config, step: 0, routers_only: false, state: BTreeMap::new() }
    }

    /// One step on every parameter of `module` that has a gradient: global-norm clip,
    /// then AdamW at the scheduled learning rate. A non-finite gradient norm or learning
    /// rate leaves `module` and the moments untouched (the report says which).
    pub fn step<M: Module>(&mut self, module: M, grads: GradientsParams) -> (M, StepReport) {
        let grad_norm = global_grad_norm(&module, &grads);
        let lr = self.config.lr_at(self.step);
        if !grad_norm.is_finite() || !lr.is_finite() {
            return (module, StepReport { lr, grad_norm });
        }
        let clip = clip_factor(grad_norm, self.config.max_grad_norm);
        let mut updater = Updater { opt: self, grads, lr, clip, path: PathTracker(Vec::new()) };
        let module = module.map(&mut updater);
        self.step += 1;
        (module, StepReport { lr, grad_norm })
    }

    /// Moments as tensors `{path}.exp_avg`, `{path}.exp_avg_sq`, step counts in metadata.
    pub fn state_tensors(&self) -> (TensorMap, BTreeMap<String, String>) {
        let mut tensors = TensorMap::new();
        let mut steps = BTreeMap::new();
        for (path, m) in &self.state {
            tensors.insert(format!("{path}.exp_avg"), HostTensor::from_tensor(&m.exp_avg));
            tensors.insert(format!("{path}.exp_avg_sq"), HostTensor::from_tensor(&m.exp_avg_sq));
            steps.insert(path.clone(), m.step);
        }
        let mut meta = BTreeMap::new();
        meta.insert("format".into(), "robofl-adamw-v1".into());
        meta.insert("step".into(), self.step.to_string());
        meta.insert("param_steps".into(), serde_json::to_string(&steps).expect("serializable"));
        meta.insert("config".into(), serde_json::to_string(&self.config).expect("serializable"));
        (tensors, meta)
    }

    pub fn save(&self, file: &Path) -> Result<(), TensorStoreError> {
        let (t, m) = self.state_tensors();
        tensor_store::save(file, &t, &m)
    }

    /// Restore state written by [`AdamW::save`]; the schedule settings come from `config`.
    pub fn load(file: &Path, config: OptimConfig, device: &Device) -> Result<Self, TensorStoreError> {
        let (tensors, meta) = tensor_store::load(file)?;
        Self::from_state_tensors(&tensors, &meta, config, device)
            .map_err(|e| TensorStoreError::Format { file: file.to_path_buf(), reason: e.to_string() })
    }

    /// Restore what [`AdamW::state_tensors`] returned; the error says which entry is bad.
    pub fn from_state_tensors(
        tensors: &TensorMap,
        meta: &BTreeMap<String, String>,
        config: OptimConfig,
        device: &Device,
    ) -> Result<Self, OptimStateError> {
        if meta.get("format").map(String::as_str) != Some("robofl-adamw-v1") {
            return Err(OptimStateError::Format);
        }
        let step = meta.get("step").and_then(|s| s.parse().ok()).ok_or(OptimStateError::Metadata("step"))?;
        let steps: BTreeMap<String, u64> = meta
            .get("param_steps")
            .and_then(|s| serde_json::from_str(s).ok())
            .ok_or(OptimStateError::Metadata("param_steps"))?;
        let mut state = BTreeMap::new();
        for (path, param_step) in steps {
            let get = |suffix: &str| {
                let key = format!("{path}.{suffix}");
                tensors.get(&key).ok_or(OptimStateError::Tensor(key))
            };
            let (m, v) = (get("exp_avg")?, get("exp_avg_sq")?);
            state.insert(
                path,
                Moments { step: param_step, exp_avg: m.to_tensor(device), exp_avg_sq: v.to_tensor(device) },
            );
        }
        Ok(AdamW { config, step, routers_only: false, state })
    }
}

/// `replace` applied to the tensor's value off the autodiff graph, returned as a fresh
/// leaf with the autodiff association and gradient requirement the tensor had: what
/// rewriting a parameter's value (an optimizer update, a narrower storage dtype) needs.
pub fn replace_leaf<const D: usize>(
    tensor: Tensor<D>,
    replace: impl FnOnce(Tensor<D>) -> Tensor<D>,
) -> Tensor<D> {
    let (autodiff, required) = (tensor.is_autodiff(), tensor.is_require_grad());
    let mut fresh = replace(tensor.inner());
    if autodiff {
        fresh = Tensor::from_inner(fresh);
    }
    if required {
        fresh = fresh.require_grad();
    }
    fresh
}

struct Updater<'a> {
    opt: &'a mut AdamW,
    grads: GradientsParams,
    lr: f64,
    clip: f64,
    path: PathTracker,
}

impl ModuleMapper for Updater<'_> {
    fn enter_module(&mut self, name: &str, _: &str) {
        self.path.0.push(name.to_string());
    }
    fn exit_module(&mut self, _: &str, _: &str) {
        self.path.0.pop();
    }
    fn map_float<const D: usize>(&mut self, param: Param<Tensor<D>>) -> Param<Tensor<D>> {
        let Some(grad) = self.grads.remove::<D>(param.id) else { return param };
        let is_router = self.path.0.iter().any(|m| m == "router");
        if self.opt.routers_only && !is_router {
            return param;
        }
        let (id, tensor, mapper) = param.consume();
        let c = &self.opt.config;
        let lr = if is_router { self.lr * c.router_lr_scale } else { self.lr };
        let shape = tensor.dims();
        let n: usize = shape.iter().product();
        let updated = replace_leaf(tensor, |value| {
            // A parameter held narrower than f32 (a bf16 base under `TrainScope::Full`) is
            // updated in f32 and rounded back once.
            let stored = value.dtype();
            let p = value.reshape([n]).cast(DType::F32);
            let g = grad.inner().reshape([n]).mul_scalar(self.clip);
            let device = p.device();
            let entry = self.opt.state.entry(self.path.key()).or_insert_with(|| Moments {
                step: 0,
                exp_avg: Tensor::zeros([n], &device),
                exp_avg_sq: Tensor::zeros([n], &device),
            });
            entry.step += 1;
            let (b1, b2) = (c.beta1, c.beta2);
            entry.exp_avg = entry.exp_avg.clone().mul_scalar(b1) + g.clone().mul_scalar(1.0 - b1);
            entry.exp_avg_sq = entry.exp_avg_sq.clone().mul_scalar(b2) + g.square().mul_scalar(1.0 - b2);
            let bc1 = 1.0 - b1.powi(entry.step as i32);
            let bc2 = 1.0 - b2.powi(entry.step as i32);
            // p ← p − lr·wd·p, then p ← p − (lr / bc1) · m / (√v / √bc2 + eps)
            let decayed = p.mul_scalar(1.0 - lr * c.weight_decay);
            let denom = entry.exp_avg_sq.clone().sqrt().div_scalar(bc2.sqrt()).add_scalar(c.eps);
            let updated = decayed - (entry.exp_avg.clone() / denom).mul_scalar(lr / bc1);
            updated.reshape(shape).cast(stored)
        });
        Param::from_mapped_value(id, updated, mapper)
    }
}
