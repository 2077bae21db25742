//! Records the source revision (from .git, without running git) and whether the
//! tree had uncommitted changes (by `git status`, when git is installed) for run directories.

use std::path::Path;

fn main() {
    println!("cargo:rerun-if-changed=.git/HEAD");
    let revision = std::fs::read_to_string(".git/HEAD").ok().and_then(|head| {
        let head = head.trim();
        match head.strip_prefix("ref: ") {
            Some(r) => {
                println!("cargo:rerun-if-changed=.git/{r}");
                // Only existing files: a missing one would rerun this script on every build.
                if Path::new(".git/packed-refs").exists() {
                    println!("cargo:rerun-if-changed=.git/packed-refs");
                }
                std::fs::read_to_string(format!(".git/{r}")).ok().map(|s| s.trim().to_string()).or_else(|| {
                    std::fs::read_to_string(".git/packed-refs")
                        .ok()?
                        .lines()
                        .find(|l| l.ends_with(r))
                        .and_then(|l| l.split(' ').next())
                        .map(str::to_string)
                })
            }
            None => Some(head.to_string()),
        }
    });
    println!("cargo:rustc-env=SWARM_REVISION={}", revision.unwrap_or_else(|| "unknown".into()));
    // Dirty = tracked files differ from the revision. Rerun when sources or the index change.
    for watched in ["src", "common", "agent", "world", "configs", "tests", "Cargo.toml", "Cargo.lock", "build.rs"] {
        println!("cargo:rerun-if-changed={watched}");
    }
    if Path::new(".git/index").exists() {
        println!("cargo:rerun-if-changed=.git/index");
    }
    // --no-optional-locks: status must not rewrite .git/index, or every build would rerun this.
    let dirty = std::process::Command::new("git")
        .args(["--no-optional-locks", "status", "--porcelain", "--untracked-files=no"])
        .output()
        .ok()
        .filter(|o| o.status.success())
        .map(|o| if o.stdout.is_empty() { "false" } else { "true" });
    println!("cargo:rustc-env=SWARM_TREE_DIRTY={}", dirty.unwrap_or("unknown"));
}
