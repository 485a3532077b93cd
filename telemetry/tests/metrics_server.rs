//! The `/metrics` server over a real TCP socket, with a raw HTTP/1.1 request.

use std::io::{Read, Write};
use std::net::{SocketAddr, TcpStream};

use pnp_telemetry::{Metrics, serve};

/// `(status line, headers, body)` of `GET path`.
fn get(addr: SocketAddr, path: &str) -> (String, String, String) {
    let mut stream = TcpStream::connect(addr).unwrap();
    write!(
        stream,
        "GET {path} HTTP/1.1\r\nHost: {addr}\r\nConnection: close\r\n\r\n"
    )
    .unwrap();
    let mut response = String::new();
    stream.read_to_string(&mut response).unwrap();
    let (head, body) = response
        .split_once("\r\n\r\n")
        .expect("a complete HTTP response");
    let (status, headers) = head.split_once("\r\n").unwrap_or((head, ""));
    (status.to_owned(), headers.to_lowercase(), body.to_owned())
}

#[test]
fn serves_the_exposition_and_404s_elsewhere() {
    let metrics = Metrics::new("learner");
    let chunks = metrics.counter("chunks_received", "Rollout chunks received");
    let dropped = metrics.counter_family("chunks_dropped", "Chunks dropped, by reason", "reason");
    let lag = metrics.gauge("policy_lag_versions", "Policy versions behind the learner");
    let fps = metrics.gauge_family(
        "actor_env_steps_per_second",
        "Environment steps per second",
        "actor",
    );
    let latency = metrics.histogram(
        "update_duration_seconds",
        "PPO update time",
        &[0.1, 1.0, 10.0],
    );
    chunks.inc_by(3);
    dropped.inc("stale");
    dropped.inc_by("stale", 4);
    dropped.inc("corrupt");
    lag.set(1.5);
    fps.set("0", 1234.5);
    latency.observe(0.5);

    let server = serve("127.0.0.1:0".parse().unwrap(), metrics.clone()).unwrap();
    let (status, headers, body) = get(server.local_addr(), "/metrics");
    assert_eq!(status, "HTTP/1.1 200 OK");
    assert!(
        headers.contains("content-type: application/openmetrics-text"),
        "{headers}"
    );
    for line in [
        "# TYPE pnp_chunks_received counter",
        r#"pnp_chunks_received_total{process="learner"} 3"#,
        r#"pnp_chunks_dropped_total{process="learner",reason="stale"} 5"#,
        r#"pnp_chunks_dropped_total{process="learner",reason="corrupt"} 1"#,
        r#"pnp_policy_lag_versions{process="learner"} 1.5"#,
        r#"pnp_actor_env_steps_per_second{process="learner",actor="0"} 1234.5"#,
        r#"pnp_update_duration_seconds_bucket{process="learner",le="1.0"} 1"#,
        "# EOF",
    ] {
        assert!(
            body.lines().any(|l| l == line),
            "missing `{line}` in:\n{body}"
        );
    }

    // Scrapes see the values of now, not of registration.
    chunks.inc();
    let (_, _, body) = get(server.local_addr(), "/metrics");
    assert!(
        body.contains(r#"pnp_chunks_received_total{process="learner"} 4"#),
        "{body}"
    );

    let (status, _, body) = get(server.local_addr(), "/healthz");
    assert_eq!((status.as_str(), body.as_str()), ("HTTP/1.1 200 OK", "ok"));
    let (status, _, _) = get(server.local_addr(), "/nope");
    assert_eq!(status, "HTTP/1.1 404 Not Found");
}

#[test]
fn dropping_the_server_closes_its_port() {
    let server = serve("127.0.0.1:0".parse().unwrap(), Metrics::new("actor-0")).unwrap();
    let addr = server.local_addr();
    assert_eq!(get(addr, "/healthz").0, "HTTP/1.1 200 OK");
    drop(server); // joins the server thread, which closes the listener
    assert!(
        TcpStream::connect(addr).is_err(),
        "still accepting on {addr} after drop"
    );
}

#[test]
fn a_taken_port_is_an_error_from_serve() {
    let server = serve("127.0.0.1:0".parse().unwrap(), Metrics::new("a")).unwrap();
    let err = serve(server.local_addr(), Metrics::new("b")).unwrap_err();
    assert_eq!(err.kind(), std::io::ErrorKind::AddrInUse);
}

#[test]
fn same_name_returns_the_same_metric_and_prefixes_are_not_doubled() {
    let metrics = Metrics::new("discriminator");
    metrics.counter("pnp_updates_total", "Updates").inc();
    metrics.counter("updates", "Updates").inc();
    let text = metrics.encode();
    assert!(
        text.contains(r#"pnp_updates_total{process="discriminator"} 2"#),
        "{text}"
    );
    assert_eq!(text.matches("# TYPE").count(), 1, "{text}");
}

#[test]
#[should_panic(expected = "already registered as a counter")]
fn same_name_as_another_kind_panics() {
    let metrics = Metrics::new("x");
    metrics.counter("steps", "Steps");
    metrics.gauge("steps", "Steps");
}
