//! Strangers cannot exhaust `robofl server`: under a lowered descriptor limit (128),
//! 300 TCP connections that never start a TLS handshake do not lock a real client out —
//! handshakes past `--max-handshakes` are closed at once, silent ones after
//! `--handshake-timeout` — and both kinds are counted on `/metrics`.

use std::net::TcpStream;
use std::process::Command;
use std::time::{Duration, Instant};

use robofl_net::proto::federation_client::FederationClient;
use robofl_net::proto::RegisterRequest;
use robofl_net::tls;
use tonic::transport::Channel;

mod common;
use common::{free_port, metrics, robofl, tiny_setup, Watched};

/// Whether slot 0's credentials get a `Register` answered.
async fn registers(url: &str, certs: &std::path::Path) -> bool {
    let tls = tls::client_tls(
        &certs.join(tls::CA_CERT),
        &tls::client_cert_file(certs, 0),
        &tls::client_key_file(certs, 0),
        "localhost",
    )
    .unwrap();
    let Ok(endpoint) = Channel::from_shared(url.to_string()).unwrap().tls_config(tls) else { return false };
    let endpoint = endpoint.connect_timeout(Duration::from_secs(3)).timeout(Duration::from_secs(3));
    match endpoint.connect().await {
        Ok(channel) => FederationClient::new(channel).register(RegisterRequest {}).await.is_ok(),
        Err(_) => false,
    }
}

#[test]
fn idle_strangers_cannot_lock_out_a_real_client() {
    let dir = tempfile::tempdir().unwrap();
    let (cfg, _base) = tiny_setup(dir.path(), "mosaic", 1);
    let certs = dir.path().join("certs");
    let o = robofl().args(["certs", "--clients", "4", "--out"]).arg(&certs).output().unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let (port, metrics_port) = (free_port(), free_port());
    let mut server = Command::new("sh");
    server
        .arg("-c")
        .arg("ulimit -n 128 && exec \"$0\" \"$@\"")
        .arg(env!("CARGO_BIN_EXE_robofl"))
        .args(["server", "--method", "mosaic", "--deadline", "200", "--handshake-timeout", "2"])
        .args(["--max-handshakes", "16", "--listen", &format!("127.0.0.1:{port}")])
        .args(["--metrics", &format!("127.0.0.1:{metrics_port}")])
        .arg("--config")
        .arg(&cfg)
        .arg("--certs")
        .arg(&certs)
        .arg("--out")
        .arg(dir.path().join("net"));
    let mut server = Watched::spawn(server);
    server.wait_for(&["round open"], Duration::from_secs(120));

    let strangers: Vec<TcpStream> =
        (0..300).filter_map(|_| TcpStream::connect(("127.0.0.1", port)).ok()).collect();
    assert!(strangers.len() > 128, "the test opened only {} connections", strangers.len());
    let url = format!("https://127.0.0.1:{port}");
    let runtime = tokio::runtime::Runtime::new().unwrap();
    let started = Instant::now();
    let mut got_in = false;
    while !got_in && started.elapsed() < Duration::from_secs(30) {
        // A handshake the server never reads must not hang the test: bounded too.
        let attempt = async { tokio::time::timeout(Duration::from_secs(5), registers(&url, &certs)).await };
        got_in = runtime.block_on(attempt).unwrap_or(false);
        if !got_in {
            std::thread::sleep(Duration::from_millis(300));
        }
    }
    assert!(got_in, "a real client was locked out for 30 s by {} idle connections", strangers.len());
    std::thread::sleep(Duration::from_secs(3));
    let text = metrics(metrics_port);
    for reason in ["capacity", "timeout"] {
        let line = format!("robofl_tls_handshake_failures_total{{reason=\"{reason}\"}}");
        assert!(text.contains(&line), "metrics lack '{line}':\n{text}");
    }
    assert!(server.child.0.try_wait().unwrap().is_none(), "the server died");
    drop(strangers);
}
