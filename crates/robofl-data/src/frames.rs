//! Demonstrations and the frame sampler.
//!
//! A [`Demonstration`] keeps every world state of one episode; frames are cut from it on
//! demand. A [`TrainingFrame`] is what one sample of the model sees (paper, Method
//! "Three-Path World-Action Architecture" and "Flow-Matching Action Policy"):
//!
//! - understanding path: the instruction and the current views (view slots may be masked);
//! - generation path: the past frame `t − stride` and current frame `t` of every view, with
//!   the future frame `t + stride` as the target (indices clamped to the episode);
//! - action path: the robot state at `t` and the action chunk `a[t .. t+H]`, padded past
//!   the episode's end with a step mask, and padded in width to the model's action size.

use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use crate::suite::{perturb, TaskId, TaskSuite, View, World, ACTION_DIM, STATE_DIM};

/// One recorded episode: `worlds[i]` is the state before `actions[i]`; the last world is
/// the state after the final action.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Demonstration {
    pub task: TaskId,
    pub seed: u64,
    pub instruction: String,
    pub worlds: Vec<World>,
    pub actions: Vec<[f32; ACTION_DIM]>,
    pub succeeded: bool,
}

impl Demonstration {
    pub fn len(&self) -> usize {
        self.actions.len()
    }

    pub fn is_empty(&self) -> bool {
        self.actions.is_empty()
    }
}

/// Which split an episode seed belongs to. Training and evaluation seeds are disjoint by
/// construction: the split is the top bit of the seed.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Split {
    Train,
    Eval,
}

/// The world seed of episode `episode` of `task` in `split`, from the run's base seed.
pub fn episode_seed(split: Split, base_seed: u64, task: TaskId, episode: usize) -> u64 {
    // splitmix64 over the packed tuple: well mixed, and cheap.
    let mut z = base_seed
        .wrapping_mul(0x9E37_79B9_7F4A_7C15)
        .wrapping_add((task as u64) << 32)
        .wrapping_add(episode as u64);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^= z >> 31;
    let low = z & (u64::MAX >> 1);
    match split {
        Split::Train => low,
        Split::Eval => low | (1 << 63),
    }
}

/// Record expert demonstrations of `tasks`.
///
/// With `noise == 0` these are clean expert demonstrations: cut at first success, failures
/// dropped. With `noise > 0` the executed and recorded actions are the expert's plus noise
/// ([`perturb`]); such episodes are kept whether or not they succeed — the weaker corpus
/// a base model is pretrained on.
pub fn collect_demonstrations(
    suite: &TaskSuite,
    tasks: &[TaskId],
    episodes_per_task: usize,
    base_seed: u64,
    noise: f32,
) -> Vec<Demonstration> {
    let mut out = Vec::new();
    for &task in tasks {
        let mut rng = ChaCha8Rng::seed_from_u64(base_seed ^ ((task as u64 + 1) << 40));
        for episode in 0..episodes_per_task {
            let seed = episode_seed(Split::Train, base_seed, task, episode);
            let mut world = suite.reset(task, seed);
            let mut worlds = vec![world.clone()];
            let mut actions = Vec::new();
            while !world.done() {
                let a = perturb(world.expert_action(), noise, &mut rng);
                world.step(a);
                actions.push(a);
                worlds.push(world.clone());
            }
            if noise <= 0.0 && !world.succeeded {
                continue;
            }
            out.push(Demonstration {
                task,
                seed,
                instruction: suite.task(task).instruction.clone(),
                worlds,
                actions,
                succeeded: world.succeeded,
            });
        }
    }
    out
}

/// How frames are cut and laid out; comes from the model config.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct FrameSpec {
    pub image_size: usize,
    /// Camera of each view slot; `None` is a masked slot.
    pub views: Vec<Option<View>>,
    /// Frames between past/current/future frames of the generation path.
    pub history_stride: usize,
    /// Predicted chunk length H.
    pub chunk: usize,
    /// Model state width (real state is zero-padded to it).
    pub state_dim: usize,
    /// Model action width (real actions are zero-padded to it).
    pub action_dim: usize,
}

/// What the policy observes at one step (no actions, no future).
#[derive(Clone, Debug, PartialEq)]
pub struct Observation {
    pub instruction: String,
    /// One image per view slot (`size × size × 3` bytes), `None` for masked slots.
    pub views: Vec<Option<Vec<u8>>>,
    /// The same views `history_stride` steps earlier (the first frame at episode start).
    pub past_views: Vec<Option<Vec<u8>>>,
    /// Robot state zero-padded to `state_dim`.
    pub state: Vec<f32>,
}

/// One training sample.
#[derive(Clone, Debug, PartialEq)]
pub struct TrainingFrame {
    pub observation: Observation,
    /// Target of the generation path: the views `history_stride` steps later.
    pub future_views: Vec<Option<Vec<u8>>>,
    /// `chunk × action_dim`, row-major; zero where padded.
    pub actions: Vec<f32>,
    /// `chunk` flags: the step exists in the episode.
    pub action_valid: Vec<bool>,
}

impl FrameSpec {
    pub fn real_action_dims(&self) -> usize {
        ACTION_DIM.min(self.action_dim)
    }

    fn render(&self, world: &World) -> Vec<Option<Vec<u8>>> {
        self.views.iter().map(|v| v.map(|v| world.render(v, self.image_size))).collect()
    }

    pub fn pad_state(&self, world: &World) -> Vec<f32> {
        let mut s = vec![0.0; self.state_dim];
        let real = world.state();
        let n = STATE_DIM.min(self.state_dim);
        s[..n].copy_from_slice(&real[..n]);
        s
    }

    /// The observation at a live world, given the world `history_stride` steps earlier.
    pub fn observe(&self, instruction: &str, world: &World, past: &World) -> Observation {
        Observation {
            instruction: instruction.to_string(),
            views: self.render(world),
            past_views: self.render(past),
            state: self.pad_state(world),
        }
    }

    /// Frame `t` of a demonstration (`t < demo.len()`).
    pub fn frame(&self, demo: &Demonstration, t: usize) -> TrainingFrame {
        let last = demo.worlds.len() - 1;
        let past = t.saturating_sub(self.history_stride);
        let future = (t + self.history_stride).min(last);
        let mut actions = vec![0.0; self.chunk * self.action_dim];
        let mut action_valid = vec![false; self.chunk];
        let real = self.real_action_dims();
        for h in 0..self.chunk {
            if let Some(a) = demo.actions.get(t + h) {
                actions[h * self.action_dim..h * self.action_dim + real].copy_from_slice(&a[..real]);
                action_valid[h] = true;
            }
        }
        TrainingFrame {
            observation: self.observe(&demo.instruction, &demo.worlds[t], &demo.worlds[past]),
            future_views: self.render(&demo.worlds[future]),
            actions,
            action_valid,
        }
    }
}

/// Every (demonstration, step) pair of a corpus: the frame-level index a shuffled loader
/// draws from.
pub fn frame_index(demos: &[Demonstration]) -> Vec<(usize, usize)> {
    demos.iter().enumerate().flat_map(|(d, demo)| (0..demo.len()).map(move |t| (d, t))).collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    fn spec() -> FrameSpec {
        FrameSpec {
            image_size: 16,
            views: vec![Some(View::Top), None],
            history_stride: 3,
            chunk: 8,
            state_dim: 16,
            action_dim: 5,
        }
    }

    #[test]
    fn clean_demonstrations_end_at_first_success() {
        let suite = TaskSuite::builtin();
        let demos = collect_demonstrations(&suite, &[0, 5, 10, 15], 3, 1, 0.0);
        assert_eq!(demos.len(), 12);
        for d in &demos {
            assert!(d.succeeded);
            assert!(d.worlds.last().unwrap().succeeded);
            assert!(d.worlds[..d.worlds.len() - 1].iter().all(|w| !w.succeeded));
            assert_eq!(d.worlds.len(), d.actions.len() + 1);
        }
    }

    #[test]
    fn train_and_eval_seeds_are_disjoint() {
        for task in 0..16 {
            for e in 0..200 {
                let t = episode_seed(Split::Train, 3, task, e);
                assert!(t >> 63 == 0);
                assert!(episode_seed(Split::Eval, 3, task, e) >> 63 == 1);
            }
        }
    }

    #[test]
    fn chunk_is_padded_past_the_episode_end() {
        let suite = TaskSuite::builtin();
        let demo = &collect_demonstrations(&suite, &[12], 1, 2, 0.0)[0];
        assert!(demo.len() > 6);
        let s = spec();
        let t = demo.len() - 2;
        let f = s.frame(demo, t);
        assert_eq!(f.action_valid, vec![true, true, false, false, false, false, false, false]);
        assert_eq!(&f.actions[..3], &demo.actions[t][..]);
        assert_eq!(&f.actions[3..5], &[0.0, 0.0], "width padding");
        assert!(f.actions[10..].iter().all(|&v| v == 0.0));
        assert_eq!(f.observation.state.len(), 16);
        assert!(f.observation.views[1].is_none(), "masked view slot stays masked");
        // Future frame clamps to the last world; past frame to t - stride.
        assert_eq!(f.future_views[0], Some(demo.worlds.last().unwrap().render(View::Top, 16)));
        assert_eq!(f.observation.past_views[0], Some(demo.worlds[t - 3].render(View::Top, 16)));
        let first = s.frame(demo, 0);
        assert_eq!(first.observation.past_views, first.observation.views);
    }
}
