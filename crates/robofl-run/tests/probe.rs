//! The probes of `robofl probe` measure what they say: on a bank whose experts are all
//! the same (fresh, B = 0) no routing intervention can move the actions, while a new
//! instruction can; routing statistics add up.

use burn::tensor::Device;
use robofl_adapters::{AdapterKind, Gating, LoraConfig};
use robofl_data::frames::collect_demonstrations;
use robofl_data::suite::{TaskSuite, ACTION_DIM};
use robofl_model::batch::Batcher;
use robofl_model::{ModelConfig, WorldActionModel};
use robofl_run::probe::{
    coupling_probes, expert_fit, probe_frames, routing_profile, shade, usage_heatmap, Layout, Owner,
};

fn setup() -> (WorldActionModel, Batcher, Vec<Owner<robofl_data::TrainingFrame>>) {
    let config = ModelConfig::preset("tiny").unwrap();
    let kind = AdapterKind::Experts {
        lora: LoraConfig { rank: 4, alpha: 8.0, dropout: 0.0 },
        experts: 3,
        top_k: 2,
        gating: Gating::TopK,
    };
    let model = WorldActionModel::new(&config, &kind, 5, &Device::flex());
    let batcher = Batcher::new(&config, ACTION_DIM);
    let spec = config.frame_spec().unwrap();
    let suite = TaskSuite::builtin();
    let owners = [(0, "reach"), (5, "press")]
        .into_iter()
        .enumerate()
        .map(|(slot, (task, name))| {
            let demos = collect_demonstrations(&suite, &[task], 1, 11, 0.0);
            (name.to_string(), Some(slot), probe_frames(&spec, &demos, 10))
        })
        .collect();
    (model, batcher, owners)
}

#[test]
fn identical_experts_make_routing_interventions_inert_but_not_instructions() {
    let (model, batcher, owners) = setup();
    let probes = coupling_probes(&model, &batcher, &owners, ACTION_DIM, 3, 4, 0);
    let by = |name: &str| probes.iter().find(|p| p.probe == name).unwrap();
    for name in ["uniform-action-router", "scrambled-action-router"] {
        let p = by(name);
        assert!(p.action < 1e-6, "{name}: identical experts, yet actions moved by {}", p.action);
        assert!(p.route["layers.0.act"] > 0.0, "{name}: the action routers' weights did change");
        assert_eq!(p.route["layers.0.und"], 0.0, "{name}: only the action path is intervened on");
    }
    let swap = by("instruction-swap");
    assert!(swap.action > 1e-3, "another instruction moves the actions ({})", swap.action);
    assert!(swap.route["layers.0.und"] > 0.0, "and the understanding routers' weights");
    assert_eq!(swap.route["state_proj"], 0.0, "the state token does not read the instruction");

    // With identical experts every forced expert fits every owner as the routed mix does.
    let fit = expert_fit(&model, &batcher, &owners, 3, 4, 0);
    for (routed, forced) in fit.routed.iter().zip(&fit.forced) {
        for f in forced {
            assert!((f - routed).abs() < 1e-5, "forced {f} vs routed {routed}");
        }
    }
}

#[test]
fn routing_profile_rows_are_distributions() {
    let (model, batcher, owners) = setup();
    let profile = routing_profile(&model, &batcher, &owners, 4, 0);
    assert_eq!(profile.experts, 3);
    assert_eq!(profile.owners, ["reach", "press"]);
    for (group, rows) in &profile.groups {
        for r in rows {
            let (u, t): (f64, f64) = (r.usage.iter().sum(), r.top1.iter().sum());
            assert!((u - 1.0).abs() < 1e-5 && (t - 1.0).abs() < 1e-9, "{group}: {u} {t}");
            assert!((0.0..=1.0 + 1e-9).contains(&r.entropy) && r.tokens > 0, "{group}: {r:?}");
        }
    }
    let (top1, prob) = profile.owner_affinity("layers.1.act").unwrap();
    assert!((0.0..=1.0).contains(&top1) && (0.0..=1.0).contains(&prob));
    // Every cell shows its owner's usage of its expert; the labels are drawn in ink
    // beside the cells, not over them.
    let img = usage_heatmap(&profile);
    let layout = Layout::of(&profile);
    assert_eq!((img.width(), img.height()), (layout.width, layout.height));
    for (b, rows) in profile.groups.values().enumerate() {
        for (r, row) in rows.iter().enumerate() {
            for (c, u) in row.usage.iter().enumerate() {
                let (x, y) = layout.cell(b, r, c);
                assert_eq!(*img.get_pixel(x + 7, y + 7), shade(*u), "panel {b}, owner {r}, expert {c}");
            }
        }
    }
    let (grid_x, _) = layout.cell(0, 0, 0);
    let ink =
        |x0: u32, x1: u32| (x0..x1).any(|x| (0..img.height()).any(|y| img.get_pixel(x, y).0 == [0, 0, 0]));
    assert!(ink(0, grid_x), "the owners' names are drawn left of the grid");
    assert_ne!(shade(0.9), shade(0.1));
}
