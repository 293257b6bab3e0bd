//! What the command-line tests share: the binary, a smoke-scale federation config, and a
//! guard that kills a spawned process when a test ends.

#![allow(dead_code)]

use std::process::{Child, Command};

pub fn robofl() -> Command {
    Command::new(env!("CARGO_BIN_EXE_robofl"))
}

/// A federation on the built-in suite small enough for a test: tiny model, 1 episode per
/// task, 2 local and 2 server steps per round, batch 4, 1 evaluation episode.
pub fn tiny_federation(seed: u64, methods: &[&str], rounds: usize, base_checkpoint: &str) -> String {
    let methods: Vec<String> = methods.iter().map(|m| format!("\"{m}\"")).collect();
    format!(
        r#"
model = "tiny"
manifest = "builtin"
seed = {seed}
methods = [{methods}]
rounds = {rounds}
local_steps = 2
server_steps = 2
client_batch_size = 4
server_batch_size = 4
lr = 1e-3
final_lr = 1e-4
warmup_fraction = 0.0
episodes_per_task = 1
min_participants = 4
eval_episodes = 1
eval_execute = 4

[base]
checkpoint = "{base_checkpoint}"
pretrain_steps = 2
pretrain_batch_size = 4
pretrain_lr = 1e-3
pretrain_noise = 0.6
pretrain_episodes = 1

[lora]
rank = 4
alpha = 8.0
dropout = 0.05

[mosaic]
top_k = 2

[fedmoe]
experts = 0
client_experts = 0
"#,
        methods = methods.join(", ")
    )
}

/// Kills (and reaps) the process when dropped, so a failing test leaves nothing running.
pub struct Killed(pub Child);

impl Drop for Killed {
    fn drop(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}
