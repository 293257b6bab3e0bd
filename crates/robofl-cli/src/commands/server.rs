//! `robofl server`: the server of a networked federation — the same round loop and
//! strategy as `robofl simulate`, its clients pulling rounds over gRPC.

use std::io::Write;
use std::path::PathBuf;
use std::sync::Arc;
use std::time::Duration;

use anyhow::{Context, Result};
use robofl_federation::engine::RoundRecord;
use robofl_net::server::{
    counted_incoming, tls_incoming, Auth, HandshakeLimits, NetTransport, ServerSettings, Service, Shared,
};
use robofl_net::tls;
use robofl_run::run_dir::{claim_run_dir, RoundLog};
use robofl_run::{run_federation, FederationParts, Progress, RunConfig};

use super::peer::{federated_method, init_logging, TlsArgs};

/// Run the server of a networked federation: the same round engine and strategy as
/// `simulate`, its clients pulling rounds over gRPC with mutual TLS.
#[derive(clap::Args)]
pub struct ServerArgs {
    /// Log one JSON object per event (fields: timestamp, level, message, round, client, …)
    /// instead of text lines; `RUST_LOG` filters either (default `info`).
    #[arg(long)]
    log_json: bool,
    /// Run config (TOML) shared with the clients; default: the embedded one.
    #[arg(long)]
    config: Option<PathBuf>,
    /// One federated method (`robofl` names mosaic-fard-pcea).
    #[arg(long)]
    method: String,
    #[arg(long, default_value = "127.0.0.1:50051")]
    listen: String,
    /// Run directory (base, `<method>/rounds.jsonl`, round state, MoE checkpoints,
    /// deployment). A server restarted on the same directory resumes its round.
    #[arg(long, default_value = "runs/server")]
    out: PathBuf,
    /// Seconds a round waits for uploads before going on with those that arrived.
    #[arg(long, default_value_t = 600, value_parser = clap::value_parser!(u64).range(1..))]
    deadline: u64,
    /// Fewest uploads a round closes with (1 to the clients); default: the config's
    /// `min_participants`.
    #[arg(long, value_parser = super::flags::at_least_one)]
    min_participants: Option<usize>,
    /// Serve Prometheus metrics on this address (`GET /metrics`, plain HTTP).
    #[arg(long)]
    metrics: Option<String>,
    /// Seconds a connection has to complete its TLS handshake before it is dropped.
    #[arg(long, default_value_t = 10, value_parser = clap::value_parser!(u64).range(1..))]
    handshake_timeout: u64,
    /// TLS handshakes in progress at once; a connection past it is closed at once.
    #[arg(long, default_value_t = 64, value_parser = super::flags::at_least_one)]
    max_handshakes: usize,
    #[command(flatten)]
    tls: TlsArgs,
}

pub fn server(args: ServerArgs) -> Result<()> {
    init_logging(args.log_json);
    let config = RunConfig::load_or_default(args.config.as_ref())?;
    let method = federated_method(&args.method)?;
    let tls_config = if args.tls.insecure {
        None
    } else {
        let (ca, cert, key) =
            args.tls.files(args.tls.certs.join(tls::SERVER_CERT), args.tls.certs.join(tls::SERVER_KEY));
        Some(tls::server_acceptor(&ca, &cert, &key).context(
            "TLS credentials (make them with `robofl certs`, or pass --insecure for a local plain-text test)",
        )?)
    };
    if let Some(m) = args.min_participants {
        let clients = robofl_data::Manifest::load(&config.manifest)?.num_clients();
        if m > clients {
            anyhow::bail!("--min-participants {m}: manifest '{}' has {clients} clients", config.manifest);
        }
    }
    robofl_run::parts::check_config(&config)?;
    let method_dir = args.out.join(method.name());
    let mut log_stage = |p: Progress| match p {
        Progress::Stage(s) => tracing::info!("{s}"),
        Progress::Resumed { round, .. } => {
            tracing::info!(round, dir = %method_dir.display(), "resuming after a finished round")
        }
        // The server logs each round itself, with its wire accounting.
        Progress::Round { .. } => {}
    };
    let mut parts =
        FederationParts::open(&config, &args.out, || claim_run_dir(&config, &args.out), &mut log_stage)?;
    if let Some(m) = args.min_participants {
        parts.config.min_participants = m;
    }
    let settings = ServerSettings {
        clients: parts.clients(),
        rounds: config.rounds,
        method: method.name().to_string(),
        deadline: Duration::from_secs(args.deadline),
        min_participants: parts.engine(0).min_participants,
        auth: if tls_config.is_some() { Auth::Certificate } else { Auth::InsecureHeader },
        state_dir: Some(method_dir.join("state")),
    };
    let shared = Shared::new(settings);
    let runtime = tokio::runtime::Runtime::new()?;
    if let Some(addr) = &args.metrics {
        let listener = runtime
            .block_on(tokio::net::TcpListener::bind(addr))
            .with_context(|| format!("--metrics: binding {addr}"))?;
        tracing::info!(url = %format!("http://{}/metrics", listener.local_addr()?), "metrics endpoint");
        runtime.spawn(robofl_net::metrics::serve_metrics(listener, shared.metrics.clone()));
    }
    let listener = runtime
        .block_on(tokio::net::TcpListener::bind(&args.listen))
        .with_context(|| format!("--listen: binding {}", args.listen))?;
    println!("listening on {}", listener.local_addr()?);
    std::io::stdout().flush()?;
    let (stop, stopped) = tokio::sync::oneshot::channel::<()>();
    let service = robofl_net::proto::federation_server::FederationServer::new(Service(shared.clone()))
        .max_decoding_message_size(64 << 20);
    let routes = tonic::transport::Server::builder().add_service(service);
    let stopped = async {
        stopped.await.ok();
    };
    let metrics = shared.metrics.clone();
    let server = match tls_config {
        Some(acceptor) => {
            let limits = HandshakeLimits {
                timeout: Duration::from_secs(args.handshake_timeout),
                max_pending: args.max_handshakes,
            };
            let _entered = runtime.enter();
            let incoming = tls_incoming(listener, acceptor, metrics, limits);
            runtime.spawn(routes.serve_with_incoming_shutdown(incoming, stopped))
        }
        None => {
            runtime.spawn(routes.serve_with_incoming_shutdown(counted_incoming(listener, metrics), stopped))
        }
    };
    let mut transport = NetTransport::new(shared.clone());
    // `wire.jsonl`: wire bytes against logical payload per round (of this server process).
    let mut wire_log = RoundLog::continuing(&method_dir.join("wire.jsonl"));
    run_federation(&parts, method, &mut transport, &method_dir, &mut log_stage, |r, transport| {
        observe_round(&shared, transport, r);
        if let Some(w) = &transport.last_wire {
            wire_log.append(w)?;
        }
        tracing::info!(
            round = r.round,
            participants = r.participants.len(),
            failed = r.failures.len(),
            rejected = r.rejected.len(),
            seconds = r.seconds,
            "round done"
        );
        Ok(())
    })?;
    shared.finish();
    // Give waiting clients a moment to hear that the run is over.
    std::thread::sleep(Duration::from_millis(1500));
    stop.send(()).ok();
    runtime.block_on(server)??;
    println!("deployment: {}", method_dir.join("deployment").display());
    Ok(())
}

fn observe_round(shared: &Arc<Shared>, transport: &NetTransport, r: &RoundRecord) {
    let m = &shared.metrics;
    m.round_seconds.observe(r.seconds);
    if let Some(closed) = transport.exchange_closed {
        let aggregate = closed.elapsed().as_secs_f64();
        m.aggregate_seconds.set(aggregate);
        if r.server_steps > 0 {
            m.server_step_seconds.set(aggregate / r.server_steps as f64);
        }
    }
    for (client, metrics) in &r.client_metrics {
        m.client_train_seconds
            .get_or_create(&robofl_net::metrics::Metrics::client(*client))
            .set(metrics.seconds);
    }
}
