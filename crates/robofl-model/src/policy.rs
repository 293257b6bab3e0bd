//! Closed-loop evaluation on the built-in suite: every episode of every task runs in one
//! batch; each policy call samples an action chunk (prefix encoded once, 10 Euler steps)
//! and the first `execute` actions are executed open-loop.

use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use robofl_data::frames::{episode_seed, Split};
use robofl_data::suite::{TaskId, TaskSuite, World, ACTION_DIM};
use robofl_data::{FrameSpec, Observation};
use serde::{Deserialize, Serialize};

use crate::batch::Batcher;
use crate::data_parallel::{self, DEFAULT_SHARDS};
use crate::flow_matching::sample_noise;
use crate::model::WorldActionModel;

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct EvalConfig {
    /// Held-out episodes per task.
    pub episodes: usize,
    /// Actions executed from each predicted chunk (execution horizon).
    pub execute: usize,
    pub seed: u64,
}

impl Default for EvalConfig {
    fn default() -> Self {
        EvalConfig { episodes: 10, execute: 4, seed: 0 }
    }
}

/// Success of one task over its evaluation episodes.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct TaskResult {
    pub task: String,
    pub family: String,
    pub successes: usize,
    pub episodes: usize,
    /// Held-out action error instead of success (recorded data, no simulator).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub action_mse: Option<f64>,
}

impl TaskResult {
    pub fn rate(&self) -> f64 {
        self.successes as f64 / self.episodes.max(1) as f64
    }
}

/// Mean success rate over tasks.
pub fn mean_success(results: &[TaskResult]) -> f64 {
    if results.is_empty() {
        return 0.0;
    }
    results.iter().map(TaskResult::rate).sum::<f64>() / results.len() as f64
}

struct Episode {
    task: TaskId,
    history: Vec<World>,
}

/// Evaluate `model` (on a device without autodiff) on `tasks`, held-out seeds.
pub fn evaluate(
    model: &WorldActionModel,
    batcher: &Batcher,
    spec: &FrameSpec,
    suite: &TaskSuite,
    tasks: &[TaskId],
    config: &EvalConfig,
) -> Vec<TaskResult> {
    let device = model.und_token_embed.val().device();
    let mut rng = ChaCha8Rng::seed_from_u64(config.seed ^ 0xe7a1);
    let mut episodes: Vec<Episode> = tasks
        .iter()
        .flat_map(|&task| {
            (0..config.episodes).map(move |e| Episode {
                task,
                history: vec![suite.reset(task, episode_seed(Split::Eval, config.seed, task, e))],
            })
        })
        .collect();
    let (h, a) = (model.config.chunk_size, model.config.action_dim);
    let execute = config.execute.clamp(1, h);
    loop {
        let live: Vec<usize> =
            (0..episodes.len()).filter(|&i| !episodes[i].history.last().unwrap().done()).collect();
        if live.is_empty() {
            break;
        }
        let observations: Vec<Observation> = live
            .iter()
            .map(|&i| {
                let ep = &episodes[i];
                let now = ep.history.len() - 1;
                let past = now.saturating_sub(spec.history_stride);
                spec.observe(&suite.task(ep.task).instruction, &ep.history[now], &ep.history[past])
            })
            .collect();
        let refs: Vec<&Observation> = observations.iter().collect();
        let obs = batcher.observations(&refs, &device);
        let noise = sample_noise([live.len(), h, a], &mut rng, &device);
        let chunk = data_parallel::sample_actions(model, &obs, noise, DEFAULT_SHARDS);
        let chunk: Vec<f32> = chunk.into_data().convert::<f32>().try_to_vec::<f32>().expect("f32 actions");
        for (row, &i) in live.iter().enumerate() {
            let ep = &mut episodes[i];
            for step in 0..execute {
                let mut world = ep.history.last().unwrap().clone();
                if world.done() {
                    break;
                }
                let o = (row * h + step) * a;
                let mut action = [0f32; ACTION_DIM];
                let real = ACTION_DIM.min(a);
                action[..real].copy_from_slice(&chunk[o..o + real]);
                world.step(action);
                ep.history.push(world);
            }
        }
    }
    tasks
        .iter()
        .map(|&task| {
            let eps: Vec<&Episode> = episodes.iter().filter(|e| e.task == task).collect();
            TaskResult {
                task: suite.task(task).name.clone(),
                family: suite.task(task).family.name().to_string(),
                successes: eps.iter().filter(|e| e.history.last().unwrap().succeeded).count(),
                episodes: eps.len(),
                action_mse: None,
            }
        })
        .collect()
}

/// Held-out action error of `model` on recorded demonstrations (datasets have no
/// simulator to close the loop in): at every `stride`-th frame of each demonstration a
/// chunk is sampled (seeded noise) and compared with the recorded chunk, in the model's
/// normalized action units, over valid steps and real dimensions. Returns the mean
/// squared error of each demonstration's task, in the order tasks first appear.
pub fn held_out_action_error(
    model: &WorldActionModel,
    batcher: &Batcher,
    spec: &FrameSpec,
    demos: &[robofl_data::Demonstration],
    stride: usize,
    seed: u64,
) -> Vec<(TaskId, f64)> {
    let device = model.und_token_embed.val().device();
    let mut rng = ChaCha8Rng::seed_from_u64(seed ^ 0x00ff_113e);
    let (h, a) = (model.config.chunk_size, model.config.action_dim);
    let mut per_task: Vec<(TaskId, f64, usize)> = Vec::new();
    for demo in demos {
        let frames: Vec<robofl_data::TrainingFrame> =
            (0..demo.len()).step_by(stride.max(1)).map(|t| spec.frame(demo, t)).collect();
        if frames.is_empty() {
            continue;
        }
        let observations: Vec<&Observation> = frames.iter().map(|f| &f.observation).collect();
        let obs = batcher.observations(&observations, &device);
        let noise = sample_noise([frames.len(), h, a], &mut rng, &device);
        let chunk = data_parallel::sample_actions(model, &obs, noise, DEFAULT_SHARDS);
        let chunk: Vec<f32> = chunk.into_data().convert::<f32>().try_to_vec::<f32>().expect("f32 actions");
        let real = demo.action_width().min(a);
        let (mut sum, mut count) = (0f64, 0usize);
        for (i, f) in frames.iter().enumerate() {
            for step in 0..h {
                if !f.action_valid[step] {
                    continue;
                }
                for d in 0..real {
                    let diff = chunk[(i * h + step) * a + d] - f.actions[step * a + d];
                    sum += (diff as f64).powi(2);
                    count += 1;
                }
            }
        }
        match per_task.iter_mut().find(|(t, _, _)| *t == demo.task) {
            Some(entry) => {
                entry.1 += sum;
                entry.2 += count;
            }
            None => per_task.push((demo.task, sum, count)),
        }
    }
    per_task.into_iter().map(|(t, s, n)| (t, s / n.max(1) as f64)).collect()
}
