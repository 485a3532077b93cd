//! The pnp wire contract.
//!
//! - [`v1`]: the gRPC messages and services of package `pnp.v1`, generated from `proto/pnp/v1/*.proto`
//!   (the `.proto` comments are the API reference); [`FILE_DESCRIPTOR_SET`] feeds server
//!   reflection.
//! - [`chunk`]: the binary rollout chunk, the same bytes over shared memory and over gRPC.
//! - [`weights`]: the versioned, checksummed weight blob (policy and reward nets).
//!
//! This crate depends on neither libtorch nor a transport runtime, so every process (and every
//! tool) can read the formats.

pub mod chunk;
pub mod guard;
pub mod layout_hash;
pub mod weights;

pub use chunk::{ChunkError, ChunkExpect, ChunkHeader, ChunkMeta, RolloutChunk, StepFlags, CHUNK_HEADER_LEN, CHUNK_MAGIC};
pub use layout_hash::LayoutHash;
pub use weights::{NetKind, WeightBlobHeader, WeightBlobView, WeightError, WeightExpect, WEIGHT_HEADER_LEN, WEIGHT_MAGIC};

/// The wire protocol version: in every gRPC request, every chunk header and every weight blob.
/// Bump it on any incompatible change of a message or a binary format.
pub const PROTOCOL_VERSION: u32 = 1;

/// Generated code of package `pnp.v1` (messages, clients `*_client`, servers `*_server`).
pub mod v1 {
    #![allow(clippy::all, missing_docs)]
    tonic::include_proto!("pnp.v1");
}

/// The encoded `FileDescriptorSet` of all pnp.v1 files, for `tonic_reflection`.
pub const FILE_DESCRIPTOR_SET: &[u8] = tonic::include_file_descriptor_set!("pnp_v1_descriptor");

/// Largest gRPC message the pnp servers and clients accept (decoding and encoding): 64 MiB.
/// tonic's default of 4 MiB is below a long rollout chunk.
pub const MAX_GRPC_MESSAGE_BYTES: usize = 64 << 20;
