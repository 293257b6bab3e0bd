//! `robofl simulate` killed in the middle of a federation and started again with the
//! same command continues after its last finished round and ends where an uninterrupted
//! run ends.

use std::io::{BufRead, BufReader};
use std::path::Path;
use std::process::Stdio;
use std::time::{Duration, Instant};

use robofl_adapters::tensor_store;

mod common;
use common::{robofl, tiny_federation};

fn simulate(config: &Path, out: &Path) -> String {
    let o = robofl().arg("simulate").arg("--config").arg(config).arg("--out").arg(out).output().unwrap();
    let stderr = String::from_utf8_lossy(&o.stderr).to_string();
    assert!(o.status.success(), "simulate failed: {stderr}");
    stderr
}

#[test]
fn killed_simulation_resumes_after_its_last_finished_round() {
    let dir = tempfile::tempdir().unwrap();
    let config = dir.path().join("sim.toml");
    let text = tiny_federation(3, &["fedavg", "mosaic-fard-pcea"], 3, "");
    std::fs::write(&config, &text).unwrap();
    let whole = dir.path().join("whole");
    simulate(&config, &whole);

    // Kill the second run as soon as MoSAIC reports its first round.
    let killed = dir.path().join("killed");
    let mut child = robofl()
        .arg("simulate")
        .arg("--config")
        .arg(&config)
        .arg("--out")
        .arg(&killed)
        .stderr(Stdio::piped())
        .stdout(Stdio::null())
        .spawn()
        .unwrap();
    let started = Instant::now();
    let mut lines = BufReader::new(child.stderr.take().unwrap()).lines();
    loop {
        let line = lines.next().expect("simulate ended before MoSAIC's first round").unwrap();
        if line.contains("mosaic-fard-pcea round 1:") {
            break;
        }
        assert!(started.elapsed() < Duration::from_secs(600), "no MoSAIC round within 10 minutes");
    }
    child.kill().unwrap();
    child.wait().unwrap();
    let method = killed.join("mosaic-fard-pcea");
    assert!(method.join("state/latest.json").exists(), "round 1's state was committed");
    assert!(!method.join("result.json").exists(), "the run was interrupted before it finished");

    let resumed = simulate(&config, &killed);
    assert!(resumed.contains("fedavg: finished earlier"), "{resumed}");
    assert!(resumed.contains("mosaic-fard-pcea: resuming after round"), "{resumed}");
    assert!(!resumed.contains("base: pretraining"), "the base checkpoint is reused: {resumed}");

    for file in ["server.safetensors", "client_0.safetensors", "client_3.safetensors"] {
        let a = tensor_store::load(&whole.join("mosaic-fard-pcea/deployment").join(file)).unwrap().0;
        let b = tensor_store::load(&method.join("deployment").join(file)).unwrap().0;
        assert_eq!(a, b, "{file}: the resumed run deploys different weights");
    }
    let rounds = std::fs::read_to_string(method.join("rounds.jsonl")).unwrap();
    assert_eq!(rounds.lines().count(), 3, "one log line per round, none repeated");
    let result = |root: &Path| -> serde_json::Value {
        serde_json::from_str(&std::fs::read_to_string(root.join("mosaic-fard-pcea/result.json")).unwrap())
            .unwrap()
    };
    assert_eq!(result(&whole)["per_task"], result(&killed)["per_task"]);
    let table = std::fs::read_to_string(killed.join("results.txt")).unwrap();
    assert!(table.contains("mosaic-fard-pcea") && table.contains("MiB/round"), "{table}");

    // A different config is refused, naming the run's saved config.
    let changed = dir.path().join("changed.toml");
    std::fs::write(&changed, text.replace("rounds = 3", "rounds = 4")).unwrap();
    let o =
        robofl().arg("simulate").arg("--config").arg(&changed).arg("--out").arg(&killed).output().unwrap();
    let stderr = String::from_utf8_lossy(&o.stderr);
    assert!(!o.status.success());
    assert!(stderr.contains("config.json") && stderr.contains("different config"), "{stderr}");

    // The finished run's server routers can be probed; a method without them is refused.
    let probe = |extra: &[&str]| robofl().arg("probe").arg(&whole).args(extra).output().unwrap();
    let report_dir = dir.path().join("probe");
    let o = probe(&["--episodes", "1", "--stride", "8", "--out", &report_dir.display().to_string()]);
    let report = String::from_utf8_lossy(&o.stdout);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    assert!(report.contains("mosaic-fard-pcea, round 3: routing by owner"), "{report}");
    for row in [
        "| layers.1.act |",
        "| client 0 ",
        "| server: ",
        "Action loss with every bank forced",
        "| instruction-swap |",
        "| uniform-action-router |",
        "| scrambled-action-router |",
        "| 3 |",
        "PCEA's per-module weights",
        "| owner advantage |",
        "weighted by the owner advantage",
        "| owner margin |",
        "Weighted instead by the owner margin",
        "What the routers leave on the table",
        "Pooled route-to-action coupling",
        "The same displacements per owner",
    ] {
        assert!(report.contains(row), "no '{row}' in {report}");
    }
    let json: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(report_dir.join("probe.json")).unwrap()).unwrap();
    assert_eq!(json["mosaic-fard-pcea"]["rounds"].as_array().unwrap().len(), 3, "one entry per round");
    // The coupling probes are measured for every owner, and the action routers'
    // interventions move the action path's routes, so their pooled coupling is defined there.
    let owners = json["mosaic-fard-pcea"]["routing"]["owners"].as_array().unwrap().len();
    for probe in json["mosaic-fard-pcea"]["coupling"].as_array().unwrap() {
        assert_eq!(probe["by_owner"].as_array().unwrap().len(), owners, "{probe}");
        let r = &probe["pooled_correlation"]["layers.1.act"];
        assert!(r.as_f64().is_some_and(|r| (-1.0..=1.0).contains(&r)), "{probe}");
    }
    // Every action-path router is priced for every client family.
    let stakes = &json["mosaic-fard-pcea"]["router_stakes"];
    let families = stakes["families"].as_array().unwrap().len();
    assert!(families > 0, "{stakes}");
    let advantage = stakes["owner_advantage"].as_object().unwrap();
    assert!(advantage.contains_key("state_proj") && advantage.contains_key("layers.1.act.self_attn.o_proj"));
    assert!(advantage.keys().all(|router| router == "state_proj" || router.contains(".act.")), "{stakes}");
    assert!(advantage.values().all(|row| row.as_array().unwrap().len() == families), "{stakes}");
    // The best rival is another family's slot, and the margin over it is at most the
    // advantage over the mean of all others.
    let slots: Vec<u64> = stakes["slots"].as_array().unwrap().iter().map(|s| s.as_u64().unwrap()).collect();
    for (router, row) in advantage {
        let cell = |table: &str, f: usize| stakes[table][router][f].clone();
        for (f, slot) in slots.iter().enumerate() {
            let (mean, margin) = (cell("owner_advantage", f), cell("owner_margin", f));
            assert!(margin.as_f64().unwrap() <= mean.as_f64().unwrap() + 1e-9, "{router}: {row}");
            assert_ne!(cell("best_rival", f).as_u64().unwrap(), *slot, "{router}");
            assert!(cell("owner_gain", f).as_f64().unwrap().is_finite(), "{router}");
        }
    }
    // Every figure is a readable PNG that the Markdown report shows.
    let markdown = std::fs::read_to_string(report_dir.join("probe.md")).unwrap();
    for figure in [
        "routing_mosaic-fard-pcea.png",
        "coupling.png",
        "rounds_mosaic-fard-pcea.png",
        "pcea_mosaic-fard-pcea.png",
    ] {
        let png = image::open(report_dir.join(figure)).unwrap();
        assert!(png.width() > 0 && png.height() > 0, "{figure}");
        assert!(markdown.contains(&format!("![{figure}]({figure})")), "{figure} not in probe.md");
    }
    let o = probe(&["--methods", "fedavg"]);
    let stderr = String::from_utf8_lossy(&o.stderr);
    assert!(!o.status.success() && stderr.contains("--methods") && stderr.contains("fedavg"), "{stderr}");
}
