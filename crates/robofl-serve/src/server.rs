//! The websocket loop of openpi's `WebsocketPolicyServer`: on connect, one binary frame
//! with the metadata; then, per binary frame holding an observation, one binary frame
//! holding `{"actions": array(H, action_dim), "server_timing": {...}}`. A request that
//! fails is answered as openpi does: a text frame with the error, then a close frame with
//! code 1011. `GET /healthz` answers `200 OK`.

use std::io::{Read, Write};
use std::net::{TcpListener, TcpStream};
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::{Arc, Mutex};
use std::time::Instant;

use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rmpv::Value;
use tungstenite::protocol::frame::coding::CloseCode;
use tungstenite::protocol::CloseFrame;
use tungstenite::Message;

use crate::msgpack_numpy::{map, pack, unpack, NdArray};
use crate::policy::{ServedPolicy, ViewHistory};

/// openpi's close reason after an error frame.
pub const ERROR_CLOSE_REASON: &str = "Internal server error. Traceback included in previous frame.";

#[derive(Clone, Debug)]
pub struct ServerConfig {
    /// Seed of each connection's flow-matching noise: the same requests on a new
    /// connection give the same actions.
    pub seed: u64,
    /// Connections served at once; more are answered `503`.
    pub max_connections: usize,
}

impl Default for ServerConfig {
    fn default() -> Self {
        ServerConfig { seed: 0, max_connections: 32 }
    }
}

/// Serve `policy` on `listener` until the process ends; `log` receives one line per event.
pub fn serve(
    listener: TcpListener,
    policy: ServedPolicy,
    config: ServerConfig,
    log: impl Fn(&str) + Send + Sync + 'static,
) -> std::io::Result<()> {
    let policy = Arc::new(Mutex::new(policy));
    let log = Arc::new(log);
    let active = Arc::new(AtomicUsize::new(0));
    for stream in listener.incoming() {
        let mut stream = match stream {
            Ok(s) => s,
            Err(e) => {
                log(&format!("accept failed: {e}"));
                continue;
            }
        };
        if active.load(Ordering::SeqCst) >= config.max_connections {
            let _ = stream.write_all(b"HTTP/1.1 503 Service Unavailable\r\nContent-Length: 0\r\n\r\n");
            continue;
        }
        active.fetch_add(1, Ordering::SeqCst);
        let (policy, log, active, config) = (policy.clone(), log.clone(), active.clone(), config.clone());
        std::thread::spawn(move || {
            let peer = stream.peer_addr().map(|a| a.to_string()).unwrap_or_else(|_| "?".into());
            match handle(stream, &policy, &config) {
                Ok(Some(n)) => log(&format!("{peer}: closed after {n} requests")),
                Ok(None) => log(&format!("{peer}: health check")),
                Err(e) => log(&format!("{peer}: {e}")),
            }
            active.fetch_sub(1, Ordering::SeqCst);
        });
    }
    Ok(())
}

/// A plain `GET /healthz` (no websocket upgrade)?
fn is_health_check(stream: &TcpStream) -> std::io::Result<bool> {
    let mut head = [0u8; 1024];
    let n = stream.peek(&mut head)?;
    let text = String::from_utf8_lossy(&head[..n]).to_ascii_lowercase();
    Ok(text.starts_with("get /healthz") && !text.contains("upgrade: websocket"))
}

/// Why a connection ended in error.
#[derive(Debug, thiserror::Error)]
enum ConnectionError {
    #[error(transparent)]
    Io(#[from] std::io::Error),
    #[error("websocket handshake: {0}")]
    Handshake(String),
    #[error(transparent)]
    Websocket(#[from] tungstenite::Error),
    #[error("client sent text")]
    Text,
    #[error("request {number}: {reason}")]
    Request { number: usize, reason: String },
}

fn handle(
    mut stream: TcpStream,
    policy: &Mutex<ServedPolicy>,
    config: &ServerConfig,
) -> Result<Option<usize>, ConnectionError> {
    stream.set_nodelay(true).ok();
    // A peer that connects and never speaks must not hold a connection slot forever.
    stream.set_read_timeout(Some(std::time::Duration::from_secs(10))).ok();
    if is_health_check(&stream)? {
        let mut sink = [0u8; 1024];
        let _ = stream.read(&mut sink);
        stream.write_all(b"HTTP/1.1 200 OK\r\nContent-Length: 3\r\n\r\nOK\n")?;
        return Ok(None);
    }
    let mut ws = tungstenite::accept(stream).map_err(|e| ConnectionError::Handshake(e.to_string()))?;
    // Robots may pause between requests for as long as they like.
    ws.get_ref().set_read_timeout(None).ok();
    let metadata = policy.lock().unwrap_or_else(|e| e.into_inner()).metadata();
    ws.send(Message::binary(pack(&metadata)))?;
    let mut rng = ChaCha8Rng::seed_from_u64(config.seed);
    let mut history = ViewHistory::new();
    let mut requests = 0usize;
    let mut previous_total: Option<f64> = None;
    loop {
        let message = match ws.read() {
            Ok(m) => m,
            Err(tungstenite::Error::ConnectionClosed | tungstenite::Error::AlreadyClosed) => {
                return Ok(Some(requests))
            }
            Err(tungstenite::Error::Protocol(
                tungstenite::error::ProtocolError::ResetWithoutClosingHandshake,
            )) => return Ok(Some(requests)),
            Err(e) => return Err(e.into()),
        };
        let started = Instant::now();
        let bytes = match message {
            Message::Binary(b) => b,
            Message::Close(_) => return Ok(Some(requests)),
            Message::Ping(_) | Message::Pong(_) | Message::Frame(_) => continue,
            Message::Text(_) => {
                fail(&mut ws, "expected a binary msgpack frame, got text")?;
                return Err(ConnectionError::Text);
            }
        };
        let result = unpack(&bytes).map_err(|e| e.to_string()).and_then(|obs| {
            let infer_started = Instant::now();
            let (shape, actions) = policy
                .lock()
                .unwrap_or_else(|e| e.into_inner())
                .infer(&obs, &mut history, &mut rng)
                .map_err(|e| e.0)?;
            Ok((shape, actions, infer_started.elapsed().as_secs_f64() * 1e3))
        });
        match result {
            Ok((shape, actions, infer_ms)) => {
                let mut timing = vec![("infer_ms", Value::F64(infer_ms))];
                if let Some(p) = previous_total {
                    timing.push(("prev_total_ms", Value::F64(p)));
                }
                let reply = map(vec![
                    ("actions", NdArray::f32_value(&shape, &actions)),
                    ("server_timing", map(timing)),
                ]);
                ws.send(Message::binary(pack(&reply)))?;
                requests += 1;
                previous_total = Some(started.elapsed().as_secs_f64() * 1e3);
            }
            Err(reason) => {
                fail(&mut ws, &reason)?;
                return Err(ConnectionError::Request { number: requests + 1, reason });
            }
        }
    }
}

fn fail(ws: &mut tungstenite::WebSocket<TcpStream>, reason: &str) -> Result<(), ConnectionError> {
    ws.send(Message::text(format!("robofl serve: {reason}")))?;
    let frame = CloseFrame { code: CloseCode::Error, reason: ERROR_CLOSE_REASON.into() };
    ws.close(Some(frame))?;
    // Drain until the client acknowledges the close.
    while ws.read().is_ok() {}
    Ok(())
}
