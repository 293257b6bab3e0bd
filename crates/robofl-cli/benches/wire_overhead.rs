//! Wire bytes per round against the logical payload: a real `robofl server` with mutual
//! TLS and 4 `robofl client` processes on 127.0.0.1 (the smoke-scale model, 2 rounds, for
//! two LoRA ranks), read back from the server's `wire.jsonl`.
//!
//! `cargo bench -p robofl-cli --bench wire_overhead`

use std::path::Path;
use std::time::Duration;

#[path = "../tests/common/mod.rs"]
mod common;
use common::{federation_client, free_port, pretrain_tiny_base, robofl, tiny_federation, Watched};

const METHOD: &str = "mosaic-fard-pcea";

fn run(dir: &Path, base: &Path, rank: usize) -> Vec<serde_json::Value> {
    let run = dir.join(format!("rank{rank}"));
    std::fs::create_dir_all(&run).unwrap();
    let cfg = run.join("federation.toml");
    let text = tiny_federation(5, &[METHOD], 2, &base.display().to_string())
        .replace("rank = 4\n", &format!("rank = {rank}\n"));
    std::fs::write(&cfg, text).unwrap();
    let certs = dir.join("certs");
    let port = free_port();
    let url = format!("https://127.0.0.1:{port}");
    let mut server = robofl();
    server
        .args(["server", "--method", METHOD, "--listen", &format!("127.0.0.1:{port}")])
        .arg("--config")
        .arg(&cfg)
        .arg("--certs")
        .arg(&certs)
        .arg("--out")
        .arg(run.join("server"));
    let mut server = Watched::spawn(server);
    server.wait_for(&["round open round=1"], Duration::from_secs(120));
    let mut clients: Vec<Watched> = (0..4)
        .map(|id| {
            let mut c = federation_client(METHOD, &url, id, &cfg, base, &run.join(format!("client_{id}")));
            c.arg("--certs").arg(&certs);
            Watched::spawn(c)
        })
        .collect();
    for c in clients.iter_mut() {
        assert_eq!(c.finish(Duration::from_secs(300)), Some(0), "{}", c.log());
    }
    assert_eq!(server.finish(Duration::from_secs(120)), Some(0), "{}", server.log());
    let text = std::fs::read_to_string(run.join("server").join(METHOD).join("wire.jsonl")).unwrap();
    text.lines().map(|l| serde_json::from_str(l).unwrap()).collect()
}

fn main() {
    let dir = tempfile::tempdir().unwrap();
    let base = dir.path().join("base");
    pretrain_tiny_base(&base);
    let o =
        robofl().args(["certs", "--clients", "4", "--out"]).arg(dir.path().join("certs")).output().unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    println!(
        "{:>4} {:>5} {:>7} {:>12} {:>12} {:>12} {:>12} {:>9}",
        "rank", "round", "clients", "payload B", "objects B", "wire in B", "wire out B", "overhead"
    );
    for rank in [4, 32] {
        for w in run(dir.path(), &base, rank) {
            let n = |k: &str| w[k].as_u64().unwrap();
            println!(
                "{:>4} {:>5} {:>7} {:>12} {:>12} {:>12} {:>12} {:>8.1}%",
                rank,
                n("round"),
                n("clients"),
                n("payload_bytes_down") + n("payload_bytes_up"),
                n("object_bytes_down") + n("object_bytes_up"),
                n("wire_bytes_in"),
                n("wire_bytes_out"),
                w["overhead_percent"].as_f64().unwrap()
            );
        }
    }
}
