//! `robofl server` + 4 × `robofl client` as real processes on 127.0.0.1 (plain text,
//! `--insecure`) end with the same deployed adapters as `robofl simulate` with the same
//! config and seed, although the clients start before the server listens (they retry
//! with backoff); a client with no slot in the manifest is refused by name.

use std::io::{BufRead, BufReader};
use std::process::{Child, Stdio};
use std::time::{Duration, Instant};

use robofl_adapters::tensor_store;

mod common;
use common::{robofl, tiny_federation, Killed};

fn wait(child: &mut Child, limit: Duration) -> bool {
    let started = Instant::now();
    while started.elapsed() < limit {
        if let Some(status) = child.try_wait().unwrap() {
            return status.success();
        }
        std::thread::sleep(Duration::from_millis(100));
    }
    false
}

#[test]
fn a_networked_federation_ends_where_simulate_ends() {
    let dir = tempfile::tempdir().unwrap();
    let base = dir.path().join("base");
    let o = robofl()
        .args(["pretrain", "--steps", "2", "--batch-size", "4", "--episodes", "1", "--warmup", "1", "--out"])
        .arg(&base)
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let cfg = dir.path().join("federation.toml");
    std::fs::write(&cfg, tiny_federation(5, &["mosaic-fard-pcea"], 2, &base.display().to_string())).unwrap();
    let sim = dir.path().join("sim");
    let o = robofl().arg("simulate").arg("--config").arg(&cfg).arg("--out").arg(&sim).output().unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));

    // Clients start before the server listens: they retry with backoff until it does.
    let port = std::net::TcpListener::bind("127.0.0.1:0").unwrap().local_addr().unwrap().port();
    let (listen, url) = (format!("127.0.0.1:{port}"), format!("http://127.0.0.1:{port}"));
    let client = |id: &str| {
        let mut c = robofl();
        c.args(["client", "--method", "mosaic-fard-pcea", "--insecure", "--server", &url, "--id", id])
            .arg("--config")
            .arg(&cfg)
            .arg("--base")
            .arg(&base);
        c
    };
    let stranger = client("9").output().unwrap();
    let err = String::from_utf8_lossy(&stranger.stderr);
    assert!(!stranger.status.success() && err.contains("there is no client 9"), "{err}");
    let mut clients: Vec<Killed> = (0..4)
        .map(|k| Killed(client(&k.to_string()).stdout(Stdio::null()).stderr(Stdio::null()).spawn().unwrap()))
        .collect();
    std::thread::sleep(Duration::from_millis(1500));

    let net = dir.path().join("net");
    let mut server = robofl()
        .args([
            "server",
            "--method",
            "mosaic-fard-pcea",
            "--listen",
            &listen,
            "--deadline",
            "120",
            "--insecure",
        ])
        .arg("--config")
        .arg(&cfg)
        .arg("--out")
        .arg(&net)
        .stdout(Stdio::piped())
        .stderr(Stdio::null())
        .spawn()
        .unwrap();
    let mut lines = BufReader::new(server.stdout.take().unwrap()).lines();
    let first = lines.next().unwrap().unwrap();
    std::thread::spawn(move || lines.for_each(drop));
    let mut server = Killed(server);
    assert_eq!(first.strip_prefix("listening on ").map(str::trim), Some(listen.as_str()));
    for c in clients.iter_mut() {
        assert!(wait(&mut c.0, Duration::from_secs(300)), "a client failed or timed out");
    }
    assert!(wait(&mut server.0, Duration::from_secs(60)), "the server did not finish");

    for file in ["server.safetensors", "client_0.safetensors", "client_3.safetensors"] {
        let a = tensor_store::load(&sim.join("mosaic-fard-pcea/deployment").join(file)).unwrap().0;
        let b = tensor_store::load(&net.join("mosaic-fard-pcea/deployment").join(file)).unwrap().0;
        assert_eq!(a, b, "{file}: the networked federation deploys different weights");
    }
    let rounds = std::fs::read_to_string(net.join("mosaic-fard-pcea/rounds.jsonl")).unwrap();
    assert_eq!(rounds.lines().count(), 2);
}
