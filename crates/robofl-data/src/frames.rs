//! Demonstrations and the frame sampler.
//!
//! A [`Demonstration`] keeps one episode: the built-in suite's world states (views are
//! rendered on demand) or recorded observations (a LeRobot dataset); frames are cut from
//! it on demand. A [`TrainingFrame`] is what one sample of the model sees (paper, Method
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

/// One episode and the actions taken in it (`actions[t]` is taken at frame `t`; each
/// action has the data source's real action width).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Demonstration {
    /// Index into the data source's task list (the suite's tasks, a dataset's tasks).
    pub task: TaskId,
    pub seed: u64,
    pub instruction: String,
    pub frames: EpisodeFrames,
    pub actions: Vec<Vec<f32>>,
    pub succeeded: bool,
}

/// Where a demonstration's observations come from.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub enum EpisodeFrames {
    /// The built-in suite: `worlds[t]` is the state before `actions[t]`, the last world
    /// the state after the final action.
    Simulated(Vec<World>),
    /// Recorded observations, one per action.
    Recorded(RecordedFrames),
}

/// Observations recorded with an episode, already laid out for the model: images at the
/// model's size in view-slot order, states normalized.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct RecordedFrames {
    /// Per view slot, one `size × size × 3` image per frame; `None`: the dataset does not
    /// fill this slot (it stays masked).
    pub views: Vec<Option<Vec<Vec<u8>>>>,
    /// Per frame, the (normalized) robot state at its real width.
    pub states: Vec<Vec<f32>>,
}

impl Demonstration {
    pub fn len(&self) -> usize {
        self.actions.len()
    }

    pub fn is_empty(&self) -> bool {
        self.actions.is_empty()
    }

    /// Real width of the actions (0 for an empty episode).
    pub fn action_width(&self) -> usize {
        self.actions.first().map_or(0, Vec::len)
    }

    /// Index of the last observation (future frames clamp to it).
    fn last_frame(&self) -> usize {
        match &self.frames {
            EpisodeFrames::Simulated(worlds) => worlds.len() - 1,
            EpisodeFrames::Recorded(r) => r.states.len() - 1,
        }
    }
}

/// Real action width of a corpus (widest episode; the built-in suite's is `ACTION_DIM`).
pub fn action_width(demos: &[Demonstration]) -> usize {
    demos.iter().map(Demonstration::action_width).max().unwrap_or(ACTION_DIM)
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
                actions.push(a.to_vec());
                worlds.push(world.clone());
            }
            if noise <= 0.0 && !world.succeeded {
                continue;
            }
            out.push(Demonstration {
                task,
                seed,
                instruction: suite.task(task).instruction.clone(),
                frames: EpisodeFrames::Simulated(worlds),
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
    fn render(&self, world: &World) -> Vec<Option<Vec<u8>>> {
        self.views.iter().map(|v| v.map(|v| world.render(v, self.image_size))).collect()
    }

    /// The recorded views of frame `t`: slots masked by the model stay masked.
    fn recorded_views(&self, frames: &RecordedFrames, t: usize) -> Vec<Option<Vec<u8>>> {
        self.views
            .iter()
            .enumerate()
            .map(|(slot, v)| v.and(frames.views.get(slot)?.as_ref()).map(|images| images[t].clone()))
            .collect()
    }

    fn views_at(&self, demo: &Demonstration, t: usize) -> Vec<Option<Vec<u8>>> {
        match &demo.frames {
            EpisodeFrames::Simulated(worlds) => self.render(&worlds[t]),
            EpisodeFrames::Recorded(r) => self.recorded_views(r, t),
        }
    }

    /// A real state zero-padded (or cut) to the model's state width.
    pub fn pad(&self, real: &[f32]) -> Vec<f32> {
        let mut s = vec![0.0; self.state_dim];
        let n = real.len().min(self.state_dim);
        s[..n].copy_from_slice(&real[..n]);
        s
    }

    pub fn pad_state(&self, world: &World) -> Vec<f32> {
        let real: [f32; STATE_DIM] = world.state();
        self.pad(&real)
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
        let past = t.saturating_sub(self.history_stride);
        let future = (t + self.history_stride).min(demo.last_frame());
        let mut actions = vec![0.0; self.chunk * self.action_dim];
        let mut action_valid = vec![false; self.chunk];
        for h in 0..self.chunk {
            if let Some(a) = demo.actions.get(t + h) {
                let real = a.len().min(self.action_dim);
                actions[h * self.action_dim..h * self.action_dim + real].copy_from_slice(&a[..real]);
                action_valid[h] = true;
            }
        }
        let state = match &demo.frames {
            EpisodeFrames::Simulated(worlds) => self.pad_state(&worlds[t]),
            EpisodeFrames::Recorded(r) => self.pad(&r.states[t]),
        };
        TrainingFrame {
            observation: Observation {
                instruction: demo.instruction.clone(),
                views: self.views_at(demo, t),
                past_views: self.views_at(demo, past),
                state,
            },
            future_views: self.views_at(demo, future),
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
            let EpisodeFrames::Simulated(worlds) = &d.frames else { panic!("suite episodes are simulated") };
            assert!(worlds.last().unwrap().succeeded);
            assert!(worlds[..worlds.len() - 1].iter().all(|w| !w.succeeded));
            assert_eq!(worlds.len(), d.actions.len() + 1);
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
        let EpisodeFrames::Simulated(worlds) = &demo.frames else { panic!("suite episodes are simulated") };
        assert_eq!(f.future_views[0], Some(worlds.last().unwrap().render(View::Top, 16)));
        assert_eq!(f.observation.past_views[0], Some(worlds[t - 3].render(View::Top, 16)));
        let first = s.frame(demo, 0);
        assert_eq!(first.observation.past_views, first.observation.views);
    }
}
