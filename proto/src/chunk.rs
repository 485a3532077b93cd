//! The binary rollout chunk: T consecutive steps of one workcell, the unit an actor sends to the
//! learner (and the learner to the discriminator). The same bytes travel over iceoryx2 shared
//! memory and inside the `bytes` field of a gRPC message.
//!
//! It lives in the contract crate, next to the `.proto` files, because it is part of the contract
//! (the gRPC messages only wrap it) and because every process and tool must read it without
//! pulling in libtorch or a transport runtime.
//!
//! # Layout (all little-endian)
//!
//! A 64-byte header ([`ChunkHeader`], `#[repr(C)]`, field offsets below), then the body: columns
//! one after the other, each `T` rows, `f32` columns first so that every `f32` sits 4-aligned
//! when the chunk starts 8-aligned, then `u8` columns, then zero padding to a multiple of 8.
//!
//! | offset | field | type |
//! |---|---|---|
//! | 0 | magic `PNPR` | `[u8; 4]` |
//! | 4 | protocol version | `u16` |
//! | 6 | header length (64) | `u16` |
//! | 8 | observation-layout hash | `u64` |
//! | 16 | policy version | `u64` |
//! | 24 | reward-net version | `u64` |
//! | 32 | actor id | `u32` |
//! | 36 | workcell index within the actor | `u32` |
//! | 40 | sequence number (per actor and workcell, from 0) | `u64` |
//! | 48 | T, steps | `u32` |
//! | 52 | obs_dim | `u16` |
//! | 54 | act_dim | `u16` |
//! | 56 | body length in bytes | `u32` |
//! | 60 | CRC-32C of bytes 0..60 and of the body | `u32` |
//!
//! Body columns, in order: `obs` `[T, obs_dim]` f32, `next_obs` `[T, obs_dim]` f32 (the
//! observation after the step, before any reset: needed to bootstrap a truncated episode and for
//! AIRL's h(s')), `actions` `[T, act_dim]` f32 (as sampled, before clipping), `log_probs` `[T]`
//! f32 (behaviour policy), `rewards` `[T]` f32 (environment reward), `contact_force_n` `[T]` f32
//! (N_t of eq. 3.9, newtons), `gripper_force_n` `[T]` f32 (newtons), `stage` `[T]` u8 (0 pick, 1
//! place), `flags` `[T]` u8 ([`StepFlags`]).
//!
//! Decoding validates, in this order, each failure with its own [`ChunkError`] variant: length
//! against the header and the limit, magic, protocol version, header length, declared shape
//! against the limit (before any allocation), layout hash, shapes, exact length, checksum, finite
//! numbers, flag bits.

use std::fmt;

use crate::{LayoutHash, PROTOCOL_VERSION};

pub const CHUNK_MAGIC: [u8; 4] = *b"PNPR";
pub const CHUNK_HEADER_LEN: usize = 64;
/// Default largest chunk a receiver takes: 64 MiB (the gRPC message limit).
pub const DEFAULT_MAX_CHUNK_BYTES: usize = crate::MAX_GRPC_MESSAGE_BYTES;

/// The header as a plain struct; its in-memory layout is the wire layout on little-endian
/// machines (checked by a test), but encoding and decoding go field by field, so alignment and
/// endianness of the buffer never matter.
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct ChunkHeader {
    pub magic: [u8; 4],
    pub protocol_version: u16,
    pub header_len: u16,
    pub layout_hash: u64,
    pub policy_version: u64,
    pub reward_net_version: u64,
    pub actor_id: u32,
    pub env_index: u32,
    pub sequence: u64,
    pub t_steps: u32,
    pub obs_dim: u16,
    pub act_dim: u16,
    pub body_len: u32,
    pub checksum: u32,
}

const _: () = assert!(std::mem::size_of::<ChunkHeader>() == CHUNK_HEADER_LEN);

/// Bits of the per-step `flags` column.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct StepFlags(pub u8);

impl StepFlags {
    /// The episode ended in a terminal state (success or failure): no bootstrapping.
    pub const TERMINATED: u8 = 1 << 0;
    /// The episode was cut by the time limit: bootstrap from `next_obs`.
    pub const TRUNCATED: u8 = 1 << 1;
    /// The active pallet is held (picked) after this step.
    pub const PICKED: u8 = 1 << 2;
    /// The pallet has been released at its target.
    pub const PLACED: u8 = 1 << 3;
    /// The seat check after the release passed (the thesis's success).
    pub const SEATED: u8 = 1 << 4;
    /// A grip closing failed on this step.
    pub const GRIP_FAILURE: u8 = 1 << 5;
    /// A safety violation (forbidden contact) happened on this step.
    pub const SAFETY_VIOLATION: u8 = 1 << 6;
    /// Bits with a meaning; the rest must be zero.
    pub const KNOWN: u8 = 0x7f;

    pub fn has(self, bit: u8) -> bool {
        self.0 & bit != 0
    }
}

/// What the receiver expects of a chunk.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ChunkExpect {
    pub layout_hash: LayoutHash,
    pub obs_dim: u16,
    pub act_dim: u16,
    /// Largest encoded chunk taken, in bytes.
    pub max_bytes: usize,
}

impl ChunkExpect {
    pub fn new(layout_hash: LayoutHash, obs_dim: u16, act_dim: u16) -> Self {
        Self { layout_hash, obs_dim, act_dim, max_bytes: DEFAULT_MAX_CHUNK_BYTES }
    }
}

/// Why a chunk was refused. Each kind of bad input has its own variant.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum ChunkError {
    #[error("rollout chunk truncated: {found} bytes, {expected} expected ({what})")]
    Truncated { what: &'static str, expected: usize, found: usize },
    #[error("rollout chunk has {found} bytes, more than the {expected} its header declares")]
    TrailingBytes { expected: usize, found: usize },
    #[error("rollout chunk of {size} bytes exceeds the limit of {max} bytes")]
    Oversized { size: u64, max: usize },
    #[error("not a rollout chunk: magic {found:02x?}, expected \"PNPR\"")]
    BadMagic { found: [u8; 4] },
    #[error("rollout chunk protocol version {found}, this build speaks {expected}")]
    UnsupportedProtocol { found: u32, expected: u32 },
    #[error("rollout chunk header length {found}, expected {expected}")]
    BadHeaderLen { found: u16, expected: u16 },
    #[error("rollout chunk observation-layout hash {found}, expected {expected}")]
    LayoutMismatch { expected: LayoutHash, found: LayoutHash },
    #[error("rollout chunk {field} is {found}, expected {expected}")]
    ShapeMismatch { field: &'static str, expected: u64, found: u64 },
    #[error("rollout chunk body length field {declared} does not match its shape ({computed} bytes)")]
    BodyLenMismatch { declared: u32, computed: u64 },
    #[error("rollout chunk checksum mismatch: header says {expected:08x}, content gives {found:08x} (corrupted in transit or torn write)")]
    Checksum { expected: u32, found: u32 },
    #[error("rollout chunk {field}[{index}] is {value} (NaN or infinite values are refused)")]
    NonFinite { field: &'static str, index: usize, value: f32 },
    #[error("rollout chunk flags[{index}] = {flags:#04x} has unknown bits (known: {known:#04x})")]
    BadFlags { index: usize, flags: u8, known: u8 },
    #[error("rollout chunk column {field} has {found} values, expected {expected}")]
    ColumnLength { field: &'static str, expected: usize, found: usize },
    #[error("rollout chunk with zero steps")]
    Empty,
}

impl ChunkError {
    /// A short stable name of the error kind, for counters and metrics labels.
    pub fn kind(&self) -> &'static str {
        match self {
            ChunkError::Truncated { .. } => "truncated",
            ChunkError::TrailingBytes { .. } => "trailing_bytes",
            ChunkError::Oversized { .. } => "oversized",
            ChunkError::BadMagic { .. } => "bad_magic",
            ChunkError::UnsupportedProtocol { .. } => "protocol_version",
            ChunkError::BadHeaderLen { .. } => "header_len",
            ChunkError::LayoutMismatch { .. } => "layout_hash",
            ChunkError::ShapeMismatch { .. } => "shape",
            ChunkError::BodyLenMismatch { .. } => "body_len",
            ChunkError::Checksum { .. } => "checksum",
            ChunkError::NonFinite { .. } => "non_finite",
            ChunkError::BadFlags { .. } => "flags",
            ChunkError::ColumnLength { .. } => "column_length",
            ChunkError::Empty => "empty",
        }
    }
}

/// Identity and versions of a chunk (the header less its framing fields).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct ChunkMeta {
    pub layout_hash: LayoutHash,
    pub policy_version: u64,
    pub reward_net_version: u64,
    pub actor_id: u32,
    pub env_index: u32,
    pub sequence: u64,
}

/// One decoded chunk: T steps of one workcell, columns row-major.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct RolloutChunk {
    pub meta: ChunkMeta,
    pub obs_dim: u16,
    pub act_dim: u16,
    /// shape: [T, obs_dim]
    pub obs: Vec<f32>,
    /// shape: [T, obs_dim]
    pub next_obs: Vec<f32>,
    /// shape: [T, act_dim]
    pub actions: Vec<f32>,
    /// shape: [T]
    pub log_probs: Vec<f32>,
    /// shape: [T]
    pub rewards: Vec<f32>,
    /// shape: [T], newtons
    pub contact_force_n: Vec<f32>,
    /// shape: [T], newtons
    pub gripper_force_n: Vec<f32>,
    /// shape: [T]
    pub stage: Vec<u8>,
    /// shape: [T], [`StepFlags`] bits
    pub flags: Vec<u8>,
}

/// Body bytes of a chunk of this shape (with padding), without the header; `None` on overflow.
fn body_len(t_steps: u64, obs_dim: u64, act_dim: u64) -> Option<u64> {
    let floats_per_step = obs_dim.checked_mul(2)?.checked_add(act_dim)?.checked_add(4)?;
    let per_step = floats_per_step.checked_mul(4)?.checked_add(2)?;
    let raw = t_steps.checked_mul(per_step)?;
    Some(raw.checked_add(7)? / 8 * 8)
}

/// Encoded length of a chunk of this shape, header included.
pub fn encoded_len(t_steps: usize, obs_dim: u16, act_dim: u16) -> usize {
    CHUNK_HEADER_LEN + body_len(t_steps as u64, obs_dim as u64, act_dim as u64).expect("chunk shape overflows u64") as usize
}

fn rd_u16(b: &[u8], at: usize) -> u16 {
    u16::from_le_bytes([b[at], b[at + 1]])
}
fn rd_u32(b: &[u8], at: usize) -> u32 {
    u32::from_le_bytes(b[at..at + 4].try_into().unwrap())
}
fn rd_u64(b: &[u8], at: usize) -> u64 {
    u64::from_le_bytes(b[at..at + 8].try_into().unwrap())
}

impl ChunkHeader {
    /// Reads the header fields; checks only that 64 bytes are there.
    pub fn read(bytes: &[u8]) -> Result<ChunkHeader, ChunkError> {
        if bytes.len() < CHUNK_HEADER_LEN {
            return Err(ChunkError::Truncated { what: "header", expected: CHUNK_HEADER_LEN, found: bytes.len() });
        }
        Ok(ChunkHeader {
            magic: bytes[0..4].try_into().unwrap(),
            protocol_version: rd_u16(bytes, 4),
            header_len: rd_u16(bytes, 6),
            layout_hash: rd_u64(bytes, 8),
            policy_version: rd_u64(bytes, 16),
            reward_net_version: rd_u64(bytes, 24),
            actor_id: rd_u32(bytes, 32),
            env_index: rd_u32(bytes, 36),
            sequence: rd_u64(bytes, 40),
            t_steps: rd_u32(bytes, 48),
            obs_dim: rd_u16(bytes, 52),
            act_dim: rd_u16(bytes, 54),
            body_len: rd_u32(bytes, 56),
            checksum: rd_u32(bytes, 60),
        })
    }

    fn write(&self, out: &mut [u8]) {
        out[0..4].copy_from_slice(&self.magic);
        out[4..6].copy_from_slice(&self.protocol_version.to_le_bytes());
        out[6..8].copy_from_slice(&self.header_len.to_le_bytes());
        out[8..16].copy_from_slice(&self.layout_hash.to_le_bytes());
        out[16..24].copy_from_slice(&self.policy_version.to_le_bytes());
        out[24..32].copy_from_slice(&self.reward_net_version.to_le_bytes());
        out[32..36].copy_from_slice(&self.actor_id.to_le_bytes());
        out[36..40].copy_from_slice(&self.env_index.to_le_bytes());
        out[40..48].copy_from_slice(&self.sequence.to_le_bytes());
        out[48..52].copy_from_slice(&self.t_steps.to_le_bytes());
        out[52..54].copy_from_slice(&self.obs_dim.to_le_bytes());
        out[54..56].copy_from_slice(&self.act_dim.to_le_bytes());
        out[56..60].copy_from_slice(&self.body_len.to_le_bytes());
        out[60..64].copy_from_slice(&self.checksum.to_le_bytes());
    }

    pub fn meta(&self) -> ChunkMeta {
        ChunkMeta {
            layout_hash: LayoutHash(self.layout_hash),
            policy_version: self.policy_version,
            reward_net_version: self.reward_net_version,
            actor_id: self.actor_id,
            env_index: self.env_index,
            sequence: self.sequence,
        }
    }
}

/// CRC-32C of everything but the checksum field.
fn checksum_of(bytes: &[u8]) -> u32 {
    let c = crc32c::crc32c(&bytes[..60]);
    crc32c::crc32c_append(c, &bytes[CHUNK_HEADER_LEN..])
}

/// Recomputes and stores the checksum of an encoded chunk, for tools and tests that edit bytes
/// on purpose (a receiver then sees the edit itself, not a checksum error).
pub fn reseal(bytes: &mut [u8]) {
    let c = checksum_of(bytes);
    bytes[60..64].copy_from_slice(&c.to_le_bytes());
}

/// Validates the framing (everything but the content's values) and returns the header.
pub fn check_frame(bytes: &[u8], expect: &ChunkExpect) -> Result<ChunkHeader, ChunkError> {
    if bytes.len() > expect.max_bytes {
        return Err(ChunkError::Oversized { size: bytes.len() as u64, max: expect.max_bytes });
    }
    let h = ChunkHeader::read(bytes)?;
    if h.magic != CHUNK_MAGIC {
        return Err(ChunkError::BadMagic { found: h.magic });
    }
    if h.protocol_version as u32 != PROTOCOL_VERSION {
        return Err(ChunkError::UnsupportedProtocol { found: h.protocol_version as u32, expected: PROTOCOL_VERSION });
    }
    if h.header_len as usize != CHUNK_HEADER_LEN {
        return Err(ChunkError::BadHeaderLen { found: h.header_len, expected: CHUNK_HEADER_LEN as u16 });
    }
    let computed = body_len(h.t_steps as u64, h.obs_dim as u64, h.act_dim as u64).unwrap_or(u64::MAX);
    let total = computed.saturating_add(CHUNK_HEADER_LEN as u64);
    if total > expect.max_bytes as u64 {
        return Err(ChunkError::Oversized { size: total, max: expect.max_bytes });
    }
    if h.layout_hash != expect.layout_hash.0 {
        return Err(ChunkError::LayoutMismatch { expected: expect.layout_hash, found: LayoutHash(h.layout_hash) });
    }
    if h.obs_dim != expect.obs_dim {
        return Err(ChunkError::ShapeMismatch { field: "obs_dim", expected: expect.obs_dim as u64, found: h.obs_dim as u64 });
    }
    if h.act_dim != expect.act_dim {
        return Err(ChunkError::ShapeMismatch { field: "act_dim", expected: expect.act_dim as u64, found: h.act_dim as u64 });
    }
    if h.t_steps == 0 {
        return Err(ChunkError::Empty);
    }
    if h.body_len as u64 != computed {
        return Err(ChunkError::BodyLenMismatch { declared: h.body_len, computed });
    }
    let total = total as usize;
    if bytes.len() < total {
        return Err(ChunkError::Truncated { what: "body", expected: total, found: bytes.len() });
    }
    if bytes.len() > total {
        return Err(ChunkError::TrailingBytes { expected: total, found: bytes.len() });
    }
    let found = checksum_of(bytes);
    if found != h.checksum {
        return Err(ChunkError::Checksum { expected: h.checksum, found });
    }
    Ok(h)
}

/// Copies little-endian f32 from `src` into `dst`, refusing NaN and infinities.
fn read_f32s(field: &'static str, src: &[u8], dst: &mut Vec<f32>) -> Result<(), ChunkError> {
    let n = src.len() / 4;
    dst.clear();
    if cfg!(target_endian = "little") {
        dst.reserve_exact(n);
        // SAFETY: `dst` has room for `n` f32 (reserved), every bit pattern is a valid f32, and on
        // little-endian the wire bytes are the in-memory bytes: a plain memcpy.
        unsafe {
            std::ptr::copy_nonoverlapping(src.as_ptr(), dst.as_mut_ptr() as *mut u8, n * 4);
            dst.set_len(n);
        }
    } else {
        dst.extend(src.chunks_exact(4).map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]])));
    }
    check_finite(field, dst)
}

/// True when any value is NaN or infinite (exponent bits all ones); branch-free, so it vectorizes.
fn any_non_finite(v: &[f32]) -> bool {
    v.iter().fold(0u32, |acc, x| acc | ((x.to_bits() & 0x7f80_0000) == 0x7f80_0000) as u32) != 0
}

fn check_finite(field: &'static str, v: &[f32]) -> Result<(), ChunkError> {
    if !any_non_finite(v) {
        return Ok(());
    }
    let index = v.iter().position(|x| !x.is_finite()).unwrap_or(0);
    Err(ChunkError::NonFinite { field, index, value: v[index] })
}

impl RolloutChunk {
    /// An all-zero chunk of T steps (every column sized), for filling in.
    pub fn zeros(meta: ChunkMeta, t_steps: usize, obs_dim: u16, act_dim: u16) -> Self {
        let (o, a) = (obs_dim as usize, act_dim as usize);
        Self {
            meta,
            obs_dim,
            act_dim,
            obs: vec![0.0; t_steps * o],
            next_obs: vec![0.0; t_steps * o],
            actions: vec![0.0; t_steps * a],
            log_probs: vec![0.0; t_steps],
            rewards: vec![0.0; t_steps],
            contact_force_n: vec![0.0; t_steps],
            gripper_force_n: vec![0.0; t_steps],
            stage: vec![0; t_steps],
            flags: vec![0; t_steps],
        }
    }

    /// A chunk of plausible, deterministic values (a function of `seed`), every column filled and
    /// some flags set: for tests and benchmarks.
    pub fn synthetic(meta: ChunkMeta, t_steps: usize, obs_dim: u16, act_dim: u16, seed: u64) -> Self {
        let mut c = Self::zeros(meta, t_steps, obs_dim, act_dim);
        let mut s = seed.wrapping_mul(0x9e37_79b9_7f4a_7c15) | 1;
        let mut next = || {
            // xorshift64*: fast, enough for filler values in [-1, 1).
            s ^= s >> 12;
            s ^= s << 25;
            s ^= s >> 27;
            ((s.wrapping_mul(0x2545_f491_4f6c_dd1d) >> 40) as f32 / (1u64 << 23) as f32) - 1.0
        };
        for col in [&mut c.obs, &mut c.next_obs, &mut c.actions, &mut c.rewards] {
            col.iter_mut().for_each(|v| *v = next());
        }
        c.log_probs.iter_mut().for_each(|v| *v = -5.0 + next());
        c.contact_force_n.iter_mut().for_each(|v| *v = 20.0 * (next() + 1.0));
        c.gripper_force_n.iter_mut().for_each(|v| *v = 100.0 * (next() + 1.0));
        for i in 0..t_steps {
            c.stage[i] = (i * 2 >= t_steps) as u8;
            c.flags[i] = if i + 1 == t_steps { StepFlags::TRUNCATED } else if i % 97 == 96 { StepFlags::TERMINATED | StepFlags::SEATED } else { 0 };
        }
        c
    }

    /// Steps in the chunk.
    pub fn t_steps(&self) -> usize {
        self.log_probs.len()
    }

    pub fn encoded_len(&self) -> usize {
        encoded_len(self.t_steps(), self.obs_dim, self.act_dim)
    }

    fn f32_columns(&self) -> [(&'static str, &[f32]); 7] {
        [
            ("obs", &self.obs),
            ("next_obs", &self.next_obs),
            ("actions", &self.actions),
            ("log_probs", &self.log_probs),
            ("rewards", &self.rewards),
            ("contact_force_n", &self.contact_force_n),
            ("gripper_force_n", &self.gripper_force_n),
        ]
    }

    /// Checks column lengths, finite values and flag bits: what the sender can get wrong.
    pub fn validate(&self) -> Result<(), ChunkError> {
        let t = self.t_steps();
        if t == 0 {
            return Err(ChunkError::Empty);
        }
        let (o, a) = (self.obs_dim as usize, self.act_dim as usize);
        let lens = [t * o, t * o, t * a, t, t, t, t];
        for ((field, col), expected) in self.f32_columns().into_iter().zip(lens) {
            if col.len() != expected {
                return Err(ChunkError::ColumnLength { field, expected, found: col.len() });
            }
            check_finite(field, col)?;
        }
        for (field, col) in [("stage", &self.stage), ("flags", &self.flags)] {
            if col.len() != t {
                return Err(ChunkError::ColumnLength { field, expected: t, found: col.len() });
            }
        }
        if let Some(index) = self.flags.iter().position(|f| f & !StepFlags::KNOWN != 0) {
            return Err(ChunkError::BadFlags { index, flags: self.flags[index], known: StepFlags::KNOWN });
        }
        Ok(())
    }

    /// Validates the chunk and writes it into `out`, which must be exactly
    /// [`encoded_len`](Self::encoded_len) bytes.
    pub fn encode_into(&self, out: &mut [u8]) -> Result<(), ChunkError> {
        // SAFETY: viewing initialized bytes as possibly-uninitialized ones is always sound, and
        // `encode_into_uninit` writes only initialized bytes.
        let out = unsafe { &mut *(out as *mut [u8] as *mut [std::mem::MaybeUninit<u8>]) };
        self.encode_into_uninit(out).map(|_| ())
    }

    /// As [`encode_into`](Self::encode_into), into uninitialized memory (a freshly loaned
    /// shared-memory sample): every byte is written once, none is zeroed first. Returns the
    /// now-initialized bytes.
    pub fn encode_into_uninit<'a>(&self, out: &'a mut [std::mem::MaybeUninit<u8>]) -> Result<&'a mut [u8], ChunkError> {
        self.validate()?;
        let t = self.t_steps();
        let total = self.encoded_len();
        if out.len() != total {
            return Err(ChunkError::ColumnLength { field: "output buffer", expected: total, found: out.len() });
        }
        let base = out.as_mut_ptr() as *mut u8;
        // Copies `src` to `base + at`; all writes stay inside `out` (offsets sum to `total`).
        let put = |at: usize, src: &[u8]| {
            debug_assert!(at + src.len() <= total);
            // SAFETY: in bounds (above), and `src` does not overlap `out` (distinct allocations).
            unsafe { std::ptr::copy_nonoverlapping(src.as_ptr(), base.add(at), src.len()) }
        };
        put(0, &[0u8; CHUNK_HEADER_LEN]);
        let mut at = CHUNK_HEADER_LEN;
        for (_, col) in self.f32_columns() {
            if cfg!(target_endian = "little") {
                // SAFETY: an f32 slice viewed as its bytes; on little-endian they are the wire bytes.
                put(at, unsafe { std::slice::from_raw_parts(col.as_ptr() as *const u8, col.len() * 4) });
            } else {
                for (i, v) in col.iter().enumerate() {
                    put(at + 4 * i, &v.to_le_bytes());
                }
            }
            at += col.len() * 4;
        }
        put(at, &self.stage);
        at += t;
        put(at, &self.flags);
        at += t;
        put(at, &[0u8; 8][..total - at]);
        // SAFETY: every byte of `out` has been written above.
        let out = unsafe { &mut *(out as *mut [std::mem::MaybeUninit<u8>] as *mut [u8]) };
        let m = &self.meta;
        let mut h = ChunkHeader {
            magic: CHUNK_MAGIC,
            protocol_version: PROTOCOL_VERSION as u16,
            header_len: CHUNK_HEADER_LEN as u16,
            layout_hash: m.layout_hash.0,
            policy_version: m.policy_version,
            reward_net_version: m.reward_net_version,
            actor_id: m.actor_id,
            env_index: m.env_index,
            sequence: m.sequence,
            t_steps: t as u32,
            obs_dim: self.obs_dim,
            act_dim: self.act_dim,
            body_len: (total - CHUNK_HEADER_LEN) as u32,
            checksum: 0,
        };
        h.write(out);
        h.checksum = checksum_of(out);
        h.write(out);
        Ok(out)
    }

    /// Validates the chunk and encodes it into a new buffer.
    pub fn encode(&self) -> Result<Vec<u8>, ChunkError> {
        let mut out = vec![0u8; self.encoded_len()];
        self.encode_into(&mut out)?;
        Ok(out)
    }

    /// Validates `bytes` against `expect` and decodes them (every byte is read once).
    pub fn decode(bytes: &[u8], expect: &ChunkExpect) -> Result<RolloutChunk, ChunkError> {
        let mut c = RolloutChunk::default();
        c.decode_from(bytes, expect)?;
        Ok(c)
    }

    /// As [`decode`](Self::decode), reusing this chunk's buffers. On error `self` holds garbage.
    pub fn decode_from(&mut self, bytes: &[u8], expect: &ChunkExpect) -> Result<(), ChunkError> {
        let h = check_frame(bytes, expect)?;
        let t = h.t_steps as usize;
        let (o, a) = (h.obs_dim as usize, h.act_dim as usize);
        self.meta = h.meta();
        self.obs_dim = h.obs_dim;
        self.act_dim = h.act_dim;
        let mut at = CHUNK_HEADER_LEN;
        let mut col = |field, n: usize, dst: &mut Vec<f32>| {
            let r = read_f32s(field, &bytes[at..at + 4 * n], dst);
            at += 4 * n;
            r
        };
        col("obs", t * o, &mut self.obs)?;
        col("next_obs", t * o, &mut self.next_obs)?;
        col("actions", t * a, &mut self.actions)?;
        col("log_probs", t, &mut self.log_probs)?;
        col("rewards", t, &mut self.rewards)?;
        col("contact_force_n", t, &mut self.contact_force_n)?;
        col("gripper_force_n", t, &mut self.gripper_force_n)?;
        self.stage.clear();
        self.stage.extend_from_slice(&bytes[at..at + t]);
        at += t;
        self.flags.clear();
        self.flags.extend_from_slice(&bytes[at..at + t]);
        if let Some(index) = self.flags.iter().position(|f| f & !StepFlags::KNOWN != 0) {
            return Err(ChunkError::BadFlags { index, flags: self.flags[index], known: StepFlags::KNOWN });
        }
        Ok(())
    }
}

impl fmt::Display for ChunkMeta {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(
            f,
            "actor {} env {} seq {} (policy v{}, reward net v{}, layout {})",
            self.actor_id, self.env_index, self.sequence, self.policy_version, self.reward_net_version, self.layout_hash
        )
    }
}

/// Offsets of the body columns for a shape, in bytes from the start of the chunk:
/// `(name, offset, length)`. For tools and tests that edit encoded chunks.
pub fn column_offsets(t_steps: usize, obs_dim: u16, act_dim: u16) -> Vec<(&'static str, usize, usize)> {
    let (t, o, a) = (t_steps, obs_dim as usize, act_dim as usize);
    let cols = [
        ("obs", 4 * t * o),
        ("next_obs", 4 * t * o),
        ("actions", 4 * t * a),
        ("log_probs", 4 * t),
        ("rewards", 4 * t),
        ("contact_force_n", 4 * t),
        ("gripper_force_n", 4 * t),
        ("stage", t),
        ("flags", t),
    ];
    let mut at = CHUNK_HEADER_LEN;
    cols.iter()
        .map(|&(name, len)| {
            let r = (name, at, len);
            at += len;
            r
        })
        .collect()
}

#[cfg(test)]
mod tests;
