//! PEFT adapters both ways: the adapter `peft` made on upstream's model attaches to ours
//! and gives upstream's outputs; ours writes it back under the same names and values.

use std::path::{Path, PathBuf};

use robofl_adapters::AdapterKind;
use robofl_model::internvla::parity::{self, Output};
use robofl_model::internvla::peft::{self, PeftError};
use robofl_model::internvla::{checkpoint, InternVlaA1};
use robofl_model::ModelConfig;

fn fixture() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../../tests/reference/internvla")
}

fn config() -> ModelConfig {
    ModelConfig::load(fixture().join("tiny.toml").to_str().unwrap()).unwrap()
}

fn base() -> InternVlaA1 {
    let model = InternVlaA1::new(&config(), &AdapterKind::None, 0, &robofl_model::default_device()).unwrap();
    checkpoint::load(model, &fixture().join("checkpoint")).unwrap()
}

#[test]
fn upstream_peft_adapter_gives_upstream_outputs() {
    let adapter = peft::read(&fixture().join("peft_adapter"), &config()).unwrap();
    assert_eq!((adapter.lora.rank, adapter.lora.alpha), (4, 8.0));
    // 2 layers × 3 paths × 7 projections + state_proj, two factors each; 4 head modules.
    assert_eq!(adapter.tensors.len(), 2 * (2 * 3 * 7 + 1) + 8);
    let model = peft::attach(base(), &adapter, 0).unwrap();
    let device = robofl_model::default_device();
    let ours = parity::run(&model, &fixture().join("inputs.safetensors"), &device).unwrap();
    let upstream = parity::read_outputs(&fixture().join("expected_peft.safetensors")).unwrap();
    let plain = parity::read_outputs(&fixture().join("expected.safetensors")).unwrap();
    for (name, want) in &upstream {
        match (&ours[name], want) {
            (Output::Float { values: a, .. }, Output::Float { values: b, .. }) => {
                let err = parity::relative_error(a, b);
                assert!(err <= 1e-4, "{name}: {err:e}");
            }
            (got, want) => assert_eq!(got, want, "{name}"),
        }
    }
    // The adapter matters: without it the action-path outputs differ.
    let (Output::Float { values: with, .. }, Output::Float { values: without, .. }) =
        (&upstream["train.velocity"], &plain["train.velocity"])
    else {
        panic!("float outputs")
    };
    assert!(parity::relative_error(with, without) > 1e-2);
}

#[test]
fn written_adapter_has_upstream_names_and_values() {
    let source = fixture().join("peft_adapter");
    let adapter = peft::read(&source, &config()).unwrap();
    let dir = tempfile::tempdir().unwrap();
    // What the model carries after attaching is what gets written.
    let attached = peft::attach(base(), &adapter, 0).unwrap();
    let collected = peft::collect(&attached, &adapter.lora);
    peft::write(dir.path(), &collected, &config()).unwrap();
    let (theirs, _) = robofl_adapters::tensor_store::load(&source.join(peft::WEIGHTS_FILE)).unwrap();
    let (ours, _) = robofl_adapters::tensor_store::load(&dir.path().join(peft::WEIGHTS_FILE)).unwrap();
    assert_eq!(ours, theirs);
    let config_json: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.path().join(peft::CONFIG_FILE)).unwrap()).unwrap();
    let upstream_json: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(source.join(peft::CONFIG_FILE)).unwrap()).unwrap();
    for key in ["peft_type", "r", "bias", "use_rslora", "use_dora"] {
        assert_eq!(config_json[key], upstream_json[key], "{key}");
    }
    // peft shortens the module lists it writes to their last names; ours are full names,
    // which peft matches the same way.
    let last_names = |v: &serde_json::Value| {
        let mut names: Vec<String> = v
            .as_array()
            .unwrap()
            .iter()
            .map(|x| x.as_str().unwrap().rsplit('.').next().unwrap().to_string())
            .collect();
        names.sort();
        names.dedup();
        names
    };
    for key in ["target_modules", "modules_to_save"] {
        assert_eq!(last_names(&config_json[key]), last_names(&upstream_json[key]), "{key}");
    }
    assert_eq!(config_json["lora_alpha"].as_f64(), upstream_json["lora_alpha"].as_f64());
    assert_eq!(peft::read(dir.path(), &config()).unwrap(), adapter);
}

#[test]
fn adapters_that_do_not_fit_are_refused_by_field_or_key() {
    let source = fixture().join("peft_adapter");
    let adapter = peft::read(&source, &config()).unwrap();
    let write_config = |dir: &Path, edit: &dyn Fn(&mut serde_json::Value)| {
        let mut value: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(source.join(peft::CONFIG_FILE)).unwrap()).unwrap();
        edit(&mut value);
        std::fs::write(dir.join(peft::CONFIG_FILE), value.to_string()).unwrap();
        std::fs::copy(source.join(peft::WEIGHTS_FILE), dir.join(peft::WEIGHTS_FILE)).unwrap();
    };
    for (field, edit) in [
        (
            "peft_type",
            &(|v: &mut serde_json::Value| v["peft_type"] = "IA3".into()) as &dyn Fn(&mut serde_json::Value),
        ),
        ("use_dora", &|v| v["use_dora"] = true.into()),
        ("rank_pattern", &|v| v["rank_pattern"] = serde_json::json!({"q_proj": 2})),
        ("r", &|v| v["r"] = 0.into()),
        ("lora_alpha", &|v| v["lora_alpha"] = "eight".into()),
    ] {
        let dir = tempfile::tempdir().unwrap();
        write_config(dir.path(), edit);
        let err = peft::read(dir.path(), &config()).unwrap_err();
        assert!(matches!(&err, PeftError::Config { field: f, .. } if *f == field), "{field}: {err}");
    }
    // A rank that disagrees with the factors: every factor is mis-shaped, in one error.
    let dir = tempfile::tempdir().unwrap();
    write_config(dir.path(), &|v| v["r"] = 2.into());
    let err = peft::read(dir.path(), &config()).unwrap_err();
    let PeftError::Keys { misshaped, .. } = &err else { panic!("{err}") };
    assert_eq!(misshaped.len(), 2 * (2 * 3 * 7 + 1));
    // A LoRA on a module robofl does not adapt (the vision tower) is named.
    let mut tensors = robofl_adapters::tensor_store::load(&source.join(peft::WEIGHTS_FILE)).unwrap().0;
    let vision =
        "base_model.model.model.qwen3_vl_with_expert.und_expert.model.visual.blocks.0.attn.qkv.lora_A.weight";
    tensors.insert(vision.into(), robofl_adapters::HostTensor::new(vec![4, 32], vec![0.0; 128]));
    let dir = tempfile::tempdir().unwrap();
    std::fs::copy(source.join(peft::CONFIG_FILE), dir.path().join(peft::CONFIG_FILE)).unwrap();
    robofl_adapters::tensor_store::save(&dir.path().join(peft::WEIGHTS_FILE), &tensors, &Default::default())
        .unwrap();
    let err = peft::read(dir.path(), &config()).unwrap_err();
    assert!(err.to_string().contains(vision), "{err}");
    // The stand-in model has no upstream counterpart.
    let tiny = ModelConfig::preset("tiny").unwrap();
    assert!(matches!(peft::read(&source, &tiny), Err(PeftError::NotInternVla(_))));
    assert!(matches!(peft::write(dir.path(), &adapter, &tiny), Err(PeftError::NotInternVla(_))));
}

#[test]
fn an_expert_bank_exports_one_peft_adapter_per_expert_and_the_routers() {
    use robofl_adapters::{LoraConfig, ModulePath, Part, PathKind, Projection};
    let lora = LoraConfig { rank: 4, alpha: 8.0, dropout: 0.0 };
    let kind = AdapterKind::Experts {
        lora: lora.clone(),
        experts: 3,
        top_k: 2,
        gating: Default::default(),
        router_context: 0,
    };
    let model = base().with_adapters(&kind, 7);
    let tensors = robofl_adapters::tensor_store::collect(&model, |k| {
        robofl_model::model::is_adapter_path(k) || robofl_model::model::is_action_head_path(k)
    });
    let dir = tempfile::tempdir().unwrap();
    peft::write_expert_bank(dir.path(), &tensors, &kind, &config()).unwrap();
    let q = ModulePath::layer(1, PathKind::Gen, Projection::Q);
    let stacked = &tensors[&q.key(Part::ExpertsA)];
    for e in 0..3 {
        let expert = peft::read(&dir.path().join(format!("expert_{e}")), &config()).unwrap();
        assert_eq!(expert.lora, lora);
        let a = &expert.tensors[&q.key(Part::LoraA)];
        let each = a.data.len();
        assert_eq!(a.data, stacked.data[e * each..(e + 1) * each]);
        assert_eq!(expert.tensors["action_out_proj.weight"], tensors["action_out_proj.weight"]);
    }
    let (routers, _) = robofl_adapters::tensor_store::load(&dir.path().join(peft::ROUTER_FILE)).unwrap();
    assert_eq!(routers.len(), config().adapted_modules().len());
    let name = format!("{}.router.weight", peft::upstream_module(q));
    assert_eq!(routers[&name], tensors[&q.key(Part::Router)]);
    let bank: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.path().join(peft::BANK_FILE)).unwrap()).unwrap();
    assert_eq!((bank["experts"].as_u64(), bank["top_k"].as_u64()), (Some(3), Some(2)));
}

#[test]
fn a_bf16_adapter_reads_as_its_rounded_values() {
    use safetensors::tensor::{Dtype, TensorView};
    let source = fixture().join("peft_adapter");
    let (tensors, _) = robofl_adapters::tensor_store::load(&source.join(peft::WEIGHTS_FILE)).unwrap();
    let bytes: Vec<(String, Vec<usize>, Vec<u8>)> = tensors
        .iter()
        .map(|(k, t)| {
            (
                k.clone(),
                t.shape.clone(),
                t.data.iter().flat_map(|v| half::bf16::from_f32(*v).to_le_bytes()).collect(),
            )
        })
        .collect();
    let views: Vec<(String, TensorView<'_>)> = bytes
        .iter()
        .map(|(k, s, d)| (k.clone(), TensorView::new(Dtype::BF16, s.clone(), d).unwrap()))
        .collect();
    let dir = tempfile::tempdir().unwrap();
    std::fs::write(dir.path().join(peft::WEIGHTS_FILE), safetensors::serialize(views, None).unwrap())
        .unwrap();
    std::fs::copy(source.join(peft::CONFIG_FILE), dir.path().join(peft::CONFIG_FILE)).unwrap();
    let f32_adapter = peft::read(&source, &config()).unwrap();
    let bf16_adapter = peft::read(dir.path(), &config()).unwrap();
    for (key, t) in &f32_adapter.tensors {
        let rounded: Vec<f32> = t.data.iter().map(|v| half::bf16::from_f32(*v).to_f32()).collect();
        assert_eq!(bf16_adapter.tensors[key].data, rounded, "{key}");
    }
}
