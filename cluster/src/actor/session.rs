//! The actor's side of `pnp.v1.ActorService`'s unary calls (Register, Heartbeat,
//! ClaimEpisodes): a blocking client on a small runtime of its own, shared by the work loop and
//! the heartbeat thread.

use std::sync::Arc;
use std::time::Duration;

use pnp_proto::v1::actor_service_client::ActorServiceClient;
use pnp_proto::v1::{self as pb};
use pnp_proto::PROTOCOL_VERSION;
use tonic::transport::{Channel, Endpoint};

use crate::token;

#[derive(Clone)]
pub struct Session {
    rt: Arc<tokio::runtime::Runtime>,
    client: ActorServiceClient<Channel>,
    token: Option<String>,
}

impl Session {
    /// A lazily connecting client of the learner at `url` (`http://host:port`).
    pub fn new(url: &str, token: Option<String>, tls: Option<tonic::transport::ClientTlsConfig>) -> anyhow::Result<Session> {
        let rt = tokio::runtime::Builder::new_multi_thread().worker_threads(1).thread_name("pnp-workcell-rpc").enable_all().build()?;
        let mut endpoint = Endpoint::from_shared(url.to_string()).map_err(|e| anyhow::anyhow!("learner address `{url}`: {e}"))?;
        if let Some(tls) = tls {
            endpoint = endpoint.tls_config(tls)?;
        }
        let channel = {
            let _guard = rt.enter();
            endpoint.connect_timeout(Duration::from_secs(5)).timeout(Duration::from_secs(30)).connect_lazy()
        };
        Ok(Session { rt: Arc::new(rt), client: ActorServiceClient::new(channel), token })
    }

    fn call<T, R>(&self, msg: T, f: impl AsyncFnOnce(ActorServiceClient<Channel>, tonic::Request<T>) -> Result<tonic::Response<R>, tonic::Status>) -> Result<R, tonic::Status> {
        let mut req = tonic::Request::new(msg);
        token::authorize(&mut req, &self.token);
        let client = self.client.clone();
        self.rt.block_on(async move { f(client, req).await.map(|r| r.into_inner()) })
    }

    pub fn register(&self, name: &str, num_envs: u32) -> Result<pb::RegisterResponse, tonic::Status> {
        let msg = pb::RegisterRequest { protocol_version: PROTOCOL_VERSION, actor_name: name.to_string(), layout_hash: String::new(), num_envs };
        self.call(msg, async |mut c, r| c.register(r).await)
    }

    pub fn heartbeat(&self, actor_id: u32, epoch: u64, policy_version: u64, env_steps: u64) -> Result<pb::HeartbeatResponse, tonic::Status> {
        let msg = pb::HeartbeatRequest { protocol_version: PROTOCOL_VERSION, actor_id, policy_version, env_steps, assignment_epoch: epoch };
        self.call(msg, async |mut c, r| c.heartbeat(r).await)
    }

    pub fn claim(&self, actor_id: u32, epoch: u64, max: u32) -> Result<pb::ClaimEpisodesResponse, tonic::Status> {
        let msg = pb::ClaimEpisodesRequest { protocol_version: PROTOCOL_VERSION, actor_id, assignment_epoch: epoch, max };
        self.call(msg, async |mut c, r| c.claim_episodes(r).await)
    }
}
