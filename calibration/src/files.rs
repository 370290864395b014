//! The text formats of hand-eye calibration: the pose pairs a robot program
//! records (`pairs.json`) and the calibrated transform the daemon loads
//! (`base_from_camera.toml`). Documented in `docs/calibration.md`.
//!
//! The decision: millimetres and an explicit rotation representation in the
//! files, metres inside, converted here and nowhere else. A pose in a file
//! is `translation_mm` plus exactly one of `quaternion_wxyz` (w first, as
//! robot controllers print it) or `rotation_row_major` (a 3×3 matrix); a
//! quaternion must be unit to 1e-3 and a matrix a rotation to 1e-3, since a
//! silently renormalised typo would move the robot. Parsing takes `&str`:
//! the binary reads the file and names it in its error.

use std::fmt::Write as _;

use nalgebra::{Matrix3, Quaternion, Translation3, UnitQuaternion, Vector3};
use serde::{Deserialize, Serialize};
use thiserror::Error;
use zerobp_core::geometry::transform::{MM_PER_M, Rigid3, project_to_so3};

use crate::handeye::{HandEyeMode, HandEyeSolution, PosePair};

/// Why a calibration file could not be read.
#[derive(Debug, Error, Clone, PartialEq)]
pub enum CalibrationFileError {
    /// Not valid JSON / TOML, or fields missing or unknown.
    #[error("{0}")]
    Syntax(String),
    /// A pose that is not a proper rigid transform; `key` names it
    /// (`pairs[3].camera_from_target`).
    #[error("{key}: {detail}")]
    BadPose { key: String, detail: String },
}

/// A pose as written in the files: millimetres and one rotation form.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PoseMm {
    pub translation_mm: [f64; 3],
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub quaternion_wxyz: Option<[f64; 4]>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub rotation_row_major: Option<[f64; 9]>,
}

impl PoseMm {
    /// Both rotation forms of `a_from_b` (metres in, millimetres out).
    pub fn from_rigid(a_from_b: &Rigid3) -> Self {
        let t = a_from_b.translation.vector * MM_PER_M;
        let q = a_from_b.rotation;
        // One hemisphere (w ≥ 0) so files diff cleanly.
        let s = if q.w < 0.0 { -1.0 } else { 1.0 };
        let m = q.to_rotation_matrix().into_inner();
        let mut r = [0.0; 9];
        for row in 0..3 {
            for col in 0..3 {
                r[row * 3 + col] = m[(row, col)];
            }
        }
        Self {
            translation_mm: [t.x, t.y, t.z],
            quaternion_wxyz: Some([s * q.w, s * q.i, s * q.j, s * q.k]),
            rotation_row_major: Some(r),
        }
    }

    /// The pose in metres; `key` names it in errors. With both rotation
    /// forms given they must agree to 1e-3 rad.
    pub fn to_rigid(&self, key: &str) -> Result<Rigid3, CalibrationFileError> {
        let bad = |detail: String| CalibrationFileError::BadPose { key: key.to_string(), detail };
        if !self.translation_mm.iter().all(|v| v.is_finite()) {
            return Err(bad("translation_mm is not finite".into()));
        }
        let from_q = self
            .quaternion_wxyz
            .map(|[w, x, y, z]| {
                let q = Quaternion::new(w, x, y, z);
                let n = q.norm();
                if !(n.is_finite() && (n - 1.0).abs() <= 1e-3) {
                    return Err(bad(format!("quaternion_wxyz has norm {n:.6}, a unit quaternion is needed")));
                }
                Ok(UnitQuaternion::from_quaternion(q))
            })
            .transpose()?;
        let from_m = self
            .rotation_row_major
            .map(|r| {
                let m = Matrix3::from_row_slice(&r);
                let p = project_to_so3(&m).ok_or_else(|| bad("rotation_row_major is not a rotation".into()))?;
                let off = (p.matrix() - m).norm();
                if off > 1e-3 {
                    return Err(bad(format!("rotation_row_major is {off:.2e} from the nearest rotation")));
                }
                Ok(UnitQuaternion::from_rotation_matrix(&p))
            })
            .transpose()?;
        let rotation = match (from_q, from_m) {
            (Some(q), Some(m)) if q.angle_to(&m) > 1e-3 => {
                return Err(bad(format!(
                    "quaternion_wxyz and rotation_row_major disagree by {:.3}°",
                    q.angle_to(&m).to_degrees()
                )));
            }
            (Some(q), _) => q,
            (None, Some(m)) => m,
            (None, None) => return Err(bad("needs quaternion_wxyz or rotation_row_major".into())),
        };
        let t = Vector3::from(self.translation_mm) / MM_PER_M;
        Ok(Rigid3::from_parts(Translation3::from(t), rotation))
    }
}

/// One station in `pairs.json`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PairMm {
    pub base_from_flange: PoseMm,
    pub camera_from_target: PoseMm,
}

/// `pairs.json`: `{"mode": "eye-to-hand", "pairs": [...]}` (`mode` optional).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PairsFile {
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub mode: Option<HandEyeMode>,
    pub pairs: Vec<PairMm>,
}

/// Parses `pairs.json` into pose pairs (metres) and the mode it names.
pub fn parse_pairs_json(text: &str) -> Result<(Option<HandEyeMode>, Vec<PosePair>), CalibrationFileError> {
    let file: PairsFile = serde_json::from_str(text).map_err(|e| CalibrationFileError::Syntax(e.to_string()))?;
    let pairs = file
        .pairs
        .iter()
        .enumerate()
        .map(|(k, p)| {
            Ok(PosePair {
                base_from_flange: p.base_from_flange.to_rigid(&format!("pairs[{k}].base_from_flange"))?,
                camera_from_target: p.camera_from_target.to_rigid(&format!("pairs[{k}].camera_from_target"))?,
            })
        })
        .collect::<Result<Vec<_>, CalibrationFileError>>()?;
    Ok((file.mode, pairs))
}

/// Writes pose pairs as `pairs.json` (quaternion form).
pub fn pairs_json(mode: Option<HandEyeMode>, pairs: &[PosePair]) -> String {
    let quaternion_only = |t: &Rigid3| PoseMm { rotation_row_major: None, ..PoseMm::from_rigid(t) };
    let file = PairsFile {
        mode,
        pairs: pairs
            .iter()
            .map(|p| PairMm {
                base_from_flange: quaternion_only(&p.base_from_flange),
                camera_from_target: quaternion_only(&p.camera_from_target),
            })
            .collect(),
    };
    // Serialising plain numbers and strings cannot fail.
    serde_json::to_string_pretty(&file).unwrap_or_default()
}

fn list(v: &[f64]) -> String {
    let items: Vec<String> = v.iter().map(|x| format!("{x:.9}")).collect();
    format!("[{}]", items.join(", "))
}

/// A float as TOML writes it (`inf` where infinite).
fn toml_float(v: f64) -> String {
    if v.is_finite() { format!("{v:.6}") } else { "inf".into() }
}

/// The calibrated transform as TOML: `mode`, `transform` (its name), a
/// table of that name with `translation_mm`, `quaternion_wxyz` and
/// `rotation_row_major`, and a `[residuals]` table for the record.
pub fn hand_eye_toml(solution: &HandEyeSolution) -> String {
    let name = solution.mode.solved_name();
    let pose = PoseMm::from_rigid(&solution.solved);
    let mode = match solution.mode {
        HandEyeMode::EyeToHand => "eye-to-hand",
        HandEyeMode::EyeInHand => "eye-in-hand",
    };
    let r = &solution.residuals;
    let max = |f: &dyn Fn(&crate::handeye::PairResidual) -> f64| r.per_pair.iter().map(f).fold(0.0, f64::max);
    let mut s = String::new();
    let _ = writeln!(s, "# zerobp hand-eye calibration ({mode}). Millimetres; quaternion w, x, y, z.");
    let _ = writeln!(s, "# p_in_{} = {name} * p_in_camera", name.split("_from_").next().unwrap_or("base"));
    let _ = writeln!(s, "mode = \"{mode}\"");
    let _ = writeln!(s, "transform = \"{name}\"\n");
    let _ = writeln!(s, "[{name}]");
    let _ = writeln!(s, "translation_mm = {}", list(&pose.translation_mm));
    let _ = writeln!(s, "quaternion_wxyz = {}", list(&pose.quaternion_wxyz.unwrap_or_default()));
    let _ = writeln!(s, "rotation_row_major = {}\n", list(&pose.rotation_row_major.unwrap_or_default()));
    let _ = writeln!(s, "[residuals]");
    let _ = writeln!(s, "pairs = {}", r.per_pair.len());
    let _ = writeln!(s, "rms_rotation_deg = {:.6}", r.rms_rotation_deg);
    let _ = writeln!(s, "rms_translation_mm = {:.6}", r.rms_translation_mm);
    let _ = writeln!(s, "max_rotation_deg = {:.6}", max(&|p| p.rotation_deg));
    let _ = writeln!(s, "max_translation_mm = {:.6}", max(&|p| p.translation_mm));
    // How well the motions pin the result down (1σ); infinite: not at all.
    let e = &solution.expected;
    let _ = writeln!(s, "expected_translation_mm = {}", toml_float(e.translation_mm));
    let _ = writeln!(s, "expected_rotation_deg = {}", toml_float(e.rotation_deg));
    let warnings: Vec<String> = solution.warnings.iter().map(|w| format!("{:?}", w.to_string())).collect();
    let _ = writeln!(s, "warnings = [{}]", warnings.join(", "));
    s
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct HandEyeToml {
    mode: HandEyeMode,
    transform: String,
    base_from_camera: Option<PoseMm>,
    flange_from_camera: Option<PoseMm>,
    /// For the record only.
    #[serde(default, rename = "residuals")]
    _residuals: Option<toml::Table>,
}

/// Reads the file [`hand_eye_toml`] writes: the mode and the transform it
/// names (`base_from_camera` or `flange_from_camera`), metres.
pub fn parse_hand_eye_toml(text: &str) -> Result<(HandEyeMode, Rigid3), CalibrationFileError> {
    let f: HandEyeToml = toml::from_str(text).map_err(|e| CalibrationFileError::Syntax(e.to_string()))?;
    let expected = f.mode.solved_name();
    if f.transform != expected {
        return Err(CalibrationFileError::Syntax(format!(
            "transform = \"{}\" but mode {:?} solves {expected}",
            f.transform, f.mode
        )));
    }
    let pose = match f.mode {
        HandEyeMode::EyeToHand => f.base_from_camera,
        HandEyeMode::EyeInHand => f.flange_from_camera,
    }
    .ok_or_else(|| CalibrationFileError::Syntax(format!("no [{expected}] table")))?;
    Ok((f.mode, pose.to_rigid(expected)?))
}

/// Reads any hand-eye file the daemon accepts: as [`hand_eye_toml`] writes
/// it (with `mode`), or written by hand without a mode — a
/// `[base_from_camera]` table, or `translation_mm` and a rotation at the top
/// level — which is eye-to-hand. This is the one reader of the format.
pub fn parse_hand_eye_file(text: &str) -> Result<(HandEyeMode, Rigid3), CalibrationFileError> {
    let table: toml::Table = toml::from_str(text).map_err(|e| CalibrationFileError::Syntax(e.to_string()))?;
    if table.contains_key("mode") {
        return parse_hand_eye_toml(text);
    }
    let inner = table.get("base_from_camera").cloned().unwrap_or(toml::Value::Table(table));
    let pose: PoseMm = inner.try_into().map_err(|e: toml::de::Error| {
        CalibrationFileError::Syntax(format!(
            "expected translation_mm = [x, y, z] and quaternion_wxyz = [w, x, y, z] (or rotation_row_major): {e}"
        ))
    })?;
    Ok((HandEyeMode::EyeToHand, pose.to_rigid("base_from_camera")?))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::handeye::{HandEyeParams, calibrate_hand_eye};
    use zerobp_core::geometry::transform::{rotation_error, translation_error};

    fn rigid(w: [f64; 3], t: [f64; 3]) -> Rigid3 {
        Rigid3::from_parts(Translation3::new(t[0], t[1], t[2]), UnitQuaternion::from_scaled_axis(Vector3::from(w)))
    }

    #[test]
    fn pairs_round_trip_and_errors_name_the_pose() {
        let pairs: Vec<PosePair> = (0..4)
            .map(|k| PosePair {
                base_from_flange: rigid([0.1 * k as f64, -0.2, 3.0], [0.5, 0.01 * k as f64, 0.4]),
                camera_from_target: rigid([0.0, 0.3, -0.1 * k as f64], [0.0, 0.02, 0.9]),
            })
            .collect();
        let text = pairs_json(Some(HandEyeMode::EyeToHand), &pairs);
        let (mode, back) = parse_pairs_json(&text).expect("parse");
        assert_eq!(mode, Some(HandEyeMode::EyeToHand));
        for (a, b) in pairs.iter().zip(&back) {
            assert!(rotation_error(&a.base_from_flange, &b.base_from_flange) < 1e-9);
            assert!(translation_error(&a.camera_from_target, &b.camera_from_target) < 1e-12);
        }
        let bad = text.replacen("\"quaternion_wxyz\": [\n          0.", "\"quaternion_wxyz\": [\n          3.", 1);
        assert_ne!(bad, text, "the replacement must hit");
        let e = parse_pairs_json(&bad).expect_err("not unit").to_string();
        assert!(e.starts_with("pairs[0].base_from_flange: quaternion_wxyz has norm"), "{e}");
        let e = parse_pairs_json(r#"{"pairs": [{"base_from_flange": {"translation_mm": [0,0,0]}}]}"#)
            .expect_err("missing")
            .to_string();
        assert!(e.contains("camera_from_target"), "{e}");
        let e = parse_pairs_json(r#"{"pairs": [], "pose": 1}"#).expect_err("unknown").to_string();
        assert!(e.contains("unknown field `pose`"), "{e}");
        let no_rotation = r#"{"pairs": [{"base_from_flange": {"translation_mm": [0,0,0]},
            "camera_from_target": {"translation_mm": [0,0,0], "rotation_row_major": [1,0,0,0,1,0,0,0,1]}}]}"#;
        let e = parse_pairs_json(no_rotation).expect_err("no rotation").to_string();
        assert_eq!(e, "pairs[0].base_from_flange: needs quaternion_wxyz or rotation_row_major");
    }

    #[test]
    fn a_reflection_or_a_scaled_matrix_is_not_a_rotation() {
        let p = PoseMm {
            translation_mm: [0.0; 3],
            quaternion_wxyz: None,
            rotation_row_major: Some([1., 0., 0., 0., 1., 0., 0., 0., -1.]),
        };
        assert!(p.to_rigid("x").is_err());
        let p = PoseMm { rotation_row_major: Some([1.1, 0., 0., 0., 1.1, 0., 0., 0., 1.1]), ..p };
        assert!(p.to_rigid("x").expect_err("scaled").to_string().contains("from the nearest rotation"));
    }

    #[test]
    fn the_output_toml_reads_back() {
        let x = rigid([3.1, 0.02, 0.1], [0.6, 0.05, 1.2]);
        let y = rigid([0.0, 0.0, 0.3], [0.01, -0.02, 0.05]);
        let pairs: Vec<PosePair> = [[0.3, 0.0, 0.0], [0.0, 0.4, 0.2], [0.2, -0.3, 1.0], [-0.4, 0.1, -0.7]]
            .iter()
            .enumerate()
            .map(|(k, w)| {
                let base_from_flange = rigid(*w, [0.5, 0.05 * k as f64, 0.4]);
                PosePair { base_from_flange, camera_from_target: x.inverse() * base_from_flange * y }
            })
            .collect();
        let s = calibrate_hand_eye(&pairs, HandEyeMode::EyeToHand, &HandEyeParams::default()).expect("solves");
        let text = hand_eye_toml(&s);
        assert!(text.contains("[base_from_camera]\ntranslation_mm = [600.0000"), "{text}");
        let (mode, back) = parse_hand_eye_toml(&text).expect("parse");
        assert_eq!(mode, HandEyeMode::EyeToHand);
        assert!(rotation_error(&back, &x) < 1e-8 && translation_error(&back, &x) < 1e-9);
        let e = parse_hand_eye_toml(
            &text.replace("transform = \"base_from_camera\"", "transform = \"flange_from_camera\""),
        )
        .expect_err("mismatch");
        assert!(e.to_string().contains("solves base_from_camera"), "{e}");
    }
}
