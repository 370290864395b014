//! The ROBI dataset (Yang et al., IROS 2021: reflective metal parts in
//! bins) read into the same [`FrameRef`] view as a BOP split, so
//! `zerobp eval --robi` scores it with the same code.
//!
//! The design decision is where ROBI's frames go: ROBI stores the ground
//! truth once per scene in the world frame (`GT_world2obj.json`, 4×4
//! `world_from_object`, mm) and the camera pose per view (`DEPTH_view_N.json`,
//! `"cam_pose"`, 4×4 `world_from_camera`, mm). The loader composes
//! `camera_from_model = inverse(world_from_camera) × world_from_object` once,
//! here, and hands out BOP-shaped frames (`cam_t_m2c` in mm, `cam_R_w2c` /
//! `cam_t_w2c` kept); nothing downstream knows the world frame exists.
//!
//! Layout: `<root>/<Object>/Scene_<n>/GT_world2obj.json` and
//! `<root>/<Object>/Scene_<n>/<Sensor>/{list.txt, Depth/DEPTH_view_<k>.png,
//! Depth/DEPTH_view_<k>.json}`; depth PNG × `depth_unit` (0.03125) = mm. The
//! intrinsics are not in the scene folders but in the ROBI toolkit's
//! `cam/<Sensor>_DEPTH.yml` (flat `key: value` lines, parsed by hand).
//!
//! Ids, since ROBI has none:
//!
//! | obj_id | ROBI object |
//! |---|---|
//! | 1 | Zigzag |
//! | 2 | Chrome_screw |
//! | 3 | Gear |
//! | 4 | Eye_bolt |
//! | 5 | Tube_fitting |
//! | 6 | DIN_connector |
//! | 7 | DSub_connector |
//!
//! `scene_id = 100 × obj_id + n` for `Scene_<n>` (Gear's Scene_3 is 303),
//! and `im_id = k` for `DEPTH_view_<k>`; a result CSV for ROBI uses these.
//! Every instance of a ROBI scene is the scene's object. ROBI gives no
//! per-view visibility, so its frames have no `gt_info` and the evaluator
//! reports the recall over all instances only.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use zerobp_core::geometry::camera::Intrinsics;
use zerobp_core::geometry::transform::Rigid3;

use crate::dataset::{CameraParams, FrameRef, GtPose, rigid_from_row_major_mm};
use crate::error::BopError;
use crate::io::{read_bytes, read_json};

/// The seven ROBI parts and their obj_ids (the order of the ROBI paper).
pub const ROBI_OBJECTS: [(u32, &str); 7] = [
    (1, "Zigzag"),
    (2, "Chrome_screw"),
    (3, "Gear"),
    (4, "Eye_bolt"),
    (5, "Tube_fitting"),
    (6, "DIN_connector"),
    (7, "DSub_connector"),
];

/// obj_id of a ROBI object folder name.
pub fn robi_obj_id(name: &str) -> Option<u32> {
    ROBI_OBJECTS.iter().find(|(_, n)| *n == name).map(|(id, _)| *id)
}

/// ROBI object name of an obj_id.
pub fn robi_name(obj_id: u32) -> Option<&'static str> {
    ROBI_OBJECTS.iter().find(|(id, _)| *id == obj_id).map(|(_, n)| *n)
}

/// The scene_id of `Scene_<scene_number>` of object `obj_id`.
pub fn robi_scene_id(obj_id: u32, scene_number: u32) -> u32 {
    obj_id * 100 + scene_number
}

/// The depth sensor whose views are read.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum RobiSensor {
    /// Ensenso N35 (1280×1024).
    #[default]
    Ensenso,
    /// RealSense D435 (1280×720).
    RealSense,
}

impl RobiSensor {
    /// The folder name in a scene and the prefix of the camera files.
    pub fn dir_name(self) -> &'static str {
        match self {
            RobiSensor::Ensenso => "Ensenso",
            RobiSensor::RealSense => "RealSense",
        }
    }
}

impl std::str::FromStr for RobiSensor {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        match s.to_ascii_lowercase().as_str() {
            "ensenso" => Ok(RobiSensor::Ensenso),
            "realsense" => Ok(RobiSensor::RealSense),
            other => Err(format!("unknown ROBI sensor '{other}': use ensenso or realsense")),
        }
    }
}

/// The depth camera of a ROBI sensor, from `cam/<Sensor>_DEPTH.yml`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RobiCamera {
    pub intrinsics: Intrinsics,
    /// Depth PNG value × `depth_unit` = mm.
    pub depth_unit: f64,
}

impl RobiCamera {
    /// BOP's row-major `cam_K`.
    pub fn cam_k(&self) -> [f64; 9] {
        self.intrinsics.cam_k()
    }
}

/// Reads a ROBI depth camera file.
pub fn read_cam_yml(path: &Path) -> Result<RobiCamera, BopError> {
    let bytes = read_bytes(path, "ROBI camera file (cam/<Sensor>_DEPTH.yml of the ROBI toolkit)")?;
    parse_cam_yml(path, &String::from_utf8_lossy(&bytes))
}

/// Parses the text of a ROBI depth camera file: `key: value` lines, `#`
/// comments, values numbers or `[a, b, …]` lists (ignored); `path` is only
/// used in messages.
pub fn parse_cam_yml(path: &Path, text: &str) -> Result<RobiCamera, BopError> {
    let mut values: BTreeMap<&str, (usize, f64)> = BTreeMap::new();
    for (i, raw) in text.lines().enumerate() {
        let line = raw.split('#').next().unwrap_or("").trim();
        // OpenCV FileStorage headers (`%YAML:1.0`, `---`) carry nothing.
        if line.is_empty() || line.starts_with('%') || line == "---" {
            continue;
        }
        let syntax = |detail: String| BopError::Syntax { path: path.to_owned(), line: i + 1, detail };
        let (key, value) = line.split_once(':').ok_or_else(|| syntax(format!("'{line}' is not 'key: value'")))?;
        let (key, value) = (key.trim(), value.trim());
        if value.starts_with('[') {
            continue;
        }
        let v: f64 = value.parse().map_err(|_| syntax(format!("{key}: '{value}' is not a number")))?;
        if values.insert(key, (i + 1, v)).is_some() {
            return Err(syntax(format!("{key} is given twice")));
        }
    }
    let get = |key: &str| -> Result<(usize, f64), BopError> {
        values.get(key).copied().ok_or_else(|| BopError::Invalid {
            path: path.to_owned(),
            detail: format!("no '{key}' (a ROBI depth camera file has depth_unit, width, height, fx, fy, cx, cy)"),
        })
    };
    let positive = |key: &str| -> Result<f64, BopError> {
        let (line, v) = get(key)?;
        if v.is_finite() && v > 0.0 {
            Ok(v)
        } else {
            Err(BopError::Syntax { path: path.to_owned(), line, detail: format!("{key} must be positive, got {v}") })
        }
    };
    let size = |key: &str| -> Result<u32, BopError> {
        let (line, v) = get(key)?;
        if v.fract() == 0.0 && v >= 1.0 && v <= f64::from(u32::MAX) {
            Ok(v as u32)
        } else {
            Err(BopError::Syntax {
                path: path.to_owned(),
                line,
                detail: format!("{key} must be a pixel count, got {v}"),
            })
        }
    };
    let finite = |key: &str| -> Result<f64, BopError> {
        let (line, v) = get(key)?;
        if v.is_finite() {
            Ok(v)
        } else {
            Err(BopError::Syntax { path: path.to_owned(), line, detail: format!("{key} is {v}") })
        }
    };
    Ok(RobiCamera {
        intrinsics: Intrinsics {
            width: size("width")?,
            height: size("height")?,
            fx: positive("fx")?,
            fy: positive("fy")?,
            cx: finite("cx")?,
            cy: finite("cy")?,
        },
        depth_unit: positive("depth_unit")?,
    })
}

/// The views of one sensor over every ROBI scene found under a root.
#[derive(Debug, Clone)]
pub struct RobiDataset {
    root: PathBuf,
    sensor: RobiSensor,
    camera: RobiCamera,
    frames: Vec<FrameRef>,
}

impl RobiDataset {
    /// Indexes every `<Object>/Scene_<n>` under `root` for `sensor`;
    /// `cam_yml` is the sensor's depth camera file (default
    /// `<root>/cam/<Sensor>_DEPTH.yml`).
    pub fn open(root: &Path, sensor: RobiSensor, cam_yml: Option<&Path>) -> Result<RobiDataset, BopError> {
        let cam_path = cam_yml
            .map(Path::to_owned)
            .unwrap_or_else(|| root.join("cam").join(format!("{}_DEPTH.yml", sensor.dir_name())));
        let camera = read_cam_yml(&cam_path)?;
        let mut frames = Vec::new();
        let mut objects = 0;
        for (obj_id, name) in ROBI_OBJECTS {
            let dir = root.join(name);
            if !dir.is_dir() {
                continue;
            }
            objects += 1;
            for (n, scene) in numbered_entries(&dir, "Scene_", "")? {
                if !(1..100).contains(&n) {
                    return Err(BopError::Invalid {
                        path: scene,
                        detail: "ROBI scene numbers must be 1 to 99 (scene_id = 100 × obj_id + n)".into(),
                    });
                }
                frames.extend(read_scene(&scene, obj_id, robi_scene_id(obj_id, n), sensor, &camera)?);
            }
        }
        if objects == 0 {
            let names: Vec<&str> = ROBI_OBJECTS.iter().map(|(_, n)| *n).collect();
            return Err(BopError::NoScenes {
                path: root.to_owned(),
                hint: format!("a ROBI root has one folder per object ({})", names.join(", ")),
            });
        }
        Ok(RobiDataset { root: root.to_owned(), sensor, camera, frames })
    }

    pub fn root(&self) -> &Path {
        &self.root
    }

    pub fn sensor(&self) -> RobiSensor {
        self.sensor
    }

    pub fn camera(&self) -> &RobiCamera {
        &self.camera
    }

    /// Every view, by scene_id then im_id.
    pub fn frames(&self) -> &[FrameRef] {
        &self.frames
    }
}

/// Entries `<prefix><n><suffix>` of `dir`, sorted by n.
fn numbered_entries(dir: &Path, prefix: &str, suffix: &str) -> Result<Vec<(u32, PathBuf)>, BopError> {
    let entries = std::fs::read_dir(dir).map_err(|source| BopError::Read { path: dir.to_owned(), source })?;
    let mut out = Vec::new();
    for entry in entries {
        let entry = entry.map_err(|source| BopError::Read { path: dir.to_owned(), source })?;
        let name = entry.file_name();
        let number = name
            .to_str()
            .and_then(|n| n.strip_prefix(prefix))
            .and_then(|n| n.strip_suffix(suffix))
            .and_then(|n| n.parse::<u32>().ok());
        if let Some(n) = number {
            out.push((n, entry.path()));
        }
    }
    out.sort();
    Ok(out)
}

/// The number of a view name: `view_12`, also `DEPTH_view_12` or
/// `DEPTH_view_12.png` as some list files have it.
fn view_number(name: &str) -> Option<u32> {
    let name = name.strip_suffix(".png").unwrap_or(name);
    let name = name.strip_prefix("DEPTH_").unwrap_or(name);
    name.strip_prefix("view_")?.parse().ok()
}

/// All numbers of a JSON value that is a 4×4 matrix, nested or flat.
fn matrix16(v: &serde_json::Value) -> Option<[f64; 16]> {
    let mut flat = Vec::with_capacity(16);
    fn walk(v: &serde_json::Value, out: &mut Vec<f64>) -> bool {
        match v {
            serde_json::Value::Number(n) => n.as_f64().map(|x| out.push(x)).is_some(),
            serde_json::Value::Array(a) => a.iter().all(|x| walk(x, out)),
            _ => false,
        }
    }
    if !walk(v, &mut flat) || flat.len() != 16 {
        return None;
    }
    let mut m = [0.0; 16];
    m.copy_from_slice(&flat);
    Some(m)
}

fn pose_from_json(path: &Path, key: &str, v: &serde_json::Value) -> Result<Rigid3, BopError> {
    let m = matrix16(v).ok_or_else(|| BopError::Invalid {
        path: path.to_owned(),
        detail: format!("'{key}' is not a 4×4 matrix (16 numbers, row-major)"),
    })?;
    rigid_from_row_major_mm(&m, 1e-2).ok_or_else(|| BopError::Invalid {
        path: path.to_owned(),
        detail: format!("'{key}' is not a rigid transform (bottom row 0 0 0 1, rotation orthonormal, det +1)"),
    })
}

/// `Object_12` sorts after `Object_2`.
fn natural_key(s: &str) -> (String, u64) {
    let digits = s.len() - s.bytes().rev().take_while(u8::is_ascii_digit).count();
    (s[..digits].to_owned(), s[digits..].parse().unwrap_or(0))
}

fn read_scene(
    scene: &Path,
    obj_id: u32,
    scene_id: u32,
    sensor: RobiSensor,
    camera: &RobiCamera,
) -> Result<Vec<FrameRef>, BopError> {
    let gt_path = scene.join("GT_world2obj.json");
    let gt_json: serde_json::Map<String, serde_json::Value> = read_json(&gt_path, "ROBI GT_world2obj.json")?;
    let mut keys: Vec<&String> = gt_json.keys().collect();
    keys.sort_by_key(|k| natural_key(k));
    let world_from_objects: Vec<Rigid3> =
        keys.iter().map(|k| pose_from_json(&gt_path, k, &gt_json[k.as_str()])).collect::<Result<_, _>>()?;

    let sensor_dir = scene.join(sensor.dir_name());
    let depth_dir = sensor_dir.join("Depth");
    if !depth_dir.is_dir() {
        return Err(BopError::Missing {
            path: depth_dir,
            what: format!("the {} depth views of this ROBI scene", sensor.dir_name()),
        });
    }
    let list_path = sensor_dir.join("list.txt");
    let views: Vec<u32> = if list_path.is_file() {
        let text = String::from_utf8_lossy(&read_bytes(&list_path, "ROBI view list")?).into_owned();
        let mut v = Vec::new();
        for (i, line) in text.lines().enumerate() {
            let line = line.trim();
            if line.is_empty() {
                continue;
            }
            v.push(view_number(line).ok_or_else(|| BopError::Syntax {
                path: list_path.clone(),
                line: i + 1,
                detail: format!("'{line}' is not a view name like view_0"),
            })?);
        }
        v
    } else {
        numbered_entries(&depth_dir, "DEPTH_view_", ".png")?.into_iter().map(|(n, _)| n).collect()
    };

    let mut frames = Vec::with_capacity(views.len());
    for k in views {
        let pose_path = depth_dir.join(format!("DEPTH_view_{k}.json"));
        let pose_json: serde_json::Value = read_json(&pose_path, "ROBI view file")?;
        let cam_pose = pose_json.get("cam_pose").ok_or_else(|| BopError::Invalid {
            path: pose_path.clone(),
            detail: "no \"cam_pose\" (the 4×4 camera pose in the world frame)".into(),
        })?;
        let world_from_camera = pose_from_json(&pose_path, "cam_pose", cam_pose)?;
        let camera_from_world = world_from_camera.inverse();
        let gt = world_from_objects
            .iter()
            .map(|world_from_object| GtPose::from_camera_from_model(obj_id, &(camera_from_world * world_from_object)))
            .collect();
        frames.push(FrameRef {
            scene_id,
            im_id: k,
            depth_path: depth_dir.join(format!("DEPTH_view_{k}.png")),
            mask_visib_paths: Vec::new(),
            camera: CameraParams {
                cam_k: camera.cam_k(),
                depth_scale: camera.depth_unit,
                cam_r_w2c: None,
                cam_t_w2c: None,
            }
            .with_camera_from_world(&camera_from_world),
            gt,
            gt_info: Vec::new(),
        });
    }
    frames.sort_by_key(|f| f.im_id);
    if let Some(w) = frames.windows(2).find(|w| w[0].im_id == w[1].im_id) {
        return Err(BopError::Inconsistent { path: list_path, detail: format!("view_{} is listed twice", w[0].im_id) });
    }
    Ok(frames)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::dataset::read_depth_mm;
    use crate::io::encode_png_gray16;
    use nalgebra::{Matrix4, Translation3, UnitQuaternion};

    const CAM_YML: &str = "depth_unit: 0.03125\nwidth: 4\nheight: 3\nfx: 1083.097046\nfy: 1083.097046\n\
                           cx: 1.5\ncy: 1.0\nbaseline: 101.1839\ndisparity_shift: 0";

    /// 4×4 row-major in mm, nested like ROBI's files.
    fn nested_mm(p: &Rigid3) -> serde_json::Value {
        let m: Matrix4<f64> = p.to_homogeneous();
        let rows: Vec<Vec<f64>> = (0..4)
            .map(|r| (0..4).map(|c| if c == 3 && r < 3 { m[(r, c)] * 1000.0 } else { m[(r, c)] }).collect())
            .collect();
        serde_json::json!(rows)
    }

    fn flat_mm(p: &Rigid3) -> serde_json::Value {
        let nested = nested_mm(p);
        let flat: Vec<f64> = nested
            .as_array()
            .into_iter()
            .flatten()
            .flat_map(|r| r.as_array().cloned().unwrap_or_default())
            .filter_map(|v| v.as_f64())
            .collect();
        serde_json::json!(flat)
    }

    fn world_from_camera(k: u32) -> Rigid3 {
        Rigid3::from_parts(
            Translation3::new(0.1 * f64::from(k), 0.05, 0.9),
            UnitQuaternion::from_euler_angles(std::f64::consts::PI, 0.1 * f64::from(k), 0.2),
        )
    }

    fn world_from_object(i: u32) -> Rigid3 {
        Rigid3::from_parts(
            Translation3::new(0.02 * f64::from(i), -0.03, 0.05),
            UnitQuaternion::from_euler_angles(0.3, f64::from(i), -0.4),
        )
    }

    /// A fixture in ROBI's layout: Gear/Scene_1 with a list.txt (views 3
    /// and 0, nested matrices) and Zigzag/Scene_2 without one (flat
    /// matrices), 12 instances so `Object_10` sorts after `Object_2`.
    fn fixture(root: &Path) {
        std::fs::create_dir_all(root.join("cam")).expect("mkdir");
        std::fs::write(root.join("cam/Ensenso_DEPTH.yml"), CAM_YML).expect("yml");
        for (obj, scene, views, instances, nested) in
            [("Gear", 1, vec![3u32, 0], 2u32, true), ("Zigzag", 2, vec![5], 12, false)]
        {
            let scene_dir = root.join(obj).join(format!("Scene_{scene}"));
            let depth = scene_dir.join("Ensenso/Depth");
            std::fs::create_dir_all(&depth).expect("mkdir");
            std::fs::create_dir_all(scene_dir.join("GT_Depth_Raw")).expect("mkdir");
            let fmt = |p: &Rigid3| if nested { nested_mm(p) } else { flat_mm(p) };
            let gt: serde_json::Map<String, serde_json::Value> =
                (1..=instances).map(|i| (format!("Object_{i}"), fmt(&world_from_object(i)))).collect();
            std::fs::write(scene_dir.join("GT_world2obj.json"), serde_json::to_string(&gt).expect("json")).expect("gt");
            if nested {
                let list: String = views.iter().map(|k| format!("view_{k}\r\n")).collect();
                std::fs::write(scene_dir.join("Ensenso/list.txt"), list).expect("list");
            }
            for &k in &views {
                let path = depth.join(format!("DEPTH_view_{k}.png"));
                let png = encode_png_gray16(&path, 4, 3, &[0, 32, 64, 32000, 1, 2, 3, 4, 5, 6, 7, 8]).expect("png");
                std::fs::write(&path, png).expect("png");
                let view = serde_json::json!({ "cam_pose": fmt(&world_from_camera(k)) });
                std::fs::write(depth.join(format!("DEPTH_view_{k}.json")), view.to_string()).expect("json");
            }
        }
    }

    #[test]
    fn loads_the_robi_layout() {
        let dir = tempfile::tempdir().expect("tempdir");
        fixture(dir.path());
        let ds = RobiDataset::open(dir.path(), RobiSensor::Ensenso, None).expect("open");
        assert_eq!(ds.camera().intrinsics.width, 4);
        let ids: Vec<(u32, u32, usize)> = ds.frames().iter().map(|f| (f.scene_id, f.im_id, f.gt.len())).collect();
        assert_eq!(ids, vec![(102, 5, 12), (301, 0, 2), (301, 3, 2)]);
        for f in ds.frames() {
            let k = f.im_id;
            let obj = if f.scene_id == 301 { 3 } else { 1 };
            assert!(f.gt.iter().all(|g| g.obj_id == obj));
            assert!(f.gt_info.is_empty() && f.mask_visib_paths.is_empty());
            for (i, g) in f.gt.iter().enumerate() {
                // Instance order follows Object_1, Object_2, …, Object_12.
                let expected = world_from_camera(k).inverse() * world_from_object(i as u32 + 1);
                let got = g.camera_from_model().expect("proper");
                assert!((got.translation.vector - expected.translation.vector).norm() < 1e-12, "{f:?}");
                assert!(got.rotation.angle_to(&expected.rotation) < 1e-9);
            }
            let cfw = f.camera.camera_from_world().expect("w2c");
            assert!((cfw.translation.vector - world_from_camera(k).inverse().translation.vector).norm() < 1e-12);
            assert_eq!(f.camera.cam_k[0], 1083.097046);
            let depth = read_depth_mm(f).expect("depth");
            assert_eq!(depth.depth_mm[..4], [0.0, 1.0, 2.0, 1000.0]);
        }
        assert!(ds.frames()[2].depth_path.ends_with("Gear/Scene_1/Ensenso/Depth/DEPTH_view_3.png"));
    }

    #[test]
    fn robi_errors_name_the_file() {
        let dir = tempfile::tempdir().expect("tempdir");
        let root = dir.path();
        let e = RobiDataset::open(root, RobiSensor::Ensenso, None).expect_err("no cam").to_string();
        assert!(e.contains("Ensenso_DEPTH.yml is missing"), "{e}");
        fixture(root);
        let e = RobiDataset::open(root, RobiSensor::RealSense, Some(&root.join("cam/Ensenso_DEPTH.yml")))
            .expect_err("no realsense")
            .to_string();
        assert!(e.contains("RealSense/Depth is missing"), "{e}");

        let view = root.join("Gear/Scene_1/Ensenso/Depth/DEPTH_view_3.json");
        std::fs::write(&view, r#"{"cam_pose": [1, 0, 0]}"#).expect("write");
        let e = RobiDataset::open(root, RobiSensor::Ensenso, None).expect_err("short").to_string();
        assert!(e.contains("DEPTH_view_3.json") && e.contains("not a 4×4 matrix"), "{e}");
        std::fs::write(&view, r#"{"pose": []}"#).expect("write");
        assert!(
            RobiDataset::open(root, RobiSensor::Ensenso, None)
                .expect_err("key")
                .to_string()
                .contains("no \"cam_pose\"")
        );
        let reflection = serde_json::json!({"cam_pose": [1, 0, 0, 0, 0, 1, 0, 0, 0, 0, -1, 0, 0, 0, 0, 1]});
        std::fs::write(&view, reflection.to_string()).expect("write");
        assert!(
            RobiDataset::open(root, RobiSensor::Ensenso, None).expect_err("det").to_string().contains("not a rigid")
        );
        std::fs::remove_file(&view).expect("rm");
        assert!(
            RobiDataset::open(root, RobiSensor::Ensenso, None)
                .expect_err("gone")
                .to_string()
                .contains("DEPTH_view_3.json is missing")
        );

        std::fs::write(root.join("Gear/Scene_1/Ensenso/list.txt"), "view_0\nnonsense\n").expect("write");
        let e = RobiDataset::open(root, RobiSensor::Ensenso, None).expect_err("list").to_string();
        assert!(e.contains("list.txt:2: 'nonsense'"), "{e}");
        std::fs::write(root.join("Gear/Scene_1/GT_world2obj.json"), "{\"Object_1\": [[1, 0").expect("write");
        let e = RobiDataset::open(root, RobiSensor::Ensenso, None).expect_err("torn").to_string();
        assert!(e.contains("GT_world2obj.json is not a valid ROBI GT_world2obj.json") && e.contains("line 1"), "{e}");

        let empty = tempfile::tempdir().expect("tempdir");
        std::fs::create_dir_all(empty.path().join("cam")).expect("mkdir");
        std::fs::write(empty.path().join("cam/Ensenso_DEPTH.yml"), CAM_YML).expect("yml");
        let e = RobiDataset::open(empty.path(), RobiSensor::Ensenso, None).expect_err("empty").to_string();
        assert!(e.contains("holds no scenes") && e.contains("DSub_connector"), "{e}");
    }

    #[test]
    fn camera_files() {
        let p = Path::new("cam.yml");
        let c = parse_cam_yml(p, CAM_YML).expect("parse");
        assert_eq!(
            (c.intrinsics.width, c.intrinsics.height, c.intrinsics.fx, c.intrinsics.cx, c.depth_unit),
            (4, 3, 1083.097046, 1.5, 0.03125)
        );
        // Comments, lists and a FileStorage header are fine.
        let rgb = "%YAML:1.0\nwidth: 1280\nheight: 720\n# read from camera\nfx: 923.8\nfy: 923.8\ncx: 644.3\n\
                   cy: 361.0\ndistortion: [0.0, 0.0]\ndepth_unit: 1 # mm\n";
        assert_eq!(parse_cam_yml(p, rgb).expect("parse").intrinsics.height, 720);
        let check = |text: &str, needle: &str| {
            let e = parse_cam_yml(p, text).expect_err(needle).to_string();
            assert!(e.contains(needle), "'{e}' lacks '{needle}'");
        };
        check(&CAM_YML.replace("fx: 1083.097046", "fx: fast"), "cam.yml:4: fx: 'fast' is not a number");
        check(&CAM_YML.replace("fy: 1083.097046", "fy: -1"), "cam.yml:5: fy must be positive");
        check(&CAM_YML.replace("width: 4", "width: 4.5"), "width must be a pixel count");
        check(&CAM_YML.replace("depth_unit: 0.03125\n", ""), "no 'depth_unit'");
        check(&format!("{CAM_YML}\ncx: 2"), "cx is given twice");
        check("just words", "cam.yml:1: 'just words' is not 'key: value'");
    }

    /// The real camera files of the ROBI toolkit, from the shared data.
    #[test]
    fn shared_robi_camera_files() {
        let cam = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../shared/data/robi/cam");
        assert!(
            cam.is_dir(),
            "shared ROBI camera files missing: {} (the tests expect shared/ beside the repository)",
            cam.display()
        );
        let ensenso = read_cam_yml(&cam.join("Ensenso_DEPTH.yml")).expect("Ensenso");
        assert_eq!((ensenso.intrinsics.width, ensenso.intrinsics.height), (1280, 1024));
        assert_eq!(
            (ensenso.intrinsics.fx, ensenso.intrinsics.cx, ensenso.intrinsics.cy, ensenso.depth_unit),
            (1083.097046, 379.326874, 509.437195, 0.03125)
        );
        let realsense = read_cam_yml(&cam.join("RealSense_DEPTH.yml")).expect("RealSense");
        assert_eq!(
            (realsense.intrinsics.width, realsense.intrinsics.height, realsense.intrinsics.fx),
            (1280, 720, 905.905579)
        );
        // The colour camera file has no depth unit: named, not a panic.
        let e = read_cam_yml(&cam.join("RealSense_RGB.yml")).expect_err("no depth_unit").to_string();
        assert!(e.contains("RealSense_RGB.yml") && e.contains("depth_unit"), "{e}");
    }

    #[test]
    fn ids_and_names() {
        assert_eq!(robi_obj_id("Gear"), Some(3));
        assert_eq!(robi_name(7), Some("DSub_connector"));
        assert_eq!(robi_name(8), None);
        assert_eq!(robi_scene_id(3, 3), 303);
        assert_eq!(view_number("DEPTH_view_12.png"), Some(12));
        assert_eq!(view_number("view_x"), None);
        assert_eq!("RealSense".parse::<RobiSensor>(), Ok(RobiSensor::RealSense));
        let mut keys = ["Object_10", "Object_2", "Object_1"];
        keys.sort_by_key(|k| natural_key(k));
        assert_eq!(keys, ["Object_1", "Object_2", "Object_10"]);
    }
}
