//! The `/metrics` HTTP server: HTTP/1.1 on hyper, on a thread of its own.
//!
//! Its own thread and current-thread tokio runtime, because the processes that expose metrics
//! are plain threads (actors, the learner's training loop) or run runtimes of their own; a
//! scrape should never wait behind their work, nor they behind a scrape.

use std::convert::Infallible;
use std::net::{SocketAddr, TcpListener as StdTcpListener};
use std::thread::JoinHandle;
use std::time::Duration;

use bytes::Bytes;
use http_body_util::Full;
use hyper::body::Incoming;
use hyper::header::{CONTENT_TYPE, HeaderValue};
use hyper::server::conn::http1;
use hyper::service::service_fn;
use hyper::{Method, Request, Response, StatusCode};
use hyper_util::rt::TokioIo;
use tokio::net::{TcpListener, TcpStream};
use tokio::sync::oneshot;

use super::Metrics;

/// What prometheus-client's text encoder writes.
const OPENMETRICS_TEXT: &str = "application/openmetrics-text; version=1.0.0; charset=utf-8";
const PLAIN_TEXT: &str = "text/plain; charset=utf-8";

/// A running `/metrics` server. Dropping it stops the server and joins its thread; open
/// connections are closed with it.
#[derive(Debug)]
pub struct MetricsServer {
    local_addr: SocketAddr,
    shutdown: Option<oneshot::Sender<()>>,
    thread: Option<JoinHandle<()>>,
}

impl MetricsServer {
    /// The bound address (the real port when `serve` was given port 0).
    pub fn local_addr(&self) -> SocketAddr {
        self.local_addr
    }
}

impl Drop for MetricsServer {
    fn drop(&mut self) {
        if let Some(shutdown) = self.shutdown.take() {
            // An error means the server thread is gone already; nothing to stop.
            let _ = shutdown.send(());
        }
        if let Some(thread) = self.thread.take()
            && thread.join().is_err()
        {
            tracing::error!("the metrics server thread panicked");
        }
    }
}

/// Serves `metrics` at `http://<addr>/metrics` (and `/healthz`) until the returned server is
/// dropped. Binds before returning, so a taken port is an error here, not later in a log.
///
/// Routes: `GET /metrics` is 200 with the OpenMetrics text exposition, `GET /healthz` is 200
/// `ok`, anything else is 404.
pub fn serve(addr: SocketAddr, metrics: Metrics) -> std::io::Result<MetricsServer> {
    let std_listener = StdTcpListener::bind(addr)?;
    std_listener.set_nonblocking(true)?;
    let local_addr = std_listener.local_addr()?;

    let runtime = tokio::runtime::Builder::new_current_thread()
        .enable_io()
        .enable_time()
        .build()?;
    let listener = {
        let _entered = runtime.enter();
        TcpListener::from_std(std_listener)?
    };
    let (shutdown_tx, shutdown_rx) = oneshot::channel();
    let thread = std::thread::Builder::new()
        .name("pnp-metrics".into())
        .spawn(move || runtime.block_on(accept_loop(listener, metrics, shutdown_rx)))?;
    tracing::info!(%local_addr, "serving metrics at /metrics");
    Ok(MetricsServer {
        local_addr,
        shutdown: Some(shutdown_tx),
        thread: Some(thread),
    })
}

async fn accept_loop(listener: TcpListener, metrics: Metrics, mut shutdown: oneshot::Receiver<()>) {
    loop {
        tokio::select! {
            // A dropped sender (the server leaked or forgotten) also stops the loop.
            _ = &mut shutdown => return,
            accepted = listener.accept() => match accepted {
                Ok((stream, _peer)) => {
                    tokio::spawn(serve_connection(stream, metrics.clone()));
                }
                Err(err) => {
                    // E.g. out of file descriptors: back off instead of spinning on the error.
                    tracing::warn!(%err, "metrics server: accept failed");
                    tokio::time::sleep(Duration::from_millis(100)).await;
                }
            },
        }
    }
    // Returning drops the runtime (in `serve`'s thread), which cancels open connections.
}

async fn serve_connection(stream: TcpStream, metrics: Metrics) {
    let service = service_fn(move |request| respond(request, metrics.clone()));
    if let Err(err) = http1::Builder::new()
        .serve_connection(TokioIo::new(stream), service)
        .await
    {
        tracing::debug!(%err, "metrics server: connection ended with an error");
    }
}

async fn respond(
    request: Request<Incoming>,
    metrics: Metrics,
) -> Result<Response<Full<Bytes>>, Infallible> {
    let response = match (request.method(), request.uri().path()) {
        (&Method::GET, "/metrics") => text(StatusCode::OK, OPENMETRICS_TEXT, metrics.encode()),
        (&Method::GET, "/healthz") => text(StatusCode::OK, PLAIN_TEXT, "ok".into()),
        _ => text(StatusCode::NOT_FOUND, PLAIN_TEXT, "not found".into()),
    };
    Ok(response)
}

fn text(status: StatusCode, content_type: &'static str, body: String) -> Response<Full<Bytes>> {
    let mut response = Response::new(Full::new(Bytes::from(body)));
    *response.status_mut() = status;
    response
        .headers_mut()
        .insert(CONTENT_TYPE, HeaderValue::from_static(content_type));
    response
}
