//! Upper bounds on the counts that size what a run holds in memory at once.
//!
//! Step and round counts only make a run longer, so they are unbounded. Episode counts,
//! batch sizes and expert counts decide allocations made up front; past these bounds a
//! value is refused with its key's name before any work starts, instead of ending the
//! process when an allocation fails. Each bound is far above what a run of the built-in
//! suite or of the paper uses, and keeps the `tiny` model within a few GiB (measured on
//! the development machine: ≈ 14 KiB per recorded built-in episode, ≈ 1.1 MiB per
//! training sample of a batch, 4.7 GiB peak at a batch of 4,096).

/// Episodes recorded (or evaluated) per task of the built-in suite.
pub const MAX_EPISODES_PER_TASK: usize = 10_000;
/// Samples in one training batch.
pub const MAX_BATCH_SIZE: usize = 4_096;
/// Experts of one routed module (FedMoE's and FedVLA's E; MoSAIC's E is the client count).
pub const MAX_EXPERTS: usize = 256;

/// `value` under `key` against `max`: the message names the key, the value and the bound.
pub fn at_most(key: &str, value: usize, max: usize) -> Result<(), String> {
    if value > max {
        Err(format!("{key}: {value} is more than {max}, the most a run accepts"))
    } else {
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_count_past_its_bound_is_refused_by_name() {
        assert!(at_most("episodes_per_task", MAX_EPISODES_PER_TASK, MAX_EPISODES_PER_TASK).is_ok());
        let message = at_most("episodes_per_task", MAX_EPISODES_PER_TASK + 1, MAX_EPISODES_PER_TASK)
            .expect_err("one past the bound");
        assert!(message.starts_with("episodes_per_task: 10001 is more than 10000"), "{message}");
    }
}
