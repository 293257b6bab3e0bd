//! Generated hostile run configs: every value of the embedded default replaced by
//! another of any type, or its line removed. Each is parsed and, if it parses, checked
//! against its model and manifest: refused with a message naming the file, or accepted
//! with values in range, never a panic.

use proptest::prelude::*;
use proptest::test_runner::RngSeed;
use robofl_run::limits::{MAX_BATCH_SIZE, MAX_EPISODES_PER_TASK, MAX_EXPERTS};
use robofl_run::parts::check_config;
use robofl_run::RunConfig;

const DEFAULT: &str = include_str!("../../../configs/simulate/builtin.toml");

fn value() -> impl Strategy<Value = String> {
    prop_oneof![
        any::<i64>().prop_map(|v| v.to_string()),
        any::<f64>().prop_map(|v| format!("{v:?}")),
        Just("nan".to_string()),
        Just("-inf".to_string()),
        Just("0".to_string()),
        Just("0.0".to_string()),
        Just("1e300".to_string()),
        "\"[a-z0-9-]{0,12}\"",
        Just("[]".to_string()),
        Just("[\"robofl\", \"fedavg\"]".to_string()),
        Just("true".to_string()),
    ]
}

proptest! {
    #![proptest_config(ProptestConfig { rng_seed: RngSeed::Fixed(256), failure_persistence: None, ..ProptestConfig::with_cases(256) })]

    #[test]
    fn damaged_configs_are_refused_by_file_or_accepted_in_range(
        edits in proptest::collection::vec((any::<prop::sample::Index>(), value()), 1..4),
        drop in prop::option::of(any::<prop::sample::Index>()),
    ) {
        let mut lines: Vec<String> = DEFAULT.lines().map(str::to_string).collect();
        let assignments: Vec<usize> = (0..lines.len()).filter(|&i| lines[i].contains(" = ")).collect();
        for (at, v) in edits {
            let i = assignments[at.index(assignments.len())];
            let key = lines[i].split(" = ").next().unwrap_or_default().to_string();
            lines[i] = format!("{key} = {v}");
        }
        if let Some(d) = drop {
            let i = assignments[d.index(assignments.len())];
            lines.remove(i);
        }
        match RunConfig::parse(&lines.join("\n"), "fuzz.toml") {
            Err(e) => prop_assert!(e.to_string().starts_with("fuzz.toml: "), "{}", e),
            Ok(c) => {
                prop_assert!(c.rounds >= 1 && c.local_steps >= 1 && c.lr.is_finite() && c.lr > 0.0);
                prop_assert!(c.lora.rank >= 1 && c.lora.alpha > 0.0 && (0.0..1.0).contains(&c.lora.dropout));
                // What a run allocates up front stays bounded.
                prop_assert!(c.episodes_per_task <= MAX_EPISODES_PER_TASK && c.eval_episodes <= MAX_EPISODES_PER_TASK);
                prop_assert!(c.base.pretrain_episodes <= MAX_EPISODES_PER_TASK);
                prop_assert!(c.client_batch_size <= MAX_BATCH_SIZE && c.server_batch_size <= MAX_BATCH_SIZE);
                prop_assert!(c.base.pretrain_batch_size <= MAX_BATCH_SIZE && c.fedmoe.experts <= MAX_EXPERTS);
                if let Err(e) = check_config(&c) {
                    prop_assert!(e.to_string().starts_with("fuzz.toml: "), "{}", e);
                }
            }
        }
    }
}

/// Every config the repository ships (the README's and the routing studies' commands) is
/// valid against its model and manifest.
#[test]
fn every_shipped_simulate_config_is_accepted() {
    let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../../configs/simulate");
    let mut checked = 0;
    for entry in std::fs::read_dir(&dir).unwrap() {
        let path = entry.unwrap().path();
        if path.extension().is_some_and(|e| e == "toml") {
            let name = path.display().to_string();
            let config = RunConfig::parse(&std::fs::read_to_string(&path).unwrap(), &name)
                .unwrap_or_else(|e| panic!("{e}"));
            check_config(&config).unwrap_or_else(|e| panic!("{e}"));
            checked += 1;
        }
    }
    assert!(checked >= 5, "only {checked} configs in {}", dir.display());
}

/// A count that sizes an up-front allocation is refused one past its bound, by key, and
/// accepted at it (in the embedded default, which exercises every method).
#[test]
fn counts_past_their_bounds_are_refused_by_key() {
    let bounded = [
        ("episodes_per_task", MAX_EPISODES_PER_TASK),
        ("eval_episodes", MAX_EPISODES_PER_TASK),
        ("pretrain_episodes", MAX_EPISODES_PER_TASK),
        ("client_batch_size", MAX_BATCH_SIZE),
        ("server_batch_size", MAX_BATCH_SIZE),
        ("pretrain_batch_size", MAX_BATCH_SIZE),
        ("experts", MAX_EXPERTS),
    ];
    for (key, max) in bounded {
        let with = |value: usize| -> String {
            DEFAULT
                .lines()
                .map(|l| {
                    if l.starts_with(&format!("{key} = ")) {
                        format!("{key} = {value}")
                    } else {
                        l.to_string()
                    }
                })
                .collect::<Vec<_>>()
                .join("\n")
        };
        assert!(with(max).contains(&format!("\n{key} = {max}\n")), "{key} is not in the default");
        RunConfig::parse(&with(max), "bound.toml").unwrap_or_else(|e| panic!("{key} = {max}: {e}"));
        let refused = RunConfig::parse(&with(max + 1), "bound.toml").expect_err(key).to_string();
        assert!(refused.starts_with("bound.toml: ") && refused.contains(key), "{key}: {refused}");
        assert!(refused.contains(&format!("is more than {max}")), "{refused}");
    }
}
