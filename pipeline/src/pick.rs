//! One frame to one pick: bin → segments → registered, verified candidates
//! → the best pickable grasp in the robot base frame, or a NoPick reason.

use nalgebra::{Point3, Vector3};
use zerobp_core::frame::bin::{BinDetection, BinPrior};
use zerobp_core::frame::depth::DepthFrame;
use zerobp_core::geometry::cloud::voxel_subsample;
use zerobp_core::geometry::symmetry::Symmetries;
use zerobp_core::geometry::transform::Rigid3;
use zerobp_core::grasp::{
    AutoGraspParams, Grasp, GraspHurdle, GraspSurface, Gripper, PickChoice, PickScene, PoseCandidate, choose_grasp,
    expand_over_symmetries, orientation_coverage,
};
use zerobp_protocol::NoPickReason;

use crate::first::pick_first;
use crate::frame::segment_frame;
use crate::params::PipelineParams;
use crate::part::{PickSettings, PickablePart};
use crate::passes::{Candidate, register_segments};
use crate::recall::{Recall, recheck};

/// The standard cup radii tried for automatic suction grasps, largest first.
pub const AUTO_CUP_RADII_M: [f64; 5] = [0.010, 0.0075, 0.006, 0.005, 0.004];
/// The length of zerobp's own suction cup.
pub const AUTO_CUP_LENGTH_M: f64 = 0.1;
/// A larger cup (it holds better) is preferred while it covers part
/// orientations within this fraction of the best cup's coverage.
pub const AUTO_CUP_COVERAGE_SLACK: f64 = 0.02;
/// Directions over which [`orientation_coverage`] is counted.
const COVERAGE_DIRECTIONS: usize = 500;

/// One cup size tried by [`auto_suction`].
#[derive(Debug, Clone, PartialEq)]
pub struct CupTrial {
    pub radius_m: f64,
    pub grasps: usize,
    /// [`orientation_coverage`] of its grasps, expanded over the symmetries.
    pub coverage: f64,
}

/// The automatic suction gripper of a part, its grasps, and what each cup
/// size would have covered.
#[derive(Debug, Clone)]
pub struct AutoSuction {
    pub gripper: Gripper,
    pub grasps: Vec<Grasp>,
    pub trials: Vec<CupTrial>,
}

/// Automatic suction grasps where zerobp's own cup (`length_m` long) seals
/// on the part's surface, with the cup size chosen for the part.
///
/// A part lies in the bin on any side, so the size is chosen by how many
/// orientations it can pick at all: each of `radii_m` (the standard ones:
/// [`AUTO_CUP_RADII_M`]) is tried, and the largest cup whose
/// [`orientation_coverage`] (grasps expanded over `symmetries`, within
/// `max_tilt_rad` of straight down) is within [`AUTO_CUP_COVERAGE_SLACK`]
/// of the best is taken — a bigger cup holds better, but not at the price
/// of leaving a side of the part without a grasp. The daemon and the grasp
/// benchmark both choose this way.
pub fn auto_suction(
    points: &[Point3<f64>],
    normals: &[Vector3<f64>],
    symmetries: &Symmetries,
    radii_m: &[f64],
    length_m: f64,
    max_tilt_rad: f64,
    params: &AutoGraspParams,
) -> Result<AutoSuction, zerobp_core::grasp::GraspError> {
    let surface = GraspSurface::new(points, normals, params.seeds);
    let mut tried: Vec<(Gripper, Vec<Grasp>, CupTrial)> = Vec::new();
    for &r in radii_m {
        let gripper = Gripper::try_suction("suction", r, length_m)?;
        let grasps = surface.suction_grasps(&gripper, params);
        let mut expanded = expand_over_symmetries(&grasps, symmetries, DEFAULT_COVERAGE_STEPS);
        // A copy over a rough symmetry may sit off the surface.
        expanded.retain(|g| surface.supports_cup(g, r, CUP_SUPPORT_TOLERANCE_M));
        let coverage = orientation_coverage(&expanded, max_tilt_rad, COVERAGE_DIRECTIONS);
        let trial = CupTrial { radius_m: r, grasps: grasps.len(), coverage };
        tried.push((gripper, grasps, trial));
    }
    let trials: Vec<CupTrial> = tried.iter().map(|t| t.2.clone()).collect();
    let best = trials.iter().map(|t| t.coverage).fold(0.0, f64::max);
    let chosen = tried
        .into_iter()
        .filter(|t| !t.1.is_empty() && t.2.coverage >= best - AUTO_CUP_COVERAGE_SLACK)
        .max_by(|a, b| a.2.radius_m.total_cmp(&b.2.radius_m).then(a.1.len().cmp(&b.1.len())));
    Ok(match chosen {
        Some((gripper, grasps, _)) => AutoSuction { gripper, grasps, trials },
        None => AutoSuction { gripper: Gripper::default_suction(), grasps: Vec::new(), trials },
    })
}

/// A cup's disc lies on the surface when every probe is this close to it.
pub const CUP_SUPPORT_TOLERANCE_M: f64 = 0.0015;

/// Steps per continuous symmetry axis when counting coverage.
const DEFAULT_COVERAGE_STEPS: usize = 12;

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
    /// Registrations that returned a pose.
    pub registrations: usize,
    /// Pick-first: the cycle answered on the rank bound with segments
    /// still waiting (they could not have given a better grasp).
    pub stopped_on_bound: bool,
    /// Pick-first: poses searched around after nothing else picked.
    pub searched: usize,
    /// Pick-first: registrations done when the chosen pose was found.
    pub found_after: Option<usize>,
    /// Pick-first: poses not picked because they place the instance of a
    /// pick the robot missed (its part still lay there at this capture).
    pub repeats_of_misses: usize,
    /// Feasible picks refused because a twin of their pose agrees nearly
    /// as well ([`crate::params::Twins::pick_margin`]).
    pub ambiguous: usize,
    /// Pick-first: crops at the top of what no believable pose explained,
    /// registered once nothing picked from the segments.
    pub seed_crops: usize,
    /// The pick, or why there is none.
    pub outcome: Result<PickChoice, NoPick>,
    /// Poses of the last cycle re-verified on this frame and offered.
    pub reused: usize,
    /// What the next cycle may reuse ([`crate::recall`]; pick-first with
    /// reuse enabled, when the frame got as far as registering).
    pub recall: Option<Recall>,
}

/// Why a frame gives no pick.
#[derive(Debug, Clone, PartialEq)]
pub struct NoPick {
    pub reason: NoPickReason,
    /// For NoGrasp: the grasp test that rejected the most grasps.
    pub hurdle: Option<GraspHurdle>,
    pub text: String,
}

/// The obstacles a grasp is checked against: every point of the bin's
/// region, thinned to 3 mm voxels.
pub fn obstacle_points(df: &DepthFrame, det: &BinDetection) -> Vec<Point3<f64>> {
    let roi_points: Vec<_> =
        det.roi.iter().enumerate().filter(|(_, r)| **r).filter_map(|(i, _)| df.point_at(i)).collect();
    voxel_subsample(&roi_points, 0.003).map(|v| v.points).unwrap_or(roi_points)
}

/// One captured frame as a cycle sees it.
#[derive(Debug, Clone, Copy)]
pub struct CycleFrame<'a> {
    pub depth: &'a DepthFrame,
    /// The calibrated bin, or detect it.
    pub prior: &'a BinPrior,
    /// Where the robot base is (hand-eye calibration).
    pub base_from_camera: &'a Rigid3,
    /// What the last cycle of this part left, from the same fixed camera
    /// (`None`: start from scratch).
    pub last: Option<&'a Recall>,
    /// The learned boundary network, when the caller runs one.
    pub boundaries: Option<&'a dyn crate::frame::BoundarySource>,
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
        registrations: 0,
        stopped_on_bound: false,
        searched: 0,
        found_after: None,
        repeats_of_misses: 0,
        ambiguous: 0,
        seed_crops: 0,
        outcome: Err(NoPick { reason, hurdle: None, text }),
        reused: 0,
        recall: None,
    };
    let (det, segs) = match segment_frame(df, prior, Some(model.diameter_m), params, frame.boundaries) {
        Ok(r) => r,
        Err(e) => return no(NoPickReason::BinNotFound, e.to_string(), None, 0),
    };
    on_stage(Stage::Segmented);
    if segs.is_empty() {
        let text = format!("no part-sized regions among {} bin pixels", det.roi_pixels);
        return no(NoPickReason::NoParts, text, Some(det), 0);
    }
    let scene_points = obstacle_points(df, &det);
    let walls = det.grasp_box(params.bin.detected_wall_margin_m);
    let scene = PickScene { points_in_camera: &scene_points, bin: &walls, base_from_camera, depth: Some(df) };
    let (mut reused, mut recall, mut searched, mut found_after, mut repeats_of_misses, mut ambiguous) =
        (0, None, 0, None, 0, 0);
    let mut seed_crops = 0;
    let (cands, found, registrations, stopped_on_bound, choice) = if params.pick_first.enabled {
        let recalled = match frame.last {
            Some(last) if params.reuse.enabled => {
                let pixels: Vec<&[u32]> = segs.iter().map(|s| s.pixels.as_slice()).collect();
                Some(recheck(df, last, &pixels, model, params))
            }
            _ => None,
        };
        let r = pick_first(df, &segs, &det.bin, &scene, part, params, pick, recalled.as_ref(), should_stop);
        on_stage(Stage::Registered);
        reused = r.reused;
        searched = r.searched;
        found_after = r.found_after;
        repeats_of_misses = r.repeats_of_misses;
        ambiguous = r.ambiguous;
        seed_crops = r.seed_crops;
        if params.reuse.enabled {
            let sent = r.choice.as_ref().ok().map(|c| r.candidates[c.candidate].camera_from_model);
            // Only poses that could be picked are worth re-verifying.
            let poses: Vec<(Rigid3, f64, &[u32])> = r
                .candidates
                .iter()
                .zip(&r.pixels)
                .filter(|(c, _)| c.score >= pick.min_score)
                .map(|(c, p)| (c.camera_from_model, c.score, p.as_slice()))
                .collect();
            let missed = recalled.as_ref().map_or(&[][..], |r| r.missed.as_slice());
            recall = Some(Recall::remember(df, &poses, sent, missed, model, params));
        }
        let found = r.candidates.len();
        let chosen = r.choice.as_ref().ok().map(|c| r.candidates[c.candidate]);
        let mut cands = r.candidates;
        cands.retain(|c| c.score >= pick.min_score);
        // The pick's index into the candidates above the threshold (the
        // chosen one is among them: only those were grasp-checked).
        let choice = r.choice.map(|mut c| {
            c.candidate = cands.iter().position(|k| Some(*k) == chosen).unwrap_or(0);
            c
        });
        (cands, found, r.registrations, r.stopped_on_bound, choice)
    } else {
        let reg = register_segments(df, &segs, model, params, should_stop);
        on_stage(Stage::Registered);
        let found = reg.candidates.len();
        let mut cands = reg.candidates;
        cands.retain(|c| c.score >= pick.min_score);
        let candidates: Vec<PoseCandidate> = cands
            .iter()
            .map(|c| PoseCandidate { model_id: 0, camera_from_model: c.camera_from_model, score: c.score })
            .collect();
        let choice = choose_grasp(&candidates, &part.pick, &part.gripper, &scene, &pick.params);
        (cands, found, reg.registrations, false, choice)
    };
    on_stage(Stage::GraspChosen);
    tracing::debug!(
        segments = segs.len(),
        candidates = cands.len(),
        registrations,
        scene_points = scene_points.len(),
        "frame"
    );
    let outcome = match choice {
        Ok(c) => Ok(c),
        Err(np) if np.reason == GraspHurdle::NoCandidates => Err(NoPick {
            reason: NoPickReason::NoPose,
            hurdle: None,
            text: if ambiguous > 0 {
                format!(
                    "no pose to send among {} regions ({registrations} registrations, {found} poses kept): the \
                     {ambiguous} that verify with a grasp could be turned onto a twin that fits nearly as well",
                    segs.len()
                )
            } else if repeats_of_misses > 0 {
                format!(
                    "no pose to send among {} regions ({registrations} registrations, {found} poses kept): the \
                     {repeats_of_misses} that verify place parts the robot missed last time and that still lie there",
                    segs.len()
                )
            } else {
                format!(
                    "no pose verified among {} regions ({registrations} registrations, {found} poses kept, none scoring ≥ {})",
                    segs.len(),
                    pick.min_score
                )
            },
        }),
        Err(np) => Err(NoPick { reason: NoPickReason::NoGrasp, hurdle: Some(np.reason), text: np.to_string() }),
    };
    FramePick {
        detection: Some(det),
        segments: segs.len(),
        candidates: cands,
        found,
        registrations,
        stopped_on_bound,
        searched,
        found_after,
        repeats_of_misses,
        ambiguous,
        seed_crops,
        outcome,
        reused,
        recall,
    }
}
