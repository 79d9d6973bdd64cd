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

/// Who holds `dir`'s lock now: the holder line of its lock file (`pid 1234 on host-a since ...`)
/// while a process holds the lock, `None` when none does. Read without taking the lock (a probe
/// that took it could refuse a writer starting at that instant): from Linux's `/proc/locks`, so
/// `None` also where that file is missing, and for a lock held from another host of a shared
/// filesystem (this kernel's table lists its own processes' locks only).
pub fn holder(dir: &Path) -> Option<String> {
    use std::os::unix::fs::MetadataExt;
    let path = dir.join(LOCK_FILE);
    let meta = fs::metadata(&path).ok()?;
    // /proc/locks names a file as `MAJOR:MINOR:INODE`, the device numbers in hex.
    let (major, minor) = (libc::major(meta.dev()), libc::minor(meta.dev()));
    let locks = fs::read_to_string("/proc/locks").ok()?;
    let held = locks_hold(&locks, major, minor, meta.ino());
    held.then(|| fs::read_to_string(&path).map(|line| line.trim().to_owned()).unwrap_or_default()).map(|line| {
        if line.is_empty() {
            "another process".to_owned()
        } else {
            line
        }
    })
}

/// Whether the `/proc/locks` table `locks` lists a granted `flock` on the file `major:minor:inode`.
fn locks_hold(locks: &str, major: u32, minor: u32, inode: u64) -> bool {
    let file = format!("{major:02x}:{minor:02x}:{inode}");
    locks.lines().any(|line| {
        // `1: FLOCK  ADVISORY  WRITE 16209 fe:00:5457960 0 EOF`; a waiter's line has `->` after the number.
        let fields: Vec<&str> = line.split_whitespace().collect();
        fields.get(1) == Some(&"FLOCK") && fields.get(5) == Some(&file.as_str())
    })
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
    fn the_holder_is_read_without_taking_the_lock() {
        let dir = tempfile::tempdir().unwrap();
        let run = dir.path().join("run");
        assert_eq!(holder(&run), None, "no lock file");
        let lock = DirLock::acquire(&run, "run directory").unwrap();
        fs::write(run.join("eval.csv"), "step\n").unwrap();
        let held = holder(&run).expect("held by this process");
        assert!(held.starts_with(&format!("pid {} on ", std::process::id())), "{held}");
        // Asking took nothing: another writer is still refused, and the holder still holds.
        assert!(DirLock::acquire(&run, "run directory").is_err());
        assert_eq!(holder(&run), Some(held));
        drop(lock);
        assert_eq!(holder(&run), None, "the file stays, the lock is gone");
        assert!(run.join(LOCK_FILE).is_file());
    }

    #[test]
    fn proc_locks_lines_name_the_file_by_hex_device_and_inode() {
        let table =
            "1: FLOCK  ADVISORY  WRITE 16209 fe:00:5457960 0 EOF\n2: POSIX  ADVISORY  WRITE 99 fe:00:77 0 EOF\n3: -> FLOCK  ADVISORY  WRITE 5 fe:00:88 0 EOF\n";
        assert!(locks_hold(table, 254, 0, 5_457_960));
        assert!(!locks_hold(table, 254, 1, 5_457_960), "another device");
        assert!(!locks_hold(table, 254, 0, 77), "a POSIX lock is not d2q's");
        assert!(!locks_hold(table, 254, 0, 88), "a waiter holds nothing");
        assert!(!locks_hold("", 254, 0, 5_457_960));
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
