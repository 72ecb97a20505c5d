//! The `legnav` command's library: argument types and one module per subcommand, so that the
//! integration tests can drive the same code the binary runs.

pub mod args;
pub mod commands;
pub mod profile;
pub mod progress;
#[cfg(all(feature = "tch", target_os = "linux", target_env = "gnu"))]
#[allow(unsafe_code)] // two libc calls: glibc's allocator settings for LibTorch's tensors
pub mod torch_malloc;
