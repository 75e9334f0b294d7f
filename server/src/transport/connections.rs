//! Accepting connections within limits: at most `max_connections` open per listener
//! (past it the listener stops accepting, so waiting clients cost the kernel's backlog, not
//! our file descriptors), TCP_NODELAY on each, and for HTTP the header-read timeout that
//! closes half-sent requests and idle keep-alive connections. The peer address travels with
//! every request: the front door takes the client's address from it (or, from a trusted
//! proxy, from the address it forwarded) for failed-auth throttling. Bodies are read under
//! the front door's deadline (`body_guard`), not here.
use axum::Router;
use axum::extract::ConnectInfo;
use hyper_util::rt::{TokioExecutor, TokioIo, TokioTimer};
use std::net::SocketAddr;
use std::pin::Pin;
use std::sync::Arc;
use std::task::{Context, Poll};
use std::time::Duration;
use tokio::io::{AsyncRead, AsyncWrite, ReadBuf};
use tokio::net::{TcpListener, TcpStream};
use tokio::sync::{OwnedSemaphorePermit, Semaphore};
use tokio_util::sync::CancellationToken;
use tokio_util::task::TaskTracker;

/// The HTTP listener's connection settings.
#[derive(Debug, Clone, Copy)]
pub struct HttpConnections {
    pub max_connections: usize,
    pub header_read_timeout: Duration,
    pub keepalive_interval: Duration,
    pub keepalive_timeout: Duration,
}

/// Accepts the next connection once fewer than the cap are open; `None` when `stop` fires.
/// Accept errors (out of file descriptors, a reset before accept) are logged and retried
/// after a pause rather than ending the listener.
async fn accept(
    listener: &TcpListener,
    permits: &Arc<Semaphore>,
    stop: &CancellationToken,
) -> Option<(TcpStream, SocketAddr, OwnedSemaphorePermit)> {
    loop {
        let permit = tokio::select! {
            p = permits.clone().acquire_owned() => p.ok()?,
            () = stop.cancelled() => return None,
        };
        let accepted = tokio::select! {
            r = listener.accept() => r,
            () = stop.cancelled() => return None,
        };
        match accepted {
            Ok((tcp, peer)) => {
                if let Err(e) = tcp.set_nodelay(true) {
                    tracing::debug!(error = %e, "TCP_NODELAY not set");
                }
                return Some((tcp, peer, permit));
            }
            Err(e) => {
                tracing::warn!(error = %e, "accept failed; retrying");
                drop(permit);
                tokio::time::sleep(Duration::from_millis(50)).await;
            }
        }
    }
}

/// Serves `router` on `listener` until `stop`, then lets open connections finish their
/// requests (graceful shutdown) and returns when they have closed.
pub async fn serve_http(
    listener: TcpListener,
    router: Router,
    limits: HttpConnections,
    stop: CancellationToken,
) {
    let permits = Arc::new(Semaphore::new(limits.max_connections));
    let connections = TaskTracker::new();
    let mut builder = hyper_util::server::conn::auto::Builder::new(TokioExecutor::new());
    // Without a timer hyper applies no header timeout at all: a half-sent request would
    // hold its connection for ever.
    builder
        .http1()
        .timer(TokioTimer::new())
        .header_read_timeout(limits.header_read_timeout)
        .keep_alive(true);
    builder
        .http2()
        .timer(TokioTimer::new())
        .keep_alive_interval(Some(limits.keepalive_interval))
        .keep_alive_timeout(limits.keepalive_timeout);
    while let Some((tcp, peer, permit)) = accept(&listener, &permits, &stop).await {
        let service = hyper::service::service_fn({
            let router = router.clone();
            move |mut req: hyper::Request<hyper::body::Incoming>| {
                req.extensions_mut().insert(ConnectInfo(peer));
                let mut router = router.clone();
                async move {
                    use tower::Service;
                    router.call(req.map(axum::body::Body::new)).await
                }
            }
        });
        let builder = builder.clone();
        let stop = stop.clone();
        connections.spawn(async move {
            let _permit = permit;
            let conn = builder.serve_connection_with_upgrades(TokioIo::new(tcp), service);
            tokio::pin!(conn);
            let result = tokio::select! {
                r = conn.as_mut() => r,
                () = stop.cancelled() => {
                    conn.as_mut().graceful_shutdown();
                    conn.await
                }
            };
            if let Err(e) = result {
                tracing::debug!(%peer, error = %e, "HTTP connection ended with an error");
            }
        });
    }
    connections.close();
    connections.wait().await;
}

/// The gRPC listener's connections: accepted within the cap, each holding its permit until
/// it closes. For `tonic::transport::Server::serve_with_incoming_shutdown`.
pub fn grpc_incoming(
    listener: TcpListener,
    max_connections: usize,
    stop: CancellationToken,
) -> impl futures::Stream<Item = Result<LimitedStream, std::io::Error>> {
    let permits = Arc::new(Semaphore::new(max_connections));
    futures::stream::unfold(
        (listener, permits, stop),
        |(listener, permits, stop)| async move {
            let (tcp, _, permit) = accept(&listener, &permits, &stop).await?;
            let conn = LimitedStream {
                tcp,
                _permit: permit,
            };
            Some((Ok(conn), (listener, permits, stop)))
        },
    )
}

/// A TCP connection counted against its listener's cap while it is open.
pub struct LimitedStream {
    tcp: TcpStream,
    _permit: OwnedSemaphorePermit,
}

impl tonic::transport::server::Connected for LimitedStream {
    type ConnectInfo = tonic::transport::server::TcpConnectInfo;

    fn connect_info(&self) -> Self::ConnectInfo {
        self.tcp.connect_info()
    }
}

impl AsyncRead for LimitedStream {
    fn poll_read(
        mut self: Pin<&mut Self>,
        cx: &mut Context<'_>,
        buf: &mut ReadBuf<'_>,
    ) -> Poll<std::io::Result<()>> {
        Pin::new(&mut self.tcp).poll_read(cx, buf)
    }
}

impl AsyncWrite for LimitedStream {
    fn poll_write(
        mut self: Pin<&mut Self>,
        cx: &mut Context<'_>,
        buf: &[u8],
    ) -> Poll<std::io::Result<usize>> {
        Pin::new(&mut self.tcp).poll_write(cx, buf)
    }

    fn poll_flush(mut self: Pin<&mut Self>, cx: &mut Context<'_>) -> Poll<std::io::Result<()>> {
        Pin::new(&mut self.tcp).poll_flush(cx)
    }

    fn poll_shutdown(mut self: Pin<&mut Self>, cx: &mut Context<'_>) -> Poll<std::io::Result<()>> {
        Pin::new(&mut self.tcp).poll_shutdown(cx)
    }

    fn poll_write_vectored(
        mut self: Pin<&mut Self>,
        cx: &mut Context<'_>,
        bufs: &[std::io::IoSlice<'_>],
    ) -> Poll<std::io::Result<usize>> {
        Pin::new(&mut self.tcp).poll_write_vectored(cx, bufs)
    }

    fn is_write_vectored(&self) -> bool {
        self.tcp.is_write_vectored()
    }
}
