//! Depth frames: validation, back-projection to an organised cloud, and
//! normals from image neighbours.
//!
//! The frame stays organised (one point per pixel) through bin localisation
//! and segmentation: pixel adjacency is what tells two touching parts apart,
//! and it is free in the image while a k-d tree would have to rediscover it.

use nalgebra::{Point3, Vector3};
use thiserror::Error;

use crate::geometry::camera::Intrinsics;

/// Why a depth frame cannot be used.
#[derive(Debug, Error, Clone, PartialEq)]
pub enum DepthError {
    /// The buffer does not match the intrinsics' image size.
    #[error("depth has {found} pixels, the intrinsics say {width}×{height}")]
    SizeMismatch { found: usize, width: u32, height: u32 },
    /// No pixel has a depth (camera covered, not triggered, all-zero PNG).
    #[error("depth frame is empty: no valid pixel (check the camera and its exposure)")]
    Empty,
    /// A depth value is negative, NaN or infinite.
    #[error("pixel {index} has an invalid depth {value}")]
    Invalid { index: usize, value: f32 },
    /// The typical depth is implausible for a bin under a camera.
    #[error(
        "median depth is {median_m:.4} m, outside {min_m}–{max_m} m: the depth is probably in the wrong unit (check depth_scale: PNG value × depth_scale must be millimetres)"
    )]
    WrongUnit { median_m: f64, min_m: f64, max_m: f64 },
}

/// A depth image in metres along the optical axis; 0 = no measurement.
#[derive(Debug, Clone, PartialEq)]
pub struct DepthFrame {
    pub intrinsics: Intrinsics,
    depth_m: Vec<f32>,
}

impl DepthFrame {
    /// Validates size and values, and that the median depth is between 5 cm
    /// and 10 m (anything else is a unit error, not a bin).
    pub fn try_new(intrinsics: Intrinsics, depth_m: Vec<f32>) -> Result<Self, DepthError> {
        let n = (intrinsics.width * intrinsics.height) as usize;
        if depth_m.len() != n {
            return Err(DepthError::SizeMismatch {
                found: depth_m.len(),
                width: intrinsics.width,
                height: intrinsics.height,
            });
        }
        if let Some((index, &value)) = depth_m.iter().enumerate().find(|(_, d)| !d.is_finite() || **d < 0.0) {
            return Err(DepthError::Invalid { index, value });
        }
        let mut valid: Vec<f32> = depth_m.iter().copied().filter(|&d| d > 0.0).collect();
        if valid.is_empty() {
            return Err(DepthError::Empty);
        }
        let mid = valid.len() / 2;
        let median_m = *valid.select_nth_unstable_by(mid, f32::total_cmp).1 as f64;
        let (min_m, max_m) = (0.05, 10.0);
        if !(min_m..=max_m).contains(&median_m) {
            return Err(DepthError::WrongUnit { median_m, min_m, max_m });
        }
        Ok(Self { intrinsics, depth_m })
    }

    /// From millimetres (BOP depth PNG × depth_scale).
    pub fn from_mm(intrinsics: Intrinsics, depth_mm: &[f32]) -> Result<Self, DepthError> {
        Self::try_new(intrinsics, depth_mm.iter().map(|d| d / 1000.0).collect())
    }

    pub fn width(&self) -> u32 {
        self.intrinsics.width
    }

    pub fn height(&self) -> u32 {
        self.intrinsics.height
    }

    /// Depth at pixel index `i`, metres (0 = missing).
    pub fn depth_at(&self, i: usize) -> f32 {
        self.depth_m[i]
    }

    pub fn depth_m(&self) -> &[f32] {
        &self.depth_m
    }

    /// The camera-frame point of pixel (u, v), if it has a depth.
    pub fn point(&self, u: u32, v: u32) -> Option<Point3<f64>> {
        let z = self.depth_m[(v * self.intrinsics.width + u) as usize];
        (z > 0.0).then(|| self.intrinsics.back_project(u as f64, v as f64, z as f64))
    }

    /// The point of pixel index `i`.
    pub fn point_at(&self, i: usize) -> Option<Point3<f64>> {
        let w = self.intrinsics.width as usize;
        self.point((i % w) as u32, (i / w) as u32)
    }

    /// Unit normals (camera frame, facing the camera) from the cross product
    /// of the horizontal and vertical differences over ±`step` pixels;
    /// `None` where a neighbour is missing or the surface is degenerate.
    pub fn normals(&self, step: u32) -> Vec<Option<Vector3<f64>>> {
        let w = self.intrinsics.width;
        (0..w * self.intrinsics.height).map(|i| self.normal(i % w, i / w, step)).collect()
    }

    /// [`DepthFrame::normals`] at the pixels `mask` marks, `None`
    /// elsewhere: the same values where it computes them, without the cost
    /// of the pixels outside a region of interest.
    pub fn normals_where(&self, mask: &[bool], step: u32) -> Vec<Option<Vector3<f64>>> {
        let w = self.intrinsics.width;
        (0..w * self.intrinsics.height)
            .map(
                |i| if mask.get(i as usize).copied().unwrap_or(false) { self.normal(i % w, i / w, step) } else { None },
            )
            .collect()
    }

    /// The normal of [`DepthFrame::normals`] at one pixel.
    pub fn normal(&self, u: u32, v: u32, step: u32) -> Option<Vector3<f64>> {
        let (w, h) = (self.intrinsics.width, self.intrinsics.height);
        let s = step.max(1);
        if u < s || v < s || u + s >= w || v + s >= h {
            return None;
        }
        let p = self.point(u, v)?;
        let (l, r) = (self.point(u - s, v)?, self.point(u + s, v)?);
        let (t, b) = (self.point(u, v - s)?, self.point(u, v + s)?);
        let n = (r - l).cross(&(b - t)).try_normalize(1e-18)?;
        Some(if n.dot(&p.coords) > 0.0 { -n } else { n })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn k() -> Intrinsics {
        Intrinsics { width: 40, height: 30, fx: 50.0, fy: 50.0, cx: 20.0, cy: 15.0 }
    }

    #[test]
    fn bad_frames_are_named() {
        assert!(matches!(DepthFrame::try_new(k(), vec![0.5; 10]), Err(DepthError::SizeMismatch { .. })));
        assert_eq!(DepthFrame::try_new(k(), vec![0.0; 1200]), Err(DepthError::Empty));
        let mut nan = vec![0.8; 1200];
        nan[7] = f32::NAN;
        assert!(matches!(DepthFrame::try_new(k(), nan), Err(DepthError::Invalid { index: 7, .. })));
        // 800 mm read as metres.
        let e = DepthFrame::try_new(k(), vec![800.0; 1200]).expect_err("unit");
        assert!(e.to_string().contains("depth_scale"), "{e}");
        assert!(DepthFrame::from_mm(k(), &vec![800.0; 1200]).is_ok());
    }

    #[test]
    fn plane_normals_face_the_camera() {
        let f = DepthFrame::try_new(k(), vec![0.8; 1200]).expect("ok");
        let n = f.normals(1);
        let centre = n[15 * 40 + 20].expect("interior normal");
        assert!((centre - Vector3::new(0.0, 0.0, -1.0)).norm() < 1e-9);
        assert!(n[0].is_none(), "border pixels have no normal");
        let mask: Vec<bool> = (0..1200).map(|i| i % 3 == 0).collect();
        let m = f.normals_where(&mask, 1);
        assert!((0..1200).all(|i| m[i] == if mask[i] { n[i] } else { None }));
        let p = f.point(20, 15).expect("valid");
        assert!((p - Point3::new(0.0, 0.0, 0.8)).norm() < 1e-6);
    }
}
