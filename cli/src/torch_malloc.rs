//! glibc's heap policy for LibTorch's tensors.
//!
//! The binary's own allocations go through mimalloc (`main.rs`), but LibTorch allocates its
//! tensors with `posix_memalign` from glibc. glibc serves a buffer over its mmap threshold
//! (128 KiB, rising with frees to at most 32 MiB) with a fresh `mmap`, and trims the top of its
//! heap once more than 128 KiB there is free, so CALF's feature maps (21 MiB each at batch 512)
//! come back from the kernel as zeroed pages on every gradient step: page faults, page clearing
//! and `munmap` took about a tenth of the LibTorch learner's CPU time. Keeping freed memory in
//! the heap lets each step reuse the last step's pages.

/// What the learner asks of glibc: buffers up to 32 MiB (glibc's largest allowed threshold)
/// from the heap, freed memory kept up to 1 GiB, and the heap grown 64 MiB at a time.
const SETTINGS: [(libc::c_int, libc::c_int, &str); 3] = [
    (libc::M_MMAP_THRESHOLD, 32 << 20, "M_MMAP_THRESHOLD"),
    (libc::M_TRIM_THRESHOLD, 1 << 30, "M_TRIM_THRESHOLD"),
    (libc::M_TOP_PAD, 64 << 20, "M_TOP_PAD"),
];

/// Whether the user already tunes glibc's allocator (`GLIBC_TUNABLES=glibc.malloc.…`): then
/// their settings stand.
fn user_tunes_malloc(glibc_tunables: Option<&str>) -> bool {
    glibc_tunables.is_some_and(|t| t.split(':').any(|item| item.trim_start().starts_with("glibc.malloc.")))
}

/// Applies [`SETTINGS`] unless the user tunes glibc's allocator; returns the settings glibc
/// refused (none on glibc ≥ 2.3), or `None` when it left the user's settings alone.
pub fn keep_freed_memory() -> Option<Vec<&'static str>> {
    if user_tunes_malloc(std::env::var("GLIBC_TUNABLES").ok().as_deref()) {
        return None;
    }
    let refused = SETTINGS
        .iter()
        // SAFETY: `mallopt` only sets glibc's allocator parameters; it is called at start-up,
        // before LibTorch allocates, and any value it rejects leaves the default in place.
        .filter(|(param, value, _)| unsafe { libc::mallopt(*param, *value) } != 1)
        .map(|&(_, _, name)| name)
        .collect();
    Some(refused)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Allocates and frees `bytes` through glibc as LibTorch does; returns glibc's mmapped bytes
    /// while the buffer lived and its heap's size after the free.
    fn allocate_and_free(bytes: usize) -> (usize, usize) {
        let mut buffer = std::ptr::null_mut();
        // SAFETY: a plain glibc allocation, written once and freed below.
        unsafe {
            assert_eq!(libc::posix_memalign(&mut buffer, 64, bytes), 0);
            std::ptr::write_bytes(buffer.cast::<u8>(), 1, bytes);
            let mapped = libc::mallinfo2().hblkhd;
            libc::free(buffer);
            (mapped, libc::mallinfo2().arena)
        }
    }

    #[test]
    fn libtorch_malloc_keeps_a_feature_map_in_the_heap() {
        // One of CALF's feature maps at batch 512: 1536 frames × 64 channels × 54 positions.
        let feature_map = 1536 * 64 * 54 * 4;
        let Some(refused) = keep_freed_memory() else {
            eprintln!("GLIBC_TUNABLES sets glibc's allocator here; the test needs its defaults");
            return;
        };
        assert!(refused.is_empty(), "glibc refused {refused:?}");
        let (mapped, heap) = allocate_and_free(feature_map);
        assert!(mapped < feature_map, "glibc still mmaps a {feature_map}-byte buffer ({mapped} mapped)");
        assert!(heap >= feature_map, "glibc trimmed the freed buffer from its heap ({heap} bytes left)");
    }

    #[test]
    fn libtorch_malloc_leaves_the_users_glibc_tunables_alone() {
        assert!(!user_tunes_malloc(None));
        assert!(!user_tunes_malloc(Some("")));
        assert!(!user_tunes_malloc(Some("glibc.pthread.rseq=0")));
        assert!(user_tunes_malloc(Some("glibc.malloc.trim_threshold=0")));
        assert!(user_tunes_malloc(Some("glibc.pthread.rseq=0:glibc.malloc.arena_max=2")));
    }
}
