//! Generated hostile LeRobot metadata: one value anywhere in `meta/info.json` replaced by
//! another of any JSON type, or removed, in a copy of each committed fixture. The dataset
//! is opened and loaded: one error naming the file, or a dataset that loads, never a
//! panic.

use proptest::prelude::*;
use proptest::test_runner::RngSeed;
use robofl_data::suite::View;
use robofl_data::FrameSpec;
use robofl_lerobot::{load_demonstrations, DatasetConfig};
use serde_json::Value;

mod common;
use common::copy;

/// Every path to a value inside `v`.
fn paths(v: &Value, at: Vec<String>, out: &mut Vec<Vec<String>>) {
    out.push(at.clone());
    match v {
        Value::Object(m) => m.iter().for_each(|(k, x)| paths(x, [at.clone(), vec![k.clone()]].concat(), out)),
        Value::Array(a) => {
            a.iter().enumerate().for_each(|(i, x)| paths(x, [at.clone(), vec![i.to_string()]].concat(), out))
        }
        _ => {}
    }
}

fn replace(v: &mut Value, path: &[String], new: Option<Value>) {
    let Some((last, parents)) = path.split_last() else { return };
    let mut node = v;
    for p in parents {
        node = match node {
            Value::Object(m) => m.get_mut(p).unwrap(),
            Value::Array(a) => &mut a[p.parse::<usize>().unwrap()],
            _ => return,
        };
    }
    match (node, new) {
        (Value::Object(m), Some(n)) => {
            m.insert(last.clone(), n);
        }
        (Value::Object(m), None) => {
            m.remove(last);
        }
        (Value::Array(a), Some(n)) => a[last.parse::<usize>().unwrap()] = n,
        (Value::Array(a), None) => {
            a.remove(last.parse::<usize>().unwrap());
        }
        _ => {}
    }
}

fn json_value() -> impl Strategy<Value = Option<Value>> {
    prop_oneof![
        Just(None),
        any::<i64>().prop_map(|v| Some(Value::from(v))),
        any::<u32>().prop_map(|v| Some(Value::from(v))),
        Just(Some(Value::from(u64::MAX))),
        Just(Some(Value::from(-1.5))),
        Just(Some(Value::Null)),
        Just(Some(Value::from(vec![0u64, 0, 0]))),
        Just(Some(Value::from(vec![u64::MAX, u64::MAX, 3]))),
        "[a-z0-9{}_:./-]{0,24}".prop_map(|s| Some(Value::from(s))),
        Just(Some(Value::Object(Default::default()))),
    ]
}

fn spec() -> FrameSpec {
    FrameSpec {
        image_size: 24,
        views: vec![Some(View::Top), None],
        history_stride: 2,
        chunk: 4,
        state_dim: 6,
        action_dim: 5,
    }
}

proptest! {
    #![proptest_config(ProptestConfig { rng_seed: RngSeed::Fixed(96), failure_persistence: None, ..ProptestConfig::with_cases(96) })]

    #[test]
    fn damaged_info_json_is_refused_by_file_or_loads(v3 in any::<bool>(), at in any::<prop::sample::Index>(), new in json_value()) {
        let dir = copy(if v3 { "v30" } else { "v21" });
        let file = dir.path().join("meta/info.json");
        let mut info: Value = serde_json::from_str(&std::fs::read_to_string(&file).unwrap()).unwrap();
        let mut all = Vec::new();
        paths(&info, Vec::new(), &mut all);
        all.remove(0);
        let path = all[at.index(all.len())].clone();
        replace(&mut info, &path, new);
        std::fs::write(&file, serde_json::to_string(&info).unwrap()).unwrap();
        let config = DatasetConfig { path: dir.path().display().to_string(), ..DatasetConfig::default() };
        if let Err(e) = load_demonstrations(&config, &spec(), None) {
            let text = e.to_string();
            prop_assert!(text.contains(&dir.path().display().to_string()), "{}", text);
        }
    }
}

/// The case the generator found: a shape whose size overflows is refused by name, not
/// multiplied out.
#[test]
fn an_overflowing_feature_shape_is_refused_by_name() {
    let dir = copy("v30");
    let file = dir.path().join("meta/info.json");
    let mut info: Value = serde_json::from_str(&std::fs::read_to_string(&file).unwrap()).unwrap();
    info["features"]["observation.state"]["shape"] = Value::from(vec![u64::MAX, u64::MAX]);
    std::fs::write(&file, serde_json::to_string(&info).unwrap()).unwrap();
    let config = DatasetConfig { path: dir.path().display().to_string(), ..DatasetConfig::default() };
    let err = load_demonstrations(&config, &spec(), None).err().expect("refused").to_string();
    assert!(err.contains("features.observation.state.shape"), "{err}");
}
