//! Records the source revision (from .git, without running git) for run directories.

fn main() {
    println!("cargo:rerun-if-changed=.git/HEAD");
    let revision = std::fs::read_to_string(".git/HEAD").ok().and_then(|head| {
        let head = head.trim();
        match head.strip_prefix("ref: ") {
            Some(r) => {
                println!("cargo:rerun-if-changed=.git/{r}");
                println!("cargo:rerun-if-changed=.git/packed-refs");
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
}
