//! Observability for every pnp process (learner, discriminator, actor).
//!
//! - [`metrics`]: a Prometheus registry per process and a tiny HTTP `/metrics` server;
//! - [`tensorboard`]: TensorBoard event files written directly (TFRecord framing, hand-written
//!   protobuf messages, no protoc);
//! - [`scalar_csv`]: the same scalars in a long-format CSV for pandas and spreadsheets;
//! - [`RunLog`]: both of the above in one run's `logs/` folder;
//! - [`logging`]: the `tracing` subscriber, human or JSON, to stderr.
//!
//! See `docs/observability.md` for what each process exposes and where files go.

pub mod logging;
pub mod metrics;
mod runlog;
pub mod scalar_csv;
pub mod tensorboard;

pub use logging::{LogFormat, init_tracing, init_tracing_to_file};
pub use metrics::{
    Counter, CounterFamily, Gauge, GaugeFamily, Histogram, Metrics, MetricsServer, serve,
};
pub use runlog::{RunLog, SCALARS_CSV};
pub use scalar_csv::ScalarCsv;
pub use tensorboard::EventWriter;
