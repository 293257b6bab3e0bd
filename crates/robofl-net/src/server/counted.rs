//! Byte counting: every accepted TCP connection wrapped so that what a round really
//! costs on the wire (TLS, HTTP/2, protobuf and payload) shows on `/metrics`.

use std::pin::Pin;
use std::sync::Arc;
use std::task::{Context, Poll};

use tokio::io::{AsyncRead, AsyncWrite, ReadBuf};
use tokio_stream::Stream;
use tonic::transport::server::{Connected, TcpConnectInfo};

use crate::metrics::{DirectionLabel, Metrics};

/// A TCP connection whose bytes in and out are counted in the server's metrics (what a
/// round really costs on the wire: TLS, HTTP/2, protobuf and payload).
pub struct CountedStream {
    inner: tokio::net::TcpStream,
    metrics: Arc<Metrics>,
}

impl CountedStream {
    pub fn new(inner: tokio::net::TcpStream, metrics: Arc<Metrics>) -> Self {
        CountedStream { inner, metrics }
    }

    fn count(&self, direction: &str, n: usize) {
        self.metrics
            .wire_bytes
            .get_or_create(&DirectionLabel { direction: direction.into() })
            .inc_by(n as u64);
    }
}

impl Connected for CountedStream {
    type ConnectInfo = TcpConnectInfo;
    fn connect_info(&self) -> TcpConnectInfo {
        self.inner.connect_info()
    }
}

impl AsyncRead for CountedStream {
    fn poll_read(
        mut self: Pin<&mut Self>,
        cx: &mut Context<'_>,
        buf: &mut ReadBuf<'_>,
    ) -> Poll<std::io::Result<()>> {
        let before = buf.filled().len();
        let poll = Pin::new(&mut self.inner).poll_read(cx, buf);
        let n = buf.filled().len() - before;
        if n > 0 {
            self.count("in", n);
        }
        poll
    }
}

impl AsyncWrite for CountedStream {
    fn poll_write(
        mut self: Pin<&mut Self>,
        cx: &mut Context<'_>,
        data: &[u8],
    ) -> Poll<std::io::Result<usize>> {
        let poll = Pin::new(&mut self.inner).poll_write(cx, data);
        if let Poll::Ready(Ok(n)) = &poll {
            self.count("out", *n);
        }
        poll
    }

    fn poll_flush(mut self: Pin<&mut Self>, cx: &mut Context<'_>) -> Poll<std::io::Result<()>> {
        Pin::new(&mut self.inner).poll_flush(cx)
    }

    fn poll_shutdown(mut self: Pin<&mut Self>, cx: &mut Context<'_>) -> Poll<std::io::Result<()>> {
        Pin::new(&mut self.inner).poll_shutdown(cx)
    }
}

/// The connections accepted on `listener`, counted.
pub fn counted_incoming(
    listener: tokio::net::TcpListener,
    metrics: Arc<Metrics>,
) -> impl Stream<Item = std::io::Result<CountedStream>> {
    use tokio_stream::StreamExt;
    tokio_stream::wrappers::TcpListenerStream::new(listener)
        .map(move |s| s.map(|s| CountedStream::new(s, metrics.clone())))
}

/// How long, and how many at once, connections may take to become TLS sessions.
#[derive(Clone, Copy, Debug)]
pub struct HandshakeLimits {
    pub timeout: std::time::Duration,
    /// Connections in their handshake at once; past it a new one is closed at once.
    pub max_pending: usize,
}

/// The TLS sessions of the connections accepted on `listener`, counted. Each handshake
/// runs in its own task under `limits`: a peer that never starts (or never finishes) its
/// handshake is dropped after the timeout, at most `max_pending` handshakes run at once,
/// and every connection that does not become a session is logged and counted on
/// `/metrics` by reason.
pub fn tls_incoming(
    listener: tokio::net::TcpListener,
    acceptor: tokio_rustls::TlsAcceptor,
    metrics: Arc<Metrics>,
    limits: HandshakeLimits,
) -> impl Stream<Item = std::io::Result<tokio_rustls::server::TlsStream<CountedStream>>> {
    let (sessions, incoming) = tokio::sync::mpsc::channel(16);
    let pending = Arc::new(tokio::sync::Semaphore::new(limits.max_pending));
    tokio::spawn(async move {
        loop {
            let (tcp, peer) = match listener.accept().await {
                Ok(c) => c,
                Err(e) => {
                    // Out of descriptors, most likely: back off instead of spinning.
                    tracing::warn!(error = %e, "accept failed");
                    tokio::time::sleep(std::time::Duration::from_millis(50)).await;
                    continue;
                }
            };
            let Ok(permit) = pending.clone().try_acquire_owned() else {
                tracing::warn!(%peer, limit = limits.max_pending, "too many TLS handshakes in progress; connection closed");
                metrics.handshake_failed("capacity");
                continue;
            };
            let (acceptor, metrics, sessions) = (acceptor.clone(), metrics.clone(), sessions.clone());
            tokio::spawn(async move {
                let handshake = acceptor.accept(CountedStream::new(tcp, metrics.clone()));
                match tokio::time::timeout(limits.timeout, handshake).await {
                    Ok(Ok(tls)) => {
                        drop(permit);
                        let _ = sessions.send(Ok(tls)).await;
                    }
                    Ok(Err(e)) => {
                        tracing::warn!(%peer, error = %e, "TLS handshake refused");
                        metrics.handshake_failed("refused");
                    }
                    Err(_) => {
                        tracing::warn!(%peer, timeout_s = limits.timeout.as_secs_f64(), "TLS handshake timed out");
                        metrics.handshake_failed("timeout");
                    }
                }
            });
        }
    });
    tokio_stream::wrappers::ReceiverStream::new(incoming)
}
