//! Routers that also read their sample's task evidence (`routing.router_input =
//! "token-and-task"`, a study outside the paper): the evidence itself, that a fresh
//! evidence weight changes nothing, that such a router sees the instruction where the
//! paper's token router of layer 0's action Q cannot, and that the cached prefix carries
//! the evidence to the action-only steps.

mod common;

use burn::module::Param;
use burn::tensor::{Device, Tensor, TensorData};
use common::{assert_close, fixture, values};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use robofl_adapters::{AdapterKind, AdapterKindError, ForwardContext, Gating, LoraConfig};
use robofl_model::flow_matching::sample_noise;
use robofl_model::model::task_evidence;
use robofl_model::{ModelConfig, WorldActionModel};

fn experts(router_context: usize) -> AdapterKind {
    AdapterKind::Experts {
        lora: LoraConfig::default(),
        experts: 3,
        top_k: 2,
        gating: Gating::TopK,
        router_context,
    }
}

/// Give every router a non-zero evidence weight (a trained one would be).
fn with_evidence_weights(mut model: WorldActionModel, device: &Device) -> WorldActionModel {
    for (i, lin) in model.adapted_linears_mut().into_iter().enumerate() {
        let router = &mut lin.experts.as_mut().expect("an expert bank").router;
        let [e, w] = router.context.as_ref().expect("a context weight").val().dims();
        let data: Vec<f32> = (0..e * w).map(|j| ((i * 31 + j * 7) % 13) as f32 / 13.0 - 0.5).collect();
        router.context = Some(Param::from_tensor(Tensor::from_data(TensorData::new(data, [e, w]), device)));
    }
    model
}

/// Dense probabilities of layer 0's action-path query router.
fn layer0_action_query_routes(
    model: &WorldActionModel,
    batch: &robofl_model::batch::TrainingBatch,
) -> Vec<f32> {
    let b = batch.obs.batch;
    let [_, h, a] = batch.actions.dims();
    let x = Tensor::<3>::ones([b, h, a], &batch.actions.device());
    let mut ctx = ForwardContext::eval();
    let _ = model.forward(&batch.obs, x, &vec![0.5; b], &mut ctx);
    let route = ctx.routes.iter().find(|r| r.module.to_string() == "layers.0.act.self_attn.q_proj").unwrap();
    values(route.probs.clone())
}

#[test]
fn evidence_is_the_mean_of_each_samples_valid_understanding_inputs() {
    let d = Device::flex();
    // sample 0: tokens (1, 2), (3, 4), (5, 6) with the last one padding -> (2, 3);
    // sample 1: nothing valid -> zero evidence
    let und = Tensor::<3>::from_data(
        TensorData::new(vec![1.0f32, 2.0, 3.0, 4.0, 5.0, 6.0, 7.0, 8.0, 9.0, 10.0, 11.0, 12.0], [2, 3, 2]),
        &d,
    );
    let valid = vec![vec![true, true, false], vec![false, false, false]];
    assert_eq!(values(task_evidence(&und, &valid)), vec![2.0, 3.0, 0.0, 0.0]);
}

#[test]
fn a_fresh_evidence_weight_routes_exactly_as_the_token_router() {
    let f = fixture();
    let d = Device::flex();
    let width = f.config.task_evidence_width().unwrap();
    let batch = f.batch(&f.frames(), &d);
    let token = f.model(&experts(0), &d);
    let task = f.model(&experts(width), &d);
    assert_eq!(layer0_action_query_routes(&token, &batch), layer0_action_query_routes(&task, &batch));
}

#[test]
fn a_task_reading_router_sees_the_instruction_where_the_token_router_cannot() {
    let f = fixture();
    let d = Device::flex();
    let width = f.config.task_evidence_width().unwrap();
    let frames = f.frames();
    let mut other = frames.clone();
    other[0].observation.instruction = "reach the blue marker".into();
    let (batch, swapped) = (f.batch(&frames, &d), f.batch(&other, &d));
    // Layer 0's action query reads the noisy chunk and the flow time: the paper's router
    // there cannot tell two instructions apart.
    let token = f.model(&experts(0), &d);
    assert_eq!(layer0_action_query_routes(&token, &batch), layer0_action_query_routes(&token, &swapped));
    let task = with_evidence_weights(f.model(&experts(width), &d), &d);
    let (before, after) =
        (layer0_action_query_routes(&task, &batch), layer0_action_query_routes(&task, &swapped));
    let per_sample = before.len() / frames.len();
    assert_ne!(before[..per_sample], after[..per_sample], "sample 0's routing must follow its instruction");
    assert_eq!(before[per_sample..], after[per_sample..], "other samples' routing must not change");
}

#[test]
fn the_cached_prefix_carries_the_evidence_to_the_action_steps() {
    let f = fixture();
    let d = Device::flex();
    let width = f.config.task_evidence_width().unwrap();
    let model = with_evidence_weights(f.model(&experts(width), &d), &d);
    let batch = f.batch(&f.frames(), &d);
    let [b, h, a] = batch.actions.dims();
    let x = sample_noise([b, h, a], &mut ChaCha8Rng::seed_from_u64(3), &d);
    let mut ctx = ForwardContext::eval();
    let prefix = model.encode_prefix(&batch.obs, &mut ctx);
    // a forward in between must not leave its evidence behind for the cached steps
    ctx.route_evidence = None;
    let cached = values(model.velocity_with_prefix(&prefix, x.clone(), &vec![0.3; b], &mut ctx));
    let joint = values(model.forward(&batch.obs, x, &vec![0.3; b], &mut ctx).velocity);
    assert_close(&cached, &joint.iter().map(|&v| v as f64).collect::<Vec<_>>(), 1e-4);
}

#[test]
fn evidence_of_the_wrong_width_or_on_a_model_without_it_is_refused() {
    let f = fixture();
    let width = f.config.task_evidence_width().unwrap();
    assert_eq!(f.config.check_adapter_kind(&experts(width)), Ok(()));
    assert_eq!(f.config.check_adapter_kind(&experts(0)), Ok(()));
    assert_eq!(
        f.config.check_adapter_kind(&experts(width + 1)),
        Err(AdapterKindError::RouterContext { given: width + 1, provided: width.to_string() })
    );
    let internvla = ModelConfig::preset("internvla-a1-3b").unwrap();
    assert_eq!(internvla.task_evidence_width(), None);
    let refused = internvla.check_adapter_kind(&experts(64)).unwrap_err();
    assert_eq!(
        refused.to_string(),
        "router_context: 64 is not the width of the task evidence this model provides (none)"
    );
    // old files carry no router_context: they read as the paper's router
    let old = r#"{"kind":"experts","rank":16,"alpha":32.0,"dropout":0.05,"experts":3,"top_k":2}"#;
    assert_eq!(serde_json::from_str::<AdapterKind>(old).unwrap().router_context(), 0);
    let text = serde_json::to_string(&experts(width)).unwrap();
    assert_eq!(serde_json::from_str::<AdapterKind>(&text).unwrap(), experts(width));
}
