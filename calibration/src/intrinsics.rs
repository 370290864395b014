//! Vendor intrinsics formats parsed from text into the one [`Intrinsics`].
//!
//! The decision: parse OpenCV's YAML dialect by hand rather than pull in a
//! YAML crate (ROBI's flat `key: value` camera files are read by the one
//! parser in `zerobp_bop::robi`, which names the file). OpenCV's
//! FileStorage YAML uses a private tag (`!!opencv-matrix`) that generic YAML
//! parsers reject or mangle; what we need from it is a handful of numbers,
//! and a hand parser can name the line of every problem. Distortion
//! coefficients are returned, not applied: every stage of zerobp assumes a
//! pinhole, so a caller that receives non-zero distortion must undistort the
//! depth or say that it does not.

use std::collections::BTreeMap;

use thiserror::Error;
use zerobp_core::geometry::camera::{Intrinsics, IntrinsicsError};

/// Why an intrinsics text could not be read.
#[derive(Debug, Error, Clone, PartialEq)]
pub enum IntrinsicsFormatError {
    /// A line that is not what the format allows (1-based line number).
    #[error("line {line}: {detail}")]
    Syntax { line: usize, detail: String },
    /// A required key is absent.
    #[error("no '{key}' ({hint})")]
    Missing { key: String, hint: &'static str },
    /// The numbers parse but are not a valid pinhole camera.
    #[error(transparent)]
    Invalid(#[from] IntrinsicsError),
}

/// An OpenCV camera calibration (`camera_matrix`, `distortion_coefficients`).
#[derive(Debug, Clone, PartialEq)]
pub struct OpenCvCamera {
    pub intrinsics: Intrinsics,
    /// `distortion_coefficients` (k1 k2 p1 p2 [k3 …]); empty if absent.
    pub distortion: Vec<f64>,
}

impl OpenCvCamera {
    /// Whether any distortion coefficient is non-zero.
    pub fn is_distorted(&self) -> bool {
        self.distortion.iter().any(|&d| d != 0.0)
    }
}

fn pixel_count(key: &str, (line, v): (usize, f64)) -> Result<u32, IntrinsicsFormatError> {
    if v.fract() == 0.0 && v >= 1.0 && v <= f64::from(u32::MAX) {
        Ok(v as u32)
    } else {
        Err(IntrinsicsFormatError::Syntax { line, detail: format!("{key} must be a pixel count, got {v}") })
    }
}

/// One top-level entry of an OpenCV FileStorage YAML file.
#[derive(Debug)]
enum Entry {
    Scalar {
        line: usize,
        value: f64,
    },
    Matrix {
        line: usize,
        rows: usize,
        cols: usize,
        data: Vec<f64>,
    },
    /// Something we do not read (a string, a nested map).
    Other,
}

/// Parses OpenCV FileStorage YAML as written by `cv::FileStorage` and the
/// OpenCV calibration samples:
///
/// ```yaml
/// %YAML:1.0
/// ---
/// image_width: 1280
/// image_height: 1024
/// camera_matrix: !!opencv-matrix
///    rows: 3
///    cols: 3
///    dt: d
///    data: [ 1083.1, 0., 640., 0., 1083.1, 512., 0., 0., 1. ]
/// distortion_coefficients: !!opencv-matrix
///    rows: 1
///    cols: 5
///    dt: d
///    data: [ 0., 0., 0., 0., 0. ]
/// ```
///
/// The image size is read from `image_width`/`image_height` (or
/// `width`/`height`); `data` lists may span lines.
pub fn parse_opencv_yml(text: &str) -> Result<OpenCvCamera, IntrinsicsFormatError> {
    let entries = opencv_entries(text)?;
    const HINT: &str = "an OpenCV camera file has camera_matrix and image_width/image_height";
    let missing = |key: &str| IntrinsicsFormatError::Missing { key: key.into(), hint: HINT };
    let scalar = |keys: [&str; 2]| -> Result<(usize, f64), IntrinsicsFormatError> {
        keys.iter()
            .find_map(|k| match entries.get(*k) {
                Some(Entry::Scalar { line, value }) => Some((*line, *value)),
                _ => None,
            })
            .ok_or_else(|| missing(keys[0]))
    };
    let width = pixel_count("image_width", scalar(["image_width", "width"])?)?;
    let height = pixel_count("image_height", scalar(["image_height", "height"])?)?;
    let Some(Entry::Matrix { line, rows, cols, data }) = entries.get("camera_matrix") else {
        return Err(missing("camera_matrix"));
    };
    if (*rows, *cols) != (3, 3) || data.len() != 9 {
        return Err(IntrinsicsFormatError::Syntax {
            line: *line,
            detail: format!("camera_matrix must be 3×3 with 9 values, got {rows}×{cols} with {}", data.len()),
        });
    }
    let mut k = [0.0; 9];
    k.copy_from_slice(data);
    let intrinsics = Intrinsics::from_bop_cam_k(&k, width, height)?;
    let distortion = match entries.get("distortion_coefficients") {
        Some(Entry::Matrix { data, .. }) => data.clone(),
        _ => Vec::new(),
    };
    Ok(OpenCvCamera { intrinsics, distortion })
}

fn opencv_entries(text: &str) -> Result<BTreeMap<String, Entry>, IntrinsicsFormatError> {
    let lines: Vec<&str> = text.lines().collect();
    let mut out = BTreeMap::new();
    let mut i = 0;
    while i < lines.len() {
        let raw = lines[i];
        let line = raw.split('#').next().unwrap_or("").trim_end();
        let line_no = i + 1;
        i += 1;
        if line.trim().is_empty() || line.starts_with('%') || line.trim() == "---" {
            continue;
        }
        let syntax = |detail: String| IntrinsicsFormatError::Syntax { line: line_no, detail };
        if line.starts_with(char::is_whitespace) {
            // A nested line of an entry we skip (a map we do not read).
            continue;
        }
        let (key, value) =
            line.split_once(':').ok_or_else(|| syntax(format!("'{}' is not 'key: value'", line.trim())))?;
        let (key, value) = (key.trim().to_string(), value.trim());
        let entry = if value.starts_with("!!opencv-matrix") {
            // Indented fields until the next top-level key.
            let mut fields: BTreeMap<String, String> = BTreeMap::new();
            let mut current: Option<String> = None;
            while i < lines.len() && (lines[i].starts_with(char::is_whitespace) || lines[i].trim().is_empty()) {
                let l = lines[i].split('#').next().unwrap_or("").trim();
                i += 1;
                if l.is_empty() {
                    continue;
                }
                match (l.split_once(':'), &current) {
                    // A continuation of a multi-line `data: [ … ]`.
                    (_, Some(open)) => {
                        if let Some(v) = fields.get_mut(open) {
                            v.push(' ');
                            v.push_str(l);
                        }
                    }
                    (Some((k, v)), None) => {
                        fields.insert(k.trim().to_string(), v.trim().to_string());
                    }
                    (None, None) => return Err(syntax(format!("{key}: '{l}' is not 'field: value'"))),
                }
                current = fields.iter().find(|(_, v)| v.starts_with('[') && !v.contains(']')).map(|(k, _)| k.clone());
            }
            let number = |f: &str| -> Result<usize, IntrinsicsFormatError> {
                fields
                    .get(f)
                    .and_then(|v| v.parse().ok())
                    .ok_or_else(|| syntax(format!("{key}: no integer '{f}' field")))
            };
            let (rows, cols) = (number("rows")?, number("cols")?);
            let data_text = fields.get("data").ok_or_else(|| syntax(format!("{key}: no 'data' field")))?;
            let inner = data_text
                .trim()
                .strip_prefix('[')
                .and_then(|s| s.strip_suffix(']'))
                .ok_or_else(|| syntax(format!("{key}: data must be a [ … ] list")))?;
            let data = inner
                .split(',')
                .map(str::trim)
                .filter(|s| !s.is_empty())
                .map(|s| s.parse::<f64>().map_err(|_| syntax(format!("{key}: '{s}' in data is not a number"))))
                .collect::<Result<Vec<f64>, _>>()?;
            if data.len() != rows * cols {
                return Err(syntax(format!(
                    "{key}: {rows}×{cols} needs {} values, data has {}",
                    rows * cols,
                    data.len()
                )));
            }
            Entry::Matrix { line: line_no, rows, cols, data }
        } else {
            match value.parse::<f64>() {
                Ok(v) => Entry::Scalar { line: line_no, value: v },
                Err(_) => Entry::Other,
            }
        };
        if out.insert(key.clone(), entry).is_some() {
            return Err(syntax(format!("{key} is given twice")));
        }
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    const OPENCV: &str = "%YAML:1.0\n---\ncalibration_time: \"Sun 13 Dec 2026\"\nimage_width: 1280\n\
        image_height: 1024\ncamera_matrix: !!opencv-matrix\n   rows: 3\n   cols: 3\n   dt: d\n\
        \x20  data: [ 1.0830970000000000e+03, 0., 640., 0.,\n       1083.097, 512., 0., 0., 1. ]\n\
        distortion_coefficients: !!opencv-matrix\n   rows: 1\n   cols: 5\n   dt: d\n   data: [ 0., 0., 0., 0., 0. ]\n\
        avg_reprojection_error: 0.21\n";

    #[test]
    fn opencv_yml() {
        let c = parse_opencv_yml(OPENCV).expect("parse");
        let k = c.intrinsics;
        assert_eq!((k.width, k.height), (1280, 1024));
        assert!((k.fx - 1083.097).abs() < 1e-9 && (k.fy - 1083.097).abs() < 1e-9);
        assert_eq!((k.cx, k.cy), (640.0, 512.0));
        assert_eq!(c.distortion, vec![0.0; 5]);
        assert!(!c.is_distorted());
        // Same camera as BOP's cam_K.
        assert_eq!(Intrinsics::from_bop_cam_k(&k.cam_k(), 1280, 1024), Ok(k));

        let e = parse_opencv_yml(&OPENCV.replace("0., 0., 1. ]", "0., 0. ]")).expect_err("short");
        assert!(e.to_string().contains("3×3 needs 9 values, data has 8"), "{e}");
        let e = parse_opencv_yml(&OPENCV.replace("image_width", "iw")).expect_err("no size");
        assert!(e.to_string().contains("no 'image_width'"), "{e}");
        let skewed = OPENCV.replace("data: [ 1.0830970000000000e+03, 0.,", "data: [ 1083.097, 2.0,");
        assert!(matches!(parse_opencv_yml(&skewed), Err(IntrinsicsFormatError::Invalid(_))));
        let e = parse_opencv_yml(&OPENCV.replace("   rows: 3\n", "")).expect_err("no rows");
        assert!(e.to_string().contains("camera_matrix: no integer 'rows'"), "{e}");
        let distorted = OPENCV.replace("data: [ 0., 0., 0., 0., 0. ]", "data: [ -0.1, 0.01, 0., 0., 0. ]");
        assert!(parse_opencv_yml(&distorted).expect("parse").is_distorted());
    }
}
