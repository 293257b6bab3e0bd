//! Equation tests of the adapter layer. Reference values: `tests/reference/equations.py`
//! (printed output in `tests/reference/equations.out`).

mod common;

use common::{assert_close, values};

use burn::module::Param;
use burn::tensor::{Device, Tensor, TensorData};
use robofl_adapters::router::{dual_gated, initial_gate_logit, sampled_top1, top_k_renormalized};
use robofl_adapters::{
    tensor_store, AdaptedLinear, AdapterKind, ExpertMixing, ForwardContext, Gating, HostTensor, LoraConfig,
    ModulePath, TensorMap,
};

fn t2(v: &[f32], shape: [usize; 2], d: &Device) -> Tensor<2> {
    Tensor::from_data(TensorData::new(v.to_vec(), shape), d)
}

fn t3(v: &[f32], shape: [usize; 3], d: &Device) -> Tensor<3> {
    Tensor::from_data(TensorData::new(v.to_vec(), shape), d)
}

fn module(path: &str) -> ModulePath {
    path.parse().expect("a valid module path")
}

/// Paper, "Routed Expert Integration": π holds the renormalised top-k weights.
#[test]
fn top_k_weights_are_renormalized_over_the_kept_experts() {
    let d = Device::flex();
    let p = t2(&[0.1, 0.4, 0.2, 0.3, 0.25, 0.25, 0.3, 0.2], [2, 4], &d);
    let pi = values(top_k_renormalized(p, 2));
    assert_close(
        &pi,
        &[
            0.0,
            0.5714285714285715,
            0.0,
            0.4285714285714286,
            0.45454545454545453,
            0.0,
            0.5454545454545454,
            0.0,
        ],
        1e-6,
    );
}

/// The FedVLA-style dual gate against `tests/reference/baselines.py` (values in
/// `baselines.out`): row 0 drops its second candidate (p₀ below τ₀), row 1 keeps both,
/// row 2 keeps its best expert although τ₂ rejects it; the thresholds get the
/// straight-through gradient, and an expert that is nobody's candidate gets none.
#[test]
fn dual_gate_matches_reference() {
    let d = Device::flex().autodiff();
    let logits =
        t2(&[0.3, -0.2, 0.9, 0.1, 1.2, 0.4, -0.5, 0.0, 0.05, 0.0, 0.1, -0.3], [3, 4], &d).require_grad();
    let gate = Tensor::<1>::from_floats([-1.0, -2.5, 0.2, -1.8], &d).require_grad();
    let costs = t2(&[1.0, -0.5, 2.0, 0.3, -1.0, 0.7, 0.2, 1.5, 0.4, 0.9, -0.6, 1.1], [3, 4], &d);
    let probs = burn::tensor::activation::softmax(logits.clone(), 1);
    let (weights, active) = dual_gated(probs, gate.clone(), 2);
    assert_close(&values(active), &[0.0, 0.0, 1.0, 0.0, 1.0, 1.0, 0.0, 0.0, 1.0, 0.0, 1.0, 0.0], 0.0);
    assert_close(
        &values(weights.clone()),
        &[
            0.0,
            0.0,
            1.0,
            0.0,
            0.6899744811276125,
            0.31002551887238755,
            0.0,
            0.0,
            0.48750260351578956,
            0.0,
            0.5124973964842103,
            0.0,
        ],
        1e-6,
    );
    let grads = (weights * costs).sum().backward();
    let grad_gate = gate.grad(&grads).expect("thresholds are trainable");
    assert_close(
        &values(grad_gate),
        &[0.11469956662235603, -0.02314802860503562, 0.047155678362109654, 0.0],
        1e-5,
    );
    let grad_logits = logits.grad(&grads).expect("the router is trainable");
    assert_close(
        &values(grad_logits),
        &[
            -0.09834806702357923,
            0.01836899721219254,
            0.05518351708921898,
            0.024795552722167713,
            -0.4749771362888566,
            0.4570449274599042,
            0.006770138227807365,
            0.011162070712167349,
            0.3136319224328332,
            -0.003430261852344074,
            -0.3076604599971944,
            -0.0025412004722724646,
        ],
        1e-5,
    );
}

/// Router exploration's straight-through Gumbel-softmax against `equations.py`
/// (`sampled_top1_*`): the forward mixes with the one-hot of `argmax(ln p + g)`, the
/// backward is the soft sample's at `T = 0.5`.
#[test]
fn sampled_top1_matches_reference() {
    let d = Device::flex().autodiff();
    let logits = t2(&[0.3, -0.2, 0.9, 0.1, 1.2, 0.4, -0.5, 0.0], [2, 4], &d).require_grad();
    let noise = t2(&[0.5, 1.4, -0.3, 0.2, -0.6, 0.1, 0.4, 0.1], [2, 4], &d);
    let costs = t2(&[1.0, -0.5, 2.0, 0.3, -1.0, 0.7, 0.2, 1.5], [2, 4], &d);
    let probs = burn::tensor::activation::softmax(logits.clone(), 1);
    let (weights, hard) = sampled_top1(probs, noise, 0.5);
    let one_hot = [0.0, 1.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0];
    assert_close(&values(hard), &one_hot, 0.0);
    assert_close(&values(weights.clone()), &one_hot, 1e-7);
    let grads = (weights * costs).sum().backward();
    let grad = logits.grad(&grads).expect("the router is trainable");
    assert_close(
        &values(grad),
        &[
            0.3218471133578894,
            -0.8496235039114097,
            0.5301687408592841,
            -0.0023923503057637126,
            -0.8808237575340839,
            0.4228817796585003,
            0.026023071199855485,
            0.43191890667572813,
        ],
        1e-5,
    );
}

/// With every threshold at 0 the dual gate is plain top-k; with every threshold at 1
/// each token keeps only its best expert. Thresholds start at the uniform share 1/E.
#[test]
fn dual_gate_spans_top_k_to_top_1() {
    let d = Device::flex();
    let p = t2(&[0.1, 0.4, 0.2, 0.3, 0.25, 0.25, 0.3, 0.2], [2, 4], &d);
    let open = Tensor::<1>::from_floats([-30.0; 4], &d);
    let (pi, _) = dual_gated(p.clone(), open, 2);
    let plain: Vec<f64> = values(top_k_renormalized(p.clone(), 2)).iter().map(|&v| v as f64).collect();
    assert_close(&values(pi), &plain, 1e-6);
    let shut = Tensor::<1>::from_floats([30.0; 4], &d);
    let (pi, active) = dual_gated(p.clone(), shut, 2);
    let best: Vec<f64> = values(top_k_renormalized(p, 1)).iter().map(|&v| v as f64).collect();
    assert_close(&values(pi), &best, 1e-6);
    assert_eq!(values(active).iter().sum::<f32>(), 2.0);
    let tau = 1.0 / (1.0 + (-initial_gate_logit(8) as f64).exp());
    assert!((tau - 0.125).abs() < 1e-6, "{tau}");
    assert_eq!(initial_gate_logit(1), 0.0, "a one-expert bank's threshold is finite");
}

/// `h(z) = W⁰z + γ Σ_e π_e(z) B_e A_e z` against the numpy reference.
#[test]
fn routed_expert_integration_matches_reference() {
    let d = Device::flex();
    let kind = AdapterKind::Experts {
        lora: LoraConfig { rank: 2, alpha: 32.0, dropout: 0.0 },
        experts: 3,
        top_k: 2,
        gating: Gating::TopK,
        router_context: 0,
    };
    let mut lin = AdaptedLinear::new(module("layers.0.und.self_attn.q_proj"), 3, 2, false, &kind, 1, &d);
    lin.base.weight = Param::from_tensor(t2(&[0.1, 0.2, 0.3, -0.3, 0.1, 0.0], [2, 3], &d));
    let bank = lin.experts.as_mut().unwrap();
    bank.lora_a = Param::from_tensor(t3(
        &[0.1, 0.0, -0.2, 0.3, 0.1, 0.0, 0.0, 0.2, 0.1, -0.1, 0.0, 0.4, 0.2, -0.3, 0.0, 0.0, 0.1, 0.1],
        [3, 2, 3],
        &d,
    ));
    bank.lora_b = Param::from_tensor(t3(
        &[1.0, 0.5, 0.0, -1.0, 0.5, 0.5, 1.0, 0.0, -1.0, 0.0, 0.5, 2.0],
        [3, 2, 2],
        &d,
    ));
    bank.router.weight =
        Param::from_tensor(t2(&[0.2, -0.1, 0.3, 0.0, 0.4, -0.2, -0.3, 0.1, 0.1], [3, 3], &d));
    let z = t3(&[0.5, -1.0, 2.0, 1.5, 0.25, -0.5], [1, 2, 3], &d);
    let mut ctx = ForwardContext::eval();
    let h = values(lin.forward(z, &mut ctx));
    assert_close(&h, &[-5.109319429031233, 1.1059165741873949, 2.351343111687526, -4.082566759323132], 1e-5);
    // The dense pre-top-k probabilities are exposed for pooling under the module path.
    assert_eq!(ctx.routes.len(), 1);
    assert_eq!(ctx.routes[0].module, module("layers.0.und.self_attn.q_proj"));
    assert_close(
        &values(ctx.routes[0].probs.clone()),
        &[
            0.6137561974628912,
            0.12391523916539789,
            0.2623285633717109,
            0.38070643922958597,
            0.41035743698529387,
            0.20893612378512014,
        ],
        1e-6,
    );
}

/// A fresh LoRA (B = 0) leaves the base output unchanged; A is Kaiming-uniform within 1/√d_in.
#[test]
fn fresh_lora_is_the_identity_update_with_kaiming_a() {
    let d = Device::flex();
    let kind = AdapterKind::Lora(LoraConfig { rank: 4, alpha: 8.0, dropout: 0.0 });
    let lin = AdaptedLinear::new(ModulePath::StateProj, 16, 8, true, &kind, 3, &d);
    let plain = AdaptedLinear::new(ModulePath::StateProj, 16, 8, true, &AdapterKind::None, 3, &d);
    let z = Tensor::<3>::ones([2, 5, 16], &d);
    let mut ctx = ForwardContext::eval();
    assert_eq!(values(lin.forward(z.clone(), &mut ctx)), values(plain.forward(z, &mut ctx)));
    let lora = lin.lora.as_ref().unwrap();
    assert!(values(lora.lora_b.val()).iter().all(|&v| v == 0.0));
    let a = values(lora.lora_a.val());
    let bound = 1.0 / 16f32.sqrt();
    assert!(a.iter().all(|v| v.abs() <= bound) && a.iter().any(|v| v.abs() > bound * 0.5));
    assert_eq!(lora.scale, 2.0, "γ = α / r");
}

/// `γ B A z` with hand-computed values: A = [[1, 0], [0, 1]], B = [[2, 0]], γ = 0.5.
#[test]
fn lora_update_is_scaled_b_times_a() {
    let d = Device::flex();
    let kind = AdapterKind::Lora(LoraConfig { rank: 2, alpha: 1.0, dropout: 0.0 });
    let mut lin = AdaptedLinear::new(ModulePath::StateProj, 2, 1, false, &kind, 0, &d);
    lin.base.weight = Param::from_tensor(t2(&[0.0, 0.0], [1, 2], &d));
    let lora = lin.lora.as_mut().unwrap();
    lora.lora_a = Param::from_tensor(t2(&[1.0, 0.0, 0.0, 1.0], [2, 2], &d));
    lora.lora_b = Param::from_tensor(t2(&[2.0, 0.0], [1, 2], &d));
    let z = t3(&[3.0, 5.0], [1, 1, 2], &d);
    let h = values(lin.forward(z, &mut ForwardContext::eval()));
    assert_eq!(h, vec![3.0]); // 0.5 · 2 · 3
    assert_eq!(values(lin.lora.unwrap().delta_weight()), vec![1.0, 0.0]);
}

#[test]
fn tensor_store_round_trips_and_names_the_bad_tensor() {
    let d = Device::flex();
    let kind = AdapterKind::Lora(LoraConfig::default());
    let lin = AdaptedLinear::new(ModulePath::StateProj, 8, 4, true, &kind, 5, &d);
    let tensors = tensor_store::collect(&lin, |_| true);
    let keys: Vec<&str> = tensors.keys().map(String::as_str).collect();
    assert_eq!(keys, vec!["base.bias", "base.weight", "lora.lora_a", "lora.lora_b"]);
    let dir = tempfile::tempdir().unwrap();
    let file = dir.path().join("a.safetensors");
    let mut meta = std::collections::BTreeMap::new();
    meta.insert("k".to_string(), "v".to_string());
    tensor_store::save(&file, &tensors, &meta).unwrap();
    let (back, meta_back) = tensor_store::load(&file).unwrap();
    assert_eq!(back, tensors);
    assert_eq!(meta_back.get("k").map(String::as_str), Some("v"));

    let other = AdaptedLinear::new(ModulePath::StateProj, 8, 4, true, &kind, 99, &d);
    let restored = tensor_store::apply(other, &back, |_| true).unwrap();
    assert_eq!(tensor_store::collect(&restored, |_| true), tensors);

    let mut wrong = TensorMap::new();
    wrong.insert("base.weight".into(), HostTensor::new(vec![3, 8], vec![0.0; 24]));
    let err = tensor_store::apply(
        AdaptedLinear::new(ModulePath::StateProj, 8, 4, true, &kind, 1, &d),
        &wrong,
        |_| false,
    )
    .unwrap_err();
    assert!(err.to_string().contains("base.weight") && err.to_string().contains("[4, 8]"), "{err}");
    let mut unknown = TensorMap::new();
    unknown.insert("base.nope".into(), HostTensor::new(vec![1], vec![0.0]));
    let err = tensor_store::apply(
        AdaptedLinear::new(ModulePath::StateProj, 8, 4, true, &kind, 1, &d),
        &unknown,
        |_| false,
    )
    .unwrap_err();
    assert!(err.to_string().contains("base.nope"), "{err}");
    let mut nan = TensorMap::new();
    nan.insert("base.bias".into(), HostTensor::new(vec![4], vec![f32::NAN; 4]));
    assert!(tensor_store::apply(
        AdaptedLinear::new(ModulePath::StateProj, 8, 4, true, &kind, 1, &d),
        &nan,
        |_| false
    )
    .is_err());

    std::fs::write(dir.path().join("broken.safetensors"), b"\x10\x00\x00").unwrap();
    let err = tensor_store::load(&dir.path().join("broken.safetensors")).unwrap_err();
    assert!(err.to_string().contains("broken.safetensors"), "{err}");
}

/// Adapter kinds written before dual gating (no `gating` key) still read as top-k; a
/// dual-gated kind says so, and only it carries the thresholds.
#[test]
fn gating_is_part_of_the_adapter_kind() {
    let old = r#"{"kind":"experts","rank":4,"alpha":8.0,"dropout":0.0,"experts":3,"top_k":2}"#;
    let kind: AdapterKind = serde_json::from_str(old).unwrap();
    assert!(matches!(kind, AdapterKind::Experts { gating: Gating::TopK, .. }));
    assert_eq!(serde_json::to_string(&kind).unwrap(), old);
    let AdapterKind::Experts { lora, .. } = kind else { unreachable!() };
    let dual = AdapterKind::Experts { lora, experts: 3, top_k: 2, gating: Gating::Dual, router_context: 0 };
    let text = serde_json::to_string(&dual).unwrap();
    assert!(text.contains(r#""gating":"dual""#), "{text}");
    assert_eq!(serde_json::from_str::<AdapterKind>(&text).unwrap(), dual);
    let d = Device::flex();
    let lin = AdaptedLinear::new(module("layers.0.act.mlp.up_proj"), 4, 2, false, &dual, 1, &d);
    let keys: Vec<String> = tensor_store::collect(&lin, |_| true).into_keys().collect();
    assert!(keys.contains(&"experts.router.expert_gate".to_string()), "{keys:?}");
    let plain = AdaptedLinear::new(
        module("layers.0.act.mlp.up_proj"),
        4,
        2,
        false,
        &AdapterKind::Experts {
            lora: LoraConfig::default(),
            experts: 3,
            top_k: 2,
            gating: Gating::TopK,
            router_context: 0,
        },
        1,
        &d,
    );
    assert!(!tensor_store::collect(&plain, |_| true).keys().any(|k| k.contains("expert_gate")));
}

/// Same tensors and metadata, same bytes: the safetensors header is written in a fixed
/// order, whatever order the metadata map of the encoder iterates in (a fresh `HashMap`
/// per call, each with its own hash seed), and it reads back unchanged.
#[test]
fn safetensors_bytes_are_deterministic_and_read_back() {
    let mut tensors = TensorMap::new();
    tensors.insert("b.weight".into(), HostTensor::new(vec![2, 3], (0..6).map(|i| i as f32 * 0.5).collect()));
    tensors.insert("a.bias".into(), HostTensor::new(vec![3], vec![1.0, -2.0, 3.5]));
    let metadata: std::collections::BTreeMap<String, String> =
        (0..24).map(|i| (format!("key{i:02}"), format!("value {i}"))).collect();
    let first = tensor_store::to_bytes(&tensors, &metadata).unwrap();
    for _ in 0..8 {
        assert_eq!(tensor_store::to_bytes(&tensors, &metadata).unwrap(), first);
    }
    let header_len = u64::from_le_bytes(first[..8].try_into().unwrap()) as usize;
    assert_eq!(header_len % 8, 0, "the header keeps the format's 8-byte alignment");
    let (back, meta) = tensor_store::from_bytes(&first, std::path::Path::new("memory")).unwrap();
    assert_eq!(meta, metadata);
    assert_eq!(back["b.weight"].data, tensors["b.weight"].data);
    assert_eq!(back["a.bias"].shape, vec![3]);
}

/// A bank of three experts with fixed factors on `layers.0.act.mlp.up_proj`, and the same
/// module carrying expert `e` alone as a plain LoRA.
fn probe_bank(d: &Device) -> (AdaptedLinear, Vec<AdaptedLinear>) {
    let lora = LoraConfig { rank: 2, alpha: 4.0, dropout: 0.0 };
    let kind = AdapterKind::Experts {
        lora: lora.clone(),
        experts: 3,
        top_k: 2,
        gating: Gating::TopK,
        router_context: 0,
    };
    let path = module("layers.0.act.mlp.up_proj");
    let mut bank = AdaptedLinear::new(path, 3, 2, false, &kind, 1, d);
    bank.base.weight = Param::from_tensor(t2(&[0.1, 0.2, 0.3, -0.3, 0.1, 0.0], [2, 3], d));
    let a = [0.1, 0.0, -0.2, 0.3, 0.1, 0.0, 0.0, 0.2, 0.1, -0.1, 0.0, 0.4, 0.2, -0.3, 0.0, 0.0, 0.1, 0.1];
    let b = [1.0, 0.5, 0.0, -1.0, 0.5, 0.5, 1.0, 0.0, -1.0, 0.0, 0.5, 2.0];
    let experts = bank.experts.as_mut().unwrap();
    experts.lora_a = Param::from_tensor(t3(&a, [3, 2, 3], d));
    experts.lora_b = Param::from_tensor(t3(&b, [3, 2, 2], d));
    experts.router.weight =
        Param::from_tensor(t2(&[0.2, -0.1, 0.3, 0.0, 0.4, -0.2, -0.3, 0.1, 0.1], [3, 3], d));
    let singles = (0..3)
        .map(|e| {
            let mut single = AdaptedLinear::new(path, 3, 2, false, &AdapterKind::Lora(lora.clone()), 1, d);
            single.base.weight = bank.base.weight.clone();
            let one = single.lora.as_mut().unwrap();
            one.lora_a = Param::from_tensor(t2(&a[e * 6..e * 6 + 6], [2, 3], d));
            one.lora_b = Param::from_tensor(t2(&b[e * 4..e * 4 + 4], [2, 2], d));
            single
        })
        .collect();
    (bank, singles)
}

/// The probes' interventions replace the mixing weights of the banks of one path only, and
/// never the probabilities the router records.
#[test]
fn route_interventions_mix_the_experts_as_they_say() {
    use robofl_adapters::{InterventionScope, PathKind, Projection, RouteIntervention};
    let d = Device::flex();
    let (bank, singles) = probe_bank(&d);
    let z = t3(&[0.5, -1.0, 2.0, 1.5, 0.25, -0.5, -0.2, 0.7, 0.1], [1, 3, 3], &d);
    let run = |intervention: Option<(InterventionScope, RouteIntervention)>| {
        let mut ctx = ForwardContext::eval();
        ctx.intervention = intervention;
        let h = values(bank.forward(z.clone(), &mut ctx));
        (h, values(ctx.routes[0].probs.clone()))
    };
    let (routed, probs) = run(None);
    let wide = |v: Vec<f32>| v.into_iter().map(f64::from).collect::<Vec<f64>>();
    let single: Vec<Vec<f64>> =
        singles.iter().map(|s| wide(values(s.forward(z.clone(), &mut ForwardContext::eval())))).collect();
    for (e, alone) in single.iter().enumerate() {
        let (h, p) = run(Some((InterventionScope::Path(PathKind::Act), RouteIntervention::Expert(e))));
        assert_close(&h, alone, 1e-6);
        assert_close(&p, &wide(probs.clone()), 0.0);
        let (h, _) = run(Some((InterventionScope::Bank(bank.path), RouteIntervention::Expert(e))));
        assert_close(&h, alone, 1e-6);
    }
    // Uniform: the mean of the three single-expert outputs (the base is common).
    let mean: Vec<f64> =
        (0..single[0].len()).map(|i| single.iter().map(|s| s[i]).sum::<f64>() / 3.0).collect();
    assert_close(&run(Some((InterventionScope::Every, RouteIntervention::Uniform))).0, &mean, 1e-6);
    // An intervention on another path, or on another bank of this one, leaves this bank
    // routed as usual.
    let routed = wide(routed);
    assert_close(
        &run(Some((InterventionScope::Path(PathKind::Und), RouteIntervention::Uniform))).0,
        &routed,
        0.0,
    );
    let neighbour = ModulePath::layer(0, PathKind::Act, Projection::Down);
    assert_ne!(neighbour, bank.path);
    assert_close(
        &run(Some((InterventionScope::Bank(neighbour), RouteIntervention::Uniform))).0,
        &routed,
        0.0,
    );
    // Scrambled: each token mixes with the top-2 of a permutation of its own p; over many
    // draws each token meets several different mixes, all from its own probabilities.
    let mut ctx = ForwardContext::train(7);
    ctx.intervention = Some((InterventionScope::Every, RouteIntervention::Scrambled));
    ctx.training = false;
    let mut outputs = std::collections::BTreeSet::new();
    for _ in 0..12 {
        let h = values(bank.forward(z.clone(), &mut ctx));
        outputs.insert(h.iter().map(|v| (v * 1e6).round() as i64).collect::<Vec<_>>());
    }
    assert!(outputs.len() > 1, "scrambling draws different permutations");
}

/// Under router exploration a training forward serves every token with one expert alone,
/// drawn from the router's own `p` (Gumbel-max); an evaluation forward, or a probe's
/// intervention, ignores the setting.
#[test]
fn router_exploration_serves_each_token_with_one_sampled_expert() {
    let d = Device::flex();
    let wide = |v: &[f32]| v.iter().map(|&x| f64::from(x)).collect::<Vec<f64>>();
    let (bank, singles) = probe_bank(&d);
    let z = t3(&[0.5, -1.0, 2.0, 1.5, 0.25, -0.5, -0.2, 0.7, 0.1], [1, 3, 3], &d);
    let alone: Vec<Vec<f32>> =
        singles.iter().map(|s| values(s.forward(z.clone(), &mut ForwardContext::eval()))).collect();
    let mut eval = ForwardContext::eval();
    let routed = values(bank.forward(z.clone(), &mut eval));
    let probs = values(eval.routes[0].probs.clone());
    let sampled = ExpertMixing::SampledTop1 { temperature: 1.0 };
    let mut not_training = ForwardContext::eval();
    not_training.mixing = sampled;
    assert_close(&values(bank.forward(z.clone(), &mut not_training)), &wide(&routed), 0.0);

    let mut ctx = ForwardContext::train(11);
    ctx.mixing = sampled;
    let draws = 400;
    let mut served = [[0usize; 3]; 3];
    for _ in 0..draws {
        ctx.routes.clear();
        let h = values(bank.forward(z.clone(), &mut ctx));
        let active = values(ctx.routes[0].active.clone());
        for token in 0..3 {
            let row = &active[token * 3..token * 3 + 3];
            assert_eq!(row.iter().sum::<f32>(), 1.0, "token {token} uses exactly one expert: {row:?}");
            let e = row.iter().position(|&a| a == 1.0).unwrap();
            served[token][e] += 1;
            // the output is that expert's alone
            for o in 0..2 {
                let i = token * 2 + o;
                assert!(
                    (h[i] - alone[e][i]).abs() < 1e-5,
                    "token {token} output {o}: {} vs {}",
                    h[i],
                    alone[e][i]
                );
            }
        }
        assert_close(&values(ctx.routes[0].probs.clone()), &wide(&probs), 1e-6);
    }
    for (token, counts) in served.iter().enumerate() {
        for (e, &n) in counts.iter().enumerate() {
            let share = n as f32 / draws as f32;
            let p = probs[token * 3 + e];
            // 400 draws: a binomial share's standard deviation is at most 0.025
            assert!((share - p).abs() < 0.1, "token {token}, expert {e}: served {share}, p = {p}");
        }
    }

    use robofl_adapters::{InterventionScope, RouteIntervention};
    ctx.intervention = Some((InterventionScope::Every, RouteIntervention::Expert(2)));
    assert_close(&values(bank.forward(z, &mut ctx)), &wide(&alone[2]), 1e-6);
}
