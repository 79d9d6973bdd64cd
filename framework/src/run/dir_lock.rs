//! One writer per directory: `d2q train` holds an exclusive lock on its run directory and
//! `d2q sweep` on its sweep directory for as long as they write there, so two processes can
//! never interleave their rows in one `eval.csv` or train one run twice at once.
//!
//! The lock is the operating system's (`flock`, through `std::fs::File::try_lock`) on a file
//! [`LOCK_FILE`] in the directory: the kernel releases it when its process ends, however it
//! ends (SIGKILL included), so a stale lock never needs a person. The file itself stays (removing
//! a lock file races with a process about to lock it) and says who holds or last held the lock:
//! `pid 1234 on host-a since 2026-12-22 14:15:02 UTC`, which a refused writer prints.
//!
//! Readers (`d2q eval`, `report`, `plot`) never take it. On a shared filesystem the lock is only
//! as good as the filesystem's own: NFS with locking (v4, or v3 with `lockd`) makes it exclusive
//! across nodes; a filesystem mounted without lock support (NFS `nolock`, some FUSE mounts) grants
//! every node its own lock, which d2q detects only where it can: a writer that gets the lock while
//! the file names a holder on another host says so on stderr (README: Sweeps on a cluster).

use std::fs::{self, File};
use std::io::{Read, Seek, SeekFrom, Write};
use std::path::{Path, PathBuf};
use std::time::{SystemTime, UNIX_EPOCH};

/// The lock file's name in a locked directory.
pub const LOCK_FILE: &str = "d2q.lock";

/// A held lock on a directory; released when dropped (or when the process ends).
#[derive(Debug)]
pub struct DirLock {
    file: File,
    dir: PathBuf,
    /// The directory did not exist before the lock made it: if nothing else is written there,
    /// dropping the lock removes it again.
    made_dir: bool,
}

impl DirLock {
    /// Takes the lock on `dir` (creating the directory if needed) for a writer of `what` (`run
    /// directory`, `sweep directory`), and records this process as the holder.
    ///
    /// # Errors
    /// One line when another process holds it, naming `dir`, the holder and what to do; or when
    /// the directory or the lock file cannot be made.
    pub fn acquire(dir: &Path, what: &str) -> anyhow::Result<Self> {
        let made_dir = !dir.exists();
        fs::create_dir_all(dir).map_err(|e| anyhow::anyhow!("cannot create {what} {}: {e}", dir.display()))?;
        let path = dir.join(LOCK_FILE);
        // Not truncated on open: a refused writer must leave the holder's line as it is.
        let mut file = File::options()
            .read(true)
            .write(true)
            .create(true)
            .truncate(false)
            .open(&path)
            .map_err(|e| anyhow::anyhow!("cannot open {}: {e}", path.display()))?;
        let mut previous = String::new();
        let _ = file.read_to_string(&mut previous);
        let previous = previous.trim().to_owned();
        if file.try_lock().is_err() {
            let holder = if previous.is_empty() { "another process".to_owned() } else { previous };
            anyhow::bail!(
                "{what} {} is in use: d2q {holder} writes it; wait for that process to end or stop it (its lock ends with it), then run this again",
                dir.display()
            );
        }
        if let Some(host) = holder_host(&previous).filter(|host| *host != this_host()) {
            eprintln!(
                "warning: {what} {} was last locked from host {host} ({previous}); if that process still runs, this filesystem does not share locks between hosts and two writers may mix their files",
                dir.display()
            );
        }
        let line = format!("pid {} on {} since {}\n", std::process::id(), this_host(), utc_now());
        file.set_len(0)
            .and_then(|()| file.seek(SeekFrom::Start(0)))
            .and_then(|_| file.write_all(line.as_bytes()))
            .and_then(|()| file.flush())
            .map_err(|e| anyhow::anyhow!("cannot write {}: {e}", path.display()))?;
        Ok(Self { file, dir: dir.to_owned(), made_dir })
    }
}

impl Drop for DirLock {
    fn drop(&mut self) {
        let _ = self.file.unlock();
        // A writer that failed before writing anything leaves no directory behind.
        let only_the_lock = || fs::read_dir(&self.dir).is_ok_and(|entries| entries.flatten().all(|e| e.file_name() == LOCK_FILE));
        if self.made_dir && only_the_lock() {
            let _ = fs::remove_file(self.dir.join(LOCK_FILE));
            let _ = fs::remove_dir(&self.dir);
        }
    }
}

/// This machine's host name (`/proc/sys/kernel/hostname`), or `unknown-host`.
fn this_host() -> String {
    fs::read_to_string("/proc/sys/kernel/hostname").map(|h| h.trim().to_owned()).ok().filter(|h| !h.is_empty()).unwrap_or_else(|| "unknown-host".into())
}

/// The host of a holder line `pid N on HOST since ...`.
fn holder_host(line: &str) -> Option<&str> {
    line.split_once(" on ")?.1.split_once(" since ").map(|(host, _)| host)
}

/// Now as `YYYY-MM-DD HH:MM:SS UTC`.
fn utc_now() -> String {
    utc(SystemTime::now().duration_since(UNIX_EPOCH).map_or(0, |d| d.as_secs()))
}

/// Seconds since 1970 as `YYYY-MM-DD HH:MM:SS UTC` (the civil-from-days algorithm of Howard
/// Hinnant's `chrono`-compatible date library).
fn utc(seconds: u64) -> String {
    let (days, rest) = ((seconds / 86_400) as i64, seconds % 86_400);
    let z = days + 719_468;
    let era = z.div_euclid(146_097);
    let doe = z - era * 146_097;
    let yoe = (doe - doe / 1460 + doe / 36_524 - doe / 146_096) / 365;
    let doy = doe - (365 * yoe + yoe / 4 - yoe / 100);
    let mp = (5 * doy + 2) / 153;
    let day = doy - (153 * mp + 2) / 5 + 1;
    let month = if mp < 10 { mp + 3 } else { mp - 9 };
    let year = yoe + era * 400 + i64::from(month <= 2);
    format!("{year:04}-{month:02}-{day:02} {:02}:{:02}:{:02} UTC", rest / 3600, rest % 3600 / 60, rest % 60)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn dates_are_civil_utc() {
        assert_eq!(utc(0), "1970-01-01 00:00:00 UTC");
        assert_eq!(utc(951_782_400), "2000-02-29 00:00:00 UTC");
        assert_eq!(utc(1_797_949_502), "2026-12-22 14:25:02 UTC");
    }

    #[test]
    fn a_second_lock_is_refused_with_the_holder_and_free_once_the_first_is_dropped() {
        let dir = tempfile::tempdir().unwrap();
        let run = dir.path().join("run");
        let first = DirLock::acquire(&run, "run directory").unwrap();
        let holder = fs::read_to_string(run.join(LOCK_FILE)).unwrap();
        assert!(holder.starts_with(&format!("pid {} on ", std::process::id())), "{holder}");
        let err = DirLock::acquire(&run, "run directory").unwrap_err().to_string();
        assert!(err.starts_with(&format!("run directory {} is in use: d2q pid {}", run.display(), std::process::id())), "{err}");
        assert!(!err.contains('\n'));
        assert_eq!(fs::read_to_string(run.join(LOCK_FILE)).unwrap(), holder, "the refused writer changes nothing");
        fs::write(run.join("eval.csv"), "step\n").unwrap();
        drop(first);
        let again = DirLock::acquire(&run, "run directory").unwrap();
        drop(again);
        assert!(run.join("eval.csv").is_file(), "a directory with files stays");
    }

    #[test]
    fn a_writer_that_wrote_nothing_leaves_no_directory() {
        let dir = tempfile::tempdir().unwrap();
        let run = dir.path().join("new");
        drop(DirLock::acquire(&run, "run directory").unwrap());
        assert!(!run.exists());
        let existing = dir.path().join("existing");
        fs::create_dir(&existing).unwrap();
        drop(DirLock::acquire(&existing, "run directory").unwrap());
        assert!(existing.is_dir(), "a directory the lock did not make stays");
    }

    #[test]
    fn the_holders_host_is_read_back() {
        assert_eq!(holder_host("pid 12 on node-7 since 2026-12-22 14:25:02 UTC"), Some("node-7"));
        assert_eq!(holder_host(""), None);
    }
}
