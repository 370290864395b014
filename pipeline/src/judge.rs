//! The simulator's judge of a pick: what a real robot would find when it
//! goes where the pipeline said. Used by the closed-loop cell and by
//! `zerobp pick-eval`, so both judge a pick the same way (pick-eval counts
//! the contact apart, the cell requires it).
//!
//! A pick is good when the chosen candidate is a correctly posed part
//! (ADD(-S) below `threshold` × diameter against the nearest true part),
//! the gripper touches that part's true surface (a suction cup with its
//! whole disc, so that it seals; a jaw with its centre), and the gripper,
//! swept along its approach, is free of the bin and of every *other* true
//! part.

use nalgebra::Point3;
use zerobp_core::frame::bin::BinBox;
use zerobp_core::geometry::transform::Rigid3;
use zerobp_core::grasp::{
    ApproachLimits, Gripper, GripperShape, PickParams, PickScene, Rejection, check_grasp_pose, cup_disc_probes,
};
use zerobp_core::metrics::ObjectModel;

/// The truth a pick is judged against, and how.
#[derive(Debug)]
pub struct Judge<'a> {
    /// The part's evaluation model (ADD or ADD-S by its symmetry).
    pub model: &'a ObjectModel,
    /// Surface samples of the part (model frame), sparse: the true parts
    /// as obstacles.
    pub surface: &'a [Point3<f64>],
    /// Dense surface samples (model frame) for the contact test: spaced
    /// well below `contact_m`, so a gripper centre on the surface of a
    /// large part is never judged off it for want of samples.
    pub contact_surface: &'a [Point3<f64>],
    /// Correct pose: error below this fraction of the diameter.
    pub threshold: f64,
    /// The gripper's centre (a suction cup: its whole disc) must be this
    /// close to the true surface.
    pub contact_m: f64,
    pub params: &'a PickParams,
}

/// What the judge found.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Verdict {
    /// The true part the candidate is a correct pose of (index into the
    /// truths), with the pose error in metres; `None`: a wrong pose.
    pub target: Option<(usize, f64)>,
    /// The gripper touches that part: a jaw's centre, or every probe of a
    /// suction cup's disc ([`cup_disc_probes`]), within `contact_m` of its
    /// true surface.
    pub in_contact: bool,
    /// The first check the grasp fails against the true scene.
    pub rejected: Option<Rejection>,
}

impl Verdict {
    /// A good pick: the right part, touched, collision-free.
    pub fn is_good(&self) -> bool {
        self.target.is_some() && self.in_contact && self.rejected.is_none()
    }
}

/// The true scene a pick is judged in.
#[derive(Debug, Clone, Copy)]
pub struct TrueScene<'a> {
    /// The true parts of the judged part type (camera_from_model each).
    pub truths: &'a [Rigid3],
    /// Surface points of the parts of other types (camera frame): obstacles.
    pub other_parts: &'a [Point3<f64>],
    pub bin: &'a BinBox,
    pub base_from_camera: &'a Rigid3,
}

/// Judges a pick: the candidate's `camera_from_model` and the gripper pose
/// the pipeline chose (`camera_from_gripper`, jaw `opening_m`) in the true
/// scene.
pub fn judge_pick(
    judge: &Judge<'_>,
    camera_from_model: &Rigid3,
    camera_from_gripper: &Rigid3,
    opening_m: Option<f64>,
    gripper: &Gripper,
    approach: &ApproachLimits,
    truth: &TrueScene<'_>,
) -> Verdict {
    let (truths, bin, base_from_camera) = (truth.truths, truth.bin, truth.base_from_camera);
    let limit = judge.threshold * judge.model.diameter_m();
    let target = truths
        .iter()
        .enumerate()
        .filter_map(|(k, t)| judge.model.error_below(camera_from_model, t, limit).map(|e| (k, e)))
        .min_by(|a, b| a.1.total_cmp(&b.1));
    let Some((k, _)) = target else { return Verdict { target: None, in_contact: false, rejected: None } };
    // What must touch the true surface: a jaw's centre; every probe of a
    // suction cup's disc (a cup partly over an edge leaks).
    let touching: Vec<Point3<f64>> = match gripper.shape {
        GripperShape::Suction { radius_m, .. } => {
            cup_disc_probes(radius_m).iter().map(|p| camera_from_gripper * p).collect()
        }
        GripperShape::ParallelJaw { .. } => vec![Point3::from(camera_from_gripper.translation.vector)],
    };
    let in_contact =
        touching.iter().all(|q| judge.contact_surface.iter().any(|p| (truths[k] * p - q).norm() < judge.contact_m));
    let obstacles: Vec<Point3<f64>> = truths
        .iter()
        .enumerate()
        .filter(|(j, _)| *j != k)
        .flat_map(|(_, t)| judge.surface.iter().map(move |p| t * p))
        .chain(truth.other_parts.iter().copied())
        .collect();
    // Against the truth: no measured depth to consult.
    let scene = PickScene { points_in_camera: &obstacles, bin, base_from_camera, depth: None };
    let rejected =
        check_grasp_pose(camera_from_gripper, opening_m, gripper, approach, &obstacles, &scene, judge.params).err();
    Verdict { target, in_contact, rejected }
}

#[cfg(test)]
mod tests {
    use nalgebra::{Translation3, UnitQuaternion, Vector3};
    use zerobp_core::geometry::mesh::TriMesh;

    use super::*;

    #[test]
    fn a_cup_over_the_edge_does_not_touch_the_part() {
        // A 60 × 40 × 8 mm plate 0.5 m under the camera, its top facing it.
        let mesh = TriMesh::cuboid(Point3::new(-0.03, -0.02, -0.004), Point3::new(0.03, 0.02, 0.004));
        let dense = mesh.sample_surface(20_000, 1).points;
        let model = ObjectModel::try_new(0, mesh.vertices().to_vec(), mesh.diameter(), false).expect("model");
        let truth = Rigid3::from_parts(
            Translation3::new(0.0, 0.0, 0.5),
            UnitQuaternion::from_axis_angle(&Vector3::x_axis(), std::f64::consts::PI),
        );
        let params = PickParams::default();
        let judge = Judge {
            model: &model,
            surface: &dense,
            contact_surface: &dense,
            threshold: 0.1,
            contact_m: 0.003,
            params: &params,
        };
        let bin = BinBox {
            camera_from_bin: Rigid3::from_parts(Translation3::new(0.0, 0.0, 0.6), truth.rotation),
            inner_m: [0.4, 0.3, 0.2],
        };
        let base = bin.camera_from_bin.inverse();
        let scene = TrueScene { truths: &[truth], other_parts: &[], bin: &bin, base_from_camera: &base };
        let cup = Gripper::try_suction("suction", 0.008, 0.1).expect("cup");
        // The cup approaches along the optical axis onto the top face (z = −4 mm
        // in the camera-facing model frame is 0.496 m deep).
        let at = |x: f64| Rigid3::from_parts(Translation3::new(x, 0.0, 0.496), UnitQuaternion::identity());
        let judged = |x: f64| judge_pick(&judge, &truth, &at(x), None, &cup, &ApproachLimits::default(), &scene);
        let centred = judged(0.0);
        assert!(centred.is_good(), "{centred:?}");
        // 2 mm from the edge: the centre is on the face, 5 mm of the disc
        // (at 0.9 of its radius) are not.
        let over = judged(0.028);
        assert!(over.target.is_some() && !over.in_contact && !over.is_good(), "{over:?}");
    }
}
