//! Detection of a part's rotational symmetries from its mesh.
//!
//! Symmetries decide which poses are equivalent: ADD-S instead of ADD in the
//! evaluator, and grasp frames expanded over the symmetry group for picking.
//! They must be derived from the geometry, never assumed, and the test is
//! direct: rotate a surface sample and measure how far it lands from the
//! surface. Only candidate axes come from theory — every symmetry axis of a
//! surface passes through its area centroid and is a principal axis of its
//! second moments; an axis of order ≥ 3 makes the two moments across it
//! equal, and the 2-fold axes perpendicular to it then lie anywhere in that
//! plane and are searched by angle.

use nalgebra::{Matrix3, Point3, Rotation3, Unit, UnitQuaternion, Vector3};
use serde::{Deserialize, Serialize};

use crate::geometry::mesh::TriMesh;
use crate::geometry::spatial::KdTree3;
use crate::geometry::transform::Rigid3;

/// Settings of [`detect_symmetries`].
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct SymmetryParams {
    /// A rotation is a symmetry when the `quantile` of the distance of
    /// rotated surface points to the surface is at most this fraction of the
    /// diameter.
    pub tolerance_frac: f64,
    /// Quantile of the deviations that must be within tolerance (0.99: at
    /// most 1 % of the surface may differ, which still tolerates sampling
    /// effects at sharp edges but not a keyway or a cross hole).
    pub quantile: f64,
    /// Highest order n of a discrete rotation (2π/n) tested per axis.
    pub max_order: u32,
    /// Surface points that are rotated and measured.
    pub probe_points: usize,
    /// Surface points the rotated probes are measured against.
    pub reference_points: usize,
    pub seed: u64,
}

impl Default for SymmetryParams {
    fn default() -> Self {
        Self {
            tolerance_frac: 0.01,
            quantile: 0.99,
            max_order: 64,
            probe_points: 1500,
            reference_points: 30_000,
            seed: 0x5eed_5e11,
        }
    }
}

/// A continuous rotational symmetry: any rotation about `axis` through
/// `point` maps the part onto itself.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct ContinuousSymmetry {
    /// Unit axis, model frame.
    pub axis: Vector3<f64>,
    /// A point on the axis, model frame, metres (BOP's `offset`).
    pub point: Point3<f64>,
}

/// The symmetry group of a part as BOP lists it: continuous axes, and the
/// discrete transforms (`model_from_model`, identity excluded) that are
/// symmetries on their own or combined with the continuous ones.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
pub struct Symmetries {
    pub continuous: Vec<ContinuousSymmetry>,
    pub discrete: Vec<Rigid3>,
}

impl Symmetries {
    pub fn is_asymmetric(&self) -> bool {
        self.continuous.is_empty() && self.discrete.is_empty()
    }

    /// A one-line description such as `continuous about (0,0,1) + 1 discrete`.
    pub fn summary(&self) -> String {
        if self.is_asymmetric() {
            return "none".into();
        }
        let mut parts = Vec::new();
        for c in &self.continuous {
            parts.push(format!("continuous about ({:.3}, {:.3}, {:.3})", c.axis.x, c.axis.y, c.axis.z));
        }
        if !self.discrete.is_empty() {
            parts.push(format!("{} discrete", self.discrete.len()));
        }
        parts.join(" + ")
    }
}

/// The distance measure between a rotated sample and the surface.
struct Probe {
    probes: Vec<(Point3<f64>, Vector3<f64>)>,
    reference: Vec<Point3<f64>>,
    reference_normals: Vec<Vector3<f64>>,
    tree: KdTree3,
    /// Typical spacing of the reference sample: tangential offsets up to a
    /// few spacings are sampling, not geometry.
    spacing: f64,
    tolerance: f64,
    quantile: f64,
}

impl Probe {
    fn new(mesh: &TriMesh, diameter: f64, p: &SymmetryParams) -> Self {
        let reference = mesh.sample_surface(p.reference_points, p.seed);
        let probes = mesh.sample_surface(p.probe_points, p.seed ^ 0x9e37_79b9);
        let spacing = (mesh.area() / p.reference_points as f64).sqrt();
        Self {
            probes: probes.points.into_iter().zip(probes.normals).collect(),
            tree: KdTree3::new(&reference.points),
            reference: reference.points,
            reference_normals: reference.normals,
            spacing,
            tolerance: p.tolerance_frac * diameter,
            quantile: p.quantile.clamp(0.5, 1.0),
        }
    }

    /// Distance of one rotated probe from the surface, metres: the smallest
    /// point-to-plane distance to one of its nearest reference samples that
    /// faces the same way and lies within two sample spacings along the
    /// plane (so a probe near an edge is measured against its own face, not
    /// the neighbouring one), else the plain distance to the nearest sample.
    fn one_deviation(&self, s: &Rigid3, p: &Point3<f64>, n: &Vector3<f64>) -> f64 {
        let x = s * p;
        let nx = s.rotation * n;
        let mut best = f64::INFINITY;
        let mut facing_found = false;
        for nb in self.tree.knn(&x, 8) {
            let d = x - self.reference[nb.index];
            let rn = self.reference_normals[nb.index];
            let facing = nx.dot(&rn);
            if facing <= 0.0 {
                continue;
            }
            facing_found = true;
            let normal_part = d.dot(&rn).abs();
            let tangential = (d.norm_squared() - normal_part * normal_part).max(0.0).sqrt();
            best = best.min(if facing > 0.7 && tangential <= 2.0 * self.spacing { normal_part } else { d.norm() });
        }
        if facing_found {
            return best;
        }
        // Only opposite-facing surface close by (the far side of a thin wall,
        // the other flank of a thread): the distance to the nearest surface
        // that faces the same way, if there is one within tolerance.
        self.tree
            .within(&x, self.tolerance)
            .iter()
            .filter(|nb| nx.dot(&self.reference_normals[nb.index]) > 0.0)
            .map(|nb| nb.distance)
            .next()
            .unwrap_or(self.tolerance * 1.01)
    }

    /// Quantile of the deviation of the rotated probes, metres;
    /// `stride` > 1 screens with a subset. Stops early (returns ∞) once the
    /// percentile cannot pass any more.
    fn deviation(&self, s: &Rigid3, stride: usize) -> f64 {
        let count = self.probes.len().div_ceil(stride);
        let allowed_bad = ((1.0 - self.quantile) * count as f64).floor() as usize;
        let mut bad = 0usize;
        let mut devs = Vec::with_capacity(count);
        for (p, n) in self.probes.iter().step_by(stride) {
            let dev = self.one_deviation(s, p, n);
            if dev > self.tolerance {
                bad += 1;
                if bad > allowed_bad {
                    return f64::INFINITY;
                }
            }
            devs.push(dev);
        }
        self.quantile_of(devs)
    }

    fn quantile_of(&self, mut devs: Vec<f64>) -> f64 {
        devs.sort_by(f64::total_cmp);
        let at = ((devs.len() as f64 * self.quantile).ceil() as usize).saturating_sub(1);
        devs[at.min(devs.len() - 1)]
    }

    /// The quantile without early exit (for explanations).
    fn deviation_full(&self, s: &Rigid3) -> f64 {
        let devs: Vec<f64> = self.probes.iter().map(|(p, n)| self.one_deviation(s, p, n)).collect();
        self.quantile_of(devs)
    }

    fn passes(&self, s: &Rigid3) -> bool {
        self.deviation(s, 4) <= self.tolerance && self.deviation(s, 1) <= self.tolerance
    }
}

/// Rotation by `angle` about `axis` through `point`, as `model_from_model`.
pub fn rotation_about(axis: &Vector3<f64>, point: &Point3<f64>, angle: f64) -> Rigid3 {
    let r = UnitQuaternion::from_axis_angle(&Unit::new_normalize(*axis), angle);
    Rigid3::from_parts((point.coords - r * point.coords).into(), r)
}

/// What a single axis carries.
#[derive(Debug, Clone, Copy, PartialEq)]
enum AxisOrder {
    Continuous,
    /// n-fold (n ≥ 1; 1 = nothing).
    Discrete(u32),
}

impl AxisOrder {
    fn rank(self) -> u32 {
        match self {
            AxisOrder::Continuous => u32::MAX,
            AxisOrder::Discrete(n) => n,
        }
    }
}

/// Detects continuous and discrete rotational symmetries of `mesh`.
pub fn detect_symmetries(mesh: &TriMesh, params: &SymmetryParams) -> Symmetries {
    let diameter = mesh.diameter();
    let probe = Probe::new(mesh, diameter, params);
    let centroid = mesh.surface_centroid();
    let (axes, moments) = surface_moments(mesh, &centroid);
    let order_of = |axis: &Vector3<f64>| {
        if is_continuous(&probe, axis, &centroid) {
            AxisOrder::Continuous
        } else {
            AxisOrder::Discrete(highest_order(&probe, axis, &centroid, params.max_order).unwrap_or(1))
        }
    };

    let scale = moments.iter().copied().fold(0.0, f64::max).max(f64::MIN_POSITIVE);
    // Loose on purpose: a real tessellation of a symmetric part is not
    // exactly symmetric, and a false "equal" only costs an extra search.
    let close = |a: f64, b: f64| (a - b).abs() / scale < 0.02;
    if close(moments[0], moments[1]) && close(moments[1], moments[2]) {
        return detect_isotropic(mesh, &probe, &centroid, params.max_order);
    }
    let orders = axes.map(|a| order_of(&a));
    // The axis whose perpendicular moments agree (if any) is the only one that
    // can carry order ≥ 3; otherwise the highest-order principal axis.
    let distinct = (0..3).find(|&k| close(moments[(k + 1) % 3], moments[(k + 2) % 3]));
    let main = distinct.unwrap_or_else(|| (0..3).max_by_key(|&k| (orders[k].rank(), 3 - k)).unwrap_or(0));
    let axis = axes[main];
    let flip = match distinct {
        Some(k) => in_plane_two_fold_axes(&probe, &axes[(k + 1) % 3], &axes[(k + 2) % 3], &centroid).into_iter().next(),
        None => (1..3).map(|d| (main + d) % 3).find(|&k| orders[k] == AxisOrder::Discrete(2)).map(|k| axes[k]),
    };
    let half_turn = std::f64::consts::PI;
    match orders[main] {
        AxisOrder::Continuous => Symmetries {
            continuous: vec![ContinuousSymmetry { axis, point: centroid }],
            // BOP lists the flip of a body of revolution as one discrete element.
            discrete: flip.map(|f| rotation_about(&f, &centroid, half_turn)).into_iter().collect(),
        },
        AxisOrder::Discrete(n) => Symmetries {
            continuous: Vec::new(),
            discrete: dihedral_or_cyclic(&axis, n, flip.as_ref(), &centroid)
                .into_iter()
                .filter(|g| probe.passes(g))
                .collect(),
        },
    }
}

/// The turns by 2π/n (n = 2, 3, 4, 6) about the surface's principal axes
/// and the half turns about the diagonals between two principal axes, all
/// through the surface centroid, that pass the test of `params`. With loose
/// `params` these are the near-symmetries a registration must tell apart
/// (a square flange turned about its diagonal), which the group search of
/// [`detect_symmetries`] does not visit once it has settled on an axis.
pub fn principal_turns(mesh: &TriMesh, params: &SymmetryParams) -> Vec<Rigid3> {
    let probe = Probe::new(mesh, mesh.diameter(), params);
    let c = mesh.surface_centroid();
    let (axes, _) = surface_moments(mesh, &c);
    let tau = std::f64::consts::TAU;
    let mut candidates: Vec<Rigid3> = Vec::new();
    for a in &axes {
        for n in [2u32, 3, 4, 6] {
            for k in 1..n {
                candidates.push(rotation_about(a, &c, tau * k as f64 / n as f64));
            }
        }
    }
    for (i, j) in [(0, 1), (1, 2), (0, 2)] {
        for sign in [1.0, -1.0] {
            candidates.push(rotation_about(&(axes[i] + sign * axes[j]), &c, tau / 2.0));
        }
    }
    let mut out: Vec<Rigid3> = Vec::new();
    for g in candidates {
        if !out.iter().any(|o| o.rotation.angle_to(&g.rotation) < 1e-6) && probe.passes(&g) {
            out.push(g);
        }
    }
    out
}

/// C_n about `axis` (rotations 2πk/n, k = 1..n−1), plus with a perpendicular
/// `flip` axis the n flips of D_n at angles πk/n from it. Built in closed form
/// so that the group is exact, not accumulated from noisy products.
fn dihedral_or_cyclic(axis: &Vector3<f64>, n: u32, flip: Option<&Vector3<f64>>, c: &Point3<f64>) -> Vec<Rigid3> {
    let mut out: Vec<Rigid3> =
        (1..n).map(|k| rotation_about(axis, c, std::f64::consts::TAU * k as f64 / n as f64)).collect();
    if let Some(f) = flip {
        // Make the flip axis exactly perpendicular to the main axis.
        let f = (f - axis * axis.dot(f)).normalize();
        for k in 0..n {
            let turn = UnitQuaternion::from_axis_angle(
                &Unit::new_normalize(*axis),
                std::f64::consts::PI * k as f64 / n as f64,
            );
            out.push(rotation_about(&(turn * f), c, std::f64::consts::PI));
        }
    }
    out
}

/// Parts whose second moments are equal in every direction (cubes, spheres,
/// regular polyhedra): the moments say nothing about the axes, so candidates
/// are the directions from the centroid to vertices and edge midpoints and
/// the face normals (the 3-, 2- and 4-fold axes of a cube), and the group is
/// closed numerically.
fn detect_isotropic(mesh: &TriMesh, probe: &Probe, centroid: &Point3<f64>, max_order: u32) -> Symmetries {
    let mut candidates: Vec<Vector3<f64>> = Vec::new();
    let v = mesh.vertices();
    for t in mesh.triangles() {
        let [a, b, c] = t.map(|i| v[i as usize]);
        let dirs = [a - centroid, nalgebra::center(&a, &b) - centroid, (b - a).cross(&(c - a))];
        for d in dirs {
            let Some(d) = d.try_normalize(1e-12) else { continue };
            if candidates.len() < 400 && !candidates.iter().any(|c| c.cross(&d).norm() < 0.01) {
                candidates.push(d);
            }
        }
    }
    let mut continuous: Vec<Vector3<f64>> = Vec::new();
    let mut generators = Vec::new();
    for axis in candidates {
        if is_continuous(probe, &axis, centroid) {
            if !continuous.iter().any(|c| c.cross(&axis).norm() < 0.05) {
                continuous.push(axis);
            }
        } else if let Some(n) = highest_order(probe, &axis, centroid, max_order.min(6)) {
            generators.push(rotation_about(&axis, centroid, std::f64::consts::TAU / n as f64));
        }
    }
    if !continuous.is_empty() {
        // A sphere (or a body of revolution that happens to be isotropic):
        // its axes say it all.
        continuous.truncate(3);
        return Symmetries {
            continuous: continuous.iter().map(|a| ContinuousSymmetry { axis: *a, point: *centroid }).collect(),
            discrete: Vec::new(),
        };
    }
    Symmetries { continuous: Vec::new(), discrete: close_group(&generators, probe) }
}

/// Per-axis evidence behind [`detect_symmetries`], for `zerobp cad info
/// --explain`: why a part was (not) found symmetric.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct AxisEvidence {
    /// Principal axis, model frame.
    pub axis: Vector3<f64>,
    /// Second moment about the centroid along this axis, m².
    pub moment_m2: f64,
    /// Largest quantile deviation over the continuous-test angles, m.
    pub continuous_deviation_m: f64,
    /// (order n, deviation of the 2π/n rotation in m) for the best three
    /// orders n ≤ 12.
    pub best_orders: Vec<(u32, f64)>,
}

/// The tolerance in metres and the evidence for each principal axis.
pub fn explain_symmetries(mesh: &TriMesh, params: &SymmetryParams) -> (f64, Vec<AxisEvidence>) {
    let probe = Probe::new(mesh, mesh.diameter(), params);
    let centroid = mesh.surface_centroid();
    let (axes, moments) = surface_moments(mesh, &centroid);
    let full = |s: &Rigid3| probe.deviation_full(s);
    let evidence = (0..3)
        .map(|k| {
            let axis = axes[k];
            let continuous_deviation_m =
                CONTINUOUS_TEST_ANGLES.iter().map(|&a| full(&rotation_about(&axis, &centroid, a))).fold(0.0, f64::max);
            // Low orders only: rotations by 2π/n for large n are close to
            // the identity and look good on any part.
            let mut orders: Vec<(u32, f64)> = (2..=params.max_order.min(12))
                .map(|n| (n, full(&rotation_about(&axis, &centroid, std::f64::consts::TAU / n as f64))))
                .collect();
            orders.sort_by(|a, b| a.1.total_cmp(&b.1));
            orders.truncate(3);
            AxisEvidence { axis, moment_m2: moments[k], continuous_deviation_m, best_orders: orders }
        })
        .collect();
    (probe.tolerance, evidence)
}

/// Angles of the continuous test: no simple fraction of a turn.
const CONTINUOUS_TEST_ANGLES: [f64; 5] = [0.29, 0.77, 1.31, 2.03, 2.71];

fn is_continuous(probe: &Probe, axis: &Vector3<f64>, c: &Point3<f64>) -> bool {
    CONTINUOUS_TEST_ANGLES.iter().all(|&a| probe.passes(&rotation_about(axis, c, a)))
}

/// The largest n ≤ `max_order` such that *every* rotation 2πk/n about the
/// axis is a symmetry: the whole cyclic group is checked, because a small
/// feature (a keyway) lets rotations close to the identity pass while
/// rotations far from it fail, and a partial group is no symmetry group.
fn highest_order(probe: &Probe, axis: &Vector3<f64>, c: &Point3<f64>, max_order: u32) -> Option<u32> {
    let turn = std::f64::consts::TAU;
    (2..=max_order)
        .rev()
        .find(|&n| (1..=n / 2).all(|k| probe.passes(&rotation_about(axis, c, turn * k as f64 / n as f64))))
}

/// 2-fold axes in the plane spanned by `u`, `v`: a 1° scan, then a golden
/// section refinement around each passing run.
fn in_plane_two_fold_axes(probe: &Probe, u: &Vector3<f64>, v: &Vector3<f64>, c: &Point3<f64>) -> Vec<Vector3<f64>> {
    let dir = |deg: f64| {
        let a = deg.to_radians();
        u * a.cos() + v * a.sin()
    };
    let flip = |deg: f64| rotation_about(&dir(deg), c, std::f64::consts::PI);
    let scores: Vec<f64> = (0..180).map(|d| probe.deviation(&flip(d as f64), 6)).collect();
    let mut found = Vec::new();
    for d in 0..180usize {
        let (prev, next) = (scores[(d + 179) % 180], scores[(d + 1) % 180]);
        // Local minima of the screen that are close to passing.
        if scores[d] <= prev && scores[d] < next && scores[d] <= 3.0 * probe.tolerance {
            let best = golden_min(|x| probe.deviation(&flip(x), 3), d as f64 - 1.0, d as f64 + 1.0);
            if probe.passes(&flip(best)) {
                found.push(dir(best));
            }
        }
    }
    found
}

fn golden_min(f: impl Fn(f64) -> f64, mut a: f64, mut b: f64) -> f64 {
    let g = 0.618_033_988_75;
    for _ in 0..12 {
        let (x1, x2) = (b - g * (b - a), a + g * (b - a));
        if f(x1) <= f(x2) { b = x2 } else { a = x1 }
    }
    0.5 * (a + b)
}

/// Principal axes (unit) and second moments of the mesh surface about `c`,
/// integrated exactly over the triangles (no sampling noise: a symmetric
/// mesh yields exactly its symmetry axes).
fn surface_moments(mesh: &TriMesh, c: &Point3<f64>) -> ([Vector3<f64>; 3], [f64; 3]) {
    let mut cov = Matrix3::zeros();
    let mut total = 0.0;
    for t in mesh.triangles() {
        let [a, b, d] = t.map(|i| mesh.vertices()[i as usize] - c);
        let area = 0.5 * (b - a).cross(&(d - a)).norm();
        let sum = a + b + d;
        // ∫ x xᵀ dA over a triangle = A/12 · (Σ vᵢvᵢᵀ + (Σ vᵢ)(Σ vᵢ)ᵀ).
        cov += area / 12.0 * (a * a.transpose() + b * b.transpose() + d * d.transpose() + sum * sum.transpose());
        total += area;
    }
    cov /= total.max(f64::MIN_POSITIVE);
    let eig = cov.symmetric_eigen();
    let axes = [0, 1, 2].map(|k| eig.eigenvectors.column(k).into_owned().normalize());
    (axes, [eig.eigenvalues[0], eig.eigenvalues[1], eig.eigenvalues[2]])
}

/// All products of the generators (identity excluded), deduplicated, capped
/// at 240 elements, each verified against the surface.
fn close_group(generators: &[Rigid3], probe: &Probe) -> Vec<Rigid3> {
    let same = |a: &Rigid3, b: &Rigid3| a.rotation.angle_to(&b.rotation) < 2e-3;
    let mut group = vec![Rigid3::identity()];
    let mut frontier = group.clone();
    while !frontier.is_empty() && group.len() < 240 {
        let mut next = Vec::new();
        for g in &frontier {
            for h in generators {
                let mut x = h * g;
                // Snap the rotation: products accumulate drift.
                if let Some(r) = crate::geometry::transform::project_to_so3(x.rotation.to_rotation_matrix().matrix()) {
                    x.rotation = UnitQuaternion::from_rotation_matrix(&Rotation3::from_matrix_unchecked(*r.matrix()));
                }
                if !group.iter().any(|y| same(y, &x)) && !next.iter().any(|y| same(y, &x)) {
                    next.push(x);
                }
            }
        }
        group.extend(next.iter().copied());
        frontier = next;
    }
    group.retain(|g| !same(g, &Rigid3::identity()));
    // Products of near-symmetries can drift out of tolerance; keep only
    // those that hold on the surface.
    group.retain(|g| probe.passes(g));
    group
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;
    use crate::geometry::mesh::TriMesh;

    /// A closed prism over a regular n-gon (or a cylinder for large n),
    /// axis z, centred at `centre`.
    pub(crate) fn prism(n: usize, radius: f64, height: f64, centre: Point3<f64>) -> TriMesh {
        let mut v = Vec::new();
        for k in 0..n {
            let a = std::f64::consts::TAU * k as f64 / n as f64;
            for z in [-height / 2.0, height / 2.0] {
                v.push(centre + Vector3::new(radius * a.cos(), radius * a.sin(), z));
            }
        }
        v.push(centre + Vector3::new(0.0, 0.0, -height / 2.0));
        v.push(centre + Vector3::new(0.0, 0.0, height / 2.0));
        let (bottom, top) = (2 * n as u32, 2 * n as u32 + 1);
        let mut t = Vec::new();
        for k in 0..n as u32 {
            let (a0, a1) = (2 * k, 2 * k + 1);
            let (b0, b1) = (2 * ((k + 1) % n as u32), 2 * ((k + 1) % n as u32) + 1);
            t.push([a0, b0, b1]);
            t.push([a0, b1, a1]);
            t.push([bottom, b0, a0]);
            t.push([top, a1, b1]);
        }
        TriMesh::try_new(v, t).expect("valid prism")
    }

    fn quick() -> SymmetryParams {
        SymmetryParams { probe_points: 800, reference_points: 12_000, max_order: 24, ..SymmetryParams::default() }
    }

    #[test]
    fn cuboid_has_three_flips() {
        let m = TriMesh::cuboid(Point3::new(0.0, 0.0, 0.0), Point3::new(0.06, 0.04, 0.02));
        let s = detect_symmetries(&m, &quick());
        assert!(s.continuous.is_empty());
        assert_eq!(s.discrete.len(), 3, "{s:?}");
        for g in &s.discrete {
            assert!((g.rotation.angle() - std::f64::consts::PI).abs() < 1e-2);
            // Rotations about the centre (0.03, 0.02, 0.01) fix the centre.
            assert!((g * Point3::new(0.03, 0.02, 0.01) - Point3::new(0.03, 0.02, 0.01)).norm() < 1e-6);
        }
    }

    #[test]
    fn hexagonal_prism_is_dihedral_of_order_twelve() {
        let m = prism(6, 0.03, 0.015, Point3::new(0.01, -0.02, 0.005));
        let s = detect_symmetries(&m, &quick());
        assert!(s.continuous.is_empty(), "{s:?}");
        // D6: 5 rotations about z + 6 flips.
        assert_eq!(s.discrete.len(), 11, "{}", s.summary());
    }

    #[test]
    fn cylinder_is_continuous_with_a_flip() {
        let m = prism(180, 0.02, 0.05, Point3::origin());
        let s = detect_symmetries(&m, &quick());
        assert_eq!(s.continuous.len(), 1, "{s:?}");
        assert!(s.continuous[0].axis.cross(&Vector3::z()).norm() < 1e-2);
        assert_eq!(s.discrete.len(), 1);
    }

    #[test]
    fn cube_has_the_rotation_group_of_order_24() {
        let m = TriMesh::cuboid(Point3::new(-0.02, -0.02, -0.02), Point3::new(0.02, 0.02, 0.02));
        let s = detect_symmetries(&m, &quick());
        assert!(s.continuous.is_empty());
        assert_eq!(s.discrete.len(), 23, "{}", s.summary());
    }

    #[test]
    fn bracket_has_none() {
        let p = Point3::new;
        let m = TriMesh::cuboid(p(0.0, 0.0, 0.0), p(0.08, 0.04, 0.006))
            .merged(&TriMesh::cuboid(p(0.0, 0.0, 0.0), p(0.006, 0.04, 0.05)));
        let s = detect_symmetries(&m, &quick());
        assert!(s.is_asymmetric(), "{s:?}");
    }

    #[test]
    fn a_small_key_breaks_a_symmetry() {
        // A cylinder with a 5 mm key on its side: not continuous any more.
        let key = TriMesh::cuboid(Point3::new(0.019, -0.0025, -0.02), Point3::new(0.025, 0.0025, 0.02));
        let m = prism(180, 0.02, 0.05, Point3::origin()).merged(&key);
        let s = detect_symmetries(&m, &quick());
        assert!(s.continuous.is_empty(), "{}", s.summary());
        // The flip about the key's radial axis (x) survives.
        assert!(s.discrete.len() <= 1, "{}", s.summary());
    }

    #[test]
    fn principal_turns_of_a_keyed_square_plate() {
        // 40 × 40 × 4 mm with a 4 × 4 × 2 mm key near one corner on top: no
        // symmetry, but every turn of the square is one loosely.
        let plate = TriMesh::cuboid(Point3::new(-0.02, -0.02, -0.002), Point3::new(0.02, 0.02, 0.002));
        let key = TriMesh::cuboid(Point3::new(0.013, 0.013, 0.002), Point3::new(0.017, 0.017, 0.004));
        let m = plate.merged(&key);
        assert!(principal_turns(&m, &quick()).is_empty(), "the key breaks every exact turn");
        let loose = SymmetryParams { tolerance_frac: 0.05, quantile: 0.8, ..quick() };
        let turns = principal_turns(&m, &loose);
        let about = |axis: Vector3<f64>, angle: f64| {
            turns.iter().any(|t| {
                t.rotation.angle_to(&UnitQuaternion::from_axis_angle(&Unit::new_normalize(axis), angle)) < 0.05
            })
        };
        use std::f64::consts::{FRAC_PI_2, PI};
        assert!(about(Vector3::z(), FRAC_PI_2), "quarter turn about the normal: {}", turns.len());
        assert!(about(Vector3::new(1.0, 1.0, 0.0), PI), "half turn about a diagonal: {}", turns.len());
        assert!(about(Vector3::new(1.0, -1.0, 0.0), PI), "half turn about the other diagonal: {}", turns.len());
    }
}
