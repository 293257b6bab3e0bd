//! `robofl client`: one client of a networked federation.

use std::path::PathBuf;
use std::time::Duration;

use anyhow::{bail, Context, Result};
use robofl_net::tls;
use robofl_run::{FederationParts, RunConfig};

use super::peer::{federated_method, init_logging, TlsArgs};

/// Run one client of a networked federation against `robofl server`.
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
    /// The server's method (`robofl` names mosaic-fard-pcea).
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

/// Largest upload chunk: well inside the server's 64 MiB message limit.
const MAX_CHUNK_KIB: usize = 16 * 1024;

/// The fault-injection switch of the integration tests: a client exits after sending this
/// many chunks of its first upload.
const FAULT_EXIT_AFTER_UPLOAD_CHUNKS: &str = "ROBOFL_FAULT_EXIT_AFTER_UPLOAD_CHUNKS";

pub fn client(args: ClientArgs) -> Result<()> {
    init_logging(args.log_json);
    let mut config = RunConfig::load_or_default(args.config.as_ref())?;
    let method = federated_method(&args.method)?;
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
        bail!(
            "--chunk-kib {}: chunks are 1 to {MAX_CHUNK_KIB} KiB (the server reads messages of at most 64 MiB)",
            args.chunk_kib
        );
    }
    let parts = FederationParts::open(&config, &args.base, || Ok(()), &mut |_| {})?;
    let client = parts.client(method, args.id)?;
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
        runtime.block_on(robofl_net::client::run_client(&args.server, method.name(), client, &options))?;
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
