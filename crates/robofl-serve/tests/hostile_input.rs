//! Generated hostile observation frames (msgpack with numpy arrays): unpacked, read as
//! arrays or refused with a reason, never a panic — shapes whose size overflows included.

use proptest::prelude::*;
use proptest::test_runner::RngSeed;
use rmpv::Value;
use robofl_serve::msgpack_numpy::{pack, unpack, NdArray};

fn array(dtype: String, shape: Vec<u64>, data: Vec<u8>) -> Value {
    Value::Map(vec![
        (Value::Binary(b"__ndarray__".to_vec()), Value::Boolean(true)),
        (Value::Binary(b"data".to_vec()), Value::Binary(data)),
        (Value::Binary(b"dtype".to_vec()), Value::String(dtype.into())),
        (Value::Binary(b"shape".to_vec()), Value::Array(shape.into_iter().map(Value::from).collect())),
    ])
}

fn dtype() -> impl Strategy<Value = String> {
    prop_oneof![
        Just("<f4".to_string()),
        Just("<f8".to_string()),
        Just("|u1".to_string()),
        Just("<i8".to_string()),
        "[<|][a-z][0-9]{1,2}"
    ]
}

proptest! {
    #![proptest_config(ProptestConfig { rng_seed: RngSeed::Fixed(256), failure_persistence: None, ..ProptestConfig::with_cases(256) })]

    #[test]
    fn arbitrary_bytes_unpack_or_are_refused(bytes in proptest::collection::vec(any::<u8>(), 0..256)) {
        if let Ok(v) = unpack(&bytes) {
            let _ = NdArray::from_value(&v).map(|a| a.map(|a| a.to_f32()));
        }
    }

    #[test]
    fn arrays_with_any_shape_and_dtype_are_read_or_refused(
        dtype in dtype(),
        shape in proptest::collection::vec(prop_oneof![0u64..5, any::<u64>()], 0..5),
        data in proptest::collection::vec(any::<u8>(), 0..64),
    ) {
        let bytes = pack(&array(dtype, shape, data));
        let v = unpack(&bytes).unwrap();
        match NdArray::from_value(&v) {
            Some(Ok(a)) => {
                if let Ok(values) = a.to_f32() {
                    prop_assert_eq!(values.len(), a.shape.iter().product::<usize>());
                }
            }
            Some(Err(e)) => prop_assert!(!e.to_string().is_empty()),
            None => prop_assert!(false, "an array map was not recognised"),
        }
    }
}
