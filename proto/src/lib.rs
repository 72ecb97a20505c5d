//! The `legnav.v1` protocol: generated messages and gRPC services, plus the chunk codec that
//! both transports share (packing frames once, and validating everything that arrives).
//!
//! This crate knows the wire format only: nothing of the simulator or the networks.

#[allow(clippy::all, clippy::unwrap_used, missing_docs)]
pub mod v1 {
    tonic::include_proto!("legnav.v1");
}

pub mod chunk;

/// Bumped with every incompatible change of the messages' meaning.
pub const PROTOCOL_VERSION: u32 = 1;

/// gRPC message-size limit both ends set (weights blobs are 1–3 MB; chunks of 64 envs × 16
/// steps are about 1 MB in f32).
pub const MAX_MESSAGE_BYTES: usize = 64 << 20;
