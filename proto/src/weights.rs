//! The weight blob: a versioned, checksummed envelope around a net file, the unit of weight
//! broadcast (policy weights from the learner, reward nets from the discriminator), the same
//! bytes over shared memory and gRPC.
//!
//! The payload is opaque here: in pnp it is a net file from `pnp_common::nets::encode_net`
//! (safetensors with architecture, layout and format tag in its metadata, decoded with
//! `decode_net`). The envelope adds what a broadcast needs and a file does not: the net's
//! version, its kind, and a checksum checked before the payload is parsed. Keeping the payload
//! opaque keeps this crate free of libtorch.
//!
//! # Layout (little-endian), 48-byte header then the payload
//!
//! | offset | field | type |
//! |---|---|---|
//! | 0 | magic `PNPW` | `[u8; 4]` |
//! | 4 | protocol version | `u16` |
//! | 6 | net kind ([`NetKind`]) | `u16` |
//! | 8 | observation-layout hash | `u64` |
//! | 16 | net version (from 1) | `u64` |
//! | 24 | payload length | `u64` |
//! | 32 | created, ms since the Unix epoch | `u64` |
//! | 40 | reserved, zero | `u32` |
//! | 44 | CRC-32C of bytes 0..44 and of the payload | `u32` |

use crate::{LayoutHash, PROTOCOL_VERSION};

pub const WEIGHT_MAGIC: [u8; 4] = *b"PNPW";
pub const WEIGHT_HEADER_LEN: usize = 48;
/// Default largest weight blob taken: 64 MiB.
pub const DEFAULT_MAX_WEIGHT_BYTES: usize = crate::MAX_GRPC_MESSAGE_BYTES;

/// Which net a blob holds (the numbers of `pnp.v1.NetKind`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
#[repr(u16)]
pub enum NetKind {
    Policy = 1,
    RewardPick = 2,
    RewardPlace = 3,
}

impl NetKind {
    pub fn from_u16(v: u16) -> Option<NetKind> {
        match v {
            1 => Some(NetKind::Policy),
            2 => Some(NetKind::RewardPick),
            3 => Some(NetKind::RewardPlace),
            _ => None,
        }
    }
}

#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct WeightBlobHeader {
    pub magic: [u8; 4],
    pub protocol_version: u16,
    pub kind: u16,
    pub layout_hash: u64,
    pub version: u64,
    pub payload_len: u64,
    pub created_unix_ms: u64,
    pub reserved: u32,
    pub checksum: u32,
}

const _: () = assert!(std::mem::size_of::<WeightBlobHeader>() == WEIGHT_HEADER_LEN);

#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum WeightError {
    #[error("weight blob truncated: {found} bytes, {expected} expected ({what})")]
    Truncated { what: &'static str, expected: u64, found: usize },
    #[error("weight blob has {found} bytes, more than the {expected} its header declares")]
    TrailingBytes { expected: u64, found: usize },
    #[error("weight blob of {size} bytes exceeds the limit of {max} bytes")]
    Oversized { size: u64, max: usize },
    #[error("not a weight blob: magic {found:02x?}, expected \"PNPW\"")]
    BadMagic { found: [u8; 4] },
    #[error("weight blob protocol version {found}, this build speaks {expected}")]
    UnsupportedProtocol { found: u32, expected: u32 },
    #[error("weight blob of unknown net kind {0}")]
    UnknownKind(u16),
    #[error("weight blob holds a {found:?} net, expected {expected:?}")]
    WrongKind { expected: NetKind, found: NetKind },
    #[error("weight blob observation-layout hash {found}, expected {expected}")]
    LayoutMismatch { expected: LayoutHash, found: LayoutHash },
    #[error("weight blob checksum mismatch: header says {expected:08x}, content gives {found:08x}")]
    Checksum { expected: u32, found: u32 },
    #[error("weight blob version 0 (versions start at 1)")]
    ZeroVersion,
    #[error("weight blob envelope says {field} {envelope}, the gRPC message says {message}")]
    EnvelopeMismatch { field: &'static str, envelope: u64, message: u64 },
}

impl WeightError {
    pub fn kind(&self) -> &'static str {
        match self {
            WeightError::Truncated { .. } => "truncated",
            WeightError::TrailingBytes { .. } => "trailing_bytes",
            WeightError::Oversized { .. } => "oversized",
            WeightError::BadMagic { .. } => "bad_magic",
            WeightError::UnsupportedProtocol { .. } => "protocol_version",
            WeightError::UnknownKind(_) => "unknown_kind",
            WeightError::WrongKind { .. } => "wrong_kind",
            WeightError::LayoutMismatch { .. } => "layout_hash",
            WeightError::Checksum { .. } => "checksum",
            WeightError::ZeroVersion => "zero_version",
            WeightError::EnvelopeMismatch { .. } => "envelope_mismatch",
        }
    }
}

/// A validated blob borrowed from its bytes.
#[derive(Debug, Clone, Copy)]
pub struct WeightBlobView<'a> {
    pub kind: NetKind,
    pub layout_hash: LayoutHash,
    pub version: u64,
    pub created_unix_ms: u64,
    pub payload: &'a [u8],
}

fn checksum_of(bytes: &[u8]) -> u32 {
    crc32c::crc32c_append(crc32c::crc32c(&bytes[..44]), &bytes[WEIGHT_HEADER_LEN..])
}

/// Encoded size of a blob with this payload.
pub fn encoded_len(payload_len: usize) -> usize {
    WEIGHT_HEADER_LEN + payload_len
}

/// Writes a blob into `out` (exactly [`encoded_len`] bytes, for example a shared-memory sample).
pub fn encode_into(kind: NetKind, layout_hash: LayoutHash, version: u64, created_unix_ms: u64, payload: &[u8], out: &mut [u8]) -> Result<(), WeightError> {
    if version == 0 {
        return Err(WeightError::ZeroVersion);
    }
    assert_eq!(out.len(), encoded_len(payload.len()), "weight blob output buffer has the wrong size");
    out[0..4].copy_from_slice(&WEIGHT_MAGIC);
    out[4..6].copy_from_slice(&(PROTOCOL_VERSION as u16).to_le_bytes());
    out[6..8].copy_from_slice(&(kind as u16).to_le_bytes());
    out[8..16].copy_from_slice(&layout_hash.0.to_le_bytes());
    out[16..24].copy_from_slice(&version.to_le_bytes());
    out[24..32].copy_from_slice(&(payload.len() as u64).to_le_bytes());
    out[32..40].copy_from_slice(&created_unix_ms.to_le_bytes());
    out[40..44].fill(0);
    out[WEIGHT_HEADER_LEN..].copy_from_slice(payload);
    let c = checksum_of(out);
    out[44..48].copy_from_slice(&c.to_le_bytes());
    Ok(())
}

/// Encodes a blob into a new buffer.
pub fn encode(kind: NetKind, layout_hash: LayoutHash, version: u64, payload: &[u8]) -> Result<Vec<u8>, WeightError> {
    let now_ms = std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map(|d| d.as_millis() as u64).unwrap_or(0);
    let mut out = vec![0u8; encoded_len(payload.len())];
    encode_into(kind, layout_hash, version, now_ms, payload, &mut out)?;
    Ok(out)
}

/// Reads the header without checking the payload (for routing and logs).
pub fn read_header(bytes: &[u8]) -> Result<WeightBlobHeader, WeightError> {
    if bytes.len() < WEIGHT_HEADER_LEN {
        return Err(WeightError::Truncated { what: "header", expected: WEIGHT_HEADER_LEN as u64, found: bytes.len() });
    }
    let u64_at = |at: usize| u64::from_le_bytes(bytes[at..at + 8].try_into().unwrap());
    Ok(WeightBlobHeader {
        magic: bytes[0..4].try_into().unwrap(),
        protocol_version: u16::from_le_bytes([bytes[4], bytes[5]]),
        kind: u16::from_le_bytes([bytes[6], bytes[7]]),
        layout_hash: u64_at(8),
        version: u64_at(16),
        payload_len: u64_at(24),
        created_unix_ms: u64_at(32),
        reserved: u32::from_le_bytes(bytes[40..44].try_into().unwrap()),
        checksum: u32::from_le_bytes(bytes[44..48].try_into().unwrap()),
    })
}

/// What a receiver expects of a weight blob.
#[derive(Debug, Clone, Copy)]
pub struct WeightExpect {
    pub kind: NetKind,
    pub layout_hash: LayoutHash,
    pub max_bytes: usize,
}

impl WeightExpect {
    pub fn new(kind: NetKind, layout_hash: LayoutHash) -> Self {
        Self { kind, layout_hash, max_bytes: DEFAULT_MAX_WEIGHT_BYTES }
    }
}

impl<'a> WeightBlobView<'a> {
    /// Validates `bytes` (size, magic, version, kind, layout, exact length, checksum).
    pub fn decode(bytes: &'a [u8], expect: &WeightExpect) -> Result<Self, WeightError> {
        if bytes.len() > expect.max_bytes {
            return Err(WeightError::Oversized { size: bytes.len() as u64, max: expect.max_bytes });
        }
        let h = read_header(bytes)?;
        if h.magic != WEIGHT_MAGIC {
            return Err(WeightError::BadMagic { found: h.magic });
        }
        if h.protocol_version as u32 != PROTOCOL_VERSION {
            return Err(WeightError::UnsupportedProtocol { found: h.protocol_version as u32, expected: PROTOCOL_VERSION });
        }
        let kind = NetKind::from_u16(h.kind).ok_or(WeightError::UnknownKind(h.kind))?;
        if kind != expect.kind {
            return Err(WeightError::WrongKind { expected: expect.kind, found: kind });
        }
        if h.layout_hash != expect.layout_hash.0 {
            return Err(WeightError::LayoutMismatch { expected: expect.layout_hash, found: LayoutHash(h.layout_hash) });
        }
        let total = h.payload_len.saturating_add(WEIGHT_HEADER_LEN as u64);
        if total > expect.max_bytes as u64 {
            return Err(WeightError::Oversized { size: total, max: expect.max_bytes });
        }
        if (bytes.len() as u64) < total {
            return Err(WeightError::Truncated { what: "payload", expected: total, found: bytes.len() });
        }
        if (bytes.len() as u64) > total {
            return Err(WeightError::TrailingBytes { expected: total, found: bytes.len() });
        }
        if h.version == 0 {
            return Err(WeightError::ZeroVersion);
        }
        let found = checksum_of(bytes);
        if found != h.checksum {
            return Err(WeightError::Checksum { expected: h.checksum, found });
        }
        Ok(WeightBlobView { kind, layout_hash: LayoutHash(h.layout_hash), version: h.version, created_unix_ms: h.created_unix_ms, payload: &bytes[WEIGHT_HEADER_LEN..] })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const L: LayoutHash = LayoutHash(0x1234_5678_9abc_def0);

    #[test]
    fn round_trip_and_each_refusal() {
        let payload: Vec<u8> = (0..1000u32).map(|i| (i * 7) as u8).collect();
        let blob = encode(NetKind::Policy, L, 3, &payload).unwrap();
        let e = WeightExpect::new(NetKind::Policy, L);
        let v = WeightBlobView::decode(&blob, &e).unwrap();
        assert_eq!((v.kind, v.version, v.payload), (NetKind::Policy, 3, &payload[..]));

        let kind = |b: &[u8], e: &WeightExpect| WeightBlobView::decode(b, e).unwrap_err().kind();
        assert_eq!(kind(&blob[..40], &e), "truncated");
        assert_eq!(kind(&blob[..blob.len() - 1], &e), "truncated");
        let mut longer = blob.clone();
        longer.push(0);
        assert_eq!(kind(&longer, &e), "trailing_bytes");
        let mut m = blob.clone();
        m[0] = b'X';
        assert_eq!(kind(&m, &e), "bad_magic");
        let mut m = blob.clone();
        m[4] = 9;
        assert_eq!(kind(&m, &e), "protocol_version");
        assert_eq!(kind(&blob, &WeightExpect::new(NetKind::RewardPick, L)), "wrong_kind");
        assert_eq!(kind(&blob, &WeightExpect::new(NetKind::Policy, LayoutHash(1))), "layout_hash");
        assert_eq!(kind(&blob, &WeightExpect { max_bytes: 100, ..e }), "oversized");
        let mut m = blob.clone();
        m[500] ^= 1;
        assert_eq!(kind(&m, &e), "checksum");
        assert_eq!(encode(NetKind::Policy, L, 0, &payload).unwrap_err(), WeightError::ZeroVersion);
    }
}
