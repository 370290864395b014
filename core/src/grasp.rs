//! Grasp choice: the best *pickable* grasp of a cycle, in the robot's base
//! frame, or an explicit NoPick with the reasons counted.
//!
//! The key decision is **what is tested, and in which order**. A pose
//! estimate is only worth sending when the gripper can actually get there,
//! so every (candidate pose, grasp) pair runs through the same cheap-first
//! gauntlet and the first failure is counted: the grasp point outside the
//! bin's inner rectangle → the approach tilted beyond the limit from the
//! bin's vertical → out of the robot's reach → the gripper's volume, swept
//! back along its approach axis by the approach distance (so the approach
//! and the retraction are checked too), against the bin walls and floor →
//! the same swept volume against the scene point cloud. Only survivors are
//! ranked, by a configurable [`PickStrategy`] as industrial pickers offer
//! it (highest part, highest grasp, best score, or a weighted mix with the
//! clearance). Everything is evaluated, nothing short-circuits, so a NoPick
//! reports how many grasps fell at each hurdle — the operator needs to know
//! whether the bin is empty, the parts lie against the walls, or the pile is
//! too tangled.
//!
//! Two consequences of testing against the raw scene cloud:
//!
//! - The target's own points must not count as obstacles. They are the
//!   scene points within `own_tolerance_m` of the *posed model* (its surface
//!   samples put into the camera frame by the candidate's pose); everything
//!   else — other parts, the floor, unexplained clutter — is an obstacle.
//!   An estimate that is a few millimetres off therefore still finds its
//!   own surface, and a wrong estimate mostly collides with the part that is
//!   really there.
//! - Occlusion needs no special case: a part buried under another has the
//!   other's points inside the gripper's swept volume.
//!
//! Grasps are defined once in the model frame and expanded over the part's
//! symmetry group ([`expand_over_symmetries`]): a pose estimate of a
//! symmetric part is only defined up to that group, and so is where the
//! grasp lands. A part without a grasp file gets automatic suction grasps on
//! its flattest well-supported surface patches ([`default_suction_grasps`]).
//!
//! Frames: the gripper frame has its origin at the tool centre point (the
//! suction cup's lip centre, or the centre between the jaw fingertips) and
//! `+z` along the approach, i.e. pointing *into* the part; a jaw closes
//! along `x`. Metres and radians throughout.

use std::collections::BTreeMap;

use nalgebra::{Point3, Rotation3, Translation3, Unit, UnitQuaternion, Vector3};
use serde::{Deserialize, Serialize};
use thiserror::Error;

use crate::frame::bin::BinBox;
use crate::frame::depth::DepthFrame;
use crate::geometry::cloud::{farthest_point_sample, pca_normal};
use crate::geometry::spatial::KdTree3;
use crate::geometry::symmetry::{Symmetries, rotation_about};
use crate::geometry::transform::Rigid3;

/// Why a gripper, grasp or grasp set is invalid.
#[derive(Debug, Error, Clone, PartialEq)]
pub enum GraspError {
    /// A gripper dimension that must be positive and finite is not.
    #[error("gripper '{gripper}': {what} must be positive and finite, got {value}")]
    BadDimension { gripper: String, what: &'static str, value: f64 },
    /// An approach or closing direction of zero length or not finite.
    #[error("grasp '{grasp}': {what} is not a usable direction")]
    BadDirection { grasp: String, what: &'static str },
    /// The closing direction is parallel to the approach.
    #[error("grasp '{grasp}': the closing direction is parallel to the approach")]
    ClosingAlongApproach { grasp: String },
    /// A position that is not finite.
    #[error("grasp '{grasp}': the position is not finite")]
    BadPosition { grasp: String },
    /// A jaw grasp asks for more opening than the gripper has.
    #[error("grasp '{grasp}': opening {opening_m} m exceeds the gripper's {max_m} m")]
    OpeningTooWide { grasp: String, opening_m: f64, max_m: f64 },
    /// The model points for the own-point test are empty.
    #[error("a pick model needs its surface points (none given)")]
    NoModelPoints,
}

/// The shape of a gripper, in the gripper frame.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub enum GripperShape {
    /// A suction cup and its tool: a cylinder of `radius_m` about `z`,
    /// from the lip (z = 0) back to z = −`length_m`.
    Suction { radius_m: f64, length_m: f64 },
    /// Two fingers closing along `x`: boxes `finger_m` = (thickness along
    /// x, width along y, length along z) whose inner faces are `opening/2`
    /// from the centre and whose tips are at z = 0; behind them a palm box
    /// `palm_m` (x, y, z sizes) from z = −finger length back.
    ParallelJaw { max_opening_m: f64, finger_m: [f64; 3], palm_m: [f64; 3] },
}

/// A named gripper; grasps refer to it by name.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Gripper {
    pub name: String,
    pub shape: GripperShape,
}

fn positive(gripper: &str, what: &'static str, value: f64) -> Result<f64, GraspError> {
    if value.is_finite() && value > 0.0 {
        Ok(value)
    } else {
        Err(GraspError::BadDimension { gripper: gripper.to_string(), what, value })
    }
}

impl Gripper {
    /// A validated suction gripper.
    pub fn try_suction(name: &str, radius_m: f64, length_m: f64) -> Result<Self, GraspError> {
        Ok(Self {
            name: name.to_string(),
            shape: GripperShape::Suction {
                radius_m: positive(name, "radius", radius_m)?,
                length_m: positive(name, "length", length_m)?,
            },
        })
    }

    /// A validated parallel-jaw gripper.
    pub fn try_parallel_jaw(
        name: &str,
        max_opening_m: f64,
        finger_m: [f64; 3],
        palm_m: [f64; 3],
    ) -> Result<Self, GraspError> {
        positive(name, "max opening", max_opening_m)?;
        for (what, v) in [
            ("finger thickness", finger_m[0]),
            ("finger width", finger_m[1]),
            ("finger length", finger_m[2]),
            ("palm x", palm_m[0]),
            ("palm y", palm_m[1]),
            ("palm z", palm_m[2]),
        ] {
            positive(name, what, v)?;
        }
        Ok(Self { name: name.to_string(), shape: GripperShape::ParallelJaw { max_opening_m, finger_m, palm_m } })
    }

    /// The default gripper of zerobp: a 20 mm suction cup on a 100 mm tool.
    pub fn default_suction() -> Self {
        Self { name: "suction".into(), shape: GripperShape::Suction { radius_m: 0.010, length_m: 0.100 } }
    }

    /// Collision volumes in the gripper frame at `opening_m` (jaws), swept
    /// back along −z by `sweep_m`, grown by `margin_m`.
    fn volumes(&self, opening_m: Option<f64>, sweep_m: f64, margin_m: f64) -> Vec<Volume> {
        match self.shape {
            GripperShape::Suction { radius_m, length_m } => vec![Volume::Cylinder {
                radius: radius_m + margin_m,
                z_min: -length_m - sweep_m - margin_m,
                z_max: margin_m,
            }],
            GripperShape::ParallelJaw { max_opening_m, finger_m, palm_m } => {
                let opening = opening_m.unwrap_or(max_opening_m).min(max_opening_m);
                let [t, w, l] = finger_m;
                let finger = |sign: f64| Volume::Box {
                    min: Point3::new(
                        if sign > 0.0 { opening / 2.0 } else { -opening / 2.0 - t } - margin_m,
                        -w / 2.0 - margin_m,
                        -l - sweep_m - margin_m,
                    ),
                    max: Point3::new(
                        if sign > 0.0 { opening / 2.0 + t } else { -opening / 2.0 } + margin_m,
                        w / 2.0 + margin_m,
                        margin_m,
                    ),
                };
                let palm = Volume::Box {
                    min: Point3::new(
                        -palm_m[0] / 2.0 - margin_m,
                        -palm_m[1] / 2.0 - margin_m,
                        -l - palm_m[2] - sweep_m,
                    ),
                    max: Point3::new(palm_m[0] / 2.0 + margin_m, palm_m[1] / 2.0 + margin_m, -l + margin_m),
                };
                vec![finger(1.0), finger(-1.0), palm]
            }
        }
    }

    /// Whether the gripper looks the same after a half turn about its
    /// approach axis (jaws) or any turn (suction).
    fn roll_symmetry(&self) -> RollSymmetry {
        match self.shape {
            GripperShape::Suction { .. } => RollSymmetry::Any,
            GripperShape::ParallelJaw { .. } => RollSymmetry::HalfTurn,
        }
    }
}

#[derive(Debug, Clone, Copy, PartialEq)]
enum RollSymmetry {
    Any,
    HalfTurn,
}

/// A convex collision primitive in the gripper frame.
#[derive(Debug, Clone, Copy, PartialEq)]
enum Volume {
    /// Axis-aligned box.
    Box { min: Point3<f64>, max: Point3<f64> },
    /// Cylinder about the z axis.
    Cylinder { radius: f64, z_min: f64, z_max: f64 },
}

impl Volume {
    /// Signed distance of `p` (gripper frame) to the volume: negative
    /// inside; outside exact for boxes, and for cylinders too.
    fn signed_distance(&self, p: &Point3<f64>) -> f64 {
        match *self {
            Volume::Box { min, max } => {
                let c = nalgebra::center(&min, &max);
                let h = (max - min) / 2.0;
                let q = (p - c).abs() - h;
                let outside = q.map(|v| v.max(0.0)).norm();
                outside + q.max().min(0.0)
            }
            Volume::Cylinder { radius, z_min, z_max } => {
                let c = (z_min + z_max) / 2.0;
                let dr = (p.x * p.x + p.y * p.y).sqrt() - radius;
                let dz = (p.z - c).abs() - (z_max - z_min) / 2.0;
                let outside = (dr.max(0.0).powi(2) + dz.max(0.0).powi(2)).sqrt();
                outside + dr.max(dz).min(0.0)
            }
        }
    }

    /// A bounding sphere (centre, radius) in the gripper frame.
    fn bounding_sphere(&self) -> (Point3<f64>, f64) {
        match *self {
            Volume::Box { min, max } => (nalgebra::center(&min, &max), (max - min).norm() / 2.0),
            Volume::Cylinder { radius, z_min, z_max } => {
                let h = (z_max - z_min) / 2.0;
                (Point3::new(0.0, 0.0, (z_min + z_max) / 2.0), (h * h + radius * radius).sqrt())
            }
        }
    }

    /// Points on the surface, at most `spacing` apart along edges and rings
    /// (the wall test checks these against the bin).
    fn surface_points(&self, spacing: f64) -> Vec<Point3<f64>> {
        let steps = |len: f64| ((len / spacing).ceil() as usize).max(1);
        let mut out = Vec::new();
        match *self {
            Volume::Box { min, max } => {
                let (nx, ny, nz) = (steps(max.x - min.x), steps(max.y - min.y), steps(max.z - min.z));
                let lerp = |a: f64, b: f64, i: usize, n: usize| a + (b - a) * i as f64 / n as f64;
                for i in 0..=nx {
                    for j in 0..=ny {
                        for k in 0..=nz {
                            let on_face = i == 0 || i == nx || j == 0 || j == ny || k == 0 || k == nz;
                            if on_face {
                                out.push(Point3::new(
                                    lerp(min.x, max.x, i, nx),
                                    lerp(min.y, max.y, j, ny),
                                    lerp(min.z, max.z, k, nz),
                                ));
                            }
                        }
                    }
                }
            }
            Volume::Cylinder { radius, z_min, z_max } => {
                let na = steps(std::f64::consts::TAU * radius).max(8);
                let nz = steps(z_max - z_min);
                for k in 0..=nz {
                    let z = z_min + (z_max - z_min) * k as f64 / nz as f64;
                    for a in 0..na {
                        let t = std::f64::consts::TAU * a as f64 / na as f64;
                        out.push(Point3::new(radius * t.cos(), radius * t.sin(), z));
                    }
                }
                out.push(Point3::new(0.0, 0.0, z_min));
                out.push(Point3::new(0.0, 0.0, z_max));
            }
        }
        out
    }
}

/// A grasp frame on the CAD model.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Grasp {
    pub name: String,
    /// The gripper frame in the model frame (origin = TCP, +z = approach).
    pub model_from_grasp: Rigid3,
    /// 1 is the most preferred; larger numbers are tried later.
    pub priority: u32,
    /// The name of the gripper this grasp is for.
    pub gripper: String,
    /// Jaw opening while approaching (metres); `None`: fully open.
    pub opening_m: Option<f64>,
}

impl Grasp {
    /// A grasp from a TCP position and approach direction (model frame); the
    /// closing direction (the gripper's x) is made perpendicular to the
    /// approach, or chosen as the model axis least aligned with it.
    pub fn from_approach(
        name: &str,
        gripper: &str,
        position_in_model: Point3<f64>,
        approach_in_model: Vector3<f64>,
        closing_in_model: Option<Vector3<f64>>,
        priority: u32,
        opening_m: Option<f64>,
    ) -> Result<Self, GraspError> {
        if !position_in_model.coords.iter().all(|v| v.is_finite()) {
            return Err(GraspError::BadPosition { grasp: name.into() });
        }
        let z = unit(approach_in_model)
            .ok_or_else(|| GraspError::BadDirection { grasp: name.into(), what: "the approach" })?;
        let x_hint = match closing_in_model {
            Some(c) => {
                let c = unit(c).ok_or_else(|| GraspError::BadDirection { grasp: name.into(), what: "the closing" })?;
                if c.cross(&z).norm() < 1e-6 {
                    return Err(GraspError::ClosingAlongApproach { grasp: name.into() });
                }
                c
            }
            None => least_aligned_axis(&z),
        };
        let x = (x_hint - z * z.dot(&x_hint)).normalize();
        let y = z.cross(&x);
        let r = Rotation3::from_basis_unchecked(&[x, y, z]);
        Ok(Self {
            name: name.into(),
            model_from_grasp: Rigid3::from_parts(
                Translation3::from(position_in_model.coords),
                UnitQuaternion::from_rotation_matrix(&r),
            ),
            priority,
            gripper: gripper.into(),
            opening_m,
        })
    }

    /// The approach direction (gripper z) in the model frame.
    pub fn approach_in_model(&self) -> Vector3<f64> {
        self.model_from_grasp.rotation * Vector3::z()
    }
}

fn unit(v: Vector3<f64>) -> Option<Vector3<f64>> {
    v.iter().all(|c| c.is_finite()).then(|| v.try_normalize(1e-12)).flatten()
}

/// The coordinate axis least aligned with `z` (a stable perpendicular hint).
fn least_aligned_axis(z: &Vector3<f64>) -> Vector3<f64> {
    let a = z.abs();
    if a.x <= a.y && a.x <= a.z {
        Vector3::x()
    } else if a.y <= a.z {
        Vector3::y()
    } else {
        Vector3::z()
    }
}

/// Expands grasps over a symmetry group: every discrete symmetry `S` and,
/// per continuous axis, `continuous_steps` rotations spaced evenly give the
/// grasp `S · model_from_grasp` (the same physical grasp on the part as the
/// estimator may see it). Names get `@k` suffixes; the original comes first.
pub fn expand_over_symmetries(grasps: &[Grasp], symmetries: &Symmetries, continuous_steps: usize) -> Vec<Grasp> {
    let mut group: Vec<Rigid3> = vec![Rigid3::identity()];
    group.extend(symmetries.discrete.iter().copied());
    let steps = continuous_steps.max(1);
    for c in &symmetries.continuous {
        let mut next = Vec::with_capacity(group.len() * steps);
        for k in 0..steps {
            let r = rotation_about(&c.axis, &c.point, std::f64::consts::TAU * k as f64 / steps as f64);
            next.extend(group.iter().map(|s| r * s));
        }
        group = next;
    }
    let mut out = Vec::with_capacity(grasps.len() * group.len());
    for g in grasps {
        for (k, s) in group.iter().enumerate() {
            let name = if k == 0 { g.name.clone() } else { format!("{}@{k}", g.name) };
            out.push(Grasp { name, model_from_grasp: s * g.model_from_grasp, ..g.clone() });
        }
    }
    out
}

/// Settings of [`default_suction_grasps`].
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct AutoGraspParams {
    /// Seeds spread over the surface by farthest-point sampling.
    pub seeds: usize,
    /// The cup lip's compliance: the largest spread of the surface heights
    /// under the lip (highest minus lowest rim contact along the approach)
    /// that the lip still seals on. A flat face has none; a tube of radius
    /// R under a cup of radius r has r²/2R.
    pub seal_tolerance_m: f64,
    /// Surface within this distance in front of the cup's lip plane (and
    /// within the cup's radius and length) obstructs the cup; the surface
    /// under the cup may also lie this far off its expected height.
    pub plane_tolerance_m: f64,
    /// Surface under the cup whose normal deviates more than this from the
    /// approach is not the patch (an edge, the far side of a thin wall).
    pub max_normal_deviation_deg: f64,
    /// Points on the cup's rim that must each have patch surface under them
    /// (within 2.5 sample spacings): the cup is fully supported. (Inside the
    /// rim, every point of a lattice a sample spacing apart must have a
    /// sample within two spacings: no hole or slot under the cup.)
    pub rim_points: usize,
    /// Grasps kept at most (spread over the part's faces and over each face).
    pub max_grasps: usize,
}

impl Default for AutoGraspParams {
    fn default() -> Self {
        Self {
            seeds: 1500,
            seal_tolerance_m: 0.001,
            plane_tolerance_m: 0.0015,
            max_normal_deviation_deg: 40.0,
            rim_points: 24,
            max_grasps: 96,
        }
    }
}

/// The documented default when a part has no grasp file: suction grasps
/// where the cup seals — flat faces and curved surfaces alike — approaching
/// against the surface normal, spread over the part's faces and over each
/// face, at least one cup radius apart: the best seal of every face
/// direction first (priority 1), then round by round the point of each
/// face farthest from its grasps so far (priority 2, 3, …).
///
/// At each seed (a surface sample) the cup's disc is laid on the tangent
/// plane of the surface patch under it (the surface within the cup's radius
/// that faces the same way within `max_normal_deviation_deg`; the far side
/// of a thin wall is not part of it). The cup seals when every point of
/// its rim has patch surface under it and those rim contacts differ in
/// height by at most `seal_tolerance_m` (the lip's compliance: a flat face,
/// or a tube or a dome wide enough for the cup), and the disc inside the
/// rim is covered too (no hole or slot under the cup). The tool centre
/// point is the lip's centre at first contact. No other surface of the part
/// may lie in front of the lip within the cup's cylinder (radius and
/// length) — the pick-time collision test ignores the target's own points,
/// so this is where self-collision is excluded.
///
/// `points_in_model`, `normals_in_model`: the prepared model's surface
/// samples (N×3, metres) and outward unit normals. Returns no grasps for a
/// gripper that is not a suction cup or a part with no patch that seals
/// (it then needs a grasp file).
pub fn default_suction_grasps(
    points_in_model: &[Point3<f64>],
    normals_in_model: &[Vector3<f64>],
    gripper: &Gripper,
    params: &AutoGraspParams,
) -> Vec<Grasp> {
    GraspSurface::new(points_in_model, normals_in_model, params.seeds).suction_grasps(gripper, params)
}

/// A part's surface prepared for automatic grasps: its samples, their tree
/// and the seeds, shared by every cup size tried.
#[derive(Debug)]
pub struct GraspSurface<'a> {
    points: &'a [Point3<f64>],
    normals: &'a [Vector3<f64>],
    tree: KdTree3,
    seeds: Vec<usize>,
}

impl<'a> GraspSurface<'a> {
    /// `points`, `normals`: surface samples (N×3, metres) and outward unit
    /// normals; `seeds`: how many grasp seeds to spread over them.
    pub fn new(points: &'a [Point3<f64>], normals: &'a [Vector3<f64>], seeds: usize) -> Self {
        let usable = points.len() == normals.len() && points.len() >= 3;
        let seeds = if usable { farthest_point_sample(points, seeds, 0) } else { Vec::new() };
        Self { points, normals, tree: KdTree3::new(if usable { points } else { &[] }), seeds }
    }

    /// Whether a suction cup of `radius_m` at `grasp` lies on the surface:
    /// every point of its disc ([`cup_disc_probes`]) within `tolerance_m`
    /// of a sample.
    pub fn supports_cup(&self, grasp: &Grasp, radius_m: f64, tolerance_m: f64) -> bool {
        cup_on_surface(&self.tree, grasp, radius_m, tolerance_m)
    }

    /// [`default_suction_grasps`] for `gripper` (`params.seeds` is the
    /// surface's, set at [`GraspSurface::new`]).
    pub fn suction_grasps(&self, gripper: &Gripper, params: &AutoGraspParams) -> Vec<Grasp> {
        let GripperShape::Suction { radius_m, length_m } = gripper.shape else {
            return Vec::new();
        };
        let (points_in_model, normals_in_model, tree) = (self.points, self.normals, &self.tree);
        if self.seeds.is_empty() {
            return Vec::new();
        }
        let cos_agree = params.max_normal_deviation_deg.to_radians().cos();
        let tol = params.plane_tolerance_m;
        let depth = params.seal_tolerance_m + tol;
        let rim = params.rim_points.max(3);
        let mut patches: Vec<(f64, f64, Point3<f64>, Vector3<f64>)> = Vec::new();
        for &seed in &self.seeds {
            let (p0, n0) = (points_in_model[seed], normals_in_model[seed]);
            let facing = |i: usize, n: &Vector3<f64>| normals_in_model[i].dot(n) > cos_agree;
            let patch: Vec<Point3<f64>> = tree
                .within_unordered(&p0, radius_m * 1.05)
                .iter()
                .map(|nb| nb.index)
                .filter(|&i| (points_in_model[i] - p0).dot(&n0).abs() <= depth && facing(i, &n0))
                .map(|i| points_in_model[i])
                .collect();
            if patch.len() < 12 {
                continue;
            }
            let Some(mut n) = pca_normal(patch.iter()) else {
                continue;
            };
            if n.dot(&n0) < 0.0 {
                n = -n;
            }
            let centroid = Point3::from(patch.iter().map(|p| p.coords).sum::<Vector3<f64>>() / patch.len() as f64);
            let rms = (patch.iter().map(|p| (p - centroid).dot(&n).powi(2)).sum::<f64>() / patch.len() as f64).sqrt();
            // The surface height (along n, from p0's tangent plane) under a
            // point of the cup's disc: the patch sample nearest to it in the
            // plane, within a few sample spacings.
            let spacing = (std::f64::consts::PI * radius_m * radius_m / patch.len() as f64).sqrt();
            let reach = (2.5 * spacing).max(0.001);
            let u = least_aligned_axis(&n);
            let u = (u - n * n.dot(&u)).normalize();
            let v = n.cross(&u);
            // The surface around the disc in the disc's own coordinates
            // (along u, along v, height along n), binned by `reach`.
            let cell = |x: f64| (x / reach).floor() as i64;
            let mut bins: BTreeMap<(i64, i64), Vec<DiscSample>> = BTreeMap::new();
            for nb in tree.within_unordered(&p0, radius_m + reach + depth) {
                let d = points_in_model[nb.index] - p0;
                let h = d.dot(&n);
                if h.abs() <= depth && facing(nb.index, &n) {
                    let (x, y) = (d.dot(&u), d.dot(&v));
                    bins.entry((cell(x), cell(y))).or_default().push((x, y, h));
                }
            }
            let height_within = |(qx, qy): (f64, f64), within: f64| -> Option<f64> {
                let mut best: Option<(f64, f64)> = None;
                for i in cell(qx) - 1..=cell(qx) + 1 {
                    for j in cell(qy) - 1..=cell(qy) + 1 {
                        for &(x, y, h) in bins.get(&(i, j)).map_or(&[][..], Vec::as_slice) {
                            // Squared lateral distance: no square root per sample.
                            let lateral = (x - qx).powi(2) + (y - qy).powi(2);
                            if lateral <= within * within && best.is_none_or(|b| lateral < b.0) {
                                best = Some((lateral, h));
                            }
                        }
                    }
                }
                best.map(|b| b.1)
            };
            let height_under = |q: (f64, f64)| height_within(q, reach);
            let circle = |r: f64, k: usize, count: usize| {
                let t = std::f64::consts::TAU * k as f64 / count as f64;
                (r * t.cos(), r * t.sin())
            };
            let Some(rim_heights) =
                (0..rim).map(|k| height_under(circle(radius_m, k, rim))).collect::<Option<Vec<f64>>>()
            else {
                continue;
            };
            // No hole or slot under the cup: every point of a lattice over
            // the disc's inside (a sample spacing apart, out to 0.85 of the
            // radius) has a sample within two spacings. Uniform samples leave
            // a gap that wide by chance about once in 10⁵ points; a slot or
            // a hole wider than four spacings shows (at the lip's reach of
            // 2.5 spacings a 3 mm slot under a 12 mm cup did not).
            let inside = 0.85 * radius_m;
            let steps = (inside / spacing).ceil() as i64;
            let covered = (-steps..=steps).all(|i| {
                (-steps..=steps).all(|j| {
                    let q = (i as f64 * spacing, j as f64 * spacing);
                    q.0 * q.0 + q.1 * q.1 > inside * inside || height_within(q, 2.0 * spacing).is_some()
                })
            });
            if !covered {
                continue;
            }
            let top = rim_heights.iter().copied().fold(f64::NEG_INFINITY, f64::max);
            let spread = top - rim_heights.iter().copied().fold(f64::INFINITY, f64::min);
            if spread > params.seal_tolerance_m {
                continue;
            }
            // The lip's centre where the lip first touches the surface.
            let lip = p0 + n * top;
            let obstructed = points_in_model.iter().any(|p| {
                let d = p - lip;
                let h = d.dot(&n);
                h > tol && h < length_m && (d - n * h).norm() < radius_m + tol
            });
            if !obstructed {
                patches.push((spread, rms, lip, n));
            }
        }
        // The best seal first; between equal seals, the flatter patch.
        patches.sort_by(|a, b| (a.0 + a.1).total_cmp(&(b.0 + b.1)));
        let mut out: Vec<Grasp> = Vec::new();
        for (idx, round) in spread_over_faces(&patches, radius_m, params.max_grasps) {
            let (_, _, p, n) = patches[idx];
            let name = format!("auto-{}", out.len() + 1);
            // All grasps of a round are alike: the round is the priority.
            let priority = round as u32 + 1;
            if let Ok(g) = Grasp::from_approach(&name, &gripper.name, p, -n, None, priority, None) {
                out.push(g);
            }
        }
        out
    }
}

/// Which of `patches` (sorted best seal first: spread, rms, lip, normal)
/// become grasps, in order, each with its round (0 first).
///
/// The patches are grouped by direction (25°): a part lies on any of its
/// faces in a bin, and grasps all on one face would leave every part lying
/// on that face unpickable. Round 0 takes the best seal of every direction;
/// each later round takes, direction by direction, the patch farthest from
/// the grasps already on that direction, so the grasps of a face spread
/// over all of it: a part whose face is half covered by another part or
/// against a wall keeps a grasp on the other half. Every grasp lies at
/// least `radius_m` from every other; at most `max_grasps`.
fn spread_over_faces(
    patches: &[(f64, f64, Point3<f64>, Vector3<f64>)],
    radius_m: f64,
    max_grasps: usize,
) -> Vec<(usize, usize)> {
    let cos_group = 25f64.to_radians().cos();
    let mut groups: Vec<Vec<usize>> = Vec::new();
    for (i, &(_, _, _, n)) in patches.iter().enumerate() {
        match groups.iter_mut().find(|g| patches[g[0]].3.dot(&n) > cos_group) {
            Some(g) => g.push(i),
            None => groups.push(vec![i]),
        }
    }
    let mut out: Vec<(usize, usize)> = Vec::new();
    let apart = |out: &[(usize, usize)], i: usize| {
        let r2 = radius_m * radius_m;
        out.iter().all(|&(j, _)| (patches[j].2 - patches[i].2).norm_squared() >= r2)
    };
    // Each patch's distance to the nearest grasp of its own direction.
    let mut nearest: Vec<f64> = vec![f64::INFINITY; patches.len()];
    for round in 0.. {
        let mut added = false;
        for g in &groups {
            if out.len() >= max_grasps {
                return out;
            }
            // The farthest (the best seal among equals: the first), apart
            // from every grasp so far; in round 0 every distance is infinite.
            let pick = g.iter().copied().filter(|&i| apart(&out, i)).fold(None, |best: Option<usize>, i| match best {
                Some(b) if nearest[b] >= nearest[i] => Some(b),
                _ => Some(i),
            });
            if let Some(i) = pick {
                out.push((i, round));
                added = true;
                for &j in g {
                    nearest[j] = nearest[j].min((patches[j].2 - patches[i].2).norm());
                }
            }
        }
        if !added {
            break;
        }
    }
    out
}

/// A surface sample in a cup disc's coordinates: along u, along v, height.
type DiscSample = (f64, f64, f64);

/// The fraction of part orientations in which at least one of `grasps`
/// (already expanded over the part's symmetries) approaches within
/// `max_tilt_rad` of straight down: over a uniform sphere of "down"
/// directions in the model frame (`directions` of them, Fibonacci). A part
/// lying in a bin takes some of those orientations more often than others;
/// this counts them alike.
pub fn orientation_coverage(grasps: &[Grasp], max_tilt_rad: f64, directions: usize) -> f64 {
    if grasps.is_empty() || directions == 0 {
        return 0.0;
    }
    let cos_tilt = max_tilt_rad.cos();
    let approaches: Vec<Vector3<f64>> = grasps.iter().map(Grasp::approach_in_model).collect();
    let golden = std::f64::consts::PI * (3.0 - 5f64.sqrt());
    let covered = (0..directions)
        .filter(|&k| {
            let z = 1.0 - 2.0 * (k as f64 + 0.5) / directions as f64;
            let r = (1.0 - z * z).sqrt();
            let t = golden * k as f64;
            let down = Vector3::new(r * t.cos(), r * t.sin(), z);
            approaches.iter().any(|a| a.dot(&down) >= cos_tilt)
        })
        .count();
    covered as f64 / directions as f64
}

/// Limits of the approach, per part.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct ApproachLimits {
    /// Largest angle between the approach and the bin's downward vertical.
    pub max_tilt_rad: f64,
    /// Smallest distance of the gripper to the bin walls and floor.
    pub wall_clearance_m: f64,
    /// The gripper comes in (and leaves) along its approach axis over this
    /// distance; the collision volume is swept over it.
    pub approach_distance_m: f64,
}

impl Default for ApproachLimits {
    fn default() -> Self {
        Self { max_tilt_rad: 45f64.to_radians(), wall_clearance_m: 0.005, approach_distance_m: 0.05 }
    }
}

/// A part ready for grasp choice: its grasps (already expanded over its
/// symmetries), approach limits and surface points for the own-point test.
#[derive(Debug)]
pub struct PickModel {
    grasps: Vec<Grasp>,
    approach: ApproachLimits,
    points_in_model: Vec<Point3<f64>>,
    tree: KdTree3,
    centroid_in_model: Point3<f64>,
    /// Largest distance of a surface point from the centroid.
    radius_m: f64,
}

impl PickModel {
    /// `grasps` are expanded over `symmetries` (`continuous_steps` per
    /// continuous axis); `points_in_model`: surface samples (N×3, metres).
    pub fn new(
        grasps: &[Grasp],
        symmetries: &Symmetries,
        continuous_steps: usize,
        approach: ApproachLimits,
        points_in_model: Vec<Point3<f64>>,
    ) -> Result<Self, GraspError> {
        if points_in_model.is_empty() {
            return Err(GraspError::NoModelPoints);
        }
        let centroid =
            Point3::from(points_in_model.iter().map(|p| p.coords).sum::<Vector3<f64>>() / points_in_model.len() as f64);
        let radius_m = points_in_model.iter().map(|p| (p - centroid).norm()).fold(0.0, f64::max);
        Ok(Self {
            grasps: expand_over_symmetries(grasps, symmetries, continuous_steps),
            approach,
            tree: KdTree3::new(&points_in_model),
            points_in_model,
            centroid_in_model: centroid,
            radius_m,
        })
    }

    /// Drops the expanded suction grasps of a cup of `radius_m` whose disc
    /// ([`cup_disc_probes`]) does not lie on the part's surface samples
    /// within `tolerance_m`: a symmetry that holds only roughly (a gear's
    /// teeth taken as a continuous axis) can turn a grasp on a tooth into
    /// one over a gap. Returns how many were dropped.
    pub fn retain_supported_cups(&mut self, radius_m: f64, tolerance_m: f64) -> usize {
        let before = self.grasps.len();
        let tree = &self.tree;
        self.grasps.retain(|g| cup_on_surface(tree, g, radius_m, tolerance_m));
        before - self.grasps.len()
    }

    /// The expanded grasps.
    pub fn grasps(&self) -> &[Grasp] {
        &self.grasps
    }

    pub fn approach(&self) -> &ApproachLimits {
        &self.approach
    }

    pub fn points_in_model(&self) -> &[Point3<f64>] {
        &self.points_in_model
    }
}

/// A pose estimate that may be picked.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct PoseCandidate {
    pub model_id: u32,
    pub camera_from_model: Rigid3,
    /// Verification score; higher is better.
    pub score: f64,
}

/// How feasible grasps are ranked (ties: priority, then clearance, then
/// candidate order).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub enum PickStrategy {
    /// The part whose surface centroid is highest above the bin floor.
    HighestPart,
    /// The grasp point highest above the bin floor.
    HighestGrasp,
    /// The candidate with the best score.
    BestScore,
    /// `height·(grasp height / bin depth) + score·score +
    /// clearance·min(clearance, cap)/cap − priority·(priority − 1)`.
    Weighted { height: f64, score: f64, clearance: f64, priority: f64 },
}

/// Settings of [`choose_grasp`].
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct PickParams {
    pub strategy: PickStrategy,
    /// Scene points within this distance of the posed model are the
    /// target's own and never obstacles.
    pub own_tolerance_m: f64,
    /// The gripper's volume is grown by this for the scene test (noise).
    pub collision_margin_m: f64,
    /// Clearance is measured up to this distance (and normalised by it).
    pub clearance_cap_m: f64,
    /// Spacing of the gripper surface points tested against the walls.
    pub wall_test_spacing_m: f64,
    /// Largest distance of the grasp point from the base origin; `None`:
    /// no reach limit.
    pub max_reach_m: Option<f64>,
    /// Test that the surface under a suction cup shows in the measured
    /// depth (when the scene has it).
    pub surface_check: bool,
    /// The surface under a suction cup must show in the measured depth
    /// (when the scene has it): points of the cup's disc, projected into
    /// the frame, must have measured depth within this distance of where
    /// the pose puts them…
    pub surface_tolerance_m: f64,
    /// …for at least this share of the disc's points that have a
    /// measurement (and half of them must have one).
    pub surface_share: f64,
}

impl Default for PickParams {
    fn default() -> Self {
        Self {
            // Measured on the development suite (BENCHMARKS.md): with real
            // estimates the score must weigh in; highest-part alone picks
            // the wrong poses that float above the pile.
            strategy: PickStrategy::Weighted { height: 0.5, score: 1.0, clearance: 0.25, priority: 0.02 },
            own_tolerance_m: 0.004,
            collision_margin_m: 0.002,
            clearance_cap_m: 0.03,
            wall_test_spacing_m: 0.005,
            max_reach_m: None,
            surface_check: true,
            surface_tolerance_m: 0.0025,
            surface_share: 0.8,
        }
    }
}

/// What the cycle sees: the scene and where the camera and bin are.
#[derive(Debug, Clone, Copy)]
pub struct PickScene<'a> {
    /// The scene cloud: N×3, camera frame, metres (typically the ROI
    /// points, voxel-subsampled).
    pub points_in_camera: &'a [Point3<f64>],
    pub bin: &'a BinBox,
    pub base_from_camera: &'a Rigid3,
    /// The measured depth, for the test that a suction cup's surface is
    /// really there (`None`: not tested, e.g. against a ground-truth scene).
    pub depth: Option<&'a DepthFrame>,
}

/// Grasps that fell at each hurdle (first failure counted).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
pub struct RejectionCounts {
    /// Candidates whose model has no grasp for this gripper (or is unknown).
    pub no_grasps: usize,
    pub outside_bin: usize,
    pub too_tilted: usize,
    pub out_of_reach: usize,
    pub wall_collision: usize,
    /// Suction grasps whose surface the measured depth does not show.
    pub no_surface: usize,
    pub scene_collision: usize,
}

impl std::fmt::Display for RejectionCounts {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(
            f,
            "{} outside the bin, {} too tilted, {} out of reach, {} against the walls, {} without the surface in the depth, {} against the scene, {} candidates without grasps",
            self.outside_bin,
            self.too_tilted,
            self.out_of_reach,
            self.wall_collision,
            self.no_surface,
            self.scene_collision,
            self.no_grasps
        )
    }
}

/// Why one grasp pose was rejected (the first hurdle it failed).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub enum Rejection {
    /// The grasp point is outside the bin's inner box.
    OutsideBin,
    /// The approach is tilted beyond the limit from the bin's vertical.
    TooTilted,
    /// The grasp point is beyond the robot's reach.
    OutOfReach,
    /// The swept gripper comes closer to a wall or the floor than allowed.
    WallCollision,
    /// The measured depth does not show the surface under the suction cup
    /// where the pose puts it (a pose a few millimetres off, a grasp spot
    /// over a gap, a symmetric twin turned by a tooth).
    NoSurface,
    /// An obstacle point lies inside the swept gripper.
    SceneCollision,
}

impl std::ops::AddAssign for RejectionCounts {
    fn add_assign(&mut self, r: Self) {
        self.no_grasps += r.no_grasps;
        self.outside_bin += r.outside_bin;
        self.too_tilted += r.too_tilted;
        self.out_of_reach += r.out_of_reach;
        self.wall_collision += r.wall_collision;
        self.no_surface += r.no_surface;
        self.scene_collision += r.scene_collision;
    }
}

impl RejectionCounts {
    fn count(&mut self, r: Rejection) {
        match r {
            Rejection::OutsideBin => self.outside_bin += 1,
            Rejection::TooTilted => self.too_tilted += 1,
            Rejection::OutOfReach => self.out_of_reach += 1,
            Rejection::WallCollision => self.wall_collision += 1,
            Rejection::NoSurface => self.no_surface += 1,
            Rejection::SceneCollision => self.scene_collision += 1,
        }
    }
}

/// A grasp pose that passed every test.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct GraspCheck {
    /// Distance of the swept gripper to the nearest obstacle (capped).
    pub clearance_m: f64,
    /// Height of the grasp point above the bin floor.
    pub height_m: f64,
    pub tilt_rad: f64,
}

/// Obstacle points with their tree and a mask of points to ignore.
struct Obstacles<'a> {
    points: &'a [Point3<f64>],
    tree: &'a KdTree3,
    own: &'a [bool],
}

/// Tests one gripper pose (`camera_from_gripper`) against the bin, the
/// tilt and reach limits and `obstacles_in_camera` (N×3, camera frame,
/// metres: everything except the part being grasped) — the same tests, in
/// the same order, as [`choose_grasp`] runs on every candidate grasp. Used
/// to re-check a chosen grasp against a ground-truth scene.
pub fn check_grasp_pose(
    camera_from_gripper: &Rigid3,
    opening_m: Option<f64>,
    gripper: &Gripper,
    approach: &ApproachLimits,
    obstacles_in_camera: &[Point3<f64>],
    scene: &PickScene<'_>,
    params: &PickParams,
) -> Result<GraspCheck, Rejection> {
    let tree = KdTree3::new(obstacles_in_camera);
    let own = vec![false; obstacles_in_camera.len()];
    let obstacles = Obstacles { points: obstacles_in_camera, tree: &tree, own: &own };
    check_pose(camera_from_gripper, opening_m, gripper, approach, &obstacles, scene, params)
}

fn check_pose(
    camera_from_gripper: &Rigid3,
    opening_m: Option<f64>,
    gripper: &Gripper,
    approach: &ApproachLimits,
    obstacles: &Obstacles<'_>,
    scene: &PickScene<'_>,
    params: &PickParams,
) -> Result<GraspCheck, Rejection> {
    let bin_from_gripper = scene.bin.camera_from_bin.inverse() * camera_from_gripper;
    let [ix, iy, iz] = scene.bin.inner_m;
    let (hx, hy) = (ix / 2.0, iy / 2.0);
    let wall_top = if iz > 0.0 { iz } else { f64::INFINITY };
    let tcp = Point3::from(bin_from_gripper.translation.vector);
    if tcp.x.abs() > hx || tcp.y.abs() > hy || tcp.z < 0.0 || tcp.z > wall_top + 0.5 {
        return Err(Rejection::OutsideBin);
    }
    let approach_in_bin = bin_from_gripper.rotation * Vector3::z();
    let tilt_rad = approach_in_bin.dot(&-Vector3::z()).clamp(-1.0, 1.0).acos();
    if tilt_rad > approach.max_tilt_rad {
        return Err(Rejection::TooTilted);
    }
    if let Some(reach) = params.max_reach_m {
        let base_from_gripper = scene.base_from_camera * camera_from_gripper;
        if base_from_gripper.translation.vector.norm() > reach {
            return Err(Rejection::OutOfReach);
        }
    }
    let c = approach.wall_clearance_m;
    let hits_wall = gripper.volumes(opening_m, approach.approach_distance_m, 0.0).iter().any(|v| {
        v.surface_points(params.wall_test_spacing_m).iter().any(|p| {
            let q = bin_from_gripper * p;
            q.z < 0.0 || (q.z < wall_top + c && (q.x.abs() > hx - c || q.y.abs() > hy - c))
        })
    });
    if hits_wall {
        return Err(Rejection::WallCollision);
    }
    if let (Some(df), GripperShape::Suction { radius_m, .. }, true) = (scene.depth, gripper.shape, params.surface_check)
        && !surface_shows(df, camera_from_gripper, radius_m, params)
    {
        return Err(Rejection::NoSurface);
    }
    let grown = gripper.volumes(opening_m, approach.approach_distance_m, params.collision_margin_m);
    let clearance_m =
        scene_clearance(obstacles, &grown, camera_from_gripper, params).ok_or(Rejection::SceneCollision)?;
    Ok(GraspCheck { clearance_m, height_m: tcp.z, tilt_rad })
}

/// The grasp test that rejected most grasps: why nothing can be picked
/// among the candidates. (On the wire this is one reason,
/// `zerobp_protocol::NoPickReason::NoGrasp`, or `NoPose` without
/// candidates; the protocol owns the wire's reasons and their codes.)
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub enum GraspHurdle {
    /// No pose candidates at all (empty bin, nothing recognised).
    NoCandidates,
    /// Candidates exist but their models have no grasps for this gripper.
    NoGrasps,
    /// Most grasps lie outside the bin's inner rectangle.
    OutsideBin,
    /// Most grasps approach too steeply from the side.
    TooTilted,
    /// Most grasps are beyond the robot's reach.
    OutOfReach,
    /// Most grasps hit the bin walls or floor.
    WallCollision,
    /// Most grasps' surface is not where the measured depth is.
    NoSurface,
    /// Most grasps hit other parts.
    SceneCollision,
}

/// No pickable grasp: the dominant reason (the hurdle that rejected the
/// most grasps; ties go to the later hurdle) and all the counts.
#[derive(Debug, Clone, Copy, PartialEq, Error, Serialize, Deserialize)]
#[error("no pick ({reason:?}): {considered} grasps considered: {rejections}")]
pub struct NoPick {
    pub reason: GraspHurdle,
    pub considered: usize,
    pub rejections: RejectionCounts,
}

/// The chosen grasp.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PickChoice {
    /// What the robot is sent: the gripper frame in the base frame.
    pub base_from_gripper: Rigid3,
    pub camera_from_gripper: Rigid3,
    /// Index into the candidates.
    pub candidate: usize,
    pub model_id: u32,
    /// Index into the model's expanded grasps, and its name.
    pub grasp: usize,
    pub grasp_name: String,
    pub score: f64,
    /// Distance from the swept gripper to the nearest obstacle point
    /// (capped at `clearance_cap_m`).
    pub clearance_m: f64,
    /// Height of the grasp point above the bin floor.
    pub height_m: f64,
    pub tilt_rad: f64,
    /// The grasp's rank under the pick strategy (higher is better).
    pub rank: f64,
    /// (candidate, grasp) pairs evaluated, and how many passed.
    pub considered: usize,
    pub feasible: usize,
    pub rejections: RejectionCounts,
}

struct Feasible {
    candidate: usize,
    grasp: usize,
    camera_from_gripper: Rigid3,
    clearance_m: f64,
    height_m: f64,
    part_height_m: f64,
    tilt_rad: f64,
    priority: u32,
}

/// Chooses the best pickable grasp over all candidates (see the module
/// essay for the tests and their order), or says why there is none.
pub fn choose_grasp(
    candidates: &[PoseCandidate],
    models: &BTreeMap<u32, PickModel>,
    gripper: &Gripper,
    scene: &PickScene<'_>,
    params: &PickParams,
) -> Result<PickChoice, NoPick> {
    let mut rejections = RejectionCounts::default();
    if candidates.is_empty() {
        return Err(NoPick { reason: GraspHurdle::NoCandidates, considered: 0, rejections });
    }
    let bin_from_camera = scene.bin.camera_from_bin.inverse();
    let iz = scene.bin.inner_m[2];
    let scene_points: Vec<Point3<f64>> =
        scene.points_in_camera.iter().filter(|p| p.coords.iter().all(|v| v.is_finite())).copied().collect();
    let scene_tree = KdTree3::new(&scene_points);
    let mut considered = 0;
    let mut feasible: Vec<Feasible> = Vec::new();
    let camera_from_base = scene.base_from_camera.inverse().rotation;

    for (ci, cand) in candidates.iter().enumerate() {
        let Some(model) = models.get(&cand.model_id) else {
            rejections.no_grasps += 1;
            continue;
        };
        let grasps: Vec<(usize, &Grasp)> =
            model.grasps.iter().enumerate().filter(|(_, g)| g.gripper == gripper.name).collect();
        if grasps.is_empty() {
            rejections.no_grasps += 1;
            continue;
        }
        let approach = &model.approach;
        let own = own_points(&scene_points, &scene_tree, model, &cand.camera_from_model, params.own_tolerance_m);
        let part_height_m = (bin_from_camera * cand.camera_from_model * model.centroid_in_model).z;
        for (gi, g) in grasps {
            considered += 1;
            // The frame checked is the frame sent: turned about the
            // approach axis for the least wrist twist first (the gripper's
            // volumes are tested at sampled points, so a turn can move a
            // grazing contact across the margin).
            let camera_from_gripper = canonical_roll(
                &(cand.camera_from_model * g.model_from_grasp),
                &camera_from_base,
                gripper.roll_symmetry(),
            );
            let obstacles = Obstacles { points: &scene_points, tree: &scene_tree, own: &own };
            match check_pose(&camera_from_gripper, g.opening_m, gripper, approach, &obstacles, scene, params) {
                Err(r) => rejections.count(r),
                Ok(ok) => feasible.push(Feasible {
                    candidate: ci,
                    grasp: gi,
                    camera_from_gripper,
                    clearance_m: ok.clearance_m,
                    height_m: ok.height_m,
                    part_height_m,
                    tilt_rad: ok.tilt_rad,
                    priority: g.priority,
                }),
            }
        }
    }

    let depth_ref = depth_reference(iz);
    let key = |f: &Feasible| -> f64 {
        rank(
            &params.strategy,
            params.clearance_cap_m,
            depth_ref,
            Ranked {
                part_height_m: f.part_height_m,
                grasp_height_m: f.height_m,
                score: candidates[f.candidate].score,
                clearance_m: f.clearance_m,
                priority: f.priority,
            },
        )
    };
    let best = feasible.iter().max_by(|a, b| {
        key(a)
            .total_cmp(&key(b))
            .then(b.priority.cmp(&a.priority))
            .then(a.clearance_m.total_cmp(&b.clearance_m))
            .then(b.candidate.cmp(&a.candidate))
            .then(b.grasp.cmp(&a.grasp))
    });
    let Some(best) = best else {
        return Err(NoPick { reason: dominant_reason(&rejections), considered, rejections });
    };
    let cand = &candidates[best.candidate];
    let model = &models[&cand.model_id];
    let camera_from_gripper = best.camera_from_gripper;
    Ok(PickChoice {
        base_from_gripper: scene.base_from_camera * camera_from_gripper,
        camera_from_gripper,
        candidate: best.candidate,
        model_id: cand.model_id,
        grasp: best.grasp,
        grasp_name: model.grasps[best.grasp].name.clone(),
        score: cand.score,
        clearance_m: best.clearance_m,
        height_m: best.height_m,
        tilt_rad: best.tilt_rad,
        rank: key(best),
        considered,
        feasible: feasible.len(),
        rejections,
    })
}

/// The bin depth that normalises heights in the weighted rank (0.1 m for a
/// bin of unknown height).
fn depth_reference(inner_height_m: f64) -> f64 {
    if inner_height_m > 0.0 { inner_height_m } else { 0.1 }
}

/// What a feasible grasp is ranked by.
struct Ranked {
    part_height_m: f64,
    grasp_height_m: f64,
    score: f64,
    clearance_m: f64,
    priority: u32,
}

/// A feasible grasp's rank under `strategy` (higher is better).
fn rank(strategy: &PickStrategy, clearance_cap_m: f64, depth_ref: f64, r: Ranked) -> f64 {
    match *strategy {
        PickStrategy::HighestPart => r.part_height_m,
        PickStrategy::HighestGrasp => r.grasp_height_m,
        PickStrategy::BestScore => r.score,
        PickStrategy::Weighted { height, score, clearance, priority } => {
            height * r.grasp_height_m / depth_ref
                + score * r.score
                + clearance * r.clearance_m.min(clearance_cap_m) / clearance_cap_m
                - priority * (r.priority.saturating_sub(1)) as f64
        }
    }
}

/// The highest [`PickChoice::rank`] any grasp on a part whose surface lies
/// at most `highest_m` above the floor of `bin` and whose pose scores at
/// most `max_score` can reach: its grasp point and centroid at that
/// height, that score, full clearance, the first priority. (The weighted
/// rank's weights are taken as given; a negative weight counts as zero.)
/// With `max_score` 1 it bounds every pose; a pick-first cycle stops
/// registering once a feasible grasp ranks at least this for every part
/// not yet registered.
pub fn rank_bound(params: &PickParams, bin: &BinBox, highest_m: f64, max_score: f64) -> f64 {
    match params.strategy {
        PickStrategy::HighestPart | PickStrategy::HighestGrasp => highest_m,
        PickStrategy::BestScore => max_score,
        PickStrategy::Weighted { height, score, clearance, .. } => {
            height.max(0.0) * highest_m / depth_reference(bin.inner_m[2])
                + score.max(0.0) * max_score
                + clearance.max(0.0)
        }
    }
}

/// The hurdle that rejected the most grasps (ties go to the later one).
pub fn dominant_reason(r: &RejectionCounts) -> GraspHurdle {
    let ordered = [
        (r.no_grasps, GraspHurdle::NoGrasps),
        (r.outside_bin, GraspHurdle::OutsideBin),
        (r.too_tilted, GraspHurdle::TooTilted),
        (r.out_of_reach, GraspHurdle::OutOfReach),
        (r.wall_collision, GraspHurdle::WallCollision),
        (r.no_surface, GraspHurdle::NoSurface),
        (r.scene_collision, GraspHurdle::SceneCollision),
    ];
    let mut best = ordered[0];
    for o in ordered {
        if o.0 >= best.0 {
            best = o;
        }
    }
    best.1
}

/// Points of a suction cup's disc (gripper frame, on the lip plane): its
/// centre and rings of 4 and 8 at half and 0.9 of `radius_m`. The surface
/// test on the depth and the simulator's judge probe the same points.
pub fn cup_disc_probes(radius_m: f64) -> Vec<Point3<f64>> {
    let mut probes = vec![Point3::origin()];
    for (ring, count) in [(0.5, 4), (0.9, 8)] {
        for k in 0..count {
            let t = std::f64::consts::TAU * (k as f64 + 0.5 * ring) / count as f64;
            probes.push(Point3::new(ring * radius_m * t.cos(), ring * radius_m * t.sin(), 0.0));
        }
    }
    probes
}

/// Whether every probe of a cup's disc at `grasp` lies within `tolerance_m`
/// of a surface sample of `tree` (model frame).
fn cup_on_surface(tree: &KdTree3, grasp: &Grasp, radius_m: f64, tolerance_m: f64) -> bool {
    cup_disc_probes(radius_m).iter().all(|p| tree.has_within(&(grasp.model_from_grasp * p), tolerance_m))
}

/// Whether the measured depth shows a surface under a suction cup of
/// `radius_m` at `camera_from_gripper`: its lip's centre and rings at half
/// and 0.9 of the radius, projected into the frame, against the depth
/// measured there (see [`PickParams::surface_tolerance_m`]).
fn surface_shows(df: &DepthFrame, camera_from_gripper: &Rigid3, radius_m: f64, params: &PickParams) -> bool {
    let probes = cup_disc_probes(radius_m);
    let (mut measured, mut agree) = (0usize, 0usize);
    for p in &probes {
        let q = camera_from_gripper * p;
        let Some(px) = df.intrinsics.project(&q) else { continue };
        let (u, v) = (px.x.round(), px.y.round());
        if u < 0.0 || v < 0.0 || u >= df.width() as f64 || v >= df.height() as f64 {
            continue;
        }
        let z = df.depth_at(v as usize * df.width() as usize + u as usize) as f64;
        if z <= 0.0 {
            continue;
        }
        measured += 1;
        // Depth along the optical axis against the probe's own.
        if (z - q.z).abs() <= params.surface_tolerance_m {
            agree += 1;
        }
    }
    2 * measured >= probes.len() && agree as f64 >= params.surface_share * measured as f64
}

/// Per scene point: whether it lies within `tolerance` of the posed model.
fn own_points(
    scene_points: &[Point3<f64>],
    scene_tree: &KdTree3,
    model: &PickModel,
    camera_from_model: &Rigid3,
    tolerance: f64,
) -> Vec<bool> {
    let mut own = vec![false; scene_points.len()];
    let centre = camera_from_model * model.centroid_in_model;
    let model_from_camera = camera_from_model.inverse();
    for nb in scene_tree.within(&centre, model.radius_m + tolerance) {
        let q = model_from_camera * scene_points[nb.index];
        if model.tree.has_within(&q, tolerance) {
            own[nb.index] = true;
        }
    }
    own
}

/// The distance from the swept gripper volumes to the nearest obstacle
/// point (capped), or `None` when a point is inside.
fn scene_clearance(
    obstacles: &Obstacles<'_>,
    volumes: &[Volume],
    camera_from_gripper: &Rigid3,
    params: &PickParams,
) -> Option<f64> {
    let gripper_from_camera = camera_from_gripper.inverse();
    let mut clearance = params.clearance_cap_m;
    for v in volumes {
        let (c, r) = v.bounding_sphere();
        let centre = camera_from_gripper * c;
        for nb in obstacles.tree.within(&centre, r + params.clearance_cap_m) {
            if obstacles.own[nb.index] {
                continue;
            }
            let p = gripper_from_camera * obstacles.points[nb.index];
            let mut d = f64::INFINITY;
            for w in volumes {
                d = d.min(w.signed_distance(&p));
            }
            if d <= 0.0 {
                return None;
            }
            clearance = clearance.min(d);
        }
    }
    Some(clearance)
}

/// Turns a roll-symmetric gripper about its approach axis so that its x
/// axis is as close as possible to the base's x axis (the least wrist
/// twist): any angle for suction, a half turn for jaws.
fn canonical_roll(
    camera_from_gripper: &Rigid3,
    camera_from_base_rotation: &UnitQuaternion<f64>,
    symmetry: RollSymmetry,
) -> Rigid3 {
    let z = camera_from_gripper.rotation * Vector3::z();
    let x = camera_from_gripper.rotation * Vector3::x();
    let base_x = camera_from_base_rotation * Vector3::x();
    let target = base_x - z * z.dot(&base_x);
    let angle = match symmetry {
        RollSymmetry::Any => {
            if target.norm() < 1e-6 {
                return *camera_from_gripper;
            }
            let t = target.normalize();
            let y = z.cross(&x);
            t.dot(&y).atan2(t.dot(&x))
        }
        RollSymmetry::HalfTurn => {
            if x.dot(&base_x) < 0.0 {
                std::f64::consts::PI
            } else {
                return *camera_from_gripper;
            }
        }
    };
    let roll = UnitQuaternion::from_axis_angle(&Unit::new_unchecked(Vector3::z()), angle);
    Rigid3::from_parts(camera_from_gripper.translation, camera_from_gripper.rotation * roll)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::mesh::TriMesh;
    use crate::geometry::symmetry::ContinuousSymmetry;
    use proptest::prelude::*;

    /// A 60×40×20 mm block, origin at its centre.
    fn block() -> TriMesh {
        TriMesh::cuboid(Point3::new(-0.03, -0.02, -0.01), Point3::new(0.03, 0.02, 0.01))
    }

    fn samples(mesh: &TriMesh, n: usize) -> (Vec<Point3<f64>>, Vec<Vector3<f64>>) {
        let s = mesh.sample_surface(n, 9);
        (s.points, s.normals)
    }

    /// Camera 0.8 m above the floor centre of a 300×200×100 mm bin, looking
    /// down (camera z = −bin z).
    fn bin() -> BinBox {
        let camera_from_bin = Rigid3::from_parts(
            Translation3::new(0.0, 0.0, 0.8),
            UnitQuaternion::from_axis_angle(&Vector3::x_axis(), std::f64::consts::PI),
        );
        BinBox { camera_from_bin, inner_m: [0.30, 0.20, 0.10] }
    }

    /// `camera_from_model` of a block lying flat at (x, y) in the bin with
    /// its centre at height z, turned by `yaw` about the vertical.
    fn lying(b: &BinBox, x: f64, y: f64, z: f64, yaw: f64) -> Rigid3 {
        b.camera_from_bin
            * Rigid3::from_parts(Translation3::new(x, y, z), UnitQuaternion::from_axis_angle(&Vector3::z_axis(), yaw))
    }

    /// The visible-ish scene: dense samples of every posed block plus the
    /// bin floor.
    fn scene_cloud(b: &BinBox, poses: &[Rigid3]) -> Vec<Point3<f64>> {
        let (pts, _) = samples(&block(), 6000);
        let mut out: Vec<Point3<f64>> = poses.iter().flat_map(|t| pts.iter().map(move |p| t * p)).collect();
        for i in 0..60 {
            for j in 0..40 {
                let p = Point3::new(-0.15 + 0.005 * i as f64, -0.10 + 0.005 * j as f64, 0.0);
                out.push(b.camera_from_bin * p);
            }
        }
        out
    }

    fn top_suction() -> Grasp {
        Grasp::from_approach("top", "suction", Point3::new(0.0, 0.0, 0.01), -Vector3::z(), None, 1, None)
            .expect("valid")
    }

    fn pick_model(grasps: &[Grasp]) -> BTreeMap<u32, PickModel> {
        let (pts, _) = samples(&block(), 4000);
        let m = PickModel::new(grasps, &Symmetries::default(), 1, ApproachLimits::default(), pts).expect("model");
        BTreeMap::from([(1, m)])
    }

    #[test]
    fn the_unoccluded_part_is_chosen_over_a_buried_one_with_a_better_score() {
        let b = bin();
        let buried = lying(&b, 0.06, 0.0, 0.01, 0.0);
        let on_top = lying(&b, 0.07, 0.01, 0.03, 0.3); // covers the buried block's centre
        let free = lying(&b, -0.07, 0.02, 0.01, 0.5);
        let cloud = scene_cloud(&b, &[buried, on_top, free]);
        let candidates = [
            PoseCandidate { model_id: 1, camera_from_model: buried, score: 0.9 },
            PoseCandidate { model_id: 1, camera_from_model: free, score: 0.6 },
        ];
        let models = pick_model(&[top_suction()]);
        let base_from_camera = Rigid3::translation(0.5, 0.0, 0.9) * b.camera_from_bin.inverse();
        let scene = PickScene { points_in_camera: &cloud, bin: &b, base_from_camera: &base_from_camera, depth: None };
        let gripper = Gripper::default_suction();
        for strategy in [PickStrategy::BestScore, PickStrategy::HighestPart, PickStrategy::HighestGrasp] {
            let params = PickParams { strategy, ..PickParams::default() };
            let c = choose_grasp(&candidates, &models, &gripper, &scene, &params).expect("a pick");
            assert_eq!(c.candidate, 1, "{strategy:?}");
            assert_eq!((c.considered, c.feasible, c.rejections.scene_collision), (2, 1, 1));
            // The grasp lands on the free block's top face, approaching down.
            let expected = base_from_camera * free * Point3::new(0.0, 0.0, 0.01);
            assert!((c.base_from_gripper.translation.vector - expected.coords).norm() < 1e-9);
            let approach_in_base = c.base_from_gripper.rotation * Vector3::z();
            assert!((approach_in_base - (-Vector3::z())).norm() < 1e-9);
            assert!(c.tilt_rad < 1e-6 && c.clearance_m > 0.0 && (c.height_m - 0.02).abs() < 1e-9, "{c:?}");
        }

        // Re-checked alone against the other blocks, the buried block's grasp
        // collides and the free block's does not.
        let others = |skip: usize| -> Vec<Point3<f64>> {
            let mut poses = vec![buried, on_top, free];
            poses.remove(skip);
            let (pts, _) = samples(&block(), 3000);
            poses.iter().flat_map(|t| pts.iter().map(move |p| t * p)).collect()
        };
        let g = &models[&1].grasps()[0];
        let check = |camera_from_model: &Rigid3, obstacles: &[Point3<f64>]| {
            let camera_from_gripper = camera_from_model * g.model_from_grasp;
            let limits = ApproachLimits::default();
            check_grasp_pose(&camera_from_gripper, None, &gripper, &limits, obstacles, &scene, &PickParams::default())
        };
        assert_eq!(check(&buried, &others(0)), Err(Rejection::SceneCollision));
        assert!(check(&free, &others(2)).is_ok_and(|c| c.clearance_m > 0.01 && c.tilt_rad < 1e-6));

        // With the top block also a candidate, the highest part wins, and
        // the best score still avoids the buried one.
        let mut more = candidates.to_vec();
        more.push(PoseCandidate { model_id: 1, camera_from_model: on_top, score: 0.3 });
        let params = PickParams { strategy: PickStrategy::HighestPart, ..PickParams::default() };
        assert_eq!(choose_grasp(&more, &models, &gripper, &scene, &params).expect("pick").candidate, 2);
        let params = PickParams { strategy: PickStrategy::BestScore, ..PickParams::default() };
        assert_eq!(choose_grasp(&more, &models, &gripper, &scene, &params).expect("pick").candidate, 1);
    }

    fn jaw() -> Gripper {
        Gripper::try_parallel_jaw("jaw", 0.08, [0.01, 0.02, 0.04], [0.10, 0.04, 0.03]).expect("valid")
    }

    /// Jaw grasps at the block's centre from above: closing along the
    /// block's long side (x) or short side (y).
    fn jaw_grasps() -> (Grasp, Grasp) {
        let along_x = Grasp::from_approach(
            "across-x",
            "jaw",
            Point3::new(0.0, 0.0, 0.0),
            -Vector3::z(),
            Some(Vector3::x()),
            1,
            Some(0.07),
        )
        .expect("valid");
        let along_y = Grasp::from_approach(
            "across-y",
            "jaw",
            Point3::new(0.0, 0.0, 0.0),
            -Vector3::z(),
            Some(Vector3::y()),
            2,
            Some(0.05),
        )
        .expect("valid");
        (along_x, along_y)
    }

    #[test]
    fn a_part_against_the_wall_is_gripped_the_way_the_fingers_fit() {
        let b = bin();
        // The block's long axis points at the +x wall; its end is 4 mm away.
        let against = lying(&b, 0.15 - 0.03 - 0.004, 0.0, 0.01, 0.0);
        let cloud = scene_cloud(&b, &[against]);
        let candidates = [PoseCandidate { model_id: 1, camera_from_model: against, score: 0.8 }];
        let base_from_camera = b.camera_from_bin.inverse();
        let scene = PickScene { points_in_camera: &cloud, bin: &b, base_from_camera: &base_from_camera, depth: None };
        let (across_x, across_y) = jaw_grasps();
        let params = PickParams::default();

        let only_x = pick_model(std::slice::from_ref(&across_x));
        let e = choose_grasp(&candidates, &only_x, &jaw(), &scene, &params).expect_err("the finger hits the wall");
        assert_eq!(e.reason, GraspHurdle::WallCollision);
        assert_eq!(e.rejections.wall_collision, 1);
        assert!(e.to_string().contains("1 against the walls"), "{e}");

        let both = pick_model(&[across_x, across_y]);
        let c = choose_grasp(&candidates, &both, &jaw(), &scene, &params).expect("the other grasp fits");
        assert_eq!(c.grasp_name, "across-y");
        assert_eq!(c.rejections.wall_collision, 1);

        // In the middle of the bin the preferred (priority 1) grasp is taken:
        // the fingertips stop at the block's mid-plane, 1 cm above the floor.
        let middle = lying(&b, 0.0, 0.0, 0.01, 0.0);
        let cloud = scene_cloud(&b, &[middle]);
        let scene = PickScene { points_in_camera: &cloud, bin: &b, base_from_camera: &base_from_camera, depth: None };
        let candidates = [PoseCandidate { model_id: 1, camera_from_model: middle, score: 0.8 }];
        let c = choose_grasp(&candidates, &both, &jaw(), &scene, &params).expect("free");
        assert_eq!(c.grasp_name, "across-x");
        // A jaw's x axis is turned towards the base's x (half-turn symmetric).
        assert!((c.base_from_gripper.rotation * Vector3::x()).dot(&Vector3::x()) > 0.0);
    }

    #[test]
    fn tilted_outside_and_unreachable_grasps_are_counted() {
        let b = bin();
        // A block standing on its 40×20 end: the top grasp approaches sideways.
        let standing = b.camera_from_bin
            * Rigid3::from_parts(
                Translation3::new(0.0, 0.0, 0.03),
                UnitQuaternion::from_axis_angle(&Vector3::y_axis(), std::f64::consts::FRAC_PI_2),
            );
        let outside = lying(&b, 0.2, 0.0, 0.01, 0.0);
        let cloud = scene_cloud(&b, &[standing]);
        let candidates = [
            PoseCandidate { model_id: 1, camera_from_model: standing, score: 0.8 },
            PoseCandidate { model_id: 1, camera_from_model: outside, score: 0.8 },
            PoseCandidate { model_id: 7, camera_from_model: standing, score: 0.8 },
        ];
        let models = pick_model(&[top_suction()]);
        let base_from_camera = b.camera_from_bin.inverse();
        let scene = PickScene { points_in_camera: &cloud, bin: &b, base_from_camera: &base_from_camera, depth: None };
        let e = choose_grasp(&candidates, &models, &Gripper::default_suction(), &scene, &PickParams::default())
            .expect_err("nothing pickable");
        assert_eq!(
            e.rejections,
            RejectionCounts { no_grasps: 1, outside_bin: 1, too_tilted: 1, ..RejectionCounts::default() }
        );
        assert_eq!(e.considered, 2);

        let lying_free = lying(&b, 0.0, 0.0, 0.01, 0.0);
        let candidates = [PoseCandidate { model_id: 1, camera_from_model: lying_free, score: 0.8 }];
        let params = PickParams { max_reach_m: Some(0.01), ..PickParams::default() };
        let e = choose_grasp(&candidates, &models, &Gripper::default_suction(), &scene, &params).expect_err("far");
        assert_eq!(e.reason, GraspHurdle::OutOfReach);

        let e = choose_grasp(&[], &models, &Gripper::default_suction(), &scene, &params).expect_err("empty");
        assert_eq!(e.reason, GraspHurdle::NoCandidates);
        // Grasps for another gripper do not apply.
        let e = choose_grasp(&candidates, &models, &jaw(), &scene, &PickParams::default()).expect_err("no grasp");
        assert_eq!(e.reason, GraspHurdle::NoGrasps);
    }

    #[test]
    fn grasps_expand_over_the_symmetry_group() {
        let g = top_suction();
        let two_fold = Symmetries {
            continuous: vec![],
            discrete: vec![rotation_about(&Vector3::x(), &Point3::origin(), std::f64::consts::PI)],
        };
        let e = expand_over_symmetries(std::slice::from_ref(&g), &two_fold, 12);
        assert_eq!(e.len(), 2);
        assert_eq!(e[0], g);
        assert_eq!(e[1].name, "top@1");
        // The flipped grasp is on the bottom face, approaching upwards.
        assert!((e[1].model_from_grasp.translation.vector - Vector3::new(0.0, 0.0, -0.01)).norm() < 1e-12);
        assert!((e[1].approach_in_model() - Vector3::z()).norm() < 1e-12);

        let side = Grasp::from_approach("side", "s", Point3::new(0.02, 0.0, 0.0), -Vector3::x(), None, 1, None)
            .expect("valid");
        let cylinder = Symmetries {
            continuous: vec![ContinuousSymmetry { axis: Vector3::z(), point: Point3::origin() }],
            discrete: two_fold.discrete.clone(),
        };
        let e = expand_over_symmetries(&[side], &cylinder, 8);
        assert_eq!(e.len(), 16);
        for g in &e {
            // Every copy stays on the cylinder of radius 2 cm, pointing inwards.
            let p = g.model_from_grasp.translation.vector;
            assert!(((p.x * p.x + p.y * p.y).sqrt() - 0.02).abs() < 1e-12);
            assert!((g.approach_in_model() + Vector3::new(p.x, p.y, 0.0) / 0.02).norm() < 1e-9);
        }
    }

    #[test]
    fn default_suction_grasps_sit_inside_flat_faces() {
        let (pts, normals) = samples(&block(), 20_000);
        let gripper = Gripper::default_suction();
        let grasps = default_suction_grasps(&pts, &normals, &gripper, &AutoGraspParams::default());
        assert!(grasps.len() >= 4, "{}", grasps.len());
        // The best of each face direction first (priority 1), then round by
        // round: priorities never fall along the list.
        assert_eq!(grasps[0].priority, 1);
        assert!(grasps.windows(2).all(|w| w[0].priority <= w[1].priority));
        for g in &grasps {
            assert_eq!(g.gripper, "suction");
            let p = g.model_from_grasp.translation.vector;
            let a = g.approach_in_model();
            // Approach along a face normal, inwards, from a face point…
            let axis = a.iamax();
            assert!(a[axis].abs() > 0.999, "{a:?}");
            let half = [0.03, 0.02, 0.01];
            assert!((p[axis].abs() - half[axis]).abs() < 1e-3 && p[axis] * a[axis] < 0.0, "{p:?} {a:?}");
            // …whose cup disc lies fully on that face (with sampling slack).
            for other in (0..3).filter(|&i| i != axis) {
                assert!(p[other].abs() + 0.010 <= half[other] + 0.002, "{} at {p:?}", g.name);
            }
        }
        // The 20 mm sides cannot hold a 20 mm cup fully; the big faces can —
        // both of them, whichever side the part lies on in the bin.
        assert!(grasps.iter().any(|g| g.approach_in_model().z > 0.999));
        assert!(grasps.iter().any(|g| g.approach_in_model().z < -0.999));
        assert!(default_suction_grasps(&pts, &normals, &jaw(), &AutoGraspParams::default()).is_empty());
    }

    #[test]
    fn suction_grasps_spread_over_each_face() {
        // A 200 × 40 mm plate: its top face holds a 10 mm cup anywhere along
        // it. The grasps on that face reach both ends of it (a part half
        // under another one keeps a grasp), each round adds one grasp per
        // face direction, and no two grasps lie closer than the cup radius.
        let plate = TriMesh::cuboid(Point3::new(-0.1, -0.02, -0.005), Point3::new(0.1, 0.02, 0.005));
        let (pts, normals) = samples(&plate, 40_000);
        let cup = Gripper::try_suction("cup", 0.01, 0.1).expect("cup");
        let grasps = default_suction_grasps(&pts, &normals, &cup, &AutoGraspParams::default());
        let top: Vec<&Grasp> = grasps.iter().filter(|g| g.approach_in_model().z < -0.999).collect();
        assert!(top.len() >= 5, "{} grasps on the top face", top.len());
        let xs: Vec<f64> = top.iter().map(|g| g.model_from_grasp.translation.vector.x).collect();
        let (lo, hi) = xs.iter().fold((f64::INFINITY, f64::NEG_INFINITY), |(l, h), &x| (l.min(x), h.max(x)));
        assert!(lo < -0.07 && hi > 0.07, "the top face's grasps span {lo:.3}..{hi:.3} m");
        // Top and bottom are the only faces wide enough: rounds alternate.
        let first_two: Vec<u32> = grasps.iter().take(2).map(|g| g.priority).collect();
        assert_eq!(first_two, [1, 1]);
        assert!(top.iter().any(|g| g.priority == 2));
        for (i, a) in grasps.iter().enumerate() {
            for b in &grasps[i + 1..] {
                let d = (a.model_from_grasp.translation.vector - b.model_from_grasp.translation.vector).norm();
                assert!(d >= 0.01, "{} and {} {d} m apart", a.name, b.name);
            }
        }
        // The cap holds.
        let few = AutoGraspParams { max_grasps: 3, ..AutoGraspParams::default() };
        assert_eq!(default_suction_grasps(&pts, &normals, &cup, &few).len(), 3);
    }

    #[test]
    fn default_suction_grasps_avoid_the_parts_own_protrusions_and_thin_walls() {
        // A 3 mm plate with a 6 mm post standing 30 mm tall on its centre.
        let plate = TriMesh::cuboid(Point3::new(-0.04, -0.03, -0.0015), Point3::new(0.04, 0.03, 0.0015));
        let post = TriMesh::cuboid(Point3::new(-0.003, -0.003, 0.0015), Point3::new(0.003, 0.003, 0.0315));
        let (pts, normals) = samples(&plate.merged(&post), 30_000);
        let grasps = default_suction_grasps(&pts, &normals, &Gripper::default_suction(), &AutoGraspParams::default());
        let on_top: Vec<&Grasp> = grasps.iter().filter(|g| g.approach_in_model().z < -0.999).collect();
        assert!(!on_top.is_empty(), "the plate's top face has room beside the post: {grasps:?}");
        for g in &grasps {
            let p = g.model_from_grasp.translation.vector;
            if g.approach_in_model().z < -0.999 {
                // The cup (radius 10 mm) must clear the post (half width 3 mm).
                assert!(p.x.abs().max(p.y.abs()) >= 0.013 - 1e-3, "{} at {p:?}", g.name);
                assert!((p.z - 0.0015).abs() < 1e-3, "on the plate's top face: {p:?}");
            }
            // Thin-wall faces are planar patches of their own side only.
            assert!(g.approach_in_model().z.abs() > 0.999, "{} approaches {:?}", g.name, g.approach_in_model());
        }
    }

    /// A closed cylinder along x (radius, length; `segments` facets).
    fn closed_cylinder(radius: f64, length: f64, segments: u32) -> TriMesh {
        let mut v = vec![Point3::new(-length / 2.0, 0.0, 0.0), Point3::new(length / 2.0, 0.0, 0.0)];
        for k in 0..segments {
            let t = std::f64::consts::TAU * k as f64 / segments as f64;
            v.push(Point3::new(-length / 2.0, radius * t.cos(), radius * t.sin()));
            v.push(Point3::new(length / 2.0, radius * t.cos(), radius * t.sin()));
        }
        let mut tris = Vec::new();
        for k in 0..segments {
            let (a0, a1) = (2 + 2 * k, 3 + 2 * k);
            let (b0, b1) = (2 + 2 * ((k + 1) % segments), 3 + 2 * ((k + 1) % segments));
            tris.extend([[a0, b0, b1], [a0, b1, a1], [0, b0, a0], [1, a1, b1]]);
        }
        TriMesh::try_new(v, tris).expect("a valid cylinder").oriented_outward()
    }

    #[test]
    fn suction_grasps_seal_on_a_tube_within_the_cup_compliance() {
        // R = 15 mm under a 5 mm cup: 0.83 mm of sag under the lip.
        let (pts, normals) = samples(&closed_cylinder(0.015, 0.08, 96), 20_000);
        let cup = Gripper::try_suction("suction", 0.005, 0.1).expect("a valid cup");
        let side = |g: &Grasp| g.approach_in_model().x.abs() < 0.05;
        let grasps = default_suction_grasps(&pts, &normals, &cup, &AutoGraspParams::default());
        let on_side: Vec<&Grasp> = grasps.iter().filter(|g| side(g)).collect();
        assert!(on_side.len() >= 8, "{} side grasps of {}", on_side.len(), grasps.len());
        for g in &on_side {
            // On the surface, approaching towards the axis.
            let p = g.model_from_grasp.translation.vector;
            let r = p.y.hypot(p.z);
            assert!((r - 0.015).abs() < 1e-3, "{} at radius {r}", g.name);
            let a = g.approach_in_model();
            assert!((a + Vector3::new(0.0, p.y, p.z) / r).norm() < 0.1, "{} approaches {a:?}", g.name);
        }
        // Around the whole tube: a side grasp for every way it can lie.
        let expanded = expand_over_symmetries(&grasps, &Symmetries::default(), 1);
        assert!(orientation_coverage(&expanded, 45f64.to_radians(), 500) > 0.99);
        // A stiff lip (0.3 mm) seals on the end caps only.
        let stiff = AutoGraspParams { seal_tolerance_m: 0.0003, ..AutoGraspParams::default() };
        let grasps = default_suction_grasps(&pts, &normals, &cup, &stiff);
        assert!(!grasps.is_empty() && grasps.iter().all(|g| g.approach_in_model().x.abs() > 0.999), "{grasps:?}");
    }

    #[test]
    fn no_suction_grasp_over_a_slot() {
        // Two 30 × 60 mm plates with a 3 mm slot between them.
        let a = TriMesh::cuboid(Point3::new(-0.0315, -0.03, -0.002), Point3::new(-0.0015, 0.03, 0.002));
        let b = TriMesh::cuboid(Point3::new(0.0015, -0.03, -0.002), Point3::new(0.0315, 0.03, 0.002));
        let (pts, normals) = samples(&a.merged(&b), 30_000);
        let cup = Gripper::try_suction("suction", 0.006, 0.1).expect("a valid cup");
        let grasps = default_suction_grasps(&pts, &normals, &cup, &AutoGraspParams::default());
        assert!(grasps.len() >= 4, "{grasps:?}");
        // The check resolves gaps wider than two sample spacings (the
        // plates' 8640 mm² hold 30 000 samples: 0.54 mm apart): the lip may
        // reach that far over the slot's edge, no farther.
        let resolution = 2.0 * (8.64e-3f64 / 30_000.0).sqrt();
        for g in &grasps {
            let p = g.model_from_grasp.translation.vector;
            assert!(p.x.abs() >= 0.0015 + 0.006 - resolution, "{} leaks over the slot at {p:?}", g.name);
        }
    }

    #[test]
    fn orientation_coverage_counts_the_cap_within_the_tilt() {
        let down = |v: Vector3<f64>| {
            Grasp::from_approach("g", "suction", Point3::origin(), v, None, 1, None).expect("a valid grasp")
        };
        let cap = (1.0 - 45f64.to_radians().cos()) / 2.0;
        let one = orientation_coverage(&[down(Vector3::z())], 45f64.to_radians(), 2000);
        assert!((one - cap).abs() < 0.005, "{one} vs {cap}");
        let two = orientation_coverage(&[down(Vector3::z()), down(-Vector3::z())], 45f64.to_radians(), 2000);
        assert!((two - 2.0 * cap).abs() < 0.01, "{two}");
        assert_eq!(orientation_coverage(&[], 1.0, 100), 0.0);
    }

    #[test]
    fn a_suction_grasp_needs_its_surface_in_the_measured_depth() {
        use crate::geometry::camera::Intrinsics;
        // A face 0.5 m under the camera, with a 10 mm wide gap at x ∈ [20, 30] mm
        // showing the floor 0.6 m down.
        let k = Intrinsics { width: 320, height: 240, fx: 600.0, fy: 600.0, cx: 160.0, cy: 120.0 };
        let z: Vec<f32> = (0..320 * 240)
            .map(|i| {
                let x = ((i % 320) as f64 - 160.0) / 600.0 * 0.5;
                if (0.02..0.03).contains(&x) { 0.6 } else { 0.5 }
            })
            .collect();
        let df = DepthFrame::try_new(k, z).expect("depth");
        let params = PickParams::default();
        // The cup approaches along the optical axis (gripper +z = camera +z).
        let at = |x: f64, z: f64| Rigid3::from_parts(Translation3::new(x, 0.0, z), UnitQuaternion::identity());
        assert!(surface_shows(&df, &at(0.0, 0.5), 0.005, &params));
        assert!(surface_shows(&df, &at(0.0, 0.502), 0.005, &params), "within the tolerance");
        assert!(!surface_shows(&df, &at(0.0, 0.495), 0.005, &params), "5 mm above the surface");
        assert!(!surface_shows(&df, &at(0.025, 0.5), 0.005, &params), "over the gap");
        let mut corner = vec![0.0; 320 * 240];
        corner[0] = 0.5;
        let missing = DepthFrame::try_new(k, corner).expect("depth");
        assert!(!surface_shows(&missing, &at(0.0, 0.5), 0.005, &params), "nothing measured");
    }

    #[test]
    fn symmetric_copies_of_a_cup_off_the_surface_are_dropped() {
        use crate::geometry::symmetry::ContinuousSymmetry;
        // A 60 × 40 mm plate taken, wrongly, as symmetric about z: a cup at
        // x = 20 mm turned by 90° would sit on the long edge.
        let (pts, _) = samples(&block(), 20_000);
        let g = Grasp::from_approach("top", "suction", Point3::new(0.02, 0.0, 0.01), -Vector3::z(), None, 1, None)
            .expect("a valid grasp");
        let axis = ContinuousSymmetry { axis: Vector3::z(), point: Point3::origin() };
        let sym = Symmetries { continuous: vec![axis], discrete: Vec::new() };
        let mut pick = PickModel::new(&[g], &sym, 12, ApproachLimits::default(), pts).expect("pick model");
        assert_eq!(pick.grasps().len(), 12);
        let dropped = pick.retain_supported_cups(0.008, 0.0015);
        assert!(dropped > 0 && !pick.grasps().is_empty(), "dropped {dropped}");
        for k in pick.grasps() {
            let p = k.model_from_grasp.translation.vector;
            assert!(p.x.abs() <= 0.03 - 0.007 && p.y.abs() <= 0.02 - 0.007, "{} at {p:?}", k.name);
        }
    }

    #[test]
    fn invalid_grippers_and_grasps_are_named() {
        assert!(matches!(Gripper::try_suction("s", 0.0, 0.1), Err(GraspError::BadDimension { what: "radius", .. })));
        assert!(Gripper::try_parallel_jaw("j", 0.05, [0.01, f64::NAN, 0.04], [0.1, 0.1, 0.1]).is_err());
        let e = Grasp::from_approach("g", "s", Point3::origin(), Vector3::z(), Some(Vector3::z() * 2.0), 1, None);
        assert_eq!(e, Err(GraspError::ClosingAlongApproach { grasp: "g".into() }));
        let e = Grasp::from_approach("g", "s", Point3::origin(), Vector3::zeros(), None, 1, None);
        assert!(matches!(e, Err(GraspError::BadDirection { .. })));
        assert_eq!(
            PickModel::new(&[], &Symmetries::default(), 1, ApproachLimits::default(), vec![]).err(),
            Some(GraspError::NoModelPoints)
        );
    }

    #[test]
    fn signed_distances_of_the_primitives() {
        let b = Volume::Box { min: Point3::new(-1.0, -1.0, -1.0), max: Point3::new(1.0, 1.0, 1.0) };
        assert!((b.signed_distance(&Point3::new(0.0, 0.0, 0.0)) + 1.0).abs() < 1e-12);
        assert!((b.signed_distance(&Point3::new(3.0, 0.0, 0.0)) - 2.0).abs() < 1e-12);
        assert!((b.signed_distance(&Point3::new(2.0, 2.0, 0.0)) - 2f64.sqrt()).abs() < 1e-12);
        let c = Volume::Cylinder { radius: 1.0, z_min: -2.0, z_max: 0.0 };
        assert!((c.signed_distance(&Point3::new(0.0, 0.0, -1.0)) + 1.0).abs() < 1e-12);
        assert!((c.signed_distance(&Point3::new(2.0, 0.0, -1.0)) - 1.0).abs() < 1e-12);
        assert!((c.signed_distance(&Point3::new(0.0, 0.0, 0.5)) - 0.5).abs() < 1e-12);
        for p in c.surface_points(0.1) {
            assert!(c.signed_distance(&p).abs() < 1e-9);
        }
        for p in b.surface_points(0.3) {
            assert!(b.signed_distance(&p).abs() < 1e-9);
        }
    }

    proptest! {
        #![proptest_config(ProptestConfig::with_cases(16))]
        /// The choice does not depend on where the robot base is, and the
        /// pose sent is the chosen grasp composed through the frames.
        #[test]
        fn the_choice_is_invariant_to_the_base_frame(
            w in prop::array::uniform3(-3.0f64..3.0),
            t in prop::array::uniform3(-2.0f64..2.0),
        ) {
            let b = bin();
            let poses = [lying(&b, -0.06, 0.03, 0.01, 0.2), lying(&b, 0.07, -0.02, 0.01, 1.0), lying(&b, 0.065, -0.015, 0.03, 0.0)];
            let cloud = scene_cloud(&b, &poses);
            let candidates: Vec<PoseCandidate> = poses[..2]
                .iter()
                .map(|p| PoseCandidate { model_id: 1, camera_from_model: *p, score: 0.5 })
                .collect();
            let models = pick_model(&[top_suction()]);
            let base_from_camera = Rigid3::from_parts(Translation3::new(t[0], t[1], t[2]), UnitQuaternion::from_scaled_axis(Vector3::from(w)));
            let scene = PickScene { points_in_camera: &cloud, bin: &b, base_from_camera: &base_from_camera, depth: None };
            let c = choose_grasp(&candidates, &models, &Gripper::default_suction(), &scene, &PickParams::default()).expect("pick");
            prop_assert_eq!(c.candidate, 0);
            let grasp = &models[&1].grasps()[c.grasp];
            let expected = base_from_camera * candidates[0].camera_from_model * grasp.model_from_grasp;
            prop_assert!((c.base_from_gripper.translation.vector - expected.translation.vector).norm() < 1e-9);
            let za = c.base_from_gripper.rotation * Vector3::z();
            prop_assert!((za - expected.rotation * Vector3::z()).norm() < 1e-9);
            // The suction roll is turned towards the base's x axis.
            let x = c.base_from_gripper.rotation * Vector3::x();
            let target = Vector3::x() - za * za.dot(&Vector3::x());
            if target.norm() > 1e-3 {
                prop_assert!((x - target.normalize()).norm() < 1e-6);
            }
        }
    }
}
