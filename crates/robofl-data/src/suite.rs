//! The built-in procedural manipulation suite.
//!
//! A top-down 2-D tabletop on the unit square with a point gripper that can move and
//! open/close. Four skill families of four tasks each, so the suite splits into task silos
//! (four client families, and a server residual group drawn across families):
//!
//! | family | tasks | success |
//! |---|---|---|
//! | reach | reach the {red,green,blue,yellow} marker | gripper within [`REACH_TOLERANCE`] of it |
//! | press | press the {red,green,blue,yellow} button | the gripper closes on the named button, no other pressed |
//! | push | push the {red,blue} block to the {left,right} | the block's centre crosses the edge band |
//! | pick-place | put the {red,blue} block in the {left,right} bin | the block is released inside the bin |
//!
//! Every scene of a family holds all the objects its tasks name, so only the instruction
//! says which object matters: language is needed to succeed.
//!
//! The robot state is Meta-World-like: gripper position, gripper opening, a "holding" flag
//! and the positions of the four object slots (unused slots are zero). The action is
//! `(dx, dy, grip)` in `[-1, 1]`; `dx, dy` move the gripper by at most [`MAX_STEP`] per
//! step and `grip > 0` closes it.
//!
//! It is a fixture: small, fast and honest. The scripted expert solves every task (tested
//! over many seeds) and a uniformly random policy mostly fails (tested too).

use rand::Rng;
use serde::{Deserialize, Serialize};

pub use crate::world::{ActionFrame, Object, ObjectKind, World};

/// Largest gripper displacement per step, in table units, for an action of magnitude 1.
pub const MAX_STEP: f32 = 0.05;
/// Distance at which a marker counts as reached.
pub const REACH_TOLERANCE: f32 = 0.05;
/// Distance from a button or block at which closing the gripper acts on it.
pub const GRASP_RADIUS: f32 = 0.045;
/// Radius of a pushable block plus the pusher.
pub const PUSH_CONTACT: f32 = 0.08;
/// Half extent of a bin.
pub const BIN_HALF: f32 = 0.1;
/// Step limit of one episode.
pub const MAX_EPISODE_STEPS: usize = 80;
/// Number of object slots in the robot state.
pub const OBJECT_SLOTS: usize = 4;
/// Real (unpadded) robot-state dimension: gripper xy, opening, holding, 4 × object xy.
pub const STATE_DIM: usize = 4 + 2 * OBJECT_SLOTS;
/// Real (unpadded) action dimension: dx, dy, grip.
pub const ACTION_DIM: usize = 3;

/// A skill family: the unit a task silo is built from.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Family {
    Reach,
    Press,
    Push,
    PickPlace,
}

impl Family {
    pub const ALL: [Family; 4] = [Family::Reach, Family::Press, Family::Push, Family::PickPlace];

    /// The frame this family's robot reads actions in when every family is recorded on its
    /// own robot ([`TaskSuite::with_family_action_frames`]): none on the table's axes the
    /// base was pretrained on, so every family's adapter has its robot to learn.
    pub fn own_action_frame(self) -> ActionFrame {
        match self {
            Family::Reach => ActionFrame::Mirrored,
            Family::Press => ActionFrame::QuarterTurn,
            Family::Push => ActionFrame::HalfTurn,
            Family::PickPlace => ActionFrame::ThreeQuarterTurn,
        }
    }

    pub fn name(self) -> &'static str {
        match self {
            Family::Reach => "reach",
            Family::Press => "press",
            Family::Push => "push",
            Family::PickPlace => "pick-place",
        }
    }
}

#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize, Deserialize)]
pub enum Color {
    Red,
    Green,
    Blue,
    Yellow,
}

impl Color {
    pub(crate) const FOUR: [Color; 4] = [Color::Red, Color::Green, Color::Blue, Color::Yellow];

    fn name(self) -> &'static str {
        match self {
            Color::Red => "red",
            Color::Green => "green",
            Color::Blue => "blue",
            Color::Yellow => "yellow",
        }
    }

    pub(crate) fn rgb(self) -> [u8; 3] {
        match self {
            Color::Red => [220, 40, 40],
            Color::Green => [40, 200, 60],
            Color::Blue => [50, 80, 230],
            Color::Yellow => [230, 210, 40],
        }
    }
}

#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize, Deserialize)]
pub enum Side {
    Left,
    Right,
}

impl Side {
    fn name(self) -> &'static str {
        match self {
            Side::Left => "left",
            Side::Right => "right",
        }
    }

    /// +1 for right, -1 for left: the x direction of the side.
    pub(crate) fn sign(self) -> f32 {
        match self {
            Side::Left => -1.0,
            Side::Right => 1.0,
        }
    }
}

/// What a task asks for; the task's index in the suite is its identity.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize, Deserialize)]
pub enum Goal {
    Reach(Color),
    Press(Color),
    Push(Color, Side),
    PickPlace(Color, Side),
}

/// Index of a task in [`TaskSuite::builtin`].
pub type TaskId = usize;

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Task {
    /// Stable snake-case name, used in manifests (`push_red_left`).
    pub name: String,
    pub family: Family,
    pub goal: Goal,
    pub instruction: String,
    /// The frame the task's robot reads actions in.
    #[serde(default)]
    pub action_frame: ActionFrame,
}

/// The task list. Order is part of the fixture: task ids index it.
#[derive(Clone, Debug)]
pub struct TaskSuite {
    pub tasks: Vec<Task>,
}

impl TaskSuite {
    /// The 16-task built-in suite.
    pub fn builtin() -> Self {
        let mut tasks = Vec::new();
        for color in Color::FOUR {
            tasks.push(Task {
                name: format!("reach_{}", color.name()),
                family: Family::Reach,
                goal: Goal::Reach(color),
                instruction: format!("reach the {} marker", color.name()),
                action_frame: ActionFrame::Table,
            });
        }
        for color in Color::FOUR {
            tasks.push(Task {
                name: format!("press_{}", color.name()),
                family: Family::Press,
                goal: Goal::Press(color),
                instruction: format!("press the {} button", color.name()),
                action_frame: ActionFrame::Table,
            });
        }
        for color in [Color::Red, Color::Blue] {
            for side in [Side::Left, Side::Right] {
                tasks.push(Task {
                    name: format!("push_{}_{}", color.name(), side.name()),
                    family: Family::Push,
                    goal: Goal::Push(color, side),
                    instruction: format!("push the {} block to the {}", color.name(), side.name()),
                    action_frame: ActionFrame::Table,
                });
            }
        }
        for color in [Color::Red, Color::Blue] {
            for side in [Side::Left, Side::Right] {
                tasks.push(Task {
                    name: format!("place_{}_{}", color.name(), side.name()),
                    family: Family::PickPlace,
                    goal: Goal::PickPlace(color, side),
                    instruction: format!("put the {} block in the {} bin", color.name(), side.name()),
                    action_frame: ActionFrame::Table,
                });
            }
        }
        TaskSuite { tasks }
    }

    /// The same tasks with every family recorded on its own robot, whose action axes are
    /// [`Family::own_action_frame`]: the families then ask different actions for the same
    /// motion, so one family's adapter is wrong for another's tasks.
    pub fn with_family_action_frames(mut self) -> Self {
        for task in &mut self.tasks {
            task.action_frame = task.family.own_action_frame();
        }
        self
    }

    /// The same tasks on robots that all read the table's axes.
    pub fn with_table_action_frames(mut self) -> Self {
        for task in &mut self.tasks {
            task.action_frame = ActionFrame::Table;
        }
        self
    }

    pub fn len(&self) -> usize {
        self.tasks.len()
    }

    pub fn is_empty(&self) -> bool {
        self.tasks.is_empty()
    }

    pub fn task(&self, id: TaskId) -> &Task {
        &self.tasks[id]
    }

    pub fn find(&self, name: &str) -> Option<TaskId> {
        self.tasks.iter().position(|t| t.name == name)
    }

    pub fn family_tasks(&self, family: Family) -> Vec<TaskId> {
        (0..self.len()).filter(|&i| self.tasks[i].family == family).collect()
    }

    /// A fresh episode of `task`, laid out from `seed` alone.
    pub fn reset(&self, task: TaskId, seed: u64) -> World {
        World::new(self.tasks[task].goal, seed).with_action_frame(self.tasks[task].action_frame)
    }
}

/// A camera of the suite.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub enum View {
    /// The whole table from above.
    Top,
    /// A 2× zoom centred on the gripper.
    Wrist,
}

impl View {
    pub const ALL: [View; 2] = [View::Top, View::Wrist];
}

/// Action noise for the weaker pretraining corpus: the expert's action plus Gaussian noise
/// of this standard deviation, clipped to `[-1, 1]` (the gripper flips with probability
/// `noise / 4`).
pub fn perturb(action: [f32; ACTION_DIM], noise: f32, rng: &mut impl Rng) -> [f32; ACTION_DIM] {
    if noise <= 0.0 {
        return action;
    }
    let mut out = action;
    for v in out.iter_mut().take(2) {
        let g: f32 = {
            // Box–Muller from two uniforms; avoids a dependency for one normal draw.
            let u1: f32 = rng.gen_range(f32::EPSILON..1.0);
            let u2: f32 = rng.gen();
            (-2.0 * u1.ln()).sqrt() * (std::f32::consts::TAU * u2).cos()
        };
        *v = (*v + noise * g).clamp(-1.0, 1.0);
    }
    if rng.gen::<f32>() < noise / 4.0 {
        out[2] = -out[2];
    }
    out
}

#[cfg(test)]
mod tests {
    use rand::SeedableRng;
    use rand_chacha::ChaCha8Rng;

    use super::*;

    fn run_expert(suite: &TaskSuite, task: TaskId, seed: u64) -> World {
        let mut w = suite.reset(task, seed);
        while !w.done() {
            let a = w.expert_action();
            w.step(a);
        }
        w
    }

    #[test]
    fn suite_has_16_tasks_in_4_families_with_unique_names() {
        let s = TaskSuite::builtin();
        assert_eq!(s.len(), 16);
        for f in Family::ALL {
            assert_eq!(s.family_tasks(f).len(), 4, "{f:?}");
        }
        let mut names: Vec<_> = s.tasks.iter().map(|t| t.name.clone()).collect();
        names.sort();
        names.dedup();
        assert_eq!(names.len(), 16);
    }

    #[test]
    fn expert_solves_every_task_on_every_seed() {
        let s = TaskSuite::builtin();
        for task in 0..s.len() {
            for seed in 0..60 {
                let w = run_expert(&s, task, seed);
                assert!(w.succeeded, "expert failed {} seed {seed}: {w:?}", s.task(task).name);
            }
        }
    }

    #[test]
    fn expert_solves_every_task_on_its_familys_turned_robot() {
        let s = TaskSuite::builtin().with_family_action_frames();
        for task in 0..s.len() {
            assert_eq!(s.reset(task, 0).action_frame, s.task(task).family.own_action_frame());
            for seed in 0..20 {
                let w = run_expert(&s, task, seed);
                assert!(w.succeeded, "expert failed {} seed {seed}: {w:?}", s.task(task).name);
            }
        }
    }

    #[test]
    fn turned_robots_ask_the_same_motion_with_turned_actions() {
        let table = TaskSuite::builtin();
        let turned = table.clone().with_family_action_frames();
        // press_red: the press robot's axes are a quarter turn from the table's.
        let (a, b) = (table.reset(4, 3), turned.reset(4, 3));
        let [x, y, grip] = a.expert_action();
        assert_eq!(b.expert_action(), [y, -x, grip]);
        let (mut a, mut b) = (a, b);
        a.step([0.5, -0.25, -1.0]);
        b.step([-0.25, -0.5, -1.0]);
        assert_eq!(a.gripper, b.gripper);
        // Hand check of the quarter turn: +x in the robot's frame is +y on the table.
        assert_eq!(ActionFrame::QuarterTurn.to_table([1.0, 0.0]), [0.0, 1.0]);
        assert_eq!(ActionFrame::ThreeQuarterTurn.to_table([1.0, 0.0]), [0.0, -1.0]);
        // ... and of the mirror: x reversed, y kept.
        assert_eq!(ActionFrame::Mirrored.to_table([1.0, 0.5]), [-1.0, 0.5]);
        for frame in [
            ActionFrame::Table,
            ActionFrame::QuarterTurn,
            ActionFrame::HalfTurn,
            ActionFrame::ThreeQuarterTurn,
            ActionFrame::Mirrored,
        ] {
            assert_eq!(frame.from_table(frame.to_table([0.3, -0.7])), [0.3, -0.7], "{frame:?}");
        }
        assert!(turned.with_table_action_frames().tasks.iter().all(|t| t.action_frame == ActionFrame::Table));
    }

    #[test]
    fn random_policy_mostly_fails() {
        let s = TaskSuite::builtin();
        let mut rng = ChaCha8Rng::seed_from_u64(7);
        let (mut wins, mut total) = (0, 0);
        for task in 0..s.len() {
            for seed in 0..30 {
                let mut w = s.reset(task, 10_000 + seed);
                while !w.done() {
                    w.step([rng.gen_range(-1.0..1.0), rng.gen_range(-1.0..1.0), rng.gen_range(-1.0..1.0)]);
                }
                wins += w.succeeded as usize;
                total += 1;
            }
        }
        let rate = wins as f64 / total as f64;
        assert!(rate < 0.15, "random policy succeeds {rate}");
    }

    #[test]
    fn episodes_are_deterministic_by_seed() {
        let s = TaskSuite::builtin();
        assert_eq!(s.reset(9, 3), s.reset(9, 3));
        assert_ne!(s.reset(9, 3), s.reset(9, 4));
        assert_eq!(run_expert(&s, 13, 5), run_expert(&s, 13, 5));
    }

    #[test]
    fn no_episode_starts_solved() {
        let s = TaskSuite::builtin();
        for task in 0..s.len() {
            for seed in 0..100 {
                assert!(!s.reset(task, seed).succeeded, "{} seed {seed}", s.task(task).name);
            }
        }
    }

    #[test]
    fn render_shows_the_gripper_and_objects() {
        let s = TaskSuite::builtin();
        let w = s.reset(0, 1);
        let img = w.render(View::Top, 32);
        assert_eq!(img.len(), 32 * 32 * 3);
        let white = img.chunks(3).filter(|p| p == &[255, 255, 255]).count();
        let red = img.chunks(3).filter(|p| p == &Color::Red.rgb()).count();
        assert!(white > 0 && red > 0, "white {white} red {red}");
        let wrist = w.render(View::Wrist, 32);
        assert_ne!(img, wrist);
    }

    #[test]
    fn non_finite_actions_do_not_move_the_gripper() {
        let s = TaskSuite::builtin();
        let mut w = s.reset(0, 2);
        let before = w.gripper;
        w.step([f32::NAN, f32::INFINITY, f32::NAN]);
        assert_eq!(w.gripper, before);
        assert!(!w.closed);
    }
}
