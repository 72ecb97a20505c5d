//! The `legnav.v1` protocol: generated messages and gRPC services, plus the chunk codec that
//! both transports share (packing frames once, and validating everything that arrives).
//!
//! This crate knows the wire format only: nothing of the simulator or the networks.

#[allow(clippy::all, clippy::unwrap_used, missing_docs)]
pub mod v1 {
    tonic::include_proto!("legnav.v1");
}

pub mod chunk;
pub mod rate;

/// Bumped with every incompatible change of the messages' meaning. 2: `RegisterReply` carries
/// the run's terminal rewards, which an actor of version 1 would ignore (and so be rewarded
/// otherwise than the learner's preset says).
pub const PROTOCOL_VERSION: u32 = 2;

/// gRPC message-size limit both ends set (weights blobs are 1–3 MB; chunks of 64 envs × 16
/// steps are about 1 MB in f32).
pub const MAX_MESSAGE_BYTES: usize = 64 << 20;

/// A run token held in a config: it derefs to the text, and its `Debug` never shows it, so
/// configs can derive `Debug` and be logged.
#[derive(Clone, PartialEq, Eq)]
pub struct Secret(String);

impl Secret {
    pub fn new(text: impl Into<String>) -> Self {
        Self(text.into())
    }
}

impl std::ops::Deref for Secret {
    type Target = str;
    fn deref(&self) -> &str {
        &self.0
    }
}

impl std::fmt::Debug for Secret {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str("Secret(<redacted>)")
    }
}

/// Where a learner's shared-memory data plane is: the services' name prefix and the run's key
/// that leads every request (`legnav_transport::shm`), as the learner hands them to the
/// orchestrator and the orchestrator to registering actors. `Debug` does not print the key.
#[derive(Clone, PartialEq, Eq)]
pub struct ShmAccess {
    pub prefix: String,
    pub key: Vec<u8>,
}

impl std::fmt::Debug for ShmAccess {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("ShmAccess").field("prefix", &self.prefix).field("key", &"<redacted>").finish()
    }
}

/// `N` bytes from the kernel's random source, for secrets (run tokens, shared-memory keys).
pub fn random_secret<const N: usize>() -> std::io::Result<[u8; N]> {
    use std::io::Read;
    let mut bytes = [0u8; N];
    std::fs::File::open("/dev/urandom")?.read_exact(&mut bytes)?;
    Ok(bytes)
}

/// Whether two secrets (run tokens) are equal, in time independent of where they first
/// differ: every role compares tokens with this, never with `==`.
pub fn same_secret(a: &[u8], b: &[u8]) -> bool {
    if a.len() != b.len() {
        return false;
    }
    a.iter().zip(b).fold(0u8, |acc, (x, y)| acc | (x ^ y)) == 0
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn shared_memory_keys_never_print() {
        let access = ShmAccess { prefix: "legnav/run".into(), key: b"0123456789abcdef".to_vec() };
        let shown = format!("{access:?}");
        assert!(shown.contains("legnav/run") && !shown.contains("0123") && shown.contains("redacted"));
    }

    #[test]
    fn secrets_compare_and_never_print() {
        let s = Secret::new("hunter2-token");
        assert_eq!(&*s, "hunter2-token");
        assert_eq!(format!("{:?}", Some(s.clone())), "Some(Secret(<redacted>))");
        assert!(same_secret(s.as_bytes(), b"hunter2-token") && !same_secret(s.as_bytes(), b"hunter2-tokeN"));
        assert!(!same_secret(b"abc", b"ab"));
    }
}
