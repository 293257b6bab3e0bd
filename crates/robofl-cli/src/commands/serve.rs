//! `robofl serve`: a checkpoint behind openpi's policy-server protocol.

use std::io::Write;
use std::path::PathBuf;

use anyhow::{bail, Context, Result};
use robofl_model::internvla::checkpoint::BaseStorage;

/// Serve a checkpoint as an openpi-compatible policy server (websocket, msgpack with
/// numpy arrays): `openpi_client.websocket_client_policy.WebsocketClientPolicy`
/// connects to it unmodified.
#[derive(clap::Args)]
pub struct ServeArgs {
    /// Base checkpoint directory: a robofl base (base.safetensors), or an upstream
    /// InternVLA-A1 checkpoint (model.safetensors or shards with their index).
    #[arg(long)]
    base: PathBuf,
    /// Adapter: a robofl adapter (directory or adapter.safetensors) for a robofl base, a
    /// PEFT adapter directory for an InternVLA-A1 checkpoint.
    #[arg(long)]
    adapter: Option<PathBuf>,
    /// Sizes of an InternVLA-A1 checkpoint: a preset or a TOML file with [backbone].
    #[arg(long, default_value = "internvla-a1-3b")]
    model: String,
    /// Qwen's tokenizer.json, for an InternVLA-A1 checkpoint (upstream loads it from the
    /// hub; here it is a file).
    #[arg(long)]
    tokenizer: Option<PathBuf>,
    /// How an InternVLA-A1 checkpoint's frozen base is held: f32 (fastest), or bf16 (the
    /// bf16 matrices kept as stored, widened per product: same outputs, about half the
    /// memory).
    #[arg(long, default_value = "f32")]
    base_storage: BaseStorage,
    #[arg(long, default_value = "127.0.0.1")]
    host: String,
    /// 0 picks a free port (printed on the first line).
    #[arg(long, default_value_t = 8000)]
    port: u16,
    /// Seed of each connection's flow-matching noise.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Websocket sessions served at once (more are answered 503).
    #[arg(long, default_value_t = 32, value_parser = super::flags::at_least_one)]
    max_connections: usize,
    /// Seconds a peer has to finish its websocket upgrade (or health check).
    #[arg(long, default_value_t = 5, value_parser = clap::value_parser!(u64).range(1..))]
    handshake_timeout: u64,
    /// Seconds a session may go without a request before it is closed (0: never).
    #[arg(long, default_value_t = 600)]
    idle_timeout: u64,
    /// Largest frame a client may send, in MiB (a larger one is answered with the reason
    /// and close code 1009); at most 4096.
    #[arg(long, default_value_t = 16, value_parser = clap::value_parser!(u64).range(1..=4096))]
    max_frame_mib: u64,
    /// Inference threads, each with its own copy of the policy (default: one per core; an
    /// InternVLA-A1 checkpoint always gets one).
    #[arg(long, value_parser = clap::value_parser!(u64).range(1..=256))]
    inference_threads: Option<u64>,
    /// Concurrent requests answered by one forward at most (1: one at a time; an
    /// InternVLA-A1 checkpoint is always served one at a time).
    #[arg(long, default_value_t = 16, value_parser = clap::value_parser!(u64).range(1..=1024))]
    max_batch: u64,
    /// Milliseconds a request may wait for other open sessions' requests to share its
    /// forward (0: only those already waiting). A lone session never waits.
    #[arg(long, default_value_t = 2, value_parser = clap::value_parser!(u64).range(0..=1000))]
    batch_window_ms: u64,
}

pub fn serve(args: ServeArgs) -> Result<()> {
    let ServeArgs {
        base,
        adapter,
        model,
        tokenizer,
        base_storage,
        host,
        port,
        seed,
        max_connections,
        handshake_timeout,
        idle_timeout,
        max_frame_mib,
        inference_threads,
        max_batch,
        batch_window_ms,
    } = args;
    let device = robofl_model::default_device();
    let upstream = !base.join(robofl_model::checkpoint::BASE_FILE).exists()
        && robofl_model::internvla::checkpoint::shard_files(&base).is_ok();
    let policy = if upstream {
        let Some(tokenizer) = tokenizer else {
            bail!(
                "--tokenizer: {} is an InternVLA-A1 checkpoint; give Qwen's tokenizer.json",
                base.display()
            );
        };
        let config = robofl_model::ModelConfig::load(&model)?;
        robofl_serve::ServedPolicy::load_internvla(
            &base,
            &config,
            &tokenizer,
            adapter.as_deref(),
            base_storage,
            &device,
        )?
    } else {
        if base_storage != BaseStorage::F32 {
            bail!(
                "--base-storage {}: {} is a robofl base, held in f32; bf16 storage is for InternVLA-A1 checkpoints",
                base_storage.name(),
                base.display()
            );
        }
        robofl_serve::ServedPolicy::load(&base, adapter.as_deref(), &device)?
    };
    let listener = std::net::TcpListener::bind((host.as_str(), port))
        .with_context(|| format!("binding {host}:{port}"))?;
    let io = &policy.io;
    println!("listening on ws://{}", listener.local_addr()?);
    println!(
        "model '{}' from {}; images {:?} at {}x{}, state '{}' ({}), actions {} x {}",
        policy.model_config().name,
        policy.checkpoint,
        io.image_keys.iter().flatten().collect::<Vec<_>>(),
        io.image_size,
        io.image_size,
        io.state_key,
        io.state_dim,
        policy.model_config().chunk_size,
        io.action_dim
    );
    std::io::stdout().flush()?;
    let config = robofl_serve::ServerConfig {
        seed,
        max_connections,
        max_handshakes: max_connections.saturating_mul(2),
        handshake_timeout: std::time::Duration::from_secs(handshake_timeout),
        idle_timeout: (idle_timeout > 0).then(|| std::time::Duration::from_secs(idle_timeout)),
        max_frame_bytes: (max_frame_mib as usize) << 20,
        batch: robofl_serve::batching::BatchConfig {
            workers: inference_threads
                .map_or(robofl_serve::batching::BatchConfig::default().workers, |n| n as usize),
            max_batch: max_batch as usize,
            window: std::time::Duration::from_millis(batch_window_ms),
        },
    };
    robofl_serve::serve(listener, policy, config, |line| eprintln!("{line}"))?;
    Ok(())
}
