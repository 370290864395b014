//! Planes: least-squares fit and seeded RANSAC, for the bin floor and walls.

use nalgebra::{Point3, Unit, Vector3};
use serde::{Deserialize, Serialize};
use thiserror::Error;

use crate::rng::SplitMix64;

/// A plane `normal · p = offset` with a unit normal (metres).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Plane {
    pub normal: Vector3<f64>,
    pub offset: f64,
}

impl Plane {
    /// Signed distance of `p` (positive on the normal's side), metres.
    pub fn signed_distance(&self, p: &Point3<f64>) -> f64 {
        self.normal.dot(&p.coords) - self.offset
    }

    /// The same plane with the normal flipped to face `viewpoint`.
    pub fn facing(self, viewpoint: &Point3<f64>) -> Self {
        if self.signed_distance(viewpoint) < 0.0 { Self { normal: -self.normal, offset: -self.offset } } else { self }
    }

    /// Through three points, if they are not collinear.
    pub fn through(a: &Point3<f64>, b: &Point3<f64>, c: &Point3<f64>) -> Option<Self> {
        let n = Unit::try_new((b - a).cross(&(c - a)), 1e-12)?.into_inner();
        Some(Self { normal: n, offset: n.dot(&a.coords) })
    }

    /// Least-squares plane (PCA) of at least three non-collinear points.
    pub fn fit(points: &[Point3<f64>]) -> Option<Self> {
        let n = crate::geometry::cloud::pca_normal(points.iter())?;
        let c = points.iter().fold(Vector3::zeros(), |s, p| s + p.coords) / points.len() as f64;
        Some(Self { normal: n, offset: n.dot(&c) })
    }
}

/// Why no plane was found.
#[derive(Debug, Error, Clone, PartialEq)]
pub enum PlaneError {
    #[error("{found} points, at least {required} needed")]
    TooFewPoints { found: usize, required: usize },
    #[error("no plane with at least {required} inliers within {threshold_m} m (best had {best})")]
    NoConsensus { best: usize, required: usize, threshold_m: f64 },
}

/// RANSAC settings.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct RansacParams {
    pub iterations: usize,
    /// Inlier distance, metres.
    pub threshold_m: f64,
    pub min_inliers: usize,
    /// Only planes whose normal is within this angle of `axis` (if given).
    pub max_tilt_rad: f64,
    pub seed: u64,
}

/// The plane with the most inliers (refined by least squares on them) and
/// the inlier indices. With `axis`, planes tilted more than `max_tilt_rad`
/// from it are not considered.
pub fn ransac_plane(
    points: &[Point3<f64>],
    axis: Option<&Vector3<f64>>,
    params: &RansacParams,
) -> Result<(Plane, Vec<usize>), PlaneError> {
    if points.len() < 3 {
        return Err(PlaneError::TooFewPoints { found: points.len(), required: 3 });
    }
    let mut rng = SplitMix64::new(params.seed);
    let cos_tilt = params.max_tilt_rad.cos();
    let mut best: Option<(Plane, usize)> = None;
    for _ in 0..params.iterations {
        let (a, b, c) = (rng.below(points.len()), rng.below(points.len()), rng.below(points.len()));
        let Some(plane) = Plane::through(&points[a], &points[b], &points[c]) else { continue };
        if axis.is_some_and(|ax| plane.normal.dot(ax).abs() < cos_tilt) {
            continue;
        }
        let count = points.iter().filter(|p| plane.signed_distance(p).abs() <= params.threshold_m).count();
        if best.is_none_or(|(_, n)| count > n) {
            best = Some((plane, count));
        }
    }
    let best_count = best.map_or(0, |(_, n)| n);
    let Some((plane, _)) = best.filter(|&(_, n)| n >= params.min_inliers.max(3)) else {
        return Err(PlaneError::NoConsensus {
            best: best_count,
            required: params.min_inliers,
            threshold_m: params.threshold_m,
        });
    };
    let inliers: Vec<usize> =
        (0..points.len()).filter(|&i| plane.signed_distance(&points[i]).abs() <= params.threshold_m).collect();
    let subset: Vec<Point3<f64>> = inliers.iter().map(|&i| points[i]).collect();
    let refined = Plane::fit(&subset).map_or(plane, |p| {
        if p.normal.dot(&plane.normal) < 0.0 { Plane { normal: -p.normal, offset: -p.offset } } else { p }
    });
    let inliers =
        (0..points.len()).filter(|&i| refined.signed_distance(&points[i]).abs() <= params.threshold_m).collect();
    Ok((refined, inliers))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn finds_a_floor_among_clutter() {
        let mut rng = SplitMix64::new(1);
        let mut pts = Vec::new();
        for _ in 0..600 {
            pts.push(Point3::new(rng.next_f64(), rng.next_f64(), 0.8 + 0.0005 * rng.normal()));
        }
        for _ in 0..400 {
            pts.push(Point3::new(rng.next_f64(), rng.next_f64(), 0.5 + 0.2 * rng.next_f64()));
        }
        let params = RansacParams { iterations: 200, threshold_m: 0.002, min_inliers: 100, max_tilt_rad: 0.5, seed: 3 };
        let (plane, inliers) = ransac_plane(&pts, Some(&Vector3::z()), &params).expect("floor");
        assert!(plane.normal.z.abs() > 0.999);
        assert!((plane.offset.abs() - 0.8).abs() < 0.001);
        assert!(inliers.len() >= 590 && inliers.iter().all(|&i| i < 600 || pts[i].z > 0.79));
        let facing = plane.facing(&Point3::origin());
        assert!(facing.signed_distance(&Point3::origin()) > 0.0);
        assert!(ransac_plane(&pts[..2], None, &params).is_err());
        let strict = RansacParams { min_inliers: 900, ..params };
        assert!(matches!(ransac_plane(&pts, None, &strict), Err(PlaneError::NoConsensus { .. })));
    }
}
