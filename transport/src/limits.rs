//! A bound on the connections a server holds open at once. Every accepted connection carries a
//! permit of one semaphore; beyond the bound a new connection is closed at once (and counted in
//! `legnav_connections_refused_total{server}`), so a flood of idle connections cannot take a
//! role's file descriptors and memory. The gRPC servers (`incoming`) and the `/metrics` HTTP
//! server (`Limited`) use it.

use std::io;
use std::pin::Pin;
use std::sync::Arc;
use std::task::{Context, Poll};

use tokio::io::{AsyncRead, AsyncWrite, ReadBuf};
use tokio::net::{TcpListener, TcpStream};
use tokio::sync::{OwnedSemaphorePermit, Semaphore};
use tokio_stream::Stream;

/// A connection that holds one of its server's permits until it is dropped.
pub struct LimitedStream {
    inner: TcpStream,
    _permit: OwnedSemaphorePermit,
}

impl LimitedStream {
    pub fn get_ref(&self) -> &TcpStream {
        &self.inner
    }
}

impl AsyncRead for LimitedStream {
    fn poll_read(
        mut self: Pin<&mut Self>,
        cx: &mut Context<'_>,
        buf: &mut ReadBuf<'_>,
    ) -> Poll<io::Result<()>> {
        Pin::new(&mut self.inner).poll_read(cx, buf)
    }
}

impl AsyncWrite for LimitedStream {
    fn poll_write(mut self: Pin<&mut Self>, cx: &mut Context<'_>, buf: &[u8]) -> Poll<io::Result<usize>> {
        Pin::new(&mut self.inner).poll_write(cx, buf)
    }

    fn poll_flush(mut self: Pin<&mut Self>, cx: &mut Context<'_>) -> Poll<io::Result<()>> {
        Pin::new(&mut self.inner).poll_flush(cx)
    }

    fn poll_shutdown(mut self: Pin<&mut Self>, cx: &mut Context<'_>) -> Poll<io::Result<()>> {
        Pin::new(&mut self.inner).poll_shutdown(cx)
    }

    fn poll_write_vectored(
        mut self: Pin<&mut Self>,
        cx: &mut Context<'_>,
        bufs: &[io::IoSlice<'_>],
    ) -> Poll<io::Result<usize>> {
        Pin::new(&mut self.inner).poll_write_vectored(cx, bufs)
    }

    fn is_write_vectored(&self) -> bool {
        self.inner.is_write_vectored()
    }
}

impl tonic::transport::server::Connected for LimitedStream {
    type ConnectInfo = tonic::transport::server::TcpConnectInfo;

    fn connect_info(&self) -> Self::ConnectInfo {
        self.inner.connect_info()
    }
}

/// A listener that holds at most `max` connections open: over the bound, new connections are
/// closed as they come.
pub struct Limited {
    listener: TcpListener,
    permits: Arc<Semaphore>,
    max: usize,
    server: &'static str,
}

impl Limited {
    pub fn new(listener: TcpListener, max: usize, server: &'static str) -> Self {
        Self { listener, permits: Arc::new(Semaphore::new(max)), max, server }
    }

    /// The next connection under the bound. A failed accept (the peer gave up, or descriptors
    /// ran out for a moment) ends no server: it is logged, and the next one is accepted.
    pub async fn accept(&mut self) -> (LimitedStream, std::net::SocketAddr) {
        loop {
            match self.listener.accept().await {
                Ok((stream, addr)) => {
                    if let Some(permit) = self.admit() {
                        return (LimitedStream { inner: stream, _permit: permit }, addr);
                    }
                }
                Err(e) => {
                    tracing::debug!(server = self.server, error = %e, "accept failed");
                    // Out of descriptors: give the open connections a moment to finish.
                    tokio::time::sleep(std::time::Duration::from_millis(50)).await;
                }
            }
        }
    }

    /// The permit for a new connection, or `None` (counted and logged) when the server is full.
    fn admit(&self) -> Option<OwnedSemaphorePermit> {
        match self.permits.clone().try_acquire_owned() {
            Ok(permit) => Some(permit),
            Err(_) => {
                metrics::counter!("legnav_connections_refused_total", "server" => self.server).increment(1);
                tracing::warn!(
                    server = self.server,
                    max = self.max,
                    "connection refused: the server holds its maximum of connections"
                );
                None
            }
        }
    }

    pub fn local_addr(&self) -> io::Result<std::net::SocketAddr> {
        self.listener.local_addr()
    }
}

/// The connections of a gRPC server's listener, at most `max` open at once, with TCP_NODELAY
/// (Nagle's algorithm holding back the small acks adds about 40 ms to every chunk's round trip).
pub fn incoming(
    listener: TcpListener,
    max: usize,
    server: &'static str,
) -> impl Stream<Item = io::Result<LimitedStream>> + Send + 'static {
    futures_util::stream::unfold(Limited::new(listener, max, server), |mut limited| async move {
        let (stream, _) = limited.accept().await;
        // Best effort: a socket that refuses the option still works, only slower.
        let _ = stream.inner.set_nodelay(true);
        Some((Ok(stream), limited))
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use tokio::io::AsyncReadExt;

    /// Two connections are held; the third is closed at once; once one of the two goes, a new
    /// one is admitted again.
    #[tokio::test]
    async fn connections_beyond_the_bound_are_closed_and_freed_permits_return() {
        let listener = TcpListener::bind("127.0.0.1:0").await.expect("bind");
        let addr = listener.local_addr().expect("addr");
        let mut limited = Limited::new(listener, 2, "test");
        let (refused_tx, refused_rx) = tokio::sync::oneshot::channel::<()>();
        let server = tokio::spawn(async move {
            let mut held = vec![limited.accept().await.0, limited.accept().await.0];
            // The third connection is closed inside this accept, which then waits on; once the
            // client has seen it closed, one held connection goes and the fourth gets in.
            let next = tokio::spawn(async move { limited.accept().await.0 });
            refused_rx.await.expect("the client saw the third closed");
            held.pop();
            (held, next.await.expect("accept task"))
        });
        let first = TcpStream::connect(addr).await.expect("first");
        let second = TcpStream::connect(addr).await.expect("second");
        let mut third = TcpStream::connect(addr).await.expect("the kernel accepts the third");
        let mut byte = [0u8; 1];
        let read = tokio::time::timeout(std::time::Duration::from_secs(10), third.read(&mut byte)).await;
        assert!(matches!(read, Ok(Ok(0)) | Ok(Err(_))), "the third connection was not closed: {read:?}");
        refused_tx.send(()).expect("server waiting");
        let fourth = TcpStream::connect(addr).await.expect("fourth");
        let (held, admitted) = tokio::time::timeout(std::time::Duration::from_secs(10), server)
            .await
            .expect("the fourth connection was admitted")
            .expect("server task");
        assert_eq!(held.len(), 1);
        assert_eq!(admitted.get_ref().peer_addr().expect("peer"), fourth.local_addr().expect("local"));
        drop((first, second));
    }
}
