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

/// Worker threads for registrations: one per core, at most 8.
pub fn default_threads() -> usize {
    std::thread::available_parallelism().map_or(1, |n| n.get()).min(8)
}
