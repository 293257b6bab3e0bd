//! Generated hostile input for the adapter layer's parsers: module paths and safetensors
//! bytes (checkpoints, adapters and every object on the wire). None may panic; whatever
//! parses must be what it claims.

use std::path::Path;

use proptest::prelude::*;
use proptest::test_runner::RngSeed;
use robofl_adapters::{tensor_store, HostTensor, ModulePath, TensorMap};

fn valid_object() -> Vec<u8> {
    let mut tensors = TensorMap::new();
    tensors.insert("layers.0.act.mlp.up_proj.lora.lora_a".into(), HostTensor::new(vec![2, 3], vec![0.5; 6]));
    tensors.insert("action_in_proj.weight".into(), HostTensor::new(vec![4], vec![1.0, 2.0, 3.0, 4.0]));
    let meta = [("format".to_string(), "robofl-adapter-v1".to_string())].into_iter().collect();
    tensor_store::to_bytes(&tensors, &meta).unwrap()
}

fn module_like() -> impl Strategy<Value = String> {
    prop_oneof![
        "\\PC{0,48}",
        "layers\\.[0-9+-]{0,4}\\.(und|gen|act|vis|)\\.(self_attn|mlp|x)\\.[a-z_]{0,9}(\\.[a-z]{0,4})?",
        "state_proj(\\.[a-z_]{0,8})?",
    ]
}

proptest! {
    #![proptest_config(ProptestConfig { rng_seed: RngSeed::Fixed(384), failure_persistence: None, ..ProptestConfig::with_cases(384) })]

    #[test]
    fn module_paths_parse_back_or_are_refused(s in module_like()) {
        if let Ok(m) = s.parse::<ModulePath>() {
            prop_assert_eq!(m.to_string(), s.clone());
        }
        let _ = ModulePath::parse_key(&s);
    }

    #[test]
    fn arbitrary_bytes_never_panic_the_safetensors_reader(bytes in proptest::collection::vec(any::<u8>(), 0..600)) {
        let _ = tensor_store::from_bytes(&bytes, Path::new("peer"));
    }

    #[test]
    fn damaged_objects_are_refused_or_read_whole(
        flips in proptest::collection::vec((any::<prop::sample::Index>(), any::<u8>()), 0..6),
        cut in any::<prop::sample::Index>(),
        truncate in any::<bool>(),
        header_len in prop::option::of(any::<u64>()),
    ) {
        let mut bytes = valid_object();
        for (at, v) in flips {
            let i = at.index(bytes.len());
            bytes[i] ^= v;
        }
        if truncate {
            bytes.truncate(cut.index(bytes.len() + 1));
        }
        if let Some(n) = header_len {
            if bytes.len() >= 8 {
                bytes[..8].copy_from_slice(&n.to_le_bytes());
            }
        }
        if let Ok((tensors, _)) = tensor_store::from_bytes(&bytes, Path::new("peer")) {
            for t in tensors.values() {
                prop_assert_eq!(t.shape.iter().product::<usize>(), t.data.len());
            }
        }
    }
}
