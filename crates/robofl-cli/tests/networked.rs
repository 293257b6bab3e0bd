//! `robofl server` + 4 × `robofl client` as real processes on 127.0.0.1 with mutual TLS
//! end with the same deployed adapters as `robofl simulate` with the same config and seed,
//! through every crash the federation must survive:
//!
//! - the clients start before the server listens (they retry with backoff);
//! - client 3 is killed mid-upload in round 1 (after one chunk) and restarted: the upload
//!   resumes where the server's copy stopped;
//! - client 2 is killed after its round-1 upload and restarted from its state directory
//!   once the server has restarted;
//! - the server is killed in round 2 after accepting three uploads and restarted on the
//!   same run directory: it restores them from disk (the round cannot close without them:
//!   nobody uploads twice) and resumes the round.

use std::path::Path;
use std::time::Duration;

use robofl_adapters::tensor_store;

mod common;
use common::{federation_client, free_port, robofl, tiny_setup, Watched};

const METHOD: &str = "mosaic-fard-pcea";
const LIMIT: Duration = Duration::from_secs(240);

fn client(
    cfg: &Path,
    base: &Path,
    certs: &Path,
    state: &Path,
    url: &str,
    id: usize,
) -> std::process::Command {
    let mut c = federation_client(METHOD, url, id, cfg, base, &state.join(format!("client_{id}")));
    c.args(["--chunk-kib", "1"]).arg("--certs").arg(certs);
    c
}

fn server(cfg: &Path, certs: &Path, out: &Path, listen: &str) -> Watched {
    let mut s = robofl();
    s.args(["server", "--method", METHOD, "--listen", listen, "--deadline", "200"])
        .arg("--config")
        .arg(cfg)
        .arg("--certs")
        .arg(certs)
        .arg("--out")
        .arg(out);
    Watched::spawn(s)
}

#[test]
fn a_networked_federation_survives_crashes_and_ends_where_simulate_ends() {
    let dir = tempfile::tempdir().unwrap();
    let (cfg, base) = tiny_setup(dir.path(), METHOD, 2);
    let sim = dir.path().join("sim");
    let o = robofl().arg("simulate").arg("--config").arg(&cfg).arg("--out").arg(&sim).output().unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let certs = dir.path().join("certs");
    let o = robofl().args(["certs", "--clients", "4", "--out"]).arg(&certs).output().unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));

    let port = free_port();
    let (listen, url) = (format!("127.0.0.1:{port}"), format!("https://127.0.0.1:{port}"));
    let state = dir.path().join("clients");
    let spawn = |id: usize, fault: Option<&str>| {
        let mut c = client(&cfg, &base, &certs, &state, &url, id);
        if let Some(chunks) = fault {
            c.env("ROBOFL_FAULT_EXIT_AFTER_UPLOAD_CHUNKS", chunks);
        }
        Watched::spawn(c)
    };
    // The clients start before the server listens.
    let mut clients: Vec<Watched> = (0..4).map(|id| spawn(id, (id == 3).then_some("1"))).collect();
    std::thread::sleep(Duration::from_millis(1000));
    let net = dir.path().join("net");
    let mut srv = server(&cfg, &certs, &net, &listen);

    // Client 3 dies after one chunk of its round-1 upload, and client 2 right after its own
    // round-1 upload (before round 2 can open: it waits for client 3).
    assert_eq!(clients[3].finish(LIMIT), Some(75), "{}", clients[3].log());
    srv.wait_for(&["upload stream broken", "client=3"], LIMIT);
    clients[2].wait_for(&["uploaded client=2 round=1"], LIMIT);
    drop(std::mem::replace(&mut clients[2], Watched::spawn(robofl_noop())));
    // Restarted, client 3 resumes its upload; the server then holds three round-2 uploads
    // (client 2 is away) when it is killed.
    clients[3] = spawn(3, None);
    srv.wait_for(&["upload resumed round=1 client=3"], LIMIT);
    srv.wait_for(&["round done round=1"], LIMIT);
    for id in [0, 1, 3] {
        srv.wait_for(&[&format!("upload accepted round=2 client={id}")], LIMIT);
    }
    drop(srv);
    let mut srv = server(&cfg, &certs, &net, &listen);
    srv.wait_for(&["resuming after a finished round round=1"], LIMIT);
    let restored = srv.wait_for(&["round open round=2 clients=4"], LIMIT);
    assert!(restored.contains("restored=3"), "{restored}");
    clients[2] = spawn(2, None);
    clients[2].wait_for(&["resuming client=2 round=1"], LIMIT);

    for c in clients.iter_mut() {
        let code = c.finish(LIMIT);
        assert_eq!(code, Some(0), "a client failed:\n{}", c.log());
    }
    assert_eq!(srv.finish(LIMIT), Some(0), "{}", srv.log());
    assert!(srv.log().contains("round done round=2 participants=4 failed=0"), "{}", srv.log());

    for file in ["server.safetensors", "client_0.safetensors", "client_2.safetensors", "client_3.safetensors"]
    {
        let a = tensor_store::load(&sim.join(METHOD).join("deployment").join(file)).unwrap().0;
        let b = tensor_store::load(&net.join(METHOD).join("deployment").join(file)).unwrap().0;
        assert_eq!(a, b, "{file}: the networked federation deploys different weights");
        // Same config and seed, same bytes, whichever transport carried the rounds.
        let bytes = |dir: &Path| std::fs::read(dir.join(METHOD).join("deployment").join(file)).unwrap();
        assert!(bytes(&sim) == bytes(&net), "{file}: the same weights in different bytes");
    }
    let rounds = std::fs::read_to_string(net.join(METHOD).join("rounds.jsonl")).unwrap();
    assert_eq!(rounds.lines().count(), 2);
}

/// A process that ends at once (stands in for a killed client until it is restarted).
fn robofl_noop() -> std::process::Command {
    let mut c = robofl();
    c.arg("--version");
    c
}

#[test]
fn a_client_needs_a_slot_and_the_server_needs_credentials() {
    let dir = tempfile::tempdir().unwrap();
    let (cfg, base) = tiny_setup(dir.path(), METHOD, 1);
    let certs = dir.path().join("certs");
    let o = robofl().args(["certs", "--clients", "4", "--out"]).arg(&certs).output().unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let stranger = client(&cfg, &base, &certs, dir.path(), "https://127.0.0.1:1", 9).output().unwrap();
    let err = String::from_utf8_lossy(&stranger.stderr);
    assert!(!stranger.status.success() && err.contains("client_9.crt"), "{err}");
    let o = robofl()
        .args(["server", "--method", METHOD, "--listen", "127.0.0.1:0", "--certs"])
        .arg(dir.path().join("nowhere"))
        .arg("--config")
        .arg(&cfg)
        .arg("--out")
        .arg(dir.path().join("srv"))
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(
        !o.status.success() && err.contains("robofl certs") && err.contains("nowhere/server.crt"),
        "{err}"
    );
}

#[test]
fn a_round_closes_at_its_deadline_and_a_silent_slot_keeps_its_expert() {
    let dir = tempfile::tempdir().unwrap();
    let (cfg, base) = tiny_setup(dir.path(), METHOD, 1);
    let port = free_port();
    let mut s = robofl();
    s.args(["server", "--method", METHOD, "--insecure", "--deadline", "3", "--min-participants", "3"])
        .args(["--listen", &format!("127.0.0.1:{port}")])
        .arg("--config")
        .arg(&cfg)
        .arg("--out")
        .arg(dir.path().join("net"));
    let mut srv = Watched::spawn(s);
    let url = format!("http://127.0.0.1:{port}");
    let mut clients: Vec<Watched> = (0..3)
        .map(|id| {
            let mut c =
                federation_client(METHOD, &url, id, &cfg, &base, &dir.path().join(format!("client_{id}")));
            c.arg("--insecure");
            Watched::spawn(c)
        })
        .collect();
    for c in clients.iter_mut() {
        assert_eq!(c.finish(LIMIT), Some(0), "{}", c.log());
    }
    assert_eq!(srv.finish(LIMIT), Some(0), "{}", srv.log());
    let log = srv.log();
    assert!(
        log.contains(
            "no upload this round round=1 client=3 reason=no upload for round 1 before the deadline; its slot keeps its previous expert"
        ),
        "{log}"
    );
    assert!(log.contains("round done round=1 participants=3 failed=1"), "{log}");
}

/// Failures no retry can mend end the client at once instead of after `--patience`: a
/// server certificate from a CA that is not the federation's, and a certificate that
/// holds another slot than `--id`.
#[test]
fn a_permanent_failure_ends_the_client_at_once() {
    let dir = tempfile::tempdir().unwrap();
    let (cfg, base) = tiny_setup(dir.path(), METHOD, 1);
    let (ours, theirs) = (dir.path().join("certs"), dir.path().join("foreign"));
    for d in [&ours, &theirs] {
        let o = robofl().args(["certs", "--clients", "4", "--out"]).arg(d).output().unwrap();
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    }
    let port = free_port();
    let mut srv = server(&cfg, &ours, &dir.path().join("net"), &format!("127.0.0.1:{port}"));
    srv.wait_for(&["round open"], LIMIT);
    let url = format!("https://127.0.0.1:{port}");
    let cases = [
        ("an unknown CA", theirs.join("ca.crt"), ours.join("client_0.crt"), ours.join("client_0.key"), "TLS"),
        (
            "another slot's certificate",
            ours.join("ca.crt"),
            ours.join("client_3.crt"),
            ours.join("client_3.key"),
            "slot 3",
        ),
    ];
    for (what, ca, cert, key, reason) in cases {
        let started = std::time::Instant::now();
        let mut c =
            federation_client(METHOD, &url, 0, &cfg, &base, &dir.path().join(format!("state {what}")));
        c.args(["--patience", "30"]).arg("--ca").arg(ca).arg("--cert").arg(cert).arg("--key").arg(key);
        let o = c.output().unwrap();
        let err = String::from_utf8_lossy(&o.stderr);
        assert!(!o.status.success(), "{what}: the client succeeded: {err}");
        assert!(err.lines().last().unwrap_or_default().contains(reason), "{what}: {err}");
        assert!(started.elapsed() < Duration::from_secs(20), "{what}: retried for {:?}", started.elapsed());
    }
}
