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
