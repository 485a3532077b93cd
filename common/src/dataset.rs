//! Expert demonstrations on disk: the `pnp-demos` format, version 1.
//!
//! One file holds `N` episodes of one phase (`pick` or `place`), each exactly `T` steps, as a
//! [safetensors](https://huggingface.co/docs/safetensors) file that Python reads with
//! `safetensors.numpy`. The full description, field by field, is `docs/dataset-format.md`; in
//! short:
//!
//! | tensor | dtype | shape | holds |
//! |---|---|---|---|
//! | `obs` | f32 | [N, T+1, obs_dim] | observations, the last one is the final next-observation |
//! | `acts` | f32 | [N, T, act_dim] | normalized actions |
//! | `rewards` | f32 | [N, T] | environment reward (informational; AIRL learns its own) |
//! | `dones` | u8 | [N, T] | 1 at the last step only if the episode *terminated* (a time-limit cut is not a done) |
//! | `stage` | u8 | [N, T+1] | the stage flag k in {0, 1, 2}, aligned with `obs` |
//! | `episode_seed` | u64 | [N] | the seed each episode was reset with |
//! | `picked`, `placed`, `seated` | u8 | [N] | per-episode outcome flags |
//!
//! The `__metadata__` string map records the format and its version, the phase, the scenario and
//! its config, the observation layout (name, features, hash), the action size, the horizon, the
//! master seed, the tool that wrote the file, and two SHA-256 checksums: `sha256` over the tensor
//! data section (every byte after the header) and `metadata_sha256` over the other metadata
//! entries, because safetensors itself detects neither a flipped data byte nor an edited value.
//!
//! The writer produces the header itself, with sorted keys, so the same dataset gives the same
//! bytes on every run; the reader parses with the `safetensors` crate.

use std::collections::BTreeMap;
use std::fmt;
use std::path::{Path, PathBuf};
use std::str::FromStr;

use sha2::{Digest, Sha256};

use crate::atomic_file::WriteError;
use crate::layout::{LayoutMismatch, ObsLayout};

/// The value of the `format` metadata entry.
pub const FORMAT_NAME: &str = "pnp-demos";
/// The format version this build writes and the only one it reads. Bump it for any change that
/// a version-1 reader would misread (see `docs/dataset-format.md`, "Versioning").
pub const FORMAT_VERSION: u32 = 1;
/// The largest stage flag: 0 approaching the pick, 1 pallet gripped, 2 pallet placed.
pub const MAX_STAGE: u8 = 2;

/// Metadata keys this format defines; [`DemoMeta::extra`] may not use them.
pub const RESERVED_KEYS: &[&str] = &[
    "format",
    "format_version",
    "phase",
    "scenario",
    "obs_layout_name",
    "obs_layout_hash",
    "obs_features",
    "act_dim",
    "horizon",
    "seed",
    "created_by",
    "scenario_config",
    "sha256",
    "metadata_sha256",
];

/// Which half of the task a file's episodes demonstrate.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum DemoPhase {
    Pick,
    Place,
}

impl DemoPhase {
    pub fn as_str(self) -> &'static str {
        match self {
            DemoPhase::Pick => "pick",
            DemoPhase::Place => "place",
        }
    }
}

impl fmt::Display for DemoPhase {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.as_str())
    }
}

impl FromStr for DemoPhase {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        match s {
            "pick" => Ok(DemoPhase::Pick),
            "place" => Ok(DemoPhase::Place),
            other => Err(format!("unknown phase `{other}`, expected `pick` or `place`")),
        }
    }
}

/// What a file says about its episodes, besides the tensors.
#[derive(Debug, Clone, PartialEq)]
pub struct DemoMeta {
    pub phase: DemoPhase,
    /// The scenario preset's name: `smooth`, `worn`, `harsh` or a user's own.
    pub scenario: String,
    /// The observation layout of `obs`; its name, features and hash are all recorded.
    pub layout: ObsLayout,
    /// Values per action (5 for [x, y, z, phi, g]).
    pub act_dim: usize,
    /// Steps per episode, T. Every episode has exactly this many.
    pub horizon: usize,
    /// The master seed the episode seeds were drawn from.
    pub seed: u64,
    /// The tool and its version, for example `pnp demos 0.1.0`.
    pub created_by: String,
    /// The scenario's full configuration (written as compact JSON).
    pub scenario_config: serde_json::Value,
    /// Further string entries (noise settings, expert version, ...), kept on a round trip.
    /// Keys may not be in [`RESERVED_KEYS`].
    pub extra: BTreeMap<String, String>,
}

/// Per-episode outcome flags (WORKCELL.md, "Success and safety").
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct Outcome {
    pub picked: bool,
    pub placed: bool,
    pub seated: bool,
}

/// One episode, borrowed: what [`DemoDataset::push_episode`] takes and [`DemoDataset::episode`]
/// gives back.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Episode<'a> {
    /// The seed the episode was reset with.
    pub seed: u64,
    /// shape: [T+1, obs_dim], row-major; row T is the observation after the last action.
    pub obs: &'a [f32],
    /// shape: [T, act_dim]
    pub acts: &'a [f32],
    /// shape: [T]
    pub rewards: &'a [f32],
    /// shape: [T+1], the stage flag of each observation.
    pub stage: &'a [u8],
    /// The episode ended in a terminal state at its last step (`dones[T-1] = 1`). False for a
    /// time-limit cut, which is what a fixed horizon normally gives.
    pub terminated: bool,
    pub outcome: Outcome,
}

/// One (s, a, s') transition for AIRL.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Transition<'a> {
    pub episode: usize,
    pub step: usize,
    /// shape: [obs_dim]
    pub obs: &'a [f32],
    /// shape: [act_dim]
    pub act: &'a [f32],
    /// shape: [obs_dim]
    pub next_obs: &'a [f32],
    pub reward: f32,
    /// `next_obs` is terminal (its potential h(s') counts as zero in AIRL's shaping).
    pub done: bool,
    pub stage: u8,
    pub next_stage: u8,
}

/// Everything that can go wrong building, writing or reading a demonstration file.
#[derive(Debug, thiserror::Error)]
pub enum DatasetError {
    #[error("reading demonstrations {}: {source}", path.display())]
    Io {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("writing demonstrations {}: {source}", path.display())]
    Write {
        path: PathBuf,
        #[source]
        source: WriteError,
    },
    #[error(
        "demonstrations {} are truncated: the header declares {expected_bytes} bytes, the file has {actual_bytes}",
        path.display()
    )]
    Truncated { path: PathBuf, expected_bytes: u64, actual_bytes: u64 },
    #[error("{} is not a readable safetensors file: {detail}", path.display())]
    Malformed { path: PathBuf, detail: String },
    #[error(
        "{} is not a pnp demonstration file: metadata `format` is {}, expected \"{FORMAT_NAME}\"",
        path.display(),
        found.as_deref().map(|f| format!("\"{f}\"")).unwrap_or_else(|| "missing".into())
    )]
    WrongFormat { path: PathBuf, found: Option<String> },
    #[error(
        "{} has demonstration format version \"{found}\"; this build reads version {supported} only",
        path.display()
    )]
    UnsupportedVersion { path: PathBuf, found: String, supported: u32 },
    #[error(
        "demonstrations {} are damaged: the SHA-256 of the {section} is {actual}, the file records {recorded}",
        path.display()
    )]
    ChecksumMismatch { path: PathBuf, section: &'static str, recorded: String, actual: String },
    #[error("demonstrations {}: metadata `{key}` is missing", path.display())]
    MissingMetadata { path: PathBuf, key: &'static str },
    #[error("demonstrations {}: metadata `{key}` is invalid: {detail}", path.display())]
    BadMetadata { path: PathBuf, key: String, detail: String },
    #[error("{source}")]
    Layout {
        path: PathBuf,
        #[source]
        source: Box<LayoutMismatch>,
    },
    #[error("demonstrations {}: tensor `{tensor}` is missing", path.display())]
    MissingTensor { path: PathBuf, tensor: &'static str },
    #[error("demonstrations {}: tensor `{tensor}` {detail}", path.display())]
    BadTensor { path: PathBuf, tensor: &'static str, detail: String },
    #[error("episode {episode}: `{tensor}` {detail}")]
    BadEpisode { episode: usize, tensor: &'static str, detail: String },
    #[error("invalid demonstration metadata: {0}")]
    BadMeta(String),
}

/// N episodes of one phase, each of exactly `meta.horizon` steps. Built with
/// [`DemoDataset::new`] and [`DemoDataset::push_episode`], or read from a file; the shapes are
/// checked on the way in, so a `DemoDataset` is always consistent.
#[derive(Debug, Clone, PartialEq)]
pub struct DemoDataset {
    meta: DemoMeta,
    /// shape: [N, T+1, obs_dim]
    obs: Vec<f32>,
    /// shape: [N, T, act_dim]
    acts: Vec<f32>,
    /// shape: [N, T]
    rewards: Vec<f32>,
    /// shape: [N, T]; only the last step of an episode may be set.
    dones: Vec<bool>,
    /// shape: [N, T+1]
    stage: Vec<u8>,
    /// shape: [N]
    episode_seed: Vec<u64>,
    /// shape: [N] each
    picked: Vec<bool>,
    placed: Vec<bool>,
    seated: Vec<bool>,
}

impl DemoDataset {
    /// An empty dataset; fails when the metadata cannot describe a valid file (zero sizes, an
    /// extra key that collides with a reserved one).
    pub fn new(meta: DemoMeta) -> Result<Self, DatasetError> {
        validate_meta(&meta).map_err(DatasetError::BadMeta)?;
        Ok(Self {
            meta,
            obs: Vec::new(),
            acts: Vec::new(),
            rewards: Vec::new(),
            dones: Vec::new(),
            stage: Vec::new(),
            episode_seed: Vec::new(),
            picked: Vec::new(),
            placed: Vec::new(),
            seated: Vec::new(),
        })
    }

    /// Reserves room for `episodes` more episodes.
    pub fn reserve(&mut self, episodes: usize) {
        let (t, od, ad) = (self.meta.horizon, self.obs_dim(), self.meta.act_dim);
        self.obs.reserve(episodes * (t + 1) * od);
        self.acts.reserve(episodes * t * ad);
        self.rewards.reserve(episodes * t);
        self.dones.reserve(episodes * t);
        self.stage.reserve(episodes * (t + 1));
        self.episode_seed.reserve(episodes);
        self.picked.reserve(episodes);
        self.placed.reserve(episodes);
        self.seated.reserve(episodes);
    }

    /// Appends one episode after checking its shapes (against the horizon, the layout's size
    /// and `act_dim`), that its numbers are finite and its stage flags in 0..=2. On error the
    /// dataset is unchanged.
    pub fn push_episode(&mut self, ep: Episode<'_>) -> Result<(), DatasetError> {
        let index = self.len();
        check_episode(&ep, self.meta.horizon, self.obs_dim(), self.meta.act_dim)
            .map_err(|(tensor, detail)| DatasetError::BadEpisode { episode: index, tensor, detail })?;
        self.obs.extend_from_slice(ep.obs);
        self.acts.extend_from_slice(ep.acts);
        self.rewards.extend_from_slice(ep.rewards);
        let t = self.meta.horizon;
        self.dones.extend((0..t).map(|i| ep.terminated && i + 1 == t));
        self.stage.extend_from_slice(ep.stage);
        self.episode_seed.push(ep.seed);
        self.picked.push(ep.outcome.picked);
        self.placed.push(ep.outcome.placed);
        self.seated.push(ep.outcome.seated);
        Ok(())
    }

    pub fn meta(&self) -> &DemoMeta {
        &self.meta
    }

    /// Number of episodes, N.
    pub fn len(&self) -> usize {
        self.episode_seed.len()
    }

    pub fn is_empty(&self) -> bool {
        self.episode_seed.is_empty()
    }

    /// Steps per episode, T.
    pub fn horizon(&self) -> usize {
        self.meta.horizon
    }

    pub fn obs_dim(&self) -> usize {
        self.meta.layout.dim()
    }

    pub fn act_dim(&self) -> usize {
        self.meta.act_dim
    }

    /// shape: [N, T+1, obs_dim], row-major.
    pub fn obs(&self) -> &[f32] {
        &self.obs
    }

    /// shape: [N, T, act_dim], row-major.
    pub fn acts(&self) -> &[f32] {
        &self.acts
    }

    /// shape: [N, T]
    pub fn rewards(&self) -> &[f32] {
        &self.rewards
    }

    /// shape: [N, T]; true only at the last step of a terminated episode.
    pub fn dones(&self) -> &[bool] {
        &self.dones
    }

    /// shape: [N, T+1]
    pub fn stage(&self) -> &[u8] {
        &self.stage
    }

    /// shape: [N]
    pub fn episode_seeds(&self) -> &[u64] {
        &self.episode_seed
    }

    /// The outcome flags of episode `i`. Panics when `i >= len()`.
    pub fn outcome(&self, i: usize) -> Outcome {
        Outcome { picked: self.picked[i], placed: self.placed[i], seated: self.seated[i] }
    }

    /// Episode `i`, borrowed. Panics when `i >= len()`.
    pub fn episode(&self, i: usize) -> Episode<'_> {
        let (t, od, ad) = (self.meta.horizon, self.obs_dim(), self.meta.act_dim);
        Episode {
            seed: self.episode_seed[i],
            obs: &self.obs[i * (t + 1) * od..(i + 1) * (t + 1) * od],
            acts: &self.acts[i * t * ad..(i + 1) * t * ad],
            rewards: &self.rewards[i * t..(i + 1) * t],
            stage: &self.stage[i * (t + 1)..(i + 1) * (t + 1)],
            terminated: self.dones[(i + 1) * t - 1],
            outcome: self.outcome(i),
        }
    }

    pub fn episodes(&self) -> impl ExactSizeIterator<Item = Episode<'_>> + '_ {
        (0..self.len()).map(|i| self.episode(i))
    }

    /// Every (s, a, s', done) transition, episode by episode: N * T of them.
    pub fn transitions(&self) -> impl ExactSizeIterator<Item = Transition<'_>> + '_ {
        let (t, od, ad) = (self.meta.horizon, self.obs_dim(), self.meta.act_dim);
        (0..self.len() * t).map(move |k| {
            let (episode, step) = (k / t, k % t);
            let o = (episode * (t + 1) + step) * od;
            let s = episode * (t + 1) + step;
            Transition {
                episode,
                step,
                obs: &self.obs[o..o + od],
                act: &self.acts[k * ad..(k + 1) * ad],
                next_obs: &self.obs[o + od..o + 2 * od],
                reward: self.rewards[k],
                done: self.dones[k],
                stage: self.stage[s],
                next_stage: self.stage[s + 1],
            }
        })
    }

    /// The file's bytes: a safetensors file with sorted keys, deterministic for a given dataset.
    pub fn to_bytes(&self) -> Vec<u8> {
        let (n, t, od, ad) = (self.len(), self.meta.horizon, self.obs_dim(), self.meta.act_dim);
        let as_u8 = |v: &[bool]| v.iter().map(|&b| u8::from(b)).collect::<Vec<u8>>();
        // Tensors in order of decreasing alignment, then by name (as the safetensors crate does),
        // so that every tensor starts at a multiple of its element size.
        let tensors: [(&str, &str, Vec<usize>, Vec<u8>); 9] = [
            ("episode_seed", "U64", vec![n], le_bytes_u64(&self.episode_seed)),
            ("acts", "F32", vec![n, t, ad], le_bytes_f32(&self.acts)),
            ("obs", "F32", vec![n, t + 1, od], le_bytes_f32(&self.obs)),
            ("rewards", "F32", vec![n, t], le_bytes_f32(&self.rewards)),
            ("dones", "U8", vec![n, t], as_u8(&self.dones)),
            ("picked", "U8", vec![n], as_u8(&self.picked)),
            ("placed", "U8", vec![n], as_u8(&self.placed)),
            ("seated", "U8", vec![n], as_u8(&self.seated)),
            ("stage", "U8", vec![n, t + 1], self.stage.clone()),
        ];

        let mut header = serde_json::Map::new();
        let mut data: Vec<u8> = Vec::with_capacity(tensors.iter().map(|x| x.3.len()).sum());
        let mut infos = BTreeMap::new();
        for (name, dtype, shape, bytes) in &tensors {
            let start = data.len();
            data.extend_from_slice(bytes);
            infos.insert(
                *name,
                serde_json::json!({ "dtype": dtype, "shape": shape, "data_offsets": [start, data.len()] }),
            );
        }

        let mut meta = self.metadata_map();
        let metadata_sha = metadata_sha256(&meta);
        meta.insert("sha256".into(), hex::encode(Sha256::digest(&data)));
        meta.insert("metadata_sha256".into(), metadata_sha);
        // Insert in sorted order, so the header is the same with or without serde_json's
        // `preserve_order` feature.
        header.insert("__metadata__".into(), serde_json::to_value(&meta).expect("string map"));
        for (name, info) in infos {
            header.insert(name.into(), info);
        }
        let mut header = serde_json::to_vec(&serde_json::Value::Object(header)).expect("json");
        header.resize(header.len().next_multiple_of(8), b' ');

        let mut out = Vec::with_capacity(8 + header.len() + data.len());
        out.extend_from_slice(&(header.len() as u64).to_le_bytes());
        out.extend_from_slice(&header);
        out.extend_from_slice(&data);
        out
    }

    /// Writes the file atomically: a reader sees the old file or the new one, never a mix, and
    /// a failed or killed write leaves the old file as it was.
    pub fn write(&self, path: &Path) -> Result<(), DatasetError> {
        crate::write_atomic(path, &self.to_bytes())
            .map_err(|source| DatasetError::Write { path: path.to_path_buf(), source })
    }

    /// Reads and checks a file. With `expected`, the file's observation layout must match it
    /// (same features in the same order). Refuses truncated and damaged files, other formats
    /// and versions, missing tensors and inconsistent shapes.
    pub fn read(path: &Path, expected: Option<&ObsLayout>) -> Result<Self, DatasetError> {
        let bytes = std::fs::read(path).map_err(|source| DatasetError::Io { path: path.to_path_buf(), source })?;
        Self::from_bytes(&bytes, path, expected)
    }

    /// [`DemoDataset::read`] on bytes already in memory; `path` only names them in errors.
    pub fn from_bytes(bytes: &[u8], path: &Path, expected: Option<&ObsLayout>) -> Result<Self, DatasetError> {
        let p = || path.to_path_buf();
        let header_len = check_length(bytes, path)?;
        let (_, st_meta) = safetensors::SafeTensors::read_metadata(bytes)
            .map_err(|e| DatasetError::Malformed { path: p(), detail: e.to_string() })?;
        let data = &bytes[8 + header_len..];
        let empty = std::collections::HashMap::new();
        let meta_map = st_meta.metadata().as_ref().unwrap_or(&empty);
        let get = |key: &'static str| {
            meta_map.get(key).map(String::as_str).ok_or(DatasetError::MissingMetadata { path: p(), key })
        };

        // Format and version first: another file, or another version's checksums, would only
        // give a confusing checksum error.
        let format = meta_map.get("format");
        if format.map(String::as_str) != Some(FORMAT_NAME) {
            return Err(DatasetError::WrongFormat { path: p(), found: format.cloned() });
        }
        let version = get("format_version")?;
        if version != FORMAT_VERSION.to_string() {
            return Err(DatasetError::UnsupportedVersion {
                path: p(),
                found: version.to_string(),
                supported: FORMAT_VERSION,
            });
        }

        // Checksums before anything is interpreted.
        let recorded = get("sha256")?;
        let actual = hex::encode(Sha256::digest(data));
        if recorded != actual {
            return Err(DatasetError::ChecksumMismatch {
                path: p(),
                section: "tensor data",
                recorded: recorded.to_string(),
                actual,
            });
        }
        let rest: BTreeMap<String, String> = meta_map
            .iter()
            .filter(|(k, _)| k.as_str() != "sha256" && k.as_str() != "metadata_sha256")
            .map(|(k, v)| (k.clone(), v.clone()))
            .collect();
        let recorded = get("metadata_sha256")?;
        let actual = metadata_sha256(&rest);
        if recorded != actual {
            return Err(DatasetError::ChecksumMismatch {
                path: p(),
                section: "metadata",
                recorded: recorded.to_string(),
                actual,
            });
        }

        let meta = parse_meta(&rest, path)?;
        if let Some(expected) = expected {
            expected
                .check(
                    &format!("demonstrations {}", path.display()),
                    &meta.layout.name,
                    &meta.layout.hash(),
                    meta.layout.dim(),
                )
                .map_err(|source| DatasetError::Layout { path: p(), source: Box::new(source) })?;
        }

        // Tensors: dtype and shape, then content.
        let (t, od, ad) = (meta.horizon, meta.layout.dim(), meta.act_dim);
        let tensor = |name: &'static str, dtype: safetensors::Dtype| -> Result<(&[u8], Vec<usize>), DatasetError> {
            let info = st_meta.info(name).ok_or(DatasetError::MissingTensor { path: p(), tensor: name })?;
            if info.dtype != dtype {
                return Err(DatasetError::BadTensor {
                    path: p(),
                    tensor: name,
                    detail: format!("has dtype {:?}, expected {dtype:?}", info.dtype),
                });
            }
            Ok((&data[info.data_offsets.0..info.data_offsets.1], info.shape.clone()))
        };
        use safetensors::Dtype::{F32, U8, U64};
        let (seed_bytes, seed_shape) = tensor("episode_seed", U64)?;
        if seed_shape.len() != 1 {
            return Err(DatasetError::BadTensor {
                path: p(),
                tensor: "episode_seed",
                detail: format!("has shape {seed_shape:?}, expected [N]"),
            });
        }
        let n = seed_shape[0];
        let shaped = |name: &'static str, dtype, expected: Vec<usize>, legend: &str| -> Result<&[u8], DatasetError> {
            let (bytes, shape) = tensor(name, dtype)?;
            if shape != expected {
                return Err(DatasetError::BadTensor {
                    path: p(),
                    tensor: name,
                    detail: format!(
                        "has shape {shape:?}, expected {expected:?} ({legend}; N = {n} from `episode_seed`, T = {t} from `horizon`, obs_dim = {od} from `obs_features`, act_dim = {ad})"
                    ),
                });
            }
            Ok(bytes)
        };
        let obs = from_le_f32(shaped("obs", F32, vec![n, t + 1, od], "[N, T+1, obs_dim]")?);
        let acts = from_le_f32(shaped("acts", F32, vec![n, t, ad], "[N, T, act_dim]")?);
        let rewards = from_le_f32(shaped("rewards", F32, vec![n, t], "[N, T]")?);
        let dones = shaped("dones", U8, vec![n, t], "[N, T]")?;
        let stage = shaped("stage", U8, vec![n, t + 1], "[N, T+1]")?;
        let picked = shaped("picked", U8, vec![n], "[N]")?;
        let placed = shaped("placed", U8, vec![n], "[N]")?;
        let seated = shaped("seated", U8, vec![n], "[N]")?;
        let seeds = from_le_u64(seed_bytes);

        let flags = |name: &'static str, v: &[u8]| -> Result<Vec<bool>, DatasetError> {
            match v.iter().position(|&b| b > 1) {
                Some(i) => Err(DatasetError::BadTensor {
                    path: p(),
                    tensor: name,
                    detail: format!("holds {} at flat index {i}; flags are 0 or 1", v[i]),
                }),
                None => Ok(v.iter().map(|&b| b == 1).collect()),
            }
        };
        let dones = flags("dones", dones)?;
        if let Some(k) = (0..n * t).find(|&k| dones[k] && k % t + 1 != t) {
            return Err(DatasetError::BadTensor {
                path: p(),
                tensor: "dones",
                detail: format!(
                    "is set at step {} of episode {}; only the last step ({}) of an episode can be terminal",
                    k % t,
                    k / t,
                    t - 1
                ),
            });
        }
        let ds = DemoDataset {
            meta,
            obs,
            acts,
            rewards,
            dones,
            stage: stage.to_vec(),
            episode_seed: seeds,
            picked: flags("picked", picked)?,
            placed: flags("placed", placed)?,
            seated: flags("seated", seated)?,
        };
        for i in 0..n {
            check_episode(&ds.episode(i), t, od, ad).map_err(|(tensor, detail)| DatasetError::BadTensor {
                path: p(),
                tensor,
                detail: format!("in episode {i}: {detail}"),
            })?;
        }
        Ok(ds)
    }

    /// The metadata entries other than the two checksums.
    fn metadata_map(&self) -> BTreeMap<String, String> {
        let m = &self.meta;
        let mut map = m.extra.clone();
        let mut put = |k: &str, v: String| {
            map.insert(k.to_string(), v);
        };
        put("format", FORMAT_NAME.into());
        put("format_version", FORMAT_VERSION.to_string());
        put("phase", m.phase.as_str().into());
        put("scenario", m.scenario.clone());
        put("obs_layout_name", m.layout.name.clone());
        put("obs_layout_hash", m.layout.hash());
        put("obs_features", serde_json::to_string(&m.layout.features).expect("json"));
        put("act_dim", m.act_dim.to_string());
        put("horizon", m.horizon.to_string());
        put("seed", m.seed.to_string());
        put("created_by", m.created_by.clone());
        put("scenario_config", serde_json::to_string(&m.scenario_config).expect("json"));
        map
    }
}

/// SHA-256 over the metadata entries in key order, each key and value preceded by its length in
/// bytes as a little-endian u64 (unambiguous whatever the strings hold). Python:
/// `b"".join(struct.pack("<Q", len(x)) + x for k in sorted(m) for x in (k.encode(), m[k].encode()))`.
fn metadata_sha256(entries: &BTreeMap<String, String>) -> String {
    let mut h = Sha256::new();
    for (k, v) in entries {
        for s in [k, v] {
            h.update((s.len() as u64).to_le_bytes());
            h.update(s.as_bytes());
        }
    }
    hex::encode(h.finalize())
}

/// Checks that the file is as long as its header says, before the safetensors parser (whose
/// errors do not say "truncated") sees it. Returns the header's length.
fn check_length(bytes: &[u8], path: &Path) -> Result<usize, DatasetError> {
    let truncated = |expected: u64| DatasetError::Truncated {
        path: path.to_path_buf(),
        expected_bytes: expected,
        actual_bytes: bytes.len() as u64,
    };
    let Some(head) = bytes.get(..8) else { return Err(truncated(8)) };
    let n = u64::from_le_bytes(head.try_into().expect("8 bytes"));
    if n > 100_000_000 {
        return Err(DatasetError::Malformed {
            path: path.to_path_buf(),
            detail: format!("the header length field says {n} bytes (over safetensors' 100 MB limit)"),
        });
    }
    let n = n as usize;
    let Some(header) = bytes.get(8..8 + n) else { return Err(truncated(8 + n as u64)) };
    let header: serde_json::Map<String, serde_json::Value> = serde_json::from_slice(header)
        .map_err(|e| DatasetError::Malformed { path: path.to_path_buf(), detail: format!("header: {e}") })?;
    let data_end = header
        .iter()
        .filter(|(k, _)| k.as_str() != "__metadata__")
        .filter_map(|(_, v)| v.get("data_offsets")?.get(1)?.as_u64())
        .max()
        .unwrap_or(0);
    let expected = (8 + n as u64).saturating_add(data_end);
    match (bytes.len() as u64).cmp(&expected) {
        std::cmp::Ordering::Less => Err(truncated(expected)),
        std::cmp::Ordering::Greater => Err(DatasetError::Malformed {
            path: path.to_path_buf(),
            detail: format!("{} bytes after the last tensor", bytes.len() as u64 - expected),
        }),
        std::cmp::Ordering::Equal => Ok(n),
    }
}

fn validate_meta(m: &DemoMeta) -> Result<(), String> {
    if m.horizon == 0 {
        return Err("`horizon` must be at least 1".into());
    }
    if m.act_dim == 0 {
        return Err("`act_dim` must be at least 1".into());
    }
    if m.layout.dim() == 0 {
        return Err(format!("observation layout `{}` has no features", m.layout.name));
    }
    if let Some(k) = m.extra.keys().find(|k| RESERVED_KEYS.contains(&k.as_str())) {
        return Err(format!("extra metadata key `{k}` is reserved by the format"));
    }
    Ok(())
}

fn parse_meta(map: &BTreeMap<String, String>, path: &Path) -> Result<DemoMeta, DatasetError> {
    let p = || path.to_path_buf();
    let get = |key: &'static str| map.get(key).ok_or(DatasetError::MissingMetadata { path: p(), key });
    let bad = |key: &str, detail: String| DatasetError::BadMetadata { path: p(), key: key.into(), detail };
    let int = |key: &'static str| -> Result<u64, DatasetError> {
        let v = get(key)?;
        v.parse::<u64>().map_err(|e| bad(key, format!("\"{v}\" is not a whole number: {e}")))
    };

    let phase = get("phase")?.parse::<DemoPhase>().map_err(|e| bad("phase", e))?;
    let features: Vec<String> = serde_json::from_str(get("obs_features")?)
        .map_err(|e| bad("obs_features", format!("not a JSON list of strings: {e}")))?;
    let layout = ObsLayout { name: get("obs_layout_name")?.clone(), features };
    let recorded_hash = get("obs_layout_hash")?;
    if *recorded_hash != layout.hash() {
        return Err(bad(
            "obs_layout_hash",
            format!("records {recorded_hash}, but the recorded `obs_features` hash to {}", layout.hash()),
        ));
    }
    let scenario_config =
        serde_json::from_str(get("scenario_config")?).map_err(|e| bad("scenario_config", format!("not JSON: {e}")))?;
    let meta = DemoMeta {
        phase,
        scenario: get("scenario")?.clone(),
        layout,
        act_dim: int("act_dim")? as usize,
        horizon: int("horizon")? as usize,
        seed: int("seed")?,
        created_by: get("created_by")?.clone(),
        scenario_config,
        extra: map
            .iter()
            .filter(|(k, _)| !RESERVED_KEYS.contains(&k.as_str()))
            .map(|(k, v)| (k.clone(), v.clone()))
            .collect(),
    };
    validate_meta(&meta).map_err(|detail| DatasetError::BadMetadata { path: p(), key: "(all)".into(), detail })?;
    Ok(meta)
}

/// Shapes, finiteness and stage range of one episode; the error names the tensor.
fn check_episode(ep: &Episode<'_>, t: usize, od: usize, ad: usize) -> Result<(), (&'static str, String)> {
    let len = |name: &'static str, got: usize, shape: [usize; 2], legend: &str| {
        let want = shape[0] * shape[1];
        if got == want {
            Ok(())
        } else {
            Err((name, format!("has {got} values, expected {want} = {shape:?} ({legend})")))
        }
    };
    len("obs", ep.obs.len(), [t + 1, od], "[T+1, obs_dim]")?;
    len("acts", ep.acts.len(), [t, ad], "[T, act_dim]")?;
    len("rewards", ep.rewards.len(), [t, 1], "[T]")?;
    len("stage", ep.stage.len(), [t + 1, 1], "[T+1]")?;
    for (name, v, width) in [("obs", ep.obs, od), ("acts", ep.acts, ad), ("rewards", ep.rewards, 1)] {
        if let Some(i) = v.iter().position(|x| !x.is_finite()) {
            return Err((name, format!("holds {} at step {}, index {}", v[i], i / width, i % width)));
        }
    }
    if let Some(i) = ep.stage.iter().position(|&s| s > MAX_STAGE) {
        return Err(("stage", format!("holds {} at step {i}; the stage flag is 0, 1 or 2", ep.stage[i])));
    }
    Ok(())
}

fn le_bytes_f32(v: &[f32]) -> Vec<u8> {
    v.iter().flat_map(|x| x.to_le_bytes()).collect()
}

fn le_bytes_u64(v: &[u64]) -> Vec<u8> {
    v.iter().flat_map(|x| x.to_le_bytes()).collect()
}

fn from_le_f32(b: &[u8]) -> Vec<f32> {
    b.chunks_exact(4).map(|c| f32::from_le_bytes(c.try_into().expect("4 bytes"))).collect()
}

fn from_le_u64(b: &[u8]) -> Vec<u64> {
    b.chunks_exact(8).map(|c| u64::from_le_bytes(c.try_into().expect("8 bytes"))).collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    fn layout() -> ObsLayout {
        ObsLayout::new("thesis", &["ee_x", "ee_y", "ee_z", "phi", "stage", "e_pick", "e_place", "active_pallet"])
    }

    fn meta(horizon: usize) -> DemoMeta {
        let mut extra = BTreeMap::new();
        extra.insert("expert_version".to_string(), "3".to_string());
        DemoMeta {
            phase: DemoPhase::Pick,
            scenario: "smooth".into(),
            layout: layout(),
            act_dim: 5,
            horizon,
            seed: 42,
            created_by: "pnp-common tests".into(),
            scenario_config: serde_json::json!({ "name": "smooth", "friction": 0.5, "pose_noise_m": 0.0 }),
            extra,
        }
    }

    /// A dataset whose every value is distinct and easy to recompute.
    fn sample(episodes: usize, horizon: usize) -> DemoDataset {
        let mut ds = DemoDataset::new(meta(horizon)).unwrap();
        let (od, ad) = (ds.obs_dim(), ds.act_dim());
        for e in 0..episodes {
            let obs: Vec<f32> = (0..(horizon + 1) * od).map(|i| e as f32 * 1000.0 + i as f32 * 0.5).collect();
            let acts: Vec<f32> = (0..horizon * ad).map(|i| ((e * 7 + i) % 200) as f32 / 100.0 - 1.0).collect();
            let rewards: Vec<f32> = (0..horizon).map(|i| -(i as f32) * 0.01).collect();
            let stage: Vec<u8> = (0..=horizon).map(|i| (i * 3 / (horizon + 1)) as u8).collect();
            ds.push_episode(Episode {
                seed: 1000 + e as u64,
                obs: &obs,
                acts: &acts,
                rewards: &rewards,
                stage: &stage,
                terminated: e % 2 == 1,
                outcome: Outcome { picked: true, placed: e % 3 != 0, seated: e % 3 == 1 },
            })
            .unwrap();
        }
        ds
    }

    fn written(ds: &DemoDataset) -> (tempfile::TempDir, PathBuf) {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("demos.safetensors");
        ds.write(&path).unwrap();
        (dir, path)
    }

    #[test]
    fn round_trip_keeps_everything() {
        let ds = sample(4, 7);
        let (_dir, path) = written(&ds);
        let back = DemoDataset::read(&path, Some(&layout())).unwrap();
        assert_eq!(back, ds);
        assert_eq!(back.meta().extra.get("expert_version").map(String::as_str), Some("3"));
        assert!(back.episode(3).terminated);
        assert_eq!(back.dones().iter().filter(|&&d| d).count(), 2);
        // Same dataset, same bytes.
        assert_eq!(std::fs::read(&path).unwrap(), ds.to_bytes());
        assert_eq!(sample(4, 7).to_bytes(), ds.to_bytes());
    }

    #[test]
    fn standard_safetensors_parser_reads_the_file() {
        let ds = sample(3, 5);
        let bytes = ds.to_bytes();
        let st = safetensors::SafeTensors::deserialize(&bytes).unwrap();
        let obs = st.tensor("obs").unwrap();
        assert_eq!(obs.shape(), &[3, 6, 8]);
        assert_eq!(obs.dtype(), safetensors::Dtype::F32);
        assert_eq!(st.tensor("episode_seed").unwrap().dtype(), safetensors::Dtype::U64);
        assert_eq!(st.len(), 9);
    }

    #[test]
    fn transitions_pair_each_obs_with_the_next() {
        let ds = sample(2, 3);
        let tr: Vec<_> = ds.transitions().collect();
        assert_eq!(tr.len(), 6);
        let od = ds.obs_dim();
        for x in &tr {
            let ep = ds.episode(x.episode);
            assert_eq!(x.obs, &ep.obs[x.step * od..(x.step + 1) * od]);
            assert_eq!(x.next_obs, &ep.obs[(x.step + 1) * od..(x.step + 2) * od]);
            assert_eq!(x.act, &ep.acts[x.step * 5..(x.step + 1) * 5]);
            assert_eq!(x.stage, ep.stage[x.step]);
            assert_eq!(x.next_stage, ep.stage[x.step + 1]);
        }
        // Episode 1 terminated: only its last transition is done.
        let done: Vec<(usize, usize)> = tr.iter().filter(|x| x.done).map(|x| (x.episode, x.step)).collect();
        assert_eq!(done, vec![(1, 2)]);
    }

    #[test]
    fn push_checks_shapes_and_values() {
        let mut ds = sample(1, 4);
        let ep = ds.episode(0);
        let (obs, acts, rewards, stage) = (ep.obs.to_vec(), ep.acts.to_vec(), ep.rewards.to_vec(), ep.stage.to_vec());
        let base = Episode {
            seed: 9,
            obs: &obs,
            acts: &acts,
            rewards: &rewards,
            stage: &stage,
            terminated: false,
            outcome: Outcome::default(),
        };

        let short = &acts[..acts.len() - 5];
        let err = ds.push_episode(Episode { acts: short, ..base }).unwrap_err().to_string();
        assert!(err.contains("episode 1") && err.contains("`acts`") && err.contains("[4, 5]"), "{err}");

        let mut nan = obs.clone();
        nan[10] = f32::NAN;
        let err = ds.push_episode(Episode { obs: &nan, ..base }).unwrap_err().to_string();
        assert!(err.contains("`obs`") && err.contains("NaN") && err.contains("step 1"), "{err}");

        let mut bad_stage = stage.clone();
        bad_stage[2] = 3;
        let err = ds.push_episode(Episode { stage: &bad_stage, ..base }).unwrap_err().to_string();
        assert!(err.contains("`stage`") && err.contains("step 2"), "{err}");

        assert_eq!(ds.len(), 1, "a refused episode leaves the dataset unchanged");
        ds.push_episode(base).unwrap();
        assert_eq!(ds.len(), 2);

        let mut m = meta(4);
        m.extra.insert("sha256".into(), "x".into());
        assert!(matches!(DemoDataset::new(m), Err(DatasetError::BadMeta(_))));
    }

    #[test]
    fn truncated_file_is_refused() {
        let ds = sample(3, 6);
        let (_dir, path) = written(&ds);
        let bytes = std::fs::read(&path).unwrap();
        for keep in [0, 5, 8, 40, bytes.len() / 2, bytes.len() - 1] {
            std::fs::write(&path, &bytes[..keep]).unwrap();
            let err = DemoDataset::read(&path, None).unwrap_err();
            match &err {
                DatasetError::Truncated { expected_bytes, actual_bytes, .. } => {
                    assert_eq!(*actual_bytes, keep as u64);
                    assert!(*expected_bytes > keep as u64);
                    let msg = err.to_string();
                    assert!(msg.contains("truncated") && msg.contains("demos.safetensors"), "{msg}");
                }
                other => panic!("cut at {keep}: expected Truncated, got {other}"),
            }
        }
        std::fs::write(&path, [&bytes[..], b"xx"].concat()).unwrap();
        assert!(matches!(DemoDataset::read(&path, None), Err(DatasetError::Malformed { .. })));
    }

    #[test]
    fn one_flipped_byte_is_detected() {
        let ds = sample(2, 4);
        let (_dir, path) = written(&ds);
        let bytes = std::fs::read(&path).unwrap();
        let header_len = u64::from_le_bytes(bytes[..8].try_into().unwrap()) as usize;

        // In the tensor data: a checksum mismatch that says which section.
        let mut damaged = bytes.clone();
        damaged[8 + header_len + 17] ^= 0x01;
        std::fs::write(&path, &damaged).unwrap();
        let err = DemoDataset::read(&path, None).unwrap_err();
        assert!(
            matches!(err, DatasetError::ChecksumMismatch { section: "tensor data", .. }),
            "expected a checksum mismatch, got {err}"
        );
        assert!(err.to_string().contains("damaged"), "{err}");

        // Anywhere in the file, one bit or one whole byte: always refused, never read as data.
        for at in 0..bytes.len() {
            for mask in [0x01u8, 0x20, 0xff] {
                let mut damaged = bytes.clone();
                damaged[at] ^= mask;
                assert!(
                    DemoDataset::from_bytes(&damaged, &path, None).is_err(),
                    "byte {at} ^ {mask:#04x} went undetected (header is bytes 8..{})",
                    8 + header_len
                );
            }
        }
    }

    #[test]
    fn layout_mismatch_is_refused_naming_both_layouts() {
        let ds = sample(1, 3);
        let (_dir, path) = written(&ds);
        let other = ObsLayout::new("contact", &["ee_x", "ee_y", "ee_z", "stage", "contact_n"]);
        let err = DemoDataset::read(&path, Some(&other)).unwrap_err();
        assert!(matches!(err, DatasetError::Layout { .. }), "{err}");
        let msg = err.to_string();
        for part in ["thesis", "contact", &layout().hash(), &other.hash(), "demos.safetensors"] {
            assert!(msg.contains(part), "`{part}` missing from: {msg}");
        }
        // Same features under another name is the same layout.
        let renamed = ObsLayout { name: "mine".into(), ..layout() };
        DemoDataset::read(&path, Some(&renamed)).unwrap();
    }

    /// Rewrites one metadata entry and both checksums: a well-formed file that differs only there.
    fn with_metadata(ds: &DemoDataset, key: &str, value: Option<&str>) -> Vec<u8> {
        let bytes = ds.to_bytes();
        let n = u64::from_le_bytes(bytes[..8].try_into().unwrap()) as usize;
        let mut header: serde_json::Map<String, serde_json::Value> = serde_json::from_slice(&bytes[8..8 + n]).unwrap();
        let meta = header.get_mut("__metadata__").unwrap().as_object_mut().unwrap();
        match value {
            Some(v) => meta.insert(key.into(), v.into()),
            None => meta.remove(key),
        };
        let rest: BTreeMap<String, String> = meta
            .iter()
            .filter(|(k, _)| *k != "sha256" && *k != "metadata_sha256")
            .map(|(k, v)| (k.clone(), v.as_str().unwrap().to_string()))
            .collect();
        meta.insert("metadata_sha256".into(), metadata_sha256(&rest).into());
        let mut h = serde_json::to_vec(&header).unwrap();
        h.resize(h.len().next_multiple_of(8), b' ');
        [&(h.len() as u64).to_le_bytes()[..], &h, &bytes[8 + n..]].concat()
    }

    #[test]
    fn wrong_format_or_version_is_refused() {
        let ds = sample(1, 3);
        let p = Path::new("v2.safetensors");
        let err = DemoDataset::from_bytes(&with_metadata(&ds, "format_version", Some("2")), p, None).unwrap_err();
        assert!(matches!(&err, DatasetError::UnsupportedVersion { found, .. } if found == "2"), "{err}");
        assert!(err.to_string().contains("version \"2\"") && err.to_string().contains("version 1"), "{err}");

        let err = DemoDataset::from_bytes(&with_metadata(&ds, "format", Some("pnp-policy")), p, None).unwrap_err();
        assert!(err.to_string().contains("\"pnp-policy\""), "{err}");
        let err = DemoDataset::from_bytes(&with_metadata(&ds, "format", None), p, None).unwrap_err();
        assert!(matches!(err, DatasetError::WrongFormat { found: None, .. }), "{err}");

        // A plain safetensors file from elsewhere.
        let plain = safetensors::serialize(
            [("w", safetensors::tensor::TensorView::new(safetensors::Dtype::U8, vec![2], &[1, 2]).unwrap())],
            None,
        )
        .unwrap();
        let err = DemoDataset::from_bytes(&plain, p, None).unwrap_err();
        assert!(matches!(err, DatasetError::WrongFormat { found: None, .. }), "{err}");
    }

    #[test]
    fn inconsistent_metadata_or_tensors_are_refused() {
        let ds = sample(2, 3);
        let p = Path::new("bad.safetensors");
        // The horizon disagrees with the tensors' shapes.
        let err = DemoDataset::from_bytes(&with_metadata(&ds, "horizon", Some("4")), p, None).unwrap_err();
        assert!(
            matches!(&err, DatasetError::BadTensor { tensor: "obs", .. })
                && err.to_string().contains("[2, 4, 8]")
                && err.to_string().contains("[2, 5, 8]"),
            "{err}"
        );
        // The features disagree with the recorded hash.
        let err = DemoDataset::from_bytes(&with_metadata(&ds, "obs_features", Some("[\"a\"]")), p, None).unwrap_err();
        assert!(matches!(&err, DatasetError::BadMetadata { key, .. } if key == "obs_layout_hash"), "{err}");
        let err = DemoDataset::from_bytes(&with_metadata(&ds, "seed", None), p, None).unwrap_err();
        assert!(matches!(err, DatasetError::MissingMetadata { key: "seed", .. }), "{err}");

        // A missing tensor: drop `seated` from the header and the data (it is the last-but-one).
        let bytes = ds.to_bytes();
        let n = u64::from_le_bytes(bytes[..8].try_into().unwrap()) as usize;
        let mut header: serde_json::Map<String, serde_json::Value> = serde_json::from_slice(&bytes[8..8 + n]).unwrap();
        let data = &bytes[8 + n..];
        header.remove("stage");
        let end = header["seated"]["data_offsets"][1].as_u64().unwrap() as usize;
        let data = &data[..end];
        header
            .get_mut("__metadata__")
            .unwrap()
            .as_object_mut()
            .unwrap()
            .insert("sha256".into(), hex::encode(Sha256::digest(data)).into());
        let mut h = serde_json::to_vec(&header).unwrap();
        h.resize(h.len().next_multiple_of(8), b' ');
        let file = [&(h.len() as u64).to_le_bytes()[..], &h, data].concat();
        let err = DemoDataset::from_bytes(&file, p, None).unwrap_err();
        assert!(matches!(err, DatasetError::MissingTensor { tensor: "stage", .. }), "{err}");
    }

    /// Not a test by itself: the child process of `killed_write_leaves_old_file_intact`, run
    /// under a small file-size limit so that the kernel kills it part-way through the write.
    #[test]
    #[ignore = "run by killed_write_leaves_old_file_intact"]
    fn child_writes_big_dataset() {
        let Some(path) = std::env::var_os("PNP_DATASET_TEST_CHILD_PATH") else { return };
        sample(40, 600).write(Path::new(&path)).unwrap();
        // Under the limit this line is never reached.
        std::process::exit(0);
    }

    #[cfg(unix)]
    #[test]
    fn killed_write_leaves_old_file_intact() {
        use std::os::unix::process::ExitStatusExt;
        let old = sample(1, 3);
        let (dir, path) = written(&old);
        let before = std::fs::read(&path).unwrap();
        let big = sample(40, 600).to_bytes().len();
        // `ulimit -f` counts 512-byte blocks in POSIX shells; 256 blocks = 128 KiB, far below the
        // new file's size, so the write gets SIGXFSZ (or EFBIG) part-way through.
        assert!(big > 1 << 20);
        let status = std::process::Command::new("sh")
            .arg("-c")
            .arg("ulimit -f 256 && exec \"$0\" --exact dataset::tests::child_writes_big_dataset --ignored --test-threads=1 --quiet")
            .arg(std::env::current_exe().unwrap())
            .env("PNP_DATASET_TEST_CHILD_PATH", &path)
            .stdout(std::process::Stdio::null())
            .stderr(std::process::Stdio::null())
            .status()
            .unwrap();
        // Killed by SIGXFSZ (25 on Linux), or a panic on EFBIG where that signal is ignored.
        assert!(
            status.signal() == Some(25) || status.code() == Some(101),
            "the write should have died under the size limit: {status:?}"
        );
        // The write did start: killed, it leaves its temporary behind, holding part of the file.
        let partial: Vec<u64> = std::fs::read_dir(dir.path())
            .unwrap()
            .map(|e| e.unwrap())
            .filter(|e| e.path() != path)
            .map(|e| e.metadata().unwrap().len())
            .collect();
        if status.signal().is_some() {
            assert!(
                partial.len() == 1 && partial[0] > 0 && partial[0] < big as u64,
                "expected one partial temporary, found sizes {partial:?}"
            );
        }
        assert_eq!(std::fs::read(&path).unwrap(), before, "the old file was touched");
        assert_eq!(DemoDataset::read(&path, Some(&layout())).unwrap(), old);
        drop(dir);
    }

    #[test]
    fn failed_write_reports_the_path_and_keeps_the_old_file() {
        let ds = sample(1, 3);
        let (dir, path) = written(&ds);
        let before = std::fs::read(&path).unwrap();
        // A folder where the file should go: the rename fails after the temporary is written.
        let target = dir.path().join("occupied");
        std::fs::create_dir(&target).unwrap();
        std::fs::write(target.join("keep"), b"x").unwrap();
        let err = sample(2, 3).write(&target).unwrap_err();
        assert!(matches!(err, DatasetError::Write { .. }) && err.to_string().contains("occupied"), "{err}");
        assert_eq!(std::fs::read(target.join("keep")).unwrap(), b"x");
        // Nothing but the old file, the folder and its content: no temporary left behind.
        let names: Vec<_> = std::fs::read_dir(dir.path()).unwrap().map(|e| e.unwrap().file_name()).collect();
        assert_eq!(names.len(), 2, "{names:?}");
        assert_eq!(std::fs::read(&path).unwrap(), before);
    }
}
