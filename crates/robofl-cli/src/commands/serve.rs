//! `robofl serve`: a checkpoint behind openpi's policy-server protocol.

use std::io::Write;
use std::path::PathBuf;

use anyhow::{Context, Result};

/// Serve a checkpoint as an openpi-compatible policy server (websocket, msgpack with
/// numpy arrays): `openpi_client.websocket_client_policy.WebsocketClientPolicy`
/// connects to it unmodified.
#[derive(clap::Args)]
pub struct ServeArgs {
    /// Base checkpoint directory.
    #[arg(long)]
    base: PathBuf,
    /// Adapter checkpoint (directory or adapter.safetensors).
    #[arg(long)]
    adapter: Option<PathBuf>,
    #[arg(long, default_value = "127.0.0.1")]
    host: String,
    /// 0 picks a free port (printed on the first line).
    #[arg(long, default_value_t = 8000)]
    port: u16,
    /// Seed of each connection's flow-matching noise.
    #[arg(long, default_value_t = 0)]
    seed: u64,
}

pub fn serve(args: ServeArgs) -> Result<()> {
    let ServeArgs { base, adapter, host, port, seed } = args;
    let device = robofl_model::default_device();
    let policy = robofl_serve::ServedPolicy::load(&base, adapter.as_deref(), &device)?;
    let listener = std::net::TcpListener::bind((host.as_str(), port))
        .with_context(|| format!("binding {host}:{port}"))?;
    let io = &policy.io;
    println!("listening on ws://{}", listener.local_addr()?);
    println!(
        "model '{}' from {}; images {:?} at {}x{}, state '{}' ({}), actions {} x {}",
        policy.model.config.name,
        policy.checkpoint,
        io.image_keys.iter().flatten().collect::<Vec<_>>(),
        io.image_size,
        io.image_size,
        io.state_key,
        io.state_dim,
        policy.model.config.chunk_size,
        io.action_dim
    );
    std::io::stdout().flush()?;
    let config = robofl_serve::ServerConfig { seed, ..Default::default() };
    robofl_serve::serve(listener, policy, config, |line| eprintln!("{line}"))?;
    Ok(())
}
