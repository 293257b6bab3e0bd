//! Serving latency of `robofl serve` (tiny preset, CPU): the median and 90th percentile
//! round trip over 100 websocket requests (after 5 warm-up requests) through the real
//! server loop on 127.0.0.1, one built-in-suite observation per request.
//!
//! `cargo bench -p robofl-serve --bench serve_latency`

use std::net::TcpListener;
use std::time::Instant;

use rmpv::Value;
use robofl_adapters::AdapterKind;
use robofl_data::suite::{TaskSuite, View};
use robofl_model::{checkpoint, ModelConfig, WorldActionModel};
use robofl_serve::msgpack_numpy::{map, pack, unpack, NdArray};
use robofl_serve::{serve, ServedPolicy, ServerConfig};
use tungstenite::Message;

fn u8_array(shape: &[usize], data: Vec<u8>) -> Value {
    Value::Map(vec![
        (Value::Binary(b"__ndarray__".to_vec()), Value::Boolean(true)),
        (Value::Binary(b"data".to_vec()), Value::Binary(data)),
        (Value::Binary(b"dtype".to_vec()), Value::String("|u1".into())),
        (
            Value::Binary(b"shape".to_vec()),
            Value::Array(shape.iter().map(|&s| Value::from(s as u64)).collect()),
        ),
    ])
}

fn main() {
    let device = robofl_model::default_device();
    let config = ModelConfig::preset("tiny").expect("tiny preset");
    let dir = std::env::temp_dir().join(format!("robofl-serve-bench-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let model = WorldActionModel::new(&config, &AdapterKind::None, 0, &device);
    checkpoint::save_base(&dir.join(checkpoint::BASE_FILE), &model).unwrap();
    let policy = ServedPolicy::load(&dir, None, &device).unwrap();
    let listener = TcpListener::bind("127.0.0.1:0").unwrap();
    let addr = listener.local_addr().unwrap();
    std::thread::spawn(move || serve(listener, policy, ServerConfig::default(), |_| {}));

    let suite = TaskSuite::builtin();
    let world = suite.reset(0, 1);
    let s = config.image_size;
    let obs = map(vec![
        ("observation/images/top", u8_array(&[s, s, 3], world.render(View::Top, s))),
        ("observation/images/wrist", u8_array(&[s, s, 3], world.render(View::Wrist, s))),
        ("observation/state", NdArray::f32_value(&[world.state().len()], &world.state())),
        ("prompt", Value::String(suite.task(0).instruction.clone().into())),
    ]);
    let request = pack(&obs);
    let (mut ws, _) = tungstenite::connect(format!("ws://{addr}")).unwrap();
    ws.read().unwrap(); // metadata
    let mut times = Vec::new();
    for i in 0..105 {
        let t = Instant::now();
        ws.send(Message::binary(request.clone())).unwrap();
        let reply = ws.read().unwrap();
        let elapsed = t.elapsed().as_secs_f64() * 1e3;
        assert!(unpack(&reply.into_data()).is_ok());
        if i >= 5 {
            times.push(elapsed);
        }
    }
    times.sort_by(f64::total_cmp);
    println!(
        "robofl serve, tiny preset, CPU: {} requests, median {:.2} ms, p90 {:.2} ms, min {:.2} ms",
        times.len(),
        times[times.len() / 2],
        times[times.len() * 9 / 10],
        times[0]
    );
    std::fs::remove_dir_all(&dir).ok();
}
