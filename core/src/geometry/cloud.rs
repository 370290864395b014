//! Point-cloud primitives: voxel-grid subsampling, PCA normals oriented to a
//! viewpoint, farthest-point sampling.
//!
//! Every function here is deterministic for a given input order (no hash-map
//! iteration order leaks into the output), because these operations build the
//! cached model artifacts and the KPConv index lists that Python must
//! reproduce exactly.

use std::collections::HashMap;

use nalgebra::{Matrix3, Point3, Vector3};
use thiserror::Error;

use crate::geometry::spatial::KdTree3;

/// Why a cloud operation could not run.
#[derive(Debug, Error, Clone, PartialEq)]
pub enum CloudError {
    /// A voxel or radius parameter is zero, negative or not finite.
    #[error("{name} must be a positive finite length, got {value}")]
    InvalidLength { name: &'static str, value: f64 },
    /// Normal estimation needs at least three neighbours.
    #[error("normal estimation needs k ≥ 3 neighbours, got {k}")]
    TooFewNeighbours { k: usize },
}

/// Result of [`voxel_subsample`].
#[derive(Debug, Clone, PartialEq)]
pub struct VoxelSubsample {
    /// Barycentre of the input points in each occupied voxel (metres), in the
    /// order voxels were first touched while scanning the input.
    pub points: Vec<Point3<f64>>,
    /// For every input point, the index of its output point.
    pub assignment: Vec<u32>,
}

/// Voxel-grid subsampling: one barycentre per occupied cubic voxel of edge
/// `voxel_m`, as KPConv's `grid_subsampling` does. Non-finite input points are
/// dropped (their assignment is `u32::MAX`).
pub fn voxel_subsample(points: &[Point3<f64>], voxel_m: f64) -> Result<VoxelSubsample, CloudError> {
    check_length("voxel_m", voxel_m)?;
    let inv = 1.0 / voxel_m;
    let mut index_of: HashMap<(i64, i64, i64), u32> = HashMap::with_capacity(points.len() / 4 + 1);
    let mut sums: Vec<(Vector3<f64>, u32)> = Vec::new();
    let mut assignment = Vec::with_capacity(points.len());
    for p in points {
        if !p.coords.iter().all(|v| v.is_finite()) {
            assignment.push(u32::MAX);
            continue;
        }
        let key = ((p.x * inv).floor() as i64, (p.y * inv).floor() as i64, (p.z * inv).floor() as i64);
        let next = sums.len() as u32;
        let idx = *index_of.entry(key).or_insert(next);
        if idx == next {
            sums.push((Vector3::zeros(), 0));
        }
        let s = &mut sums[idx as usize];
        s.0 += p.coords;
        s.1 += 1;
        assignment.push(idx);
    }
    let points = sums.into_iter().map(|(s, n)| Point3::from(s / n as f64)).collect();
    Ok(VoxelSubsample { points, assignment })
}

/// Unit normals by PCA over the `k` nearest neighbours of each point, each
/// flipped to face `viewpoint` (the camera centre for scene clouds).
///
/// `points`: N×3 in any frame, metres; `viewpoint` in the same frame. A point
/// whose neighbourhood is degenerate (all neighbours coincident) gets the
/// direction to the viewpoint, so the output always holds N unit vectors.
pub fn normals_pca(points: &[Point3<f64>], k: usize, viewpoint: &Point3<f64>) -> Result<Vec<Vector3<f64>>, CloudError> {
    if k < 3 {
        return Err(CloudError::TooFewNeighbours { k });
    }
    let tree = KdTree3::new(points);
    Ok(points
        .iter()
        .map(|p| {
            let neighbours = tree.knn(p, k);
            let to_view = (viewpoint - p).try_normalize(0.0).unwrap_or_else(Vector3::z);
            let n = pca_normal(neighbours.iter().map(|nb| &points[nb.index])).unwrap_or(to_view);
            if n.dot(&to_view) < 0.0 { -n } else { n }
        })
        .collect())
}

/// Direction of least variance of a point set, or `None` when it has fewer
/// than 3 points or no spread at all.
pub fn pca_normal<'a>(points: impl Iterator<Item = &'a Point3<f64>> + Clone) -> Option<Vector3<f64>> {
    let (_, cov, n) = scatter(points);
    if n < 3 {
        return None;
    }
    if cov.trace() <= f64::EPSILON * 1e-6 {
        return None;
    }
    let eig = cov.symmetric_eigen();
    let (mut best, mut best_val) = (0, f64::INFINITY);
    for i in 0..3 {
        if eig.eigenvalues[i] < best_val {
            best_val = eig.eigenvalues[i];
            best = i;
        }
    }
    eig.eigenvectors.column(best).into_owned().try_normalize(0.0)
}

/// The mean of `points`, their scatter matrix about it (Σ ddᵀ, not divided
/// by the count: its eigenvectors are the principal axes) and their count.
pub fn scatter<'a>(points: impl Iterator<Item = &'a Point3<f64>> + Clone) -> (Point3<f64>, Matrix3<f64>, usize) {
    let mut n = 0usize;
    let mut mean = Vector3::zeros();
    for p in points.clone() {
        mean += p.coords;
        n += 1;
    }
    mean /= n.max(1) as f64;
    let mut cov = Matrix3::zeros();
    for p in points {
        let d = p.coords - mean;
        cov += d * d.transpose();
    }
    (Point3::from(mean), cov, n)
}

/// Farthest-point sampling: `count` indices into `points`, starting at
/// `start` and each next one the point farthest from those chosen so far.
/// O(N·count). Returns all indices (in FPS order) when `count ≥ N`.
pub fn farthest_point_sample(points: &[Point3<f64>], count: usize, start: usize) -> Vec<usize> {
    let n = points.len();
    if n == 0 || count == 0 {
        return Vec::new();
    }
    let count = count.min(n);
    let mut chosen = Vec::with_capacity(count);
    let mut dist2 = vec![f64::INFINITY; n];
    let mut current = start.min(n - 1);
    for _ in 0..count {
        chosen.push(current);
        let c = points[current];
        let mut far = (0usize, -1.0f64);
        for (i, p) in points.iter().enumerate() {
            let d = (p - c).norm_squared();
            if d < dist2[i] {
                dist2[i] = d;
            }
            if dist2[i] > far.1 {
                far = (i, dist2[i]);
            }
        }
        current = far.0;
    }
    chosen
}

pub(crate) fn check_length(name: &'static str, value: f64) -> Result<(), CloudError> {
    if value.is_finite() && value > 0.0 { Ok(()) } else { Err(CloudError::InvalidLength { name, value }) }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::rng::SplitMix64;

    #[test]
    fn voxel_barycentres_and_assignment() {
        let pts = vec![
            Point3::new(0.01, 0.01, 0.01),
            Point3::new(0.03, 0.03, 0.03),
            Point3::new(0.15, 0.0, 0.0),
            Point3::new(f64::NAN, 0.0, 0.0),
        ];
        let v = voxel_subsample(&pts, 0.1).expect("valid voxel");
        assert_eq!(v.points.len(), 2);
        assert!((v.points[0] - Point3::new(0.02, 0.02, 0.02)).norm() < 1e-12);
        assert_eq!(v.assignment, vec![0, 0, 1, u32::MAX]);
        assert!(voxel_subsample(&pts, 0.0).is_err());
        assert!(voxel_subsample(&pts, f64::NAN).is_err());
    }

    #[test]
    fn voxel_output_has_one_point_per_voxel() {
        let mut r = SplitMix64::new(5);
        let pts: Vec<_> = (0..20_000).map(|_| Point3::new(r.next_f64(), r.next_f64(), r.next_f64())).collect();
        let v = voxel_subsample(&pts, 0.1).expect("valid voxel");
        assert_eq!(v.points.len(), 1000);
        assert!(voxel_subsample(&pts, 0.1).expect("valid") == v, "deterministic");
    }

    #[test]
    fn plane_normals_face_the_viewpoint() {
        let mut r = SplitMix64::new(9);
        let pts: Vec<_> = (0..500).map(|_| Point3::new(r.next_f64(), r.next_f64(), 0.0)).collect();
        let up = normals_pca(&pts, 10, &Point3::new(0.5, 0.5, 1.0)).expect("k ok");
        assert!(up.iter().all(|n| (n - Vector3::z()).norm() < 1e-9));
        let down = normals_pca(&pts, 10, &Point3::new(0.5, 0.5, -1.0)).expect("k ok");
        assert!(down.iter().all(|n| (n + Vector3::z()).norm() < 1e-9));
        assert!(normals_pca(&pts, 2, &Point3::origin()).is_err());
    }

    #[test]
    fn fps_spreads_out() {
        let pts: Vec<_> = (0..=10).map(|i| Point3::new(i as f64, 0.0, 0.0)).collect();
        let idx = farthest_point_sample(&pts, 3, 0);
        assert_eq!(idx, vec![0, 10, 5]);
        assert_eq!(farthest_point_sample(&pts, 100, 0).len(), 11);
        assert!(farthest_point_sample(&[], 3, 0).is_empty());
    }
}
