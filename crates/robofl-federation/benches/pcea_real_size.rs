//! PCEA's global adapter conversion and personalized redistribution at the size of the
//! `internvla-a1-3b` preset: every adapted module (589), E = 8 experts of rank r = 16,
//! random factors, PCEA-shaped non-uniform weights. Times the global adapter, the whole
//! round (global + one personalized adapter per expert) and, on one module, the dense
//! route (`Σ_e w_e γ B_e A_e` formed, then its truncated SVD) for the ratio.
//!
//!     cargo bench -p robofl-federation --bench pcea_real_size
//!
//! `ROBOFL_PCEA_REPEATS` (default 3) runs; the median is printed. Not a test.

use std::time::Instant;

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use robofl_adapters::lowrank::{to_mat, weighted_rank_projection, LoraFactors};
use robofl_adapters::pcea::PceaWeights;
use robofl_adapters::tensor_store::HostTensor;
use robofl_adapters::{Part, TensorMap};
use robofl_federation::conversion::{convert_experts, global_adapter, ConversionWeights};
use robofl_model::ModelConfig;

const EXPERTS: usize = 8;
const RANK: usize = 16;
const GAMMA: f64 = 2.0;

fn random(rng: &mut ChaCha8Rng, shape: Vec<usize>, scale: f32) -> HostTensor {
    let n = shape.iter().product();
    HostTensor::new(shape, (0..n).map(|_| rng.gen_range(-scale..scale)).collect())
}

fn median(mut xs: Vec<f64>) -> f64 {
    xs.sort_by(f64::total_cmp);
    xs[xs.len() / 2]
}

fn main() {
    let config = ModelConfig::preset("internvla-a1-3b").unwrap();
    let modules = config.adapted_modules();
    let mut rng = ChaCha8Rng::seed_from_u64(0);
    let mut experts = TensorMap::new();
    for m in &modules {
        experts.insert(m.path.key(Part::ExpertsA), random(&mut rng, vec![EXPERTS, RANK, m.d_in], 0.02));
        experts.insert(m.path.key(Part::ExpertsB), random(&mut rng, vec![EXPERTS, m.d_out, RANK], 0.02));
    }
    let mut weights = PceaWeights {
        global: vec![1.0 / EXPERTS as f64; EXPERTS],
        triplets: Default::default(),
        agreement: Default::default(),
    };
    for m in &modules {
        if let Some((triplet, _)) = m.path.triplet() {
            weights.triplets.entry(triplet).or_insert_with(|| {
                let raw: Vec<f64> = (0..EXPERTS).map(|_| rng.gen_range(0.05..1.0)).collect();
                let total: f64 = raw.iter().sum();
                raw.iter().map(|w| w / total).collect()
            });
        }
    }
    let weights = ConversionWeights::Pcea(weights);
    let repeats: usize = std::env::var("ROBOFL_PCEA_REPEATS").ok().and_then(|v| v.parse().ok()).unwrap_or(3);
    println!(
        "{} adapted modules, E = {EXPERTS}, r = {RANK}, {} threads",
        modules.len(),
        rayon::current_num_threads()
    );

    let mut global_s = Vec::new();
    let mut round_s = Vec::new();
    for _ in 0..repeats {
        let start = Instant::now();
        let global = global_adapter(&experts, GAMMA, RANK, &weights).unwrap();
        global_s.push(start.elapsed().as_secs_f64());
        assert_eq!(global.len(), 2 * modules.len());
        let start = Instant::now();
        let (_, personalized) = convert_experts(&experts, GAMMA, RANK, &weights).unwrap();
        round_s.push(start.elapsed().as_secs_f64());
        assert_eq!(personalized.len(), EXPERTS);
    }
    let global = median(global_s);
    let round = median(round_s);
    println!("global adapter (all modules)            {global:>8.2} s");
    println!("round: global + {EXPERTS} personalized          {round:>8.2} s");

    // The dense route on the widest module: ΔW = Σ_e w_e γ B_e A_e, then its thin SVD.
    let widest = modules.iter().max_by_key(|m| m.d_in * m.d_out).unwrap();
    let take = |part: Part, e: usize| {
        let t = &experts[&widest.path.key(part)];
        let n: usize = t.shape[1..].iter().product();
        HostTensor::new(t.shape[1..].to_vec(), t.data[e * n..(e + 1) * n].to_vec())
    };
    let factors: Vec<LoraFactors> = (0..EXPERTS)
        .map(|e| LoraFactors { a: take(Part::ExpertsA, e), b: take(Part::ExpertsB, e) })
        .collect();
    let start = Instant::now();
    let mut dense = faer::Mat::<f64>::zeros(widest.d_out, widest.d_in);
    for f in &factors {
        dense += (&to_mat(&f.b) * &to_mat(&f.a)) * (GAMMA / EXPERTS as f64);
    }
    let svd = dense.thin_svd().unwrap();
    let _ = svd.S().column_vector()[0];
    let dense_one = start.elapsed().as_secs_f64();
    let terms: Vec<(f64, &LoraFactors)> = factors.iter().map(|f| (1.0 / EXPERTS as f64, f)).collect();
    let start = Instant::now();
    let _ = weighted_rank_projection(&terms, GAMMA, RANK).unwrap();
    let factored_one = start.elapsed().as_secs_f64();
    println!(
        "module {} ({} x {}): dense route {dense_one:.2} s, factored {:.1} ms, {:.0}x",
        widest.path,
        widest.d_out,
        widest.d_in,
        1e3 * factored_one,
        dense_one / factored_one
    );
}
