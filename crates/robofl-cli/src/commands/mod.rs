//! One module per command; `main.rs` holds only the argument definitions and dispatch.

pub mod certs;
pub mod client;
pub mod comm;
pub mod convert;
pub mod dataset;
pub mod evaluate;
pub mod flags;
pub mod parity;
pub mod peer;
pub mod peft;
pub mod probe;
pub mod serve;
pub mod server;
pub mod simulation;
pub mod training;

use anyhow::{bail, Result};
use robofl_data::suite::{Family, TaskId, TaskSuite};

/// `--tasks` on the built-in suite: `all`, or task and family names, comma-separated.
pub fn select_tasks(suite: &TaskSuite, spec: &str) -> Result<Vec<TaskId>> {
    if spec == "all" {
        return Ok((0..suite.len()).collect());
    }
    let mut out = Vec::new();
    for name in spec.split(',').map(str::trim).filter(|s| !s.is_empty()) {
        if let Some(f) = Family::ALL.iter().find(|f| f.name() == name) {
            out.extend(suite.family_tasks(*f));
        } else if let Some(t) = suite.find(name) {
            out.push(t);
        } else {
            bail!(
                "--tasks: '{name}' is neither a task nor a family of the built-in suite (see `robofl tasks`)"
            );
        }
    }
    out.sort();
    out.dedup();
    if out.is_empty() {
        bail!("--tasks selects no task");
    }
    Ok(out)
}
