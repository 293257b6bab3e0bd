//! What a run trains and evaluates on, and who owns which tasks.

use robofl_data::frames::collect_demonstrations;
use robofl_data::io::PolicyIo;
use robofl_data::manifest::Manifest;
use robofl_data::suite::{TaskId, TaskSuite};
use robofl_data::Demonstration;
use robofl_model::ModelConfig;

use crate::{RunConfig, RunError};

/// The task silos of a manifest, as task ids of the corpus.
pub struct Silos {
    /// Each client's name and tasks, by slot.
    pub clients: Vec<(String, Vec<TaskId>)>,
    /// The server's residual group.
    pub server: Vec<TaskId>,
}

impl Silos {
    pub fn new(manifest: &Manifest, task_names: &[String]) -> Result<Self, RunError> {
        manifest.check_against(task_names.iter().map(String::as_str))?;
        let ids = |names: &[String]| {
            names
                .iter()
                .map(|n| task_names.iter().position(|t| t == n).expect("checked against the tasks"))
                .collect()
        };
        Ok(Silos {
            clients: manifest
                .clients
                .iter()
                .enumerate()
                .map(|(k, c)| (manifest.client_name(k), ids(&c.tasks)))
                .collect(),
            server: ids(&manifest.server.tasks),
        })
    }

    /// Every owner (client slot, then `None` for the server) with its tasks.
    pub fn owners(&self) -> Vec<(Option<usize>, Vec<TaskId>)> {
        let mut out: Vec<(Option<usize>, Vec<TaskId>)> =
            self.clients.iter().enumerate().map(|(k, (_, t))| (Some(k), t.clone())).collect();
        out.push((None, self.server.clone()));
        out
    }

    pub fn owner_name(&self, owner: Option<usize>) -> String {
        match owner {
            Some(k) => self.clients[k].0.clone(),
            None => "server".to_string(),
        }
    }
}

/// What a run trains and evaluates on.
pub enum Corpus {
    /// The built-in suite: demonstrations recorded on demand, closed-loop evaluation.
    Suite(TaskSuite),
    /// A LeRobot dataset: recorded training episodes, held-out episodes per task, and the
    /// I/O contract its policies are served under.
    Dataset { tasks: Vec<String>, train: Vec<Demonstration>, held_out: Vec<Demonstration>, io: Box<PolicyIo> },
}

impl Corpus {
    pub fn load(config: &RunConfig, model: &ModelConfig) -> Result<Self, RunError> {
        let Some(dataset) = &config.dataset else {
            return Ok(Corpus::Suite(config.action_frames.builtin_suite()));
        };
        let loaded = robofl_lerobot::load_demonstrations(dataset, &model.frame_spec_for_dataset(), None)?;
        let (mut train, mut held_out) = (Vec::new(), Vec::new());
        for task in 0..loaded.tasks.len() {
            let episodes: Vec<&Demonstration> =
                loaded.demonstrations.iter().filter(|d| d.task == task).collect();
            // Keep at least one episode of every task for training.
            let hold = config.eval_holdout_episodes.min(episodes.len().saturating_sub(1));
            let (t, h) = episodes.split_at(episodes.len() - hold);
            train.extend(t.iter().map(|d| (*d).clone()));
            held_out.extend(h.iter().map(|d| (*d).clone()));
        }
        Ok(Corpus::Dataset { tasks: loaded.tasks, train, held_out, io: Box::new(loaded.io) })
    }

    pub fn task_names(&self) -> Vec<String> {
        match self {
            Corpus::Suite(suite) => suite.tasks.iter().map(|t| t.name.clone()).collect(),
            Corpus::Dataset { tasks, .. } => tasks.clone(),
        }
    }

    /// Training demonstrations of `tasks` (the suite records `episodes` per task).
    pub fn training(&self, tasks: &[TaskId], episodes: usize, seed: u64, noise: f32) -> Vec<Demonstration> {
        match self {
            Corpus::Suite(suite) => collect_demonstrations(suite, tasks, episodes, seed, noise),
            Corpus::Dataset { train, .. } => {
                train.iter().filter(|d| tasks.contains(&d.task)).cloned().collect()
            }
        }
    }

    /// The base's pretraining corpus: as [`Corpus::training`], but the built-in suite's
    /// episodes are recorded on robots that read the table's axes, whatever the run's
    /// `action_frames` — the base comes from elsewhere than the federation's robots.
    pub fn pretraining(&self, episodes: usize, seed: u64, noise: f32) -> Vec<Demonstration> {
        let tasks: Vec<TaskId> = (0..self.task_names().len()).collect();
        match self {
            Corpus::Suite(suite) => collect_demonstrations(
                &suite.clone().with_table_action_frames(),
                &tasks,
                episodes,
                seed,
                noise,
            ),
            Corpus::Dataset { .. } => self.training(&tasks, episodes, seed, noise),
        }
    }

    /// The data contract of a dataset; none for the built-in suite.
    pub fn io(&self) -> Option<&PolicyIo> {
        match self {
            Corpus::Suite(_) => None,
            Corpus::Dataset { io, .. } => Some(io),
        }
    }
}

#[cfg(test)]
mod tests {
    use robofl_data::suite::ActionFrame;
    use robofl_data::EpisodeFrames;

    use super::*;
    use crate::config::ActionFrames;

    fn frames_of(demos: &[Demonstration]) -> Vec<ActionFrame> {
        demos
            .iter()
            .map(|d| match &d.frames {
                EpisodeFrames::Simulated(worlds) => worlds[0].action_frame,
                EpisodeFrames::Recorded(_) => unreachable!("the suite records simulated episodes"),
            })
            .collect()
    }

    #[test]
    fn per_family_robots_record_the_federation_but_not_the_base() {
        let mut config = RunConfig::embedded_default();
        config.action_frames = ActionFrames::PerFamily;
        let model = ModelConfig::load(&config.model).unwrap();
        let corpus = Corpus::load(&config, &model).unwrap();
        // Task 4 is press_red (quarter turn), task 8 push_red_left (half turn).
        assert_eq!(
            frames_of(&corpus.training(&[4, 8], 1, 3, 0.0)),
            [ActionFrame::QuarterTurn, ActionFrame::HalfTurn]
        );
        let pretraining = corpus.pretraining(1, 3, 0.3);
        assert_eq!(pretraining.len(), 16);
        assert!(frames_of(&pretraining).iter().all(|f| *f == ActionFrame::Table));
        config.action_frames = ActionFrames::Table;
        let table = Corpus::load(&config, &model).unwrap();
        assert!(frames_of(&table.training(&[4, 8], 1, 3, 0.0)).iter().all(|f| *f == ActionFrame::Table));
    }
}
