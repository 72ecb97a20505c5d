//! Files that survive a crash or a power cut: nothing counts as written until it is flushed to
//! the disk, and a checkpoint directory is replaced so that a complete checkpoint is in place at
//! every moment.
//!
//! A checkpoint `NAME` is written into a sibling `.NAME.partial-PID`; every file in it and the
//! directory itself are fsynced; then one `renameat2(RENAME_EXCHANGE)` swaps it with the old
//! `NAME` atomically, the parent directory is fsynced, and the old checkpoint (now under the
//! partial's name) is removed. Where the filesystem cannot exchange two names, the old `NAME` is
//! first renamed to `.NAME.old-PID` and the new one renamed in: a crash between the two leaves
//! no `NAME`, and [`recover`] renames the old one back. [`recover`] runs before every resume, so
//! a partial is never read and a leftover is restored or removed, and named in the log.

use std::fs::File;
use std::io::Write;
use std::path::{Path, PathBuf};

use crate::policy_file::{CheckpointError, io};

/// The environment variable that makes a process abort right after the named step of a
/// checkpoint swap ([`SWAP_STEPS`]): the crash-injection tests set it on a child process.
pub const CRASH_AFTER_ENV: &str = "LEGNAV_CRASH_AFTER_CHECKPOINT_STEP";

/// The steps of a swap, in order (`aside` and `renamed-in` on the fallback path only,
/// `exchanged` on the atomic one).
pub const SWAP_STEPS: [&str; 7] =
    ["written", "synced", "exchanged", "aside", "renamed-in", "parent-synced", "old-removed"];

/// Aborts the process (no destructor, no flush) if the crash-injection variable names `step`.
fn crash_point(step: &str) {
    if std::env::var(CRASH_AFTER_ENV).is_ok_and(|s| s == step) {
        std::process::abort();
    }
}

fn sync_path(path: &Path) -> Result<(), CheckpointError> {
    File::open(path).and_then(|f| f.sync_all()).map_err(io(path))
}

fn parent_of(path: &Path) -> &Path {
    match path.parent() {
        Some(p) if !p.as_os_str().is_empty() => p,
        _ => Path::new("."),
    }
}

/// Writes `bytes` to `path` through a flushed temporary file and a rename, then flushes the
/// directory: after a crash `path` holds the old bytes or the new ones, never a part.
pub fn write_atomically(path: &Path, bytes: &[u8]) -> Result<(), CheckpointError> {
    let tmp = path.with_extension(format!("partial-{}", std::process::id()));
    let mut file = File::create(&tmp).map_err(io(&tmp))?;
    file.write_all(bytes).and_then(|()| file.sync_all()).map_err(io(&tmp))?;
    drop(file);
    std::fs::rename(&tmp, path).map_err(io(path))?;
    sync_path(parent_of(path))
}

/// `.NAME.partial-` and `.NAME.old-`: the prefixes of a swap's siblings of `dir`.
fn sibling_prefixes(dir: &Path) -> (PathBuf, String, String) {
    let parent = parent_of(dir).to_path_buf();
    let name =
        dir.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_else(|| "checkpoint".into());
    (parent, format!(".{name}.partial-"), format!(".{name}.old-"))
}

/// Writes a checkpoint directory through `fill` (given the sibling directory to fill) and swaps
/// it in for `dir`, durably (module docs).
pub fn replace_dir(
    dir: &Path,
    fill: impl FnOnce(&Path) -> Result<(), CheckpointError>,
) -> Result<(), CheckpointError> {
    let (parent, partial, old) = sibling_prefixes(dir);
    std::fs::create_dir_all(&parent).map_err(io(&parent))?;
    let tmp = parent.join(format!("{partial}{}", std::process::id()));
    if tmp.exists() {
        std::fs::remove_dir_all(&tmp).map_err(io(&tmp))?;
    }
    std::fs::create_dir_all(&tmp).map_err(io(&tmp))?;
    fill(&tmp)?;
    crash_point("written");
    for entry in std::fs::read_dir(&tmp).map_err(io(&tmp))? {
        let path = entry.map_err(io(&tmp))?.path();
        if path.is_file() {
            sync_path(&path)?;
        }
    }
    sync_path(&tmp)?;
    crash_point("synced");
    if dir.exists() {
        if exchange(&tmp, dir).is_ok() {
            crash_point("exchanged");
        } else {
            let aside = parent.join(format!("{old}{}", std::process::id()));
            std::fs::rename(dir, &aside).map_err(io(dir))?;
            crash_point("aside");
            std::fs::rename(&tmp, dir).map_err(io(dir))?;
            crash_point("renamed-in");
            sync_path(&parent)?;
            crash_point("parent-synced");
            std::fs::remove_dir_all(&aside).map_err(io(&aside))?;
            crash_point("old-removed");
            return Ok(());
        }
    } else {
        std::fs::rename(&tmp, dir).map_err(io(dir))?;
    }
    sync_path(&parent)?;
    crash_point("parent-synced");
    // After an exchange the old checkpoint sits under the partial's name.
    if tmp.exists() {
        std::fs::remove_dir_all(&tmp).map_err(io(&tmp))?;
    }
    crash_point("old-removed");
    Ok(())
}

/// Swaps two existing paths atomically (Linux ≥ 3.15 with glibc, on ext4, xfs, btrfs, tmpfs…).
#[cfg(all(target_os = "linux", target_env = "gnu"))]
fn exchange(a: &Path, b: &Path) -> Result<(), nix::Error> {
    use nix::fcntl::{AT_FDCWD, RenameFlags, renameat2};
    if std::env::var_os("LEGNAV_CHECKPOINT_NO_EXCHANGE").is_some() {
        return Err(nix::Error::EINVAL);
    }
    renameat2(AT_FDCWD, a, AT_FDCWD, b, RenameFlags::RENAME_EXCHANGE)
}

#[cfg(not(all(target_os = "linux", target_env = "gnu")))]
fn exchange(_: &Path, _: &Path) -> Result<(), std::io::Error> {
    Err(std::io::ErrorKind::Unsupported.into())
}

/// What [`recover`] did to a checkpoint's siblings.
#[derive(Clone, Debug, PartialEq, Eq)]
pub enum Recovered {
    /// A swap interrupted between its two renames: the old checkpoint moved back into place.
    Restored(PathBuf),
    /// A leftover that is not needed (a partial, or an old checkpoint next to a complete one).
    Removed(PathBuf),
}

impl std::fmt::Display for Recovered {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Self::Restored(p) => write!(f, "restored the previous checkpoint from {}", p.display()),
            Self::Removed(p) => write!(f, "removed the leftover {}", p.display()),
        }
    }
}

/// Puts a checkpoint directory back in order after a crash, before anything reads it: where
/// `dir` is missing and a swap's `.old-` sibling exists, the newest of them becomes `dir`; every
/// other sibling (partials are never trusted) is removed. Returns what it did, for the log.
pub fn recover(dir: &Path) -> Result<Vec<Recovered>, CheckpointError> {
    let (parent, partial, old) = sibling_prefixes(dir);
    let Ok(entries) = std::fs::read_dir(&parent) else {
        return Ok(Vec::new());
    };
    let mut olds = Vec::new();
    let mut partials = Vec::new();
    for entry in entries {
        let entry = entry.map_err(io(&parent))?;
        let name = entry.file_name().to_string_lossy().into_owned();
        if name.starts_with(&old) {
            let modified = entry.metadata().and_then(|m| m.modified()).ok();
            olds.push((modified, entry.path()));
        } else if name.starts_with(&partial) {
            partials.push(entry.path());
        }
    }
    olds.sort();
    let mut done = Vec::new();
    if !dir.exists()
        && let Some((_, newest)) = olds.pop()
    {
        std::fs::rename(&newest, dir).map_err(io(&newest))?;
        sync_path(&parent)?;
        done.push(Recovered::Restored(newest));
    }
    for path in olds.into_iter().map(|(_, p)| p).chain(partials) {
        std::fs::remove_dir_all(&path).map_err(io(&path))?;
        done.push(Recovered::Removed(path));
    }
    Ok(done)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn checkpoint(dir: &Path, content: &str) {
        replace_dir(dir, |tmp| std::fs::write(tmp.join("state"), content).map_err(io(tmp))).unwrap();
    }

    fn read(dir: &Path) -> String {
        std::fs::read_to_string(dir.join("state")).unwrap_or_default()
    }

    fn siblings(parent: &Path) -> Vec<String> {
        let mut names: Vec<String> = std::fs::read_dir(parent)
            .unwrap()
            .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
            .collect();
        names.sort();
        names
    }

    #[test]
    fn a_swap_replaces_the_checkpoint_and_leaves_nothing_behind() {
        let parent = tempfile::tempdir().unwrap();
        let dir = parent.path().join("checkpoint");
        checkpoint(&dir, "one");
        checkpoint(&dir, "two");
        assert_eq!(read(&dir), "two");
        assert_eq!(siblings(parent.path()), ["checkpoint"]);
        // A failed fill leaves the previous checkpoint in place; recovery clears the partial.
        let e = replace_dir(&dir, |_| Err(CheckpointError::NonFiniteNetworks));
        assert!(e.is_err());
        assert_eq!(read(&dir), "two");
        let done = recover(&dir).unwrap();
        assert!(
            matches!(done.as_slice(), [Recovered::Removed(p)] if p.to_string_lossy().contains(".checkpoint.partial-"))
        );
        assert_eq!(siblings(parent.path()), ["checkpoint"]);
    }

    /// The state a crash between the fallback's two renames leaves: no `checkpoint`, the old one
    /// aside and a complete partial. Recovery brings the old one back and drops the partial.
    #[test]
    fn recovery_restores_an_old_checkpoint_moved_aside() {
        let parent = tempfile::tempdir().unwrap();
        let dir = parent.path().join("checkpoint");
        checkpoint(&dir, "good");
        std::fs::rename(&dir, parent.path().join(".checkpoint.old-41")).unwrap();
        std::fs::create_dir(parent.path().join(".checkpoint.partial-41")).unwrap();
        let done = recover(&dir).unwrap();
        assert_eq!(done.len(), 2, "{done:?}");
        assert!(matches!(&done[0], Recovered::Restored(_)), "{}", done[0]);
        assert_eq!(read(&dir), "good");
        assert_eq!(siblings(parent.path()), ["checkpoint"]);
        // With a complete checkpoint in place, an old sibling is removed and named.
        std::fs::create_dir(parent.path().join(".checkpoint.old-7")).unwrap();
        let done = recover(&dir).unwrap();
        assert_eq!(done.iter().map(ToString::to_string).collect::<Vec<_>>().len(), 1);
        assert!(done[0].to_string().contains(".checkpoint.old-7"), "{}", done[0]);
        assert_eq!(read(&dir), "good");
        // Nothing to do: nothing done.
        assert!(recover(&dir).unwrap().is_empty());
        assert!(recover(&parent.path().join("missing/checkpoint")).unwrap().is_empty());
    }

    #[test]
    fn an_atomic_write_replaces_the_whole_file() {
        let parent = tempfile::tempdir().unwrap();
        let path = parent.path().join("config.toml");
        write_atomically(&path, b"first").unwrap();
        write_atomically(&path, b"second").unwrap();
        assert_eq!(std::fs::read(&path).unwrap(), b"second");
        assert_eq!(siblings(parent.path()), ["config.toml"]);
    }
}
