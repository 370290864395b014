//! Pinhole camera intrinsics: projection and back-projection.
//!
//! The one camera model every stage shares (renderer, bin localisation,
//! segmentation, verification, overlays). It lives in the pure core so those
//! stages need nothing else; vendor file formats are parsed into it by
//! `zerobp-calibration`.

use nalgebra::{Matrix3, Point2, Point3};
use serde::{Deserialize, Serialize};
use thiserror::Error;

/// Why intrinsics are invalid.
#[derive(Debug, Error, Clone, PartialEq)]
pub enum IntrinsicsError {
    /// Focal lengths must be positive and finite.
    #[error("focal lengths must be positive and finite (fx = {fx}, fy = {fy})")]
    BadFocal { fx: f64, fy: f64 },
    /// The principal point must be finite.
    #[error("principal point must be finite (cx = {cx}, cy = {cy})")]
    BadPrincipalPoint { cx: f64, cy: f64 },
    /// The image must have a size.
    #[error("image size must be positive ({width}×{height})")]
    BadSize { width: u32, height: u32 },
    /// A 3×3 camera matrix whose bottom row is not (0, 0, 1) or with skew.
    #[error("camera matrix is not a pinhole K: {0}")]
    NotPinhole(String),
}

/// Pinhole intrinsics of a depth camera; pixel units, image `width×height`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Intrinsics {
    pub width: u32,
    pub height: u32,
    pub fx: f64,
    pub fy: f64,
    pub cx: f64,
    pub cy: f64,
}

impl Intrinsics {
    /// Validated constructor.
    pub fn try_new(width: u32, height: u32, fx: f64, fy: f64, cx: f64, cy: f64) -> Result<Self, IntrinsicsError> {
        if width == 0 || height == 0 {
            return Err(IntrinsicsError::BadSize { width, height });
        }
        if !(fx.is_finite() && fy.is_finite() && fx > 0.0 && fy > 0.0) {
            return Err(IntrinsicsError::BadFocal { fx, fy });
        }
        if !(cx.is_finite() && cy.is_finite()) {
            return Err(IntrinsicsError::BadPrincipalPoint { cx, cy });
        }
        Ok(Self { width, height, fx, fy, cx, cy })
    }

    /// From BOP's `cam_K` (row-major 3×3) and an image size.
    pub fn from_bop_cam_k(cam_k: &[f64; 9], width: u32, height: u32) -> Result<Self, IntrinsicsError> {
        let k = Matrix3::from_row_slice(cam_k);
        if k[(1, 0)] != 0.0 || k[(2, 0)] != 0.0 || k[(2, 1)] != 0.0 || (k[(2, 2)] - 1.0).abs() > 1e-9 {
            return Err(IntrinsicsError::NotPinhole(format!("{cam_k:?}")));
        }
        if k[(0, 1)].abs() > 1e-9 {
            return Err(IntrinsicsError::NotPinhole(format!("skew {} is not supported", k[(0, 1)])));
        }
        Self::try_new(width, height, k[(0, 0)], k[(1, 1)], k[(0, 2)], k[(1, 2)])
    }

    /// ROBI's Ensenso N35 depth camera (the default of `zerobp synth`).
    pub fn ensenso_n35() -> Self {
        Self { width: 1280, height: 1024, fx: 1083.097, fy: 1083.097, cx: 379.33, cy: 509.44 }
    }

    /// BOP's row-major `cam_K`.
    pub fn cam_k(&self) -> [f64; 9] {
        [self.fx, 0.0, self.cx, 0.0, self.fy, self.cy, 0.0, 0.0, 1.0]
    }

    /// Pixel of a point in the camera frame (metres, z forward), if in front.
    pub fn project(&self, p_in_camera: &Point3<f64>) -> Option<Point2<f64>> {
        (p_in_camera.z > 0.0).then(|| {
            Point2::new(
                self.fx * p_in_camera.x / p_in_camera.z + self.cx,
                self.fy * p_in_camera.y / p_in_camera.z + self.cy,
            )
        })
    }

    /// The camera-frame point at pixel (u, v) with depth `z_m` along the axis.
    pub fn back_project(&self, u: f64, v: f64, z_m: f64) -> Point3<f64> {
        Point3::new((u - self.cx) * z_m / self.fx, (v - self.cy) * z_m / self.fy, z_m)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn projection_round_trip() {
        let k = Intrinsics::ensenso_n35();
        let p = Point3::new(0.05, -0.02, 0.8);
        let px = k.project(&p).expect("in front");
        let back = k.back_project(px.x, px.y, p.z);
        assert!((back - p).norm() < 1e-12);
        assert!(k.project(&Point3::new(0.0, 0.0, -1.0)).is_none());
    }

    #[test]
    fn bop_cam_k() {
        let k = Intrinsics::ensenso_n35();
        assert_eq!(Intrinsics::from_bop_cam_k(&k.cam_k(), 1280, 1024), Ok(k));
        let mut skewed = k.cam_k();
        skewed[1] = 0.5;
        assert!(Intrinsics::from_bop_cam_k(&skewed, 1280, 1024).is_err());
        assert!(Intrinsics::try_new(0, 10, 1.0, 1.0, 0.0, 0.0).is_err());
        assert!(Intrinsics::try_new(10, 10, -1.0, 1.0, 0.0, 0.0).is_err());
        assert!(Intrinsics::try_new(10, 10, 1.0, 1.0, f64::NAN, 0.0).is_err());
    }
}
