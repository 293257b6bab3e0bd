//! Loading upstream InternVLA-A1 checkpoint directories: one file or shards with an
//! index, F32/BF16/F16, the tied embedding, and one error naming every key at fault.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use robofl_adapters::tensor_store;
use robofl_adapters::AdapterKind;
use robofl_model::internvla::checkpoint::{self, CheckpointError, Destination};
use robofl_model::internvla::InternVlaA1;
use robofl_model::ModelConfig;
use safetensors::tensor::{Dtype, TensorView};

fn fixture() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../../tests/reference/internvla")
}

fn model() -> InternVlaA1 {
    let config = ModelConfig::load(fixture().join("tiny.toml").to_str().unwrap()).unwrap();
    InternVlaA1::new(&config, &AdapterKind::None, 0, &robofl_model::default_device()).unwrap()
}

/// The fixture's tensors under upstream names, f32.
fn upstream_tensors() -> BTreeMap<String, (Vec<usize>, Vec<f32>)> {
    let shard = checkpoint::read_shard(&fixture().join("checkpoint/model.safetensors")).unwrap();
    shard.into_iter().map(|(k, t)| (k, (t.shape, t.data))).collect()
}

enum Encoding {
    F32,
    Bf16,
}

fn write_file(file: &Path, tensors: &BTreeMap<String, (Vec<usize>, Vec<f32>)>, encoding: &Encoding) {
    let bytes: Vec<(String, Vec<usize>, Vec<u8>)> = tensors
        .iter()
        .map(|(k, (shape, values))| {
            let data = match encoding {
                Encoding::F32 => values.iter().flat_map(|v| v.to_le_bytes()).collect(),
                Encoding::Bf16 => {
                    values.iter().flat_map(|v| half::bf16::from_f32(*v).to_le_bytes()).collect()
                }
            };
            (k.clone(), shape.clone(), data)
        })
        .collect();
    let dtype = match encoding {
        Encoding::F32 => Dtype::F32,
        Encoding::Bf16 => Dtype::BF16,
    };
    let views: Vec<(String, TensorView<'_>)> =
        bytes.iter().map(|(k, s, d)| (k.clone(), TensorView::new(dtype, s.clone(), d).unwrap())).collect();
    std::fs::write(file, safetensors::serialize(views, None).unwrap()).unwrap();
}

fn write_sharded(dir: &Path, tensors: &BTreeMap<String, (Vec<usize>, Vec<f32>)>, encoding: Encoding) {
    let (first, second): (BTreeMap<_, _>, BTreeMap<_, _>) =
        tensors.iter().map(|(k, v)| (k.clone(), v.clone())).partition(|(k, _)| k.contains("visual"));
    write_file(&dir.join("model-00001-of-00002.safetensors"), &first, &encoding);
    write_file(&dir.join("model-00002-of-00002.safetensors"), &second, &encoding);
    let mut weight_map = serde_json::Map::new();
    for k in first.keys() {
        weight_map.insert(k.clone(), "model-00001-of-00002.safetensors".into());
    }
    for k in second.keys() {
        weight_map.insert(k.clone(), "model-00002-of-00002.safetensors".into());
    }
    let index = serde_json::json!({ "metadata": { "total_size": 0 }, "weight_map": weight_map });
    std::fs::write(dir.join(checkpoint::INDEX_FILE), index.to_string()).unwrap();
}

fn parameters(model: &InternVlaA1) -> BTreeMap<String, Vec<f32>> {
    tensor_store::collect(model, |_| true).into_iter().map(|(k, t)| (k, t.data)).collect()
}

#[test]
fn every_parameter_maps_to_one_upstream_name_and_back() {
    let m = model();
    for key in tensor_store::parameter_shapes(&m).keys() {
        let upstream = checkpoint::upstream_name(key).unwrap_or_else(|| panic!("{key} has no upstream name"));
        assert_eq!(checkpoint::destination(&upstream), Destination::Parameter(key.clone()), "{upstream}");
    }
    assert_eq!(checkpoint::destination("model.cosmos.encoder.conv_in.weight"), Destination::Ignored);
    assert_eq!(
        checkpoint::destination("model.qwen3_vl_with_expert.act_expert.layers.0.mlp.fc9.weight"),
        Destination::Unknown
    );
    assert_eq!(checkpoint::destination("optimizer.state"), Destination::Unknown);
}

#[test]
fn shapes_from_the_config_alone_equal_the_built_model() {
    let config = ModelConfig::load(fixture().join("tiny.toml").to_str().unwrap()).unwrap();
    assert_eq!(checkpoint::expected_shapes(&config), checkpoint::base_parameter_shapes(&model()));
    checkpoint::check(&config, &fixture().join("checkpoint")).unwrap();
    // The 3B preset's checkpoint is checked without building it: the tiny one misses most.
    let big = ModelConfig::preset("internvla-a1-3b").unwrap();
    let shapes = checkpoint::expected_shapes(&big);
    let params: usize = shapes.values().map(|s| s.iter().product::<usize>()).sum();
    assert!((3_000_000_000..4_000_000_000).contains(&params), "{params}");
    let err = checkpoint::check(&big, &fixture().join("checkpoint")).unwrap_err();
    assert!(matches!(err, CheckpointError::Mismatch { .. }), "{err}");
}

#[test]
fn sharded_bf16_checkpoint_loads_to_the_rounded_weights() {
    let tensors = upstream_tensors();
    let dir = tempfile::tempdir().unwrap();
    write_sharded(dir.path(), &tensors, Encoding::Bf16);
    let loaded = parameters(&checkpoint::load(model(), dir.path()).unwrap());
    let reference = parameters(&checkpoint::load(model(), &fixture().join("checkpoint")).unwrap());
    assert_eq!(loaded.len(), reference.len());
    for (key, values) in &reference {
        let rounded: Vec<f32> = values.iter().map(|v| half::bf16::from_f32(*v).to_f32()).collect();
        assert_eq!(&loaded[key], &rounded, "{key}");
    }
}

#[test]
fn the_embedding_is_read_from_either_tied_name_and_cosmos_tensors_are_read_past() {
    let mut tensors = upstream_tensors();
    let lm_head = "model.qwen3_vl_with_expert.und_expert.lm_head.weight";
    let embedding = tensors.remove(lm_head).unwrap();
    tensors.insert(
        "model.qwen3_vl_with_expert.und_expert.model.language_model.embed_tokens.weight".into(),
        embedding.clone(),
    );
    tensors.insert("model.cosmos.encoder.conv_in.weight".into(), (vec![2, 2], vec![0.5; 4]));
    let dir = tempfile::tempdir().unwrap();
    write_file(&dir.path().join(checkpoint::SINGLE_FILE), &tensors, &Encoding::F32);
    let loaded = parameters(&checkpoint::load(model(), dir.path()).unwrap());
    assert_eq!(loaded["embed_tokens"], embedding.1);
}

#[test]
fn one_error_lists_missing_unexpected_and_misshaped_names() {
    let mut tensors = upstream_tensors();
    let gone = "model.qwen3_vl_with_expert.gen_expert.layers.1.self_attn.k_norm.weight";
    let extra = "model.qwen3_vl_with_expert.act_expert.layers.7.self_attn.q_proj.weight";
    let wrong = "model.action_in_proj.weight";
    tensors.remove(gone);
    tensors.insert(extra.into(), (vec![4], vec![0.0; 4]));
    tensors.insert(wrong.into(), (vec![32, 9], vec![0.0; 32 * 9]));
    tensors.insert("model.unrelated.weight".into(), (vec![1], vec![1.0]));
    let dir = tempfile::tempdir().unwrap();
    write_file(&dir.path().join(checkpoint::SINGLE_FILE), &tensors, &Encoding::F32);
    let err = checkpoint::load(model(), dir.path()).map(|_| ()).unwrap_err();
    let CheckpointError::Mismatch { missing, unexpected, misshaped, .. } = &err else { panic!("{err}") };
    assert_eq!(missing, &vec![gone.to_string()]);
    assert_eq!(unexpected, &vec![extra.to_string(), "model.unrelated.weight".to_string()]);
    assert_eq!(misshaped, &vec![(wrong.to_string(), vec![32, 9], vec![32, 8])]);
    let message = err.to_string();
    for name in [gone, extra, wrong] {
        assert!(message.contains(name), "{message}");
    }
}

#[test]
fn unreadable_checkpoints_are_refused_by_file() {
    let empty = tempfile::tempdir().unwrap();
    let err = checkpoint::load(model(), empty.path()).map(|_| ()).unwrap_err();
    assert!(matches!(err, CheckpointError::NotACheckpoint { .. }), "{err}");

    let garbage = tempfile::tempdir().unwrap();
    std::fs::write(garbage.path().join(checkpoint::SINGLE_FILE), b"\xff\xff\xff\xff\xff\xff\xff\x7fjunk")
        .unwrap();
    let err = checkpoint::load(model(), garbage.path()).map(|_| ()).unwrap_err();
    assert!(err.to_string().contains("model.safetensors"), "{err}");

    let escaping = tempfile::tempdir().unwrap();
    std::fs::write(
        escaping.path().join(checkpoint::INDEX_FILE),
        r#"{"weight_map": {"model.state_proj.weight": "../../etc/passwd"}}"#,
    )
    .unwrap();
    let err = checkpoint::load(model(), escaping.path()).map(|_| ()).unwrap_err();
    assert!(err.to_string().contains("not a file name inside"), "{err}");

    let mut tensors = upstream_tensors();
    tensors.get_mut("model.state_proj.bias").unwrap().1[0] = f32::NAN;
    let nan = tempfile::tempdir().unwrap();
    write_file(&nan.path().join(checkpoint::SINGLE_FILE), &tensors, &Encoding::F32);
    let err = checkpoint::load(model(), nan.path()).map(|_| ()).unwrap_err();
    assert!(
        matches!(err, CheckpointError::NonFinite { ref key, .. } if key == "model.state_proj.bias"),
        "{err}"
    );
}

#[test]
fn a_model_without_the_cosmos_encoder_reads_its_tensors_past() {
    let text = std::fs::read_to_string(fixture().join("tiny.toml")).unwrap();
    let without = text.split("[backbone.cosmos]").next().unwrap();
    let config = ModelConfig::parse(without, "tiny.toml without cosmos").unwrap();
    assert!(config.backbone.as_ref().unwrap().cosmos.is_none());
    checkpoint::check(&config, &fixture().join("checkpoint")).unwrap();
    let model = InternVlaA1::new(&config, &AdapterKind::None, 0, &robofl_model::default_device()).unwrap();
    let model = checkpoint::load(model, &fixture().join("checkpoint")).unwrap();
    assert!(model.cosmos.is_none());
    // The Haar buffer's stored value is what a model with the encoder computes with.
    let with = checkpoint::load(self::model(), &fixture().join("checkpoint")).unwrap();
    assert_eq!(with.cosmos.unwrap().wavelet, 0.70703125);
}

/// Each base parameter's dtype, by our key.
fn dtypes(model: &InternVlaA1) -> BTreeMap<String, burn::tensor::DType> {
    use burn::module::{Module, ModuleVisitor, Param};
    use burn::tensor::Tensor;
    struct Dtypes(Vec<String>, BTreeMap<String, burn::tensor::DType>);
    impl ModuleVisitor for Dtypes {
        fn enter_module(&mut self, name: &str, _: &str) {
            self.0.push(name.to_string());
        }
        fn exit_module(&mut self, _: &str, _: &str) {
            self.0.pop();
        }
        fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
            self.1.insert(self.0.join("."), param.val().dtype());
        }
    }
    let mut visitor = Dtypes(Vec::new(), BTreeMap::new());
    model.visit(&mut visitor);
    visitor.1
}

#[test]
fn a_bf16_checkpoint_kept_in_bf16_computes_exactly_what_its_f32_widening_computes() {
    use burn::tensor::DType;
    use checkpoint::BaseStorage;
    use robofl_model::internvla::parity;
    let dir = tempfile::tempdir().unwrap();
    write_sharded(dir.path(), &upstream_tensors(), Encoding::Bf16);
    let wide = checkpoint::load_stored(model(), dir.path(), BaseStorage::F32).unwrap();
    let narrow = checkpoint::load_stored(model(), dir.path(), BaseStorage::Bf16).unwrap();

    let kept = dtypes(&narrow);
    let bf16: Vec<&String> = kept.iter().filter(|(_, d)| **d == DType::BF16).map(|(k, _)| k).collect();
    assert!(kept["embed_tokens"] == DType::BF16);
    assert!(kept["layers.0.act.self_attn.q_proj.base.weight"] == DType::BF16);
    assert!(kept["vision.blocks.0.qkv.weight"] == DType::BF16, "{bf16:?}");
    for key in &bf16 {
        let matrix = key.ends_with("weight") && !key.contains("norm");
        assert!(matrix || key.as_str() == "embed_tokens", "{key} is no projection matrix");
    }
    for key in ["layers.0.act.input_norm.weight", "state_proj.base.bias", "action_out_proj.weight"] {
        assert_eq!(kept[key], DType::F32, "{key}");
    }
    assert!(dtypes(&wide).values().all(|d| *d == DType::F32));
    assert_eq!(parameters(&wide), parameters(&narrow), "the same values, held narrower");
    let one_by_one = checkpoint::load_in_batches(model(), dir.path(), BaseStorage::Bf16, 1).unwrap();
    assert_eq!(dtypes(&one_by_one), kept);
    assert_eq!(parameters(&one_by_one), parameters(&narrow), "batching changes nothing");

    let device = robofl_model::default_device();
    let inputs = fixture().join("inputs.safetensors");
    let a = parity::run(&wide, &inputs, &device).unwrap();
    let b = parity::run(&narrow, &inputs, &device).unwrap();
    assert_eq!(a.len(), b.len());
    for (name, out) in &a {
        assert_eq!(out, &b[name], "{name}");
    }

    // An f32 checkpoint asked for bf16 storage stays f32: narrowing would round it.
    let f32_kept =
        checkpoint::load_stored(model(), &fixture().join("checkpoint"), BaseStorage::Bf16).unwrap();
    assert!(dtypes(&f32_kept).values().all(|d| *d == DType::F32));
}

#[test]
fn a_lora_step_on_a_bf16_base_matches_the_f32_base_and_leaves_it_bf16() {
    use burn::optim::GradientsParams;
    use burn::tensor::DType;
    use checkpoint::BaseStorage;
    use robofl_adapters::{ForwardContext, LoraConfig};
    use robofl_model::internvla::parity;
    use robofl_model::optim::{AdamW, OptimConfig};
    let dir = tempfile::tempdir().unwrap();
    write_sharded(dir.path(), &upstream_tensors(), Encoding::Bf16);
    let device = robofl_model::default_device().autodiff();
    let config = ModelConfig::load(fixture().join("tiny.toml").to_str().unwrap()).unwrap();
    let kind = AdapterKind::Lora(LoraConfig { rank: 4, alpha: 8.0, dropout: 0.0 });
    let step = |storage: BaseStorage| {
        let model = InternVlaA1::new(&config, &kind, 3, &device).unwrap();
        let model = checkpoint::load_stored(model, dir.path(), storage).unwrap();
        let model = model.with_scope(robofl_model::TrainScope::AdaptersAndHead);
        let parity::ParityInputs { observation, actions, noise, time, .. } =
            parity::read_inputs(&fixture().join("inputs.safetensors"), &device).unwrap();
        let pass =
            model.training_pass(&observation, actions, noise, &time, &mut ForwardContext::eval()).unwrap();
        let loss = model.loss(&pass, 5);
        let value = loss.clone().into_scalar::<f32>();
        let grads = GradientsParams::from_grads(loss.backward(), &model);
        (value, AdamW::new(OptimConfig::default()).step(model, grads).0)
    };
    let (loss_wide, wide) = step(BaseStorage::F32);
    let (loss_narrow, narrow) = step(BaseStorage::Bf16);
    assert_eq!(loss_wide, loss_narrow);
    assert_eq!(parameters(&wide), parameters(&narrow), "the same step");
    assert_eq!(dtypes(&narrow)["layers.1.und.mlp.up_proj.base.weight"], DType::BF16);
}
