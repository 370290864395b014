//! The learned part-boundary network (`models/zerobp_seg`): half-resolution
//! depth in, a logit per 2×2 block out, > 0 where a part ends.
//!
//! Its manifest (`models/boundary/manifest.json`) names one fp32 ONNX file
//! and its SHA-256, checked before the file is loaded, and the input
//! convention (`models/IO.md`, "boundary network"). The graph computes its
//! own features from depth and the focal length, so the host hands over the
//! window's half-resolution depth ([`BoundaryMap::input`]) and nothing
//! else; H and W are free (any even window of the frame).

use std::path::{Path, PathBuf};
use std::sync::Mutex;

use ort::session::Session;
use ort::value::Tensor;
use serde::Deserialize;
use thiserror::Error;
use zerobp_core::frame::depth::DepthFrame;
use zerobp_core::frame::segment::BoundaryMap;

use crate::manifest::{ManifestError, sha256_hex};
use crate::runtime::{RuntimeError, init_runtime, open_session};

/// The boundary network's manifest, relative to the repository.
pub const DEFAULT_BOUNDARY_MANIFEST: &str = "models/boundary/manifest.json";
/// Where `systemd/install.sh` puts it.
pub const INSTALLED_BOUNDARY_MANIFEST: &str = "/usr/local/share/zerobp/models/boundary/manifest.json";

/// The manifest to open when none is configured: the repository's
/// ([`DEFAULT_BOUNDARY_MANIFEST`], from the working directory) when it
/// exists, else the installed one.
pub fn default_boundary_manifest() -> PathBuf {
    let repo = Path::new(DEFAULT_BOUNDARY_MANIFEST);
    if repo.is_file() { repo.to_path_buf() } else { PathBuf::from(INSTALLED_BOUNDARY_MANIFEST) }
}
const FORMAT: &str = "zerobp-boundary-onnx v1";

/// Why the boundary network cannot be opened or run.
#[derive(Debug, Error)]
pub enum BoundaryError {
    #[error(transparent)]
    Runtime(#[from] RuntimeError),
    #[error(transparent)]
    Manifest(#[from] ManifestError),
    /// ONNX Runtime failed, or the output is not the window's shape.
    #[error("running the boundary network {path}: {reason}")]
    Run { path: PathBuf, reason: String },
    /// The window is empty or odd.
    #[error("boundary window {window:?} is not a non-empty even window of the {width}×{height} frame")]
    Window { window: [u32; 4], width: u32, height: u32 },
}

#[derive(Debug, Deserialize)]
struct Raw {
    format: String,
    file: String,
    sha256: String,
    #[serde(default)]
    training_iterations: Option<u64>,
}

/// An open boundary network.
pub struct BoundaryNet {
    /// The ONNX file.
    pub path: PathBuf,
    /// Its SHA-256.
    pub sha256: String,
    pub training_iterations: Option<u64>,
    session: Mutex<Session>,
}

impl std::fmt::Debug for BoundaryNet {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("BoundaryNet").field("path", &self.path).field("sha256", &self.sha256).finish_non_exhaustive()
    }
}

impl BoundaryNet {
    /// Loads ONNX Runtime ([`init_runtime`]) and the network of
    /// `manifest_path`, its file checked against the manifest's SHA-256.
    pub fn open(manifest_path: &Path, ort_lib: Option<&Path>, intra_threads: usize) -> Result<Self, BoundaryError> {
        let text = std::fs::read_to_string(manifest_path)
            .map_err(|source| ManifestError::Read { path: manifest_path.into(), source })?;
        let raw: Raw = serde_json::from_str(&text)
            .map_err(|e| ManifestError::Malformed { path: manifest_path.into(), reason: e.to_string() })?;
        if raw.format != FORMAT {
            return Err(ManifestError::Malformed {
                path: manifest_path.into(),
                reason: format!("format '{}', expected '{FORMAT}'", raw.format),
            }
            .into());
        }
        let path = manifest_path.parent().unwrap_or(Path::new(".")).join(&raw.file);
        let bytes = std::fs::read(&path).map_err(|source| ManifestError::ReadGraph { path: path.clone(), source })?;
        let found = sha256_hex(&bytes);
        if found != raw.sha256 {
            return Err(ManifestError::Checksum { path, expected: raw.sha256, found }.into());
        }
        init_runtime(ort_lib)?;
        let session = open_session(&bytes, &path.display().to_string(), intra_threads)?;
        Ok(Self { path, sha256: found, training_iterations: raw.training_iterations, session: Mutex::new(session) })
    }

    /// The network's logits over `window` of `frame` (even, from
    /// [`BoundaryMap::window_of`]).
    pub fn run(&self, frame: &DepthFrame, window: [u32; 4]) -> Result<BoundaryMap, BoundaryError> {
        let [u0, v0, w, h] = window;
        if w < 2
            || h < 2
            || u0 % 2 == 1
            || v0 % 2 == 1
            || w % 2 == 1
            || h % 2 == 1
            || u0 + w > frame.width()
            || v0 + h > frame.height()
        {
            return Err(BoundaryError::Window { window, width: frame.width(), height: frame.height() });
        }
        let err = |reason: String| BoundaryError::Run { path: self.path.clone(), reason };
        let depth = BoundaryMap::input(frame, window);
        let (hw, hh) = (i64::from(w / 2), i64::from(h / 2));
        let depth = Tensor::from_array((vec![1i64, 1, hh, hw], depth)).map_err(|e| err(e.to_string()))?;
        let fx = Tensor::from_array((vec![1i64, 1, 1, 1], vec![(frame.intrinsics.fx / 2.0) as f32]))
            .map_err(|e| err(e.to_string()))?;
        let mut session = self.session.lock().unwrap_or_else(std::sync::PoisonError::into_inner);
        let outputs = session.run(ort::inputs!["depth" => depth, "fx" => fx]).map_err(|e| err(e.to_string()))?;
        let value = outputs.get("boundary").ok_or_else(|| err("no output 'boundary'".into()))?;
        let (shape, data) = value.try_extract_tensor::<f32>().map_err(|e| err(e.to_string()))?;
        if data.len() != (hw * hh) as usize {
            return Err(err(format!("output shape {shape:?}, expected [1, 1, {hh}, {hw}]")));
        }
        Ok(BoundaryMap { window, logits: data.to_vec() })
    }
}
