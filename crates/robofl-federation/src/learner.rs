//! One trainable copy of the model with its data, loader and persistent optimizer: what
//! a client holds, and what the server holds for its refinement stage.

use std::sync::Arc;

use robofl_adapters::init::derive_seed;
use robofl_adapters::{tensor_store, AdapterKind, ExpertMixing, TensorMap, TensorStoreError};
use robofl_data::Demonstration;
use robofl_model::batch::Batcher;
use robofl_model::model::{is_action_head_path, is_adapter_path};
use robofl_model::optim::{AdamW, OptimConfig};
use robofl_model::trainer::{self, FrameLoader, LoaderState, NonFinite, Objective, StepLog, TrainConfig};
use robofl_model::{TrainScope, WorldActionModel};

use crate::state::{StateBlob, StateError};

/// A freshly initialised adapter of `kind` (A Kaiming-uniform, B zero) and the base's
/// action head: what every client starts round 1 from.
pub fn fresh_adapter(base: &WorldActionModel, kind: &AdapterKind, seed: u64) -> (TensorMap, TensorMap) {
    let model = base.clone().with_adapters(kind, seed);
    (tensor_store::collect(&model, is_adapter_path), tensor_store::collect(&model, is_action_head_path))
}

/// What every strategy's server refinement stage is built from: the frozen base, the
/// server's residual task group, its optimizer schedule, M steps per round, the
/// server batch size and the strategy's seed.
pub struct ServerSetup<'a> {
    pub base: &'a WorldActionModel,
    pub demos: Arc<[Demonstration]>,
    pub optim: OptimConfig,
    /// M, server steps per round.
    pub steps: usize,
    pub batch_size: usize,
    pub seed: u64,
}

impl ServerSetup<'_> {
    /// The server's learner carrying adapters of `kind`.
    pub fn learner(&self, kind: &AdapterKind) -> Result<Learner, robofl_model::config::ConfigError> {
        Learner::new(
            self.base,
            kind,
            self.demos.clone(),
            self.optim.clone(),
            self.batch_size,
            derive_seed(self.seed, "server"),
        )
    }
}

pub struct Learner {
    /// Frozen base without adapters (autodiff device), to re-attach adapters from.
    base: WorldActionModel,
    model: Option<WorldActionModel>,
    kind: AdapterKind,
    pub optimizer: AdamW,
    loader: FrameLoader,
    batcher: Batcher,
    pub batch_size: usize,
    pub frames: usize,
}

impl Learner {
    pub fn new(
        base: &WorldActionModel,
        kind: &AdapterKind,
        demos: Arc<[Demonstration]>,
        optim: OptimConfig,
        batch_size: usize,
        seed: u64,
    ) -> Result<Self, robofl_model::config::ConfigError> {
        let spec = base.config.frame_spec_for(&demos)?;
        let action_width = robofl_data::frames::action_width(&demos);
        let loader = FrameLoader::new(demos, spec, seed);
        let mut l = Learner {
            base: base.clone(),
            model: None,
            kind: AdapterKind::None,
            optimizer: AdamW::new(optim),
            frames: loader.frames(),
            loader,
            batcher: Batcher::new(&base.config, action_width),
            batch_size,
        };
        l.set_kind(kind, seed);
        Ok(l)
    }

    pub fn kind(&self) -> &AdapterKind {
        &self.kind
    }

    pub fn config(&self) -> &robofl_model::ModelConfig {
        &self.base.config
    }

    /// Attach fresh adapters of `kind` (only when it differs from the current one).
    pub fn set_kind(&mut self, kind: &AdapterKind, seed: u64) {
        if self.model.is_some() && &self.kind == kind {
            return;
        }
        self.kind = kind.clone();
        self.model =
            Some(self.base.clone().with_adapters(kind, seed).with_scope(TrainScope::AdaptersAndHead));
    }

    fn model(&self) -> &WorldActionModel {
        self.model.as_ref().expect("a learner always holds a model")
    }

    /// Adapter factors (and routers) plus the shared action head.
    pub fn exchanged(&self) -> (TensorMap, TensorMap) {
        (
            tensor_store::collect(self.model(), is_adapter_path),
            tensor_store::collect(self.model(), is_action_head_path),
        )
    }

    /// Overwrite adapter and head parameters; every adapter parameter must be present.
    /// On error the learner keeps its previous parameters.
    pub fn load(&mut self, adapter: &TensorMap, head: &TensorMap) -> Result<(), TensorStoreError> {
        let all = tensor_store::merged(adapter, head);
        let updated = tensor_store::apply(self.model().clone(), &all, is_adapter_path)?;
        self.model = Some(updated);
        Ok(())
    }

    /// Parameters (`{prefix}.param.*`), optimizer moments (`{prefix}.optim.*`) and the
    /// loader's position: everything a resumed learner needs besides its data.
    pub fn save_state(&self, blob: &mut StateBlob, prefix: &str) {
        let (adapter, head) = self.exchanged();
        blob.put_tensors(&format!("{prefix}.param"), &tensor_store::merged(&adapter, &head));
        let (moments, meta) = self.optimizer.state_tensors();
        blob.put_tensors(&format!("{prefix}.optim"), &moments);
        for (k, v) in meta {
            blob.put_meta(&format!("{prefix}.optim.{k}"), v);
        }
        blob.put_json(&format!("{prefix}.kind"), &self.kind);
        blob.put_json(&format!("{prefix}.loader"), &self.loader.state());
    }

    /// Continue from [`Learner::save_state`]'s output. On error nothing changes.
    pub fn restore_state(&mut self, blob: &StateBlob, prefix: &str) -> Result<(), StateError> {
        let kind: AdapterKind = blob.json(&format!("{prefix}.kind"))?;
        // A damaged or foreign state must not reach the adapter constructors' invariants.
        self.base
            .config
            .check_adapter_kind(&kind)
            .map_err(|e| blob.error(&format!("metadata '{prefix}.kind'"), e))?;
        let loader_state: LoaderState = blob.json(&format!("{prefix}.loader"))?;
        let params = blob.required_tensors(&format!("{prefix}.param"))?;
        let device = self.base.und_token_embed.val().inner().device();
        let optimizer = AdamW::from_state_tensors(
            &blob.tensors_under(&format!("{prefix}.optim")),
            &blob.meta_under(&format!("{prefix}.optim")),
            self.optimizer.config.clone(),
            &device,
        )
        .map_err(|e| blob.error(&format!("{prefix}.optim"), e))?;
        let model = self.base.clone().with_adapters(&kind, 0).with_scope(TrainScope::AdaptersAndHead);
        let model = tensor_store::apply(model, &params, is_adapter_path)
            .map_err(|e| blob.error(&format!("{prefix}.param"), e))?;
        let mut loader = self.loader.clone();
        loader.restore(&loader_state).map_err(|e| blob.error(&format!("{prefix}.loader"), e))?;
        self.kind = kind;
        self.model = Some(model);
        self.optimizer = optimizer;
        self.loader = loader;
        Ok(())
    }

    /// `steps` optimizer steps that update the selection routers alone (experts, head and
    /// their moments untouched), the experts mixed by `mixing`; otherwise as
    /// [`Learner::train`].
    pub fn train_routers(
        &mut self,
        steps: usize,
        seed: u64,
        mixing: ExpertMixing,
        objective: &mut dyn Objective,
    ) -> Result<Vec<StepLog>, NonFinite> {
        self.optimizer.routers_only = true;
        let logs = self.steps(steps, seed, mixing, objective);
        self.optimizer.routers_only = false;
        logs
    }

    /// `steps` optimizer steps; a non-finite loss, gradient or learning rate stops them.
    pub fn train(
        &mut self,
        steps: usize,
        seed: u64,
        objective: &mut dyn Objective,
    ) -> Result<Vec<StepLog>, NonFinite> {
        self.steps(steps, seed, ExpertMixing::Routed, objective)
    }

    fn steps(
        &mut self,
        steps: usize,
        seed: u64,
        mixing: ExpertMixing,
        objective: &mut dyn Objective,
    ) -> Result<Vec<StepLog>, NonFinite> {
        let model = self.model.take().expect("a learner always holds a model");
        let config = TrainConfig { mixing, ..TrainConfig::new(steps, self.batch_size, seed) };
        let (model, logs) = trainer::train(
            model,
            &mut self.loader,
            &self.batcher,
            &mut self.optimizer,
            &config,
            objective,
            |_| {},
        );
        self.model = Some(model);
        logs
    }
}
