//! `models/manifest.json`: which ONNX files make up the network, their
//! shapes, fixed sizes, pyramid parameters and SHA-256 sums.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use serde::Deserialize;
use sha2::{Digest, Sha256};
use thiserror::Error;
use zerobp_core::registration::pyramid::PyramidParams;

/// Default manifest path, relative to the repository root.
pub const DEFAULT_MANIFEST: &str = "models/manifest.json";

/// Why the manifest or a graph file cannot be used.
#[derive(Debug, Error)]
pub enum ManifestError {
    /// The manifest file cannot be read.
    #[error("cannot read the model manifest {path}: {source} (export the network: see models/README.md)")]
    Read { path: PathBuf, source: std::io::Error },
    /// The manifest is not the expected JSON.
    #[error("model manifest {path} is malformed: {reason}")]
    Malformed { path: PathBuf, reason: String },
    /// A graph file named by the manifest cannot be read.
    #[error("cannot read graph {path}: {source}")]
    ReadGraph { path: PathBuf, source: std::io::Error },
    /// A graph file differs from the one the manifest was written for.
    #[error("graph {path} has sha256 {found}, the manifest says {expected}: re-export or restore models/artifacts")]
    Checksum { path: PathBuf, expected: String, found: String },
    /// A graph or file the host needs is absent from the manifest.
    #[error("model manifest {path} lacks {what}")]
    Missing { path: PathBuf, what: String },
}

/// Name, dtype and shape of one graph input or output.
#[derive(Debug, Clone, Deserialize, PartialEq)]
pub struct TensorSpec {
    pub dtype: String,
    pub shape: Vec<usize>,
}

/// One graph of the manifest; files relative to the manifest.
#[derive(Debug, Clone, Deserialize)]
pub struct GraphSpec {
    pub file: String,
    #[serde(default)]
    pub int8: Option<String>,
    #[serde(default)]
    pub dyn8: Option<String>,
    /// Why no quantized file is shipped for this graph, when none is.
    #[serde(default)]
    pub quantized: Option<String>,
    pub inputs: BTreeMap<String, TensorSpec>,
    pub outputs: BTreeMap<String, TensorSpec>,
}

/// Fixed row counts `[N0, N1, N2]` of the two variants.
#[derive(Debug, Clone, Deserialize, PartialEq, Eq)]
pub struct Sizes {
    pub scene: Vec<usize>,
    pub model: Vec<usize>,
}

#[derive(Debug, Clone, Deserialize)]
struct PyramidSpec {
    first_voxel_frac: f64,
    radius_factor: f64,
    neighbour_limits: Vec<usize>,
}

#[derive(Debug, Clone, Deserialize)]
struct FileSpec {
    sha256: String,
}

#[derive(Debug, Clone, Deserialize)]
struct Raw {
    format: String,
    sizes: Sizes,
    pyramid: PyramidSpec,
    graphs: BTreeMap<String, GraphSpec>,
    files: BTreeMap<String, FileSpec>,
    #[serde(default)]
    training_iterations: Option<u64>,
    /// `"dynamic"`: every graph takes any row count up to `sizes`; absent:
    /// the fixed sizes only.
    #[serde(default)]
    rows: Option<String>,
}

/// Which set of graph files to run.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Precision {
    /// The fp32 graphs.
    Fp32,
    /// The static-QDQ int8 graphs (`*.int8.onnx`).
    Int8,
    /// The dynamically quantized int8 graphs (`*.dyn8.onnx`).
    Dyn8,
}

/// The parsed manifest.
#[derive(Debug, Clone)]
pub struct Manifest {
    pub path: PathBuf,
    pub sizes: Sizes,
    pub pyramid: PyramidParams,
    pub graphs: BTreeMap<String, GraphSpec>,
    pub training_iterations: Option<u64>,
    /// The graphs take any row count up to [`Manifest::sizes`] (IO.md, "Row
    /// padding"); otherwise exactly those sizes.
    pub dynamic_rows: bool,
    files: BTreeMap<String, String>,
}

/// Graphs the host runs, by manifest name.
pub const GRAPHS: [&str; 7] =
    ["backbone_scene", "backbone_model", "pa_layer1", "pa_layer2", "pa_layer3", "fine_scene", "fine_model"];

impl Manifest {
    /// Reads and checks `path` (every graph of [`GRAPHS`] present, 3 stages).
    pub fn load(path: &Path) -> Result<Self, ManifestError> {
        let text = std::fs::read_to_string(path).map_err(|source| ManifestError::Read { path: path.into(), source })?;
        let raw: Raw = serde_json::from_str(&text)
            .map_err(|e| ManifestError::Malformed { path: path.into(), reason: e.to_string() })?;
        if raw.format != "zerobp-pac-onnx v1" {
            return Err(ManifestError::Malformed { path: path.into(), reason: format!("format '{}'", raw.format) });
        }
        for g in GRAPHS {
            if !raw.graphs.contains_key(g) {
                return Err(ManifestError::Missing { path: path.into(), what: format!("graph {g}") });
            }
        }
        if raw.sizes.scene.len() != 3 || raw.sizes.model.len() != 3 || raw.pyramid.neighbour_limits.len() != 3 {
            return Err(ManifestError::Malformed { path: path.into(), reason: "expected 3 pyramid stages".into() });
        }
        let dynamic_rows = match raw.rows.as_deref() {
            None | Some("fixed") => false,
            Some("dynamic") => true,
            Some(other) => {
                return Err(ManifestError::Malformed {
                    path: path.into(),
                    reason: format!("rows '{other}': expected \"dynamic\" or \"fixed\""),
                });
            }
        };
        Ok(Self {
            path: path.to_path_buf(),
            sizes: raw.sizes,
            pyramid: PyramidParams {
                first_voxel_frac: raw.pyramid.first_voxel_frac,
                radius_factor: raw.pyramid.radius_factor,
                neighbour_limits: raw.pyramid.neighbour_limits,
            },
            graphs: raw.graphs,
            training_iterations: raw.training_iterations,
            dynamic_rows,
            files: raw.files.into_iter().map(|(k, v)| (k, v.sha256)).collect(),
        })
    }

    fn dir(&self) -> &Path {
        self.path.parent().unwrap_or(Path::new("."))
    }

    /// The manifest-relative file of `graph` at `precision`.
    pub fn file_of(&self, graph: &str, precision: Precision) -> Result<&str, ManifestError> {
        let g = self
            .graphs
            .get(graph)
            .ok_or_else(|| ManifestError::Missing { path: self.path.clone(), what: format!("graph {graph}") })?;
        match precision {
            Precision::Fp32 => Ok(&g.file),
            Precision::Int8 => g.int8.as_deref().ok_or_else(|| ManifestError::Missing {
                path: self.path.clone(),
                what: format!("{graph}'s int8 file"),
            }),
            Precision::Dyn8 => g.dyn8.as_deref().ok_or_else(|| ManifestError::Missing {
                path: self.path.clone(),
                what: format!("{graph}'s dyn8 file"),
            }),
        }
    }

    /// The file run for `graph` at `precision` and the precision it has:
    /// a graph without a quantized file (the manifest's `quantized` says
    /// why, e.g. the backbone) runs fp32 — the mixed recipe.
    pub fn resolve(&self, graph: &str, precision: Precision) -> Result<(&str, Precision), ManifestError> {
        match self.file_of(graph, precision) {
            Ok(f) => Ok((f, precision)),
            Err(ManifestError::Missing { .. }) if precision != Precision::Fp32 => {
                let reason = self.graphs.get(graph).and_then(|g| g.quantized.as_deref()).unwrap_or("not exported");
                tracing::debug!(graph, reason, "no quantized graph, running fp32");
                Ok((self.file_of(graph, Precision::Fp32)?, Precision::Fp32))
            }
            Err(e) => Err(e),
        }
    }

    /// The recorded SHA-256 of a manifest-relative file.
    pub fn sha256_of(&self, file: &str) -> Result<&str, ManifestError> {
        self.files
            .get(file)
            .map(String::as_str)
            .ok_or_else(|| ManifestError::Missing { path: self.path.clone(), what: format!("the sha256 of {file}") })
    }

    /// Reads `graph`'s file and checks its SHA-256; returns the bytes.
    pub fn read_verified(&self, graph: &str, precision: Precision) -> Result<Vec<u8>, ManifestError> {
        let (file, _) = self.resolve(graph, precision)?;
        let expected = self.sha256_of(file)?;
        let path = self.dir().join(file);
        let bytes = std::fs::read(&path).map_err(|source| ManifestError::ReadGraph { path: path.clone(), source })?;
        let found = sha256_hex(&bytes);
        if found != expected {
            return Err(ManifestError::Checksum { path, expected: expected.to_string(), found });
        }
        Ok(bytes)
    }

    /// A key of the whole network at `precision`: the SHA-256 of the graph
    /// files' sums, for caching model-side features.
    pub fn network_key(&self, precision: Precision) -> String {
        let mut h = Sha256::new();
        for g in GRAPHS {
            if let Ok((f, _)) = self.resolve(g, precision) {
                h.update(self.files.get(f).map(String::as_bytes).unwrap_or_default());
            }
        }
        hex(&h.finalize())
    }
}

fn hex(bytes: &[u8]) -> String {
    bytes.iter().map(|b| format!("{b:02x}")).collect()
}

/// Lower-case hex SHA-256 of `bytes`.
pub fn sha256_hex(bytes: &[u8]) -> String {
    hex(&Sha256::digest(bytes))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn checksum_mismatch_is_named() {
        let dir = tempfile::tempdir().expect("tempdir");
        let mut graphs = String::new();
        for (i, g) in GRAPHS.iter().enumerate() {
            if i > 0 {
                graphs += ",";
            }
            graphs += &format!(r#""{g}": {{"file": "{g}.onnx", "inputs": {{}}, "outputs": {{}}}}"#);
            std::fs::write(dir.path().join(format!("{g}.onnx")), g.as_bytes()).expect("write");
        }
        let good = sha256_hex(b"backbone_scene");
        let json = format!(
            r#"{{"format": "zerobp-pac-onnx v1", "sizes": {{"scene": [8,4,2], "model": [8,4,2]}},
            "pyramid": {{"first_voxel_frac": 0.025, "radius_factor": 2.5, "neighbour_limits": [24,28,28]}},
            "graphs": {{{graphs}}}, "files": {{"backbone_scene.onnx": {{"sha256": "{good}"}},
            "pa_layer1.onnx": {{"sha256": "00"}}}}}}"#
        );
        let path = dir.path().join("manifest.json");
        std::fs::write(&path, json).expect("write");
        let m = Manifest::load(&path).expect("loads");
        assert_eq!(m.read_verified("backbone_scene", Precision::Fp32).expect("ok"), b"backbone_scene");
        assert!(matches!(m.read_verified("pa_layer1", Precision::Fp32), Err(ManifestError::Checksum { .. })));
        assert!(matches!(m.read_verified("fine_scene", Precision::Fp32), Err(ManifestError::Missing { .. })));
        // No int8 file: the fp32 one (whose sha256 is missing here).
        assert_eq!(m.resolve("fine_scene", Precision::Int8).expect("fp32"), ("fine_scene.onnx", Precision::Fp32));
        assert!(matches!(m.read_verified("fine_scene", Precision::Int8), Err(ManifestError::Missing { .. })));
    }
}
