//! d2q-cli's build script: the rpaths every d2q crate's binaries get (`rpath.rs`), and the git
//! commit the build is made from, as `D2Q_COMMIT` (`58a5c03d1e2f`, `58a5c03d1e2f+changes` when the
//! code differs from it), which `machine.log` records: a run then names the source that computed
//! it, not only d2q's version. Unset outside a git checkout (a crate from a registry). And
//! `D2Q_VERSION`, what `d2q --version` prints: `0.1.0 (commit 58a5c03d1e2f)`, or the version alone.
//!
//! The script reruns when the commit can have changed (git's HEAD, the branch, the index) and when
//! code it builds changes, so `+changes` is up to date at every build. Edits to docs or tests do
//! not count as changes to the code; staging or committing them reruns it (and rebuilds d2q-cli),
//! since the commit it names changes.

#[path = "rpath.rs"]
mod rpath;

use std::path::Path;
use std::process::Command;

/// The folders and files, relative to the repository root, whose contents make d2q's binary.
const CODE: [&str; 11] = [
    "framework/src",
    "framework/Cargo.toml",
    "algorithms/src",
    "algorithms/Cargo.toml",
    "envs/src",
    "envs/Cargo.toml",
    "cli/src",
    "cli/Cargo.toml",
    "build",
    "Cargo.toml",
    "Cargo.lock",
];

fn main() {
    rpath::main();
    let manifest_dir = std::env::var("CARGO_MANIFEST_DIR").expect("cargo sets CARGO_MANIFEST_DIR");
    let root = Path::new(&manifest_dir).join("..");
    let git = |args: &[&str]| -> Option<String> {
        let out = Command::new("git").arg("-C").arg(&root).args(args).output().ok()?;
        out.status.success().then(|| String::from_utf8_lossy(&out.stdout).trim().to_owned())
    };
    let version = std::env::var("CARGO_PKG_VERSION").expect("cargo sets CARGO_PKG_VERSION");
    let Some(commit) = git(&["rev-parse", "--short=12", "HEAD"]) else {
        println!("cargo:rustc-env=D2Q_VERSION={version}");
        return;
    };
    for path in CODE {
        println!("cargo:rerun-if-changed={}", root.join(path).display());
    }
    if let (Some(git_dir), Some(common_dir)) = (git(&["rev-parse", "--absolute-git-dir"]), git(&["rev-parse", "--git-common-dir"])) {
        let common_dir = root.join(common_dir);
        println!("cargo:rerun-if-changed={git_dir}/HEAD");
        println!("cargo:rerun-if-changed={git_dir}/index");
        println!("cargo:rerun-if-changed={}", common_dir.join("packed-refs").display());
        if let Some(branch) = git(&["symbolic-ref", "-q", "HEAD"]) {
            println!("cargo:rerun-if-changed={}", common_dir.join(branch).display());
        }
    }
    let mut status = vec!["status", "--porcelain", "--untracked-files=no", "--"];
    status.extend(CODE);
    let changed = git(&status).is_some_and(|changes| !changes.is_empty());
    let commit = format!("{commit}{}", if changed { "+changes" } else { "" });
    println!("cargo:rustc-env=D2Q_COMMIT={commit}");
    println!("cargo:rustc-env=D2Q_VERSION={version} (commit {commit})");
}
