//! The probes of `robofl probe` measure what they say: on a bank whose experts are all
//! the same (fresh, B = 0) no routing intervention can move the actions, while a new
//! instruction can; routing statistics add up.

use burn::tensor::Device;
use robofl_adapters::{AdapterKind, Gating, LoraConfig, ModulePath};
use robofl_data::frames::collect_demonstrations;
use robofl_data::suite::{TaskSuite, ACTION_DIM};
use robofl_model::batch::Batcher;
use robofl_model::{ModelConfig, WorldActionModel};
use robofl_run::probe::{
    coupling_probes, expert_fit, probe_frame_tags, probe_frames, router_stakes, routing_profile, shade,
    usage_heatmap, FrameTag, Layout, Owner, PHASE_BINS,
};

type Probed = (WorldActionModel, Batcher, Vec<Owner<robofl_data::TrainingFrame>>, Vec<Vec<FrameTag>>);

fn setup() -> Probed {
    let config = ModelConfig::preset("tiny").unwrap();
    let kind = AdapterKind::Experts {
        lora: LoraConfig { rank: 4, alpha: 8.0, dropout: 0.0 },
        experts: 3,
        top_k: 2,
        gating: Gating::TopK,
        router_context: 0,
    };
    let model = WorldActionModel::new(&config, &kind, 5, &Device::flex());
    let batcher = Batcher::new(&config, ACTION_DIM);
    let spec = config.frame_spec().unwrap();
    let suite = TaskSuite::builtin();
    let (owners, tags) = [(0, "reach"), (5, "press")]
        .into_iter()
        .enumerate()
        .map(|(slot, (task, name))| {
            let demos = collect_demonstrations(&suite, &[task], 1, 11, 0.0);
            ((name.to_string(), Some(slot), probe_frames(&spec, &demos, 10)), probe_frame_tags(&demos, 10))
        })
        .unzip();
    (model, batcher, owners, tags)
}

#[test]
fn identical_experts_make_routing_interventions_inert_but_not_instructions() {
    let (model, batcher, owners, _) = setup();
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
    // ... and no router's choice is worth anything to either family.
    let routers: Vec<ModulePath> =
        ["layers.0.act.mlp.up_proj", "layers.1.act.self_attn.o_proj", "state_proj"]
            .iter()
            .map(|m| m.parse().unwrap())
            .collect();
    let stakes = router_stakes(&model, &batcher, &owners, &routers, 3, 4, 0);
    assert_eq!(stakes.families, ["reach", "press"]);
    assert_eq!(
        (stakes.owner_index.as_slice(), stakes.slots.as_slice()),
        ([0, 1].as_slice(), [0, 1].as_slice())
    );
    assert_eq!(stakes.owner_advantage.len(), 3);
    for (router, row) in &stakes.owner_advantage {
        assert_eq!(row.len(), 2, "{router}");
        assert!(row.iter().all(|a| a.abs() < 1e-5), "{router}: {row:?}");
    }
}

#[test]
fn frame_tags_follow_the_frames_they_describe() {
    let (_, _, owners, tags) = setup();
    for ((name, _, frames), tags) in owners.iter().zip(&tags) {
        assert_eq!(frames.len(), tags.len(), "{name}: one tag per frame");
    }
    assert_eq!((tags[0][0].task, tags[1][0].task), (0, 5), "each frame carries its demonstration's task");
    // Every step of one episode: the phase rises through all its bins.
    let demos = collect_demonstrations(&TaskSuite::builtin(), &[5], 1, 11, 0.0);
    let tags = probe_frame_tags(&demos, 1);
    assert_eq!(tags.len(), demos[0].len());
    assert!(tags.len() >= PHASE_BINS, "the episode is long enough to fill every bin");
    assert!(tags.windows(2).all(|w| w[0].phase_bin <= w[1].phase_bin), "phase never falls");
    assert_eq!((tags[0].phase_bin, tags.last().unwrap().phase_bin), (0, PHASE_BINS - 1));
}

#[test]
fn routing_profile_rows_are_distributions() {
    let (model, batcher, owners, tags) = setup();
    let profile = routing_profile(&model, &batcher, &owners, &tags, 4, 0);
    assert_eq!(profile.experts, 3);
    assert_eq!(profile.owners, ["reach", "press"]);
    for (group, rows) in &profile.groups {
        for r in rows {
            let (u, t): (f64, f64) = (r.usage.iter().sum(), r.top1.iter().sum());
            assert!((u - 1.0).abs() < 1e-5 && (t - 1.0).abs() < 1e-9, "{group}: {u} {t}");
            assert!((0.0..=1.0 + 1e-9).contains(&r.entropy) && r.tokens > 0, "{group}: {r:?}");
        }
    }
    let affinity = profile.owner_affinity("layers.1.act").unwrap();
    assert!((0.0..=1.0).contains(&affinity.top1) && (0.0..=1.0).contains(&affinity.prob));
    assert_eq!(affinity.families, 2);
    // Per router: the routers of a layer and path add up to it, token for token and
    // first choice for first choice.
    for (group, rows) in &profile.groups {
        let routers: Vec<_> = profile
            .modules
            .iter()
            .filter(|(m, _)| m.parse::<ModulePath>().map(|p| p.routing_group()).as_ref() == Ok(group))
            .collect();
        assert!(!routers.is_empty(), "{group} has no routers");
        for (owner, row) in rows.iter().enumerate() {
            let tokens: usize = routers.iter().map(|(_, r)| r[owner].tokens).sum();
            assert_eq!(tokens, row.tokens, "{group}, owner {owner}");
            for e in 0..profile.experts {
                let firsts: f64 =
                    routers.iter().map(|(_, r)| r[owner].top1[e] * r[owner].tokens as f64).sum();
                assert!((firsts - row.top1[e] * row.tokens as f64).abs() < 1e-6, "{group}, owner {owner}");
            }
        }
    }
    assert!(profile.module_owner_affinity("layers.1.act.mlp.down_proj").is_some());
    // What the choice depends on: one entry per layer and path, shares of entropy in
    // [0, 1], the task at least as telling as the family it names, and a position for
    // every path's tokens but the state projection's single one.
    assert_eq!(profile.dependence.keys().collect::<Vec<_>>(), profile.groups.keys().collect::<Vec<_>>());
    for (group, d) in &profile.dependence {
        let shares = [d.choice_entropy, d.by_module, d.by_family, d.by_task, d.by_phase, d.by_flow_time];
        assert!(shares.iter().all(|u| (0.0..=1.0 + 1e-9).contains(u)), "{group}: {d:?}");
        assert!(d.by_task + 1e-9 >= d.by_family, "{group}: {d:?}");
        assert_eq!(d.by_position.is_none(), group == "state_proj", "{group}: {d:?}");
    }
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
