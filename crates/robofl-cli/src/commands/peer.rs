//! What `robofl server` and `robofl client` share: TLS credentials, logging, the config
//! and the method.

use std::path::PathBuf;

use anyhow::Result;
use robofl_federation::method::Method;
use robofl_net::tls;

/// Where a peer's TLS credentials are; `--insecure` turns TLS off.
#[derive(clap::Args, Clone)]
pub struct TlsArgs {
    /// Folder written by `robofl certs` (ca.crt and this peer's certificate and key).
    #[arg(long, default_value = "certs")]
    pub certs: PathBuf,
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
    pub insecure: bool,
}

impl TlsArgs {
    /// CA, certificate and key files, with `cert`/`key` as the defaults under `--certs`.
    pub fn files(&self, cert: PathBuf, key: PathBuf) -> (PathBuf, PathBuf, PathBuf) {
        (
            self.ca.clone().unwrap_or_else(|| self.certs.join(tls::CA_CERT)),
            self.cert.clone().unwrap_or(cert),
            self.key.clone().unwrap_or(key),
        )
    }
}

/// `--method` of a networked peer: any method but `centralized`.
pub fn federated_method(method: &str) -> Result<Method> {
    Method::federated_by_name(method).map_err(|e| anyhow::anyhow!("--method: {e}"))
}

/// Events of the server and clients go to stderr, as text or JSON lines.
pub fn init_logging(json: bool) {
    use tracing_subscriber::EnvFilter;
    let filter = EnvFilter::try_from_default_env().unwrap_or_else(|_| EnvFilter::new("info"));
    let builder = tracing_subscriber::fmt().with_env_filter(filter).with_writer(std::io::stderr);
    if json {
        builder.json().init();
    } else {
        builder.with_ansi(std::io::IsTerminal::is_terminal(&std::io::stderr())).init();
    }
}
