//! Where things are on this machine: the model store and, in a checkout,
//! the shared development parts.

use std::path::PathBuf;

/// The model store directory: `--store`, else `$ZEROBP_STORE`, else the
/// systemd `StateDirectory`, else `$XDG_DATA_HOME/zerobp/models`, else
/// `~/.local/share/zerobp/models`.
pub fn resolve_store(explicit: Option<PathBuf>) -> PathBuf {
    if let Some(p) = explicit {
        return p;
    }
    if let Some(state) = std::env::var_os("STATE_DIRECTORY") {
        // systemd may pass several, colon-separated: the first is ours.
        if let Some(first) = state.to_string_lossy().split(':').next().filter(|s| !s.is_empty()) {
            return PathBuf::from(first).join("models");
        }
    }
    if let Some(xdg) = std::env::var_os("XDG_DATA_HOME").filter(|s| !s.is_empty()) {
        return PathBuf::from(xdg).join("zerobp/models");
    }
    if let Some(home) = std::env::var_os("HOME").filter(|s| !s.is_empty()) {
        return PathBuf::from(home).join(".local/share/zerobp/models");
    }
    PathBuf::from("zerobp-models")
}

/// Where the shared development parts are in a checkout:
/// `../shared/data/parts` beside the repository.
pub fn default_parts_dir() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../shared/data/parts")
}

/// The shared development parts under `dir`, sorted: ITODD then Siléane.
pub fn shared_parts(dir: &std::path::Path) -> anyhow::Result<Vec<PathBuf>> {
    use anyhow::Context;
    let mut parts = Vec::new();
    for sub in ["itodd", "sileane"] {
        let d = dir.join(sub);
        let mut v: Vec<PathBuf> = std::fs::read_dir(&d)
            .with_context(|| {
                format!(
                    "cannot read the shared parts in {} (expected itodd/ and sileane/ under {})",
                    d.display(),
                    dir.display()
                )
            })?
            .flatten()
            .map(|e| e.path())
            .filter(|p| p.extension().is_some_and(|e| e == "stl"))
            .collect();
        v.sort();
        parts.extend(v);
    }
    Ok(parts)
}

/// Where `zerobp demo` writes without `--out`: `target/demo` of the
/// checkout `cwd` is in (the nearest ancestor holding the workspace's
/// `Cargo.toml` and `daemon/`), else `zerobp-demo` in the temp directory —
/// never the current directory itself.
pub fn default_demo_out(cwd: &std::path::Path) -> PathBuf {
    cwd.ancestors()
        .find(|d| d.join("Cargo.toml").is_file() && d.join("daemon/Cargo.toml").is_file())
        .map(|root| root.join("target/demo"))
        .unwrap_or_else(|| std::env::temp_dir().join("zerobp-demo"))
}

/// Worker threads for registrations: one per core, at most 8.
pub fn default_threads() -> usize {
    std::thread::available_parallelism().map_or(1, |n| n.get()).min(8)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_demo_writes_under_target_in_a_checkout_else_in_the_temp_dir() {
        let dir = tempfile::tempdir().unwrap_or_else(|e| panic!("{e}"));
        let root = dir.path().join("checkout");
        let deep = root.join("docs/sub");
        std::fs::create_dir_all(&deep).unwrap_or_else(|e| panic!("{e}"));
        std::fs::create_dir_all(root.join("daemon")).unwrap_or_else(|e| panic!("{e}"));
        // Not yet a checkout: the temp directory, never the current one.
        let out = default_demo_out(&deep);
        assert!(out.ends_with("zerobp-demo") && !out.starts_with(&root), "{}", out.display());
        std::fs::write(root.join("Cargo.toml"), "[workspace]\n").unwrap_or_else(|e| panic!("{e}"));
        std::fs::write(root.join("daemon/Cargo.toml"), "[package]\n").unwrap_or_else(|e| panic!("{e}"));
        assert_eq!(default_demo_out(&deep), root.join("target/demo"));
        assert_eq!(default_demo_out(&root), root.join("target/demo"));
        // A crate's own folder inside the checkout is still the checkout's.
        assert_eq!(default_demo_out(&root.join("daemon")), root.join("target/demo"));
    }
}
