//! The simulator's judge of a pick: what a real robot would find when it
//! goes where the pipeline said. Used by the closed-loop cell and by
//! `zerobp pick-eval`, so both judge a pick the same way (pick-eval counts
//! the contact apart, the cell requires it).
//!
//! A pick is good when the chosen candidate is a correctly posed part
//! (ADD(-S) below `threshold` × diameter against the nearest true part),
//! the gripper's centre touches that part's true surface, and the gripper,
//! swept along its approach, is free of the bin and of every *other* true
//! part.

use nalgebra::Point3;
use zerobp_core::frame::bin::BinBox;
use zerobp_core::geometry::transform::Rigid3;
use zerobp_core::grasp::{ApproachLimits, Gripper, PickParams, PickScene, Rejection, check_grasp_pose};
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
    /// The gripper's centre must be this close to the true surface.
    pub contact_m: f64,
    pub params: &'a PickParams,
}

/// What the judge found.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Verdict {
    /// The true part the candidate is a correct pose of (index into the
    /// truths), with the pose error in metres; `None`: a wrong pose.
    pub target: Option<(usize, f64)>,
    /// The gripper's centre is within `contact_m` of that part's surface.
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
    let tcp = Point3::from(camera_from_gripper.translation.vector);
    let in_contact = judge.contact_surface.iter().any(|p| (truths[k] * p - tcp).norm() < judge.contact_m);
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
