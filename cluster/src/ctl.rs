//! `pnp ctl`: a blocking client of the control API (and of the standard gRPC health service).

use std::time::Duration;

use anyhow::{bail, Context};
use pnp_proto::v1::control_service_client::ControlServiceClient;
use pnp_proto::v1::{self as pb};
use pnp_proto::PROTOCOL_VERSION;
use tokio_stream::StreamExt;
use tonic::transport::{Channel, Endpoint};

use crate::token;

pub struct Ctl {
    rt: tokio::runtime::Runtime,
    channel: Channel,
    token: Option<String>,
}

/// A control-API error: the server's message and code, for the CLI to print.
fn status_error(what: &str, s: tonic::Status) -> anyhow::Error {
    anyhow::anyhow!("{what}: {} ({:?})", s.message(), s.code())
}

/// How long a unary call may wait for its answer: the server answers in milliseconds, so past
/// this it is stuck, and the caller (`pnp train`'s supervision, a script) gets an error rather
/// than a wait without end. A watch stream is not bounded by it.
pub const CALL_TIMEOUT: Duration = Duration::from_secs(30);

impl Ctl {
    pub fn connect(url: &str, token: Option<String>) -> anyhow::Result<Ctl> {
        Self::connect_tls(url, token, None)
    }

    /// As [`connect`](Self::connect), over TLS when `tls_ca` (a PEM CA certificate) is given;
    /// the server's name is checked against the URL's host.
    pub fn connect_tls(url: &str, token: Option<String>, tls_ca: Option<&std::path::Path>) -> anyhow::Result<Ctl> {
        let rt = tokio::runtime::Builder::new_current_thread().enable_all().build()?;
        let mut endpoint = Endpoint::from_shared(url.to_string()).map_err(|e| anyhow::anyhow!("address `{url}`: {e}"))?.connect_timeout(Duration::from_secs(5));
        if let Some(ca) = tls_ca {
            let host = endpoint.uri().host().unwrap_or("localhost").to_string();
            endpoint = endpoint.tls_config(token::client_tls(ca, &host)?)?;
        }
        let channel = rt.block_on(endpoint.connect()).with_context(|| format!("connecting to {url}"))?;
        Ok(Ctl { rt, channel, token })
    }

    fn req<T>(&self, msg: T) -> tonic::Request<T> {
        let mut r = tonic::Request::new(msg);
        token::authorize(&mut r, &self.token);
        r
    }

    fn client(&self) -> ControlServiceClient<Channel> {
        ControlServiceClient::new(self.channel.clone())
    }

    /// Runs one unary call to its answer, at most [`CALL_TIMEOUT`].
    fn call<T>(&self, what: &str, fut: impl std::future::Future<Output = Result<tonic::Response<T>, tonic::Status>>) -> anyhow::Result<T> {
        // The timer is made inside the runtime (it needs its clock).
        match self.rt.block_on(async { tokio::time::timeout(CALL_TIMEOUT, fut).await }) {
            Ok(r) => Ok(r.map_err(|s| status_error(what, s))?.into_inner()),
            Err(_) => bail!("{what}: no answer from the server within {} s", CALL_TIMEOUT.as_secs()),
        }
    }

    /// Starts a run from a spec: a preset name (`default`, `small`, `thesis`) or a `.toml` / `.json` file.
    pub fn start(&self, spec: &str) -> anyhow::Result<pb::Run> {
        self.start_with(spec, &[])
    }

    /// As [`start`](Self::start), with `KEY=VALUE` overrides of the spec
    /// (`RunSpec::with_overrides`): applied and checked here, the resolved spec sent as JSON.
    pub fn start_with(&self, spec: &str, sets: &[String]) -> anyhow::Result<pb::Run> {
        // Presets and overridden specs are sent as JSON; a file goes as it is, so the server's
        // validation speaks.
        let (text, format) = match spec {
            _ if !sets.is_empty() => (pnp_common::runspec::RunSpec::load(spec)?.with_overrides(sets, spec)?.to_json(), pb::SpecFormat::Json),
            "small" | "default" | "thesis" => (pnp_common::runspec::RunSpec::load(spec)?.to_json(), pb::SpecFormat::Json),
            _ => {
                let text = std::fs::read_to_string(spec).with_context(|| format!("reading run spec {spec}"))?;
                let format = if spec.ends_with(".json") { pb::SpecFormat::Json } else { pb::SpecFormat::Toml };
                (text, format)
            }
        };
        let msg = pb::StartRunRequest { protocol_version: PROTOCOL_VERSION, spec: text, format: format as i32, name: String::new() };
        self.call("start", self.client().start_run(self.req(msg)))?.run.context("the server sent no run")
    }

    pub fn stop(&self, run_id: &str) -> anyhow::Result<pb::Run> {
        let msg = pb::StopRunRequest { protocol_version: PROTOCOL_VERSION, run_id: run_id.into() };
        self.call("stop", self.client().stop_run(self.req(msg)))?.run.context("the server sent no run")
    }

    pub fn status(&self, run_id: &str) -> anyhow::Result<pb::Run> {
        let msg = pb::GetRunRequest { protocol_version: PROTOCOL_VERSION, run_id: run_id.into() };
        self.call("status", self.client().get_run(self.req(msg)))
    }

    pub fn list(&self) -> anyhow::Result<Vec<pb::Run>> {
        let msg = pb::ListRunsRequest { protocol_version: PROTOCOL_VERSION, limit: 0 };
        Ok(self.call("list", self.client().list_runs(self.req(msg)))?.runs)
    }

    /// Streams a run's events to `on_event` until the run reaches a final status; returns it.
    pub fn watch(&self, run_id: &str, mut on_event: impl FnMut(&pb::RunEvent)) -> anyhow::Result<pb::Run> {
        let msg = pb::WatchRunRequest { protocol_version: PROTOCOL_VERSION, run_id: run_id.into() };
        self.rt.block_on(async {
            let mut stream = self.client().watch_run(self.req(msg)).await.map_err(|s| status_error("watch", s))?.into_inner();
            let mut last: Option<pb::Run> = None;
            while let Some(ev) = stream.next().await {
                let ev = ev.map_err(|s| status_error("watch", s))?;
                on_event(&ev);
                if let Some(pb::run_event::Event::State(s)) = ev.event {
                    last = Some(s);
                }
            }
            last.context("the watch ended without a state")
        })
    }

    /// The standard gRPC health check of the server (empty service name: the whole server).
    pub fn health(&self) -> anyhow::Result<()> {
        let mut client = tonic_health::pb::health_client::HealthClient::new(self.channel.clone());
        let status = self.call("health", client.check(tonic_health::pb::HealthCheckRequest { service: String::new() }))?.status;
        if status != tonic_health::pb::health_check_response::ServingStatus::Serving as i32 {
            bail!("not serving (status {status})");
        }
        Ok(())
    }
}

pub fn status_name(s: i32) -> &'static str {
    match pb::RunStatus::try_from(s).unwrap_or(pb::RunStatus::Unspecified) {
        pb::RunStatus::Unspecified => "unknown",
        pb::RunStatus::Pending => "queued",
        pb::RunStatus::Running => "running",
        pb::RunStatus::Stopping => "stopping",
        pb::RunStatus::Stopped => "stopped",
        pb::RunStatus::Completed => "completed",
        pb::RunStatus::Failed => "failed",
    }
}

/// One line per event, for `pnp ctl watch` and `pnp train`.
pub fn describe(ev: &pb::RunEvent) -> String {
    match &ev.event {
        Some(pb::run_event::Event::State(r)) => {
            let mut s = format!("{} {} phase={}", r.run_id, status_name(r.status), if r.current_phase.is_empty() { "-" } else { &r.current_phase });
            if !r.error.is_empty() {
                s.push_str(&format!(" error: {}", r.error));
            }
            s
        }
        Some(pb::run_event::Event::Progress(p)) => {
            if let (Some(d), Some(t)) = (p.metrics.get("episodes_done"), p.metrics.get("episodes_total")) {
                return format!("  {}: {d}/{t} episodes", p.phase);
            }
            let m = |k: &str| p.metrics.get(k).copied().unwrap_or(f64::NAN);
            format!(
                "  {}: {} steps, update {}, policy v{}, {:.0} steps/s, success {:.2}, kl {:.4}, ev {:.3}",
                p.phase,
                p.env_steps,
                p.updates,
                p.policy_version,
                p.env_steps_per_s,
                m("success_rate"),
                m("approx_kl"),
                m("explained_variance")
            )
        }
        None => String::new(),
    }
}
