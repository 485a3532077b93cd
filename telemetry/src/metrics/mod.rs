//! Prometheus metrics: one [`Metrics`] registry per process and the HTTP server that exposes it.

mod registry;
mod server;

pub use registry::{Counter, CounterFamily, Gauge, GaugeFamily, Histogram, Metrics};
pub use server::{MetricsServer, serve};
