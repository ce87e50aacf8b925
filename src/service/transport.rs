//! The gRPC port's connections, before HTTP/2: a cap on open connections and a handshake
//! deadline.
//!
//! - **Connection cap** (`transport.max_connections`): a connection accepted past the cap is
//!   closed at once (counted in `dap_connections_refused_total{reason="limit"}`); the ones open
//!   keep being served.
//! - **Handshake deadline** (`transport.handshake_timeout_s`): from the TCP accept, a connection
//!   must finish its TLS handshake (when TLS is on) and send the HTTP/2 connection preface and
//!   the header of its first SETTINGS frame (33 bytes) within this time, or it is closed
//!   (`reason="handshake_timeout"`, or `"tls"` for a failed handshake). hyper itself waits for the
//!   preface forever, and tonic's own TLS timeout covers only TLS.
//!
//! After the preface, a connection that stalls (a partial frame, or a peer that vanished) is
//! closed by HTTP/2 keepalive: the server pings every `http2_keepalive_interval_s`, idle or not,
//! and closes a connection whose ping goes unanswered for `http2_keepalive_timeout_s`.
//!
//! TLS is terminated here (rustls with ring, the same library tonic uses), so that the deadline
//! counts the bytes of the HTTP/2 preface itself; requests still see the peer address and
//! certificates through tonic's `TlsConnectInfo`.
use std::future::Future;
use std::io;
use std::pin::Pin;
use std::sync::Arc;
use std::task::{Context, Poll};
use std::time::Duration;

use prometheus::{IntCounter, IntGauge};
use tokio::io::{AsyncRead, AsyncWrite, ReadBuf};
use tokio::net::{TcpListener, TcpStream};
use tokio::sync::{mpsc, OwnedSemaphorePermit, Semaphore};
use tokio::time::{Instant, Sleep};
use tokio_stream::wrappers::ReceiverStream;
use tonic::transport::server::Connected;

use crate::metrics::Metrics;

/// The HTTP/2 client connection preface (24 bytes) and the 9-byte header of the SETTINGS frame
/// that must follow it (RFC 9113 §3.4).
pub const PREFACE_BYTES: usize = 33;

/// What the accept loop enforces.
#[derive(Debug, Clone, Copy)]
pub struct ConnectionLimits {
    pub max_connections: usize,
    pub handshake_timeout: Duration,
    pub tcp_keepalive: Duration,
}

/// One accepted connection: the stream (TCP, or TLS over TCP), its slot under the cap, and the
/// deadline for the HTTP/2 preface until it has arrived.
pub struct Conn<IO> {
    io: IO,
    read: usize,
    deadline: Option<Pin<Box<Sleep>>>,
    /// `dap_connections_refused_total{reason="handshake_timeout"}`.
    timed_out: IntCounter,
    _slot: Slot,
}

/// Holds one of `max_connections` and counts in `dap_open_connections` while the connection
/// lives.
struct Slot {
    _permit: OwnedSemaphorePermit,
    open: IntGauge,
}

impl Drop for Slot {
    fn drop(&mut self) {
        self.open.dec();
    }
}

impl<IO: AsyncRead + Unpin> AsyncRead for Conn<IO> {
    fn poll_read(self: Pin<&mut Self>, cx: &mut Context<'_>, buf: &mut ReadBuf<'_>) -> Poll<io::Result<()>> {
        let this = self.get_mut();
        let before = buf.filled().len();
        match Pin::new(&mut this.io).poll_read(cx, buf) {
            Poll::Ready(Ok(())) => {
                this.read += buf.filled().len() - before;
                if this.read >= PREFACE_BYTES {
                    this.deadline = None;
                }
                Poll::Ready(Ok(()))
            }
            // Polling the timer registers its waker too, so a silent peer still wakes the read.
            Poll::Pending if this.deadline.as_mut().is_some_and(|d| d.as_mut().poll(cx).is_ready()) => {
                this.deadline = None;
                this.timed_out.inc();
                tracing::debug!("connection closed: no HTTP/2 preface within transport.handshake_timeout_s");
                Poll::Ready(Err(io::Error::new(
                    io::ErrorKind::TimedOut,
                    "no HTTP/2 connection preface within transport.handshake_timeout_s",
                )))
            }
            other => other,
        }
    }
}

impl<IO: AsyncWrite + Unpin> AsyncWrite for Conn<IO> {
    fn poll_write(self: Pin<&mut Self>, cx: &mut Context<'_>, buf: &[u8]) -> Poll<io::Result<usize>> {
        Pin::new(&mut self.get_mut().io).poll_write(cx, buf)
    }
    fn poll_flush(self: Pin<&mut Self>, cx: &mut Context<'_>) -> Poll<io::Result<()>> {
        Pin::new(&mut self.get_mut().io).poll_flush(cx)
    }
    fn poll_shutdown(self: Pin<&mut Self>, cx: &mut Context<'_>) -> Poll<io::Result<()>> {
        Pin::new(&mut self.get_mut().io).poll_shutdown(cx)
    }
    fn poll_write_vectored(
        self: Pin<&mut Self>,
        cx: &mut Context<'_>,
        bufs: &[io::IoSlice<'_>],
    ) -> Poll<io::Result<usize>> {
        Pin::new(&mut self.get_mut().io).poll_write_vectored(cx, bufs)
    }
    fn is_write_vectored(&self) -> bool {
        self.io.is_write_vectored()
    }
}

impl<IO: Connected> Connected for Conn<IO> {
    type ConnectInfo = IO::ConnectInfo;
    fn connect_info(&self) -> Self::ConnectInfo {
        self.io.connect_info()
    }
}

/// Accepts connections on `listener` under `limits`, upgrades each with `upgrade` (TLS, or
/// nothing) in its own task, and yields them to the server. The loop ends, and the listener
/// closes, when the server drops the stream (at shutdown).
pub fn incoming<IO, F, Fut>(
    listener: TcpListener,
    limits: ConnectionLimits,
    metrics: Arc<Metrics>,
    upgrade: F,
) -> ReceiverStream<io::Result<Conn<IO>>>
where
    IO: Send + 'static,
    F: Fn(TcpStream) -> Fut + Send + 'static,
    Fut: Future<Output = io::Result<IO>> + Send + 'static,
{
    let (tx, rx) = mpsc::channel::<io::Result<Conn<IO>>>(64);
    let slots = Arc::new(Semaphore::new(limits.max_connections));
    tokio::spawn(async move {
        loop {
            let accepted = tokio::select! {
                r = listener.accept() => r,
                _ = tx.closed() => break,
            };
            let (tcp, peer) = match accepted {
                Ok(x) => x,
                Err(e) => {
                    // Out of file descriptors and the like: back off instead of spinning.
                    tracing::warn!(error = %e, "accept failed");
                    tokio::time::sleep(Duration::from_millis(50)).await;
                    continue;
                }
            };
            let Ok(permit) = slots.clone().try_acquire_owned() else {
                metrics.connections_refused.with_label_values(&["limit"]).inc();
                tracing::debug!(%peer, max = limits.max_connections, "connection refused: transport.max_connections reached");
                drop(tcp);
                continue;
            };
            let _ = tcp.set_nodelay(true);
            let ka = socket2::TcpKeepalive::new().with_time(limits.tcp_keepalive);
            let _ = socket2::SockRef::from(&tcp).set_tcp_keepalive(&ka);
            metrics.open_connections.inc();
            let slot = Slot { _permit: permit, open: metrics.open_connections.clone() };
            let deadline = Instant::now() + limits.handshake_timeout;
            let (up, tx, m) = (upgrade(tcp), tx.clone(), metrics.clone());
            tokio::spawn(async move {
                let reason = match tokio::time::timeout_at(deadline, up).await {
                    Ok(Ok(io)) => {
                        let conn = Conn {
                            io,
                            read: 0,
                            deadline: Some(Box::pin(tokio::time::sleep_until(deadline))),
                            timed_out: m.connections_refused.with_label_values(&["handshake_timeout"]),
                            _slot: slot,
                        };
                        let _ = tx.send(Ok(conn)).await;
                        return;
                    }
                    Ok(Err(e)) => {
                        tracing::debug!(%peer, error = %e, "TLS handshake failed");
                        "tls"
                    }
                    Err(_) => {
                        tracing::debug!(%peer, "connection closed: no handshake within transport.handshake_timeout_s");
                        "handshake_timeout"
                    }
                };
                m.connections_refused.with_label_values(&[reason]).inc();
            });
        }
    });
    ReceiverStream::new(rx)
}
