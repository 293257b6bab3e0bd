//! Generated hostile wire objects and chunk streams: decoded, assembled or refused with a
//! reason, never a panic.

use proptest::prelude::*;
use proptest::test_runner::RngSeed;
use robofl_adapters::HostTensor;
use robofl_federation::messages::{ClientMetrics, Upload};
use robofl_net::proto::Chunk;
use robofl_net::wire::{chunks_of, decode_download, decode_upload, encode_upload, Assembler};

fn upload() -> Vec<u8> {
    encode_upload(&Upload {
        round: 1,
        client: 2,
        adapter: [(
            "layers.0.act.mlp.up_proj.lora.lora_a".to_string(),
            HostTensor::new(vec![2, 2], vec![0.1; 4]),
        )]
        .into_iter()
        .collect(),
        head: Default::default(),
        frames: 10,
        expert_usage: None,
        metrics: ClientMetrics::default(),
    })
}

fn chunk() -> impl Strategy<Value = Chunk> {
    (any::<u32>(), 0u64..4096, 0u64..4096, proptest::collection::vec(any::<u8>(), 0..64), any::<bool>())
        .prop_map(|(round, offset, total, data, digest)| Chunk {
            round,
            offset,
            total,
            data,
            sha256: if digest { vec![7; 32] } else { Vec::new() },
        })
}

proptest! {
    #![proptest_config(ProptestConfig { rng_seed: RngSeed::Fixed(256), failure_persistence: None, ..ProptestConfig::with_cases(256) })]

    #[test]
    fn damaged_objects_decode_or_are_refused(
        flips in proptest::collection::vec((any::<prop::sample::Index>(), any::<u8>()), 0..8),
        cut in prop::option::of(any::<prop::sample::Index>()),
    ) {
        let mut bytes = upload();
        for (at, v) in flips {
            let i = at.index(bytes.len());
            bytes[i] ^= v;
        }
        if let Some(c) = cut {
            bytes.truncate(c.index(bytes.len() + 1));
        }
        let _ = decode_upload(&bytes, "peer");
        let _ = decode_download(&bytes, "peer");
    }

    #[test]
    fn arbitrary_chunk_streams_assemble_or_are_refused(cs in proptest::collection::vec(chunk(), 0..8), limit in 0usize..8192) {
        let mut a = Assembler::new(limit);
        for c in cs {
            if a.push(c).is_err() {
                break;
            }
            prop_assert!(a.received() <= limit.max(1 << 20));
        }
        let _ = a.finish();
    }

    #[test]
    fn honest_streams_in_any_chunk_size_reassemble(size in 1usize..700) {
        let bytes = upload();
        let mut a = Assembler::new(1 << 20);
        for c in chunks_of(1, &bytes, 0, size) {
            a.push(c).unwrap();
        }
        prop_assert_eq!(a.finish().unwrap(), bytes);
    }
}
