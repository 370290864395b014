//! Grasp files: where and how a part may be picked, written beside its CAD
//! file (`part.stl` → `part.grasps.toml`).
//!
//! The decision: the file is for people, the values are for the machine.
//! It speaks millimetres, degrees and plain approach directions (what an
//! integrator reads off the CAD tool), is strict (`deny_unknown_fields`, so
//! a misspelt `radius_mm` is an error naming the file and the key, never a
//! silently ignored default), and is turned here, once, into the metre and
//! radian values of `zerobp_core::grasp`. The geometry and the choice live
//! in core; this module only reads text.
//!
//! ```toml
//! # gear.grasps.toml — model frame of gear.stl, millimetres and degrees
//! continuous_steps = 12          # grasp copies per continuous symmetry axis
//!
//! [approach]                     # optional; these are the defaults
//! max_tilt_deg = 45.0            # from the bin's downward vertical
//! wall_clearance_mm = 5.0        # gripper to bin walls and floor
//! approach_distance_mm = 50.0    # straight-line approach/retreat checked
//!
//! [[gripper]]
//! name = "suction"
//! kind = "suction"
//! radius_mm = 10.0
//! length_mm = 100.0
//!
//! [[gripper]]
//! name = "jaw"
//! kind = "parallel-jaw"
//! max_opening_mm = 80.0
//! finger_mm = [10.0, 20.0, 40.0] # thickness (closing axis), width, length (approach axis)
//! palm_mm = [100.0, 40.0, 30.0]  # behind the fingers: x, y, z
//!
//! [[grasp]]
//! name = "hub"
//! gripper = "suction"
//! position_mm = [0.0, 0.0, 12.5] # tool centre point on the model
//! approach = [0.0, 0.0, -1.0]    # direction the gripper moves in, into the part
//! priority = 1                   # 1 = most preferred (default 1)
//!
//! [[grasp]]
//! name = "rim"
//! gripper = "jaw"
//! position_mm = [45.0, 0.0, 5.0]
//! approach = [0.0, 0.0, -1.0]
//! closing = [1.0, 0.0, 0.0]      # jaw closing axis (gripper x); default: any perpendicular
//! opening_mm = 30.0              # opening while approaching (default: max_opening_mm)
//! priority = 2
//! ```
//!
//! Instead of `approach`/`closing` a grasp may give the full rotation of
//! its frame in the model frame as `quaternion_wxyz` (gripper z = approach).
//! A grasp's `gripper` must name a `[[gripper]]` of the file, or be
//! `"suction"` (zerobp's default 20 mm cup) when the file defines none.

use std::path::{Path, PathBuf};

use nalgebra::{Point3, Quaternion, Translation3, UnitQuaternion, Vector3};
use serde::Deserialize;
use thiserror::Error;
use zerobp_core::geometry::transform::{MM_PER_M, Rigid3};
use zerobp_core::grasp::{ApproachLimits, Grasp, GraspError, Gripper};

/// Why a grasp file could not be used.
#[derive(Debug, Error)]
pub enum GraspFileError {
    /// The file exists but cannot be read.
    #[error("cannot read the grasp file {path}: {source}")]
    Io { path: PathBuf, source: std::io::Error },
    /// Not TOML, an unknown key, a missing key or a wrong type (the TOML
    /// parser's message names the key and the line).
    #[error("grasp file {path}: {detail}")]
    Toml { path: PathBuf, detail: String },
    /// A value that parses but makes no sense; `key` names it
    /// (`grasp[2].approach`, `gripper[0].radius_mm`).
    #[error("grasp file {path}: {key}: {detail}")]
    Invalid { path: PathBuf, key: String, detail: String },
}

/// A grasp file in metres and radians.
#[derive(Debug, Clone, PartialEq)]
pub struct GraspFile {
    pub grippers: Vec<Gripper>,
    /// In the model frame, not yet expanded over symmetries.
    pub grasps: Vec<Grasp>,
    pub approach: ApproachLimits,
    /// Copies per continuous symmetry axis when expanding.
    pub continuous_steps: usize,
}

impl GraspFile {
    /// The gripper of that name.
    pub fn gripper(&self, name: &str) -> Option<&Gripper> {
        self.grippers.iter().find(|g| g.name == name)
    }
}

/// Default number of grasp copies per continuous symmetry axis (30° apart).
pub const DEFAULT_CONTINUOUS_STEPS: usize = 12;

/// `part.stl` → `part.grasps.toml` (same folder, same stem).
pub fn grasp_file_path(model_path: &Path) -> PathBuf {
    let stem = model_path.file_stem().map(|s| s.to_string_lossy().into_owned()).unwrap_or_default();
    model_path.with_file_name(format!("{stem}.grasps.toml"))
}

/// Reads the grasp file beside `model_path`, or `None` when there is none
/// (the part then gets `zerobp_core::grasp::default_suction_grasps`).
pub fn grasps_beside(model_path: &Path) -> Result<Option<GraspFile>, GraspFileError> {
    let path = grasp_file_path(model_path);
    if !path.exists() {
        return Ok(None);
    }
    read_grasp_file(&path).map(Some)
}

/// Reads and parses a grasp file.
pub fn read_grasp_file(path: &Path) -> Result<GraspFile, GraspFileError> {
    let text = std::fs::read_to_string(path).map_err(|source| GraspFileError::Io { path: path.to_owned(), source })?;
    parse_grasp_file(path, &text)
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct FileToml {
    #[serde(default)]
    continuous_steps: Option<usize>,
    #[serde(default)]
    approach: Option<ApproachToml>,
    #[serde(default)]
    gripper: Vec<GripperToml>,
    #[serde(default)]
    grasp: Vec<GraspToml>,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct ApproachToml {
    max_tilt_deg: Option<f64>,
    wall_clearance_mm: Option<f64>,
    approach_distance_mm: Option<f64>,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize)]
#[serde(rename_all = "kebab-case")]
enum GripperKind {
    Suction,
    ParallelJaw,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct GripperToml {
    name: String,
    kind: GripperKind,
    radius_mm: Option<f64>,
    length_mm: Option<f64>,
    max_opening_mm: Option<f64>,
    finger_mm: Option<[f64; 3]>,
    palm_mm: Option<[f64; 3]>,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct GraspToml {
    name: String,
    gripper: String,
    position_mm: [f64; 3],
    approach: Option<[f64; 3]>,
    closing: Option<[f64; 3]>,
    quaternion_wxyz: Option<[f64; 4]>,
    #[serde(default = "one")]
    priority: u32,
    opening_mm: Option<f64>,
}

/// The file key of a gripper dimension core rejected.
fn dimension_key(e: &GraspError) -> &'static str {
    match e {
        GraspError::BadDimension { what, .. } if what.starts_with("finger") => "finger_mm",
        GraspError::BadDimension { what, .. } if what.starts_with("palm") => "palm_mm",
        GraspError::BadDimension { what: "radius", .. } => "radius_mm",
        GraspError::BadDimension { what: "length", .. } => "length_mm",
        _ => "max_opening_mm",
    }
}

fn one() -> u32 {
    1
}

/// Parses the text of a grasp file; `path` names it in errors.
pub fn parse_grasp_file(path: &Path, text: &str) -> Result<GraspFile, GraspFileError> {
    let f: FileToml =
        toml::from_str(text).map_err(|e| GraspFileError::Toml { path: path.to_owned(), detail: e.to_string() })?;
    let invalid = |key: String, detail: String| GraspFileError::Invalid { path: path.to_owned(), key, detail };
    let from_core = |key: String, e: GraspError| invalid(key, e.to_string());

    let defaults = ApproachLimits::default();
    let approach = match &f.approach {
        None => defaults,
        Some(a) => {
            let tilt = a.max_tilt_deg.unwrap_or(defaults.max_tilt_rad.to_degrees());
            if !(tilt.is_finite() && (0.0..=180.0).contains(&tilt)) {
                return Err(invalid("approach.max_tilt_deg".into(), format!("must be in [0, 180], got {tilt}")));
            }
            let non_negative = |key: &str, v: Option<f64>, default_m: f64| -> Result<f64, GraspFileError> {
                match v {
                    None => Ok(default_m),
                    Some(mm) if mm.is_finite() && mm >= 0.0 => Ok(mm / MM_PER_M),
                    Some(mm) => Err(invalid(format!("approach.{key}"), format!("must be ≥ 0 mm, got {mm}"))),
                }
            };
            ApproachLimits {
                max_tilt_rad: tilt.to_radians(),
                wall_clearance_m: non_negative("wall_clearance_mm", a.wall_clearance_mm, defaults.wall_clearance_m)?,
                approach_distance_m: non_negative(
                    "approach_distance_mm",
                    a.approach_distance_mm,
                    defaults.approach_distance_m,
                )?,
            }
        }
    };
    let continuous_steps = f.continuous_steps.unwrap_or(DEFAULT_CONTINUOUS_STEPS);
    if continuous_steps == 0 {
        return Err(invalid("continuous_steps".into(), "must be at least 1".into()));
    }

    let mut grippers = Vec::new();
    for (k, g) in f.gripper.iter().enumerate() {
        let key = |field: &str| format!("gripper[{k}].{field}");
        if grippers.iter().any(|o: &Gripper| o.name == g.name) {
            return Err(invalid(key("name"), format!("'{}' is defined twice", g.name)));
        }
        let require = |field: &str, v: Option<f64>| v.ok_or_else(|| invalid(key(field), "is required".into()));
        let require3 = |field: &str, v: Option<[f64; 3]>| v.ok_or_else(|| invalid(key(field), "is required".into()));
        let forbid = |field: &str, present: bool| {
            if present { Err(invalid(key(field), format!("does not apply to a {:?} gripper", g.kind))) } else { Ok(()) }
        };
        let gripper = match g.kind {
            GripperKind::Suction => {
                forbid("max_opening_mm", g.max_opening_mm.is_some())?;
                forbid("finger_mm", g.finger_mm.is_some())?;
                forbid("palm_mm", g.palm_mm.is_some())?;
                Gripper::try_suction(
                    &g.name,
                    require("radius_mm", g.radius_mm)? / MM_PER_M,
                    require("length_mm", g.length_mm)? / MM_PER_M,
                )
                .map_err(|e| from_core(key(dimension_key(&e)), e))?
            }
            GripperKind::ParallelJaw => {
                forbid("radius_mm", g.radius_mm.is_some())?;
                forbid("length_mm", g.length_mm.is_some())?;
                Gripper::try_parallel_jaw(
                    &g.name,
                    require("max_opening_mm", g.max_opening_mm)? / MM_PER_M,
                    require3("finger_mm", g.finger_mm)?.map(|v| v / MM_PER_M),
                    require3("palm_mm", g.palm_mm)?.map(|v| v / MM_PER_M),
                )
                .map_err(|e| from_core(key(dimension_key(&e)), e))?
            }
        };
        grippers.push(gripper);
    }

    let builtin = Gripper::default_suction();
    let mut grasps = Vec::new();
    for (k, g) in f.grasp.iter().enumerate() {
        let key = |field: &str| format!("grasp[{k}].{field}");
        let gripper = match grippers.iter().find(|o| o.name == g.gripper) {
            Some(o) => o,
            None if grippers.is_empty() && g.gripper == builtin.name => &builtin,
            None => {
                let known: Vec<&str> = grippers.iter().map(|o| o.name.as_str()).collect();
                return Err(invalid(
                    key("gripper"),
                    format!(
                        "'{}' is not a [[gripper]] of this file (known: {})",
                        g.gripper,
                        if known.is_empty() {
                            "none; only the built-in \"suction\"".to_string()
                        } else {
                            known.join(", ")
                        }
                    ),
                ));
            }
        };
        let opening_m = g.opening_mm.map(|mm| mm / MM_PER_M);
        if let (Some(o), zerobp_core::grasp::GripperShape::ParallelJaw { max_opening_m, .. }) =
            (opening_m, gripper.shape)
        {
            if !(o.is_finite() && o > 0.0 && o <= max_opening_m) {
                return Err(invalid(
                    key("opening_mm"),
                    format!("must be in (0, {}] mm for gripper '{}'", max_opening_m * MM_PER_M, gripper.name),
                ));
            }
        } else if opening_m.is_some() {
            return Err(invalid(key("opening_mm"), "applies to parallel-jaw grippers only".into()));
        }
        let position = Point3::from(Vector3::from(g.position_mm) / MM_PER_M);
        let grasp = match (g.approach, g.quaternion_wxyz) {
            (Some(_), Some(_)) => {
                return Err(invalid(
                    key("quaternion_wxyz"),
                    "give either approach (and closing) or quaternion_wxyz".into(),
                ));
            }
            (None, None) => return Err(invalid(key("approach"), "is required (or quaternion_wxyz)".into())),
            (Some(a), None) => Grasp::from_approach(
                &g.name,
                &g.gripper,
                position,
                Vector3::from(a),
                g.closing.map(Vector3::from),
                g.priority,
                opening_m,
            )
            .map_err(|e| {
                from_core(
                    key(if matches!(e, GraspError::ClosingAlongApproach { .. }) { "closing" } else { "approach" }),
                    e,
                )
            })?,
            (None, Some([w, x, y, z])) => {
                if g.closing.is_some() {
                    return Err(invalid(key("closing"), "is implied by quaternion_wxyz".into()));
                }
                let q = Quaternion::new(w, x, y, z);
                let n = q.norm();
                if !(n.is_finite() && (n - 1.0).abs() <= 1e-3) {
                    return Err(invalid(
                        key("quaternion_wxyz"),
                        format!("has norm {n:.6}, a unit quaternion is needed"),
                    ));
                }
                if !position.coords.iter().all(|v| v.is_finite()) {
                    return Err(invalid(key("position_mm"), "is not finite".into()));
                }
                Grasp {
                    name: g.name.clone(),
                    model_from_grasp: Rigid3::from_parts(
                        Translation3::from(position.coords),
                        UnitQuaternion::from_quaternion(q),
                    ),
                    priority: g.priority,
                    gripper: g.gripper.clone(),
                    opening_m,
                }
            }
        };
        grasps.push(grasp);
    }
    Ok(GraspFile { grippers, grasps, approach, continuous_steps })
}

#[cfg(test)]
mod tests {
    use super::*;
    use zerobp_core::grasp::GripperShape;

    const EXAMPLE: &str = r#"
continuous_steps = 8
[approach]
max_tilt_deg = 30.0
wall_clearance_mm = 4.0

[[gripper]]
name = "suction"
kind = "suction"
radius_mm = 10.0
length_mm = 100.0

[[gripper]]
name = "jaw"
kind = "parallel-jaw"
max_opening_mm = 80.0
finger_mm = [10.0, 20.0, 40.0]
palm_mm = [100.0, 40.0, 30.0]

[[grasp]]
name = "hub"
gripper = "suction"
position_mm = [0.0, 0.0, 12.5]
approach = [0.0, 0.0, -2.0]

[[grasp]]
name = "rim"
gripper = "jaw"
position_mm = [45.0, 0.0, 5.0]
approach = [0.0, 0.0, -1.0]
closing = [1.0, 0.0, 0.0]
opening_mm = 30.0
priority = 2
"#;

    #[test]
    fn the_documented_example_parses_into_metres() {
        let f = parse_grasp_file(Path::new("gear.grasps.toml"), EXAMPLE).expect("parse");
        assert_eq!(f.continuous_steps, 8);
        assert!((f.approach.max_tilt_rad - 30f64.to_radians()).abs() < 1e-12);
        assert!((f.approach.wall_clearance_m - 0.004).abs() < 1e-12);
        assert_eq!(f.approach.approach_distance_m, ApproachLimits::default().approach_distance_m);
        assert_eq!(
            f.gripper("suction").map(|g| g.shape),
            Some(GripperShape::Suction { radius_m: 0.01, length_m: 0.1 })
        );
        assert!(matches!(f.gripper("jaw").map(|g| g.shape), Some(GripperShape::ParallelJaw { .. })));
        let hub = &f.grasps[0];
        assert_eq!((hub.priority, hub.gripper.as_str()), (1, "suction"));
        assert!((hub.model_from_grasp.translation.vector - Vector3::new(0.0, 0.0, 0.0125)).norm() < 1e-12);
        assert!((hub.approach_in_model() + Vector3::z()).norm() < 1e-12);
        let rim = &f.grasps[1];
        assert_eq!((rim.priority, rim.opening_m), (2, Some(0.03)));
        assert!((rim.model_from_grasp.rotation * Vector3::x() - Vector3::x()).norm() < 1e-12);
        // The module documentation carries the same example.
        let doc = include_str!("grasps.rs");
        assert!(doc.contains("//! closing = [1.0, 0.0, 0.0]      # jaw closing axis"));
    }

    #[test]
    fn errors_name_the_file_and_the_key() {
        let p = Path::new("parts/gear.grasps.toml");
        let check = |text: String, needles: &[&str]| {
            let e = parse_grasp_file(p, &text).expect_err("invalid").to_string();
            assert!(e.contains("parts/gear.grasps.toml"), "{e}");
            for n in needles {
                assert!(e.contains(n), "{e} lacks {n}");
            }
        };
        check(EXAMPLE.replace("radius_mm = 10.0", "radus_mm = 10.0"), &["unknown field `radus_mm`"]);
        check(EXAMPLE.replace("radius_mm = 10.0", ""), &["gripper[0].radius_mm: is required"]);
        check(
            EXAMPLE.replace("length_mm = 100.0", "length_mm = -1.0"),
            &["gripper[0].length_mm", "length must be positive"],
        );
        check(
            EXAMPLE.replace("gripper = \"jaw\"", "gripper = \"claw\""),
            &["grasp[1].gripper", "'claw'", "suction, jaw"],
        );
        check(EXAMPLE.replace("approach = [0.0, 0.0, -2.0]", "approach = [0.0, 0.0, 0.0]"), &["grasp[0].approach"]);
        check(EXAMPLE.replace("closing = [1.0, 0.0, 0.0]", "closing = [0.0, 0.0, 1.0]"), &["grasp[1].closing"]);
        check(EXAMPLE.replace("opening_mm = 30.0", "opening_mm = 90.0"), &["grasp[1].opening_mm", "(0, 80] mm"]);
        check(EXAMPLE.replace("max_tilt_deg = 30.0", "max_tilt_deg = 200.0"), &["approach.max_tilt_deg"]);
        check(EXAMPLE.replace("kind = \"suction\"", "kind = \"magnet\""), &["unknown variant `magnet`"]);
        check(
            EXAMPLE.replace("radius_mm = 10.0", "radius_mm = 10.0\npalm_mm = [1.0, 1.0, 1.0]"),
            &["gripper[0].palm_mm: does not apply"],
        );
        check(EXAMPLE.replace("position_mm = [0.0, 0.0, 12.5]", "position_mm = [0.0, 12.5]"), &["position_mm"]);
        check(
            EXAMPLE.replace(
                "approach = [0.0, 0.0, -2.0]",
                "approach = [0.0, 0.0, -1.0]\nquaternion_wxyz = [1.0, 0.0, 0.0, 0.0]",
            ),
            &["grasp[0].quaternion_wxyz: give either"],
        );
    }

    #[test]
    fn the_built_in_suction_cup_and_quaternion_frames() {
        let text = "[[grasp]]\nname = \"top\"\ngripper = \"suction\"\nposition_mm = [1.0, 2.0, 3.0]\n\
                    quaternion_wxyz = [0.0, 1.0, 0.0, 0.0]\n";
        let f = parse_grasp_file(Path::new("x.grasps.toml"), text).expect("parse");
        assert!(f.grippers.is_empty());
        // A half turn about x: the gripper z points along −z of the model.
        assert!((f.grasps[0].approach_in_model() + Vector3::z()).norm() < 1e-12);
        let bad = text.replace("gripper = \"suction\"", "gripper = \"jaw\"");
        let e = parse_grasp_file(Path::new("x.grasps.toml"), &bad).expect_err("unknown").to_string();
        assert!(e.contains("only the built-in \"suction\""), "{e}");
    }

    #[test]
    fn the_file_lives_beside_the_model() {
        assert_eq!(grasp_file_path(Path::new("/parts/gear.stl")), PathBuf::from("/parts/gear.grasps.toml"));
        let dir = tempfile::tempdir().expect("tempdir");
        let model = dir.path().join("gear.stl");
        assert!(grasps_beside(&model).expect("no file is fine").is_none());
        std::fs::write(grasp_file_path(&model), EXAMPLE).expect("write");
        assert_eq!(grasps_beside(&model).expect("parse").map(|f| f.grasps.len()), Some(2));
        std::fs::write(grasp_file_path(&model), "continuous_steps = 0\n").expect("write");
        let e = grasps_beside(&model).expect_err("zero steps").to_string();
        assert!(e.contains("gear.grasps.toml: continuous_steps: must be at least 1"), "{e}");
    }
}
