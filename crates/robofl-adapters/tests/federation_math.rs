//! FARD, load balancing and PCEA against independently computed values:
//! `tests/reference/federation.py`, printed output in `tests/reference/federation.out`.

mod common;

use common::{assert_close, values};

use burn::tensor::{Device, Tensor, TensorData};
use robofl_adapters::fard::{self, TripletRoutes};
use robofl_adapters::load_balance::module_load_balance;
use robofl_adapters::pcea::{self, Evidence, PceaError};

const QU: [[f64; 4]; 3] = [[0.70, 0.10, 0.10, 0.10], [0.25, 0.25, 0.25, 0.25], [0.05, 0.05, 0.60, 0.30]];
const QG: [[f64; 4]; 3] = [[0.60, 0.20, 0.10, 0.10], [0.40, 0.30, 0.20, 0.10], [0.10, 0.10, 0.50, 0.30]];
const QA: [[f64; 4]; 3] = [[0.10, 0.20, 0.30, 0.40], [0.25, 0.25, 0.25, 0.25], [0.20, 0.10, 0.40, 0.30]];

fn tensor(rows: &[[f64; 4]; 3], d: &Device) -> Tensor<2> {
    let flat: Vec<f32> = rows.iter().flatten().map(|v| *v as f32).collect();
    Tensor::from_data(TensorData::new(flat, [3, 4]), d)
}

fn routes(valid: [bool; 3], d: &Device) -> TripletRoutes {
    TripletRoutes { und: tensor(&QU, d), gen: tensor(&QG, d), act: tensor(&QA, d), valid: valid.to_vec() }
}

/// Paper, Method §FARD: geometric-mean teacher, agreement a and reliability r.
#[test]
fn fard_teacher_and_reliability_match_reference() {
    let d = Device::flex();
    let (teacher, reliability) = fard::teacher_and_reliability(tensor(&QU, &d), tensor(&QG, &d));
    let want_teacher = [
        0.6549540834255833,
        0.14292269828657894,
        0.10106160914391893,
        0.10106160914391893,
        0.3254009068957251,
        0.2818054517861928,
        0.2300931878702196,
        0.16270045344786255,
        0.07148674438193464,
        0.07148674438193464,
        0.5537339409316389,
        0.30329257030449186,
    ];
    assert_close(&values(teacher.clone()), &want_teacher, 1e-6);
    assert_close(&values(reliability), &[0.2625272211503239, 0.02141053022157936, 0.22829248710165082], 1e-6);
    let js = fard::js_divergence(teacher, tensor(&QA, &d));
    assert_close(&values(js), &[0.18992578364363896, 0.007811240605456907, 0.02325205283951244], 1e-6);
}

/// Paper, Method §FARD: mean over modules with a non-empty valid set of the mean over
/// valid samples; zero when no module has a valid sample.
#[test]
fn fard_loss_averages_over_modules_with_valid_samples() {
    let d = Device::flex();
    let triplets = [routes([true, true, false], &d), routes([false; 3], &d), routes([true, false, true], &d)];
    assert_close(&values(fard::fard_loss(&triplets, &d)), &[0.0262992220463817], 1e-7);
    let none = [routes([false; 3], &d)];
    assert_eq!(values(fard::fard_loss(&none, &d)), vec![0.0]);
}

/// Paper, Method §FARD: gradients pass through q^A only; the teacher and the
/// reliability are detached.
#[test]
fn fard_gradient_flows_through_action_routing_only() {
    let d = Device::flex().autodiff();
    let und = tensor(&QU, &d).require_grad();
    let gen = tensor(&QG, &d).require_grad();
    let act = tensor(&QA, &d).require_grad();
    let triplet =
        TripletRoutes { und: und.clone(), gen: gen.clone(), act: act.clone(), valid: vec![true; 3] };
    let grads = fard::fard_loss(&[triplet], &d).backward();
    let zero_or_absent =
        |t: &Tensor<2>| t.grad(&grads).map(|g| values(g).iter().all(|v| *v == 0.0)).unwrap_or(true);
    assert!(zero_or_absent(&und), "no gradient reaches q^U through the teacher");
    assert!(zero_or_absent(&gen), "no gradient reaches q^G through the teacher");
    let g_act = values(act.grad(&grads).expect("q^A receives a gradient"));
    assert!(g_act.iter().any(|v| v.abs() > 1e-6), "{g_act:?}");
}

#[test]
fn fard_warmup_ramps_linearly_over_ten_rounds() {
    assert!((fard::lambda_fard(1, 0.01, 10) - 0.001).abs() < 1e-9);
    assert!((fard::lambda_fard(5, 0.01, 10) - 0.005).abs() < 1e-9);
    assert_eq!(fard::lambda_fard(10, 0.01, 10), 0.01);
    assert_eq!(fard::lambda_fard(40, 0.01, 10), 0.01);
}

/// MoSAIC objective, L_aux in the Switch form `E Σ_e f_e P_e` over valid tokens.
#[test]
fn load_balance_matches_reference() {
    let d = Device::flex();
    let p: Vec<f32> = [
        [0.4, 0.3, 0.2, 0.1],
        [0.1, 0.2, 0.3, 0.4],
        [0.25, 0.35, 0.15, 0.25],
        [0.7, 0.1, 0.1, 0.1],
        [0.2, 0.5, 0.22, 0.08],
        [0.3, 0.3, 0.2, 0.2],
    ]
    .iter()
    .flatten()
    .copied()
    .collect();
    let probs = Tensor::<3>::from_data(TensorData::new(p, [2, 3, 4]), &d);
    let valid = [true, true, false, true, true, true];
    assert_close(&values(module_load_balance(probs, &valid, 2)), &[1.0896000000000001], 1e-6);
    let balanced: Vec<f32> =
        [[1.0, 0.0, 0.0, 0.0], [0.0, 1.0, 0.0, 0.0], [0.0, 0.0, 1.0, 0.0], [0.0, 0.0, 0.0, 1.0]]
            .iter()
            .flatten()
            .copied()
            .collect();
    let one_hot = Tensor::<3>::from_data(TensorData::new(balanced, [1, 4, 4]), &d);
    assert_close(&values(module_load_balance(one_hot, &[true; 4], 1)), &[1.0], 1e-6);
}

/// Paper, Method §PCEA: evidence sums, agreement, global weights and Hellinger midpoint.
#[test]
fn pcea_weights_match_hellinger_midpoint() {
    let mut ev = Evidence::new(4);
    ev.add("layers.0.self_attn.q_proj", &QU[0], &QG[0], &QA[0]);
    ev.add("layers.0.self_attn.q_proj", &QU[1], &QG[1], &QA[1]);
    ev.add("layers.1.mlp.up_proj", &QU[2], &QG[2], &QA[2]);
    let s1 = &ev.triplets["layers.0.self_attn.q_proj"];
    assert_eq!(s1.samples, 2);
    let close = |got: &[f64], want: &[f64]| {
        for (g, w) in got.iter().zip(want) {
            assert!((g - w).abs() < 1e-12, "got {got:?}, want {want:?}");
        }
    };
    close(&s1.sums, &[0.7089008238353864, 0.42901450443995226, 0.3874719460030518, 0.3702728368926307]);
    let w = pcea::pcea_weights(&ev).unwrap();
    close(
        &[w.agreement["layers.0.self_attn.q_proj"], w.agreement["layers.1.mlp.up_proj"]],
        &[0.9478300555855106, 0.9863083315900073],
    );
    close(&w.global, &[0.23922899114970028, 0.15300571160519363, 0.35693711366576314, 0.25082818357934306]);
    close(
        w.for_triplet("layers.0.self_attn.q_proj"),
        &[0.3064276608713425, 0.19009254436227135, 0.2786424715776827, 0.22483732318870345],
    );
    close(
        w.for_triplet("layers.1.mlp.up_proj"),
        &[0.17043090833912317, 0.11656768334701277, 0.4325835314974281, 0.280417876816436],
    );
    // An eligible triplet without evidence uses w̄.
    close(w.for_triplet("layers.1.self_attn.k_proj"), &w.global);
}

#[test]
fn pcea_refuses_empty_evidence() {
    assert_eq!(pcea::pcea_weights(&Evidence::new(4)), Err(PceaError::EmptyEvidence));
}

#[test]
fn evidence_merges_like_one_accumulation() {
    let mut a = Evidence::new(4);
    a.add("m", &QU[0], &QG[0], &QA[0]);
    let mut b = Evidence::new(4);
    b.add("m", &QU[1], &QG[1], &QA[1]);
    a.merge(&b);
    let mut both = Evidence::new(4);
    both.add("m", &QU[0], &QG[0], &QA[0]);
    both.add("m", &QU[1], &QG[1], &QA[1]);
    assert_eq!(a, both);
}
