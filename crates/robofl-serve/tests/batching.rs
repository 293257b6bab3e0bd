//! Requests of concurrent sessions share one forward, and batching changes no answer: a
//! request gets the actions it would get alone, and a lone session never waits for the
//! gathering window.

use std::net::{SocketAddr, TcpListener};
use std::sync::Barrier;
use std::time::{Duration, Instant};

use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rmpv::Value;
use robofl_adapters::AdapterKind;
use robofl_data::suite::{TaskSuite, View};
use robofl_model::{checkpoint, ModelConfig, WorldActionModel};
use robofl_serve::batching::BatchConfig;
use robofl_serve::msgpack_numpy::{map, pack, unpack, NdArray};
use robofl_serve::{serve, ServedPolicy, ServerConfig, ViewHistory};
use tungstenite::Message;

fn base() -> tempfile::TempDir {
    let device = robofl_model::default_device();
    let dir = tempfile::tempdir().unwrap();
    let model = WorldActionModel::new(&ModelConfig::preset("tiny").unwrap(), &AdapterKind::None, 3, &device);
    checkpoint::save_base(&dir.path().join(checkpoint::BASE_FILE), &model).unwrap();
    dir
}

fn policy(dir: &tempfile::TempDir) -> ServedPolicy {
    ServedPolicy::load(dir.path(), None, &robofl_model::default_device()).unwrap()
}

/// Task `task`'s first observation of episode `episode`, as openpi-client sends it.
fn observation(task: usize, episode: u64) -> Value {
    let suite = TaskSuite::builtin();
    let world = suite.reset(task, episode);
    let s = ModelConfig::preset("tiny").unwrap().image_size;
    map(vec![
        ("observation/images/top", NdArray::u8_value(&[s, s, 3], world.render(View::Top, s))),
        ("observation/images/wrist", NdArray::u8_value(&[s, s, 3], world.render(View::Wrist, s))),
        ("observation/state", NdArray::f32_value(&[world.state().len()], &world.state())),
        ("prompt", Value::String(suite.task(task).instruction.clone().into())),
    ])
}

fn assert_close(a: &[f32], b: &[f32], what: &str) {
    assert_eq!(a.len(), b.len(), "{what}: lengths");
    let worst = a.iter().zip(b).map(|(x, y)| (x - y).abs()).fold(0.0f32, f32::max);
    assert!(worst <= 1e-5, "{what}: actions differ by {worst}");
}

#[test]
fn a_batched_request_gets_the_actions_it_would_get_alone() {
    let dir = base();
    let policy = policy(&dir);
    let reader = policy.reader();
    let requests: Vec<_> = [(0, 1), (5, 2), (9, 3)]
        .iter()
        .map(|&(task, episode)| reader.read(&observation(task, episode), &mut ViewHistory::new()).unwrap())
        .collect();
    let mut rngs: Vec<ChaCha8Rng> = (0..3).map(|i| ChaCha8Rng::seed_from_u64(10 + i)).collect();
    let together = policy.infer_batch(&requests.iter().collect::<Vec<_>>(), &mut rngs);
    assert_eq!(together.len(), 3);
    for (i, (request, answer)) in requests.iter().zip(&together).enumerate() {
        let mut alone_rng = ChaCha8Rng::seed_from_u64(10 + i as u64);
        let alone = policy.infer_batch(&[request], std::slice::from_mut(&mut alone_rng)).pop().unwrap();
        let ((shape, actions), (alone_shape, alone_actions)) = (answer.clone().unwrap(), alone.unwrap());
        assert_eq!(shape, alone_shape);
        assert_close(&actions, &alone_actions, &format!("request {i}"));
        // Each generator advanced past its own request's noise only.
        assert_eq!(rngs[i], alone_rng, "request {i}'s generator");
    }
    // Different observations, different actions: the rows were not mixed up.
    assert_ne!(together[0].as_ref().unwrap().1, together[1].as_ref().unwrap().1);
    // A mismatch of requests and generators is an answer, not a panic.
    let mismatched = policy.infer_batch(&[&requests[0], &requests[1]], &mut rngs[..1]);
    assert!(mismatched.iter().all(Result::is_err));
}

fn start(dir: &tempfile::TempDir, batch: BatchConfig) -> SocketAddr {
    let policy = policy(dir);
    let listener = TcpListener::bind("127.0.0.1:0").unwrap();
    let addr = listener.local_addr().unwrap();
    std::thread::spawn(move || {
        serve(listener, policy, ServerConfig { batch, ..ServerConfig::default() }, |_| {})
    });
    addr
}

type Ws = tungstenite::WebSocket<tungstenite::stream::MaybeTlsStream<std::net::TcpStream>>;

fn connect(addr: SocketAddr) -> Ws {
    let (mut ws, _) = tungstenite::connect(format!("ws://{addr}")).unwrap();
    ws.read().unwrap(); // metadata
    ws
}

/// The reply's actions and the size of the batch that answered it.
fn ask(ws: &mut Ws, request: &Value) -> (Vec<f32>, u64) {
    ws.send(Message::binary(pack(request))).unwrap();
    let reply = unpack(&ws.read().unwrap().into_data()).unwrap();
    let field =
        |k: &str| reply.as_map().unwrap().iter().find(|(key, _)| key.as_str() == Some(k)).unwrap().1.clone();
    let actions = NdArray::from_value(&field("actions")).unwrap().unwrap().to_f32().unwrap();
    let timing = field("server_timing");
    let batch =
        timing.as_map().unwrap().iter().find(|(k, _)| k.as_str() == Some("batch_size")).unwrap().1.as_u64();
    (actions, batch.unwrap())
}

#[test]
fn concurrent_sessions_share_one_forward_and_get_their_own_actions() {
    let dir = base();
    // A window far longer than any forward: the batch closes because every open session
    // has asked, not because the window ran out.
    let addr = start(&dir, BatchConfig { workers: 1, max_batch: 8, window: Duration::from_secs(20) });
    let requests: Vec<Value> = (0..4).map(|i| observation(3 * i, i as u64)).collect();

    // Alone first, one session at a time: the reference answers, and no wait.
    let mut alone = Vec::new();
    for request in &requests {
        let mut ws = connect(addr);
        let started = Instant::now();
        let (actions, batch) = ask(&mut ws, request);
        assert_eq!(batch, 1, "a lone session's request is answered by itself");
        assert!(started.elapsed() < Duration::from_secs(10), "a lone session waited for the window");
        alone.push(actions);
        ws.close(None).ok();
        while ws.read().is_ok() {}
        // Let the server see the session close before the next one opens.
        std::thread::sleep(Duration::from_millis(200));
    }

    for (i, ((actions, batch), alone)) in at_once(addr, &requests).iter().zip(&alone).enumerate() {
        assert_eq!(*batch, 4, "session {i}: the four open sessions' requests share one forward");
        assert_close(actions, alone, &format!("session {i}"));
    }
    // Two inference threads split the four sessions between them and answer the same.
    let two = start(&dir, BatchConfig { workers: 2, max_batch: 8, window: Duration::from_secs(20) });
    for (i, ((actions, batch), alone)) in at_once(two, &requests).iter().zip(&alone).enumerate() {
        assert_eq!(*batch, 2, "session {i}: each thread takes its half of the open sessions");
        assert_close(actions, alone, &format!("session {i}, two threads"));
    }
}

/// Each request from its own session, all sent once every session is open.
fn at_once(addr: SocketAddr, requests: &[Value]) -> Vec<(Vec<f32>, u64)> {
    let ready = Barrier::new(requests.len());
    std::thread::scope(|scope| {
        let sessions: Vec<_> = requests
            .iter()
            .map(|request| {
                let ready = &ready;
                scope.spawn(move || {
                    let mut ws = connect(addr);
                    ready.wait();
                    ask(&mut ws, request)
                })
            })
            .collect();
        sessions.into_iter().map(|s| s.join().unwrap()).collect()
    })
}
