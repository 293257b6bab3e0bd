//! The built-in suite's simulator: one episode's world — gripper, objects, the task's
//! goal — its dynamics, its success check and the scripted expert that solves it.

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use crate::suite::{
    Color, Goal, Side, View, ACTION_DIM, BIN_HALF, GRASP_RADIUS, MAX_EPISODE_STEPS, MAX_STEP, OBJECT_SLOTS,
    PUSH_CONTACT, REACH_TOLERANCE, STATE_DIM,
};

#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub enum ObjectKind {
    Marker,
    Button,
    Block,
    Bin,
}

#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct Object {
    pub kind: ObjectKind,
    pub color: Color,
    pub pos: [f32; 2],
    /// Buttons: pressed. Others: unused.
    pub active: bool,
}

/// One episode's full simulator state. Small and `Copy`-cheap so demonstrations can keep
/// every step and render views on demand.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct World {
    pub goal: Goal,
    pub gripper: [f32; 2],
    pub closed: bool,
    pub held: Option<usize>,
    /// The object slots of the robot state, in state order (pick-place bins are slots 2
    /// and 3 of their family).
    pub objects: Vec<Object>,
    pub steps: usize,
    /// Set once the success condition has held at some step.
    pub succeeded: bool,
    /// Set when the episode can no longer succeed (a wrong button was pressed).
    pub failed: bool,
    /// How this robot reads the planar part of an action (the suite's own axes unless the
    /// task's family is recorded on a turned robot).
    #[serde(default)]
    pub action_frame: ActionFrame,
}

/// The axes a robot reads `(dx, dy)` in: the table's, turned from them by a multiple of a
/// quarter turn counter-clockwise, or mirrored (x reversed). Families recorded on
/// differently mounted robots ask the same motion of the table with different actions — a
/// heterogeneity a base pretrained on the table's axes does not know and each family's
/// adapter has to learn.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum ActionFrame {
    /// The table's own axes.
    #[default]
    Table,
    QuarterTurn,
    HalfTurn,
    ThreeQuarterTurn,
    /// The table's y axis, x reversed.
    Mirrored,
}

impl ActionFrame {
    /// The table displacement asked for by a planar action given in this frame.
    pub fn to_table(self, [x, y]: [f32; 2]) -> [f32; 2] {
        match self {
            ActionFrame::Table => [x, y],
            ActionFrame::QuarterTurn => [-y, x],
            ActionFrame::HalfTurn => [-x, -y],
            ActionFrame::ThreeQuarterTurn => [y, -x],
            ActionFrame::Mirrored => [-x, y],
        }
    }

    /// The planar action in this frame that asks for table displacement `v`.
    pub fn from_table(self, [x, y]: [f32; 2]) -> [f32; 2] {
        match self {
            ActionFrame::Table => [x, y],
            ActionFrame::QuarterTurn => [y, -x],
            ActionFrame::HalfTurn => [-x, -y],
            ActionFrame::ThreeQuarterTurn => [-y, x],
            ActionFrame::Mirrored => [-x, y],
        }
    }
}

fn dist(a: [f32; 2], b: [f32; 2]) -> f32 {
    ((a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2)).sqrt()
}

/// Positions in `[lo, hi]²` at least `min_gap` apart (rejection sampling, bounded).
fn scatter(rng: &mut ChaCha8Rng, n: usize, lo: [f32; 2], hi: [f32; 2], min_gap: f32) -> Vec<[f32; 2]> {
    let mut out: Vec<[f32; 2]> = Vec::with_capacity(n);
    let mut tries = 0;
    while out.len() < n {
        let p = [rng.gen_range(lo[0]..hi[0]), rng.gen_range(lo[1]..hi[1])];
        tries += 1;
        if tries > 10_000 || out.iter().all(|q| dist(*q, p) >= min_gap) {
            out.push(p);
        }
    }
    out
}

impl World {
    pub fn new(goal: Goal, seed: u64) -> World {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let mut gripper = [rng.gen_range(0.1..0.9), rng.gen_range(0.1..0.9)];
        let objects = match goal {
            Goal::Reach(_) | Goal::Press(_) => {
                let kind =
                    if matches!(goal, Goal::Reach(_)) { ObjectKind::Marker } else { ObjectKind::Button };
                // The gripper takes the first spot so it never starts on a marker.
                let spots = scatter(&mut rng, 5, [0.1, 0.1], [0.9, 0.9], 0.2);
                gripper = spots[0];
                Color::FOUR
                    .iter()
                    .zip(spots.into_iter().skip(1))
                    .map(|(&color, pos)| Object { kind, color, pos, active: false })
                    .collect()
            }
            Goal::Push(..) => {
                let spots = scatter(&mut rng, 2, [0.35, 0.2], [0.65, 0.8], 0.2);
                vec![
                    Object { kind: ObjectKind::Block, color: Color::Red, pos: spots[0], active: false },
                    Object { kind: ObjectKind::Block, color: Color::Blue, pos: spots[1], active: false },
                ]
            }
            Goal::PickPlace(..) => {
                let spots = scatter(&mut rng, 2, [0.35, 0.2], [0.65, 0.8], 0.15);
                let left_bin = [rng.gen_range(0.1..0.18), rng.gen_range(0.25..0.75)];
                let right_bin = [rng.gen_range(0.82..0.9), rng.gen_range(0.25..0.75)];
                vec![
                    Object { kind: ObjectKind::Block, color: Color::Red, pos: spots[0], active: false },
                    Object { kind: ObjectKind::Block, color: Color::Blue, pos: spots[1], active: false },
                    Object { kind: ObjectKind::Bin, color: Color::Green, pos: left_bin, active: false },
                    Object { kind: ObjectKind::Bin, color: Color::Yellow, pos: right_bin, active: false },
                ]
            }
        };
        let mut world = World {
            goal,
            gripper,
            closed: false,
            held: None,
            objects,
            steps: 0,
            succeeded: false,
            failed: false,
            action_frame: ActionFrame::Table,
        };
        world.succeeded = world.goal_reached();
        world
    }

    /// The same episode on a robot that reads its actions in `frame`.
    pub fn with_action_frame(mut self, frame: ActionFrame) -> World {
        self.action_frame = frame;
        self
    }

    fn block_index(&self, color: Color) -> usize {
        self.objects
            .iter()
            .position(|o| o.kind == ObjectKind::Block && o.color == color)
            .expect("scene holds the block its goal names")
    }

    fn colored_index(&self, color: Color) -> usize {
        self.objects.iter().position(|o| o.color == color).expect("scene holds the named object")
    }

    fn bin_index(&self, side: Side) -> usize {
        let bins: Vec<usize> =
            (0..self.objects.len()).filter(|&i| self.objects[i].kind == ObjectKind::Bin).collect();
        match side {
            Side::Left => bins[0],
            Side::Right => bins[1],
        }
    }

    /// Robot state, unpadded ([`STATE_DIM`] values).
    pub fn state(&self) -> [f32; STATE_DIM] {
        let mut s = [0.0; STATE_DIM];
        s[0] = self.gripper[0];
        s[1] = self.gripper[1];
        s[2] = if self.closed { 1.0 } else { -1.0 };
        s[3] = if self.held.is_some() { 1.0 } else { 0.0 };
        for (i, o) in self.objects.iter().take(OBJECT_SLOTS).enumerate() {
            s[4 + 2 * i] = o.pos[0];
            s[5 + 2 * i] = o.pos[1];
        }
        s
    }

    pub fn done(&self) -> bool {
        self.succeeded || self.failed || self.steps >= MAX_EPISODE_STEPS
    }

    fn goal_reached(&self) -> bool {
        match self.goal {
            Goal::Reach(c) => dist(self.gripper, self.objects[self.colored_index(c)].pos) < REACH_TOLERANCE,
            Goal::Press(c) => self.objects[self.colored_index(c)].active && !self.failed,
            Goal::Push(c, side) => {
                let x = self.objects[self.block_index(c)].pos[0];
                match side {
                    Side::Left => x < 0.2,
                    Side::Right => x > 0.8,
                }
            }
            Goal::PickPlace(c, side) => {
                let b = self.block_index(c);
                let bin = self.objects[self.bin_index(side)].pos;
                let p = self.objects[b].pos;
                self.held != Some(b) && (p[0] - bin[0]).abs() < BIN_HALF && (p[1] - bin[1]).abs() < BIN_HALF
            }
        }
    }

    /// Advance one step. Non-finite actions are treated as zero motion with an open gripper.
    pub fn step(&mut self, action: [f32; ACTION_DIM]) {
        if self.done() {
            return;
        }
        let clean = |v: f32| if v.is_finite() { v.clamp(-1.0, 1.0) } else { 0.0 };
        // A quarter turn or a mirror keeps a clamped action inside the unit box, so clamping
        // first is exact.
        let [mx, my] = self.action_frame.to_table([clean(action[0]), clean(action[1])]);
        let (dx, dy) = (mx * MAX_STEP, my * MAX_STEP);
        let close = action[2].is_finite() && action[2] > 0.0;
        let was_closed = self.closed;
        let old = self.gripper;
        self.gripper = [(old[0] + dx).clamp(0.0, 1.0), (old[1] + dy).clamp(0.0, 1.0)];
        self.closed = close;

        match self.goal {
            Goal::Reach(_) => {}
            Goal::Press(target) => {
                if close && !was_closed {
                    for i in 0..self.objects.len() {
                        if dist(self.gripper, self.objects[i].pos) < GRASP_RADIUS {
                            self.objects[i].active = true;
                            if self.objects[i].color != target {
                                self.failed = true;
                            }
                        }
                    }
                }
            }
            Goal::Push(..) => {
                for o in self.objects.iter_mut() {
                    let d = dist(self.gripper, o.pos);
                    if d < PUSH_CONTACT {
                        // The pusher shoves the block out along the contact normal.
                        let (nx, ny) = if d > 1e-6 {
                            ((o.pos[0] - self.gripper[0]) / d, (o.pos[1] - self.gripper[1]) / d)
                        } else {
                            (dx.signum(), 0.0)
                        };
                        o.pos = [
                            (self.gripper[0] + nx * PUSH_CONTACT).clamp(0.0, 1.0),
                            (self.gripper[1] + ny * PUSH_CONTACT).clamp(0.0, 1.0),
                        ];
                    }
                }
            }
            Goal::PickPlace(..) => {
                if close && !was_closed && self.held.is_none() {
                    self.held = (0..self.objects.len()).find(|&i| {
                        self.objects[i].kind == ObjectKind::Block
                            && dist(self.gripper, self.objects[i].pos) < GRASP_RADIUS
                    });
                }
                if !close {
                    self.held = None;
                }
                if let Some(h) = self.held {
                    self.objects[h].pos = self.gripper;
                }
            }
        }
        self.steps += 1;
        if self.goal_reached() {
            self.succeeded = true;
        }
    }

    /// The scripted expert's action for the current state, in the robot's action frame.
    /// Stateless: it reads only the world, so it can be queried from any state (and
    /// recovers from perturbations).
    pub fn expert_action(&self) -> [f32; ACTION_DIM] {
        let [x, y, grip] = self.expert_table_action();
        let [fx, fy] = self.action_frame.from_table([x, y]);
        [fx, fy, grip]
    }

    fn expert_table_action(&self) -> [f32; ACTION_DIM] {
        let toward = |target: [f32; 2]| -> [f32; 2] {
            [
                ((target[0] - self.gripper[0]) / MAX_STEP).clamp(-1.0, 1.0),
                ((target[1] - self.gripper[1]) / MAX_STEP).clamp(-1.0, 1.0),
            ]
        };
        let open = -1.0;
        let shut = 1.0;
        match self.goal {
            Goal::Reach(c) => {
                let m = toward(self.objects[self.colored_index(c)].pos);
                [m[0], m[1], open]
            }
            Goal::Press(c) => {
                let target = self.objects[self.colored_index(c)].pos;
                if dist(self.gripper, target) < GRASP_RADIUS * 0.5 {
                    [0.0, 0.0, shut]
                } else {
                    let m = toward(target);
                    [m[0], m[1], open]
                }
            }
            Goal::Push(c, side) => {
                let block = self.objects[self.block_index(c)].pos;
                let sx = side.sign();
                let behind_x = block[0] - sx * (PUSH_CONTACT + 0.02);
                let is_behind = (self.gripper[0] - block[0]) * sx < -(PUSH_CONTACT * 0.9);
                let dy = self.gripper[1] - block[1];
                let m = if !is_behind {
                    if dy.abs() < PUSH_CONTACT + 0.03 {
                        // Step sideways first so the way round does not touch the block.
                        let away = if dy >= 0.0 { 1.0 } else { -1.0 };
                        let mut y = block[1] + away * (PUSH_CONTACT + 0.05);
                        if !(0.02..=0.98).contains(&y) {
                            y = block[1] - away * (PUSH_CONTACT + 0.05);
                        }
                        toward([self.gripper[0], y])
                    } else {
                        toward([behind_x, self.gripper[1]])
                    }
                } else if dy.abs() > 0.01 {
                    toward([behind_x, block[1]])
                } else {
                    [sx, ((block[1] - self.gripper[1]) / MAX_STEP).clamp(-1.0, 1.0)]
                };
                [m[0], m[1], open]
            }
            Goal::PickPlace(c, side) => {
                let b = self.block_index(c);
                if self.held == Some(b) {
                    let bin = self.objects[self.bin_index(side)].pos;
                    if dist(self.gripper, bin) < 0.03 {
                        [0.0, 0.0, open]
                    } else {
                        let m = toward(bin);
                        [m[0], m[1], shut]
                    }
                } else if self.held.is_some() {
                    [0.0, 0.0, open]
                } else {
                    let p = self.objects[b].pos;
                    if dist(self.gripper, p) < GRASP_RADIUS * 0.5 {
                        // Close only from open, so a grasp is a fresh closing.
                        [0.0, 0.0, if self.closed { open } else { shut }]
                    } else {
                        let m = toward(p);
                        [m[0], m[1], open]
                    }
                }
            }
        }
    }

    /// Render one view as `size × size` RGB bytes, row-major, rows top to bottom.
    pub fn render(&self, view: View, size: usize) -> Vec<u8> {
        let (origin, extent) = match view {
            View::Top => ([0.0, 0.0], 1.0),
            View::Wrist => ([self.gripper[0] - 0.25, self.gripper[1] - 0.25], 0.5),
        };
        let mut img = vec![0u8; size * size * 3];
        let px = extent / size as f32;
        for row in 0..size {
            for col in 0..size {
                let x = origin[0] + (col as f32 + 0.5) * px;
                let y = origin[1] + (size - 1 - row) as f32 * px + 0.5 * px;
                let rgb = self.shade([x, y], px);
                let o = (row * size + col) * 3;
                img[o..o + 3].copy_from_slice(&rgb);
            }
        }
        img
    }

    fn shade(&self, p: [f32; 2], px: f32) -> [u8; 3] {
        if !(0.0..=1.0).contains(&p[0]) || !(0.0..=1.0).contains(&p[1]) {
            return [0, 0, 0];
        }
        let mut rgb = [70u8, 70, 70];
        let half = px * 0.5;
        for o in &self.objects {
            let (dx, dy) = ((p[0] - o.pos[0]).abs(), (p[1] - o.pos[1]).abs());
            match o.kind {
                ObjectKind::Bin => {
                    let inside = dx < BIN_HALF && dy < BIN_HALF;
                    let wall = inside && (dx > BIN_HALF - 0.025 || dy > BIN_HALF - 0.025);
                    if wall {
                        rgb = o.color.rgb();
                    }
                }
                ObjectKind::Marker => {
                    if dist(p, o.pos) < 0.04 + half {
                        rgb = o.color.rgb();
                    }
                }
                ObjectKind::Button => {
                    if dx < 0.045 + half && dy < 0.045 + half {
                        let c = o.color.rgb();
                        rgb = if o.active { [c[0] / 2, c[1] / 2, c[2] / 2] } else { c };
                        if dx < 0.02 && dy < 0.02 {
                            rgb = [240, 240, 240];
                        }
                    }
                }
                ObjectKind::Block => {
                    if dx < 0.045 + half && dy < 0.045 + half {
                        rgb = o.color.rgb();
                    }
                }
            }
        }
        let (gx, gy) = ((p[0] - self.gripper[0]).abs(), (p[1] - self.gripper[1]).abs());
        let arm = 0.05 + half;
        let bar = 0.012 + half;
        if self.closed {
            if gx < 0.03 + half && gy < 0.03 + half {
                rgb = [255, 255, 255];
            }
        } else if (gx < bar && gy < arm) || (gy < bar && gx < arm) {
            rgb = [255, 255, 255];
        }
        rgb
    }
}
