//! Point-to-plane ICP with a robust kernel, the final refinement of every
//! pose hypothesis.
//!
//! Design decision: the solver minimises one explicit cost,
//! `C(T) = mean_i ρ(min(|(T·sᵢ − qᵢ)·nᵢ|, d_max))` with `qᵢ` the nearest target
//! point (pairs farther than `d_max` count as `ρ(d_max)`), and accepts a
//! Gauss–Newton step only if `C` does not increase (halving it otherwise).
//! So ICP can never make a pose worse by its own measure — a property the
//! tests check — and the report says why it stopped instead of silently
//! returning after a fixed number of iterations.

use nalgebra::{Matrix6, Point3, Vector3, Vector6};
use serde::{Deserialize, Serialize};
use thiserror::Error;

use crate::geometry::spatial::KdTree3;
use crate::geometry::transform::Rigid3;

/// Robust loss on the point-to-plane residual; `scale_m` is in metres.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub enum RobustKernel {
    /// Plain least squares.
    L2,
    /// Quadratic inside `scale_m`, linear outside.
    Huber { scale_m: f64 },
    /// Bounded influence: residuals beyond `scale_m` are ignored.
    Tukey { scale_m: f64 },
    /// Heavy-tailed, never fully ignores a residual.
    Cauchy { scale_m: f64 },
}

impl RobustKernel {
    /// ρ(r), non-decreasing in |r|.
    pub fn loss(&self, r: f64) -> f64 {
        let a = r.abs();
        match *self {
            RobustKernel::L2 => 0.5 * a * a,
            RobustKernel::Huber { scale_m: k } => {
                if a <= k {
                    0.5 * a * a
                } else {
                    k * (a - 0.5 * k)
                }
            }
            RobustKernel::Tukey { scale_m: c } => {
                let c2 = c * c / 6.0;
                if a >= c { c2 } else { c2 * (1.0 - (1.0 - (a / c).powi(2)).powi(3)) }
            }
            RobustKernel::Cauchy { scale_m: c } => 0.5 * c * c * (1.0 + (a / c).powi(2)).ln(),
        }
    }

    /// IRLS weight ψ(r)/r.
    pub fn weight(&self, r: f64) -> f64 {
        let a = r.abs();
        match *self {
            RobustKernel::L2 => 1.0,
            RobustKernel::Huber { scale_m: k } => {
                if a <= k {
                    1.0
                } else {
                    k / a
                }
            }
            RobustKernel::Tukey { scale_m: c } => {
                if a >= c {
                    0.0
                } else {
                    (1.0 - (a / c).powi(2)).powi(2)
                }
            }
            RobustKernel::Cauchy { scale_m: c } => 1.0 / (1.0 + (a / c).powi(2)),
        }
    }

    fn scale(&self) -> Option<f64> {
        match *self {
            RobustKernel::L2 => None,
            RobustKernel::Huber { scale_m } | RobustKernel::Tukey { scale_m } | RobustKernel::Cauchy { scale_m } => {
                Some(scale_m)
            }
        }
    }
}

/// ICP settings. Lengths in metres, angles in radians.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct IcpParams {
    pub max_iterations: usize,
    /// Pairs farther apart than this are outliers (`d_max` above).
    pub max_correspondence_m: f64,
    pub kernel: RobustKernel,
    /// Converged when a step rotates less than this…
    pub min_step_rotation_rad: f64,
    /// …and translates less than this.
    pub min_step_translation_m: f64,
    /// At least this many inlier pairs are needed for a step.
    pub min_correspondences: usize,
}

impl IcpParams {
    /// Defaults scaled to a part of the given diameter: pairs beyond 10 % of
    /// the diameter are outliers, Tukey scale 5 % (at 2 % a start 5° off
    /// took twice the iterations, since most first residuals got no weight).
    pub fn for_diameter(diameter_m: f64) -> Self {
        Self {
            max_iterations: 40,
            max_correspondence_m: 0.1 * diameter_m,
            kernel: RobustKernel::Tukey { scale_m: 0.05 * diameter_m },
            // Sampled surfaces leave micro-steps of this size forever.
            min_step_rotation_rad: 1e-4,
            min_step_translation_m: 1e-5,
            min_correspondences: 6,
        }
    }
}

/// Why ICP stopped.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub enum IcpStop {
    /// The last accepted step was below both step thresholds.
    Converged,
    /// No step (even halved) reduced the cost: a local minimum.
    NoImprovement,
    /// Hit `max_iterations`.
    MaxIterations,
}

/// What ICP did.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct IcpReport {
    /// The refined `target_from_source`.
    pub target_from_source: Rigid3,
    pub iterations: usize,
    pub stop: IcpStop,
    /// Cost before the first and after the last step; `cost_history[k]` is
    /// the cost after k accepted steps, non-increasing.
    pub cost_history: Vec<f64>,
    /// RMS point-to-plane residual of the final inliers, metres.
    pub inlier_rmse_m: f64,
    /// Fraction of source points with a target point within `d_max`.
    pub inlier_fraction: f64,
}

impl IcpReport {
    pub fn converged(&self) -> bool {
        self.stop == IcpStop::Converged
    }
    pub fn initial_cost(&self) -> f64 {
        self.cost_history.first().copied().unwrap_or(f64::NAN)
    }
    pub fn final_cost(&self) -> f64 {
        self.cost_history.last().copied().unwrap_or(f64::NAN)
    }
}

/// Why ICP could not run.
#[derive(Debug, Error, Clone, PartialEq)]
pub enum IcpError {
    #[error("the {which} cloud is empty")]
    EmptyCloud { which: &'static str },
    #[error("target has {points} points but {normals} normals")]
    NormalsMismatch { points: usize, normals: usize },
    #[error("target has {points} points but its k-d tree indexes {tree}")]
    TreeMismatch { points: usize, tree: usize },
    #[error(
        "{found} correspondences within {max_correspondence_m} m at the initial pose, at least {required} required"
    )]
    TooFewCorrespondences { found: usize, required: usize, max_correspondence_m: f64 },
    #[error("invalid ICP parameter {name}: {value}")]
    InvalidParameter { name: &'static str, value: f64 },
}

/// A target surface prepared once (k-d tree built) and reusable across many
/// ICP runs, e.g. the cached CAD model against every scene instance.
#[derive(Debug)]
pub struct PlaneTarget<'a> {
    points: &'a [Point3<f64>],
    normals: &'a [Vector3<f64>],
    tree: TargetTree<'a>,
}

/// The target's k-d tree: built for it, or one the caller already holds
/// over the same points (a prepared model's).
#[derive(Debug)]
enum TargetTree<'a> {
    Owned(KdTree3),
    Borrowed(&'a KdTree3),
}

impl<'a> PlaneTarget<'a> {
    /// `points`: M×3 and `normals`: M unit vectors, target frame, metres.
    pub fn new(points: &'a [Point3<f64>], normals: &'a [Vector3<f64>]) -> Result<Self, IcpError> {
        Self::check(points, normals)?;
        Ok(Self { points, normals, tree: TargetTree::Owned(KdTree3::new(points)) })
    }

    /// [`Self::new`] with `tree`, already built over exactly `points` (a
    /// model's, reused by every registration instead of built per run).
    pub fn with_tree(
        points: &'a [Point3<f64>],
        normals: &'a [Vector3<f64>],
        tree: &'a KdTree3,
    ) -> Result<Self, IcpError> {
        Self::check(points, normals)?;
        if tree.len() != points.len() {
            return Err(IcpError::TreeMismatch { points: points.len(), tree: tree.len() });
        }
        Ok(Self { points, normals, tree: TargetTree::Borrowed(tree) })
    }

    fn check(points: &[Point3<f64>], normals: &[Vector3<f64>]) -> Result<(), IcpError> {
        if points.is_empty() {
            return Err(IcpError::EmptyCloud { which: "target" });
        }
        if points.len() != normals.len() {
            return Err(IcpError::NormalsMismatch { points: points.len(), normals: normals.len() });
        }
        Ok(())
    }

    fn tree(&self) -> &KdTree3 {
        match &self.tree {
            TargetTree::Owned(t) => t,
            TargetTree::Borrowed(t) => t,
        }
    }
}

struct Evaluation {
    cost: f64,
    /// (source index, target index, signed plane residual) of inliers.
    pairs: Vec<(usize, usize, f64)>,
}

fn evaluate(source: &[Point3<f64>], target: &PlaneTarget<'_>, pose: &Rigid3, p: &IcpParams) -> Evaluation {
    let cap = p.kernel.loss(p.max_correspondence_m);
    let mut cost = 0.0;
    let mut pairs = Vec::with_capacity(source.len());
    for (i, s) in source.iter().enumerate() {
        let x = pose * s;
        match target.tree().nearest_within(&x, p.max_correspondence_m) {
            Some(nb) => {
                let r = (x - target.points[nb.index]).dot(&target.normals[nb.index]);
                cost += p.kernel.loss(r.abs().min(p.max_correspondence_m));
                pairs.push((i, nb.index, r));
            }
            _ => cost += cap,
        }
    }
    Evaluation { cost: cost / source.len() as f64, pairs }
}

/// Refines `target_from_source` so that `source` (N×3, source frame, metres)
/// lies on the target surface.
pub fn icp_point_to_plane(
    source: &[Point3<f64>],
    target: &PlaneTarget<'_>,
    initial_target_from_source: &Rigid3,
    params: &IcpParams,
) -> Result<IcpReport, IcpError> {
    if source.is_empty() {
        return Err(IcpError::EmptyCloud { which: "source" });
    }
    let d_max = params.max_correspondence_m;
    if !(d_max.is_finite() && d_max > 0.0) {
        return Err(IcpError::InvalidParameter { name: "max_correspondence_m", value: d_max });
    }
    if let Some(s) = params.kernel.scale().filter(|s| !(s.is_finite() && *s > 0.0)) {
        return Err(IcpError::InvalidParameter { name: "kernel scale_m", value: s });
    }
    let required = params.min_correspondences.max(6);
    let mut pose = *initial_target_from_source;
    let mut eval = evaluate(source, target, &pose, params);
    if eval.pairs.len() < required {
        return Err(IcpError::TooFewCorrespondences { found: eval.pairs.len(), required, max_correspondence_m: d_max });
    }
    let mut history = vec![eval.cost];
    let mut stop = IcpStop::MaxIterations;
    let mut iterations = 0;
    while iterations < params.max_iterations {
        iterations += 1;
        let Some(step) = gauss_newton_step(source, target, &pose, &eval, params) else {
            stop = IcpStop::NoImprovement;
            break;
        };
        let mut accepted = None;
        let mut scale = 1.0;
        for _ in 0..6 {
            let candidate = step.scaled(scale) * pose;
            let e = evaluate(source, target, &candidate, params);
            if e.cost <= eval.cost && e.pairs.len() >= required {
                accepted = Some((candidate, e));
                break;
            }
            scale *= 0.5;
        }
        let Some((candidate, e)) = accepted else {
            stop = IcpStop::NoImprovement;
            break;
        };
        let small = step.rotation_rad * scale < params.min_step_rotation_rad
            && step.translation_m * scale < params.min_step_translation_m;
        pose = candidate;
        eval = e;
        history.push(eval.cost);
        if small {
            stop = IcpStop::Converged;
            break;
        }
    }
    let rmse = (eval.pairs.iter().map(|(_, _, r)| r * r).sum::<f64>() / eval.pairs.len().max(1) as f64).sqrt();
    Ok(IcpReport {
        target_from_source: pose,
        iterations,
        stop,
        cost_history: history,
        inlier_rmse_m: rmse,
        inlier_fraction: eval.pairs.len() as f64 / source.len() as f64,
    })
}

/// An incremental motion about a pivot (the centroid of the moved source),
/// which keeps the 6×6 system well conditioned far from the origin.
struct Step {
    omega: Vector3<f64>,
    v: Vector3<f64>,
    pivot: Point3<f64>,
    rotation_rad: f64,
    translation_m: f64,
}

impl Step {
    fn scaled(&self, s: f64) -> Rigid3 {
        let r = nalgebra::UnitQuaternion::from_scaled_axis(self.omega * s);
        let t = self.pivot.coords + self.v * s - r * self.pivot.coords;
        Rigid3::from_parts(t.into(), r)
    }
}

fn gauss_newton_step(
    source: &[Point3<f64>],
    target: &PlaneTarget<'_>,
    pose: &Rigid3,
    eval: &Evaluation,
    params: &IcpParams,
) -> Option<Step> {
    let mut pivot = Vector3::zeros();
    for (i, _, _) in &eval.pairs {
        pivot += (pose * source[*i]).coords;
    }
    let pivot = Point3::from(pivot / eval.pairs.len() as f64);
    let mut h = Matrix6::zeros();
    let mut g = Vector6::zeros();
    let mut total_w = 0.0;
    for &(i, j, r) in &eval.pairs {
        let w = params.kernel.weight(r);
        if w <= 0.0 {
            continue;
        }
        let x = pose * source[i] - pivot;
        let n = target.normals[j];
        let jac = Vector6::new(x.y * n.z - x.z * n.y, x.z * n.x - x.x * n.z, x.x * n.y - x.y * n.x, n.x, n.y, n.z);
        h += w * jac * jac.transpose();
        g += w * r * jac;
        total_w += w;
    }
    if total_w <= 0.0 {
        return None;
    }
    // Levenberg damping: directions the surface does not constrain (sliding
    // along a plane, spinning a cylinder) get a zero step instead of noise.
    let damping = 1e-9 * h.trace().max(f64::MIN_POSITIVE) + 1e-12;
    h += Matrix6::identity() * damping;
    let delta = h.cholesky()?.solve(&(-g));
    let omega = Vector3::new(delta[0], delta[1], delta[2]);
    let v = Vector3::new(delta[3], delta[4], delta[5]);
    if !delta.iter().all(|d| d.is_finite()) {
        return None;
    }
    Some(Step { rotation_rad: omega.norm(), translation_m: v.norm(), omega, v, pivot })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::mesh::fixtures::bracket;
    use nalgebra::{Isometry3, Translation3, UnitQuaternion};
    use proptest::prelude::*;

    fn setup() -> (Vec<Point3<f64>>, crate::geometry::mesh::SurfaceSamples, f64) {
        let mesh = bracket();
        let target = mesh.sample_surface(4000, 1);
        let source = mesh.sample_surface(1500, 2).points;
        (source, target, mesh.diameter())
    }

    fn offset(axis_angle: [f64; 3], t: [f64; 3]) -> Rigid3 {
        Isometry3::from_parts(
            Translation3::new(t[0], t[1], t[2]),
            UnitQuaternion::from_scaled_axis(Vector3::from(axis_angle)),
        )
    }

    proptest! {
        #![proptest_config(ProptestConfig::with_cases(24))]
        #[test]
        fn converges_from_10_degrees_and_1_cm(
            axis in prop::array::uniform3(-1.0f64..1.0),
            angle_deg in 0.0f64..10.0,
            dir in prop::array::uniform3(-1.0f64..1.0),
            dist in 0.0f64..0.01,
        ) {
            let axis = Vector3::from(axis).try_normalize(1e-6).unwrap_or(Vector3::x());
            let dir = Vector3::from(dir).try_normalize(1e-6).unwrap_or(Vector3::y());
            let (source, target, d) = setup();
            let plane = PlaneTarget::new(&target.points, &target.normals).expect("valid target");
            let mut params = IcpParams::for_diameter(d);
            // Start wide: a 10° rotation moves far points by ~1.6 cm.
            params.max_correspondence_m = 0.3 * d;
            params.kernel = RobustKernel::Huber { scale_m: 0.02 * d };
            let start = offset((axis * angle_deg.to_radians()).into(), (dir * dist).into());
            let report = icp_point_to_plane(&source, &plane, &start, &params).expect("runs");
            let identity = Rigid3::identity();
            prop_assert!(crate::geometry::transform::rotation_error(&report.target_from_source, &identity) < 0.5f64.to_radians(),
                "rotation error {:?}", report);
            prop_assert!(crate::geometry::transform::translation_error(&report.target_from_source, &identity) < 0.001);
            prop_assert!(report.cost_history.windows(2).all(|w| w[1] <= w[0]));
        }

        #[test]
        fn never_increases_its_cost(
            axis_angle in prop::array::uniform3(-0.6f64..0.6),
            t in prop::array::uniform3(-0.03f64..0.03),
            tukey in any::<bool>(),
        ) {
            // Far starts included: ICP may stop in a local minimum but never
            // ends worse than it began.
            let (source, target, d) = setup();
            let plane = PlaneTarget::new(&target.points, &target.normals).expect("valid target");
            let mut params = IcpParams::for_diameter(d);
            if !tukey {
                params.kernel = RobustKernel::Cauchy { scale_m: 0.01 * d };
            }
            if let Ok(report) = icp_point_to_plane(&source, &plane, &offset(axis_angle, t), &params) {
                prop_assert!(report.cost_history.windows(2).all(|w| w[1] <= w[0]));
                prop_assert!(report.final_cost() <= report.initial_cost());
            }
        }
    }

    #[test]
    fn a_borrowed_tree_gives_the_same_result_and_must_fit_the_points() {
        let (source, target, d) = setup();
        let own = PlaneTarget::new(&target.points, &target.normals).expect("valid");
        let tree = KdTree3::new(&target.points);
        let borrowed = PlaneTarget::with_tree(&target.points, &target.normals, &tree).expect("valid");
        let start = offset([0.05, 0.0, 0.02], [0.002, 0.0, 0.0]);
        let params = IcpParams::for_diameter(d);
        assert_eq!(
            icp_point_to_plane(&source, &own, &start, &params),
            icp_point_to_plane(&source, &borrowed, &start, &params)
        );
        let other = KdTree3::new(&target.points[1..]);
        assert_eq!(
            PlaneTarget::with_tree(&target.points, &target.normals, &other).map(|_| ()),
            Err(IcpError::TreeMismatch { points: target.points.len(), tree: target.points.len() - 1 })
        );
    }

    #[test]
    fn reports_convergence_and_residual() {
        let (source, target, d) = setup();
        let plane = PlaneTarget::new(&target.points, &target.normals).expect("valid");
        let report = icp_point_to_plane(
            &source,
            &plane,
            &offset([0.05, 0.0, 0.02], [0.002, 0.0, 0.0]),
            &IcpParams::for_diameter(d),
        )
        .expect("runs");
        assert!(report.converged(), "{report:?}");
        assert!(report.inlier_fraction > 0.99);
        // Residuals near edges (nearest target sample on the neighbouring
        // face) keep the RMS at a fraction of a millimetre; the pose itself is
        // within hundredths of a millimetre and degree (the convergence step).
        assert!(report.inlier_rmse_m < 5e-4, "{report:?}");
        assert!(crate::geometry::transform::translation_error(&report.target_from_source, &Rigid3::identity()) < 5e-5);
        let rot = crate::geometry::transform::rotation_error(&report.target_from_source, &Rigid3::identity());
        assert!(rot < 0.05f64.to_radians(), "{}°", rot.to_degrees());
    }

    #[test]
    fn errors_are_explicit() {
        let (source, target, d) = setup();
        let plane = PlaneTarget::new(&target.points, &target.normals).expect("valid");
        let far = Isometry3::translation(10.0, 0.0, 0.0);
        assert!(matches!(
            icp_point_to_plane(&source, &plane, &far, &IcpParams::for_diameter(d)),
            Err(IcpError::TooFewCorrespondences { found: 0, .. })
        ));
        assert!(matches!(
            icp_point_to_plane(&[], &plane, &Rigid3::identity(), &IcpParams::for_diameter(d)),
            Err(IcpError::EmptyCloud { which: "source" })
        ));
        assert!(matches!(
            PlaneTarget::new(&target.points, &target.normals[1..]),
            Err(IcpError::NormalsMismatch { .. })
        ));
        let mut bad = IcpParams::for_diameter(d);
        bad.max_correspondence_m = f64::NAN;
        assert!(matches!(
            icp_point_to_plane(&source, &plane, &Rigid3::identity(), &bad),
            Err(IcpError::InvalidParameter { .. })
        ));
    }

    #[test]
    fn kernels_are_monotone() {
        for k in [
            RobustKernel::L2,
            RobustKernel::Huber { scale_m: 0.01 },
            RobustKernel::Tukey { scale_m: 0.01 },
            RobustKernel::Cauchy { scale_m: 0.01 },
        ] {
            let mut prev = -1.0;
            for i in 0..100 {
                let l = k.loss(i as f64 * 0.0005);
                assert!(l >= prev);
                prev = l;
                assert!((0.0..=1.0).contains(&k.weight(i as f64 * 0.0005)));
            }
        }
    }
}
