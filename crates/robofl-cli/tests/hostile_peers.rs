//! A real `robofl server` (mutual TLS) with three honest `robofl client` processes, an
//! impostor `robofl client` process, and a hostile peer holding slot 3's certificate, driven from this test over gRPC. Every
//! attack ends as specified and leaves the slot as it was: the peer's honest upload is
//! still accepted afterwards, both rounds close with all four participants, and the
//! metrics endpoint counts each refusal by reason.

use std::path::Path;
use std::time::Duration;

use robofl_federation::messages::{ClientMetrics, Upload};
use robofl_net::proto::federation_client::FederationClient;
use robofl_net::proto::{
    AwaitRequest, Chunk, DownloadRequest, RegisterRequest, UploadReply, UploadStatusRequest,
};
use robofl_net::tls;
use robofl_net::wire::{chunks_of, decode_download, digest, encode_upload, Assembler};
use tonic::transport::{Certificate, Channel, ClientTlsConfig};

mod common;
use common::{federation_client, free_port, metrics, robofl, tiny_setup, Watched};

const METHOD: &str = "mosaic";
const LIMIT: Duration = Duration::from_secs(240);

async fn connect(url: &str, tls: ClientTlsConfig) -> Result<FederationClient<Channel>, String> {
    let channel = Channel::from_shared(url.to_string())
        .unwrap()
        .tls_config(tls)
        .map_err(|e| e.to_string())?
        .connect()
        .await
        .map_err(|e| format!("{e:?}"))?;
    Ok(FederationClient::new(channel))
}

/// Whether a peer with these credentials gets anything from the server.
async fn gets_in(url: &str, tls: ClientTlsConfig) -> bool {
    match connect(url, tls).await {
        Ok(mut rpc) => rpc.register(RegisterRequest {}).await.is_ok(),
        Err(_) => false,
    }
}

async fn send(rpc: &mut FederationClient<Channel>, chunks: Vec<Chunk>) -> UploadReply {
    rpc.upload(tokio_stream::iter(chunks)).await.expect("the upload call completes").into_inner()
}

async fn round_after(rpc: &mut FederationClient<Channel>, after: u32) -> u32 {
    for _ in 0..30 {
        let t = rpc.await_round(AwaitRequest { after_round: after }).await.unwrap().into_inner();
        if !t.waiting {
            assert!(!t.finished, "the federation ended early");
            return t.round;
        }
    }
    panic!("no round after {after}");
}

fn refused(reply: &UploadReply, because: &str) {
    assert!(!reply.accepted && reply.reason.contains(because), "expected '{because}', got {reply:?}");
}

fn credentials(certs: &Path, slot: usize, server_name: &str) -> ClientTlsConfig {
    tls::client_tls(
        &certs.join(tls::CA_CERT),
        &tls::client_cert_file(certs, slot),
        &tls::client_key_file(certs, slot),
        server_name,
    )
    .unwrap()
}

#[test]
fn hostile_uploads_are_refused_and_leave_the_slot_as_it_was() {
    let dir = tempfile::tempdir().unwrap();
    let (cfg, base) = tiny_setup(dir.path(), METHOD, 2);
    let (certs, evil) = (dir.path().join("certs"), dir.path().join("evil"));
    for d in [&certs, &evil] {
        let o = robofl().args(["certs", "--clients", "4", "--out"]).arg(d).output().unwrap();
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    }
    let (port, metrics_port) = (free_port(), free_port());
    let url = format!("https://127.0.0.1:{port}");
    let mut server = robofl();
    server
        .args(["server", "--method", METHOD, "--deadline", "200"])
        .args(["--listen", &format!("127.0.0.1:{port}"), "--metrics", &format!("127.0.0.1:{metrics_port}")])
        .arg("--config")
        .arg(&cfg)
        .arg("--certs")
        .arg(&certs)
        .arg("--out")
        .arg(dir.path().join("net"));
    let mut server = Watched::spawn(server);
    server.wait_for(&["metrics endpoint"], LIMIT);
    let mut honest: Vec<Watched> = (0..3)
        .map(|id| {
            let mut c =
                federation_client(METHOD, &url, id, &cfg, &base, &dir.path().join(format!("client_{id}")));
            c.arg("--certs").arg(&certs);
            Watched::spawn(c)
        })
        .collect();

    // A client process holding slot 3's certificate cannot act as client 0.
    let mut impostor = federation_client(METHOD, &url, 0, &cfg, &base, &dir.path().join("impostor"));
    impostor.args(["--patience", "20"]).arg("--certs").arg(&certs);
    impostor
        .arg("--cert")
        .arg(tls::client_cert_file(&certs, 3))
        .arg("--key")
        .arg(tls::client_key_file(&certs, 3));
    let o = impostor.output().unwrap();
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(!o.status.success() && err.contains("this certificate holds slot 3, not client 0"), "{err}");

    let runtime = tokio::runtime::Runtime::new().unwrap();
    runtime.block_on(async {
        // Unauthenticated peers get nothing: a certificate from another CA, no certificate,
        // plain text.
        assert!(
            !gets_in(&url, credentials(&evil, 3, "127.0.0.1")).await,
            "a foreign CA's certificate got in"
        );
        let ca_only = ClientTlsConfig::new()
            .ca_certificate(Certificate::from_pem(std::fs::read(certs.join(tls::CA_CERT)).unwrap()))
            .domain_name("127.0.0.1");
        assert!(!gets_in(&url, ca_only).await, "a peer without a certificate got in");
        let plain = Channel::from_shared(format!("http://127.0.0.1:{port}")).unwrap().connect().await;
        if let Ok(channel) = plain {
            assert!(FederationClient::new(channel).register(RegisterRequest {}).await.is_err());
        }

        let mut rpc = connect(&url, credentials(&certs, 3, "127.0.0.1")).await.unwrap();
        let reg = rpc.register(RegisterRequest {}).await.unwrap().into_inner();
        assert_eq!(reg.slot, 3, "the certificate's Common Name decides the slot");
        assert_eq!(round_after(&mut rpc, 0).await, 1);
        let mut stream = rpc.download(DownloadRequest { round: 1, offset: 0 }).await.unwrap().into_inner();
        let mut assembler = Assembler::new(usize::MAX);
        while let Some(c) = stream.message().await.unwrap() {
            assembler.push(c).unwrap();
        }
        let download = decode_download(&assembler.finish().unwrap(), "download").unwrap();
        assert_eq!(download.client, 3, "a peer can only ever read its own slot's adapter");
        let honest_upload = |round: usize| Upload {
            round,
            client: 3,
            adapter: download.adapter.clone(),
            head: download.head.clone(),
            frames: 1,
            expert_usage: None,
            metrics: ClientMetrics::default(),
        };
        let object = |u: &Upload| encode_upload(u);

        let mut other_slot = honest_upload(1);
        other_slot.client = 0;
        refused(
            &send(&mut rpc, chunks_of(1, &object(&other_slot), 0, 4096)).await,
            "cannot upload for slot 0",
        );

        let mut nan = honest_upload(1);
        let first = nan.adapter.keys().next().unwrap().clone();
        nan.adapter.get_mut(&first).unwrap().data[0] = f32::NAN;
        refused(&send(&mut rpc, chunks_of(1, &object(&nan), 0, 4096)).await, "non-finite");

        let mut misshapen = honest_upload(1);
        let t = misshapen.adapter.get_mut(&first).unwrap();
        t.shape = vec![t.numel()];
        refused(&send(&mut rpc, chunks_of(1, &object(&misshapen), 0, 4096)).await, "has shape");

        let good = object(&honest_upload(1));
        let mut corrupted = chunks_of(1, &good, 0, 1024);
        corrupted[1].data[0] ^= 0x40;
        refused(&send(&mut rpc, corrupted).await, "SHA-256");

        // A truncated stream is kept and resumed, not redone.
        let sha256 = digest(&good);
        let status = |sha256: Vec<u8>| UploadStatusRequest { round: 1, total: good.len() as u64, sha256 };
        let s = rpc.upload_status(status(sha256.clone())).await.unwrap().into_inner();
        assert_eq!((s.offset, s.accepted), (0, false));
        let all = chunks_of(1, &good, 0, 1024);
        assert!(all.len() >= 4, "the test needs several chunks");
        let half = all.len() / 2;
        let reply = send(&mut rpc, all[..half].to_vec()).await;
        refused(&reply, "resume from byte");
        assert_eq!(reply.received, all[half].offset);
        let s = rpc.upload_status(status(sha256.clone())).await.unwrap().into_inner();
        assert_eq!(s.offset, all[half].offset, "the server kept the truncated stream's bytes");
        let reply = send(&mut rpc, chunks_of(1, &good, s.offset as usize, 1024)).await;
        assert!(reply.accepted, "the honest upload after every attack: {reply:?}");

        // Replays: the same round again, then an old round in the next one.
        refused(&send(&mut rpc, chunks_of(1, &good, 0, 4096)).await, "second upload");
        let s = rpc.upload_status(status(sha256)).await.unwrap().into_inner();
        assert!(s.accepted);
        assert_eq!(round_after(&mut rpc, 1).await, 2);
        refused(&send(&mut rpc, chunks_of(1, &good, 0, 4096)).await, "round 1 is not open");

        let text = metrics(metrics_port);
        for line in [
            "robofl_round 2",
            "robofl_phase{phase=\"collecting\"} 1",
            "robofl_upload_rejections_total{reason=\"slot\"} 1",
            "robofl_upload_rejections_total{reason=\"validation\"} 2",
            "robofl_upload_rejections_total{reason=\"digest\"} 1",
            "robofl_upload_rejections_total{reason=\"incomplete\"} 1",
            "robofl_upload_rejections_total{reason=\"replay\"} 1",
            "robofl_upload_rejections_total{reason=\"round\"} 1",
            "robofl_uploads_accepted_total{client=\"3\"} 1",
            "robofl_wire_bytes_total{direction=\"in\"}",
            "robofl_round_seconds_count 1",
        ] {
            assert!(text.contains(line), "metrics lack '{line}':\n{text}");
        }

        // A stream cut short before any UploadStatus: the offset its reply announces is
        // the one UploadStatus then reports, and resuming from it is accepted.
        let good2 = object(&honest_upload(2));
        let all2 = chunks_of(2, &good2, 0, 1024);
        let reply = send(&mut rpc, all2[..all2.len() / 2].to_vec()).await;
        refused(&reply, "resume from byte");
        let status2 = UploadStatusRequest { round: 2, total: good2.len() as u64, sha256: digest(&good2) };
        let s = rpc.upload_status(status2).await.unwrap().into_inner();
        assert_eq!(s.offset, reply.received, "UploadStatus agrees with the short stream's reply");
        assert!(send(&mut rpc, chunks_of(2, &good2, s.offset as usize, 1024)).await.accepted);
        let mut t;
        loop {
            t = rpc.await_round(AwaitRequest { after_round: 2 }).await.unwrap().into_inner();
            if !t.waiting {
                break;
            }
        }
        assert!(t.finished);
    });

    for c in honest.iter_mut() {
        assert_eq!(c.finish(LIMIT), Some(0), "{}", c.log());
    }
    assert_eq!(server.finish(LIMIT), Some(0), "{}", server.log());
    let rounds = std::fs::read_to_string(dir.path().join("net").join(METHOD).join("rounds.jsonl")).unwrap();
    for line in rounds.lines() {
        let record: serde_json::Value = serde_json::from_str(line).unwrap();
        assert_eq!(record["participants"], serde_json::json!([0, 1, 2, 3]), "{line}");
    }
    assert_eq!(rounds.lines().count(), 2);
}
