//! `robofl probe`: what a run's server MoE routers do.

use std::fmt::Write as _;
use std::path::PathBuf;

use anyhow::{bail, Context, Result};
use robofl_adapters::init::derive_seed;
use robofl_adapters::pcea::pcea_weights;
use robofl_adapters::{ModulePath, PathKind};
use robofl_data::atomic_file::write_atomically;
use robofl_federation::method::Method;
use robofl_model::data_parallel::untracked;
use robofl_run::probe::{
    coupling_figure, coupling_probes, expert_fit, fard_reliability, moe_model, pcea_figure, rounds_figure,
    router_stakes, routing_profile, usage_heatmap, Coupling, ExpertFit, OwnerAffinity, OwnerRouting,
    ProbedRun, RoundEvidence, RouterStakes, RoutingProfile, ServerObjective, StakeWeightedOwnerShare,
    PHASE_BINS, TIME_BINS,
};

/// Probe a run directory's server MoE routing: expert usage by task owner per layer and
/// path, forced-expert losses, the coupling probes, FARD reliability and PCEA weights over
/// the rounds.
#[derive(clap::Args)]
pub struct ProbeArgs {
    /// Run directory of `robofl simulate` or `robofl server`.
    run_dir: PathBuf,
    /// MoSAIC methods to probe (comma-separated); default: every MoSAIC method of the run.
    #[arg(long)]
    methods: Option<String>,
    /// Probe episodes per task (built-in suite).
    #[arg(long, default_value_t = 4, value_parser = super::flags::episodes)]
    episodes: usize,
    /// Every n-th frame of each probe episode.
    #[arg(long, default_value_t = 4, value_parser = super::flags::at_least_one)]
    stride: usize,
    /// Also write the report here: `probe.md`, `probe.json` and its figures (`coupling.png`;
    /// per method `routing_<method>.png`, `rounds_<method>.png` and, with PCEA,
    /// `pcea_<method>.png`).
    #[arg(long)]
    out: Option<PathBuf>,
}

const BATCH: usize = 32;

pub fn probe(args: ProbeArgs) -> Result<()> {
    let run = ProbedRun::open(&args.run_dir)?;
    let methods: Vec<Method> = match &args.methods {
        Some(m) => super::flags::methods(m)?,
        None => run.config.methods.iter().copied().filter(|m| m.is_mosaic()).collect(),
    };
    if let Some(m) = methods.iter().find(|m| !m.is_mosaic()) {
        bail!("--methods: {m} has no server routers to probe (only the MoSAIC methods route on the server)");
    }
    if methods.is_empty() {
        bail!("{}: the run has no MoSAIC method to probe", args.run_dir.display());
    }
    let (owners, tags) = run.owner_frames(args.episodes, args.stride)?;
    let batcher = run.batcher();
    let seed = |what: &str| derive_seed(run.config.seed, what);
    let mut report = String::new();
    let mut json = serde_json::Map::new();
    let mut images: Vec<(String, String, image::RgbImage)> = Vec::new();
    let mut couplings = Vec::new();
    for method in methods.iter().map(|m| m.name()) {
        let Some(last) = run.last_moe_round(method) else {
            bail!("{}: method '{method}' saved no server MoE checkpoint", args.run_dir.display());
        };
        let moe = run.moe(method, last)?;
        // Untracked: a probe never differentiates, so its forwards record no autodiff graph,
        // and two threads can run them at once without sharing one.
        let model = untracked(moe_model(&run.base, &moe)?);
        let profile = routing_profile(&model, &batcher, &owners, &tags, BATCH, seed("probe/routing"));
        let experts = profile.experts;
        let routers = action_path_routers(&profile);
        // Every core: the router stakes (one forced forward per router and expert, spread
        // router by router) beside everything else. Each part draws from its own seed, so
        // the numbers do not depend on how they are scheduled.
        let (stakes, rest) = rayon::join(
            || router_stakes(&model, &batcher, &owners, &routers, experts, BATCH, seed("probe/stakes")),
            || -> Result<_> {
                let fit = expert_fit(&model, &batcher, &owners, experts, BATCH, seed("probe/fit"));
                let coupling = coupling_probes(
                    &model,
                    &batcher,
                    &owners,
                    batcher.real_action_dims,
                    experts,
                    BATCH,
                    seed("probe/coupling"),
                );
                let mut rounds = Vec::new();
                for round in 1..=last {
                    let moe = run.moe(method, round)?;
                    let model = untracked(moe_model(&run.base, &moe)?);
                    let top_k = run.config.routing.top_k.min(experts.max(1));
                    let reliability =
                        fard_reliability(&model, &batcher, &owners, top_k, BATCH, seed("probe/fard"));
                    let pcea = match &moe.evidence {
                        Some(ev) => Some(
                            pcea_weights(ev)
                                .with_context(|| format!("{method} round {round}: PCEA evidence"))?,
                        ),
                        None => None,
                    };
                    rounds.push(RoundEvidence { round, fard_reliability: reliability, pcea });
                }
                Ok((fit, coupling, rounds))
            },
        );
        let (fit, coupling, rounds) = rest?;
        let _ = write!(report, "{}", routing_markdown(method, last, &profile, &stakes));
        let objective = fit.server_objective(&run.server_episodes());
        let _ = write!(report, "{}", fit_markdown(&fit));
        let _ = write!(report, "{}", objective_markdown(objective.as_ref()));
        let _ = write!(report, "{}", coupling_markdown(&coupling));
        let _ = write!(report, "{}", rounds_markdown(&rounds));
        images.push((
            format!("routing_{method}.png"),
            "expert usage (mean dense router probability), one panel per layer and path, a row per owner, a \
             column per expert slot"
                .into(),
            usage_heatmap(&profile),
        ));
        images.push((
            format!("rounds_{method}.png"),
            "FARD's teacher reliability over the rounds (mean over module triplets; bar: min to max) and \
             PCEA's global weights w̄ per expert slot (dashed: 1/E)"
                .into(),
            rounds_figure(&rounds),
        ));
        if let Some(RoundEvidence { round, pcea: Some(weights), .. }) = rounds.last() {
            images.push((
                format!("pcea_{method}.png"),
                format!(
                    "PCEA's per-module weights w̃_m in round {round}, a row per module triplet (with its \
                     agreement ā_m), a column per expert slot"
                ),
                pcea_figure(*round, weights),
            ));
        }
        json.insert(
            method.to_string(),
            serde_json::json!({
                "round": last,
                "routing": profile,
                "router_stakes": stakes,
                "stake_weighted_owner_share": stakes.weighted_owner_share(&profile),
                "margin_weighted_owner_share": stakes.margin_weighted_owner_share(&profile),
                "expert_fit": fit,
                "server_objective": objective,
                "coupling": coupling,
                "rounds": rounds,
            }),
        );
        couplings.push((method.to_string(), coupling));
    }
    images.insert(
        0,
        (
            "coupling.png".into(),
            "route displacement against action displacement of the coupling probes, one panel per layer \
             and path, a letter per probe in its method's colour (capital: over every frame; small and \
             paler: each owner's frames)"
                .into(),
            coupling_figure(&couplings),
        ),
    );
    print!("{report}");
    if let Some(out) = &args.out {
        std::fs::create_dir_all(out).with_context(|| format!("creating {}", out.display()))?;
        let write = |name: &str, bytes: &[u8]| {
            let file = out.join(name);
            write_atomically(&file, bytes).with_context(|| format!("writing {}", file.display()))
        };
        let mut md = report.clone();
        for (name, caption, _) in &images {
            let _ = write!(md, "\n![{name}]({name})\n\n`{name}`: {caption}.\n");
        }
        write("probe.md", md.as_bytes())?;
        write("probe.json", serde_json::to_string_pretty(&json)?.as_bytes())?;
        for (name, _, img) in &images {
            let mut png = Vec::new();
            img.write_to(&mut std::io::Cursor::new(&mut png), image::ImageFormat::Png)
                .with_context(|| format!("encoding {name}"))?;
            write(name, &png)?;
        }
        println!("report: {}", out.join("probe.md").display());
    }
    Ok(())
}

/// The routers of the action path (its layers' projections and the state projection).
fn action_path_routers(p: &RoutingProfile) -> Vec<ModulePath> {
    p.modules
        .keys()
        .filter_map(|m| m.parse::<ModulePath>().ok())
        .filter(|m| m.path() == PathKind::Act)
        .collect()
}

fn routing_markdown(method: &str, round: usize, p: &RoutingProfile, stakes: &RouterStakes) -> String {
    let mut out = String::new();
    let _ = writeln!(out, "\n## {method}, round {round}: routing by owner\n");
    let _ = writeln!(
        out,
        "Over every owner's tokens: mean normalized entropy (1: uniform). Over the clients' families: \
         the share of a family's tokens whose most probable expert is its owner's slot (owner top-1; \
         1/E when routing ignores the owner), the owner slot's mean probability, and how many \
         families send more than half of their tokens to their owner first (owner majority).\n"
    );
    let _ = writeln!(out, "| group | entropy | owner top-1 | owner prob | owner majority |");
    let _ = writeln!(out, "|---|---|---|---|---|");
    let affinity_cells = |a: Option<OwnerAffinity>| match a {
        Some(a) => format!("{:.3} | {:.3} | {}/{}", a.top1, a.prob, a.majority, a.families),
        None => "— | — | —".to_string(),
    };
    let mean_entropy =
        |rows: &[OwnerRouting]| rows.iter().map(|r| r.entropy).sum::<f64>() / rows.len().max(1) as f64;
    for (group, rows) in &p.groups {
        let _ = writeln!(
            out,
            "| {group} | {:.3} | {} |",
            mean_entropy(rows),
            affinity_cells(p.owner_affinity(group))
        );
    }
    let _ = writeln!(
        out,
        "\nThe action path's routers one by one (same columns), and what each router's choice is \
         worth (owner advantage: a family's action loss with this router alone sending every token \
         to another expert, mean over them, minus with it alone on the owner's expert; owner \
         margin: the same against the family's best other expert alone; both means over the \
         families):\n"
    );
    let _ = writeln!(
        out,
        "| router | entropy | owner top-1 | owner prob | owner majority | owner advantage | owner margin |"
    );
    let _ = writeln!(out, "|---|---|---|---|---|---|---|");
    let four = |v: Option<f64>| v.map_or("—".to_string(), |v| format!("{v:.4}"));
    for module in action_path_routers(p).iter().map(ModulePath::to_string) {
        let Some(rows) = p.modules.get(&module) else { continue };
        let cells = affinity_cells(p.module_owner_affinity(&module));
        let (advantage, margin) = (four(stakes.mean_advantage(&module)), four(stakes.mean_margin(&module)));
        let _ = writeln!(out, "| {module} | {:.3} | {cells} | {advantage} | {margin} |", mean_entropy(rows));
    }
    let shown = |v: Option<f64>| v.map_or("—".to_string(), |v| format!("{v:.3}"));
    let weighted_line = |share: StakeWeightedOwnerShare| {
        let by_family: Vec<String> = stakes
            .families
            .iter()
            .zip(&share.by_family)
            .map(|(name, v)| format!("{name} {}", shown(*v)))
            .collect();
        let majorities = share.by_family.iter().filter(|v| v.is_some_and(|v| v > 0.5)).count();
        format!(
            "{} overall; {}; a weighted majority for {majorities}/{} families",
            shown(share.overall),
            by_family.join(", "),
            stakes.families.len()
        )
    };
    let _ = writeln!(
        out,
        "\nOwner top-1 of the action path weighted by the owner advantage (routers and families \
         where it is positive): {}.",
        weighted_line(stakes.weighted_owner_share(p))
    );
    let _ = writeln!(
        out,
        "\nWeighted instead by the owner margin (where it is positive, the owner is the family's \
         best single expert at that router): {}.",
        weighted_line(stakes.margin_weighted_owner_share(p))
    );
    let gains: Vec<String> = stakes
        .families
        .iter()
        .zip(stakes.largest_owner_gain())
        .map(|(name, gain)| match gain {
            Some((router, g)) => format!("{name} {g:.4} at {router}"),
            None => format!("{name} none"),
        })
        .collect();
    let _ = writeln!(
        out,
        "\nWhat the routers leave on the table (owner gain: a family's routed action loss minus its \
         loss with one router alone sending it to its owner's expert; the largest per family, \
         none where no router gains): {}.",
        gains.join(", ")
    );
    let _ = writeln!(
        out,
        "\nWhat the top-1 choice depends on, over the clients' families' tokens: the share of its \
         entropy each factor explains, I(X; top-1) / H(top-1) (0: ignored, 1: decisive). Family, \
         task, episode phase ({PHASE_BINS} equal parts), flow time ({TIME_BINS} equal bins) and token \
         position (the chunk step on A, the patch or word on U, the latent on G) within each \
         module's router (mean over the layer and path's routers by tokens; top-1 entropy is one \
         router's, over ln E); module: which router, of the layer and path's pooled choice. Kept \
         under noise redraw: the share of tokens whose top-1 stays when the flow noise is drawn \
         again for the same frames and flow times (chance: if the choice were drawn afresh from \
         its marginal).\n"
    );
    let _ = writeln!(
        out,
        "| group | top-1 entropy | module | family | task | episode phase | flow time | token position | \
         kept under noise redraw (chance) |"
    );
    let _ = writeln!(out, "|---|---|---|---|---|---|---|---|---|");
    for (group, d) in &p.dependence {
        let position = d.by_position.map_or("—".to_string(), |u| format!("{u:.3}"));
        let redraw = match (d.kept_under_noise_redraw, d.chance_agreement) {
            (Some(kept), Some(chance)) => format!("{kept:.3} ({chance:.3})"),
            _ => "—".to_string(),
        };
        let _ = writeln!(
            out,
            "| {group} | {:.3} | {:.3} | {:.3} | {:.3} | {:.3} | {:.3} | {position} | {redraw} |",
            d.choice_entropy, d.by_module, d.by_family, d.by_task, d.by_phase, d.by_flow_time
        );
    }
    for (group, rows) in &p.groups {
        let _ = writeln!(out, "\n{group} (mean dense probability per expert slot):\n");
        let header: String = (0..p.experts).map(|e| format!(" e{e} |")).collect();
        let _ = writeln!(out, "| owner |{header} entropy |");
        let _ = writeln!(out, "|---|{}---|", "---|".repeat(p.experts));
        for ((name, slot), r) in p.owners.iter().zip(&p.slots).zip(rows) {
            let cells: String = r.usage.iter().map(|u| format!(" {u:.3} |")).collect();
            let label = match slot {
                Some(s) => format!("{name} (e{s})"),
                None => name.clone(),
            };
            let _ = writeln!(out, "| {label} |{cells} {:.3} |", r.entropy);
        }
    }
    out
}

fn fit_markdown(f: &ExpertFit) -> String {
    let mut out = String::new();
    let e = f.forced.first().map(Vec::len).unwrap_or(0);
    let _ =
        writeln!(out, "\nAction loss with every bank forced to one expert (routed: the routers' choice):\n");
    let _ = writeln!(out, "| owner | routed |{}", (0..e).map(|j| format!(" e{j} |")).collect::<String>());
    let _ = writeln!(out, "|---|---|{}", "---|".repeat(e));
    for ((name, routed), row) in f.owners.iter().zip(&f.routed).zip(&f.forced) {
        let cells: String = row.iter().map(|v| format!(" {v:.4} |")).collect();
        let _ = writeln!(out, "| {name} | {routed:.4} |{cells}");
    }
    out
}

fn objective_markdown(objective: Option<&ServerObjective>) -> String {
    let Some(o) = objective else { return String::new() };
    format!(
        "\nThe server's objective on these frames (action loss, each owner weighted by its share of the \
         server's training episodes): routed {:.4}; every client family on its owner's expert and each \
         server task on its best expert {:.4}; every owner on its best single expert {:.4}.\n",
        o.routed, o.owner_routing, o.best_single_expert
    )
}

fn coupling_markdown(probes: &[Coupling]) -> String {
    let mut out = String::new();
    let Some(first) = probes.first() else { return out };
    let _ = writeln!(
        out,
        "\nRoute-to-action coupling: route displacement (mean TV distance of the mixing weights) per \
         layer and path, and action displacement (RMS chunk difference, same noise):\n"
    );
    let groups: Vec<&String> = first.route.keys().collect();
    let header: String = groups.iter().map(|g| format!(" {g} |")).collect();
    let _ = writeln!(out, "| probe | action |{header}");
    let _ = writeln!(out, "|---|---|{}", "---|".repeat(groups.len()));
    for p in probes {
        let cells: String =
            groups.iter().map(|g| format!(" {:.3} |", p.route.get(*g).copied().unwrap_or(0.0))).collect();
        let _ = writeln!(out, "| {} | {:.4} |{cells}", p.probe, p.action);
    }
    let _ = writeln!(
        out,
        "\nPooled route-to-action coupling: Pearson's r, over every probe frame, of the frame's route \
         displacement with its action displacement (—: the route does not move under the probe):\n"
    );
    let _ = writeln!(out, "| probe |{header}");
    let _ = writeln!(out, "|---|{}", "---|".repeat(groups.len()));
    for p in probes {
        let cells: String = groups
            .iter()
            .map(|g| match p.pooled_correlation.get(*g).copied().flatten() {
                Some(r) => format!(" {r:.3} |"),
                None => " — |".to_string(),
            })
            .collect();
        let _ = writeln!(out, "| {} |{cells}", p.probe);
    }
    let _ = writeln!(out, "\nThe same displacements per owner (the points of the coupling scatter):\n");
    let _ = writeln!(out, "| probe | owner | action |{header}");
    let _ = writeln!(out, "|---|---|---|{}", "---|".repeat(groups.len()));
    for p in probes {
        for o in &p.by_owner {
            let cells: String =
                groups.iter().map(|g| format!(" {:.3} |", o.route.get(*g).copied().unwrap_or(0.0))).collect();
            let _ = writeln!(out, "| {} | {} | {:.4} |{cells}", p.probe, o.owner, o.action);
        }
    }
    out
}

fn rounds_markdown(rounds: &[RoundEvidence]) -> String {
    let mut out = String::new();
    let _ = writeln!(
        out,
        "\nFARD's teacher reliability on the probe frames (mean over valid samples; mean, min, max over \
         module triplets) and PCEA's global weights w̄, per round:\n"
    );
    let _ = writeln!(out, "| round | reliability mean | min | max | PCEA w̄ |");
    let _ = writeln!(out, "|---|---|---|---|---|");
    for RoundEvidence { round, fard_reliability, pcea } in rounds {
        let v: Vec<f64> = fard_reliability.values().copied().collect();
        let mean = v.iter().sum::<f64>() / v.len().max(1) as f64;
        let min = v.iter().copied().fold(f64::INFINITY, f64::min);
        let max = v.iter().copied().fold(f64::NEG_INFINITY, f64::max);
        let w = match pcea {
            Some(p) => p.global.iter().map(|x| format!("{x:.3}")).collect::<Vec<_>>().join(" "),
            None => "— (no evidence: PCEA off)".into(),
        };
        let _ = writeln!(out, "| {round} | {mean:.4} | {min:.4} | {max:.4} | {w} |");
    }
    if let Some(RoundEvidence { round, pcea: Some(p), .. }) = rounds.last() {
        let _ = writeln!(out, "\nPCEA's per-module weights w̃_m, round {round}:\n");
        let e = p.global.len();
        let _ = writeln!(
            out,
            "| module | agreement ā |{}",
            (0..e).map(|j| format!(" e{j} |")).collect::<String>()
        );
        let _ = writeln!(out, "|---|---|{}", "---|".repeat(e));
        for (name, w) in &p.triplets {
            let cells: String = w.iter().map(|x| format!(" {x:.3} |")).collect();
            let _ = writeln!(out, "| {name} | {:.4} |{cells}", p.agreement.get(name).copied().unwrap_or(0.0));
        }
    }
    out
}
