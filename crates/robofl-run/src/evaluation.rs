//! What each task owner's deployment achieves on its own tasks: closed-loop success on
//! the built-in suite, held-out action error on a dataset.

use std::collections::BTreeMap;

use burn::module::Module;
use robofl_adapters::tensor_store;
use robofl_data::suite::ACTION_DIM;
use robofl_data::Demonstration;
use robofl_federation::engine::RoundRecord;
use robofl_federation::strategy::{Deployment, FederationError};
use robofl_model::batch::Batcher;
use robofl_model::model::{is_action_head_path, is_adapter_path};
use robofl_model::policy::{self, EvalConfig, TaskResult};
use robofl_model::WorldActionModel;
use serde::{Deserialize, Serialize};

use crate::corpus::{Corpus, Silos};
use crate::{RunConfig, RunError};

/// One method's outcome.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct MethodResult {
    pub method: String,
    /// What `overall` and `per_family` measure: `success` (closed loop, built-in suite)
    /// or `held_out_action_mse` (a dataset; lower is better).
    #[serde(default = "success_metric")]
    pub metric: String,
    pub overall: f64,
    pub per_family: BTreeMap<String, f64>,
    pub per_task: Vec<TaskResult>,
    /// Logical MiB per client and round, up + down (fp32).
    pub mib_per_round: f64,
    pub trainable_client_params: usize,
    pub train_seconds: f64,
    pub rounds: Vec<RoundRecord>,
}

fn success_metric() -> String {
    "success".into()
}

/// Each owner's tasks evaluated with its adapter (the frozen base where `deployment` is
/// `None`).
pub fn evaluate_deployment(
    base: &WorldActionModel,
    deployment: Option<&Deployment>,
    silos: &Silos,
    corpus: &Corpus,
    config: &RunConfig,
) -> Result<Vec<TaskResult>, RunError> {
    let eval = EvalConfig { episodes: config.eval_episodes, execute: config.eval_execute, seed: config.seed };
    let mut results = Vec::new();
    for (owner, tasks) in silos.owners() {
        let model = match deployment {
            None => base.clone(),
            Some(d) => {
                let a = d.for_owner(owner);
                let all = tensor_store::merged(&a.adapter, &a.head);
                let m = base.clone().with_adapters(&a.kind, 0);
                tensor_store::apply(m, &all, |p| is_adapter_path(p) || is_action_head_path(p))
                    .map_err(FederationError::from)?
            }
        };
        let model = model.valid();
        match corpus {
            Corpus::Suite(suite) => {
                let batcher = Batcher::new(&base.config, ACTION_DIM);
                let spec = base.config.frame_spec()?;
                results.extend(policy::evaluate(&model, &batcher, &spec, suite, &tasks, &eval));
            }
            Corpus::Dataset { tasks: names, held_out, io, .. } => {
                let batcher = Batcher::new(&base.config, io.action_dim);
                let spec = base.config.frame_spec_for_dataset();
                let demos: Vec<Demonstration> =
                    held_out.iter().filter(|d| tasks.contains(&d.task)).cloned().collect();
                let owner_name = silos.owner_name(owner);
                for (task, mse) in
                    policy::held_out_action_error(&model, &batcher, &spec, &demos, 4, config.seed)
                {
                    results.push(TaskResult {
                        task: names[task].clone(),
                        family: owner_name.clone(),
                        successes: 0,
                        episodes: demos.iter().filter(|d| d.task == task).count(),
                        action_mse: Some(mse),
                    });
                }
            }
        }
    }
    let names = corpus.task_names();
    results.sort_by_key(|r| names.iter().position(|n| *n == r.task));
    Ok(results)
}

/// Mean success, or mean held-out action error when the results carry one.
fn mean_metric(results: &[TaskResult]) -> f64 {
    let errors: Vec<f64> = results.iter().filter_map(|r| r.action_mse).collect();
    if errors.is_empty() {
        policy::mean_success(results)
    } else {
        errors.iter().sum::<f64>() / errors.len() as f64
    }
}

/// Per-task results summarized overall and per family; the accounting fields are zero
/// until the caller fills them.
pub fn summarize(method: &str, results: Vec<TaskResult>) -> MethodResult {
    let mut families: BTreeMap<String, Vec<TaskResult>> = BTreeMap::new();
    for r in &results {
        families.entry(r.family.clone()).or_default().push(r.clone());
    }
    let metric =
        if results.iter().any(|r| r.action_mse.is_some()) { "held_out_action_mse" } else { "success" };
    MethodResult {
        method: method.to_string(),
        metric: metric.to_string(),
        overall: mean_metric(&results),
        per_family: families.into_iter().map(|(f, rs)| (f, mean_metric(&rs))).collect(),
        per_task: results,
        mib_per_round: 0.0,
        trainable_client_params: 0,
        train_seconds: 0.0,
        rounds: Vec::new(),
    }
}
