//! The per-process registry and the metric handles it hands out.
//!
//! Every metric is named `pnp_<name>` and carries the const label `process="<process>"`, so
//! one Prometheus (or one Grafana panel) can tell the learner's series from the actors'.

use std::collections::HashMap;
use std::sync::atomic::AtomicU64;
use std::sync::{Arc, Mutex, RwLock};

use prometheus_client::encoding::text::encode;
use prometheus_client::metrics::counter::Counter as PromCounter;
use prometheus_client::metrics::family::Family;
use prometheus_client::metrics::gauge::Gauge as PromGauge;
use prometheus_client::metrics::histogram::Histogram as PromHistogram;
use prometheus_client::registry::Registry;

/// Prefix of every metric name (added here, callers leave it out).
const PREFIX: &str = "pnp";

/// One label set of a family: `[(label_name, label_value)]`.
type LabelSet = [(String, String); 1];

/// A monotonically increasing `u64` counter. Cloning shares the value.
#[derive(Clone, Debug, Default)]
pub struct Counter(PromCounter<u64, AtomicU64>);

impl Counter {
    pub fn inc(&self) {
        self.0.inc();
    }

    pub fn inc_by(&self, n: u64) {
        self.0.inc_by(n);
    }

    pub fn get(&self) -> u64 {
        self.0.get()
    }
}

/// An `f64` gauge: a value that goes up and down. Cloning shares the value.
#[derive(Clone, Debug, Default)]
pub struct Gauge(PromGauge<f64, AtomicU64>);

impl Gauge {
    pub fn set(&self, value: f64) {
        self.0.set(value);
    }

    pub fn add(&self, delta: f64) {
        self.0.inc_by(delta);
    }

    pub fn get(&self) -> f64 {
        self.0.get()
    }
}

/// Counters split by the values of one label (`reason="stale"`, `reason="corrupt"`).
#[derive(Clone, Debug)]
pub struct CounterFamily {
    label_name: Arc<str>,
    family: Family<LabelSet, PromCounter<u64, AtomicU64>>,
}

impl CounterFamily {
    pub fn inc(&self, label_value: &str) {
        self.inc_by(label_value, 1);
    }

    pub fn inc_by(&self, label_value: &str, n: u64) {
        self.family
            .get_or_create(&self.labels(label_value))
            .inc_by(n);
    }

    pub fn get(&self, label_value: &str) -> u64 {
        self.family
            .get(&self.labels(label_value))
            .map_or(0, |c| c.get())
    }

    fn labels(&self, label_value: &str) -> LabelSet {
        [(self.label_name.to_string(), label_value.to_owned())]
    }
}

/// `f64` gauges split by the values of one label (`actor="3"`).
#[derive(Clone, Debug)]
pub struct GaugeFamily {
    label_name: Arc<str>,
    family: Family<LabelSet, PromGauge<f64, AtomicU64>>,
}

impl GaugeFamily {
    pub fn set(&self, label_value: &str, value: f64) {
        self.family
            .get_or_create(&self.labels(label_value))
            .set(value);
    }

    /// `None` for a label value never set.
    pub fn get(&self, label_value: &str) -> Option<f64> {
        self.family.get(&self.labels(label_value)).map(|g| g.get())
    }

    fn labels(&self, label_value: &str) -> LabelSet {
        [(self.label_name.to_string(), label_value.to_owned())]
    }
}

/// A histogram with fixed bucket upper bounds. Cloning shares the buckets.
#[derive(Clone, Debug)]
pub struct Histogram(PromHistogram);

impl Histogram {
    pub fn observe(&self, value: f64) {
        self.0.observe(value);
    }
}

/// What a name was registered as, so asking twice for the same metric returns the same one.
#[derive(Clone)]
enum Registered {
    Counter(Counter),
    Gauge(Gauge),
    CounterFamily(CounterFamily),
    GaugeFamily(GaugeFamily),
    Histogram(Histogram),
}

impl Registered {
    fn kind(&self) -> &'static str {
        match self {
            Self::Counter(_) => "counter",
            Self::Gauge(_) => "gauge",
            Self::CounterFamily(_) => "counter family",
            Self::GaugeFamily(_) => "gauge family",
            Self::Histogram(_) => "histogram",
        }
    }
}

struct Inner {
    process: String,
    registry: RwLock<Registry>,
    /// Keyed by the name without prefix or `_total`: the exposition's identity of a metric.
    by_name: Mutex<HashMap<String, Registered>>,
}

/// The metrics registry of one process. Cheap to clone (an `Arc`), `Send + Sync`.
///
/// Names are given without the `pnp_` prefix, and counters without `_total` (the OpenMetrics
/// encoder appends it); either is stripped if present, so `counter("chunks_total", ..)` and
/// `counter("chunks", ..)` are the same `pnp_chunks_total`. Asking again for a registered name
/// returns the same metric; asking for it as another kind panics (a programming error).
#[derive(Clone)]
pub struct Metrics {
    inner: Arc<Inner>,
}

impl std::fmt::Debug for Metrics {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Metrics")
            .field("process", &self.inner.process)
            .finish_non_exhaustive()
    }
}

impl Metrics {
    /// A registry whose metrics all carry `process="<process>"` (e.g. `learner`, `actor-3`).
    pub fn new(process: &str) -> Self {
        let labels = [("process".into(), process.to_owned().into())].into_iter();
        Self {
            inner: Arc::new(Inner {
                process: process.to_owned(),
                registry: RwLock::new(Registry::with_prefix_and_labels(PREFIX, labels)),
                by_name: Mutex::new(HashMap::new()),
            }),
        }
    }

    pub fn process(&self) -> &str {
        &self.inner.process
    }

    pub fn counter(&self, name: &str, help: &str) -> Counter {
        let name = counter_name(name);
        match self.get_or_register(name, help, || Registered::Counter(Counter::default())) {
            Registered::Counter(c) => c,
            other => panic!("{}", kind_mismatch(name, "counter", &other)),
        }
    }

    pub fn gauge(&self, name: &str, help: &str) -> Gauge {
        let name = base_name(name);
        match self.get_or_register(name, help, || Registered::Gauge(Gauge::default())) {
            Registered::Gauge(g) => g,
            other => panic!("{}", kind_mismatch(name, "gauge", &other)),
        }
    }

    pub fn counter_family(&self, name: &str, help: &str, label_name: &str) -> CounterFamily {
        let name = counter_name(name);
        let make = || {
            Registered::CounterFamily(CounterFamily {
                label_name: label_name.into(),
                family: Family::default(),
            })
        };
        match self.get_or_register(name, help, make) {
            Registered::CounterFamily(f) if *f.label_name == *label_name => f,
            other => panic!("{}", kind_mismatch(name, "counter family", &other)),
        }
    }

    pub fn gauge_family(&self, name: &str, help: &str, label_name: &str) -> GaugeFamily {
        let name = base_name(name);
        let make = || {
            Registered::GaugeFamily(GaugeFamily {
                label_name: label_name.into(),
                family: Family::default(),
            })
        };
        match self.get_or_register(name, help, make) {
            Registered::GaugeFamily(f) if *f.label_name == *label_name => f,
            other => panic!("{}", kind_mismatch(name, "gauge family", &other)),
        }
    }

    /// `buckets`: the upper bounds, increasing (`+Inf` is implied).
    pub fn histogram(&self, name: &str, help: &str, buckets: &[f64]) -> Histogram {
        debug_assert!(
            buckets.is_sorted(),
            "histogram `{name}` buckets must increase: {buckets:?}"
        );
        let name = base_name(name);
        let make = || Registered::Histogram(Histogram(PromHistogram::new(buckets.iter().copied())));
        match self.get_or_register(name, help, make) {
            Registered::Histogram(h) => h,
            other => panic!("{}", kind_mismatch(name, "histogram", &other)),
        }
    }

    /// The OpenMetrics text exposition, as `/metrics` serves it.
    pub fn encode(&self) -> String {
        let registry = self
            .inner
            .registry
            .read()
            .unwrap_or_else(|e| e.into_inner());
        let mut text = String::new();
        encode(&mut text, &registry).expect("writing to a String cannot fail");
        text
    }

    fn get_or_register(
        &self,
        name: &str,
        help: &str,
        make: impl FnOnce() -> Registered,
    ) -> Registered {
        let mut by_name = self.inner.by_name.lock().unwrap_or_else(|e| e.into_inner());
        if let Some(existing) = by_name.get(name) {
            return existing.clone();
        }
        let metric = make();
        let mut registry = self
            .inner
            .registry
            .write()
            .unwrap_or_else(|e| e.into_inner());
        match &metric {
            Registered::Counter(c) => registry.register(name, help, c.0.clone()),
            Registered::Gauge(g) => registry.register(name, help, g.0.clone()),
            Registered::CounterFamily(f) => registry.register(name, help, f.family.clone()),
            Registered::GaugeFamily(f) => registry.register(name, help, f.family.clone()),
            Registered::Histogram(h) => registry.register(name, help, h.0.clone()),
        }
        by_name.insert(name.to_owned(), metric.clone());
        metric
    }
}

fn base_name(name: &str) -> &str {
    name.strip_prefix("pnp_").unwrap_or(name)
}

fn counter_name(name: &str) -> &str {
    let name = base_name(name);
    name.strip_suffix("_total").unwrap_or(name)
}

fn kind_mismatch(name: &str, wanted: &str, existing: &Registered) -> String {
    format!(
        "metric `pnp_{name}` requested as a {wanted} but already registered as a {} \
         (or with another label name)",
        existing.kind()
    )
}
