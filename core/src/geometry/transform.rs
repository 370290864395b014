//! Rigid transforms and the one place where units change.
//!
//! A transform is an [`Rigid3`] named `a_from_b`: it maps coordinates expressed
//! in frame `b` into frame `a`, so `let p_in_base = base_from_camera * p_in_camera;`
//! reads right to left like the maths. Inside zerobp lengths are metres and
//! angles radians; millimetres exist only at the BOP files and the PLC wire, and
//! [`from_bop`] / [`to_bop`] are the only conversions.

use nalgebra::{Isometry3, Matrix3, Rotation3, Translation3, UnitQuaternion, Vector3};

/// A proper rigid transform (rotation + translation), metres.
pub type Rigid3 = Isometry3<f64>;

/// Millimetres per metre: the BOP and PLC boundary factor.
pub const MM_PER_M: f64 = 1000.0;

/// Builds a rigid transform from a rotation matrix that may carry small
/// numerical drift (e.g. parsed from text with 6 digits). The matrix is
/// projected onto SO(3) by SVD; a reflection (det < 0) is rejected.
pub fn rigid_from_rotation_translation(rotation: &Matrix3<f64>, translation: &Vector3<f64>) -> Option<Rigid3> {
    let r = project_to_so3(rotation)?;
    Some(Isometry3::from_parts(Translation3::from(*translation), UnitQuaternion::from_rotation_matrix(&r)))
}

/// Nearest rotation matrix (Frobenius) to `m`, or `None` for non-finite
/// input or a reflection.
pub fn project_to_so3(m: &Matrix3<f64>) -> Option<Rotation3<f64>> {
    if !m.iter().all(|v| v.is_finite()) {
        return None;
    }
    let svd = m.svd(true, true);
    let (u, v_t) = (svd.u?, svd.v_t?);
    let r = u * v_t;
    if r.determinant() <= 0.0 {
        return None;
    }
    Some(Rotation3::from_matrix_unchecked(r))
}

/// Reads a BOP pose: `cam_R_m2c` (row-major 3×3) and `cam_t_m2c` (mm) into
/// `camera_from_model` in metres.
pub fn from_bop(rotation_row_major: &[f64; 9], translation_mm: &[f64; 3]) -> Option<Rigid3> {
    let r = Matrix3::from_row_slice(rotation_row_major);
    let t = Vector3::from_column_slice(translation_mm) / MM_PER_M;
    rigid_from_rotation_translation(&r, &t)
}

/// Writes `camera_from_model` (metres) as BOP's row-major R and t in mm.
pub fn to_bop(camera_from_model: &Rigid3) -> ([f64; 9], [f64; 3]) {
    let r = camera_from_model.rotation.to_rotation_matrix();
    let m = r.matrix();
    let mut rot = [0.0; 9];
    for row in 0..3 {
        for col in 0..3 {
            rot[row * 3 + col] = m[(row, col)];
        }
    }
    let t = camera_from_model.translation.vector * MM_PER_M;
    (rot, [t.x, t.y, t.z])
}

/// Angle of the relative rotation between two transforms, radians in [0, π].
pub fn rotation_error(a: &Rigid3, b: &Rigid3) -> f64 {
    a.rotation.angle_to(&b.rotation)
}

/// Distance between the translations of two transforms, metres.
pub fn translation_error(a: &Rigid3, b: &Rigid3) -> f64 {
    (a.translation.vector - b.translation.vector).norm()
}

/// Exponential map of a twist (ω, v) with ω in radians and v in metres, used
/// by the linearised solvers: rotation by `Rodrigues(ω)` and translation `v`
/// (the first-order parametrisation `p' = R p + v`).
pub fn rigid_from_twist(omega: &Vector3<f64>, v: &Vector3<f64>) -> Rigid3 {
    Isometry3::from_parts(Translation3::from(*v), UnitQuaternion::from_scaled_axis(*omega))
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    fn arb_rigid() -> impl Strategy<Value = Rigid3> {
        (prop::array::uniform3(-3.0f64..3.0), prop::array::uniform3(-2.0f64..2.0)).prop_map(|(w, t)| {
            Isometry3::from_parts(
                Translation3::new(t[0], t[1], t[2]),
                UnitQuaternion::from_scaled_axis(Vector3::from(w)),
            )
        })
    }

    proptest! {
        #[test]
        fn a_from_b_times_b_from_a_is_identity(a_from_b in arb_rigid()) {
            let b_from_a = a_from_b.inverse();
            let id = a_from_b * b_from_a;
            prop_assert!(id.translation.vector.norm() < 1e-12);
            prop_assert!(id.rotation.angle() < 1e-9);
            let id2 = b_from_a * a_from_b;
            prop_assert!(id2.translation.vector.norm() < 1e-12);
        }

        #[test]
        fn bop_round_trip(camera_from_model in arb_rigid()) {
            let (r, t) = to_bop(&camera_from_model);
            let back = from_bop(&r, &t).expect("a rotation from to_bop is proper");
            prop_assert!(rotation_error(&back, &camera_from_model) < 1e-9);
            prop_assert!(translation_error(&back, &camera_from_model) < 1e-12);
        }
    }

    #[test]
    fn composition_reads_right_to_left() {
        let base_from_camera = Isometry3::translation(1.0, 0.0, 0.0);
        let camera_from_model = Isometry3::rotation(Vector3::z() * std::f64::consts::FRAC_PI_2);
        let p_in_model = nalgebra::Point3::new(1.0, 0.0, 0.0);
        let p_in_base = base_from_camera * camera_from_model * p_in_model;
        assert!((p_in_base - nalgebra::Point3::new(1.0, 1.0, 0.0)).norm() < 1e-12);
    }

    #[test]
    fn reflection_is_rejected() {
        let r = [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, -1.0];
        assert!(from_bop(&r, &[0.0; 3]).is_none());
        let nan = [f64::NAN; 9];
        assert!(from_bop(&nan, &[0.0; 3]).is_none());
    }

    #[test]
    fn bop_units_are_millimetres() {
        let p =
            from_bop(&[1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0], &[10.0, 0.0, 500.0]).expect("identity is proper");
        assert!((p.translation.vector - Vector3::new(0.01, 0.0, 0.5)).norm() < 1e-15);
    }
}
