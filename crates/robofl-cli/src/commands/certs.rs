//! `robofl certs`: a federation's TLS credentials.

use std::path::PathBuf;

use anyhow::Result;
use robofl_net::tls;
use robofl_run::RunConfig;

/// Create a federation's TLS credentials: a CA, the server's certificate and one
/// certificate per client slot (its Common Name names the slot).
#[derive(clap::Args)]
pub struct CertsArgs {
    /// Folder for ca.crt/ca.key, server.crt/server.key and client_K.crt/client_K.key. An
    /// existing CA there is reused and existing client credentials are kept.
    #[arg(long, default_value = "certs")]
    out: PathBuf,
    /// Client slots to issue; default: the clients of the config's manifest.
    #[arg(long)]
    clients: Option<usize>,
    /// Run config whose manifest gives the client count; default: the embedded one.
    #[arg(long)]
    config: Option<PathBuf>,
    /// Host names or IP addresses the server's certificate is valid for (repeatable).
    #[arg(long = "server-name", default_values = ["localhost", "127.0.0.1"])]
    server_names: Vec<String>,
}

pub fn certs(args: CertsArgs) -> Result<()> {
    let clients = match args.clients {
        Some(k) => k,
        None => {
            let config = RunConfig::load_or_default(args.config.as_ref())?;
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
