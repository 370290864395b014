//! BOP datasets on disk: the writer the scene generator calls and the
//! reader the evaluator uses.
//!
//! The design decision: **the files are BOP's format, unchanged** (bop_toolkit
//! `docs/bop_datasets_format.md`): `<root>/<split>/<scene:06>/` with
//! `scene_camera.json`, `scene_gt.json`, `scene_gt_info.json`, `depth/`,
//! `gray/`, `mask_visib/`, and `<root>/models/` with `obj_XXXXXX.ply` and
//! `models_info.json`. A synthetic bin written here can be scored by
//! bop_toolkit and a real BOP dataset can be scored by zerobp, so numbers
//! are comparable across tools. Lengths in these files are millimetres, as
//! BOP has them; the types below keep the file's units and field names, and
//! the only conversions to zerobp's metres are [`GtPose::camera_from_model`],
//! [`GtPose::from_camera_from_model`] and [`ModelInfo`]'s symmetry helpers,
//! all through `zerobp_core::geometry::transform::{from_bop, to_bop}`.
//!
//! Everything read is validated when the dataset is opened (ids consistent
//! across files, rotations proper, depth scale positive), so a consumer sees
//! only well-formed frames; images are checked when they are decoded. The
//! writer validates each frame before touching the disk, writes images under
//! their final names by rename, and writes the scene JSON files durably in
//! [`SceneWriter::finish`], so a scene without `scene_camera.json` is an
//! unfinished write and the reader says so.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use image::DynamicImage;
use nalgebra::{Matrix3, Point3, Vector3};
use serde::{Deserialize, Serialize};
use zerobp_cad::store::ModelBody;
use zerobp_core::geometry::mesh::{Aabb, TriMesh};
use zerobp_core::geometry::symmetry::{ContinuousSymmetry, Symmetries};
use zerobp_core::geometry::transform::{MM_PER_M, Rigid3, from_bop, rigid_from_rotation_translation, to_bop};

use crate::error::BopError;
use crate::io::{
    create_dir, describe, encode_png_gray8, encode_png_gray16, json_lines, read_json, read_png, write_durable,
    write_replace,
};

/// Camera of one image (`scene_camera.json`): intrinsics and, optionally,
/// the camera's pose in the world.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CameraParams {
    /// Row-major 3×3 intrinsic matrix, pixels.
    #[serde(rename = "cam_K")]
    pub cam_k: [f64; 9],
    /// Depth PNG value × `depth_scale` = millimetres.
    pub depth_scale: f64,
    /// Row-major rotation of `camera_from_world`.
    #[serde(rename = "cam_R_w2c", default, skip_serializing_if = "Option::is_none")]
    pub cam_r_w2c: Option<[f64; 9]>,
    /// Translation of `camera_from_world`, mm.
    #[serde(rename = "cam_t_w2c", default, skip_serializing_if = "Option::is_none")]
    pub cam_t_w2c: Option<[f64; 3]>,
}

impl CameraParams {
    /// `camera_from_world` (metres), if the file gives it.
    pub fn camera_from_world(&self) -> Option<Rigid3> {
        from_bop(self.cam_r_w2c.as_ref()?, self.cam_t_w2c.as_ref()?)
    }

    /// Sets `cam_R_w2c` / `cam_t_w2c` from `camera_from_world` (metres).
    pub fn with_camera_from_world(mut self, camera_from_world: &Rigid3) -> Self {
        let (r, t) = to_bop(camera_from_world);
        self.cam_r_w2c = Some(r);
        self.cam_t_w2c = Some(t);
        self
    }

    /// What is wrong with these values, if anything.
    fn problem(&self) -> Option<String> {
        let k = &self.cam_k;
        if !(k.iter().all(|v| v.is_finite()) && k[0] > 0.0 && k[4] > 0.0) {
            return Some(format!("cam_K must be finite with positive focal lengths, got {k:?}"));
        }
        if !(self.depth_scale.is_finite() && self.depth_scale > 0.0) {
            return Some(format!("depth_scale must be positive, got {}", self.depth_scale));
        }
        match (&self.cam_r_w2c, &self.cam_t_w2c) {
            (None, None) => None,
            (Some(_), Some(t)) if t.iter().all(|v| v.is_finite()) && self.camera_from_world().is_some() => None,
            _ => Some("cam_R_w2c / cam_t_w2c must both be given, finite, with a proper rotation".into()),
        }
    }
}

/// One ground-truth instance of an image (`scene_gt.json`).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct GtPose {
    pub obj_id: u32,
    /// Row-major rotation of `camera_from_model`.
    #[serde(rename = "cam_R_m2c")]
    pub cam_r_m2c: [f64; 9],
    /// Translation of `camera_from_model`, mm.
    #[serde(rename = "cam_t_m2c")]
    pub cam_t_m2c: [f64; 3],
}

impl GtPose {
    /// `camera_from_model` in metres; `None` if the rotation is not proper
    /// or a value is not finite (never for a pose read by [`Dataset::open`]).
    pub fn camera_from_model(&self) -> Option<Rigid3> {
        if !self.cam_t_m2c.iter().all(|v| v.is_finite()) {
            return None;
        }
        from_bop(&self.cam_r_m2c, &self.cam_t_m2c)
    }

    /// From `camera_from_model` in metres.
    pub fn from_camera_from_model(obj_id: u32, camera_from_model: &Rigid3) -> Self {
        let (cam_r_m2c, cam_t_m2c) = to_bop(camera_from_model);
        Self { obj_id, cam_r_m2c, cam_t_m2c }
    }
}

/// Visibility statistics of one instance (`scene_gt_info.json`).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct GtInfo {
    /// Bounding box of the whole silhouette: x, y, width, height (pixels).
    pub bbox_obj: [i32; 4],
    /// Bounding box of the visible part.
    pub bbox_visib: [i32; 4],
    /// Pixels of the silhouette, occlusion ignored.
    pub px_count_all: u64,
    /// Silhouette pixels with a valid depth.
    pub px_count_valid: u64,
    /// Visible silhouette pixels.
    pub px_count_visib: u64,
    /// `px_count_visib / px_count_all`.
    pub visib_fract: f64,
}

/// A continuous symmetry in BOP's form: unit axis and a point on it (mm).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct ContinuousSym {
    pub axis: [f64; 3],
    pub offset: [f64; 3],
}

/// One entry of `models_info.json`, millimetres.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ModelInfo {
    /// Largest distance between two vertices, mm.
    pub diameter: f64,
    pub min_x: f64,
    pub min_y: f64,
    pub min_z: f64,
    pub size_x: f64,
    pub size_y: f64,
    pub size_z: f64,
    /// `model_from_model` 4×4, row-major, translation in mm.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub symmetries_discrete: Vec<[f64; 16]>,
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub symmetries_continuous: Vec<ContinuousSym>,
}

impl ModelInfo {
    /// From a prepared model (its exact diameter, bounding box and detected
    /// symmetries, metres) to BOP's millimetres.
    pub fn from_prepared(body: &ModelBody) -> ModelInfo {
        Self::from_parts(body.diameter_m, &body.aabb, &body.symmetries)
    }

    /// From a mesh (metres) and its symmetries; the diameter is computed
    /// exactly ([`TriMesh::diameter`]).
    pub fn from_mesh(mesh: &TriMesh, symmetries: &Symmetries) -> ModelInfo {
        Self::from_parts(mesh.diameter(), &mesh.aabb(), symmetries)
    }

    fn from_parts(diameter_m: f64, aabb: &Aabb, symmetries: &Symmetries) -> ModelInfo {
        let size = aabb.size() * MM_PER_M;
        let min = aabb.min * MM_PER_M;
        let symmetries_discrete = symmetries
            .discrete
            .iter()
            .map(|model_from_model| {
                let (r, t) = to_bop(model_from_model);
                let mut m = [0.0; 16];
                for row in 0..3 {
                    m[row * 4..row * 4 + 3].copy_from_slice(&r[row * 3..row * 3 + 3]);
                    m[row * 4 + 3] = t[row];
                }
                m[15] = 1.0;
                m
            })
            .collect();
        let symmetries_continuous = symmetries
            .continuous
            .iter()
            .map(|c| {
                let axis = c.axis.normalize();
                let offset = c.point.coords * MM_PER_M;
                ContinuousSym { axis: [axis.x, axis.y, axis.z], offset: [offset.x, offset.y, offset.z] }
            })
            .collect();
        ModelInfo {
            diameter: diameter_m * MM_PER_M,
            min_x: min.x,
            min_y: min.y,
            min_z: min.z,
            size_x: size.x,
            size_y: size.y,
            size_z: size.z,
            symmetries_discrete,
            symmetries_continuous,
        }
    }

    /// The symmetries in zerobp's form (metres). Entries that are not a
    /// proper rigid transform or have a zero axis are left out;
    /// [`models_info`] rejects such files when it reads them.
    pub fn symmetries(&self) -> Symmetries {
        let discrete = self.symmetries_discrete.iter().filter_map(discrete_from_bop).collect();
        let continuous = self
            .symmetries_continuous
            .iter()
            .filter_map(|c| {
                let axis = Vector3::from(c.axis).try_normalize(1e-12)?;
                let point = Point3::from(Vector3::from(c.offset) / MM_PER_M);
                point.coords.iter().all(|v| v.is_finite()).then_some(ContinuousSymmetry { axis, point })
            })
            .collect();
        Symmetries { continuous, discrete }
    }

    /// Whether ADD-S (not ADD) applies.
    pub fn is_symmetric(&self) -> bool {
        !self.symmetries_discrete.is_empty() || !self.symmetries_continuous.is_empty()
    }

    /// The diameter in metres.
    pub fn diameter_m(&self) -> f64 {
        self.diameter / MM_PER_M
    }

    fn problem(&self) -> Option<String> {
        if !(self.diameter.is_finite() && self.diameter > 0.0) {
            return Some(format!("diameter must be positive, got {}", self.diameter));
        }
        let bounds = [self.min_x, self.min_y, self.min_z, self.size_x, self.size_y, self.size_z];
        if !bounds.iter().all(|v| v.is_finite()) {
            return Some("min_* / size_* must be finite".into());
        }
        if let Some(i) = self.symmetries_discrete.iter().position(|m| discrete_from_bop(m).is_none()) {
            return Some(format!("symmetries_discrete[{i}] is not a proper rigid transform"));
        }
        if let Some(i) = self.symmetries_continuous.iter().position(|c| {
            !c.axis.iter().chain(&c.offset).all(|v| v.is_finite()) || Vector3::from(c.axis).norm() < 1e-12
        }) {
            return Some(format!("symmetries_continuous[{i}] needs a finite, non-zero axis and offset"));
        }
        None
    }
}

/// A BOP 4×4 row-major `model_from_model` (mm) as a rigid transform
/// (metres); `None` unless it is one.
fn discrete_from_bop(m: &[f64; 16]) -> Option<Rigid3> {
    rigid_from_row_major_mm(m, 1e-3)
}

/// A 4×4 row-major rigid transform with its translation in mm, in metres;
/// `None` unless the bottom row is 0 0 0 1 and the rotation is orthonormal
/// (|RᵀR − I| ≤ `tolerance`) with determinant +1. The rotation is then
/// projected onto SO(3), removing the rounding of the printed values.
pub(crate) fn rigid_from_row_major_mm(m: &[f64; 16], tolerance: f64) -> Option<Rigid3> {
    if !m.iter().all(|v| v.is_finite()) || m[12..15].iter().any(|v| v.abs() > 1e-6) || (m[15] - 1.0).abs() > 1e-6 {
        return None;
    }
    let r = Matrix3::new(m[0], m[1], m[2], m[4], m[5], m[6], m[8], m[9], m[10]);
    if (r.transpose() * r - Matrix3::identity()).abs().max() > tolerance {
        return None;
    }
    rigid_from_rotation_translation(&r, &(Vector3::new(m[3], m[7], m[11]) / MM_PER_M))
}

/// Everything [`SceneWriter::write_frame`] writes for one image.
#[derive(Debug, Clone, PartialEq)]
pub struct FrameData {
    pub im_id: u32,
    pub width: u32,
    pub height: u32,
    /// width×height, row-major, depth PNG units: value × `camera.depth_scale`
    /// = mm; 0 = no measurement.
    pub depth: Vec<u16>,
    /// width×height, row-major, 8-bit intensity (written to `gray/`).
    pub gray: Option<Vec<u8>>,
    pub camera: CameraParams,
    pub gt: Vec<GtPose>,
    /// One per `gt`, same order.
    pub gt_info: Vec<GtInfo>,
    /// One per `gt`, width×height, row-major, 0 or 255.
    pub masks_visib: Vec<Vec<u8>>,
}

impl FrameData {
    /// What is wrong with this frame, if anything.
    fn problem(&self) -> Option<String> {
        let (w, h) = (self.width, self.height);
        if w == 0 || h == 0 {
            return Some(format!("image size must be positive, got {w}×{h}"));
        }
        let Some(n) = (w as usize).checked_mul(h as usize) else {
            return Some(format!("image size {w}×{h} is too large"));
        };
        if self.depth.len() != n {
            return Some(format!("depth has {} values, but {w}×{h} needs {n}", self.depth.len()));
        }
        if let Some(g) = &self.gray
            && g.len() != n
        {
            return Some(format!("gray has {} values, but {w}×{h} needs {n}", g.len()));
        }
        if let Some(p) = self.camera.problem() {
            return Some(format!("camera: {p}"));
        }
        if self.gt_info.len() != self.gt.len() {
            return Some(format!(
                "{} gt_info entries for {} gt poses: give one per pose",
                self.gt_info.len(),
                self.gt.len()
            ));
        }
        if self.masks_visib.len() != self.gt.len() {
            return Some(format!("{} masks for {} gt poses: give one per pose", self.masks_visib.len(), self.gt.len()));
        }
        for (k, g) in self.gt.iter().enumerate() {
            if g.camera_from_model().is_none() {
                return Some(format!("gt {k} (object {}) is not finite or its rotation is not proper", g.obj_id));
            }
        }
        for (k, info) in self.gt_info.iter().enumerate() {
            if !(0.0..=1.0).contains(&info.visib_fract) {
                return Some(format!("gt_info {k}: visib_fract must be in [0, 1], got {}", info.visib_fract));
            }
        }
        for (k, m) in self.masks_visib.iter().enumerate() {
            if m.len() != n {
                return Some(format!("mask {k} has {} values, but {w}×{h} needs {n}", m.len()));
            }
            if let Some(v) = m.iter().find(|&&v| v != 0 && v != 255) {
                return Some(format!("mask {k} has value {v}: masks are 0 or 255"));
            }
        }
        None
    }
}

/// Writes one scene of a BOP split, frame by frame; the scene JSON files
/// are written by [`SceneWriter::finish`] (without it the scene is
/// unfinished and [`Dataset::open`] refuses it).
#[derive(Debug)]
pub struct SceneWriter {
    scene_id: u32,
    scene_dir: PathBuf,
    cameras: BTreeMap<u32, CameraParams>,
    gts: BTreeMap<u32, Vec<GtPose>>,
    infos: BTreeMap<u32, Vec<GtInfo>>,
}

/// `<root>/<split>/<scene_id:06>`.
pub fn scene_dir(dataset_root: &Path, split: &str, scene_id: u32) -> PathBuf {
    dataset_root.join(split).join(format!("{scene_id:06}"))
}

impl SceneWriter {
    /// Starts scene `scene_id` of `split` under `dataset_root`; refuses a
    /// scene directory that already holds files ([`BopError::SceneExists`]).
    pub fn create(dataset_root: &Path, split: &str, scene_id: u32) -> Result<SceneWriter, BopError> {
        let dir = scene_dir(dataset_root, split, scene_id);
        let occupied = match std::fs::read_dir(&dir) {
            Ok(mut entries) => entries.next().is_some(),
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => false,
            Err(source) => return Err(BopError::Read { path: dir, source }),
        };
        if occupied {
            return Err(BopError::SceneExists { path: dir });
        }
        Self::start(dir, scene_id)
    }

    /// Like [`SceneWriter::create`], but first removes whatever the scene
    /// directory holds.
    pub fn replace(dataset_root: &Path, split: &str, scene_id: u32) -> Result<SceneWriter, BopError> {
        let dir = scene_dir(dataset_root, split, scene_id);
        match std::fs::remove_dir_all(&dir) {
            Ok(()) => {}
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => {}
            Err(source) => return Err(BopError::Write { path: dir, source }),
        }
        Self::start(dir, scene_id)
    }

    fn start(scene_dir: PathBuf, scene_id: u32) -> Result<SceneWriter, BopError> {
        create_dir(&scene_dir.join("depth"))?;
        create_dir(&scene_dir.join("mask_visib"))?;
        Ok(SceneWriter { scene_id, scene_dir, cameras: BTreeMap::new(), gts: BTreeMap::new(), infos: BTreeMap::new() })
    }

    pub fn scene_dir(&self) -> &Path {
        &self.scene_dir
    }

    /// Validates `frame` and writes its images: `depth/<im_id:06>.png`
    /// (16-bit gray), `gray/<im_id:06>.png` if given, and
    /// `mask_visib/<im_id:06>_<k:06>.png` (8-bit) per instance.
    pub fn write_frame(&mut self, frame: &FrameData) -> Result<(), BopError> {
        let bad = |detail: String| BopError::BadFrame { scene_id: self.scene_id, im_id: frame.im_id, detail };
        if let Some(p) = frame.problem() {
            return Err(bad(p));
        }
        if self.cameras.contains_key(&frame.im_id) {
            return Err(bad("this im_id was already written to the scene".into()));
        }
        let (w, h, im) = (frame.width, frame.height, frame.im_id);
        let path = self.scene_dir.join("depth").join(format!("{im:06}.png"));
        write_replace(&path, &encode_png_gray16(&path, w, h, &frame.depth)?)?;
        if let Some(gray) = &frame.gray {
            let dir = self.scene_dir.join("gray");
            create_dir(&dir)?;
            let path = dir.join(format!("{im:06}.png"));
            write_replace(&path, &encode_png_gray8(&path, w, h, gray)?)?;
        }
        for (k, mask) in frame.masks_visib.iter().enumerate() {
            let path = self.scene_dir.join("mask_visib").join(format!("{im:06}_{k:06}.png"));
            write_replace(&path, &encode_png_gray8(&path, w, h, mask)?)?;
        }
        self.cameras.insert(im, frame.camera.clone());
        self.gts.insert(im, frame.gt.clone());
        self.infos.insert(im, frame.gt_info.clone());
        Ok(())
    }

    /// Writes `scene_gt_info.json`, `scene_gt.json` and, last,
    /// `scene_camera.json`, each atomically and durably.
    pub fn finish(self) -> Result<(), BopError> {
        let path = self.scene_dir.join("scene_gt_info.json");
        write_durable(&path, &json_lines(&path, &self.infos)?)?;
        let path = self.scene_dir.join("scene_gt.json");
        write_durable(&path, &json_lines(&path, &self.gts)?)?;
        let path = self.scene_dir.join("scene_camera.json");
        write_durable(&path, &json_lines(&path, &self.cameras)?)
    }
}

/// `<root>/models/obj_<obj_id:06>.ply`.
pub fn model_path(dataset_root: &Path, obj_id: u32) -> PathBuf {
    dataset_root.join("models").join(format!("obj_{obj_id:06}.ply"))
}

/// Writes `<root>/models/obj_XXXXXX.ply` (binary little-endian, mm) for
/// each model and `<root>/models/models_info.json` listing exactly these
/// models. Meshes are in metres.
pub fn write_models(dataset_root: &Path, models: &[(u32, &TriMesh, ModelInfo)]) -> Result<(), BopError> {
    let mut infos = BTreeMap::new();
    for (obj_id, _, info) in models {
        if let Some(p) = info.problem() {
            return Err(BopError::BadModel { obj_id: *obj_id, detail: format!("model info: {p}") });
        }
        if infos.insert(*obj_id, info).is_some() {
            return Err(BopError::BadModel { obj_id: *obj_id, detail: "given twice".into() });
        }
    }
    let dir = dataset_root.join("models");
    create_dir(&dir)?;
    for (obj_id, mesh, _) in models {
        let bytes = ply_bytes(mesh).map_err(|detail| BopError::BadModel { obj_id: *obj_id, detail })?;
        write_durable(&model_path(dataset_root, *obj_id), &bytes)?;
    }
    let path = dir.join("models_info.json");
    write_durable(&path, &json_lines(&path, infos)?)
}

/// A binary little-endian PLY of `mesh` in millimetres: float x y z and
/// `list uchar int vertex_indices`, as BOP's models.
fn ply_bytes(mesh: &TriMesh) -> Result<Vec<u8>, String> {
    let (v, t) = (mesh.vertices(), mesh.triangles());
    if v.len() > i32::MAX as usize {
        return Err(format!("{} vertices do not fit PLY's int indices", v.len()));
    }
    let header = format!(
        "ply\nformat binary_little_endian 1.0\ncomment zerobp: millimetres\nelement vertex {}\n\
         property float x\nproperty float y\nproperty float z\nelement face {}\n\
         property list uchar int vertex_indices\nend_header\n",
        v.len(),
        t.len()
    );
    let mut out = header.into_bytes();
    out.reserve(v.len() * 12 + t.len() * 13);
    for p in v {
        for c in (p.coords * MM_PER_M).iter() {
            out.extend_from_slice(&(*c as f32).to_le_bytes());
        }
    }
    for tri in t {
        out.push(3);
        for &i in tri {
            // Validated meshes index existing vertices, and their count fits i32.
            out.extend_from_slice(&(i as i32).to_le_bytes());
        }
    }
    Ok(out)
}

/// Reads `<root>/models/models_info.json`.
pub fn models_info(dataset_root: &Path) -> Result<BTreeMap<u32, ModelInfo>, BopError> {
    read_models_info(&dataset_root.join("models").join("models_info.json"))
}

/// Reads and validates a `models_info.json`.
pub fn read_models_info(path: &Path) -> Result<BTreeMap<u32, ModelInfo>, BopError> {
    let infos: BTreeMap<u32, ModelInfo> = read_json(path, "BOP models_info.json")?;
    for (obj_id, info) in &infos {
        if let Some(p) = info.problem() {
            return Err(BopError::Invalid { path: path.to_owned(), detail: format!("object {obj_id}: {p}") });
        }
    }
    Ok(infos)
}

/// One entry of BOP's `test_targets*.json` (e.g. `test_targets_bop19.json`
/// in the dataset root): an object to look for in an image, and, where
/// given, how many of it are there. A recording of one's own says with it
/// which parts to look for without any ground truth.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct TestTarget {
    pub scene_id: u32,
    pub im_id: u32,
    pub obj_id: u32,
    /// BOP 19's lists give it; BOP 24's detection lists do not.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub inst_count: Option<u32>,
}

/// The dataset root's target list: `test_targets*.json`, the last by name
/// when there are several (BOP 24's after BOP 19's); `None` when there is
/// none.
pub fn find_test_targets(dataset_root: &Path) -> Result<Option<PathBuf>, BopError> {
    let entries =
        std::fs::read_dir(dataset_root).map_err(|source| BopError::Read { path: dataset_root.to_owned(), source })?;
    let mut found = Vec::new();
    for entry in entries {
        let entry = entry.map_err(|source| BopError::Read { path: dataset_root.to_owned(), source })?;
        let name = entry.file_name();
        let Some(name) = name.to_str() else { continue };
        if name.starts_with("test_targets") && name.ends_with(".json") && entry.path().is_file() {
            found.push(entry.path());
        }
    }
    found.sort();
    Ok(found.pop())
}

/// Reads a `test_targets*.json`: a JSON list of
/// `{"scene_id", "im_id", "obj_id", "inst_count"}`.
pub fn read_test_targets(path: &Path) -> Result<Vec<TestTarget>, BopError> {
    let targets: Vec<TestTarget> = read_json(path, "BOP test_targets list")?;
    if targets.is_empty() {
        return Err(BopError::Invalid { path: path.to_owned(), detail: "the list names no targets".into() });
    }
    if let Some(t) = targets.iter().find(|t| t.inst_count == Some(0)) {
        return Err(BopError::Invalid {
            path: path.to_owned(),
            detail: format!(
                "scene {} image {} object {}: inst_count must be at least 1",
                t.scene_id, t.im_id, t.obj_id
            ),
        });
    }
    Ok(targets)
}

/// One image of a dataset: where its files are and its ground truth.
#[derive(Debug, Clone, PartialEq)]
pub struct FrameRef {
    pub scene_id: u32,
    pub im_id: u32,
    pub depth_path: PathBuf,
    /// One per `gt` (BOP); empty where the dataset has no masks (ROBI).
    pub mask_visib_paths: Vec<PathBuf>,
    pub camera: CameraParams,
    pub gt: Vec<GtPose>,
    /// One per `gt`, or empty if the scene has no `scene_gt_info.json`.
    pub gt_info: Vec<GtInfo>,
}

/// A split of a BOP dataset, indexed.
#[derive(Debug, Clone)]
pub struct Dataset {
    root: PathBuf,
    split: String,
    scene_ids: Vec<u32>,
    frames: Vec<FrameRef>,
    /// Scenes without `scene_gt.json` (only with [`Dataset::open_recording`]).
    without_gt: Vec<u32>,
}

/// Whether a scene must have its ground truth.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum GroundTruth {
    Required,
    Optional,
}

impl Dataset {
    /// Indexes every scene of `<root>/<split>` (directories named by a
    /// number), sorted by scene and image id, and validates the scene files.
    /// Every scene must have its ground truth (`scene_gt.json`): for
    /// scoring.
    pub fn open(root: &Path, split: &str) -> Result<Dataset, BopError> {
        Self::open_with(root, split, GroundTruth::Required)
    }

    /// As [`Dataset::open`], but a scene may lack `scene_gt.json` (and
    /// `scene_gt_info.json`, `mask_visib/`), as a recording of one's own
    /// has none: its frames have no `gt`, and
    /// [`Dataset::scenes_without_gt`] lists it. For estimating, never for
    /// scoring.
    pub fn open_recording(root: &Path, split: &str) -> Result<Dataset, BopError> {
        Self::open_with(root, split, GroundTruth::Optional)
    }

    fn open_with(root: &Path, split: &str, ground_truth: GroundTruth) -> Result<Dataset, BopError> {
        let split_dir = root.join(split);
        let entries = std::fs::read_dir(&split_dir).map_err(|source| {
            if source.kind() == std::io::ErrorKind::NotFound {
                BopError::Missing { path: split_dir.clone(), what: format!("the '{split}' split of a BOP dataset") }
            } else {
                BopError::Read { path: split_dir.clone(), source }
            }
        })?;
        let mut scene_ids = Vec::new();
        for entry in entries {
            let entry = entry.map_err(|source| BopError::Read { path: split_dir.clone(), source })?;
            let name = entry.file_name();
            let Some(name) = name.to_str() else { continue };
            if entry.path().is_dir()
                && !name.is_empty()
                && name.bytes().all(|b| b.is_ascii_digit())
                && let Ok(id) = name.parse::<u32>()
            {
                scene_ids.push(id);
            }
        }
        scene_ids.sort_unstable();
        scene_ids.dedup();
        if scene_ids.is_empty() {
            return Err(BopError::NoScenes {
                path: split_dir,
                hint: "a BOP split has one directory per scene, named by its id (000001, …)".into(),
            });
        }
        let mut frames = Vec::new();
        let mut without_gt = Vec::new();
        for &scene_id in &scene_ids {
            let dir = scene_dir(root, split, scene_id);
            if ground_truth == GroundTruth::Optional && !dir.join("scene_gt.json").exists() {
                without_gt.push(scene_id);
                frames.extend(read_scene_cameras(&dir, scene_id)?);
            } else {
                frames.extend(read_scene(&dir, scene_id)?);
            }
        }
        Ok(Dataset { root: root.to_owned(), split: split.to_owned(), scene_ids, frames, without_gt })
    }

    /// The scenes opened without ground truth ([`Dataset::open_recording`]).
    pub fn scenes_without_gt(&self) -> &[u32] {
        &self.without_gt
    }

    /// The `scene_gt.json` a scene has or would have.
    pub fn scene_gt_path(&self, scene_id: u32) -> PathBuf {
        scene_dir(&self.root, &self.split, scene_id).join("scene_gt.json")
    }

    pub fn root(&self) -> &Path {
        &self.root
    }

    pub fn split(&self) -> &str {
        &self.split
    }

    pub fn scene_ids(&self) -> &[u32] {
        &self.scene_ids
    }

    /// Every image, by scene then image id.
    pub fn frames(&self) -> &[FrameRef] {
        &self.frames
    }

    /// [`read_depth_mm`] of one of this dataset's frames.
    pub fn read_depth_mm(&self, frame: &FrameRef) -> Result<DepthImage, BopError> {
        read_depth_mm(frame)
    }

    /// [`read_mask`] of one of the frames' `mask_visib_paths`.
    pub fn read_mask(&self, path: &Path) -> Result<MaskImage, BopError> {
        read_mask(path)
    }
}

/// The frames of a scene from its `scene_camera.json` alone, without
/// ground truth (validated cameras).
fn read_scene_cameras(dir: &Path, scene_id: u32) -> Result<Vec<FrameRef>, BopError> {
    let camera_path = dir.join("scene_camera.json");
    if !camera_path.exists() && dir.join("depth").is_dir() {
        return Err(BopError::Missing {
            path: camera_path,
            what: "the scene has images but no scene_camera.json (an unfinished write?)".into(),
        });
    }
    let cameras: BTreeMap<u32, CameraParams> = read_json(&camera_path, "BOP scene_camera.json")?;
    let mut frames = Vec::with_capacity(cameras.len());
    for (im_id, camera) in cameras {
        if let Some(p) = camera.problem() {
            return Err(BopError::Invalid { path: camera_path, detail: format!("image {im_id}: {p}") });
        }
        frames.push(FrameRef {
            scene_id,
            im_id,
            depth_path: dir.join("depth").join(format!("{im_id:06}.png")),
            mask_visib_paths: Vec::new(),
            camera,
            gt: Vec::new(),
            gt_info: Vec::new(),
        });
    }
    Ok(frames)
}

/// Reads and cross-checks the JSON files of one scene.
fn read_scene(dir: &Path, scene_id: u32) -> Result<Vec<FrameRef>, BopError> {
    let cameras: BTreeMap<u32, CameraParams> =
        read_scene_cameras(dir, scene_id)?.into_iter().map(|f| (f.im_id, f.camera)).collect();
    let gt_path = dir.join("scene_gt.json");
    if !gt_path.exists() {
        return Err(BopError::Missing {
            path: gt_path,
            what: "the scene's ground truth (BOP scene_gt.json), which scoring needs; a recording without it \
                   can still be estimated (zerobp estimate --obj-id N, or a test_targets*.json)"
                .into(),
        });
    }
    let gts: BTreeMap<u32, Vec<GtPose>> = read_json(&gt_path, "BOP scene_gt.json")?;
    let info_path = dir.join("scene_gt_info.json");
    let infos: Option<BTreeMap<u32, Vec<GtInfo>>> =
        if info_path.exists() { Some(read_json(&info_path, "BOP scene_gt_info.json")?) } else { None };

    if let Some(im) = gts.keys().find(|im| !cameras.contains_key(im)) {
        return Err(BopError::Inconsistent {
            path: gt_path,
            detail: format!("image {im} is in scene_gt.json but not in scene_camera.json"),
        });
    }
    if let Some(im) = cameras.keys().find(|im| !gts.contains_key(im)) {
        return Err(BopError::Inconsistent {
            path: gt_path,
            detail: format!("image {im} is in scene_camera.json but not in scene_gt.json"),
        });
    }
    let mut frames = Vec::with_capacity(cameras.len());
    for (im_id, camera) in cameras {
        let gt = gts.get(&im_id).cloned().unwrap_or_default();
        if let Some(k) = gt.iter().position(|g| g.camera_from_model().is_none()) {
            return Err(BopError::Invalid {
                path: gt_path,
                detail: format!("image {im_id}, instance {k}: the pose is not finite or its rotation is not proper"),
            });
        }
        let gt_info = match &infos {
            None => Vec::new(),
            Some(infos) => {
                let info = infos.get(&im_id).cloned().unwrap_or_default();
                if info.len() != gt.len() {
                    return Err(BopError::Inconsistent {
                        path: info_path,
                        detail: format!(
                            "image {im_id} has {} entries here but {} instances in scene_gt.json",
                            info.len(),
                            gt.len()
                        ),
                    });
                }
                info
            }
        };
        let mask_visib_paths =
            (0..gt.len()).map(|k| dir.join("mask_visib").join(format!("{im_id:06}_{k:06}.png"))).collect();
        frames.push(FrameRef {
            scene_id,
            im_id,
            depth_path: dir.join("depth").join(format!("{im_id:06}.png")),
            mask_visib_paths,
            camera,
            gt,
            gt_info,
        });
    }
    Ok(frames)
}

/// A decoded depth image.
#[derive(Debug, Clone, PartialEq)]
pub struct DepthImage {
    pub width: u32,
    pub height: u32,
    /// width×height, row-major, millimetres; 0 = no measurement.
    pub depth_mm: Vec<f32>,
}

/// A decoded mask.
#[derive(Debug, Clone, PartialEq)]
pub struct MaskImage {
    pub width: u32,
    pub height: u32,
    /// width×height, row-major; non-zero = the instance is visible there.
    pub pixels: Vec<u8>,
}

impl MaskImage {
    /// The pixels, row-major.
    pub fn iter(&self) -> std::slice::Iter<'_, u8> {
        self.pixels.iter()
    }

    /// Pixels where the instance is visible (BOP's `px_count_visib`).
    pub fn visible_count(&self) -> u64 {
        self.pixels.iter().filter(|&&v| v != 0).count() as u64
    }
}

/// Decodes the frame's depth PNG (16-bit gray) and scales it to mm.
pub fn read_depth_mm(frame: &FrameRef) -> Result<DepthImage, BopError> {
    let path = &frame.depth_path;
    let img = read_png(path, &format!("depth image of scene {} image {}", frame.scene_id, frame.im_id))?;
    let DynamicImage::ImageLuma16(buf) = img else {
        return Err(BopError::PixelFormat {
            path: path.clone(),
            what: "depth PNG",
            expected: "16-bit grayscale",
            found: describe(&img),
        });
    };
    let scale = frame.camera.depth_scale;
    let (width, height) = buf.dimensions();
    let depth_mm = buf.into_raw().into_iter().map(|v| (f64::from(v) * scale) as f32).collect();
    Ok(DepthImage { width, height, depth_mm })
}

/// Decodes a mask PNG (8-bit gray).
pub fn read_mask(path: &Path) -> Result<MaskImage, BopError> {
    let img = read_png(path, "visible-mask image")?;
    let DynamicImage::ImageLuma8(buf) = img else {
        return Err(BopError::PixelFormat {
            path: path.to_owned(),
            what: "mask PNG",
            expected: "8-bit grayscale",
            found: describe(&img),
        });
    };
    let (width, height) = buf.dimensions();
    Ok(MaskImage { width, height, pixels: buf.into_raw() })
}

/// The depth image and every visible mask of a frame, checked to be of
/// one size.
#[derive(Debug, Clone, PartialEq)]
pub struct FrameImages {
    pub depth: DepthImage,
    /// One per ground-truth instance.
    pub masks_visib: Vec<MaskImage>,
}

/// Reads a frame's depth and masks and checks that their sizes agree.
pub fn read_frame_images(frame: &FrameRef) -> Result<FrameImages, BopError> {
    let depth = read_depth_mm(frame)?;
    let mut masks_visib = Vec::with_capacity(frame.mask_visib_paths.len());
    for path in &frame.mask_visib_paths {
        let m = read_mask(path)?;
        if (m.width, m.height) != (depth.width, depth.height) {
            return Err(BopError::SizeMismatch {
                path: path.clone(),
                found_width: m.width,
                found_height: m.height,
                reference: format!("the depth image {}", frame.depth_path.display()),
                width: depth.width,
                height: depth.height,
            });
        }
        masks_visib.push(m);
    }
    Ok(FrameImages { depth, masks_visib })
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::{Translation3, UnitQuaternion};
    use zerobp_cad::load::{Units, load_mesh};
    use zerobp_core::geometry::symmetry::rotation_about;

    fn camera() -> CameraParams {
        CameraParams {
            cam_k: [500.0, 0.0, 3.5, 0.0, 500.0, 2.5, 0.0, 0.0, 1.0],
            depth_scale: 0.1,
            cam_r_w2c: None,
            cam_t_w2c: None,
        }
    }

    fn pose(x: f64) -> Rigid3 {
        Rigid3::from_parts(Translation3::new(x, -0.01, 0.6), UnitQuaternion::from_euler_angles(0.1, 0.2, 0.3))
    }

    fn info(visib: f64) -> GtInfo {
        GtInfo {
            bbox_obj: [1, 1, 3, 2],
            bbox_visib: [1, 1, 2, 2],
            px_count_all: 6,
            px_count_valid: 5,
            px_count_visib: 4,
            visib_fract: visib,
        }
    }

    /// A 7×5 frame with two instances.
    fn frame(im_id: u32) -> FrameData {
        let (w, h) = (7u32, 5u32);
        let n = (w * h) as usize;
        let mut mask0 = vec![0u8; n];
        mask0[8] = 255;
        FrameData {
            im_id,
            width: w,
            height: h,
            depth: (0..n as u16).map(|i| i * 1000 + im_id as u16).collect(),
            gray: Some((0..n as u8).collect()),
            camera: camera().with_camera_from_world(&pose(0.2)),
            gt: vec![GtPose::from_camera_from_model(1, &pose(0.0)), GtPose::from_camera_from_model(2, &pose(0.05))],
            gt_info: vec![info(0.9), info(0.25)],
            masks_visib: vec![mask0, vec![255u8; n]],
        }
    }

    #[test]
    fn scene_round_trip() {
        let dir = tempfile::tempdir().expect("tempdir");
        let mut w = SceneWriter::create(dir.path(), "test", 3).expect("create");
        w.write_frame(&frame(0)).expect("frame 0");
        w.write_frame(&frame(12)).expect("frame 12");
        w.finish().expect("finish");
        let mut w = SceneWriter::create(dir.path(), "test", 1).expect("create");
        w.write_frame(&FrameData { gt: vec![], gt_info: vec![], masks_visib: vec![], gray: None, ..frame(5) })
            .expect("empty frame");
        w.finish().expect("finish");

        let ds = Dataset::open(dir.path(), "test").expect("open");
        assert_eq!(ds.scene_ids(), &[1, 3]);
        let ids: Vec<(u32, u32)> = ds.frames().iter().map(|f| (f.scene_id, f.im_id)).collect();
        assert_eq!(ids, vec![(1, 5), (3, 0), (3, 12)]);
        let f = &ds.frames()[2];
        assert_eq!(f.gt.len(), 2);
        assert_eq!(f.gt_info, vec![info(0.9), info(0.25)]);
        assert_eq!(f.camera.cam_k, camera().cam_k);
        let back = f.gt[1].camera_from_model().expect("proper");
        assert!((back.translation.vector - pose(0.05).translation.vector).norm() < 1e-12);
        assert!(back.rotation.angle_to(&pose(0.05).rotation) < 1e-9);
        let cfw = f.camera.camera_from_world().expect("w2c");
        assert!((cfw.translation.vector - pose(0.2).translation.vector).norm() < 1e-12);
        assert!(f.depth_path.ends_with("test/000003/depth/000012.png"));
        assert!(f.mask_visib_paths[1].ends_with("test/000003/mask_visib/000012_000001.png"));

        assert_eq!(ds.read_depth_mm(f).expect("depth").depth_mm[0], 1.2);
        let mask = ds.read_mask(&f.mask_visib_paths[0]).expect("mask");
        assert_eq!((mask.visible_count(), mask.iter().filter(|&&v| v == 255).count()), (1, 1));
        let images = read_frame_images(f).expect("images");
        assert_eq!((images.depth.width, images.depth.height), (7, 5));
        assert_eq!(images.depth.depth_mm[0], 1.2);
        assert!((images.depth.depth_mm[34] - (34_000.0 + 12.0) * 0.1).abs() < 1e-3);
        assert_eq!(images.masks_visib[0].pixels.iter().filter(|&&v| v != 0).count(), 1);
        assert_eq!(images.masks_visib[0].pixels[8], 255);
        assert!(images.masks_visib[1].pixels.iter().all(|&v| v == 255));
        let gray = read_png(&dir.path().join("test/000003/gray/000012.png"), "gray").expect("gray");
        assert_eq!(gray.as_luma8().map(|b| b.as_raw()[9]), Some(9));
        assert!(ds.frames()[0].gt.is_empty() && ds.frames()[0].mask_visib_paths.is_empty());

        // The files use BOP's names and string keys.
        let text = std::fs::read_to_string(dir.path().join("test/000003/scene_gt.json")).expect("read");
        assert!(text.contains("\"12\": [{\"obj_id\":1,\"cam_R_m2c\":["), "{text}");
        let text = std::fs::read_to_string(dir.path().join("test/000001/scene_camera.json")).expect("read");
        assert!(text.contains("\"cam_K\"") && text.contains("\"cam_R_w2c\"") && text.contains("\"depth_scale\":0.1"));
    }

    #[test]
    fn a_recording_opens_without_ground_truth_and_scoring_refuses_it() {
        let dir = tempfile::tempdir().expect("tempdir");
        let mut w = SceneWriter::create(dir.path(), "test", 2).expect("create");
        w.write_frame(&frame(0)).expect("frame 0");
        w.finish().expect("finish");
        let scene = dir.path().join("test/000002");
        for f in ["scene_gt.json", "scene_gt_info.json"] {
            std::fs::remove_file(scene.join(f)).expect("remove the ground truth");
        }
        std::fs::remove_dir_all(scene.join("mask_visib")).expect("remove the masks");
        let e = Dataset::open(dir.path(), "test").expect_err("scoring needs scene_gt.json").to_string();
        assert!(e.contains("000002/scene_gt.json"), "{e}");
        let ds = Dataset::open_recording(dir.path(), "test").expect("a recording opens");
        assert_eq!(ds.scenes_without_gt(), &[2]);
        assert!(ds.scene_gt_path(2).ends_with("test/000002/scene_gt.json"));
        let f = &ds.frames()[0];
        assert_eq!((f.scene_id, f.im_id, f.gt.len(), f.mask_visib_paths.len()), (2, 0, 0, 0));
        assert_eq!(ds.read_depth_mm(f).expect("depth").depth_mm[0], 0.0);
        // A dataset with its ground truth opens the same either way.
        let mut w = SceneWriter::create(dir.path(), "test", 3).expect("create");
        w.write_frame(&frame(1)).expect("frame 1");
        w.finish().expect("finish");
        let ds = Dataset::open_recording(dir.path(), "test").expect("open");
        assert_eq!(ds.scenes_without_gt(), &[2]);
        assert_eq!(ds.frames()[1].gt.len(), 2);
    }

    #[test]
    fn test_targets_are_found_and_read() {
        let dir = tempfile::tempdir().expect("tempdir");
        assert_eq!(find_test_targets(dir.path()).expect("read dir"), None);
        let bop19 = dir.path().join("test_targets_bop19.json");
        std::fs::write(&bop19, r#"[{"im_id": 3, "inst_count": 2, "obj_id": 7, "scene_id": 1}]"#).expect("write");
        assert_eq!(find_test_targets(dir.path()).expect("find"), Some(bop19.clone()));
        let t = read_test_targets(&bop19).expect("read");
        assert_eq!(t, vec![TestTarget { scene_id: 1, im_id: 3, obj_id: 7, inst_count: Some(2) }]);
        let bop24 = dir.path().join("test_targets_bop24.json");
        std::fs::write(&bop24, r#"[{"im_id": 3, "obj_id": 8, "scene_id": 1}]"#).expect("write");
        assert_eq!(find_test_targets(dir.path()).expect("find"), Some(bop24.clone()));
        assert_eq!(read_test_targets(&bop24).expect("read")[0].inst_count, None);
        std::fs::write(&bop24, "[]").expect("write");
        let e = read_test_targets(&bop24).expect_err("empty").to_string();
        assert!(e.contains("test_targets_bop24.json") && e.contains("no targets"), "{e}");
        std::fs::write(&bop24, r#"[{"im_id": 3, "scene_id": 1}]"#).expect("write");
        let e = read_test_targets(&bop24).expect_err("no obj_id").to_string();
        assert!(e.contains("test_targets_bop24.json") && e.contains("obj_id"), "{e}");
    }

    #[test]
    fn writer_rejects_bad_frames() {
        let dir = tempfile::tempdir().expect("tempdir");
        let mut w = SceneWriter::create(dir.path(), "test", 1).expect("create");
        let check = |w: &mut SceneWriter, f: FrameData, needle: &str| {
            let e = w.write_frame(&f).expect_err(needle).to_string();
            assert!(e.contains(needle) && e.contains("scene 1"), "'{e}' lacks '{needle}'");
        };
        let mut f = frame(0);
        f.depth.pop();
        check(&mut w, f, "depth has 34 values, but 7×5 needs 35");
        let mut f = frame(0);
        f.masks_visib.pop();
        check(&mut w, f, "1 masks for 2 gt poses");
        let mut f = frame(0);
        f.gt_info.pop();
        check(&mut w, f, "1 gt_info entries for 2 gt poses");
        let mut f = frame(0);
        f.masks_visib[0][3] = 1;
        check(&mut w, f, "mask 0 has value 1");
        let mut f = frame(0);
        f.masks_visib[1].push(0);
        check(&mut w, f, "mask 1 has 36 values");
        let mut f = frame(0);
        f.gray = Some(vec![0; 3]);
        check(&mut w, f, "gray has 3 values");
        let mut f = frame(0);
        f.camera.depth_scale = 0.0;
        check(&mut w, f, "depth_scale must be positive");
        let mut f = frame(0);
        f.gt[0].cam_r_m2c = [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, -1.0];
        check(&mut w, f, "rotation is not proper");
        let mut f = frame(0);
        f.gt_info[1].visib_fract = 1.5;
        check(&mut w, f, "visib_fract must be in [0, 1]");
        check(&mut w, FrameData { width: 0, ..frame(0) }, "image size must be positive");
        // Nothing was written for the rejected frames.
        assert_eq!(std::fs::read_dir(dir.path().join("test/000001/depth")).expect("dir").count(), 0);
        w.write_frame(&frame(0)).expect("valid");
        check(&mut w, frame(0), "already written");
        w.finish().expect("finish");
        // A second writer for the same scene must not mix with the first.
        assert!(matches!(SceneWriter::create(dir.path(), "test", 1), Err(BopError::SceneExists { .. })));
        let w = SceneWriter::replace(dir.path(), "test", 1).expect("replace");
        assert_eq!(std::fs::read_dir(w.scene_dir().join("depth")).expect("dir").count(), 0);
    }

    fn write_scene(root: &Path) -> PathBuf {
        let mut w = SceneWriter::create(root, "test", 2).expect("create");
        w.write_frame(&frame(0)).expect("frame");
        w.write_frame(&frame(1)).expect("frame");
        w.finish().expect("finish");
        scene_dir(root, "test", 2)
    }

    fn open_err(root: &Path) -> String {
        Dataset::open(root, "test").expect_err("must fail").to_string()
    }

    #[test]
    fn reader_names_what_is_wrong() {
        let dir = tempfile::tempdir().expect("tempdir");
        let root = dir.path();
        let e = open_err(root);
        assert!(e.contains("test") && e.contains("missing"), "{e}");
        std::fs::create_dir_all(root.join("test/notes")).expect("mkdir");
        assert!(open_err(root).contains("holds no scenes"));

        let scene = write_scene(root);
        // scene_gt has an image that scene_camera lacks.
        let cam = scene.join("scene_camera.json");
        let text = std::fs::read_to_string(&cam).expect("read");
        let one: BTreeMap<u32, CameraParams> = serde_json::from_str(&text).expect("parse");
        let only_first: BTreeMap<u32, CameraParams> = one.into_iter().take(1).collect();
        std::fs::write(&cam, serde_json::to_string(&only_first).expect("json")).expect("write");
        let e = open_err(root);
        assert!(
            e.contains("image 1 is in scene_gt.json but not in scene_camera.json") && e.contains("scene_gt.json"),
            "{e}"
        );
        // A torn JSON file: serde's line and column.
        std::fs::write(&cam, &text[..text.len() / 2]).expect("write");
        let e = open_err(root);
        assert!(e.contains("scene_camera.json") && e.contains("line"), "{e}");
        // A missing camera file after images were written.
        std::fs::remove_file(&cam).expect("rm");
        assert!(open_err(root).contains("unfinished write"));
        std::fs::write(&cam, &text).expect("restore");
        Dataset::open(root, "test").expect("restored");

        // gt_info with a different instance count.
        let info_path = scene.join("scene_gt_info.json");
        let info_text = std::fs::read_to_string(&info_path).expect("read");
        let mut infos: BTreeMap<u32, Vec<GtInfo>> = serde_json::from_str(&info_text).expect("parse");
        infos.entry(1).or_default().pop();
        std::fs::write(&info_path, serde_json::to_string(&infos).expect("json")).expect("write");
        assert!(open_err(root).contains("image 1 has 1 entries here but 2 instances"));
        // Without scene_gt_info.json the frames have no visibility.
        std::fs::remove_file(&info_path).expect("rm");
        let ds = Dataset::open(root, "test").expect("open");
        assert!(ds.frames().iter().all(|f| f.gt_info.is_empty() && f.gt.len() == 2));

        // A reflection in scene_gt.
        let gt_path = scene.join("scene_gt.json");
        let gt_text = std::fs::read_to_string(&gt_path).expect("read");
        let mut gts: BTreeMap<u32, Vec<GtPose>> = serde_json::from_str(&gt_text).expect("parse");
        if let Some(g) = gts.get_mut(&0) {
            g[0].cam_r_m2c[8] *= -1.0;
        }
        std::fs::write(&gt_path, serde_json::to_string(&gts).expect("json")).expect("write");
        assert!(open_err(root).contains("image 0, instance 0"));
        std::fs::write(&gt_path, &gt_text).expect("restore");
    }

    #[test]
    fn images_are_checked_when_decoded() {
        let dir = tempfile::tempdir().expect("tempdir");
        let scene = write_scene(dir.path());
        let ds = Dataset::open(dir.path(), "test").expect("open");
        let f = &ds.frames()[0];
        // An 8-bit depth image.
        let bytes = encode_png_gray8(&f.depth_path, 7, 5, &[0u8; 35]).expect("encode");
        std::fs::write(&f.depth_path, bytes).expect("write");
        let e = read_depth_mm(f).expect_err("8-bit").to_string();
        assert!(e.contains("000000.png") && e.contains("8-bit gray") && e.contains("16-bit grayscale"), "{e}");
        // A truncated one.
        let good = encode_png_gray16(&f.depth_path, 7, 5, &[7u16; 35]).expect("encode");
        std::fs::write(&f.depth_path, &good[..good.len() / 2]).expect("write");
        let e = read_depth_mm(f).expect_err("torn").to_string();
        assert!(e.contains("not a readable PNG"), "{e}");
        std::fs::write(&f.depth_path, &good).expect("write");
        assert_eq!(read_depth_mm(f).expect("ok").depth_mm[3], 0.7);
        // A mask of another size.
        let small = encode_png_gray8(&f.mask_visib_paths[1], 3, 3, &[0u8; 9]).expect("encode");
        std::fs::write(&f.mask_visib_paths[1], small).expect("write");
        let e = read_frame_images(f).expect_err("size").to_string();
        assert!(e.contains("000000_000001.png is 3×3 pixels, but the depth image") && e.contains("7×5"), "{e}");
        // A missing mask.
        std::fs::remove_file(&f.mask_visib_paths[0]).expect("rm");
        let e = read_frame_images(f).expect_err("missing").to_string();
        assert!(e.contains("000000_000000.png is missing"), "{e}");
        // A 16-bit mask.
        std::fs::write(&f.mask_visib_paths[0], &good).expect("write");
        assert!(read_mask(&f.mask_visib_paths[0]).expect_err("16-bit").to_string().contains("8-bit grayscale"));
        drop(scene);
    }

    fn cylinder_like() -> TriMesh {
        // A 40×40×20 mm box with its centre off the origin.
        TriMesh::cuboid(Point3::new(-0.01, -0.02, 0.0), Point3::new(0.03, 0.02, 0.02))
    }

    #[test]
    fn models_round_trip() {
        let dir = tempfile::tempdir().expect("tempdir");
        let mesh = cylinder_like();
        let axis_point = Point3::new(0.01, 0.0, 0.01);
        let symmetries = Symmetries {
            continuous: vec![ContinuousSymmetry { axis: Vector3::new(0.0, 0.0, 2.0), point: axis_point }],
            discrete: vec![rotation_about(&Vector3::x(), &axis_point, std::f64::consts::PI)],
        };
        let info = ModelInfo::from_mesh(&mesh, &symmetries);
        assert!((info.diameter - (40f64.powi(2) * 2.0 + 400.0).sqrt()).abs() < 1e-9);
        assert_eq!([info.min_x, info.min_y, info.min_z], [-10.0, -20.0, 0.0]);
        assert!((info.size_x - 40.0).abs() < 1e-9 && (info.size_z - 20.0).abs() < 1e-9);
        assert_eq!(info.symmetries_continuous[0].axis, [0.0, 0.0, 1.0]);
        assert!((info.symmetries_continuous[0].offset[0] - 10.0).abs() < 1e-12);
        // The flip about x through (10, 0, 10) mm: y → −y, z → 20 − z.
        let m = info.symmetries_discrete[0];
        assert!((m[5] + 1.0).abs() < 1e-12 && (m[10] + 1.0).abs() < 1e-12 && (m[11] - 20.0).abs() < 1e-9, "{m:?}");
        assert!(info.is_symmetric());
        let plain = ModelInfo::from_mesh(&mesh, &Symmetries::default());
        assert!(!plain.is_symmetric());

        write_models(dir.path(), &[(1, &mesh, info.clone()), (7, &mesh, plain.clone())]).expect("write");
        let read = models_info(dir.path()).expect("read");
        assert_eq!(read.get(&1), Some(&info));
        assert_eq!(read.get(&7), Some(&plain));
        let text = std::fs::read_to_string(dir.path().join("models/models_info.json")).expect("read");
        assert!(!text.contains("symmetries_discrete\":[]") && text.contains("\"7\": {\"diameter\""), "{text}");
        let back = read[&1].symmetries();
        assert!((back.continuous[0].point - axis_point).norm() < 1e-12);
        let d = back.discrete[0] * symmetries.discrete[0].inverse();
        assert!(d.translation.vector.norm() < 1e-12 && d.rotation.angle() < 1e-9);

        // The PLY is BOP's: zerobp's own loader reads it back in mm.
        let loaded = load_mesh(&model_path(dir.path(), 7), Units::Millimetres).expect("load ply");
        assert_eq!(loaded.mesh.triangles(), mesh.triangles());
        for (a, b) in loaded.mesh.vertices().iter().zip(mesh.vertices()) {
            assert!((a - b).norm() < 1e-9);
        }
        let head = std::fs::read(model_path(dir.path(), 7)).expect("read");
        assert!(head.starts_with(b"ply\nformat binary_little_endian 1.0\n"));

        assert!(write_models(dir.path(), &[(1, &mesh, plain.clone()), (1, &mesh, plain.clone())]).is_err());
        let bad = ModelInfo { diameter: -1.0, ..plain };
        assert!(write_models(dir.path(), &[(2, &mesh, bad)]).expect_err("bad").to_string().contains("object 2"));
    }

    #[test]
    fn models_info_is_validated() {
        let dir = tempfile::tempdir().expect("tempdir");
        let path = dir.path().join("models_info.json");
        let good = r#"{"1": {"diameter": 10, "min_x": 0, "min_y": 0, "min_z": 0, "size_x": 1, "size_y": 1, "size_z": 1,
            "symmetries_continuous": [{"axis": [0, 0, 1], "offset": [0, 0, 0]}]}}"#;
        std::fs::write(&path, good).expect("write");
        let infos = read_models_info(&path).expect("valid");
        assert!(infos[&1].is_symmetric() && infos[&1].symmetries().discrete.is_empty());
        let reflection = good.replace(
            "\"symmetries_continuous\": [{\"axis\": [0, 0, 1], \"offset\": [0, 0, 0]}]",
            "\"symmetries_discrete\": [[1, 0, 0, 0, 0, 1, 0, 0, 0, 0, -1, 0, 0, 0, 0, 1]]",
        );
        std::fs::write(&path, reflection).expect("write");
        let e = read_models_info(&path).expect_err("reflection").to_string();
        assert!(e.contains("object 1: symmetries_discrete[0]"), "{e}");
        std::fs::write(&path, good.replace("\"size_z\": 1,", "")).expect("write");
        let e = read_models_info(&path).expect_err("field").to_string();
        assert!(e.contains("size_z") && e.contains("line"), "{e}");
        assert!(read_models_info(&dir.path().join("none.json")).expect_err("missing").to_string().contains("missing"));
    }

    #[test]
    fn from_prepared_uses_the_body() {
        let mesh = cylinder_like();
        let params = zerobp_cad::store::PrepareParams { surface_samples: 500, ..Default::default() };
        let body = zerobp_cad::store::prepare_body(&mesh, &params).expect("prepare");
        let info = ModelInfo::from_prepared(&body);
        assert!((info.diameter - body.diameter_m * 1000.0).abs() < 1e-9);
        assert!((info.min_y - body.aabb.min.y * 1000.0).abs() < 1e-9);
        assert_eq!(info.symmetries_discrete.len(), body.symmetries.discrete.len());
        assert_eq!(info.symmetries_continuous.len(), body.symmetries.continuous.len());
        // A box has discrete symmetries: they survive the round trip.
        assert!(!body.symmetries.discrete.is_empty());
        assert_eq!(info.symmetries().discrete.len(), body.symmetries.discrete.len());
    }
}
