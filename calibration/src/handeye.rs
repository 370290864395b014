//! Hand-eye calibration (AX = XB): where the camera is relative to the robot.
//!
//! The key decision is to solve **one problem shape for both mountings** and
//! to let the absolute poses, not the relative motions, have the last word.
//!
//! Every pose pair is a closed loop of rigid transforms with two unknowns:
//!
//! - eye-in-hand (camera on the flange, target fixed): `base_from_flange_i ·
//!   flange_from_camera · camera_from_target_i = base_from_target`;
//! - eye-to-hand (camera fixed, target on the flange): `flange_from_base_i ·
//!   base_from_camera · camera_from_target_i = flange_from_target`.
//!
//! Both read `P_i · X · B_i = Y` with `P_i` the robot's pose (inverted for
//! eye-to-hand), `B_i` the camera's observation of the target, `X` the
//! transform we want and `Y` the nuisance one. Eliminating `Y` between two
//! pairs gives the classic `A X = X B` with `A = P_j⁻¹ P_i` and
//! `B = B_j B_i⁻¹`. The closed-form start is Park & Martin (1994): the
//! rotation axes-times-angles obey `α = R_X β`, an orthogonal Procrustes
//! problem solved by SVD, then the translation by linear least squares over
//! `(R_A − I) t_X = R_X t_B − t_A`. It uses every pair of poses (`i < j`),
//! which weights wide motions naturally (their axes are the best defined).
//!
//! The closed form splits rotation from translation, so rotation noise leaks
//! into the translation unchecked. The refinement therefore minimises the
//! residual of every *absolute* loop `Y⁻¹ P_i X B_i = I` jointly over `X` and
//! `Y` (Levenberg–Marquardt, 12 parameters, rotation residuals divided by
//! their expected noise and translation residuals by theirs, so the two are
//! weighed as the sensor deserves), accepting only steps that lower the cost.
//!
//! Degeneracy is a property of the robot's motions, not of the numbers: with
//! all relative rotations about (nearly) one axis, the translation along that
//! axis is unobservable and the rotation about it is noise-driven. Fully
//! parallel axes or no rotation at all are an [`HandEyeError::Degenerate`].
//! Weakness short of that is judged by how well the motions pin the
//! solution down, not by the widest angle between two motions (a set turned
//! ±120° about one axis and tilted ±3° has wide angles between its small
//! motions yet leaves the translation along that axis loose): the
//! refinement's Jacobian at the solution gives the covariance
//! `s² (JᵀJ)⁻¹` of the solved transform, `s²` the residual variance per
//! degree of freedom, and its square roots are the **expected error** in
//! millimetres and degrees ([`ExpectedError`]). Above a threshold it is a
//! [`DegeneracyWarning::LooseSolution`] naming the loosest direction.

use nalgebra::{DMatrix, DVector, Matrix3, Rotation3, SMatrix, SVector, Translation3, UnitQuaternion, Vector3};
use serde::{Deserialize, Serialize};
use thiserror::Error;
use zerobp_core::geometry::transform::{MM_PER_M, Rigid3, project_to_so3};

/// Which way the camera is mounted.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum HandEyeMode {
    /// Camera fixed over the cell, calibration target on the flange: solves
    /// `base_from_camera` (and `flange_from_target`).
    EyeToHand,
    /// Camera on the flange, target fixed in the cell: solves
    /// `flange_from_camera` (and `base_from_target`).
    EyeInHand,
}

impl HandEyeMode {
    /// Name of the transform this mode solves, `a_from_b`.
    pub fn solved_name(self) -> &'static str {
        match self {
            HandEyeMode::EyeToHand => "base_from_camera",
            HandEyeMode::EyeInHand => "flange_from_camera",
        }
    }

    /// `base_from_camera` at capture time from the calibrated transform
    /// (`solved`): itself for eye-to-hand; composed with the flange pose the
    /// robot reports at capture for eye-in-hand.
    pub fn base_from_camera(self, solved: &Rigid3, base_from_flange_at_capture: &Rigid3) -> Rigid3 {
        match self {
            HandEyeMode::EyeToHand => *solved,
            HandEyeMode::EyeInHand => base_from_flange_at_capture * solved,
        }
    }

    /// The frame the solved transform maps into (`base` of
    /// `base_from_camera`, `flange` of `flange_from_camera`).
    pub fn left_frame(self) -> &'static str {
        match self {
            HandEyeMode::EyeToHand => "base",
            HandEyeMode::EyeInHand => "flange",
        }
    }

    /// Name of the nuisance transform solved alongside.
    pub fn nuisance_name(self) -> &'static str {
        match self {
            HandEyeMode::EyeToHand => "flange_from_target",
            HandEyeMode::EyeInHand => "base_from_target",
        }
    }
}

/// One calibration station: the robot's pose and the camera's view of the
/// target, taken at the same instant. Metres.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct PosePair {
    pub base_from_flange: Rigid3,
    pub camera_from_target: Rigid3,
}

/// Settings of [`calibrate_hand_eye`].
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct HandEyeParams {
    /// Expected rotation noise of one pose loop (radians): the weight of the
    /// rotation residuals in the refinement.
    pub rotation_sigma_rad: f64,
    /// Expected translation noise of one pose loop (metres).
    pub translation_sigma_m: f64,
    /// Relative motions rotating less than this carry no axis (radians).
    pub min_motion_rad: f64,
    /// Below this largest angle between motion axes the problem is
    /// degenerate (error); radians.
    pub degenerate_axis_spread_rad: f64,
    /// Below this spread (but above the degenerate one) a warning is given.
    pub weak_axis_spread_rad: f64,
    /// A warning is given when the largest relative rotation is below this.
    pub weak_motion_rad: f64,
    /// A warning is given when the expected translation error (1σ, from
    /// the residuals and the motions) exceeds this (metres)…
    pub warn_expected_translation_m: f64,
    /// …or the expected rotation error exceeds this (radians).
    pub warn_expected_rotation_rad: f64,
    /// Levenberg–Marquardt iterations at most.
    pub max_iterations: usize,
}

impl Default for HandEyeParams {
    fn default() -> Self {
        Self {
            rotation_sigma_rad: 0.02_f64.to_radians(),
            translation_sigma_m: 1e-4,
            min_motion_rad: 0.5_f64.to_radians(),
            degenerate_axis_spread_rad: 2.0_f64.to_radians(),
            weak_axis_spread_rad: 20.0_f64.to_radians(),
            weak_motion_rad: 10.0_f64.to_radians(),
            warn_expected_translation_m: 0.3e-3,
            warn_expected_rotation_rad: 0.05_f64.to_radians(),
            max_iterations: 50,
        }
    }
}

/// Why hand-eye calibration failed.
#[derive(Debug, Error, Clone, PartialEq)]
pub enum HandEyeError {
    /// Fewer pose pairs than the problem needs (two motions with
    /// different axes need three stations).
    #[error("{found} pose pairs, at least {required} needed (move the robot to more stations)")]
    TooFewPairs { found: usize, required: usize },
    /// A pose holds NaN or infinity.
    #[error("pose pair {index} is not finite")]
    NonFinite { index: usize },
    /// The robot's motions do not determine the transform.
    #[error("degenerate motions: {0}")]
    Degenerate(DegeneracyWarning),
}

/// A named weakness of the recorded motions.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, Error)]
pub enum DegeneracyWarning {
    /// The rotation axes of all relative motions are (nearly) parallel: the
    /// translation along that axis is poorly determined.
    #[error(
        "the rotation axes of the relative motions span only {spread_deg:.1}° (tilt the flange about at least two different axes)"
    )]
    ParallelAxes { spread_deg: f64 },
    /// The relative rotations are too small for well-defined axes.
    #[error(
        "the largest relative rotation is {max_rotation_deg:.2}° (rotate the flange by tens of degrees between stations)"
    )]
    SmallRotations { max_rotation_deg: f64 },
    /// The motions and residuals leave the solution loose: its expected
    /// error (1σ) is above [`HandEyeParams::warn_expected_translation_m`]
    /// or [`HandEyeParams::warn_expected_rotation_rad`].
    #[error(
        "expected error of the result {translation_mm:.2} mm / {rotation_deg:.3}° (1σ from the residuals), \
         loosest along [{:.2}, {:.2}, {:.2}] of the {} frame (rotate the flange about more different \
         axes, by tens of degrees; with large residuals check the recordings too)",
        .direction[0], .direction[1], .direction[2], .mode.left_frame()
    )]
    LooseSolution { translation_mm: f64, rotation_deg: f64, direction: [f64; 3], mode: HandEyeMode },
}

/// How well the recorded motions and their residuals determine the solved
/// transform: its expected error (1σ) from the covariance `s² (JᵀJ)⁻¹` of
/// the refinement at the solution.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct ExpectedError {
    /// Expected length of the translation error, millimetres.
    pub translation_mm: f64,
    /// Expected angle of the rotation error, degrees.
    pub rotation_deg: f64,
    /// Unit direction (in the solved transform's left frame: base for
    /// eye-to-hand, flange for eye-in-hand) along which the translation is
    /// least determined.
    pub loosest_direction: [f64; 3],
    /// Expected translation error along that direction alone, millimetres.
    pub loosest_mm: f64,
}

/// The loop residual of one pose pair under the solution.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct PairResidual {
    pub rotation_deg: f64,
    pub translation_mm: f64,
}

/// Residuals of a solution: per pair and RMS.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ResidualReport {
    pub per_pair: Vec<PairResidual>,
    pub rms_rotation_deg: f64,
    pub rms_translation_mm: f64,
}

/// The result of a hand-eye calibration.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct HandEyeSolution {
    pub mode: HandEyeMode,
    /// `base_from_camera` (eye-to-hand) or `flange_from_camera` (eye-in-hand).
    pub solved: Rigid3,
    /// `flange_from_target` (eye-to-hand) or `base_from_target` (eye-in-hand).
    pub nuisance: Rigid3,
    /// Residuals of the closed-form start, for comparison.
    pub closed_form: ResidualReport,
    /// Residuals after refinement.
    pub residuals: ResidualReport,
    /// Refinement iterations taken.
    pub iterations: usize,
    pub warnings: Vec<DegeneracyWarning>,
    /// Largest angle between relative-motion axes, degrees.
    pub axis_spread_deg: f64,
    /// Largest relative rotation, degrees.
    pub max_rotation_deg: f64,
    /// How well the motions pin the solution down.
    pub expected: ExpectedError,
}

/// Minimum number of pose pairs.
pub const MIN_PAIRS: usize = 3;

/// Calibrates from pose pairs: closed form (Park–Martin over all pairs of
/// stations), then Levenberg–Marquardt over the absolute loops.
pub fn calibrate_hand_eye(
    pairs: &[PosePair],
    mode: HandEyeMode,
    params: &HandEyeParams,
) -> Result<HandEyeSolution, HandEyeError> {
    if pairs.len() < MIN_PAIRS {
        return Err(HandEyeError::TooFewPairs { found: pairs.len(), required: MIN_PAIRS });
    }
    for (index, p) in pairs.iter().enumerate() {
        if !(is_finite(&p.base_from_flange) && is_finite(&p.camera_from_target)) {
            return Err(HandEyeError::NonFinite { index });
        }
    }
    let loops: Vec<(Rigid3, Rigid3)> = pairs
        .iter()
        .map(|p| {
            let robot = match mode {
                HandEyeMode::EyeInHand => p.base_from_flange,
                HandEyeMode::EyeToHand => p.base_from_flange.inverse(),
            };
            (robot, p.camera_from_target)
        })
        .collect();
    let motions = relative_motions(&loops);
    let (spread, max_rotation) = motion_spread(&motions, params.min_motion_rad);
    if max_rotation < params.min_motion_rad {
        return Err(HandEyeError::Degenerate(DegeneracyWarning::SmallRotations {
            max_rotation_deg: max_rotation.to_degrees(),
        }));
    }
    if spread < params.degenerate_axis_spread_rad {
        return Err(HandEyeError::Degenerate(DegeneracyWarning::ParallelAxes { spread_deg: spread.to_degrees() }));
    }
    let mut warnings = Vec::new();
    if spread < params.weak_axis_spread_rad {
        warnings.push(DegeneracyWarning::ParallelAxes { spread_deg: spread.to_degrees() });
    }
    if max_rotation < params.weak_motion_rad {
        warnings.push(DegeneracyWarning::SmallRotations { max_rotation_deg: max_rotation.to_degrees() });
    }

    let x0 = park_martin(&motions)
        .ok_or(HandEyeError::Degenerate(DegeneracyWarning::ParallelAxes { spread_deg: spread.to_degrees() }))?;
    let y0 = mean_nuisance(&loops, &x0);
    let closed_form = residual_report(&loops, &x0, &y0);
    let (x, y, iterations) = refine(&loops, x0, y0, params);
    let residuals = residual_report(&loops, &x, &y);
    let expected = expected_error(&loops, &x, &y, params);
    if expected.translation_mm * 1e-3 > params.warn_expected_translation_m
        || expected.rotation_deg.to_radians() > params.warn_expected_rotation_rad
    {
        warnings.push(DegeneracyWarning::LooseSolution {
            translation_mm: expected.translation_mm,
            rotation_deg: expected.rotation_deg,
            direction: expected.loosest_direction,
            mode,
        });
    }
    Ok(HandEyeSolution {
        mode,
        solved: x,
        nuisance: y,
        closed_form,
        residuals,
        iterations,
        warnings,
        axis_spread_deg: spread.to_degrees(),
        max_rotation_deg: max_rotation.to_degrees(),
        expected,
    })
}

/// The expected error of `x` (see [`ExpectedError`]): the 12×12 covariance
/// `s² (JᵀJ)⁻¹` of the loop residuals' parameters at the solution, with
/// `s²` the weighted residual variance per degree of freedom; `x`'s block
/// gives the rotation (first three, radians) and the translation (next
/// three: the right perturbation `x · d` moves the translation by `R_x v`).
/// A singular `JᵀJ` (a direction no motion constrains) is an infinite error.
fn expected_error(loops: &[(Rigid3, Rigid3)], x: &Rigid3, y: &Rigid3, params: &HandEyeParams) -> ExpectedError {
    let r = residual_vector(loops, x, y, params);
    let jac = jacobian(loops, x, y, params);
    let jtj: SMatrix<f64, 12, 12> = SMatrix::from_iterator((jac.transpose() * &jac).iter().copied());
    let dof = (r.len() as f64 - 12.0).max(1.0);
    let s2 = r.norm_squared() / dof;
    let loose = ExpectedError {
        translation_mm: f64::INFINITY,
        rotation_deg: f64::INFINITY,
        loosest_direction: [0.0, 0.0, 1.0],
        loosest_mm: f64::INFINITY,
    };
    // Scale the columns to unit norm before inverting, so metres and
    // radians do not spoil the conditioning.
    let scale: SVector<f64, 12> = SVector::from_iterator((0..12).map(|i| jtj[(i, i)].sqrt().max(1e-300)));
    let d = SMatrix::<f64, 12, 12>::from_diagonal(&scale.map(|v| 1.0 / v));
    let Some(inv) = (d * jtj * d).try_inverse() else { return loose };
    let cov = d * inv * d * s2;
    let rot: Matrix3<f64> = cov.fixed_view::<3, 3>(0, 0).into_owned();
    let rx = x.rotation.to_rotation_matrix().into_inner();
    let trans: Matrix3<f64> = rx * cov.fixed_view::<3, 3>(3, 3).into_owned() * rx.transpose();
    if !(rot.trace().is_finite() && trans.trace().is_finite()) {
        return loose;
    }
    let eig = trans.symmetric_eigen();
    let k = eig.eigenvalues.imax();
    let dir = eig.eigenvectors.column(k);
    // The sign of an eigenvector is arbitrary: make its largest component positive.
    let sign = if dir[dir.iamax()] < 0.0 { -1.0 } else { 1.0 };
    ExpectedError {
        translation_mm: trans.trace().max(0.0).sqrt() * MM_PER_M,
        rotation_deg: rot.trace().max(0.0).sqrt().to_degrees(),
        loosest_direction: [sign * dir[0], sign * dir[1], sign * dir[2]],
        loosest_mm: eig.eigenvalues[k].max(0.0).sqrt() * MM_PER_M,
    }
}

fn is_finite(t: &Rigid3) -> bool {
    t.translation.vector.iter().chain(t.rotation.coords.iter()).all(|v| v.is_finite())
}

/// `(A, B)` with `A X = X B` for every pair of stations `i < j`.
fn relative_motions(loops: &[(Rigid3, Rigid3)]) -> Vec<(Rigid3, Rigid3)> {
    let mut out = Vec::with_capacity(loops.len() * (loops.len() - 1) / 2);
    for i in 0..loops.len() {
        for j in i + 1..loops.len() {
            let (pi, bi) = &loops[i];
            let (pj, bj) = &loops[j];
            out.push((pj.inverse() * pi, bj * bi.inverse()));
        }
    }
    out
}

/// Largest angle between the rotation axes of motions rotating more than
/// `min_rad` (axes folded to [0, 90°]), and the largest rotation; radians.
fn motion_spread(motions: &[(Rigid3, Rigid3)], min_rad: f64) -> (f64, f64) {
    let axes: Vec<Vector3<f64>> = motions
        .iter()
        .filter(|(a, _)| a.rotation.angle() > min_rad)
        .filter_map(|(a, _)| a.rotation.axis().map(|u| u.into_inner()))
        .collect();
    let max_rotation = motions.iter().map(|(a, _)| a.rotation.angle()).fold(0.0, f64::max);
    let mut spread: f64 = 0.0;
    for i in 0..axes.len() {
        for j in i + 1..axes.len() {
            spread = spread.max(axes[i].cross(&axes[j]).norm().clamp(0.0, 1.0).asin());
        }
    }
    (spread, max_rotation)
}

/// Park & Martin's closed form over the relative motions.
fn park_martin(motions: &[(Rigid3, Rigid3)]) -> Option<Rigid3> {
    // α_k = R_X β_k: orthogonal Procrustes on the rotation vectors.
    let mut h = Matrix3::zeros();
    for (a, b) in motions {
        h += b.rotation.scaled_axis() * a.rotation.scaled_axis().transpose();
    }
    let svd = h.svd(true, true);
    let (u, v_t) = (svd.u?, svd.v_t?);
    let mut d = Matrix3::identity();
    d[(2, 2)] = (v_t.transpose() * u.transpose()).determinant().signum();
    let r = project_to_so3(&(v_t.transpose() * d * u.transpose()))?;
    // (R_A − I) t = R_X t_B − t_A, stacked.
    let n = motions.len();
    let mut m = DMatrix::<f64>::zeros(3 * n, 3);
    let mut rhs = DVector::<f64>::zeros(3 * n);
    for (k, (a, b)) in motions.iter().enumerate() {
        let ra = a.rotation.to_rotation_matrix().into_inner() - Matrix3::identity();
        let c = r * b.translation.vector - a.translation.vector;
        m.view_mut((3 * k, 0), (3, 3)).copy_from(&ra);
        rhs.rows_mut(3 * k, 3).copy_from(&c);
    }
    let t = m.svd(true, true).solve(&rhs, 1e-12).ok()?;
    let t = Vector3::new(t[0], t[1], t[2]);
    t.iter()
        .all(|v| v.is_finite())
        .then(|| Rigid3::from_parts(Translation3::from(t), UnitQuaternion::from_rotation_matrix(&r)))
}

/// `Y` as the chordal mean of `P_i X B_i`.
fn mean_nuisance(loops: &[(Rigid3, Rigid3)], x: &Rigid3) -> Rigid3 {
    let mut sum_r = Matrix3::zeros();
    let mut sum_t = Vector3::zeros();
    for (p, b) in loops {
        let y = p * x * b;
        sum_r += y.rotation.to_rotation_matrix().into_inner();
        sum_t += y.translation.vector;
    }
    let r = project_to_so3(&sum_r).unwrap_or_else(Rotation3::identity);
    Rigid3::from_parts(Translation3::from(sum_t / loops.len() as f64), UnitQuaternion::from_rotation_matrix(&r))
}

/// The error transform `Y⁻¹ P_i X B_i` (identity when the loop closes).
fn loop_error(p: &Rigid3, b: &Rigid3, x: &Rigid3, y: &Rigid3) -> Rigid3 {
    y.inverse() * p * x * b
}

fn residual_report(loops: &[(Rigid3, Rigid3)], x: &Rigid3, y: &Rigid3) -> ResidualReport {
    let per_pair: Vec<PairResidual> = loops
        .iter()
        .map(|(p, b)| {
            let e = loop_error(p, b, x, y);
            PairResidual {
                rotation_deg: e.rotation.angle().to_degrees(),
                translation_mm: e.translation.vector.norm() * MM_PER_M,
            }
        })
        .collect();
    let n = per_pair.len().max(1) as f64;
    let rms = |f: &dyn Fn(&PairResidual) -> f64| (per_pair.iter().map(|r| f(r).powi(2)).sum::<f64>() / n).sqrt();
    ResidualReport {
        rms_rotation_deg: rms(&|r| r.rotation_deg),
        rms_translation_mm: rms(&|r| r.translation_mm),
        per_pair,
    }
}

/// Right perturbation of a transform by a twist (ω, v).
fn perturb(t: &Rigid3, delta: &[f64]) -> Rigid3 {
    let d = Rigid3::from_parts(
        Translation3::new(delta[3], delta[4], delta[5]),
        UnitQuaternion::from_scaled_axis(Vector3::new(delta[0], delta[1], delta[2])),
    );
    t * d
}

/// Weighted residual vector of all loops: per loop 3 rotation (rotation
/// vector / σ_r) and 3 translation (metres / σ_t) components.
fn residual_vector(loops: &[(Rigid3, Rigid3)], x: &Rigid3, y: &Rigid3, params: &HandEyeParams) -> DVector<f64> {
    let mut r = DVector::zeros(6 * loops.len());
    for (k, (p, b)) in loops.iter().enumerate() {
        let e = loop_error(p, b, x, y);
        let w = e.rotation.scaled_axis() / params.rotation_sigma_rad;
        let t = e.translation.vector / params.translation_sigma_m;
        r.rows_mut(6 * k, 3).copy_from(&w);
        r.rows_mut(6 * k + 3, 3).copy_from(&t);
    }
    r
}

fn apply(x: &Rigid3, y: &Rigid3, delta: &SVector<f64, 12>) -> (Rigid3, Rigid3) {
    (perturb(x, &delta.as_slice()[0..6]), perturb(y, &delta.as_slice()[6..12]))
}

/// Central-difference Jacobian of [`residual_vector`] in the 12 twist
/// parameters of `(x, y)`.
fn jacobian(loops: &[(Rigid3, Rigid3)], x: &Rigid3, y: &Rigid3, params: &HandEyeParams) -> DMatrix<f64> {
    const H: f64 = 1e-7;
    let mut jac = DMatrix::<f64>::zeros(6 * loops.len(), 12);
    for c in 0..12 {
        let mut d = SVector::<f64, 12>::zeros();
        d[c] = H;
        let (xp, yp) = apply(x, y, &d);
        let (xm, ym) = apply(x, y, &(-d));
        let col = (residual_vector(loops, &xp, &yp, params) - residual_vector(loops, &xm, &ym, params)) / (2.0 * H);
        jac.set_column(c, &col);
    }
    jac
}

/// Levenberg–Marquardt on the absolute loops with a central-difference
/// Jacobian (12 parameters, a few hundred residuals: cheap and free of
/// hand-derived Jacobian bugs). Only cost-decreasing steps are taken.
fn refine(loops: &[(Rigid3, Rigid3)], x0: Rigid3, y0: Rigid3, params: &HandEyeParams) -> (Rigid3, Rigid3, usize) {
    let (mut x, mut y) = (x0, y0);
    let mut r = residual_vector(loops, &x, &y, params);
    let mut cost = r.norm_squared();
    let mut lambda = 1e-3;
    let mut iterations = 0;
    for _ in 0..params.max_iterations {
        iterations += 1;
        let jac = jacobian(loops, &x, &y, params);
        let jtj: SMatrix<f64, 12, 12> = SMatrix::from_iterator((jac.transpose() * &jac).iter().copied());
        let jtr: SVector<f64, 12> = SVector::from_iterator((jac.transpose() * &r).iter().copied());
        let mut improved = false;
        for _ in 0..10 {
            let mut a = jtj;
            for i in 0..12 {
                a[(i, i)] += lambda * jtj[(i, i)].max(1e-12);
            }
            let Some(step) = a.cholesky().map(|c| c.solve(&(-jtr))) else {
                lambda *= 10.0;
                continue;
            };
            let (xn, yn) = apply(&x, &y, &step);
            let rn = residual_vector(loops, &xn, &yn, params);
            let cn = rn.norm_squared();
            if cn < cost {
                let gain = (cost - cn) / cost.max(f64::MIN_POSITIVE);
                (x, y, r, cost) = (xn, yn, rn, cn);
                lambda = (lambda / 10.0).max(1e-12);
                improved = true;
                if gain < 1e-12 || step.norm() < 1e-12 {
                    return (x, y, iterations);
                }
                break;
            }
            lambda *= 10.0;
        }
        if !improved {
            break;
        }
    }
    (x, y, iterations)
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;
    use zerobp_core::geometry::transform::{rotation_error, translation_error};
    use zerobp_core::rng::SplitMix64;

    fn rigid(w: [f64; 3], t: [f64; 3]) -> Rigid3 {
        Rigid3::from_parts(Translation3::new(t[0], t[1], t[2]), UnitQuaternion::from_scaled_axis(Vector3::from(w)))
    }

    /// A random perturbation whose rotation angle and translation length
    /// have RMS `sigma_rad` and `sigma_m` (per axis σ/√3).
    fn noise(rng: &mut SplitMix64, sigma_m: f64, sigma_rad: f64) -> Rigid3 {
        let g = |rng: &mut SplitMix64| [rng.normal(), rng.normal(), rng.normal()].map(|v| v / 3f64.sqrt());
        let w = g(rng).map(|v| v * sigma_rad);
        let t = g(rng).map(|v| v * sigma_m);
        rigid(w, t)
    }

    /// Stations of a realistic calibration: the flange tilted up to ±`tilt`
    /// about x and y and turned about z, over a 30 cm cube.
    fn stations(rng: &mut SplitMix64, n: usize, tilt: f64) -> Vec<Rigid3> {
        turned_stations(rng, n, tilt, std::f64::consts::FRAC_PI_2)
    }

    /// As [`stations`], turned up to ±`turn` about z.
    fn turned_stations(rng: &mut SplitMix64, n: usize, tilt: f64, turn: f64) -> Vec<Rigid3> {
        (0..n)
            .map(|_| {
                let u = |rng: &mut SplitMix64| 2.0 * rng.next_f64() - 1.0;
                rigid(
                    [tilt * u(rng), tilt * u(rng), turn * u(rng)],
                    [0.5 + 0.15 * u(rng), 0.15 * u(rng), 0.4 + 0.15 * u(rng)],
                )
            })
            .collect()
    }

    /// Pose pairs of a known setup with noise on both the robot's and the
    /// camera's poses.
    fn synthetic(
        mode: HandEyeMode,
        x: &Rigid3,
        y: &Rigid3,
        flanges: &[Rigid3],
        rng: &mut SplitMix64,
        sigma_m: f64,
        sigma_rad: f64,
    ) -> Vec<PosePair> {
        flanges
            .iter()
            .map(|base_from_flange| {
                let camera_from_target = match mode {
                    // base_from_flange · X · B = Y  ⇒  B = X⁻¹ · flange_from_base · Y
                    HandEyeMode::EyeInHand => x.inverse() * base_from_flange.inverse() * y,
                    // flange_from_base · X · B = Y  ⇒  B = X⁻¹ · base_from_flange · Y
                    HandEyeMode::EyeToHand => x.inverse() * base_from_flange * y,
                };
                PosePair {
                    base_from_flange: base_from_flange * noise(rng, sigma_m, sigma_rad),
                    camera_from_target: camera_from_target * noise(rng, sigma_m, sigma_rad),
                }
            })
            .collect()
    }

    fn eye_to_hand_setup() -> (Rigid3, Rigid3) {
        // Camera 1.2 m above the base looking down; target 5 cm off the flange.
        let base_from_camera = rigid([std::f64::consts::PI, 0.0, 0.1], [0.6, 0.05, 1.2]);
        let flange_from_target = rigid([0.0, 0.0, 0.3], [0.01, -0.02, 0.05]);
        (base_from_camera, flange_from_target)
    }

    #[test]
    fn eye_to_hand_recovers_within_half_a_millimetre() {
        let (x, y) = eye_to_hand_setup();
        for seed in 0..5u64 {
            let mut rng = SplitMix64::new(seed);
            let flanges = stations(&mut rng, 15, 0.5);
            let pairs = synthetic(HandEyeMode::EyeToHand, &x, &y, &flanges, &mut rng, 1e-4, 0.02_f64.to_radians());
            let s = calibrate_hand_eye(&pairs, HandEyeMode::EyeToHand, &HandEyeParams::default()).expect("solves");
            let (dr, dt) = (rotation_error(&s.solved, &x).to_degrees(), translation_error(&s.solved, &x) * 1e3);
            assert!(dr < 0.1 && dt < 0.5, "seed {seed}: {dr:.4}° {dt:.4} mm");
            assert!(s.warnings.is_empty(), "{:?}", s.warnings);
            assert!(s.residuals.rms_translation_mm < 1.0 && s.residuals.rms_rotation_deg < 0.2, "{:?}", s.residuals);
            assert!(s.residuals.rms_translation_mm <= s.closed_form.rms_translation_mm + 1e-9);
            assert_eq!(s.residuals.per_pair.len(), 15);
        }
    }

    #[test]
    fn eye_in_hand_recovers_within_half_a_millimetre() {
        let flange_from_camera = rigid([0.02, -0.01, 1.57], [0.04, 0.0, 0.08]);
        let base_from_target = rigid([0.0, 0.0, 0.4], [0.7, 0.1, 0.0]);
        let mut rng = SplitMix64::new(42);
        let flanges: Vec<Rigid3> = stations(&mut rng, 15, 0.5)
            .into_iter()
            .map(|f| f * rigid([std::f64::consts::PI, 0.0, 0.0], [0.0; 3]))
            .collect();
        let pairs = synthetic(
            HandEyeMode::EyeInHand,
            &flange_from_camera,
            &base_from_target,
            &flanges,
            &mut rng,
            1e-4,
            0.02_f64.to_radians(),
        );
        let s = calibrate_hand_eye(&pairs, HandEyeMode::EyeInHand, &HandEyeParams::default()).expect("solves");
        let dr = rotation_error(&s.solved, &flange_from_camera).to_degrees();
        let dt = translation_error(&s.solved, &flange_from_camera) * 1e3;
        assert!(dr < 0.1 && dt < 0.5, "{dr:.4}° {dt:.4} mm");
        assert!(translation_error(&s.nuisance, &base_from_target) < 1e-3);
        // At any station, the camera sees the target where the base has it.
        let p = &pairs[3];
        let base_from_camera = HandEyeMode::EyeInHand.base_from_camera(&s.solved, &p.base_from_flange);
        assert!(translation_error(&(base_from_camera * p.camera_from_target), &base_from_target) < 1e-3);
    }

    #[test]
    fn noise_free_pairs_are_solved_exactly_and_the_mode_matters() {
        let (x, y) = eye_to_hand_setup();
        let mut rng = SplitMix64::new(7);
        let flanges = stations(&mut rng, 6, 0.6);
        let pairs = synthetic(HandEyeMode::EyeToHand, &x, &y, &flanges, &mut rng, 0.0, 0.0);
        let s = calibrate_hand_eye(&pairs, HandEyeMode::EyeToHand, &HandEyeParams::default()).expect("solves");
        assert!(rotation_error(&s.solved, &x) < 1e-8 && translation_error(&s.solved, &x) < 1e-8);
        assert!(s.residuals.rms_translation_mm < 1e-5);
        // The same data read as eye-in-hand does not close its loops.
        let wrong = calibrate_hand_eye(&pairs, HandEyeMode::EyeInHand, &HandEyeParams::default()).expect("solves");
        assert!(wrong.residuals.rms_translation_mm > 1.0, "{:?}", wrong.residuals);
    }

    #[test]
    fn rotations_about_one_axis_are_degenerate() {
        let (x, y) = eye_to_hand_setup();
        let mut rng = SplitMix64::new(3);
        // The flange only turns about the base's z axis (a SCARA-like motion).
        let flanges: Vec<Rigid3> =
            (0..10).map(|k| rigid([0.0, 0.0, 0.3 * k as f64], [0.5 + 0.02 * k as f64, 0.01 * k as f64, 0.4])).collect();
        let pairs = synthetic(HandEyeMode::EyeToHand, &x, &y, &flanges, &mut rng, 0.0, 0.0);
        let e = calibrate_hand_eye(&pairs, HandEyeMode::EyeToHand, &HandEyeParams::default()).expect_err("degenerate");
        assert!(matches!(e, HandEyeError::Degenerate(DegeneracyWarning::ParallelAxes { .. })), "{e}");
        assert!(e.to_string().contains("two different axes"), "{e}");

        // Pure translations: no rotation at all.
        let flanges: Vec<Rigid3> = (0..6).map(|k| rigid([0.0; 3], [0.4 + 0.05 * k as f64, 0.0, 0.4])).collect();
        let pairs = synthetic(HandEyeMode::EyeToHand, &x, &y, &flanges, &mut rng, 0.0, 0.0);
        let e = calibrate_hand_eye(&pairs, HandEyeMode::EyeToHand, &HandEyeParams::default()).expect_err("degenerate");
        assert!(matches!(e, HandEyeError::Degenerate(DegeneracyWarning::SmallRotations { .. })), "{e}");
    }

    #[test]
    fn narrow_motions_solve_with_a_warning() {
        let (x, y) = eye_to_hand_setup();
        let mut rng = SplitMix64::new(11);
        // Tilts of at most ±4°: axes well spread but rotations small.
        let flanges = stations(&mut rng, 12, 0.07)
            .into_iter()
            .map(|f| {
                Rigid3::from_parts(
                    f.translation,
                    UnitQuaternion::from_scaled_axis(
                        f.rotation.scaled_axis().component_mul(&Vector3::new(1.0, 1.0, 0.05)),
                    ),
                )
            })
            .collect::<Vec<_>>();
        let pairs = synthetic(HandEyeMode::EyeToHand, &x, &y, &flanges, &mut rng, 0.0, 0.0);
        let s = calibrate_hand_eye(&pairs, HandEyeMode::EyeToHand, &HandEyeParams::default()).expect("solves");
        assert!(
            s.warnings.iter().any(|w| matches!(w, DegeneracyWarning::SmallRotations { .. })),
            "{:?} (max {:.1}°)",
            s.warnings,
            s.max_rotation_deg
        );
    }

    #[test]
    fn a_wide_turn_about_one_axis_with_little_tilt_warns_with_its_expected_error() {
        // ±120° about z but only ±3° of tilt: the widest angle between two
        // motions is large (small motions have tilted axes), yet the
        // translation along z is loose. The expected error says so, and
        // is the error one gets, give or take the luck of the noise.
        let (x, y) = eye_to_hand_setup();
        let loose =
            |s: &HandEyeSolution| s.warnings.iter().any(|w| matches!(w, DegeneracyWarning::LooseSolution { .. }));
        let (mut real, mut predicted) = ([0.0; 2], [0.0; 2]);
        let seeds = 0..8u64;
        let n = seeds.clone().count() as f64;
        for seed in seeds {
            let mut rng = SplitMix64::new(seed);
            let noisy = |rng: &mut SplitMix64, flanges: &[Rigid3]| {
                synthetic(HandEyeMode::EyeToHand, &x, &y, flanges, rng, 1e-4, 0.02_f64.to_radians())
            };
            let flanges = stations(&mut rng, 15, 0.5);
            let spread = noisy(&mut rng, &flanges);
            let s = calibrate_hand_eye(&spread, HandEyeMode::EyeToHand, &HandEyeParams::default()).expect("solves");
            assert!(!loose(&s) && s.expected.translation_mm < 0.2, "seed {seed}: {:?}", s.expected);

            let flanges = turned_stations(&mut rng, 15, 3f64.to_radians(), 120f64.to_radians());
            let narrow = noisy(&mut rng, &flanges);
            let s = calibrate_hand_eye(&narrow, HandEyeMode::EyeToHand, &HandEyeParams::default()).expect("solves");
            assert!(loose(&s), "seed {seed}: {:?} {:?} (spread {:.1}°)", s.warnings, s.expected, s.axis_spread_deg);
            assert!(s.axis_spread_deg > 20.0, "the widest angle alone does not see it: {:.1}°", s.axis_spread_deg);
            // The loosest direction is the turn's axis, z of the base.
            assert!(s.expected.loosest_direction[2].abs() > 0.9, "{:?}", s.expected);
            let (dt, dr) = (translation_error(&s.solved, &x) * 1e3, rotation_error(&s.solved, &x).to_degrees());
            real[0] += dt * dt / n;
            real[1] += dr * dr / n;
            predicted[0] += s.expected.translation_mm.powi(2) / n;
            predicted[1] += s.expected.rotation_deg.powi(2) / n;
            let text = s.warnings.iter().map(|w| w.to_string()).collect::<Vec<_>>().join("; ");
            assert!(text.contains("mm /") && text.contains("base frame"), "{text}");
        }
        let (real, predicted) = (real.map(f64::sqrt), predicted.map(f64::sqrt));
        for k in 0..2 {
            let ratio = predicted[k] / real[k];
            assert!((1.0 / 3.0..=3.0).contains(&ratio), "RMS real {real:?} vs expected {predicted:?} (mm, °)");
        }
        // Measured: RMS real 0.77 mm / 0.013°, expected 0.60 mm / 0.013°;
        // the well-spread sets 0.10–0.13 mm.
        assert!(predicted[0] > 0.4, "a loose set: {predicted:?}");
    }

    #[test]
    fn too_few_and_non_finite_pairs_are_named() {
        let p = PosePair { base_from_flange: Rigid3::identity(), camera_from_target: Rigid3::identity() };
        let e = calibrate_hand_eye(&[p, p], HandEyeMode::EyeToHand, &HandEyeParams::default()).expect_err("few");
        assert_eq!(e, HandEyeError::TooFewPairs { found: 2, required: 3 });
        let mut bad = p;
        bad.camera_from_target.translation.vector.x = f64::NAN;
        let e = calibrate_hand_eye(&[p, p, bad], HandEyeMode::EyeToHand, &HandEyeParams::default()).expect_err("nan");
        assert_eq!(e, HandEyeError::NonFinite { index: 2 });
    }

    proptest! {
        #![proptest_config(ProptestConfig::with_cases(24))]
        /// Any orientation of camera and target, at working distances: the
        /// camera 0.6–1.0 m from the stations' centre (eye-to-hand) or the
        /// target that far (eye-in-hand). The translation error of `X` grows
        /// with that lever arm (rotation noise × distance), so the bound is
        /// stated for the distances a cell has.
        #[test]
        fn any_setup_is_recovered_from_noisy_pairs(
            w in prop::array::uniform3(-3.0f64..3.0),
            wy in prop::array::uniform3(-3.0f64..3.0),
            dir in prop::array::uniform3(-1.0f64..1.0),
            distance in 0.6f64..1.0,
            near in prop::array::uniform3(-0.15f64..0.15),
            seed in 0u64..1000,
            eye_in_hand in any::<bool>(),
        ) {
            let mode = if eye_in_hand { HandEyeMode::EyeInHand } else { HandEyeMode::EyeToHand };
            let far = Vector3::new(0.5, 0.0, 0.4) + Vector3::from(dir).try_normalize(1e-6).unwrap_or_else(Vector3::z) * distance;
            let (x, y) = match mode {
                HandEyeMode::EyeToHand => (rigid(w, far.into()), rigid(wy, near)),
                HandEyeMode::EyeInHand => (rigid(w, near), rigid(wy, far.into())),
            };
            let mut rng = SplitMix64::new(seed);
            let flanges = stations(&mut rng, 15, 0.5);
            let pairs = synthetic(mode, &x, &y, &flanges, &mut rng, 1e-4, 0.02_f64.to_radians());
            let s = calibrate_hand_eye(&pairs, mode, &HandEyeParams::default()).expect("solves");
            let (dr, dt) = (rotation_error(&s.solved, &x).to_degrees(), translation_error(&s.solved, &x) * 1e3);
            prop_assert!(dr < 0.1 && dt < 0.5, "{:.4}° {:.4} mm", dr, dt);
            // The solution is a proper rigid transform.
            let det = s.solved.rotation.to_rotation_matrix().matrix().determinant();
            prop_assert!((det - 1.0).abs() < 1e-9);
        }
    }
}
