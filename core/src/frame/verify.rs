//! Verification of a pose against the depth frame, and suppression of
//! duplicate poses of one instance.
//!
//! A pose is only as good as its agreement with what the camera measured:
//! the model's camera-facing surface, projected into the frame, should land
//! on measured depth (agreement), must not lie behind measured free space —
//! depth measured *farther* than the model means the camera sees through
//! where the part is claimed to be (a violation) — and may be hidden by
//! something nearer (neutral). The score ranks poses for picking.

use nalgebra::{Point3, Vector3};
use serde::{Deserialize, Serialize};

use crate::frame::depth::DepthFrame;
use crate::geometry::rounding;
use crate::geometry::transform::Rigid3;

/// The agreement of one pose with the frame.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Verification {
    /// (agree − 2·violations) / visible, clamped to [0, 1].
    pub score: f64,
    /// Camera-facing model points inside the image with a measurement.
    pub visible: usize,
    pub agree: usize,
    pub violations: usize,
}

/// Scores `camera_from_model` for model points/normals (model frame) with
/// depth tolerance `tolerance_m`.
pub fn verify_pose(
    frame: &DepthFrame,
    model_points: &[Point3<f64>],
    model_normals: &[Vector3<f64>],
    camera_from_model: &Rigid3,
    tolerance_m: f64,
) -> Verification {
    verify_pose_facing(frame, model_points, model_normals, camera_from_model, tolerance_m, 0.0)
}

/// [`verify_pose`] counting only the model points that face the camera
/// within acos(`min_facing_cos`) of the viewing ray. Surface seen nearly
/// edge-on packs many points into few pixels whose depth changes by more
/// than a tight tolerance from one pixel to the next; leaving it out keeps a
/// fine check about the surface the camera actually resolves.
pub fn verify_pose_facing(
    frame: &DepthFrame,
    model_points: &[Point3<f64>],
    model_normals: &[Vector3<f64>],
    camera_from_model: &Rigid3,
    tolerance_m: f64,
    min_facing_cos: f64,
) -> Verification {
    verify_pose_facing_each(
        frame,
        model_points,
        model_normals,
        camera_from_model,
        tolerance_m,
        min_facing_cos,
        |_, _| {},
    )
}

/// [`verify_pose_facing`] that also tells where the camera sees through
/// the pose: `on_violation(model point, pixel)` for each violation, in
/// model-point order.
pub fn verify_pose_facing_each(
    frame: &DepthFrame,
    model_points: &[Point3<f64>],
    model_normals: &[Vector3<f64>],
    camera_from_model: &Rigid3,
    tolerance_m: f64,
    min_facing_cos: f64,
    mut on_violation: impl FnMut(usize, usize),
) -> Verification {
    let (mut visible, mut agree, mut violations) = (0usize, 0usize, 0usize);
    for (j, (p, n)) in model_points.iter().zip(model_normals).enumerate() {
        let Some((i, pc)) = facing_pixel(frame, camera_from_model, p, n, min_facing_cos) else { continue };
        let z = frame.depth_at(i) as f64;
        if z <= 0.0 {
            continue;
        }
        visible += 1;
        let dz = z - pc.z;
        if dz.abs() <= tolerance_m {
            agree += 1;
        } else if dz > tolerance_m {
            violations += 1;
            on_violation(j, i);
        }
    }
    let score =
        if visible == 0 { 0.0 } else { ((agree as f64 - 2.0 * violations as f64) / visible as f64).clamp(0.0, 1.0) };
    Verification { score, visible, agree, violations }
}

/// Where model point `p` (normal `n`) lands in `frame` under
/// `camera_from_model`: its pixel index and camera-frame position, when it
/// faces the camera within acos(`min_facing_cos`) of the viewing ray and
/// projects inside the image.
#[inline]
pub fn facing_pixel(
    frame: &DepthFrame,
    camera_from_model: &Rigid3,
    p: &Point3<f64>,
    n: &Vector3<f64>,
    min_facing_cos: f64,
) -> Option<(usize, Point3<f64>)> {
    let k = &frame.intrinsics;
    let pc = camera_from_model * p;
    // The cosine to the viewing ray, along / |pc|, above c ≥ 0: compared
    // squared, without the root and the division of every sample (the
    // answer differs only within rounding of the boundary cosine).
    let along = -(camera_from_model.rotation * n).dot(&pc.coords);
    let c = min_facing_cos.max(0.0);
    if !(along > 0.0 && along * along > c * c * pc.coords.norm_squared()) {
        return None;
    }
    let px = k.project(&pc)?;
    let (u, v) = (rounding::round(px.x), rounding::round(px.y));
    if u < 0.0 || v < 0.0 || u >= k.width as f64 || v >= k.height as f64 {
        return None;
    }
    Some(((v as u32 * k.width + u as u32) as usize, pc))
}

/// Indices of poses to keep: by descending score, a pose is dropped when
/// `same(pose, kept)` holds for a kept one — typically [`same_instance`]
/// with the part's thresholds and symmetries.
pub fn suppress_duplicates(poses: &[(Rigid3, f64)], same: impl Fn(&Rigid3, &Rigid3) -> bool) -> Vec<usize> {
    let mut order: Vec<usize> = (0..poses.len()).collect();
    order.sort_by(|&a, &b| poses[b].1.total_cmp(&poses[a].1));
    let mut kept: Vec<usize> = Vec::new();
    for i in order {
        let (pi, _) = &poses[i];
        let duplicate = kept.iter().any(|&j| same(pi, &poses[j].0));
        if !duplicate {
            kept.push(i);
        }
    }
    kept
}

/// Whether poses `a` and `b` place one instance: centres within
/// `min_translation_m` and — for a part without continuous symmetry —
/// rotations within `min_rotation_rad` (or equivalent under one of
/// `discrete`, `model_from_model` symmetries).
pub fn same_instance(
    a: &Rigid3,
    b: &Rigid3,
    min_translation_m: f64,
    min_rotation_rad: f64,
    continuous: bool,
    discrete: &[Rigid3],
) -> bool {
    if (a.translation.vector - b.translation.vector).norm() > min_translation_m {
        return false;
    }
    if continuous {
        return true;
    }
    std::iter::once(Rigid3::identity())
        .chain(discrete.iter().copied())
        .any(|s| (a * s).rotation.angle_to(&b.rotation) < min_rotation_rad)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::camera::Intrinsics;

    #[test]
    fn agreement_and_free_space() {
        let k = Intrinsics { width: 100, height: 100, fx: 100.0, fy: 100.0, cx: 50.0, cy: 50.0 };
        // A plate of points at z = 0.5 facing the camera, and a frame that
        // measures 0.5 m everywhere.
        let pts: Vec<Point3<f64>> =
            (0..100).map(|i| Point3::new((i % 10) as f64 * 0.01 - 0.05, (i / 10) as f64 * 0.01 - 0.05, 0.0)).collect();
        let normals = vec![Vector3::new(0.0, 0.0, -1.0); 100];
        let frame = DepthFrame::try_new(k, vec![0.5; 10_000]).expect("valid");
        let at = |z: f64| Rigid3::translation(0.0, 0.0, z);
        let good = verify_pose(&frame, &pts, &normals, &at(0.5), 0.003);
        assert_eq!((good.visible, good.agree, good.violations), (100, 100, 0));
        assert!((good.score - 1.0).abs() < 1e-12);
        // Claimed 5 cm in front of a surface the camera sees: free space.
        let floating = verify_pose(&frame, &pts, &normals, &at(0.45), 0.003);
        assert_eq!(floating.violations, 100);
        assert_eq!(floating.score, 0.0);
        // Claimed behind the measured surface: occluded, neither.
        let hidden = verify_pose(&frame, &pts, &normals, &at(0.55), 0.003);
        assert_eq!((hidden.agree, hidden.violations), (0, 0));
    }

    #[test]
    fn duplicates_respect_symmetry() {
        let a = Rigid3::translation(0.0, 0.0, 0.5);
        let flipped = a * Rigid3::rotation(Vector3::new(std::f64::consts::PI, 0.0, 0.0));
        let far = Rigid3::translation(0.1, 0.0, 0.5);
        let poses = vec![(a, 0.9), (flipped, 0.8), (far, 0.7)];
        let kept = |continuous: bool, discrete: &[Rigid3]| {
            suppress_duplicates(&poses, |a, b| same_instance(a, b, 0.01, 0.3, continuous, discrete))
        };
        assert_eq!(kept(false, &[]), vec![0, 1, 2]);
        let flip = Rigid3::rotation(Vector3::new(std::f64::consts::PI, 0.0, 0.0));
        assert_eq!(kept(false, &[flip]), vec![0, 2]);
        assert_eq!(kept(true, &[]), vec![0, 2]);
    }
}
