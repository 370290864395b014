//! Weighted Kabsch / Procrustes (WSVD): the least-squares rigid transform
//! between weighted point pairs, used for the initial pose, after every
//! position-aware layer, and by hypothesis-and-verify.
//!
//! Degenerate input is an `Err`, never a NaN pose: with fewer than three
//! non-collinear weighted pairs the rotation about the line through the
//! points is undetermined, and callers (RANSAC loops, the refinement loop)
//! must be able to skip such a sample rather than propagate garbage.

use nalgebra::{Matrix3, Point3, Vector3};
use thiserror::Error;

use crate::geometry::transform::Rigid3;

/// Why a weighted SVD could not produce a pose.
#[derive(Debug, Error, Clone, PartialEq)]
pub enum WsvdError {
    /// The two point lists (or the weights) have different lengths.
    #[error("source has {source_len} points, target {target_len}, weights {weights_len}")]
    LengthMismatch { source_len: usize, target_len: usize, weights_len: usize },
    /// Fewer pairs with positive weight than a rigid transform needs.
    #[error("{found} pairs with positive weight, at least {required} required")]
    TooFewCorrespondences { found: usize, required: usize },
    /// Weights sum to zero (or are negative / non-finite).
    #[error("weights are all zero, negative or not finite")]
    InvalidWeights,
    /// A coordinate is NaN or infinite.
    #[error("point {index} is not finite")]
    NonFinitePoint { index: usize },
    /// The weighted source (or target) points lie on a line or a point, so the
    /// rotation is not determined.
    #[error("points are collinear or coincident (spread ratio {ratio:.2e})")]
    Collinear { ratio: f64 },
}

/// Relative size of the second principal spread below which points count as
/// collinear: 1e-6 of the first.
const COLLINEAR_RATIO: f64 = 1e-6;

/// Solves `argmin_T Σ w_i ‖T·source_i − target_i‖²` over proper rigid `T`
/// and returns `target_from_source`.
///
/// - `source`, `target`: N points each, any frame, metres.
/// - `weights`: N non-negative weights (`None` = all ones).
pub fn wsvd(source: &[Point3<f64>], target: &[Point3<f64>], weights: Option<&[f64]>) -> Result<Rigid3, WsvdError> {
    let n = source.len();
    let weights_len = weights.map_or(n, <[f64]>::len);
    if target.len() != n || weights_len != n {
        return Err(WsvdError::LengthMismatch { source_len: n, target_len: target.len(), weights_len });
    }
    let w = |i: usize| weights.map_or(1.0, |w| w[i]);

    let mut total = 0.0;
    let mut positive = 0usize;
    let mut centroid_s = Vector3::zeros();
    let mut centroid_t = Vector3::zeros();
    for i in 0..n {
        let wi = w(i);
        if !wi.is_finite() || wi < 0.0 {
            return Err(WsvdError::InvalidWeights);
        }
        if !source[i].coords.iter().chain(target[i].coords.iter()).all(|v| v.is_finite()) {
            return Err(WsvdError::NonFinitePoint { index: i });
        }
        if wi > 0.0 {
            positive += 1;
        }
        total += wi;
        centroid_s += wi * source[i].coords;
        centroid_t += wi * target[i].coords;
    }
    if positive < 3 {
        return Err(WsvdError::TooFewCorrespondences { found: positive, required: 3 });
    }
    if total <= 0.0 {
        return Err(WsvdError::InvalidWeights);
    }
    centroid_s /= total;
    centroid_t /= total;

    let mut cross = Matrix3::zeros();
    let mut spread_s = Matrix3::zeros();
    let mut spread_t = Matrix3::zeros();
    for i in 0..n {
        let wi = w(i);
        if wi == 0.0 {
            continue;
        }
        let ds = source[i].coords - centroid_s;
        let dt = target[i].coords - centroid_t;
        cross += wi * dt * ds.transpose();
        spread_s += wi * ds * ds.transpose();
        spread_t += wi * dt * dt.transpose();
    }
    for spread in [&spread_s, &spread_t] {
        let ratio = spread_ratio(spread);
        if ratio < COLLINEAR_RATIO {
            return Err(WsvdError::Collinear { ratio });
        }
    }

    let svd = cross.svd(true, true);
    let (u, v_t) = match (svd.u, svd.v_t) {
        (Some(u), Some(v_t)) => (u, v_t),
        _ => return Err(WsvdError::Collinear { ratio: 0.0 }),
    };
    // Flip the axis of the smallest singular value if U·Vᵀ is a reflection.
    let d = (u * v_t).determinant().signum();
    let correction = Matrix3::from_diagonal(&Vector3::new(1.0, 1.0, d));
    let r = u * correction * v_t;
    let t = centroid_t - r * centroid_s;
    crate::geometry::transform::rigid_from_rotation_translation(&r, &t).ok_or(WsvdError::Collinear { ratio: 0.0 })
}

/// Second largest over largest eigenvalue of a symmetric PSD matrix.
fn spread_ratio(m: &Matrix3<f64>) -> f64 {
    let eig = m.symmetric_eigenvalues();
    let mut e = [eig[0], eig[1], eig[2]];
    e.sort_by(|a, b| b.total_cmp(a));
    if e[0] <= 0.0 { 0.0 } else { e[1].max(0.0) / e[0] }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::rng::SplitMix64;
    use nalgebra::{Isometry3, Translation3, UnitQuaternion};
    use proptest::prelude::*;

    fn random_cloud(seed: u64, n: usize) -> Vec<Point3<f64>> {
        let mut rng = SplitMix64::new(seed);
        (0..n).map(|_| Point3::new(rng.next_f64() - 0.5, rng.next_f64() - 0.5, rng.next_f64() - 0.5) * 0.1).collect()
    }

    proptest! {
        #![proptest_config(ProptestConfig::with_cases(128))]
        #[test]
        fn recovers_random_rigid_transform_under_noise(
            axis_angle in prop::array::uniform3(-3.1f64..3.1),
            t in prop::array::uniform3(-0.5f64..0.5),
            seed in any::<u64>(),
            noise_m in 0.0f64..0.0005,
        ) {
            let truth = Isometry3::from_parts(
                Translation3::new(t[0], t[1], t[2]),
                UnitQuaternion::from_scaled_axis(Vector3::from(axis_angle)),
            );
            let source = random_cloud(seed, 60);
            let mut rng = SplitMix64::new(seed ^ 0xABCD);
            let target: Vec<_> = source
                .iter()
                .map(|p| truth * p + Vector3::new(rng.normal(), rng.normal(), rng.normal()) * noise_m)
                .collect();
            let est = wsvd(&source, &target, None).expect("well-conditioned input");
            let r = est.rotation.to_rotation_matrix();
            prop_assert!((r.matrix().determinant() - 1.0).abs() < 1e-9);
            // 0.5 mm noise on a 10 cm cloud of 60 points: well under a degree.
            prop_assert!(crate::geometry::transform::rotation_error(&est, &truth) < 1.5f64.to_radians());
            prop_assert!(crate::geometry::transform::translation_error(&est, &truth) < 0.002);
        }
    }

    #[test]
    fn exact_without_noise_and_weights_matter() {
        let truth = Isometry3::new(Vector3::new(0.1, -0.2, 0.3), Vector3::new(0.3, 0.2, -1.0));
        let source = random_cloud(1, 20);
        let mut target: Vec<_> = source.iter().map(|p| truth * p).collect();
        let est = wsvd(&source, &target, None).expect("ok");
        assert!(crate::geometry::transform::rotation_error(&est, &truth) < 1e-9);
        // One gross outlier with zero weight does not move the estimate.
        target[0] += Vector3::new(1.0, 1.0, 1.0);
        let mut w = vec![1.0; 20];
        w[0] = 0.0;
        let est = wsvd(&source, &target, Some(&w)).expect("ok");
        assert!(crate::geometry::transform::translation_error(&est, &truth) < 1e-9);
    }

    #[test]
    fn degenerate_inputs_are_errors() {
        let p = |x: f64, y: f64, z: f64| Point3::new(x, y, z);
        let two = [p(0., 0., 0.), p(1., 0., 0.)];
        assert!(matches!(wsvd(&two, &two, None), Err(WsvdError::TooFewCorrespondences { found: 2, required: 3 })));
        let line = [p(0., 0., 0.), p(1., 0., 0.), p(2., 0., 0.), p(3., 0., 0.)];
        assert!(matches!(wsvd(&line, &line, None), Err(WsvdError::Collinear { .. })));
        let tri = [p(0., 0., 0.), p(1., 0., 0.), p(0., 1., 0.)];
        assert!(matches!(
            wsvd(&tri, &tri, Some(&[0.0, 0.0, 0.0])),
            Err(WsvdError::TooFewCorrespondences { found: 0, .. })
        ));
        assert!(matches!(wsvd(&tri, &tri, Some(&[1.0, -1.0, 1.0])), Err(WsvdError::InvalidWeights)));
        let nan = [p(0., 0., 0.), p(f64::NAN, 0., 0.), p(0., 1., 0.)];
        assert!(matches!(wsvd(&nan, &tri, None), Err(WsvdError::NonFinitePoint { index: 1 })));
        assert!(matches!(wsvd(&tri, &two, None), Err(WsvdError::LengthMismatch { .. })));
        // Three non-collinear points are enough (planar is fine: the plane fixes the rotation).
        assert!(wsvd(&tri, &tri, None).is_ok());
    }

    #[test]
    fn never_returns_a_reflection() {
        // A mirrored target: the best proper rotation, not the mirror.
        let source = random_cloud(3, 30);
        let target: Vec<_> = source.iter().map(|p| Point3::new(p.x, p.y, -p.z)).collect();
        let est = wsvd(&source, &target, None).expect("ok");
        assert!((est.rotation.to_rotation_matrix().matrix().determinant() - 1.0).abs() < 1e-9);
    }
}
