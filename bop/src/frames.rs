//! Frames as the pipeline takes them: a validated depth frame from a BOP
//! frame or from a single depth PNG with its `camera.json`, and the bin box
//! a synthetic scene records (`scene_bin.json`). Each file here has this one
//! typed owner, which reads and writes it.

use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};
use zerobp_core::frame::bin::BinBox;
use zerobp_core::frame::depth::DepthFrame;
use zerobp_core::geometry::camera::Intrinsics;

use crate::dataset::{Dataset, FrameRef, scene_dir};
use crate::error::BopError;
use crate::io::{read_json, write_durable};

/// The bin of a synthetic scene (`<scene>/scene_bin.json`, written by
/// `zerobp synth`): the inner box, wall and floor thickness in millimetres,
/// in the scene's world frame (world = bin: origin at the inner floor
/// centre, z up), so each frame's `cam_R_w2c`/`cam_t_w2c` is
/// `camera_from_bin`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SceneBin {
    pub inner_mm: [f64; 3],
    pub wall_mm: f64,
    pub floor_mm: f64,
    /// A note for people reading the file.
    #[serde(default)]
    pub frame: String,
}

/// The note [`SceneBin::frame`] carries.
pub const SCENE_BIN_FRAME: &str =
    "world = bin: origin at the inner floor centre, z up; cam_R_w2c/cam_t_w2c give camera_from_bin";

/// `scene_bin.json` of a scene.
pub fn scene_bin_path(dataset_root: &Path, split: &str, scene_id: u32) -> PathBuf {
    scene_dir(dataset_root, split, scene_id).join("scene_bin.json")
}

/// Writes a scene's bin, atomically and durably.
pub fn write_scene_bin(path: &Path, bin: &SceneBin) -> Result<(), BopError> {
    let mut text = serde_json::to_string_pretty(bin)
        .map_err(|e| BopError::Invalid { path: path.to_owned(), detail: format!("cannot serialise the bin: {e}") })?;
    text.push('\n');
    write_durable(path, text.as_bytes())
}

/// Reads a scene's bin; the lengths must be positive and finite.
pub fn read_scene_bin(path: &Path) -> Result<SceneBin, BopError> {
    let bin: SceneBin = read_json(path, "scene_bin.json (the bin box of a synthetic scene)")?;
    if !bin.inner_mm.iter().all(|v| v.is_finite() && *v > 0.0) {
        return Err(BopError::Invalid {
            path: path.to_owned(),
            detail: format!("inner_mm must hold three positive lengths, got {:?}", bin.inner_mm),
        });
    }
    Ok(bin)
}

/// The calibrated bin of a synthetic scene's frame: `scene_bin.json` plus
/// the frame's `camera_from_world` (world = bin).
pub fn recorded_bin(dataset_root: &Path, split: &str, frame: &FrameRef) -> Result<BinBox, BopError> {
    let path = scene_bin_path(dataset_root, split, frame.scene_id);
    let bin = read_scene_bin(&path)?;
    let camera_from_bin = frame.camera.camera_from_world().ok_or_else(|| BopError::Invalid {
        path: scene_dir(dataset_root, split, frame.scene_id).join("scene_camera.json"),
        detail: format!("image {} has no cam_R_w2c/cam_t_w2c for the bin pose", frame.im_id),
    })?;
    Ok(BinBox { camera_from_bin, inner_m: bin.inner_mm.map(|v| v / 1000.0) })
}

/// Intrinsics of a BOP frame from its `cam_K` and depth image size.
pub fn frame_intrinsics(frame: &FrameRef, width: u32, height: u32) -> Result<Intrinsics, BopError> {
    Intrinsics::from_bop_cam_k(&frame.camera.cam_k, width, height).map_err(|e| BopError::BadFrame {
        scene_id: frame.scene_id,
        im_id: frame.im_id,
        detail: format!("cam_K: {e}"),
    })
}

/// The validated depth frame of a BOP frame, and its name for messages
/// ("scene S image I").
pub fn load_frame(ds: &Dataset, frame: &FrameRef) -> Result<(DepthFrame, String), BopError> {
    let depth = ds.read_depth_mm(frame)?;
    let k = frame_intrinsics(frame, depth.width, depth.height)?;
    let what = format!("scene {} image {}", frame.scene_id, frame.im_id);
    let df = DepthFrame::from_mm(k, &depth.depth_mm).map_err(|e| BopError::BadFrame {
        scene_id: frame.scene_id,
        im_id: frame.im_id,
        detail: format!("depth: {e}"),
    })?;
    Ok((df, what))
}

/// A single frame's intrinsics (`camera.json`, as BOP's per-dataset
/// camera file): pixels, and depth PNG value × `depth_scale` = mm.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct CameraJson {
    pub fx: f64,
    pub fy: f64,
    pub cx: f64,
    pub cy: f64,
    pub depth_scale: f64,
}

/// Reads `camera.json`.
pub fn read_camera_json(path: &Path) -> Result<CameraJson, BopError> {
    let c: CameraJson = read_json(path, "camera.json (fx, fy, cx, cy, depth_scale)")?;
    if !(c.depth_scale.is_finite() && c.depth_scale > 0.0) {
        return Err(BopError::Invalid {
            path: path.to_owned(),
            detail: format!("depth_scale must be positive, got {}", c.depth_scale),
        });
    }
    Ok(c)
}

/// A depth frame from a 16-bit depth PNG and its `camera.json` (single-frame
/// estimates, the exec camera's output).
pub fn read_depth_files(depth: &Path, camera_json: &Path) -> Result<DepthFrame, BopError> {
    let c = read_camera_json(camera_json)?;
    let img = image::open(depth).map_err(|e| BopError::Png { path: depth.to_owned(), detail: e.to_string() })?;
    let image::DynamicImage::ImageLuma16(buf) = img else {
        return Err(BopError::PixelFormat {
            path: depth.to_owned(),
            what: "depth image",
            expected: "a 16-bit grayscale PNG (value × depth_scale = mm)",
            found: format!("{:?}", img.color()),
        });
    };
    let (w, h) = buf.dimensions();
    let k = Intrinsics::try_new(w, h, c.fx, c.fy, c.cx, c.cy)
        .map_err(|e| BopError::Invalid { path: camera_json.to_owned(), detail: format!("intrinsics: {e}") })?;
    let mm: Vec<f32> = buf.as_raw().iter().map(|&d| d as f32 * c.depth_scale as f32).collect();
    DepthFrame::from_mm(k, &mm).map_err(|e| BopError::Invalid { path: depth.to_owned(), detail: format!("depth: {e}") })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn scene_bin_round_trips_and_bad_lengths_name_the_file() {
        let dir = tempfile::tempdir().expect("tempdir");
        let path = dir.path().join("scene_bin.json");
        let bin =
            SceneBin { inner_mm: [300.0, 200.0, 150.0], wall_mm: 10.0, floor_mm: 8.0, frame: SCENE_BIN_FRAME.into() };
        write_scene_bin(&path, &bin).expect("write");
        assert_eq!(read_scene_bin(&path).expect("read"), bin);
        std::fs::write(&path, r#"{"inner_mm":[300,0,150],"wall_mm":10,"floor_mm":8}"#).expect("write");
        let e = read_scene_bin(&path).expect_err("zero length").to_string();
        assert!(e.contains("scene_bin.json") && e.contains("inner_mm"), "{e}");
        let e = read_scene_bin(&dir.path().join("none.json")).expect_err("missing").to_string();
        assert!(e.contains("none.json") && e.contains("missing"), "{e}");
    }

    #[test]
    fn camera_json_needs_every_number() {
        let dir = tempfile::tempdir().expect("tempdir");
        let path = dir.path().join("camera.json");
        std::fs::write(&path, r#"{"fx":50,"fy":50,"cx":32,"depth_scale":0.1}"#).expect("write");
        let e = read_camera_json(&path).expect_err("no cy").to_string();
        assert!(e.contains("camera.json") && e.contains("cy"), "{e}");
        std::fs::write(&path, r#"{"fx":50,"fy":50,"cx":32,"cy":24,"depth_scale":0.1}"#).expect("write");
        assert_eq!(read_camera_json(&path).expect("read").cy, 24.0);
    }
}
