//! Writing a file all or nothing, for checkpoints, a run's `config.toml` and the CLI's outputs
//! (tables, figures, sweep manifests): the bytes go to a temporary file beside the target,
//! are flushed to disk, and only then renamed over it, so a failure (a full disk, a kill)
//! leaves the previous file whole and no partial one. Several files can be put in place
//! together: write each as a [`PendingFile`], then commit them all.

use std::fs::{self, File};
use std::io::{self, BufWriter, Write};
use std::path::{Path, PathBuf};

/// A file written under a temporary name beside its target, put in place by
/// [`PendingFile::commit`]; dropped uncommitted, the temporary file is removed.
#[derive(Debug)]
pub struct PendingFile {
    temporary: PathBuf,
    path: PathBuf,
    committed: bool,
}

impl PendingFile {
    /// Writes `path`'s new contents through `write` into `.<name>.tmp-<pid>` beside it and
    /// flushes them to disk; nothing at `path` changes yet.
    pub fn write(path: &Path, write: impl FnOnce(&mut BufWriter<File>) -> io::Result<()>) -> io::Result<Self> {
        let pending = Self { temporary: temporary_path(path), path: path.to_owned(), committed: false };
        let mut out = BufWriter::with_capacity(1 << 20, File::create(&pending.temporary)?);
        write(&mut out)?;
        out.into_inner().map_err(|e| e.into_error())?.sync_all()?;
        Ok(pending)
    }

    /// Renames the file over its target, then flushes the folder so the rename itself survives
    /// a crash.
    pub fn commit(mut self) -> io::Result<()> {
        fs::rename(&self.temporary, &self.path)?;
        self.committed = true;
        let folder = self.path.parent().filter(|p| !p.as_os_str().is_empty()).unwrap_or(Path::new("."));
        File::open(folder)?.sync_all()
    }
}

impl Drop for PendingFile {
    fn drop(&mut self) {
        if !self.committed {
            let _ = fs::remove_file(&self.temporary);
        }
    }
}

/// Writes `bytes` to `path` all or nothing.
pub fn write_atomically(path: &Path, bytes: &[u8]) -> io::Result<()> {
    PendingFile::write(path, |out| out.write_all(bytes))?.commit()
}

/// Whether `name` is the temporary file of a write to `target_name` that a kill interrupted.
pub fn is_temporary_of(name: &str, target_prefix: &str, target_suffix: &str) -> bool {
    name.strip_prefix('.')
        .and_then(|rest| rest.split_once(".tmp-"))
        .is_some_and(|(target, _)| target.starts_with(target_prefix) && target.ends_with(target_suffix))
}

/// `dir/.name.tmp-<pid>` beside `path` (the pid keeps two processes' writes apart).
fn temporary_path(path: &Path) -> PathBuf {
    let name = path.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default();
    path.with_file_name(format!(".{name}.tmp-{}", std::process::id()))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn names(dir: &Path) -> Vec<String> {
        let mut names: Vec<String> = fs::read_dir(dir).unwrap().map(|e| e.unwrap().file_name().into_string().unwrap()).collect();
        names.sort();
        names
    }

    #[test]
    fn a_failed_write_leaves_the_old_file_and_no_temporary() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("a.txt");
        write_atomically(&path, b"old").unwrap();
        let failed = PendingFile::write(&path, |out| {
            out.write_all(b"half")?;
            Err(io::Error::other("disk full"))
        });
        assert_eq!(failed.unwrap_err().to_string(), "disk full");
        assert_eq!(fs::read(&path).unwrap(), b"old");
        assert_eq!(names(dir.path()), ["a.txt"]);
    }

    #[test]
    fn pending_files_change_nothing_until_committed_and_vanish_when_dropped() {
        let dir = tempfile::tempdir().unwrap();
        let (a, b) = (dir.path().join("a"), dir.path().join("b"));
        let pending_a = PendingFile::write(&a, |out| out.write_all(b"1")).unwrap();
        let pending_b = PendingFile::write(&b, |out| out.write_all(b"2")).unwrap();
        assert!(!a.exists() && !b.exists());
        pending_a.commit().unwrap();
        drop(pending_b);
        assert_eq!(names(dir.path()), ["a"]);
        assert_eq!(fs::read(&a).unwrap(), b"1");
    }

    #[test]
    fn temporary_names_are_recognised() {
        let name = temporary_path(Path::new("/x/step-000000000400.ckpt")).file_name().unwrap().to_string_lossy().into_owned();
        assert!(is_temporary_of(&name, "step-", ".ckpt"), "{name}");
        assert!(!is_temporary_of("step-000000000400.ckpt", "step-", ".ckpt"));
        assert!(!is_temporary_of(&name, "step-", ".toml"));
    }
}
