//! ONNX policies, for robot controllers and other runtimes. `pnp export onnx` writes a saved
//! actor-critic's deterministic action as an ONNX graph; [`OnnxPolicy`] runs one with tract
//! (pure Rust, no libtorch), so that `pnp eval --policy policy.onnx` checks an export in the
//! cell against its checkpoint.
//!
//! The graph, opset 17:
//!
//! ```text
//! obs [batch, D]                the raw features of the layout's preset (m, rad, kN), in order
//!   -> (obs - offset) / scale   only for a `:scaled` layout: its fixed affine map, folded in
//!   -> Gemm, tanh  (x hidden)   the policy MLP
//!   -> Gemm        = action_mean [batch, 5]   the Gaussian's mean, eq. 3.4's [x, y, z, phi, g]
//!   -> Clip(-1, 1) = action      [batch, 5]   what `pnp eval` feeds the cell
//! ```
//!
//! What the cell does with the action afterwards is not in the graph, and the metadata records
//! its settings: the map to a flange target (eq. 3.5 in absolute mode; an increment of the last
//! target in delta mode; a correction of the expert's target in residual mode, where the expert
//! itself runs in the controller), the grip's hysteresis, and the action filter, a stateful stage
//! between the policy and the servo (`pnp.motion`, `pnp.action_filter`).

use std::collections::BTreeMap;
use std::path::Path;

use anyhow::{bail, ensure, Context, Result};
use pnp_workcell::config::WorkcellConfig;
use pnp_workcell::task::obs;
use prost::Message;
use sha2::{Digest, Sha256};
use tract_onnx::pb;
use tract_onnx::prelude::*;

/// The `pnp.format` of the files this writes and reads.
pub const FORMAT: &str = "pnp-onnx-policy/1";
const OPSET: i64 = 17;
/// ONNX IR version 8 (ONNX 1.10+): what opset 17 needs, and what every current runtime reads.
const IR_VERSION: i64 = 8;
/// The action's components, eq. 3.4.
pub const ACTION_NAMES: [&str; 5] = ["x", "y", "z", "phi", "g"];

/// What an export wrote, for the command's summary.
#[derive(Debug, serde::Serialize)]
pub struct Exported {
    pub out: String,
    pub input_layout: String,
    pub trained_layout: String,
    pub obs_dim: usize,
    pub action_mode: String,
    pub hidden: Vec<i64>,
    pub bytes: usize,
}

/// Writes `policy` (a pnp actor-critic file) as ONNX to `out`; `cell` supplies the action
/// settings recorded in the metadata (the scenario the policy is meant for).
pub fn export(policy: &Path, cell: &WorkcellConfig, out: &Path) -> Result<Exported> {
    let Checkpoint { bytes, header, trained, net } = Checkpoint::read(policy)?;
    let features = obs::features(&header.layout_name).expect("a known layout has features");
    let (base, _) = obs::parse_name(&header.layout_name);
    let input = obs::layout(base).expect("the preset of a known layout is known");
    let action_mode = header.action_mode.clone().unwrap_or_else(|| "absolute".into());

    let mut g = Graph::default();
    let d = input.dim();
    let mut x = "obs".to_string();
    if features.scaled {
        let (offset, scale): (Vec<f32>, Vec<f32>) = features.list.iter().map(|f| f.affine()).map(|(o, s)| (o as f32, s as f32)).unzip();
        g.constant("obs_offset", &[d as i64], &offset);
        g.constant("obs_scale", &[d as i64], &scale);
        x = g.node("Sub", &[&x, "obs_offset"], "obs_centred", vec![]);
        x = g.node("Div", &[&x, "obs_scale"], "obs_scaled", vec![]);
    }
    let activation = match net.arch.activation {
        pnp_common::nets::Activation::Tanh => "Tanh",
        pnp_common::nets::Activation::Relu => "Relu",
    };
    let layers = net.policy.latent.layers();
    for (i, layer) in layers.iter().enumerate() {
        x = g.gemm(&format!("pi_{i}"), &x, layer)?;
        x = g.node(activation, &[&x], &format!("pi_{i}_{}", activation.to_lowercase()), vec![]);
    }
    let mean = g.gemm("action_net", &x, &net.policy.action_net)?;
    let mean = g.node("Identity", &[&mean], "action_mean", vec![]);
    g.constant("action_low", &[], &[-1.0]);
    g.constant("action_high", &[], &[1.0]);
    g.node("Clip", &[&mean, "action_low", "action_high"], "action", vec![]);

    let mut motion = cell.motion.clone();
    if let Some(m) = pnp_common::runspec::ActionModeName::parse(&action_mode) {
        motion.action_mode = m.into();
    }
    let meta: BTreeMap<&str, String> = BTreeMap::from([
        ("pnp.format", FORMAT.to_string()),
        ("pnp.source", policy.file_name().map(|f| f.to_string_lossy().to_string()).unwrap_or_default()),
        ("pnp.source_sha256", hex::encode(Sha256::digest(&bytes))),
        ("pnp.layout", input.name.clone()),
        ("pnp.layout_hash", input.hash()),
        ("pnp.features", serde_json::to_string(&input.features)?),
        ("pnp.trained_layout", trained.name.clone()),
        ("pnp.trained_layout_hash", trained.hash()),
        ("pnp.observation_scaling", if features.scaled { "folded in (obs_offset, obs_scale): feed raw features" } else { "none" }.to_string()),
        ("pnp.actions", serde_json::to_string(&ACTION_NAMES)?),
        ("pnp.action_mode", action_mode.clone()),
        ("pnp.scenario", cell.scenario.clone()),
        ("pnp.motion", serde_json::to_string(&motion)?),
        ("pnp.action_filter", serde_json::to_string(&motion.filter)?),
    ]);
    let model = pb::ModelProto {
        ir_version: IR_VERSION,
        opset_import: vec![pb::OperatorSetIdProto { domain: String::new(), version: OPSET }],
        producer_name: "pnp".into(),
        producer_version: env!("CARGO_PKG_VERSION").into(),
        doc_string: format!("pnp policy {}: the deterministic action (the Gaussian's mean, clipped to [-1, 1]) for raw `{}` observations", policy.display(), input.name),
        graph: Some(pb::GraphProto {
            name: "pnp_policy".into(),
            node: g.nodes,
            initializer: g.initializers,
            input: vec![value_info("obs", d as i64, &format!("raw features: {}", input.features.join(", ")))],
            output: vec![
                value_info("action", pnp_workcell::task::ACT_DIM as i64, "[x, y, z, phi, g] in [-1, 1]: what the cell is fed"),
                value_info("action_mean", pnp_workcell::task::ACT_DIM as i64, "the Gaussian's mean before the clip"),
            ],
            ..Default::default()
        }),
        metadata_props: meta.into_iter().map(|(key, value)| pb::StringStringEntryProto { key: key.into(), value }).collect(),
        ..Default::default()
    };
    let encoded = model.encode_to_vec();
    pnp_common::atomic_file::write_atomic(out, &encoded).with_context(|| format!("writing {}", out.display()))?;
    Ok(Exported {
        out: out.display().to_string(),
        input_layout: input.name.clone(),
        trained_layout: trained.name.clone(),
        obs_dim: d,
        action_mode,
        hidden: net.arch.pi_hidden.clone(),
        bytes: encoded.len(),
    })
}

/// A saved actor-critic with what its header says.
struct Checkpoint {
    bytes: Vec<u8>,
    header: pnp_common::nets::checkpoint::NetHeader,
    /// The layout it was trained on.
    trained: pnp_common::ObsLayout,
    net: pnp_common::nets::LoadedActorCritic,
}

impl Checkpoint {
    fn read(policy: &Path) -> Result<Checkpoint> {
        let bytes = std::fs::read(policy).with_context(|| format!("reading the policy {}", policy.display()))?;
        let (header, _) = pnp_common::nets::checkpoint::decode_net(policy, &bytes, pnp_common::nets::NET_ACTOR_CRITIC)?;
        let trained = obs::layout(&header.layout_name).with_context(|| format!("{}: unknown observation layout `{}`", policy.display(), header.layout_name))?;
        let net = pnp_common::nets::load_actor_critic_bytes(policy, &bytes, &trained, tch::Device::Cpu)?;
        Ok(Checkpoint { bytes, header, trained, net })
    }
}

/// The nodes and weights of the graph under construction.
#[derive(Default)]
struct Graph {
    nodes: Vec<pb::NodeProto>,
    initializers: Vec<pb::TensorProto>,
}

impl Graph {
    fn constant(&mut self, name: &str, dims: &[i64], values: &[f32]) {
        self.initializers.push(pb::TensorProto {
            name: name.into(),
            dims: dims.to_vec(),
            data_type: pb::tensor_proto::DataType::Float as i32,
            raw_data: values.iter().flat_map(|v| v.to_le_bytes()).collect(),
            ..Default::default()
        });
    }

    /// Adds one node whose output is named `out`; returns `out`.
    fn node(&mut self, op: &str, inputs: &[&str], out: &str, attribute: Vec<pb::AttributeProto>) -> String {
        self.nodes.push(pb::NodeProto {
            op_type: op.into(),
            name: out.into(),
            input: inputs.iter().map(|s| s.to_string()).collect(),
            output: vec![out.into()],
            attribute,
            ..Default::default()
        });
        out.to_string()
    }

    /// `x W^T + b` for a linear layer (tch stores `W` as `[out, in]`: Gemm with transB).
    fn gemm(&mut self, name: &str, x: &str, layer: &tch::nn::Linear) -> Result<String> {
        let (w, b) = (format!("{name}_weight"), format!("{name}_bias"));
        self.constant(&w, &layer.ws.size(), &floats(&layer.ws)?);
        let bias = layer.bs.as_ref().context("a linear layer without a bias")?;
        self.constant(&b, &bias.size(), &floats(bias)?);
        let trans_b = pb::AttributeProto { name: "transB".into(), r#type: pb::attribute_proto::AttributeType::Int as i32, i: 1, ..Default::default() };
        Ok(self.node("Gemm", &[x, &w, &b], name, vec![trans_b]))
    }
}

fn floats(t: &tch::Tensor) -> Result<Vec<f32>> {
    Ok(Vec::<f32>::try_from(t.detach().to_kind(tch::Kind::Float).flatten(0, -1))?)
}

/// A float32 `[batch, width]` tensor's description.
fn value_info(name: &str, width: i64, doc: &str) -> pb::ValueInfoProto {
    use pb::tensor_shape_proto::{dimension::Value, Dimension};
    let dim = |v| Dimension { value: Some(v), ..Default::default() };
    pb::ValueInfoProto {
        name: name.into(),
        doc_string: doc.into(),
        r#type: Some(pb::TypeProto {
            value: Some(pb::type_proto::Value::TensorType(pb::type_proto::Tensor {
                elem_type: pb::tensor_proto::DataType::Float as i32,
                shape: Some(pb::TensorShapeProto { dim: vec![dim(Value::DimParam("batch".into())), dim(Value::DimValue(width))] }),
            })),
            ..Default::default()
        }),
    }
}

/// Whether `path` names an ONNX file (by its extension).
pub fn is_onnx(path: &Path) -> bool {
    path.extension().is_some_and(|e| e.eq_ignore_ascii_case("onnx"))
}

/// An exported policy, run with tract on one observation at a time.
pub struct OnnxPolicy {
    plan: TypedSimpleState,
    /// The raw layout the graph is fed (`pnp.layout`).
    pub layout: String,
    pub action_mode: String,
    dim: usize,
}

impl OnnxPolicy {
    /// Loads a file `pnp export onnx` wrote; refuses another file, or one whose layout this
    /// build does not know by the same features (its hash).
    pub fn load(path: &Path) -> Result<OnnxPolicy> {
        let onnx = tract_onnx::onnx();
        let proto = onnx.proto_model_for_path(path).map_err(|e| anyhow::anyhow!("{}: not a readable ONNX model: {e}", path.display()))?;
        let metadata: BTreeMap<String, String> = proto.metadata_props.iter().map(|p| (p.key.clone(), p.value.clone())).collect();
        let get = |k: &str| metadata.get(k).cloned().with_context(|| format!("{}: no `{k}` in its metadata: not a policy `pnp export onnx` wrote", path.display()));
        let format = get("pnp.format")?;
        ensure!(format == FORMAT, "{}: format `{format}`; this build reads `{FORMAT}`", path.display());
        let layout = get("pnp.layout")?;
        let known = obs::layout(&layout).with_context(|| format!("{}: observation layout `{layout}` is unknown here", path.display()))?;
        let hash = get("pnp.layout_hash")?;
        if known.hash() != hash {
            bail!("{}: layout `{layout}` hashes to {hash} in the file and to {} here: the feature lists differ", path.display(), known.hash());
        }
        let dim = known.dim();
        let model = onnx
            .model_for_proto_model(&proto)
            .and_then(|m| m.with_input_fact(0, f32::fact([1, dim]).into()))
            .and_then(|m| m.into_optimized())
            .and_then(|m| m.into_runnable())
            .map_err(|e| anyhow::anyhow!("{}: tract cannot run it: {e}", path.display()))?;
        let plan = model.spawn().map_err(|e| anyhow::anyhow!("{}: {e}", path.display()))?;
        Ok(OnnxPolicy { plan, layout, action_mode: get("pnp.action_mode")?, dim })
    }

    /// The graph's `action` for one raw observation.
    pub fn act(&mut self, obs: &[f32]) -> Result<Vec<f32>> {
        ensure!(obs.len() == self.dim, "an observation of {} values; the policy takes {}", obs.len(), self.dim);
        let input = Tensor::from_shape(&[1, self.dim], obs)?;
        let out = self.plan.run(tvec!(input.into()))?;
        Ok(out[0].to_plain_array_view::<f32>()?.iter().copied().collect())
    }
}

/// Observations from rollouts of the checkpoint itself in `cell` (its mean action, clipped, as
/// `pnp eval` drives it; episode i from home with `seed + i`), `steps` of them, with pnp's
/// libtorch action for each: a reference set that another runtime's output is checked against.
/// Returns the safetensors bytes: `obs [steps, D]` (raw features, the graph's input) and
/// `action [steps, 5]`.
pub fn record_samples(policy: &Path, cell: &WorkcellConfig, steps: usize, seed: u64) -> Result<Vec<u8>> {
    let Checkpoint { header, net, .. } = Checkpoint::read(policy)?;
    tch::set_num_threads(1);
    let features = obs::features(&header.layout_name).expect("a known layout has features");
    let mut cfg = cell.clone();
    cfg.task.obs_layout = obs::parse_name(&header.layout_name).0.to_string();
    cfg.task.episode_mode = pnp_workcell::config::EpisodeMode::TerminateOnSuccess;
    if let Some(m) = header.action_mode.as_deref().and_then(pnp_common::runspec::ActionModeName::parse) {
        cfg.motion.action_mode = m.into();
    }
    let mut env = pnp_workcell::task::PnpEnv::new(cfg)?;
    let d = env.obs_dim();
    let (mut raw, mut next, mut fed) = (vec![0f32; d], vec![0f32; d], vec![0f32; d]);
    let (mut all_obs, mut all_act) = (Vec::with_capacity(steps * d), Vec::with_capacity(steps * pnp_workcell::task::ACT_DIM));
    let mut episode = 0u64;
    let reset = |env: &mut pnp_workcell::task::PnpEnv, e: u64, raw: &mut [f32]| -> Result<()> {
        env.reset(pnp_common::env::episode_seed(seed, e), pnp_workcell::task::ResetOptions { start: pnp_workcell::task::EpisodeStart::Home, ..Default::default() })?;
        env.observe(raw);
        Ok(())
    };
    reset(&mut env, episode, &mut raw)?;
    while all_obs.len() < steps * d {
        // What the checkpoint is fed: the trained layout's map of these raw features (obs.rs).
        for ((f, r), o) in features.list.iter().zip(&raw).zip(fed.iter_mut()) {
            *o = if features.scaled {
                let (off, scale) = f.affine();
                ((*r as f64 - off) / scale) as f32
            } else {
                *r
            };
        }
        let mean = tch::no_grad(|| net.policy.mean(&tch::Tensor::from_slice(&fed).view([1, d as i64])));
        let a = pnp_common::action::clip(&floats(&mean)?);
        all_obs.extend_from_slice(&raw);
        all_act.extend_from_slice(&a);
        let out = env.step(&a, &mut next)?;
        if out.terminated || out.truncated {
            episode += 1;
            reset(&mut env, episode, &mut raw)?;
        } else {
            raw.copy_from_slice(&next);
        }
    }
    let tensors = BTreeMap::from([
        ("obs".to_string(), tch::Tensor::from_slice(&all_obs).view([steps as i64, d as i64])),
        ("action".to_string(), tch::Tensor::from_slice(&all_act).view([steps as i64, pnp_workcell::task::ACT_DIM as i64])),
    ]);
    let meta = std::collections::HashMap::from([
        ("source".to_string(), policy.display().to_string()),
        ("layout".to_string(), obs::parse_name(&header.layout_name).0.to_string()),
        ("scenario".to_string(), cell.scenario.clone()),
        ("seed".to_string(), seed.to_string()),
        ("episodes".to_string(), (episode + 1).to_string()),
    ]);
    Ok(pnp_common::nets::checkpoint::encode_tensors(&tensors, meta))
}
