//! Writing output files all or nothing: every file goes to a temporary name beside its target
//! first and is renamed into place only once all of them were written, so a failure leaves no
//! partial output behind (and an earlier file of the same name untouched).

use std::io::Write;
use std::path::PathBuf;

use anyhow::Context;
use d2q_framework::run::atomic_write::PendingFile;

/// Writes every `(path, bytes)` pair, or none of them.
pub fn write_all_or_nothing(files: &[(PathBuf, Vec<u8>)]) -> anyhow::Result<()> {
    // A rename onto a folder fails: check before the first rename replaces anything.
    if let Some((folder, _)) = files.iter().find(|(path, _)| path.is_dir()) {
        anyhow::bail!("cannot write {}: it is a folder; choose another --out", folder.display());
    }
    let mut pending = Vec::new();
    for (path, bytes) in files {
        if let Some(parent) = path.parent().filter(|p| !p.as_os_str().is_empty()) {
            std::fs::create_dir_all(parent).with_context(|| format!("cannot create the folder {}", parent.display()))?;
        }
        pending.push((PendingFile::write(path, |out| out.write_all(bytes)).with_context(|| format!("cannot write {}", path.display()))?, path));
    }
    // Dropped on an error, the files not yet in place remove their temporary copies.
    for (file, path) in pending {
        file.commit().with_context(|| format!("cannot write {}", path.display()))?;
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::fs;

    #[test]
    fn writes_every_file_or_none() {
        let dir = tempfile::tempdir().unwrap();
        let (a, b) = (dir.path().join("out/a.md"), dir.path().join("out/b.csv"));
        write_all_or_nothing(&[(a.clone(), b"A".to_vec()), (b.clone(), b"B".to_vec())]).unwrap();
        assert_eq!((fs::read(&a).unwrap(), fs::read(&b).unwrap()), (b"A".to_vec(), b"B".to_vec()));

        // The second target is a directory: nothing is replaced and no temporary file is left.
        let blocked = dir.path().join("out/blocked");
        fs::create_dir(&blocked).unwrap();
        fs::write(blocked.join("x"), "x").unwrap();
        assert!(write_all_or_nothing(&[(a.clone(), b"new".to_vec()), (blocked, b"C".to_vec())]).is_err());
        assert_eq!(fs::read(&a).unwrap(), b"A", "an earlier file is untouched");
        let names: Vec<String> = fs::read_dir(dir.path().join("out")).unwrap().map(|e| e.unwrap().file_name().into_string().unwrap()).collect();
        assert!(names.iter().all(|n| !n.contains(".tmp-")), "{names:?}");
    }
}
