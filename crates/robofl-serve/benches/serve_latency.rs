//! Serving latency and throughput of `robofl serve` (tiny preset, CPU), through the real
//! server loop on 127.0.0.1, one built-in-suite observation per request:
//!
//! - latency: one client, the median and 90th percentile round trip over 100 requests
//!   (after 5 warm-up requests);
//! - throughput: 1, 2 and 4 concurrent clients, each sending its next request as soon as
//!   its answer arrives, 60 requests each; requests per second over the whole run.
//!
//! For the default (one inference thread per core, batching), one thread batching, and
//! one thread answering one request per forward (as before batching); all three servers
//! run in the process at once (idle but for the one measured), each measured twice,
//! alternating.
//!
//! `cargo bench -p robofl-serve --bench serve_latency`

use std::net::{SocketAddr, TcpListener};
use std::time::{Duration, Instant};

use rmpv::Value;
use robofl_adapters::AdapterKind;
use robofl_data::suite::{TaskSuite, View};
use robofl_model::{checkpoint, ModelConfig, WorldActionModel};
use robofl_serve::batching::BatchConfig;
use robofl_serve::msgpack_numpy::{map, pack, unpack, NdArray};
use robofl_serve::{serve, ServedPolicy, ServerConfig};
use tungstenite::Message;

/// Round-trip times (ms) of `n` requests from one client, after `warm_up` more.
fn client(addr: SocketAddr, request: &[u8], warm_up: usize, n: usize) -> Vec<f64> {
    let (mut ws, _) = tungstenite::connect(format!("ws://{addr}")).unwrap();
    ws.read().unwrap(); // metadata
    let mut times = Vec::with_capacity(n);
    for i in 0..warm_up + n {
        let t = Instant::now();
        ws.send(Message::binary(request.to_vec())).unwrap();
        let reply = ws.read().unwrap();
        let elapsed = t.elapsed().as_secs_f64() * 1e3;
        assert!(unpack(&reply.into_data()).is_ok());
        if i >= warm_up {
            times.push(elapsed);
        }
    }
    let _ = ws.close(None);
    times
}

/// Requests per second of `clients` concurrent clients, `n` requests each.
fn throughput(addr: SocketAddr, request: &[u8], clients: usize, n: usize) -> f64 {
    let started = Instant::now();
    std::thread::scope(|scope| {
        let runs: Vec<_> = (0..clients).map(|_| scope.spawn(|| client(addr, request, 0, n))).collect();
        runs.into_iter().for_each(|r| drop(r.join().unwrap()));
    });
    (clients * n) as f64 / started.elapsed().as_secs_f64()
}

fn start(dir: &std::path::Path, batch: BatchConfig) -> SocketAddr {
    let policy = ServedPolicy::load(dir, None, &robofl_model::default_device()).unwrap();
    let listener = TcpListener::bind("127.0.0.1:0").unwrap();
    let addr = listener.local_addr().unwrap();
    let config = ServerConfig { batch, ..ServerConfig::default() };
    std::thread::spawn(move || serve(listener, policy, config, |_| {}));
    addr
}

fn main() {
    let device = robofl_model::default_device();
    let config = ModelConfig::preset("tiny").expect("tiny preset");
    let dir = std::env::temp_dir().join(format!("robofl-serve-bench-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let model = WorldActionModel::new(&config, &AdapterKind::None, 0, &device);
    checkpoint::save_base(&dir.join(checkpoint::BASE_FILE), &model).unwrap();

    let suite = TaskSuite::builtin();
    let world = suite.reset(0, 1);
    let s = config.image_size;
    let obs = map(vec![
        ("observation/images/top", NdArray::u8_value(&[s, s, 3], world.render(View::Top, s))),
        ("observation/images/wrist", NdArray::u8_value(&[s, s, 3], world.render(View::Wrist, s))),
        ("observation/state", NdArray::f32_value(&[world.state().len()], &world.state())),
        ("prompt", Value::String(suite.task(0).instruction.clone().into())),
    ]);
    let request = pack(&obs);
    let settings = [
        ("one thread per core, batched (default)", BatchConfig::default()),
        ("one thread, one per forward", BatchConfig { workers: 1, max_batch: 1, window: Duration::ZERO }),
        ("one thread, batched", BatchConfig { workers: 1, ..BatchConfig::default() }),
    ];
    println!("robofl serve, tiny preset, CPU");
    println!(
        "| server | 1-client median / p90 ms | 1 client req/s | 2 clients req/s | 4 clients req/s | 4 vs 1 |"
    );
    println!("|---|---|---|---|---|---|");
    // Each server twice, alternating, so that no setting owns the machine's quiet moments.
    let servers: Vec<(&str, SocketAddr)> =
        settings.iter().map(|(name, b)| (*name, start(&dir, b.clone()))).collect();
    for (name, addr) in servers.iter().chain(&servers) {
        let addr = *addr;
        let mut times = client(addr, &request, 5, 100);
        times.sort_by(f64::total_cmp);
        let rates: Vec<f64> = [1, 2, 4].iter().map(|&k| throughput(addr, &request, k, 60)).collect();
        println!(
            "| {name} | {:.2} / {:.2} | {:.1} | {:.1} | {:.1} | {:.2}x |",
            times[times.len() / 2],
            times[times.len() * 9 / 10],
            rates[0],
            rates[1],
            rates[2],
            rates[2] / rates[0]
        );
    }
    std::fs::remove_dir_all(&dir).ok();
}
