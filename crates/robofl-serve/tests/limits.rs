//! What strangers cannot do to `robofl serve`: silent sockets hold an upgrade slot only
//! for the handshake timeout, idle sessions are closed, a full server still answers its
//! health check, and an oversized frame gets its reason and close code 1009.

use std::io::{Read, Write};
use std::net::{TcpListener, TcpStream};
use std::time::{Duration, Instant};

use robofl_adapters::AdapterKind;
use robofl_model::{checkpoint, ModelConfig, WorldActionModel};
use robofl_serve::msgpack_numpy::pack;
use robofl_serve::{serve, ServedPolicy, ServerConfig};
use tungstenite::protocol::frame::coding::CloseCode;
use tungstenite::Message;

fn start(config: ServerConfig) -> (std::net::SocketAddr, tempfile::TempDir) {
    let device = robofl_model::default_device();
    let dir = tempfile::tempdir().unwrap();
    let model = WorldActionModel::new(&ModelConfig::preset("tiny").unwrap(), &AdapterKind::None, 0, &device);
    checkpoint::save_base(&dir.path().join(checkpoint::BASE_FILE), &model).unwrap();
    let policy = ServedPolicy::load(dir.path(), None, &device).unwrap();
    let listener = TcpListener::bind("127.0.0.1:0").unwrap();
    let addr = listener.local_addr().unwrap();
    std::thread::spawn(move || serve(listener, policy, config, |_| {}));
    (addr, dir)
}

fn health(addr: std::net::SocketAddr) -> String {
    let mut s = TcpStream::connect(addr).unwrap();
    s.set_read_timeout(Some(Duration::from_secs(5))).unwrap();
    s.write_all(b"GET /healthz HTTP/1.1\r\nHost: x\r\n\r\n").unwrap();
    let mut out = String::new();
    let _ = s.read_to_string(&mut out);
    out
}

type Ws = tungstenite::WebSocket<tungstenite::stream::MaybeTlsStream<TcpStream>>;

fn session(addr: std::net::SocketAddr) -> Result<Ws, tungstenite::Error> {
    let (mut ws, _) = tungstenite::connect(format!("ws://{addr}"))?;
    ws.read()?; // metadata
    Ok(ws)
}

/// The close frame's code, reading past anything sent before it.
fn close_code(ws: &mut Ws) -> Option<CloseCode> {
    let until = Instant::now() + Duration::from_secs(10);
    while Instant::now() < until {
        match ws.read() {
            Ok(Message::Close(Some(f))) => return Some(f.code),
            Ok(_) => {}
            Err(_) => return None,
        }
    }
    None
}

#[test]
fn strangers_cannot_lock_the_policy_server_out() {
    let config = ServerConfig {
        max_connections: 2,
        max_handshakes: 4,
        handshake_timeout: Duration::from_millis(800),
        idle_timeout: Some(Duration::from_secs(2)),
        max_frame_bytes: 1024,
        ..ServerConfig::default()
    };
    let (addr, _dir) = start(config);

    // Silent sockets fill the upgrade slots, but only until the handshake timeout.
    let silent: Vec<TcpStream> = (0..4).map(|_| TcpStream::connect(addr).unwrap()).collect();
    std::thread::sleep(Duration::from_millis(200));
    assert!(session(addr).is_err(), "the upgrade slots were full");
    std::thread::sleep(Duration::from_millis(1200));
    let mut first = session(addr).expect("silent sockets were dropped after the handshake timeout");
    drop(silent);

    // Both sessions open: a third is refused with 503, yet the health check answers.
    let mut second = session(addr).unwrap();
    let third = tungstenite::connect(format!("ws://{addr}"));
    assert!(matches!(third, Err(tungstenite::Error::Http(r)) if r.status() == 503), "a third session");
    assert!(health(addr).starts_with("HTTP/1.1 200"), "liveness is apart from capacity");

    // An oversized frame: its reason, then close code 1009.
    second.send(Message::binary(vec![0u8; 4096])).unwrap();
    let reason = match second.read() {
        Ok(Message::Text(t)) => t.to_string(),
        other => panic!("expected the reason, got {other:?}"),
    };
    assert!(reason.contains("at most 1024 bytes"), "{reason}");
    assert_eq!(close_code(&mut second), Some(CloseCode::Size));

    // An invalid observation still gets its reason (and openpi's close code 1011).
    first.send(Message::binary(pack(&rmpv::Value::Map(vec![])))).unwrap();
    assert!(matches!(first.read(), Ok(Message::Text(_))), "an invalid observation gets its reason");
    assert_eq!(close_code(&mut first), Some(CloseCode::Error));

    // An idle session is closed with code 1001 after the idle timeout, not before.
    let mut idle = session(addr).unwrap();
    let started = Instant::now();
    assert_eq!(close_code(&mut idle), Some(CloseCode::Away));
    assert!(started.elapsed() >= Duration::from_millis(1500), "closed before the idle timeout");
}

/// A `policy_io.json` that does not fit the model (fewer image keys than view slots) is
/// refused when the policy loads, naming the file, instead of reaching the batcher's
/// shape check under the serving lock on the first request.
#[test]
fn a_contract_that_does_not_fit_the_model_is_refused_at_load() {
    let device = robofl_model::default_device();
    let dir = tempfile::tempdir().unwrap();
    let config = ModelConfig::preset("tiny").unwrap();
    let model = WorldActionModel::new(&config, &AdapterKind::None, 0, &device);
    checkpoint::save_base(&dir.path().join(checkpoint::BASE_FILE), &model).unwrap();
    let spec = config.frame_spec().unwrap();
    let mut io = robofl_data::io::PolicyIo::builtin(spec.image_size, &spec.views);
    io.image_keys.pop();
    io.save(dir.path()).unwrap();
    let err = ServedPolicy::load(dir.path(), None, &device).err().expect("refused").to_string();
    assert!(err.contains("policy_io.json") && err.contains("view slots"), "{err}");
}
