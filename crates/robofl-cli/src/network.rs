//! `robofl certs`, `robofl server`, `robofl client`: a federation over the network.

use std::io::Write;
use std::path::PathBuf;
use std::sync::Arc;
use std::time::Duration;

use anyhow::{bail, Context, Result};
use robofl_federation::simulate::SimulateConfig;
use robofl_net::server::{Auth, ServerSettings, Shared};
use robofl_net::tls;

/// Credentials of a federation.
#[derive(clap::Args)]
pub struct CertsArgs {
    /// Folder for ca.crt/ca.key, server.crt/server.key and client_K.crt/client_K.key. An
    /// existing CA there is reused and existing client credentials are kept.
    #[arg(long, default_value = "certs")]
    out: PathBuf,
    /// Client slots to issue; default: the clients of the config's manifest.
    #[arg(long)]
    clients: Option<usize>,
    /// Simulation config whose manifest gives the client count; default: the embedded one.
    #[arg(long)]
    config: Option<PathBuf>,
    /// Host names or IP addresses the server's certificate is valid for (repeatable).
    #[arg(long = "server-name", default_values = ["localhost", "127.0.0.1"])]
    server_names: Vec<String>,
}

/// Where a peer's TLS credentials are; `--insecure` turns TLS off.
#[derive(clap::Args, Clone)]
pub struct TlsArgs {
    /// Folder written by `robofl certs` (ca.crt and this peer's certificate and key).
    #[arg(long, default_value = "certs")]
    certs: PathBuf,
    /// CA certificate (PEM); default: `<certs>/ca.crt`.
    #[arg(long)]
    ca: Option<PathBuf>,
    /// This peer's certificate (PEM); default: `<certs>/server.crt` or `<certs>/client_K.crt`.
    #[arg(long)]
    cert: Option<PathBuf>,
    /// This peer's private key (PEM); default beside the certificate.
    #[arg(long)]
    key: Option<PathBuf>,
    /// Plain-text gRPC; clients name themselves in a header nobody checks. Local tests only.
    #[arg(long)]
    insecure: bool,
}

impl TlsArgs {
    /// CA, certificate and key files, with `cert`/`key` as the defaults under `--certs`.
    fn files(&self, cert: PathBuf, key: PathBuf) -> (PathBuf, PathBuf, PathBuf) {
        (
            self.ca.clone().unwrap_or_else(|| self.certs.join(tls::CA_CERT)),
            self.cert.clone().unwrap_or(cert),
            self.key.clone().unwrap_or(key),
        )
    }
}

#[derive(clap::Args)]
pub struct ServerArgs {
    /// Log one JSON object per event (fields: timestamp, level, message, round, client, …)
    /// instead of text lines; `RUST_LOG` filters either (default `info`).
    #[arg(long)]
    log_json: bool,
    /// Simulation config (TOML) shared with the clients; default: the embedded one.
    #[arg(long)]
    config: Option<PathBuf>,
    /// One federated method of the config's list.
    #[arg(long)]
    method: String,
    #[arg(long, default_value = "127.0.0.1:50051")]
    listen: String,
    /// Run directory (base, `<method>/rounds.jsonl`, round state, MoE checkpoints,
    /// deployment). A server restarted on the same directory resumes its round.
    #[arg(long, default_value = "runs/server")]
    out: PathBuf,
    /// Seconds a round waits for uploads before going on with those that arrived.
    #[arg(long, default_value_t = 600)]
    deadline: u64,
    /// Fewest uploads a round closes with; default: the config's `min_participants`.
    #[arg(long)]
    min_participants: Option<usize>,
    /// Serve Prometheus metrics on this address (`GET /metrics`, plain HTTP).
    #[arg(long)]
    metrics: Option<String>,
    #[command(flatten)]
    tls: TlsArgs,
}

#[derive(clap::Args)]
pub struct ClientArgs {
    /// Log one JSON object per event (fields: timestamp, level, message, round, client, …)
    /// instead of text lines; `RUST_LOG` filters either (default `info`).
    #[arg(long)]
    log_json: bool,
    /// Server address: https://HOST:PORT (http:// with --insecure).
    #[arg(long)]
    server: String,
    /// This client's slot (its index in the manifest); with TLS it must match the
    /// certificate's.
    #[arg(long)]
    id: usize,
    #[arg(long)]
    config: Option<PathBuf>,
    #[arg(long)]
    method: String,
    /// Base checkpoint directory (the server's).
    #[arg(long)]
    base: PathBuf,
    /// Where this client commits its progress; default: `runs/client_<id>`. A client
    /// restarted on the same folder resumes (re-sending an upload it had not settled).
    #[arg(long)]
    state_dir: Option<PathBuf>,
    /// Name the server's certificate must carry; default: the host of --server.
    #[arg(long)]
    server_name: Option<String>,
    /// Upload chunk size in KiB.
    #[arg(long, default_value_t = 4096)]
    chunk_kib: usize,
    /// Seconds the server may stay unreachable before the client gives up.
    #[arg(long, default_value_t = 300)]
    patience: u64,
    #[command(flatten)]
    tls: TlsArgs,
}

/// The fault-injection switch of the integration tests: a client exits after sending this
/// many chunks of its first upload.
/// Largest upload chunk: well inside the server's 64 MiB message limit.
const MAX_CHUNK_KIB: usize = 16 * 1024;

const FAULT_EXIT_AFTER_UPLOAD_CHUNKS: &str = "ROBOFL_FAULT_EXIT_AFTER_UPLOAD_CHUNKS";

fn load_config(config: &Option<PathBuf>) -> Result<SimulateConfig> {
    Ok(match config {
        Some(file) => SimulateConfig::load(file)?,
        None => SimulateConfig::embedded_default(),
    })
}

fn federated_method(method: &str) -> Result<()> {
    if method == "centralized" || !robofl_federation::simulate::METHODS.contains(&method) {
        bail!(
            "--method: '{method}' is not a federated method ({})",
            robofl_federation::simulate::METHODS[1..].join(", ")
        );
    }
    Ok(())
}

pub fn certs(args: CertsArgs) -> Result<()> {
    let clients = match args.clients {
        Some(k) => k,
        None => {
            let config = load_config(&args.config)?;
            robofl_data::Manifest::load(&config.manifest)?.num_clients()
        }
    };
    let issued = tls::issue_credentials(&args.out, clients, &args.server_names)?;
    if !issued.created_ca {
        println!("reusing the CA in {}", args.out.display());
    }
    for f in &issued.files {
        println!("wrote {}", f.display());
    }
    println!(
        "{} client slots; give client K its client_K.crt, client_K.key and ca.crt, never ca.key",
        clients
    );
    Ok(())
}

/// Events of the server and clients go to stderr, as text or JSON lines.
fn init_logging(json: bool) {
    use tracing_subscriber::EnvFilter;
    let filter = EnvFilter::try_from_default_env().unwrap_or_else(|_| EnvFilter::new("info"));
    let builder = tracing_subscriber::fmt().with_env_filter(filter).with_writer(std::io::stderr);
    if json {
        builder.json().init();
    } else {
        builder.with_ansi(std::io::IsTerminal::is_terminal(&std::io::stderr())).init();
    }
}

pub fn server(args: ServerArgs) -> Result<()> {
    init_logging(args.log_json);
    use robofl_federation::engine::run_rounds;
    use robofl_federation::simulate::{
        claim_run_dir, commit_round, restore_round_state, FederationParts, Progress, RoundLog, RunArtifacts,
    };
    let config = load_config(&args.config)?;
    federated_method(&args.method)?;
    let method = args.method.as_str();
    let tls_config = if args.tls.insecure {
        None
    } else {
        let (ca, cert, key) =
            args.tls.files(args.tls.certs.join(tls::SERVER_CERT), args.tls.certs.join(tls::SERVER_KEY));
        Some(tls::server_tls(&ca, &cert, &key).context(
            "TLS credentials (make them with `robofl certs`, or pass --insecure for a local plain-text test)",
        )?)
    };
    claim_run_dir(&config, &args.out)?;
    let parts = FederationParts::open(&config, &args.out, &mut |p| {
        if let Progress::Stage(s) = p {
            tracing::info!("{s}")
        }
    })?;
    let mut strategy = parts.strategy(method)?;
    let method_dir = args.out.join(method);
    std::fs::create_dir_all(&method_dir)?;
    let mut latest = restore_round_state(&method_dir, strategy.as_mut(), &mut [])?.unwrap_or_default();
    if latest.round > 0 {
        tracing::info!(round = latest.round, dir = %method_dir.display(), "resuming after a finished round");
    }
    let engine = parts.engine(latest.round.min(config.rounds));
    let settings = ServerSettings {
        clients: parts.clients(),
        rounds: config.rounds,
        method: method.to_string(),
        deadline: Duration::from_secs(args.deadline),
        min_participants: args.min_participants.unwrap_or(engine.min_participants).min(parts.clients()),
        auth: if tls_config.is_some() { Auth::Certificate } else { Auth::InsecureHeader },
        state_dir: Some(method_dir.join("state")),
    };
    let engine =
        robofl_federation::engine::EngineConfig { min_participants: settings.min_participants, ..engine };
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
    let service = robofl_net::proto::federation_server::FederationServer::new(robofl_net::server::Service(
        shared.clone(),
    ))
    .max_decoding_message_size(64 << 20);
    let mut builder = tonic::transport::Server::builder();
    if let Some(tls) = tls_config {
        builder = builder.tls_config(tls)?;
    }
    let incoming = robofl_net::server::counted_incoming(listener, shared.metrics.clone());
    let server = runtime.spawn(builder.add_service(service).serve_with_incoming_shutdown(incoming, async {
        stopped.await.ok();
    }));
    let mut transport = robofl_net::server::NetTransport::new(shared.clone());
    let mut artifacts = RunArtifacts { dir: method_dir.clone() };
    let mut log = RoundLog::new(&method_dir, &latest.records);
    let started = std::time::Instant::now();
    let earlier_seconds = latest.train_seconds;
    // `wire.jsonl`: wire bytes against logical payload per round (of this server process).
    let mut wire_log = RoundLog::continuing(&method_dir.join("wire.jsonl"));
    run_rounds(strategy.as_mut(), &mut transport, &engine, &mut artifacts, |r, strategy, transport| {
        let seconds = earlier_seconds + started.elapsed().as_secs_f64();
        commit_round(&method_dir, &mut latest, r, seconds, strategy, &[], &mut log)?;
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
    parts.save_deployment(&method_dir, &strategy.deployment())?;
    shared.finish();
    // Give waiting clients a moment to hear that the run is over.
    std::thread::sleep(Duration::from_millis(1500));
    stop.send(()).ok();
    runtime.block_on(server)??;
    println!("deployment: {}", method_dir.join("deployment").display());
    Ok(())
}

fn observe_round(
    shared: &Arc<Shared>,
    transport: &robofl_net::server::NetTransport,
    r: &robofl_federation::engine::RoundRecord,
) {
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

pub fn client(args: ClientArgs) -> Result<()> {
    init_logging(args.log_json);
    use robofl_federation::simulate::FederationParts;
    let mut config = load_config(&args.config)?;
    federated_method(&args.method)?;
    config.base.checkpoint = args.base.display().to_string();
    let tls = if args.tls.insecure {
        None
    } else {
        let name = match &args.server_name {
            Some(n) => n.clone(),
            None => server_host(&args.server)?,
        };
        let (ca, cert, key) = args.tls.files(
            tls::client_cert_file(&args.tls.certs, args.id),
            tls::client_key_file(&args.tls.certs, args.id),
        );
        Some(tls::client_tls(&ca, &cert, &key, &name)?)
    };
    if args.chunk_kib == 0 || args.chunk_kib > MAX_CHUNK_KIB {
        bail!("--chunk-kib {}: chunks are 1 to {MAX_CHUNK_KIB} KiB (the server reads messages of at most 64 MiB)", args.chunk_kib);
    }
    let parts = FederationParts::open(&config, &args.base, &mut |_| {})?;
    let client = parts.client(&args.method, args.id)?;
    let exit_after_upload_chunks = match std::env::var(FAULT_EXIT_AFTER_UPLOAD_CHUNKS) {
        Ok(v) => Some(
            v.parse().with_context(|| format!("{FAULT_EXIT_AFTER_UPLOAD_CHUNKS}='{v}' is not a count"))?,
        ),
        Err(_) => None,
    };
    let options = robofl_net::client::ClientOptions {
        tls,
        chunk_bytes: args.chunk_kib * 1024,
        state_dir: Some(args.state_dir.unwrap_or_else(|| PathBuf::from(format!("runs/client_{}", args.id)))),
        patience: Duration::from_secs(args.patience),
        exit_after_upload_chunks,
    };
    let runtime = tokio::runtime::Runtime::new()?;
    let accepted =
        runtime.block_on(robofl_net::client::run_client(&args.server, &args.method, client, &options))?;
    println!("client {}: {accepted} uploads accepted", args.id);
    Ok(())
}

/// The host part of `https://host:port/…`.
fn server_host(url: &str) -> Result<String> {
    let rest = url.split_once("://").map_or(url, |(_, r)| r);
    let authority = rest.split('/').next().unwrap_or(rest);
    let host = match authority.strip_prefix('[') {
        Some(v6) => v6.split(']').next().unwrap_or(v6),
        None => authority.rsplit_once(':').map_or(authority, |(h, _)| h),
    };
    if host.is_empty() {
        bail!("--server '{url}' names no host");
    }
    Ok(host.to_string())
}
