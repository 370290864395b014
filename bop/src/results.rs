//! BOP result files: one CSV line per pose estimate,
//! `scene_id,im_id,obj_id,score,R,t,time`, R nine row-major values and t
//! three values in mm (space-separated), time in seconds for the whole image
//! or −1 when unknown.
//!
//! The reader is strict and line-numbered: a results file is the output of
//! the method under test, and a silently skipped line would be a silently
//! changed score. A rotation that is not (close to) orthonormal with
//! determinant +1 is an error rather than something to project quietly;
//! the 1e-2 tolerance accepts the rounding of values printed with a few
//! digits and nothing more.

use std::fmt::Write as _;
use std::path::Path;

use nalgebra::Matrix3;
use zerobp_core::geometry::transform::{Rigid3, from_bop, to_bop};

use crate::error::BopError;
use crate::io::{read_bytes, write_durable};

/// The header line bop_toolkit writes and expects.
pub const RESULTS_HEADER: &str = "scene_id,im_id,obj_id,score,R,t,time";

/// Largest |RᵀR − I| entry accepted for a rotation read from a file.
const ORTHONORMAL_TOLERANCE: f64 = 1e-2;

/// One line of a result CSV, in the file's units.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PoseEstimate {
    pub scene_id: u32,
    pub im_id: u32,
    pub obj_id: u32,
    pub score: f64,
    /// Row-major rotation of `camera_from_model`.
    pub r: [f64; 9],
    /// Translation of `camera_from_model`, mm.
    pub t_mm: [f64; 3],
    /// Seconds spent on the whole image; negative (−1) = unknown.
    pub time_s: f64,
}

impl PoseEstimate {
    /// From `camera_from_model` in metres.
    pub fn from_camera_from_model(
        scene_id: u32,
        im_id: u32,
        obj_id: u32,
        score: f64,
        camera_from_model: &Rigid3,
        time_s: f64,
    ) -> Self {
        let (r, t_mm) = to_bop(camera_from_model);
        Self { scene_id, im_id, obj_id, score, r, t_mm, time_s }
    }

    /// `camera_from_model` in metres; `None` unless the rotation is proper
    /// (never for a line read by [`read_results_csv`]).
    pub fn camera_from_model(&self) -> Option<Rigid3> {
        if !self.t_mm.iter().all(|v| v.is_finite()) {
            return None;
        }
        from_bop(&self.r, &self.t_mm)
    }

    /// The time if known.
    pub fn time(&self) -> Option<f64> {
        (self.time_s >= 0.0).then_some(self.time_s)
    }
}

/// Reads a result CSV (header line optional, as in bop_toolkit).
pub fn read_results_csv(path: &Path) -> Result<Vec<PoseEstimate>, BopError> {
    let bytes = read_bytes(path, "BOP results CSV")?;
    let text = std::str::from_utf8(&bytes).map_err(|e| BopError::Syntax {
        path: path.to_owned(),
        line: bytes[..e.valid_up_to()].iter().filter(|&&b| b == b'\n').count() + 1,
        detail: "not UTF-8 text".into(),
    })?;
    parse_results_csv(path, text)
}

/// Parses the text of a result CSV; `path` is only used in messages.
pub fn parse_results_csv(path: &Path, text: &str) -> Result<Vec<PoseEstimate>, BopError> {
    let text = text.strip_prefix('\u{feff}').unwrap_or(text);
    let mut out = Vec::new();
    for (i, line) in text.lines().enumerate() {
        let line = line.trim();
        if line.is_empty() || (i == 0 && line.replace(' ', "") == RESULTS_HEADER) {
            continue;
        }
        let syntax = |detail: String| BopError::Syntax { path: path.to_owned(), line: i + 1, detail };
        out.push(parse_line(line).map_err(syntax)?);
    }
    Ok(out)
}

fn parse_line(line: &str) -> Result<PoseEstimate, String> {
    let fields: Vec<&str> = line.split(',').map(str::trim).collect();
    if fields.len() != 7 {
        return Err(format!("{} fields, expected 7 ({RESULTS_HEADER})", fields.len()));
    }
    let id = |k: usize, name: &str| {
        fields[k].parse::<u32>().map_err(|_| format!("{name} '{}' is not a non-negative integer", fields[k]))
    };
    let number = |text: &str, name: &str| -> Result<f64, String> {
        let v: f64 = text.parse().map_err(|_| format!("{name} '{text}' is not a number"))?;
        if v.is_finite() { Ok(v) } else { Err(format!("{name} is {v}")) }
    };
    let numbers = |k: usize, name: &str, n: usize| -> Result<Vec<f64>, String> {
        let v: Vec<f64> = fields[k].split_whitespace().map(|s| number(s, name)).collect::<Result<_, _>>()?;
        if v.len() == n { Ok(v) } else { Err(format!("{name} has {} values, expected {n}", v.len())) }
    };
    let (scene_id, im_id, obj_id) = (id(0, "scene_id")?, id(1, "im_id")?, id(2, "obj_id")?);
    let score = number(fields[3], "score")?;
    let mut r = [0.0; 9];
    r.copy_from_slice(&numbers(4, "R", 9)?);
    let mut t_mm = [0.0; 3];
    t_mm.copy_from_slice(&numbers(5, "t", 3)?);
    let time_s = number(fields[6], "time")?;
    let m = Matrix3::from_row_slice(&r);
    let drift = (m.transpose() * m - Matrix3::identity()).abs().max();
    if drift > ORTHONORMAL_TOLERANCE {
        return Err(format!("R is not a rotation (max |RᵀR − I| = {drift:.3})"));
    }
    if m.determinant() <= 0.0 {
        return Err("R is a reflection (det < 0), not a rotation".into());
    }
    Ok(PoseEstimate { scene_id, im_id, obj_id, score, r, t_mm, time_s })
}

/// The CSV text of `estimates`, header first; numbers are written with
/// the shortest representation that reads back exactly.
pub fn format_results_csv(estimates: &[PoseEstimate]) -> String {
    let mut s = format!("{RESULTS_HEADER}\n");
    for e in estimates {
        let join = |v: &[f64]| v.iter().map(|x| x.to_string()).collect::<Vec<_>>().join(" ");
        // Writing into a String cannot fail.
        let _ = writeln!(
            s,
            "{},{},{},{},{},{},{}",
            e.scene_id,
            e.im_id,
            e.obj_id,
            e.score,
            join(&e.r),
            join(&e.t_mm),
            e.time_s
        );
    }
    s
}

/// Writes a result CSV atomically; refuses non-finite numbers, which no
/// reader would accept.
pub fn write_results_csv(path: &Path, estimates: &[PoseEstimate]) -> Result<(), BopError> {
    if let Some((k, _)) = estimates.iter().enumerate().find(|(_, e)| {
        !(e.score.is_finite()
            && e.time_s.is_finite()
            && e.r.iter().all(|v| v.is_finite())
            && e.t_mm.iter().all(|v| v.is_finite()))
    }) {
        return Err(BopError::Invalid {
            path: path.to_owned(),
            detail: format!("estimate {k} has a non-finite score, pose or time"),
        });
    }
    write_durable(path, format_results_csv(estimates).as_bytes())
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::{Translation3, UnitQuaternion};

    fn sample() -> Vec<PoseEstimate> {
        let p =
            Rigid3::from_parts(Translation3::new(0.01, -0.2, 0.75), UnitQuaternion::from_euler_angles(0.3, -0.2, 1.1));
        vec![
            PoseEstimate::from_camera_from_model(1, 0, 3, 0.875, &p, 0.25),
            PoseEstimate::from_camera_from_model(1, 0, 3, 0.5, &(Rigid3::translation(0.0, 0.0, 0.001) * p), 0.25),
            PoseEstimate::from_camera_from_model(12, 7, 1, -3.0, &Rigid3::identity(), -1.0),
        ]
    }

    #[test]
    fn round_trip_is_exact() {
        let dir = tempfile::tempdir().expect("tempdir");
        let path = dir.path().join("r.csv");
        write_results_csv(&path, &sample()).expect("write");
        let back = read_results_csv(&path).expect("read");
        assert_eq!(back, sample());
        assert_eq!(back[2].time(), None);
        assert_eq!(back[0].time(), Some(0.25));
        let p = back[0].camera_from_model().expect("proper");
        assert!((p.translation.vector.z - 0.75).abs() < 1e-12);
        let text = std::fs::read_to_string(&path).expect("read");
        assert!(text.starts_with("scene_id,im_id,obj_id,score,R,t,time\n1,0,3,0.875,"), "{text}");
        assert!(text.contains("\n12,7,1,-3,1 0 0 0 1 0 0 0 1,0 0 0,-1\n"), "{text}");
    }

    #[test]
    fn bop_toolkit_style_input() {
        // No header, CRLF, a BOM, blank lines, 6-digit rounding.
        let text = "\u{feff}5,3,2,0.9,0.707107 -0.707107 0 0.707107 0.707107 0 0 0 1,10.5 -2 800,1.25\r\n\r\n\
                    5,4,2,0.8,1 0 0 0 1 0 0 0 1,0 0 500,-1\r\n";
        let r = parse_results_csv(Path::new("x.csv"), text).expect("parse");
        assert_eq!(r.len(), 2);
        assert_eq!((r[0].scene_id, r[0].im_id, r[0].obj_id), (5, 3, 2));
        assert_eq!(r[0].t_mm, [10.5, -2.0, 800.0]);
        let p = r[0].camera_from_model().expect("rotation");
        assert!((p.rotation.angle() - std::f64::consts::FRAC_PI_4).abs() < 1e-5);
        assert!(parse_results_csv(Path::new("x.csv"), "").expect("empty").is_empty());
    }

    #[test]
    fn errors_have_line_numbers() {
        let check = |body: &str, needle: &str| {
            let text = format!("{RESULTS_HEADER}\n1,0,1,0.5,1 0 0 0 1 0 0 0 1,0 0 0,-1\n{body}\n");
            let e = parse_results_csv(Path::new("res.csv"), &text).expect_err(needle).to_string();
            assert!(e.starts_with("res.csv:3: ") && e.contains(needle), "'{e}' lacks '{needle}'");
        };
        check("1,0,1,0.5,1 0 0 0 1 0 0 0 1,0 0 0", "6 fields, expected 7");
        check("1,0,1,0.5,1 0 0 0 1 0 0 0,0 0 0,-1", "R has 8 values");
        check("1,0,1,0.5,1 0 0 0 1 0 0 0 1,0 0,-1", "t has 2 values");
        check("a,0,1,0.5,1 0 0 0 1 0 0 0 1,0 0 0,-1", "scene_id 'a'");
        check("1,-2,1,0.5,1 0 0 0 1 0 0 0 1,0 0 0,-1", "im_id '-2'");
        check("1,0,1,nan,1 0 0 0 1 0 0 0 1,0 0 0,-1", "score is NaN");
        check("1,0,1,0.5,1 0 0 0 1 0 0 0 1,0 0 inf,-1", "t is inf");
        check("1,0,1,0.5,2 0 0 0 1 0 0 0 1,0 0 0,-1", "R is not a rotation");
        check("1,0,1,0.5,1 0 0 0 1 0 0 0 -1,0 0 0,-1", "reflection");
        check("1,0,1,0.5,1 0 0 0 1 0 0 0 1,0 0 0,soon", "time 'soon'");
        let dir = tempfile::tempdir().expect("tempdir");
        let e = read_results_csv(&dir.path().join("none.csv")).expect_err("missing").to_string();
        assert!(e.contains("none.csv is missing"), "{e}");
        let path = dir.path().join("bin.csv");
        std::fs::write(&path, b"scene_id\n\xff\xfe").expect("write");
        assert!(read_results_csv(&path).expect_err("binary").to_string().contains("bin.csv:2: not UTF-8"));
    }

    #[test]
    fn writer_refuses_non_finite() {
        let dir = tempfile::tempdir().expect("tempdir");
        let mut bad = sample();
        bad[1].t_mm[0] = f64::NAN;
        let e = write_results_csv(&dir.path().join("r.csv"), &bad).expect_err("nan").to_string();
        assert!(e.contains("estimate 1"), "{e}");
        assert!(!dir.path().join("r.csv").exists());
    }
}
