//! The websocket loop of openpi's `WebsocketPolicyServer`: on connect, one binary frame
//! with the metadata; then, per binary frame holding an observation, one binary frame
//! holding `{"actions": array(H, action_dim), "server_timing": {...}}`. A request that
//! fails is answered as openpi does: a text frame with the error, then a close frame with
//! code 1011. `GET /healthz` answers `200 OK` however many sessions are open.
//!
//! Requests of concurrent sessions are answered together ([`crate::batching`]); each
//! reply's `server_timing` says how long it queued, how long its batch's forward took
//! and how many requests that forward answered.
//!
//! Limits (see [`ServerConfig`]): a bounded number of connections may be in their HTTP
//! upgrade at once, each for a bounded time; a bounded number of sessions at once (more
//! are answered `503`); a session idle too long is closed with code 1001; a frame over
//! the size limit is answered with the reason and close code 1009.

use std::io::{Read, Write};
use std::net::{TcpListener, TcpStream};
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rmpv::Value;
use tungstenite::protocol::frame::coding::CloseCode;
use tungstenite::protocol::{CloseFrame, WebSocketConfig};
use tungstenite::Message;

use crate::batching::{BatchConfig, InferenceQueue};
use crate::msgpack_numpy::{map, pack, unpack, NdArray};
use crate::policy::ServedPolicy;
use crate::request::{RequestReader, ViewHistory};

/// openpi's close reason after an error frame.
pub const ERROR_CLOSE_REASON: &str = "Internal server error. Traceback included in previous frame.";

#[derive(Clone, Debug)]
pub struct ServerConfig {
    /// Seed of each connection's flow-matching noise: the same requests on a new
    /// connection give the same actions.
    pub seed: u64,
    /// Websocket sessions served at once; a further upgrade is answered `503`.
    pub max_connections: usize,
    /// Connections still in their HTTP upgrade (or health check) at once; more are closed
    /// unanswered. Strangers that connect and stay silent cannot take the sessions'
    /// slots.
    pub max_handshakes: usize,
    /// A peer must finish its HTTP upgrade (or health check) within this time.
    pub handshake_timeout: Duration,
    /// A session with no request for this long is closed (`None`: never).
    pub idle_timeout: Option<Duration>,
    /// Largest frame (and message) a client may send; a larger one is answered with the
    /// reason and close code 1009.
    pub max_frame_bytes: usize,
    /// How concurrent requests are gathered into one forward.
    pub batch: BatchConfig,
}

impl Default for ServerConfig {
    fn default() -> Self {
        ServerConfig {
            seed: 0,
            max_connections: 32,
            max_handshakes: 64,
            handshake_timeout: Duration::from_secs(5),
            idle_timeout: Some(Duration::from_secs(600)),
            max_frame_bytes: 16 << 20,
            batch: BatchConfig::default(),
        }
    }
}

/// A counter slot held for as long as the guard lives.
struct Slot(Arc<AtomicUsize>);

impl Slot {
    /// Take one of `cap` slots of `counter`, if one is free.
    fn take(counter: &Arc<AtomicUsize>, cap: usize) -> Option<Slot> {
        counter
            .fetch_update(Ordering::SeqCst, Ordering::SeqCst, |n| (n < cap).then_some(n + 1))
            .ok()
            .map(|_| Slot(counter.clone()))
    }
}

impl Drop for Slot {
    fn drop(&mut self) {
        self.0.fetch_sub(1, Ordering::SeqCst);
    }
}

/// Serve `policy` on `listener` until the process ends; `log` receives one line per event.
pub fn serve(
    listener: TcpListener,
    policy: ServedPolicy,
    config: ServerConfig,
    log: impl Fn(&str) + Send + Sync + 'static,
) -> std::io::Result<()> {
    let log = Arc::new(log);
    let (sessions, handshakes) = (Arc::new(AtomicUsize::new(0)), Arc::new(AtomicUsize::new(0)));
    let served = Arc::new(Served {
        metadata: policy.metadata(),
        reader: policy.reader(),
        queue: InferenceQueue::start(policy, config.batch.clone(), sessions.clone()),
    });
    for stream in listener.incoming() {
        let stream = match stream {
            Ok(s) => s,
            Err(e) => {
                log(&format!("accept failed: {e}"));
                continue;
            }
        };
        // Dropping the stream closes it: past the cap a stranger gets nothing, not a thread.
        let Some(handshake) = Slot::take(&handshakes, config.max_handshakes) else { continue };
        let (served, log, sessions, config) = (served.clone(), log.clone(), sessions.clone(), config.clone());
        std::thread::spawn(move || {
            let peer = stream.peer_addr().map(|a| a.to_string()).unwrap_or_else(|_| "?".into());
            match handle(stream, handshake, &sessions, &served, &config) {
                Ok(Outcome::Closed(n)) => log(&format!("{peer}: closed after {n} requests")),
                Ok(Outcome::Idle(n)) => log(&format!("{peer}: closed after {n} requests, idle too long")),
                Ok(Outcome::Health) => log(&format!("{peer}: health check")),
                Ok(Outcome::Full) => {
                    log(&format!("{peer}: refused, {} sessions open", config.max_connections))
                }
                Err(e) => log(&format!("{peer}: {e}")),
            }
        });
    }
    Ok(())
}

/// What every connection shares: the policy's metadata frame, its request reader and the
/// door to its inference threads.
struct Served {
    metadata: Value,
    reader: RequestReader,
    queue: InferenceQueue,
}

/// How a connection ended without error.
enum Outcome {
    Health,
    Full,
    Closed(usize),
    Idle(usize),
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
    handshake: Slot,
    sessions: &Arc<AtomicUsize>,
    served: &Served,
    config: &ServerConfig,
) -> Result<Outcome, ConnectionError> {
    stream.set_nodelay(true).ok();
    // A peer that connects and never speaks must not hold even a handshake slot for long.
    stream.set_read_timeout(Some(config.handshake_timeout)).ok();
    stream.set_write_timeout(Some(config.handshake_timeout)).ok();
    // Liveness is answered whatever the load: it takes no session slot.
    if is_health_check(&stream)? {
        let mut sink = [0u8; 1024];
        let _ = stream.read(&mut sink);
        stream.write_all(b"HTTP/1.1 200 OK\r\nContent-Length: 3\r\n\r\nOK\n")?;
        return Ok(Outcome::Health);
    }
    let Some(_session) = Slot::take(sessions, config.max_connections) else {
        let _ = stream.write_all(b"HTTP/1.1 503 Service Unavailable\r\nContent-Length: 0\r\n\r\n");
        return Ok(Outcome::Full);
    };
    let ws_config = WebSocketConfig::default()
        .max_message_size(Some(config.max_frame_bytes))
        .max_frame_size(Some(config.max_frame_bytes));
    let mut ws = tungstenite::accept_with_config(stream, Some(ws_config))
        .map_err(|e| ConnectionError::Handshake(e.to_string()))?;
    drop(handshake);
    // Robots may pause between requests, but not forever.
    ws.get_ref().set_read_timeout(config.idle_timeout).ok();
    ws.get_ref().set_write_timeout(None).ok();
    ws.send(Message::binary(pack(&served.metadata)))?;
    let mut rng = Some(ChaCha8Rng::seed_from_u64(config.seed));
    let mut history = ViewHistory::new();
    let mut requests = 0usize;
    let mut previous_total: Option<f64> = None;
    loop {
        let message = match ws.read() {
            Ok(m) => m,
            Err(tungstenite::Error::ConnectionClosed | tungstenite::Error::AlreadyClosed) => {
                return Ok(Outcome::Closed(requests))
            }
            Err(tungstenite::Error::Protocol(
                tungstenite::error::ProtocolError::ResetWithoutClosingHandshake,
            )) => return Ok(Outcome::Closed(requests)),
            Err(tungstenite::Error::Io(e))
                if matches!(e.kind(), std::io::ErrorKind::WouldBlock | std::io::ErrorKind::TimedOut) =>
            {
                let idle = config.idle_timeout.map_or(0, |d| d.as_secs());
                close(&mut ws, CloseCode::Away, &format!("no request for {idle} s; reconnect to continue"))?;
                return Ok(Outcome::Idle(requests));
            }
            Err(tungstenite::Error::Capacity(e)) => {
                let reason = format!("{e}; frames are at most {} bytes", config.max_frame_bytes);
                let _ = ws.send(Message::text(format!("robofl serve: {reason}")));
                close(&mut ws, CloseCode::Size, "frame too large")?;
                return Err(ConnectionError::Request { number: requests + 1, reason });
            }
            Err(e) => return Err(e.into()),
        };
        let started = Instant::now();
        let bytes = match message {
            Message::Binary(b) => b,
            Message::Close(_) => return Ok(Outcome::Closed(requests)),
            Message::Ping(_) | Message::Pong(_) | Message::Frame(_) => continue,
            Message::Text(_) => {
                fail(&mut ws, "expected a binary msgpack frame, got text")?;
                return Err(ConnectionError::Text);
            }
        };
        let result = unpack(&bytes).map_err(|e| e.to_string()).and_then(|obs| {
            let request = served.reader.read(&obs, &mut history).map_err(|e| e.0)?;
            let generator = rng.take().ok_or("the connection's noise generator was lost")?;
            let answer = served.queue.infer(request, generator).map_err(|e| e.0)?;
            rng = Some(answer.rng);
            let (shape, actions) = answer.result.map_err(|e| e.0)?;
            Ok((shape, actions, answer.queue_ms, answer.infer_ms, answer.batch_size))
        });
        match result {
            Ok((shape, actions, queue_ms, infer_ms, batch_size)) => {
                // Time spent waiting for other requests' inference is queueing, not
                // inference: reported apart.
                let mut timing = vec![
                    ("infer_ms", Value::F64(infer_ms)),
                    ("queue_ms", Value::F64(queue_ms)),
                    ("batch_size", Value::from(batch_size as u64)),
                ];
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

/// A close frame with `code` and `reason`, then wait (briefly) for the client's.
fn close(
    ws: &mut tungstenite::WebSocket<TcpStream>,
    code: CloseCode,
    reason: &str,
) -> Result<(), ConnectionError> {
    ws.get_ref().set_read_timeout(Some(Duration::from_secs(2))).ok();
    ws.close(Some(CloseFrame { code, reason: reason.to_string().into() }))?;
    while ws.read().is_ok() {}
    Ok(())
}

fn fail(ws: &mut tungstenite::WebSocket<TcpStream>, reason: &str) -> Result<(), ConnectionError> {
    ws.send(Message::text(format!("robofl serve: {reason}")))?;
    close(ws, CloseCode::Error, ERROR_CLOSE_REASON)
}
