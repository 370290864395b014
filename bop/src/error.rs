//! The one error type of the dataset files.
//!
//! Every reader and writer of this crate fails with a [`BopError`] that names
//! the file and says what is wrong with it: a person with a broken dataset
//! has only the message to go on, and a torn or missing file must be an
//! error, never a panic. One enum serves the BOP, ROBI and result-CSV
//! modules because their failures are the same few kinds (missing, unreadable,
//! malformed, inconsistent), all about files.

use std::path::PathBuf;

use thiserror::Error;
use zerobp_cad::load::LoadError;

/// Why a dataset, results or model file cannot be read or written.
#[derive(Debug, Error)]
pub enum BopError {
    /// A file or directory the dataset needs does not exist.
    #[error("{path} is missing: {what}")]
    Missing { path: PathBuf, what: String },
    /// A file exists but could not be read.
    #[error("cannot read {path}: {source}")]
    Read { path: PathBuf, source: std::io::Error },
    /// A file or directory could not be written.
    #[error("cannot write {path}: {source}")]
    Write { path: PathBuf, source: std::io::Error },
    /// A JSON file does not parse or lacks a field; serde's message gives
    /// the line and column.
    #[error("{path} is not a valid {what}: {source}")]
    Json { path: PathBuf, what: &'static str, source: serde_json::Error },
    /// An image file is not a readable PNG (truncated, not a PNG at all).
    #[error("{path} is not a readable PNG: {detail}")]
    Png { path: PathBuf, detail: String },
    /// A PNG decodes but has the wrong pixel format.
    #[error("{path} is {found}, but a {what} must be {expected}")]
    PixelFormat { path: PathBuf, what: &'static str, expected: &'static str, found: String },
    /// Two images of one frame have different sizes.
    #[error("{path} is {found_width}×{found_height} pixels, but {reference} is {width}×{height}")]
    SizeMismatch { path: PathBuf, found_width: u32, found_height: u32, reference: String, width: u32, height: u32 },
    /// The files of a scene disagree (an image in one and not the other, a
    /// different instance count).
    #[error("{path}: {detail}")]
    Inconsistent { path: PathBuf, detail: String },
    /// A value in a file is out of range (a rotation that is not proper, a
    /// non-positive depth scale, a malformed name).
    #[error("{path}: {detail}")]
    Invalid { path: PathBuf, detail: String },
    /// A line of a text file (results CSV, camera YAML) does not parse.
    #[error("{path}:{line}: {detail}")]
    Syntax { path: PathBuf, line: usize, detail: String },
    /// A directory that should hold scenes holds none.
    #[error("{path} holds no scenes: {hint}")]
    NoScenes { path: PathBuf, hint: String },
    /// A frame handed to [`crate::dataset::SceneWriter`] is malformed.
    #[error("frame {im_id} of scene {scene_id}: {detail}")]
    BadFrame { scene_id: u32, im_id: u32, detail: String },
    /// A model handed to a writer or loaded for evaluation is unusable.
    #[error("object {obj_id}: {detail}")]
    BadModel { obj_id: u32, detail: String },
    /// [`crate::dataset::SceneWriter::create`] found a scene already there.
    #[error("{path} already holds files: remove it, or use SceneWriter::replace to overwrite the scene")]
    SceneExists { path: PathBuf },
    /// A model mesh could not be loaded (the error names the file).
    #[error(transparent)]
    Mesh(#[from] LoadError),
}
