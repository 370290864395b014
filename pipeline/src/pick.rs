//! One frame to one pick: bin → segments → registered, verified candidates
//! → the best pickable grasp in the robot base frame, or a NoPick reason.

use std::collections::BTreeMap;

use nalgebra::{Point3, Vector3};
use zerobp_core::frame::bin::{BinDetection, BinPrior};
use zerobp_core::frame::depth::DepthFrame;
use zerobp_core::geometry::cloud::voxel_subsample;
use zerobp_core::geometry::transform::Rigid3;
use zerobp_core::grasp::{
    AutoGraspParams, Grasp, GraspHurdle, Gripper, PickChoice, PickModel, PickParams, PickScene, PoseCandidate,
    choose_grasp, default_suction_grasps,
};
use zerobp_protocol::NoPickReason;

use crate::frame::segment_frame;
use crate::params::PipelineParams;
use crate::part::PartModel;
use crate::passes::{Candidate, register_segments};

/// The standard cup radii tried for automatic suction grasps, largest first.
pub const AUTO_CUP_RADII_M: [f64; 5] = [0.010, 0.0075, 0.006, 0.005, 0.004];
/// The length of zerobp's own suction cup.
pub const AUTO_CUP_LENGTH_M: f64 = 0.1;
/// A cup size is taken once it finds this many flat patches.
pub const AUTO_CUP_ENOUGH: usize = 3;

/// Automatic suction grasps on the flat patches of a part's surface.
///
/// zerobp's own cup (`length_m` long) at the largest of `radii_m` (the standard ones: [`AUTO_CUP_RADII_M`]) that
/// finds at least [`AUTO_CUP_ENOUGH`] patches, or the radius that finds
/// most. The daemon and the grasp benchmark both choose this way.
pub fn auto_suction(
    points: &[Point3<f64>],
    normals: &[Vector3<f64>],
    radii_m: &[f64],
    length_m: f64,
    params: &AutoGraspParams,
) -> Result<(Gripper, Vec<Grasp>), zerobp_core::grasp::GraspError> {
    let candidates: Vec<Gripper> =
        radii_m.iter().map(|&r| Gripper::try_suction("suction", r, length_m)).collect::<Result<_, _>>()?;
    let mut best: Option<(Gripper, Vec<Grasp>)> = None;
    for g in candidates {
        let found = default_suction_grasps(points, normals, &g, params);
        let enough = found.len() >= AUTO_CUP_ENOUGH;
        if best.as_ref().is_none_or(|(_, b)| found.len() > b.len()) {
            best = Some((g, found));
        }
        if enough {
            break;
        }
    }
    Ok(best.unwrap_or_else(|| (Gripper::default_suction(), Vec::new())))
}

/// A part ready for a cycle: its registration model, grasps and gripper.
#[derive(Debug)]
pub struct PickablePart {
    pub part: PartModel,
    /// The grasp model under key 0 (the shape `choose_grasp` takes).
    pub pick: BTreeMap<u32, PickModel>,
    pub gripper: Gripper,
}

/// How grasps are chosen.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PickSettings {
    pub params: PickParams,
    /// Candidates scoring below this are never picked.
    pub min_score: f64,
}

impl Default for PickSettings {
    fn default() -> Self {
        Self { params: PickParams::default(), min_score: 0.2 }
    }
}

/// Where a cycle's time went, as the caller's clock saw it at each
/// boundary: the pipeline reads no clock, it reports the stage it finished.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Stage {
    Segmented,
    Registered,
    GraspChosen,
}

/// What one frame gave.
#[derive(Debug)]
pub struct FramePick {
    /// The bin, when it was found.
    pub detection: Option<BinDetection>,
    pub segments: usize,
    /// Verified candidates scoring at least `min_score`, best first.
    pub candidates: Vec<Candidate>,
    /// Candidates before the score threshold.
    pub found: usize,
    /// The pick, or why there is none.
    pub outcome: Result<PickChoice, NoPick>,
}

/// Why a frame gives no pick.
#[derive(Debug, Clone, PartialEq)]
pub struct NoPick {
    pub reason: NoPickReason,
    /// For NoGrasp: the grasp test that rejected the most grasps.
    pub hurdle: Option<GraspHurdle>,
    pub text: String,
}

/// One captured frame as a cycle sees it.
#[derive(Debug, Clone, Copy)]
pub struct CycleFrame<'a> {
    pub depth: &'a DepthFrame,
    /// The calibrated bin, or detect it.
    pub prior: &'a BinPrior,
    /// Where the robot base is (hand-eye calibration).
    pub base_from_camera: &'a Rigid3,
}

/// One frame of a cycle: the bin, the segments, both registration passes,
/// and the best pickable grasp in the robot base frame. `on_stage` is
/// called as each stage ends (for the caller's timings); `should_stop` is
/// polled between registrations.
pub fn pick_in_frame(
    frame: &CycleFrame<'_>,
    part: &PickablePart,
    params: &PipelineParams,
    pick: &PickSettings,
    should_stop: &(dyn Fn() -> bool + Sync),
    on_stage: &mut dyn FnMut(Stage),
) -> FramePick {
    let (df, prior, base_from_camera) = (frame.depth, frame.prior, frame.base_from_camera);
    let model = &part.part;
    let no = |reason, text: String, detection, segments| FramePick {
        detection,
        segments,
        candidates: Vec::new(),
        found: 0,
        outcome: Err(NoPick { reason, hurdle: None, text }),
    };
    let (det, segs) = match segment_frame(df, prior, Some(model.diameter_m), params) {
        Ok(r) => r,
        Err(e) => return no(NoPickReason::BinNotFound, e.to_string(), None, 0),
    };
    on_stage(Stage::Segmented);
    if segs.is_empty() {
        let text = format!("no part-sized regions among {} bin pixels", det.roi_pixels);
        return no(NoPickReason::NoParts, text, Some(det), 0);
    }
    let mut cands = register_segments(df, &segs, model, params, should_stop).candidates;
    on_stage(Stage::Registered);
    let found = cands.len();
    cands.retain(|c| c.score >= pick.min_score);
    // The obstacles: every bin pixel's point, thinned to 3 mm voxels.
    let roi_points: Vec<_> =
        det.roi.iter().enumerate().filter(|(_, r)| **r).filter_map(|(i, _)| df.point_at(i)).collect();
    let scene_points = voxel_subsample(&roi_points, 0.003).map(|v| v.points).unwrap_or(roi_points);
    let candidates: Vec<PoseCandidate> = cands
        .iter()
        .map(|c| PoseCandidate { model_id: 0, camera_from_model: c.camera_from_model, score: c.score })
        .collect();
    let scene = PickScene { points_in_camera: &scene_points, bin: &det.bin, base_from_camera };
    let choice = choose_grasp(&candidates, &part.pick, &part.gripper, &scene, &pick.params);
    on_stage(Stage::GraspChosen);
    tracing::debug!(segments = segs.len(), candidates = cands.len(), scene_points = scene_points.len(), "frame");
    let outcome = match choice {
        Ok(c) => Ok(c),
        Err(np) if np.reason == GraspHurdle::NoCandidates => Err(NoPick {
            reason: NoPickReason::NoPose,
            hurdle: None,
            text: format!(
                "no pose verified among {} regions ({found} registered, none scoring ≥ {})",
                segs.len(),
                pick.min_score
            ),
        }),
        Err(np) => Err(NoPick { reason: NoPickReason::NoGrasp, hurdle: Some(np.reason), text: np.to_string() }),
    };
    FramePick { detection: Some(det), segments: segs.len(), candidates: cands, found, outcome }
}
