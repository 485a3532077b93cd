//! Net files: the weights of one var store in safetensors format, with a header in the
//! safetensors metadata that records what the net is (`net`), its architecture (`arch`, JSON),
//! the observation layout it was trained on (name, hash, dimension), the format version and a
//! SHA-256 over the tensor bytes. Loading refuses a file made for another layout, another
//! architecture, another version, or one whose bytes were damaged, and says which.
//!
//! The same tensor-file helpers ([`encode_tensors`], [`decode_tensors`]) carry the learner's and
//! the discriminator's full training checkpoints.

use std::collections::{BTreeMap, HashMap};
use std::path::{Path, PathBuf};

use safetensors::tensor::{Dtype, TensorView};
use sha2::{Digest, Sha256};
use tch::{nn, Kind, Tensor};

use crate::layout::{LayoutMismatch, ObsLayout};

/// Named tensors and the string metadata of one tensor file.
pub type TensorFile = (BTreeMap<String, Tensor>, HashMap<String, String>);

/// Reads a whole file of tensors written by [`encode_tensors`] (or by the parity scripts).
pub fn read_tensor_file(path: &Path) -> Result<TensorFile, NetFileError> {
    let bytes = std::fs::read(path).map_err(|source| NetFileError::Io { path: path.into(), source })?;
    decode_tensors(path, &bytes)
}

/// The format version written by this code; files of another version are refused.
pub const NET_FILE_VERSION: u32 = 1;
const FORMAT_TAG: &str = "pnp-net";

#[derive(Debug, thiserror::Error)]
pub enum NetFileError {
    #[error("reading {path}: {source}")]
    Io { path: PathBuf, source: std::io::Error },
    #[error("{source}")]
    Write { path: PathBuf, source: crate::atomic_file::WriteError },
    #[error("{path} is not a pnp net file: {why}")]
    NotANetFile { path: PathBuf, why: String },
    #[error("{path} has net format version {found}; this build reads version {supported}")]
    Version { path: PathBuf, found: String, supported: u32 },
    #[error("{path} holds a `{found}` net, expected a `{expected}` net")]
    WrongNet { path: PathBuf, expected: String, found: String },
    #[error("{path}: architecture mismatch: file has {found}, expected {expected}")]
    Architecture { path: PathBuf, expected: String, found: String },
    #[error("{path}: {source}")]
    Layout { path: PathBuf, source: Box<LayoutMismatch> },
    #[error("{path}: checksum mismatch (file damaged): recorded {recorded}, computed {computed}")]
    Checksum { path: PathBuf, recorded: String, computed: String },
    #[error("{path}: tensor `{name}`: {why}")]
    Tensor { path: PathBuf, name: String, why: String },
}

/// Serializes named `f32`/`f64`/`i64` tensors (moved to CPU) with string metadata. A
/// `sha256` entry over all tensor bytes in name order is added to the metadata.
pub fn encode_tensors(tensors: &BTreeMap<String, Tensor>, mut metadata: HashMap<String, String>) -> Vec<u8> {
    let mut owned: Vec<(String, Dtype, Vec<usize>, Vec<u8>)> = Vec::new();
    let mut hasher = Sha256::new();
    for (name, t) in tensors {
        let t = t.to_device(tch::Device::Cpu).contiguous();
        let (dtype, elem) = match t.kind() {
            Kind::Float => (Dtype::F32, 4),
            Kind::Double => (Dtype::F64, 8),
            Kind::Int64 => (Dtype::I64, 8),
            other => panic!("encode_tensors: unsupported kind {other:?} for `{name}`"),
        };
        let numel = t.numel();
        let mut bytes = vec![0u8; numel * elem];
        if numel > 0 {
            // SAFETY: `t` is contiguous on CPU with `numel * elem` bytes.
            unsafe { std::ptr::copy_nonoverlapping(t.data_ptr() as *const u8, bytes.as_mut_ptr(), bytes.len()) };
        }
        hasher.update(name.as_bytes());
        hasher.update(&bytes);
        let shape = t.size().iter().map(|&d| d as usize).collect();
        owned.push((name.clone(), dtype, shape, bytes));
    }
    metadata.insert("sha256".into(), hex::encode(hasher.finalize()));
    let views: Vec<(String, TensorView)> = owned
        .iter()
        .map(|(n, d, s, b)| (n.clone(), TensorView::new(*d, s.clone(), b).expect("consistent tensor view")))
        .collect();
    safetensors::serialize(views, Some(metadata)).expect("safetensors serialization of in-memory tensors")
}

/// Parses bytes written by [`encode_tensors`], verifying the checksum.
pub fn decode_tensors(path: &Path, bytes: &[u8]) -> Result<TensorFile, NetFileError> {
    let not = |why: String| NetFileError::NotANetFile { path: path.to_path_buf(), why };
    let (_, meta) = safetensors::SafeTensors::read_metadata(bytes).map_err(|e| not(e.to_string()))?;
    let metadata = meta.metadata().clone().unwrap_or_default();
    let st = safetensors::SafeTensors::deserialize(bytes).map_err(|e| not(e.to_string()))?;
    let mut names: Vec<String> = st.names().into_iter().map(|s| s.to_string()).collect();
    names.sort();
    let mut hasher = Sha256::new();
    let mut out = BTreeMap::new();
    for name in names {
        let view = st.tensor(&name).map_err(|e| not(e.to_string()))?;
        let kind = match view.dtype() {
            Dtype::F32 => Kind::Float,
            Dtype::F64 => Kind::Double,
            Dtype::I64 => Kind::Int64,
            other => {
                return Err(NetFileError::Tensor { path: path.into(), name, why: format!("unsupported dtype {other:?}") });
            }
        };
        hasher.update(name.as_bytes());
        hasher.update(view.data());
        let shape: Vec<i64> = view.shape().iter().map(|&d| d as i64).collect();
        out.insert(name, Tensor::from_data_size(view.data(), &shape, kind));
    }
    let computed = hex::encode(hasher.finalize());
    match metadata.get("sha256") {
        Some(recorded) if *recorded == computed => {}
        Some(recorded) => {
            return Err(NetFileError::Checksum { path: path.into(), recorded: recorded.clone(), computed });
        }
        None => return Err(not("no sha256 in its metadata".into())),
    }
    Ok((out, metadata))
}

/// What a net file says about itself.
#[derive(Debug, Clone, PartialEq)]
pub struct NetHeader {
    /// What the net is: `gaussian_policy`, `value`, `actor_critic`, `reward`.
    pub net: String,
    /// The architecture as JSON (one of the `*Arch` structs).
    pub arch: serde_json::Value,
    pub layout_name: String,
    pub layout_hash: String,
    pub layout_dim: usize,
    pub version: u32,
    /// What a policy's actions mean (`absolute`, `delta`, `residual`), when the file says so:
    /// a policy file taken out of its run still evaluates in its own action mode.
    pub action_mode: Option<String>,
}

/// The tensors of a var store by name (`/`-joined paths as tch names them).
pub fn var_store_tensors(vs: &nn::VarStore) -> BTreeMap<String, Tensor> {
    vs.variables().into_iter().collect()
}

/// A net file's bytes (what [`save_net`] writes): for sending weights as a versioned,
/// checksummed blob instead of a file.
pub fn encode_net(net: &str, arch: &impl serde::Serialize, layout: &ObsLayout, vs: &nn::VarStore) -> Vec<u8> {
    encode_net_with(net, arch, layout, vs, None)
}

/// [`encode_net`] with the action mode a policy was trained in recorded in the header.
pub fn encode_net_with(net: &str, arch: &impl serde::Serialize, layout: &ObsLayout, vs: &nn::VarStore, action_mode: Option<&str>) -> Vec<u8> {
    let mut meta = HashMap::new();
    if let Some(m) = action_mode {
        meta.insert("action_mode".into(), m.to_string());
    }
    meta.insert("format".into(), FORMAT_TAG.into());
    meta.insert("version".into(), NET_FILE_VERSION.to_string());
    meta.insert("net".into(), net.into());
    meta.insert("arch".into(), serde_json::to_string(arch).expect("arch serializes"));
    meta.insert("layout_name".into(), layout.name.clone());
    meta.insert("layout_hash".into(), layout.hash());
    meta.insert("layout_dim".into(), layout.dim().to_string());
    encode_tensors(&var_store_tensors(vs), meta)
}

/// Writes a net file atomically.
pub fn save_net(path: &Path, net: &str, arch: &impl serde::Serialize, layout: &ObsLayout, vs: &nn::VarStore) -> Result<(), NetFileError> {
    let bytes = encode_net(net, arch, layout, vs);
    crate::write_atomic(path, &bytes).map_err(|source| NetFileError::Write { path: path.into(), source })
}

/// Reads a net file's header and tensors, checking format, version, checksum and that it is a
/// `net` net; the caller checks the layout and architecture (see [`load_net`]).
pub fn read_net_file(path: &Path, net: &str) -> Result<(NetHeader, BTreeMap<String, Tensor>), NetFileError> {
    let bytes = std::fs::read(path).map_err(|source| NetFileError::Io { path: path.into(), source })?;
    decode_net(path, &bytes, net)
}

/// Parses net-file bytes (from a file or a message; `path` only names the source in errors),
/// checking format, version, checksum and that it is a `net` net.
pub fn decode_net(path: &Path, bytes: &[u8], net: &str) -> Result<(NetHeader, BTreeMap<String, Tensor>), NetFileError> {
    let (tensors, meta) = decode_tensors(path, bytes)?;
    let get = |k: &str| {
        meta.get(k).cloned().ok_or_else(|| NetFileError::NotANetFile { path: path.into(), why: format!("no `{k}` in its header") })
    };
    if get("format")? != FORMAT_TAG {
        return Err(NetFileError::NotANetFile { path: path.into(), why: format!("format is `{}`", get("format")?) });
    }
    let version = get("version")?;
    if version != NET_FILE_VERSION.to_string() {
        return Err(NetFileError::Version { path: path.into(), found: version, supported: NET_FILE_VERSION });
    }
    let found_net = get("net")?;
    if found_net != net {
        return Err(NetFileError::WrongNet { path: path.into(), expected: net.into(), found: found_net });
    }
    let arch = serde_json::from_str(&get("arch")?)
        .map_err(|e| NetFileError::NotANetFile { path: path.into(), why: format!("bad arch JSON: {e}") })?;
    let layout_dim = get("layout_dim")?
        .parse()
        .map_err(|e| NetFileError::NotANetFile { path: path.into(), why: format!("bad layout_dim: {e}") })?;
    let header = NetHeader {
        net: found_net,
        arch,
        layout_name: get("layout_name")?,
        layout_hash: get("layout_hash")?,
        layout_dim,
        version: NET_FILE_VERSION,
        action_mode: meta.get("action_mode").cloned(),
    };
    Ok((header, tensors))
}

/// Loads a net file into `vs`, whose net was built with `arch` for `layout`. Refuses, naming
/// the difference: another layout (name, hash, dimension of both), another architecture,
/// missing or misshapen tensors.
pub fn load_net(
    path: &Path,
    net: &str,
    arch: &impl serde::Serialize,
    layout: &ObsLayout,
    vs: &mut nn::VarStore,
) -> Result<NetHeader, NetFileError> {
    let (header, tensors) = read_net_file(path, net)?;
    load_decoded(path, net, header, &tensors, arch, layout, vs)
}

/// The checks and the copy of [`load_net`], for a net file already decoded.
fn load_decoded(
    path: &Path,
    net: &str,
    header: NetHeader,
    tensors: &BTreeMap<String, Tensor>,
    arch: &impl serde::Serialize,
    layout: &ObsLayout,
    vs: &mut nn::VarStore,
) -> Result<NetHeader, NetFileError> {
    layout
        .check(&format!("{net} net"), &header.layout_name, &header.layout_hash, header.layout_dim)
        .map_err(|source| NetFileError::Layout { path: path.into(), source: Box::new(source) })?;
    let expected = serde_json::to_value(arch).expect("arch serializes");
    if expected != header.arch {
        return Err(NetFileError::Architecture { path: path.into(), expected: expected.to_string(), found: header.arch.to_string() });
    }
    copy_into_var_store(path, tensors, vs)?;
    Ok(header)
}

/// Copies every variable of `vs` from `tensors`, checking names and shapes.
pub fn copy_into_var_store(path: &Path, tensors: &BTreeMap<String, Tensor>, vs: &mut nn::VarStore) -> Result<(), NetFileError> {
    let vars = vs.variables();
    for (name, mut var) in vars {
        let src = tensors
            .get(&name)
            .ok_or_else(|| NetFileError::Tensor { path: path.into(), name: name.clone(), why: "missing from the file".into() })?;
        if src.size() != var.size() {
            return Err(NetFileError::Tensor {
                path: path.into(),
                name,
                why: format!("shape {:?} in the file, {:?} in the net", src.size(), var.size()),
            });
        }
        tch::no_grad(|| var.copy_(src));
    }
    Ok(())
}

/// Net kinds as recorded in net files.
pub const NET_REWARD: &str = "reward";
pub const NET_ACTOR_CRITIC: &str = "actor_critic";

/// Reads a reward-net file whose architecture the caller does not know in advance (Stage 2,
/// an evaluation tool): builds the net the header describes and loads it, refusing another
/// layout. Variables live under `reward/` in the returned var store.
pub fn load_reward_net(path: &Path, layout: &ObsLayout, device: tch::Device) -> Result<(nn::VarStore, super::RewardNet), NetFileError> {
    let bytes = std::fs::read(path).map_err(|source| NetFileError::Io { path: path.into(), source })?;
    load_reward_net_bytes(path, &bytes, layout, device)
}

/// As [`load_reward_net`], from the bytes of such a file (a weight blob's payload); `origin`
/// names it in errors.
pub fn load_reward_net_bytes(origin: &Path, bytes: &[u8], layout: &ObsLayout, device: tch::Device) -> Result<(nn::VarStore, super::RewardNet), NetFileError> {
    let path = origin;
    let (header, tensors) = decode_net(path, bytes, NET_REWARD)?;
    let arch: super::RewardNetArch = serde_json::from_value(header.arch.clone())
        .map_err(|e| NetFileError::NotANetFile { path: path.into(), why: format!("reward-net arch: {e}") })?;
    let mut vs = nn::VarStore::new(device);
    let net = super::RewardNet::new(&(vs.root() / "reward"), arch.clone(), &mut super::InitRng::seed_from_u64(0));
    load_decoded(path, NET_REWARD, header, &tensors, &arch, layout, &mut vs)?;
    Ok((vs, net))
}

/// An actor-critic net loaded from its file (for actors: policy inference without the learner).
pub struct LoadedActorCritic {
    pub vs: nn::VarStore,
    pub arch: super::ActorCriticArch,
    pub policy: super::GaussianPolicy,
    pub value: super::ValueNet,
}

/// Reads an actor-critic file (`pi/`, `vf/` variables) written by the learner, building the
/// nets its header describes; refuses another layout.
pub fn load_actor_critic(path: &Path, layout: &ObsLayout, device: tch::Device) -> Result<LoadedActorCritic, NetFileError> {
    let bytes = std::fs::read(path).map_err(|e| NetFileError::Io { path: path.into(), source: e })?;
    load_actor_critic_bytes(path, &bytes, layout, device)
}

/// As [`load_actor_critic`], from the bytes of such a file (a weight blob's payload); `origin`
/// names it in errors.
pub fn load_actor_critic_bytes(origin: &Path, bytes: &[u8], layout: &ObsLayout, device: tch::Device) -> Result<LoadedActorCritic, NetFileError> {
    let path = origin;
    let (header, tensors) = decode_net(path, bytes, NET_ACTOR_CRITIC)?;
    let arch: super::ActorCriticArch = serde_json::from_value(header.arch.clone())
        .map_err(|e| NetFileError::NotANetFile { path: path.into(), why: format!("actor-critic arch: {e}") })?;
    let mut vs = nn::VarStore::new(device);
    let mut rng = super::InitRng::seed_from_u64(0);
    let policy = super::GaussianPolicy::new(&(vs.root() / "pi"), &arch, &mut rng);
    let value = super::ValueNet::new(&(vs.root() / "vf"), &arch, &mut rng);
    load_decoded(path, NET_ACTOR_CRITIC, header, &tensors, &arch, layout, &mut vs)?;
    Ok(LoadedActorCritic { vs, arch, policy, value })
}
