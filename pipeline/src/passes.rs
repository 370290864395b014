//! The registration passes over a frame's segments.
//!
//! Zero-shot segmentation errs both ways: a part with a concave crease
//! splits into fragments, and two parts meeting smoothly stay one segment.
//! A registered pose says which pixels are the part, so the first pass's
//! poses repair both: a segment mostly explained by a better-scored pose of
//! a neighbour is that neighbour's fragment — the two are registered again
//! as one — and the pixels a good pose leaves unexplained, when they form a
//! part-sized piece, are registered as a segment of their own. A segment
//! whose own pose fails verification is split where its boundaries are
//! mostly concave ([`split_by_boundaries`]) and its largest pieces are
//! registered. A third pass does without the segments: balls at the top of
//! what no believable pose explains ([`seed_crops`]) are registered too.

use std::cell::OnceCell;

use nalgebra::{Point3, Vector3};
use zerobp_core::frame::depth::DepthFrame;
use zerobp_core::frame::segment::{Segment, SegmentParams, split_by_boundaries};
use zerobp_core::frame::verify::{suppress_duplicates, verify_pose, verify_pose_facing_each};
use zerobp_core::geometry::spatial::{KdTree3, RadiusGrid};
use zerobp_core::geometry::symmetry::rotation_about;
use zerobp_core::geometry::transform::Rigid3;
use zerobp_core::metrics;
use zerobp_core::registration::icp::{IcpParams, PlaneTarget, icp_point_to_plane};
use zerobp_core::registration::pac::{IcpStarts, RefineModel, Registrar, RegistrationError, refine_hypotheses};

use crate::frame::min_segment_pixels;
use crate::params::PipelineParams;
use crate::part::PartModel;

/// A verified pose of one instance.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Candidate {
    pub camera_from_model: Rigid3,
    /// Verification score × √(inlier fraction), 0..1.
    pub score: f64,
}

/// What the passes found in one frame for one part.
#[derive(Debug, Clone, PartialEq)]
pub struct Registered {
    /// The kept candidates, best first (duplicates suppressed).
    pub candidates: Vec<Candidate>,
    /// Registrations that returned a pose, both passes.
    pub registrations: usize,
    /// First-pass segments registered (the largest `max_instances`).
    pub first_pass: usize,
    pub merges: usize,
    pub remainders: usize,
    pub splits: usize,
}

/// `pose` or one of its near-symmetric twins (each settled by ICP on
/// `points`), whichever agrees best with the frame at the dense samples'
/// resolution. When a twin wins, its own twins are judged in turn (up to
/// `twins.resolve_rounds` rounds): the winner is a settled pose, and a
/// turn of it may settle where no turn of the first pose did. The rounds
/// stop at a pose none of whose twins agrees better, or when they run
/// out; each round's winner agrees strictly better than the last.
pub fn resolve_near_symmetry(
    df: &DepthFrame,
    points: &[Point3<f64>],
    model: &PartModel,
    pose: Rigid3,
    params: &PipelineParams,
) -> Rigid3 {
    resolve_twins(df, points, model, pose, params, None)
}

/// [`resolve_near_symmetry`] judging only the `limit` twins (all: `None`)
/// that verify best against the frame unsettled, at a loose tolerance.
fn resolve_twins(
    df: &DepthFrame,
    points: &[Point3<f64>],
    model: &PartModel,
    pose: Rigid3,
    params: &PipelineParams,
    limit: Option<usize>,
) -> Rigid3 {
    let mut pose = pose;
    for _ in 0..params.twins.resolve_rounds.max(1) {
        let Some(judged) = judge_twins_among(df, points, model, &pose, params, limit) else { return pose };
        // The evidence's placement of each judged pose, made when first
        // compared.
        let sides: Vec<OnceCell<EvidenceSide>> = judged.iter().map(|_| OnceCell::new()).collect();
        let side = |m: usize| sides[m].get_or_init(|| EvidenceSide::of(points, model, &judged[m]));
        // The first of the best: a twin replaces the pose only by agreeing
        // strictly better.
        let mut best = 0;
        for (k, t) in judged.iter().enumerate().skip(1) {
            if t.agreement > judged[best].agreement {
                best = k;
            }
        }
        // Among those that agree nearly as well and place the part
        // distinctly apart (twins closer are the same answer), the pixels
        // that tell two apart decide.
        let margin = params.twins.resolve_evidence_margin;
        if margin > 0.0 {
            let floor = (1.0 - margin) * judged[best].agreement;
            let distinct = params.twins.pick_distinct_frac * model.diameter_m;
            for k in 0..judged.len() {
                if k == best
                    || judged[k].agreement < floor
                    || pose_distance(model, &judged[best].pose, &judged[k].pose) < distinct
                {
                    continue;
                }
                let ev = side(best).against(side(k), points, model, params);
                if ev.swapped().favours_pose(params.twins.evidence_min, params.twins.resolve_evidence_ratio) {
                    best = k;
                }
            }
        }
        if best == 0 {
            break;
        }
        pose = judged[best].pose;
    }
    pose
}

/// Whether the view cannot tell `pose` from one of its distinct twins, so
/// that sending it would be a coin toss between two rotations: a twin that
/// places the part at least `twins.pick_distinct_frac` of the diameter away
/// (an exactly symmetric part's flip that maps it onto itself is the same
/// answer) agrees with the frame, judged on `points`, within
/// `twins.pick_margin` of the pose's agreement (1 − margin of it or more),
/// and the pixels where the two place the surface differently do not speak
/// for the pose ([`twin_evidence`], `twins.evidence_min` and
/// `pick_evidence_ratio`). Never with `pick_margin` 0.
pub fn twin_ambiguous(
    df: &DepthFrame,
    points: &[Point3<f64>],
    model: &PartModel,
    pose: &Rigid3,
    params: &PipelineParams,
) -> bool {
    let tw = &params.twins;
    if tw.pick_margin <= 0.0 {
        return false;
    }
    let Some(judged) = judge_twins(df, points, model, pose, params) else { return false };
    let own = judged[0].agreement;
    let distinct = tw.pick_distinct_frac * model.diameter_m;
    let mut placed: Option<EvidenceSide> = None;
    judged[1..]
        .iter()
        .filter(|t| if own > 0.0 { t.agreement / own >= 1.0 - tw.pick_margin } else { t.agreement > 0.0 })
        .filter(|t| pose_distance(model, pose, &t.pose) >= distinct)
        .any(|t| {
            let side = placed.get_or_insert_with(|| EvidenceSide::of(points, model, &judged[0]));
            let ev = side.against(&EvidenceSide::of(points, model, t), points, model, params);
            let told_apart = ev.favours_pose(tw.evidence_min, tw.pick_evidence_ratio);
            tracing::debug!(
                agreement = t.agreement / own.max(f64::MIN_POSITIVE),
                for_pose = ev.for_pose,
                for_twin = ev.for_twin,
                told_apart,
                "a twin agrees nearly as well"
            );
            !told_apart
        })
}

/// What tells a pose from its twin on one frame, in pixels, counted only
/// where the two place the part's surface differently: the judge's whole-
/// surface agreement ([`judge_twins`]) averages a keyway or a chamfer away
/// when it is a few per cent of the view, but those are the pixels that
/// decide.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct TwinEvidence {
    /// Measured points on the pose's surface and off the twin's, and
    /// pixels where the camera sees through surface only the twin places.
    pub for_pose: usize,
    /// The same the other way round.
    pub for_twin: usize,
}

impl TwinEvidence {
    /// The evidence for the twin against the pose.
    pub fn swapped(&self) -> TwinEvidence {
        TwinEvidence { for_pose: self.for_twin, for_twin: self.for_pose }
    }

    /// The pose wins on the pixels that tell the two apart: at least
    /// `min` of them speak for it, and `ratio` times as many as for the
    /// twin. Never with `min` 0.
    pub fn favours_pose(&self, min: usize, ratio: f64) -> bool {
        min > 0 && self.for_pose >= min && self.for_pose as f64 >= ratio * self.for_twin as f64
    }
}

/// [`TwinEvidence`] for `pose` against `twin` on `points` (the measured
/// points registered, camera frame) and the frame's depth. A measured point
/// counts for the one whose dense surface lies within the judge's tolerance
/// of it when the other's lies farther than `twins.evidence_apart` times
/// that; a pixel counts against the one that places camera-facing surface
/// there, farther than the other's from it, with the depth measured behind
/// it (the camera sees through).
pub fn twin_evidence(
    df: &DepthFrame,
    points: &[Point3<f64>],
    model: &PartModel,
    pose: &Rigid3,
    twin: &Rigid3,
    params: &PipelineParams,
) -> TwinEvidence {
    let fine = params.twins.judge_tol_m(model.diameter_m);
    let place = |p: &Rigid3| EvidenceSide::of(points, model, &Judged::new(df, &[], model, p, fine, params));
    place(pose).against(&place(twin), points, model, params)
}

/// What one pose places on one frame, the part of [`TwinEvidence`] that
/// does not depend on the twin it is compared with: which measured points
/// lie on its dense surface, and which of its camera-facing dense samples
/// have the depth measured behind them. A pose judged against several twins
/// is placed once.
struct EvidenceSide {
    pose: Rigid3,
    inverse: Rigid3,
    /// Per measured point: a dense sample within the judge's tolerance.
    on: Vec<bool>,
    /// (dense sample, pixel) of the camera-facing samples (within
    /// acos(`twins.judge_min_facing_cos`) of the viewing ray) with the
    /// depth measured more than the tolerance behind them.
    behind: Vec<(usize, usize)>,
    /// The tolerance it was judged at (both sides of a comparison share it).
    tol_m: f64,
}

impl EvidenceSide {
    /// Places a judged pose at the tolerance it was judged at: its
    /// seen-through samples are the judge's violations.
    fn of(points: &[Point3<f64>], model: &PartModel, judged: &Judged) -> Self {
        let inverse = judged.pose.inverse();
        let on = points.iter().map(|q| dense_has_within(model, &(inverse * q), judged.tol_m)).collect();
        EvidenceSide { pose: judged.pose, inverse, on, behind: judged.seen_through.clone(), tol_m: judged.tol_m }
    }

    /// The evidence for this pose against `twin` (placed on the same
    /// `points`).
    fn against(
        &self,
        twin: &EvidenceSide,
        points: &[Point3<f64>],
        model: &PartModel,
        params: &PipelineParams,
    ) -> TwinEvidence {
        debug_assert_eq!(self.tol_m, twin.tol_m);
        let tol = self.tol_m;
        let apart = params.twins.evidence_apart * tol;
        // Off within `apart`: at the tolerance itself, the test already made.
        let off = |side: &EvidenceSide, k: usize, q: &Point3<f64>| {
            !side.on[k] && (apart == tol || !dense_has_within(model, &(side.inverse * q), apart))
        };
        let mut ev = TwinEvidence::default();
        for (k, q) in points.iter().enumerate() {
            if self.on[k] && off(twin, k, q) {
                ev.for_pose += 1;
            } else if twin.on[k] && !self.on[k] && off(self, k, q) {
                ev.for_twin += 1;
            }
        }
        ev.for_twin += self.seen_through_unless(twin, model, apart);
        ev.for_pose += twin.seen_through_unless(self, model, apart);
        ev
    }

    /// The pixels where this pose places camera-facing surface with the
    /// depth measured behind it, and `other` has no surface within `apart`.
    fn seen_through_unless(&self, other: &EvidenceSide, model: &PartModel, apart: f64) -> usize {
        let other_from_self = other.inverse * self.pose;
        let mut pixels: Vec<usize> = self
            .behind
            .iter()
            .filter(|&&(j, _)| !dense_has_within(model, &(other_from_self * model.dense_points[j]), apart))
            .map(|&(_, i)| i)
            .collect();
        pixels.sort_unstable();
        pixels.dedup();
        pixels.len()
    }
}

/// Whether a dense sample lies within `radius` of `q` (model frame): a
/// grid built for one of the judge's tolerances answers that radius, the
/// tree any other (the same answers).
fn dense_has_within(model: &PartModel, q: &Point3<f64>, radius: f64) -> bool {
    match dense_grid_of(model, radius) {
        Some(grid) => grid.has_within(q),
        None => model.dense_tree.has_within(q, radius),
    }
}

/// The dense samples' grid built for `radius` (the judge's fine or coarse
/// tolerance), if any.
fn dense_grid_of(model: &PartModel, radius: f64) -> Option<&RadiusGrid> {
    [&model.dense_grid, &model.dense_coarse_grid].into_iter().find(|g| g.radius() == radius)
}

/// How far apart `a` and `b` place the part, as the pick's judge measures
/// it: the mean distance of its surface samples under the two (ADD), or,
/// for a part with any exact symmetry, of each sample under `b` to the
/// nearest under `a` (ADD-S).
pub fn pose_distance(model: &PartModel, a: &Rigid3, b: &Rigid3) -> f64 {
    let stride = (model.points.len() / 400).max(1);
    let samples: Vec<Point3<f64>> = model.points.iter().step_by(stride).copied().collect();
    if model.symmetries.is_asymmetric() {
        metrics::add(&samples, a, b)
    } else {
        metrics::adds_with_tree(&model.tree, &samples, a, b, f64::INFINITY).unwrap_or(f64::INFINITY)
    }
}

/// How the twin judge sees two poses of one part on `points`: the
/// agreement of each, at the tolerance the judge takes for `pose`
/// ([`judge_twins`]: the fine one, the coarse one where `pose` agrees with
/// nothing there), and the pixels that tell the two apart. A diagnostic:
/// `zerobp flips` asks it of a flipped estimate and the truth.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PairJudged {
    pub pose_agreement: f64,
    pub other_agreement: f64,
    pub evidence: TwinEvidence,
}

/// `pose` and `other` judged on `points` at the tolerance the twin judge
/// takes for `pose`.
fn judged_pair(
    df: &DepthFrame,
    points: &[Point3<f64>],
    model: &PartModel,
    pose: &Rigid3,
    other: &Rigid3,
    params: &PipelineParams,
) -> (Judged, Judged) {
    let probe = judge_probe(points, params);
    let a = judged_first(df, &probe, model, pose, params);
    let b = Judged::new(df, &probe, model, other, a.tol_m, params);
    (a, b)
}

/// The measured points the twin judge probes: every k-th of `points`, at
/// most about `twins.judge_probe_points`. Both ways: the model surface the
/// camera resolves (within 70° of the viewing ray) must lie on the
/// measured depth or behind an occluder, and these points must lie on the
/// model. The first alone cannot see a boss the twin hides on its far
/// side: the real boss then only looks like an occluder.
fn judge_probe(points: &[Point3<f64>], params: &PipelineParams) -> Vec<Point3<f64>> {
    let stride = (points.len() / params.twins.judge_probe_points.max(1)).max(1);
    points.iter().step_by(stride).copied().collect()
}

/// The first pose of a comparison judged at the judge's tolerance, unless
/// it agrees with nothing there (it settled a little off, and its twins
/// then agree with nothing either): then at the coarser one, so that the
/// judge still sees which of them the frame holds. The others are judged
/// at its `tol_m`.
fn judged_first(
    df: &DepthFrame,
    probe: &[Point3<f64>],
    model: &PartModel,
    pose: &Rigid3,
    params: &PipelineParams,
) -> Judged {
    let tw = &params.twins;
    let fine = tw.judge_tol_m(model.diameter_m);
    let own = Judged::new(df, probe, model, pose, fine, params);
    if own.agreement < tw.coarse_below {
        Judged::new(df, probe, model, pose, tw.coarse_tol_m(model.diameter_m), params)
    } else {
        own
    }
}

/// [`PairJudged`] for `pose` against `other` on `points` (camera frame).
pub fn judge_pair(
    df: &DepthFrame,
    points: &[Point3<f64>],
    model: &PartModel,
    pose: &Rigid3,
    other: &Rigid3,
    params: &PipelineParams,
) -> PairJudged {
    let (a, b) = judged_pair(df, points, model, pose, other, params);
    let evidence =
        EvidenceSide::of(points, model, &a).against(&EvidenceSide::of(points, model, &b), points, model, params);
    PairJudged { pose_agreement: a.agreement, other_agreement: b.agreement, evidence }
}

/// A pose as the twin judge saw it.
#[derive(Debug, Clone, PartialEq)]
struct Judged {
    pose: Rigid3,
    /// The camera-facing dense surface on the depth, times the share of the
    /// probe points on the dense surface.
    agreement: f64,
    /// (dense sample, pixel) of the camera-facing dense samples with the
    /// depth measured more than the judge's tolerance behind them (the
    /// verification's violations).
    seen_through: Vec<(usize, usize)>,
    /// The tolerance of both (see [`judge_twins`]).
    tol_m: f64,
}

impl Judged {
    /// Judges `pose` with `probe` (measured points, camera frame; empty:
    /// agreement 0) at `tol_m`, the fine or the coarse tolerance.
    fn new(
        df: &DepthFrame,
        probe: &[Point3<f64>],
        model: &PartModel,
        pose: &Rigid3,
        tol_m: f64,
        params: &PipelineParams,
    ) -> Self {
        let tw = &params.twins;
        let on_dense = match dense_grid_of(model, tol_m) {
            Some(grid) => grid.count_within(probe, &pose.inverse()),
            None => model.dense_tree.count_within(probe, &pose.inverse(), tol_m),
        };
        let on_model = on_dense as f64 / probe.len().max(1) as f64;
        let mut seen_through = Vec::new();
        let v = verify_pose_facing_each(
            df,
            &model.dense_points,
            &model.dense_normals,
            pose,
            tol_m,
            tw.judge_min_facing_cos,
            |j, i| seen_through.push((j, i)),
        );
        Judged { pose: *pose, agreement: v.score * on_model, seen_through, tol_m }
    }
}

/// `pose` and its near-symmetric twins, each settled by ICP on `points`,
/// with their agreement with the frame at the dense samples' resolution;
/// `pose` first, then the twins that did not settle back onto it. `None`
/// without twins (or without points to judge on).
fn judge_twins(
    df: &DepthFrame,
    points: &[Point3<f64>],
    model: &PartModel,
    pose: &Rigid3,
    params: &PipelineParams,
) -> Option<Vec<Judged>> {
    judge_twins_among(df, points, model, pose, params, None)
}

/// [`judge_twins`] settling and judging only the `limit` twins (all:
/// `None`) that verify best unsettled ([`ranked_unsettled`], as
/// [`rescue`] ranks its turns): the rest fit the frame worse before ICP
/// than these do.
fn judge_twins_among(
    df: &DepthFrame,
    points: &[Point3<f64>],
    model: &PartModel,
    pose: &Rigid3,
    params: &PipelineParams,
    limit: Option<usize>,
) -> Option<Vec<Judged>> {
    if model.near_symmetries.is_empty() {
        return None;
    }
    let tw = &params.twins;
    let probe = judge_probe(points, params);
    let first = judged_first(df, &probe, model, pose, params);
    let tol = first.tol_m;
    let score = |p: &Rigid3| Judged::new(df, &probe, model, p, tol, params);
    let target = PlaneTarget::with_tree(&model.points, &model.normals, &model.tree).ok()?;
    // A 4.5 %-of-d voxel grid settles a twin as well as 3 % did (0.479
    // against 0.484 AR on the dev suite) at 45 % of the ICP time.
    let vs = zerobp_core::geometry::cloud::voxel_subsample(points, tw.icp_voxel_frac * model.diameter_m).ok()?;
    let icp = IcpParams {
        max_correspondence_m: tw.icp_correspondence_frac * model.diameter_m,
        ..IcpParams::for_diameter(model.diameter_m)
    };
    let mut judged = vec![first];
    let twins: Vec<Rigid3> = match limit {
        Some(k) if k < model.near_symmetries.len() => {
            let all = model.near_symmetries.iter().map(|s| pose * s).collect();
            ranked_unsettled(df, model, all, params.verify.tol_m(model.diameter_m)).into_iter().take(k).collect()
        }
        _ => model.near_symmetries.iter().map(|s| pose * s).collect(),
    };
    for twin in twins {
        let twin = icp_point_to_plane(&vs.points, &target, &twin.inverse(), &icp)
            .map(|r| r.target_from_source.inverse())
            .unwrap_or(twin);
        // A twin that settled back onto the pose is the same answer, less
        // exactly: it does not replace it.
        if same_instance(&twin, pose, model, params) {
            continue;
        }
        judged.push(score(&twin));
    }
    Some(judged)
}

/// Registers `pixels` of `df` to `model` and verifies the pose against the
/// frame: (camera_from_model, score), or `None` when registration fails.
pub fn register_pixels(
    df: &DepthFrame,
    pixels: &[u32],
    model: &PartModel,
    params: &PipelineParams,
) -> Option<(Rigid3, f64)> {
    let r = register_unsearched(df, pixels, model, params)?;
    if !r.needs_search {
        return Some(r.found);
    }
    Some(rescue(df, &pixel_points(df, pixels), model, r.found, params))
}

/// A registration before any search around it.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Unsearched {
    /// (camera_from_model, score), twins resolved.
    pub found: (Rigid3, f64),
    /// It verified below `verify.rescue_below`: [`rescue`] may find better.
    pub needs_search: bool,
}

/// [`register_pixels`] without the search around a failed pose: the
/// pick-first cycle searches only when nothing else picks.
pub fn register_unsearched(
    df: &DepthFrame,
    pixels: &[u32],
    model: &PartModel,
    params: &PipelineParams,
) -> Option<Unsearched> {
    let pts = pixel_points(df, pixels);
    let first = registered(df, &pts, model.registrar.as_ref(), model, params);
    let found = match (model.second_opinion(), first) {
        (Some(other), Err(e)) => {
            tracing::debug!(error = %e, "learned registration failed, using FPFH");
            registered(df, &pts, other, model, params).ok()
        }
        (Some(other), Ok(a)) if a.2 < params.verify.second_opinion_below => {
            let second = registered(df, &pts, other, model, params).ok();
            tracing::debug!(first = a.1, second = ?second.map(|s| s.1), "second opinion");
            Some(second.filter(|b| b.1 > a.1).unwrap_or(a))
        }
        (_, first) => first.ok(),
    };
    let (pose, score, plain) = found?;
    Some(Unsearched { found: (pose, score), needs_search: plain < params.verify.rescue_below })
}

/// One registration of `pts` by `registrar`, twins resolved, verified:
/// (camera_from_model, score, plain verification score).
fn registered(
    df: &DepthFrame,
    pts: &[Point3<f64>],
    registrar: &dyn Registrar,
    model: &PartModel,
    params: &PipelineParams,
) -> Result<(Rigid3, f64, f64), RegistrationError> {
    let r = registrar.register(pts)?;
    let pose = resolve_near_symmetry(df, pts, model, r.camera_from_model, params);
    let pose = settle_on_footprint(df, model, pose, params);
    let tol = params.verify.tol_m(model.diameter_m);
    let v = verify_pose(df, &model.points, &model.normals, &pose, tol);
    Ok((pose, v.score * r.inlier_fraction.sqrt(), v.score))
}

/// `pose` judged again against its twins on its own footprint
/// ([`footprint_points`] at `twins.footprint_band_frac`; only the
/// `twins.footprint_twins` twins that verify best unsettled), then the
/// winner settled by ICP on its footprint — kept settled only where the
/// twin judge finds it agreeing with the footprint at least as well (ICP
/// on a footprint seen nearly edge-on can slide a pose off what it
/// placed). `pose` itself when that is off or its footprint holds too few
/// points.
pub fn settle_on_footprint(df: &DepthFrame, model: &PartModel, pose: Rigid3, params: &PipelineParams) -> Rigid3 {
    let band = params.twins.footprint_band_frac * model.diameter_m;
    if band <= 0.0 {
        return pose;
    }
    let pts = footprint_points(df, model, &pose, band);
    if pts.len() < FOOTPRINT_MIN_POINTS {
        return pose;
    }
    let limit = (params.twins.footprint_twins > 0).then_some(params.twins.footprint_twins);
    let resolved = resolve_twins(df, &pts, model, pose, params, limit);
    let pts = if resolved == pose { pts } else { footprint_points(df, model, &resolved, band) };
    if pts.len() < FOOTPRINT_MIN_POINTS {
        return resolved;
    }
    let Ok(target) = PlaneTarget::with_tree(&model.points, &model.normals, &model.tree) else { return resolved };
    let Ok(vs) = zerobp_core::geometry::cloud::voxel_subsample(&pts, FOOTPRINT_VOXEL_FRAC * model.diameter_m) else {
        return resolved;
    };
    // The twins' correspondence distance.
    let icp = IcpParams {
        max_correspondence_m: params.twins.icp_correspondence_frac * model.diameter_m,
        ..IcpParams::for_diameter(model.diameter_m)
    };
    let moved = icp_point_to_plane(&vs.points, &target, &resolved.inverse(), &icp)
        .map_or(resolved, |r| r.target_from_source.inverse());
    let (before, after) = judged_pair(df, &pts, model, &resolved, &moved, params);
    if after.agreement >= before.agreement { moved } else { resolved }
}

/// Fewer footprint points than this: nothing to settle on.
const FOOTPRINT_MIN_POINTS: usize = 50;
/// The footprint's voxel grid for ICP, a fraction of the diameter.
const FOOTPRINT_VOXEL_FRAC: f64 = 0.03;

/// The measured points (camera frame) in `pose`'s footprint
/// ([`footprint_pixels`]).
pub fn footprint_points(df: &DepthFrame, model: &PartModel, pose: &Rigid3, band_m: f64) -> Vec<Point3<f64>> {
    pixel_points(df, &footprint_pixels(df, model, pose, band_m))
}

/// The pixels of `pose`'s footprint, sorted: those its dense surface
/// samples project to (each widened by one pixel each way, so that the
/// samples' spacing leaves no holes) whose measured depth lies within
/// `band_m` of the nearest posed surface there. What the pose claims of
/// the frame, whatever the segmentation said: a neighbour's points lie
/// outside it, the part's own points beyond a segment's cut inside.
pub fn footprint_pixels(df: &DepthFrame, model: &PartModel, pose: &Rigid3, band_m: f64) -> Vec<u32> {
    let (w, h) = (i64::from(df.width()), i64::from(df.height()));
    let projected: Vec<(i64, i64, f64)> = model
        .dense_points
        .iter()
        .filter_map(|p| {
            let q = pose * p;
            let uv = df.intrinsics.project(&q)?;
            Some((uv.x.round() as i64, uv.y.round() as i64, q.z))
        })
        .collect();
    let (Some(u0), Some(u1), Some(v0), Some(v1)) = (
        projected.iter().map(|p| p.0 - 1).min().map(|u| u.max(0)),
        projected.iter().map(|p| p.0 + 1).max().map(|u| u.min(w - 1)),
        projected.iter().map(|p| p.1 - 1).min().map(|v| v.max(0)),
        projected.iter().map(|p| p.1 + 1).max().map(|v| v.min(h - 1)),
    ) else {
        return Vec::new();
    };
    if u0 > u1 || v0 > v1 {
        return Vec::new();
    }
    let bw = (u1 - u0 + 1) as usize;
    let mut nearest = vec![f64::INFINITY; bw * (v1 - v0 + 1) as usize];
    for &(u, v, z) in &projected {
        for y in (v - 1).max(v0)..=(v + 1).min(v1) {
            for x in (u - 1).max(u0)..=(u + 1).min(u1) {
                let k = (y - v0) as usize * bw + (x - u0) as usize;
                nearest[k] = nearest[k].min(z);
            }
        }
    }
    let mut out = Vec::new();
    for (k, &z) in nearest.iter().enumerate() {
        if !z.is_finite() {
            continue;
        }
        let i = ((v0 + (k / bw) as i64) * w + u0 + (k % bw) as i64) as usize;
        if df.point_at(i).is_some_and(|m| (m.z - z).abs() < band_m) {
            out.push(i as u32);
        }
    }
    out
}

/// `poses`, not yet settled by ICP, best first by their verification
/// against the frame at 2.5 × `tol_m` (a turn that is right fits only
/// loosely before it settles); ties keep their order.
fn ranked_unsettled(df: &DepthFrame, model: &PartModel, poses: Vec<Rigid3>, tol_m: f64) -> Vec<Rigid3> {
    let loose = 2.5 * tol_m;
    let mut ranked: Vec<(f64, Rigid3)> =
        poses.into_iter().map(|p| (verify_pose(df, &model.points, &model.normals, &p, loose).score, p)).collect();
    ranked.sort_by(|a, b| b.0.total_cmp(&a.0));
    ranked.into_iter().map(|(_, p)| p).collect()
}

/// The measured points of `pixels` (camera frame).
pub fn pixel_points(df: &DepthFrame, pixels: &[u32]) -> Vec<Point3<f64>> {
    pixels.iter().filter_map(|&i| df.point_at(i as usize)).collect()
}

/// The search around a pose that failed verification (`found`: the pose
/// and its score). A pose in the right place but turned wrong — a plate
/// rotated in its own plane, a part flipped over onto its other face —
/// explains the segment's points nearly as well as the right one, so the
/// registrar's ranking cannot tell them apart; the frame can. The pose is
/// turned about its centroid: in the image plane by ±30°, ±60° and 180°, and
/// by quarter and half turns about the part's principal axes. The turns are
/// ranked by a loose verification (the turned pose is not settled yet),
/// the best `verify.rescue_starts` settled by ICP on the segment's points
/// and verified; the best of those, its score times
/// `verify.rescue_discount`, replaces `found` when it scores higher.
pub fn rescue(
    df: &DepthFrame,
    points: &[Point3<f64>],
    model: &PartModel,
    found: (Rigid3, f64),
    params: &PipelineParams,
) -> (Rigid3, f64) {
    let d = model.diameter_m;
    let tol = params.verify.tol_m(d);
    let voxel = params.pac.voxel_frac * d;
    let inlier_m = 1.5 * voxel;
    let pose = found.0;
    let c_cam = pose * model.centroid;
    // Turns about the centroid (camera frame), as camera_from_model poses.
    let about_camera = |axis: Vector3<f64>, angle: f64| rotation_about(&axis, &c_cam, angle) * pose;
    let mut starts: Vec<Rigid3> =
        [1, -1, 2, -2, 6].iter().map(|&k| about_camera(c_cam.coords, k as f64 * std::f64::consts::PI / 6.0)).collect();
    for a in 0..3 {
        let axis = pose.rotation * model.principal_axes.column(a).into_owned();
        for angle in [std::f64::consts::FRAC_PI_2, std::f64::consts::PI, -std::f64::consts::FRAC_PI_2] {
            starts.push(about_camera(axis, angle));
        }
    }
    let k = params.verify.rescue_starts;
    let scored: Vec<(Rigid3, usize)> =
        ranked_unsettled(df, model, starts, tol).into_iter().take(k).map(|p| (p, 0)).collect();
    // The twins' coarser grid: these starts are settled, not ranked finely.
    let Ok(vs) = zerobp_core::geometry::cloud::voxel_subsample(points, params.twins.icp_voxel_frac * d) else {
        return found;
    };
    let refine = RefineModel { points: &model.points, normals: &model.normals, tree: &model.tree };
    let fine = params.verify.rescue_fine.min(k);
    let refined = refine_hypotheses(&vs.points, &refine, &scored, voxel, inlier_m, d, IcpStarts { coarse: k, fine });
    let stride = (points.len() / 400).max(1);
    let probe: Vec<Point3<f64>> = points.iter().step_by(stride).copied().collect();
    let mut best = found;
    for r in refined {
        let p = r.camera_from_centred;
        let share = model.tree.count_within(&probe, &p.inverse(), inlier_m) as f64 / probe.len().max(1) as f64;
        let score = verify_pose(df, &model.points, &model.normals, &p, tol).score * share.sqrt();
        // A pose found among many turns is more likely a wrong one that
        // happens to fit: it ranks, and is picked, only with a margin.
        let score = score * params.verify.rescue_discount;
        if score > best.1 {
            best = (p, score);
        }
    }
    best
}

/// `f` over `items` on up to `threads` scoped threads, in order; an item is
/// skipped (`None`) once `should_stop` says so. The result does not depend
/// on the thread count.
pub fn par_map<T: Sync, R: Send>(
    items: &[T],
    threads: usize,
    should_stop: &(dyn Fn() -> bool + Sync),
    f: &(dyn Fn(&T) -> Option<R> + Sync),
) -> Vec<Option<R>> {
    let threads = threads.clamp(1, items.len().max(1));
    if threads == 1 {
        return items.iter().map(|t| if should_stop() { None } else { f(t) }).collect();
    }
    let next = std::sync::atomic::AtomicUsize::new(0);
    let slots: Vec<std::sync::Mutex<Option<R>>> = items.iter().map(|_| std::sync::Mutex::new(None)).collect();
    std::thread::scope(|scope| {
        for _ in 0..threads {
            scope.spawn(|| {
                loop {
                    let k = next.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
                    if k >= items.len() || should_stop() {
                        break;
                    }
                    let r = f(&items[k]);
                    *slots[k].lock().unwrap_or_else(std::sync::PoisonError::into_inner) = r;
                }
            });
        }
    });
    slots.into_iter().map(|m| m.into_inner().unwrap_or_else(std::sync::PoisonError::into_inner)).collect()
}

/// The pixels of `pixels` whose points lie on the model surface posed at
/// `camera_from_model` (within `tol_m` of a fine model point).
pub(crate) fn explained(
    df: &DepthFrame,
    pixels: &[u32],
    tree: &KdTree3,
    camera_from_model: &Rigid3,
    tol_m: f64,
) -> Vec<bool> {
    let inv = camera_from_model.inverse();
    pixels.iter().map(|&i| df.point_at(i as usize).is_some_and(|p| tree.has_within(&(inv * p), tol_m))).collect()
}

/// 4-connected components of a sorted pixel set, largest first.
pub fn components(pixels: &[u32], width: u32) -> Vec<Vec<u32>> {
    let index: std::collections::HashMap<u32, usize> = pixels.iter().enumerate().map(|(k, &p)| (p, k)).collect();
    let mut label = vec![usize::MAX; pixels.len()];
    let mut out: Vec<Vec<u32>> = Vec::new();
    let mut stack = Vec::new();
    for start in 0..pixels.len() {
        if label[start] != usize::MAX {
            continue;
        }
        let id = out.len();
        label[start] = id;
        stack.push(start);
        let mut comp = Vec::new();
        while let Some(k) = stack.pop() {
            let p = pixels[k];
            comp.push(p);
            let (u, v) = (p % width, p / width);
            let neighbours =
                [(u > 0).then(|| p - 1), (u + 1 < width).then(|| p + 1), (v > 0).then(|| p - width), Some(p + width)];
            for q in neighbours.into_iter().flatten() {
                if let Some(&j) = index.get(&q)
                    && label[j] == usize::MAX
                {
                    label[j] = id;
                    stack.push(j);
                }
            }
        }
        comp.sort_unstable();
        out.push(comp);
    }
    out.sort_by_key(|c| std::cmp::Reverse(c.len()));
    out
}

/// Sorted union of sorted pixel lists.
pub fn union_sorted(lists: &[&[u32]]) -> Vec<u32> {
    let mut all: Vec<u32> = lists.iter().flat_map(|l| l.iter().copied()).collect();
    all.sort_unstable();
    all.dedup();
    all
}

/// What a pose leaves of its own segment's `pixels`: the connected pieces
/// the pose does not explain, each of at least `remainder_share` of the
/// pixels it explains and `remainder_min_pixels`.
pub(crate) fn remainders_of(
    df: &DepthFrame,
    pixels: &[u32],
    pose: &Rigid3,
    model: &PartModel,
    params: &PipelineParams,
) -> Vec<Vec<u32>> {
    let sp = &params.second_pass;
    let e = explained(df, pixels, &model.tree, pose, sp.explain_tol_frac * model.diameter_m);
    let n_explained = e.iter().filter(|&&x| x).count();
    let rest: Vec<u32> = pixels.iter().zip(&e).filter(|&(_, &x)| !x).map(|(&p, _)| p).collect();
    components(&rest, df.width())
        .into_iter()
        .filter(|c| c.len() as f64 >= sp.remainder_share * n_explained as f64 && c.len() >= sp.remainder_min_pixels)
        .collect()
}

/// A segment no pose explains, split where its boundaries are mostly
/// concave: its `pieces_per_split` largest pieces; when it does not split
/// there, its [`top_crop`] (none when that is off or keeps nearly all).
pub(crate) fn split_pieces(
    df: &DepthFrame,
    seg: &Segment,
    model: &PartModel,
    params: &PipelineParams,
) -> Vec<Vec<u32>> {
    let seg_params = SegmentParams {
        min_pixels: min_segment_pixels(
            df,
            model.diameter_m,
            seg.mean_depth_m,
            params.segment.min_pixels,
            params.budget.min_segment_frac,
        ),
        ..params.segment
    };
    // Where the boundary network cut the segment, its pieces.
    let cut: Vec<&Vec<u32>> = seg.cuts.iter().filter(|p| p.len() >= seg_params.min_pixels).collect();
    if cut.len() >= 2 {
        return cut.into_iter().take(params.second_pass.pieces_per_split).cloned().collect();
    }
    let pieces = split_by_boundaries(df, &seg.pixels, &seg_params);
    if pieces.len() < 2 {
        return top_crop(df, &seg.pixels, model.diameter_m, params.second_pass.top_crop_frac, seg_params.min_pixels)
            .into_iter()
            .collect();
    }
    pieces.into_iter().take(params.second_pass.pieces_per_split).map(|p| p.pixels).collect()
}

/// The pixels of a segment within `frac` of the part's diameter (in 3D) of
/// its top — the mean of its nearest 5 % to the camera —, connected to
/// it: where parts lie on each other without a boundary between them, the
/// part on top holds the top, and a registration of the crop sees mostly
/// that part. `None` when `frac` is 0, the crop is smaller than
/// `min_pixels`, or it keeps nearly the whole segment (nothing to gain).
pub(crate) fn top_crop(
    df: &DepthFrame,
    pixels: &[u32],
    diameter_m: f64,
    frac: f64,
    min_pixels: usize,
) -> Option<Vec<u32>> {
    if frac <= 0.0 {
        return None;
    }
    let mut pts: Vec<(u32, Vector3<f64>)> =
        pixels.iter().filter_map(|&i| df.point_at(i as usize).map(|p| (i, p.coords))).collect();
    if pts.len() < min_pixels.max(1) {
        return None;
    }
    pts.sort_by(|a, b| a.1.norm().total_cmp(&b.1.norm()));
    let n_top = (pts.len() / 20).max(1);
    let top = pts[..n_top].iter().fold(Vector3::zeros(), |s, p| s + p.1) / n_top as f64;
    let r = frac * diameter_m;
    let near: Vec<u32> = {
        let mut v: Vec<u32> = pts.iter().filter(|p| (p.1 - top).norm() <= r).map(|p| p.0).collect();
        v.sort_unstable();
        v
    };
    let crop = components(&near, df.width()).into_iter().next()?;
    (crop.len() >= min_pixels && (crop.len() as f64) < 0.85 * pixels.len() as f64).then_some(crop)
}

/// Crops of the frame that no segment boundary gave: up to
/// `second_pass.seed_crops` balls of `second_pass.seed_crop_frac` of the
/// diameter (in 3D) around the highest of the segments' pixels that no
/// believable pose in `poses` explains, each the connected piece around its
/// seed, highest first and disjoint. Where parts lie on each other along a smooth seam, one
/// segment holds several and its split may cut across them; a ball at the
/// pile's top holds mostly the part on top whatever the segments say. The
/// crops are chosen together: two may hold one part seen two ways (on the
/// dev suite that found more than choosing each after the last one's pose
/// had explained its pixels: AR 0.672 against 0.662 at 8 crops). Seeds
/// whose piece is smaller than the smallest segment at its depth are
/// passed over (their pixels are used up all the same).
pub(crate) fn seed_crops(
    df: &DepthFrame,
    segs: &[Segment],
    poses: &[(Rigid3, f64)],
    model: &PartModel,
    params: &PipelineParams,
) -> Vec<Vec<u32>> {
    let sp = &params.second_pass;
    let (count, r) = (sp.seed_crops, sp.seed_crop_frac * model.diameter_m);
    if count == 0 || r <= 0.0 {
        return Vec::new();
    }
    let lists: Vec<&[u32]> = segs.iter().map(|s| s.pixels.as_slice()).collect();
    let mut free: Vec<(u32, Vector3<f64>)> =
        union_sorted(&lists).into_iter().filter_map(|i| df.point_at(i as usize).map(|p| (i, p.coords))).collect();
    let tol = sp.explain_tol_frac * model.diameter_m;
    for (pose, _) in poses.iter().filter(|p| p.1 >= sp.believable_score) {
        let c = (pose * model.centroid).coords;
        let inv = pose.inverse();
        free.retain(|(_, p)| {
            (p - c).norm() > model.diameter_m || !model.tree.has_within(&(inv * Point3::from(*p)), tol)
        });
    }
    let mut crops = Vec::new();
    // A few seeds per crop at most: seeds whose piece is too small use
    // their pixels up too.
    for _ in 0..4 * count {
        if crops.len() >= count || free.is_empty() {
            break;
        }
        // The seed: the nearest point to the camera after the nearest
        // thousandth (single noisy pixels).
        let mut order: Vec<usize> = (0..free.len()).collect();
        let skip = (free.len() / 1000).min(free.len() - 1);
        order.select_nth_unstable_by(skip, |&a, &b| free[a].1.norm().total_cmp(&free[b].1.norm()));
        let seed = free[order[skip]];
        let near: Vec<u32> = free.iter().filter(|p| (p.1 - seed.1).norm() <= r).map(|p| p.0).collect();
        let piece = components(&near, df.width()).into_iter().find(|c| c.binary_search(&seed.0).is_ok());
        // `free` and so `near` are in pixel order.
        free.retain(|p| near.binary_search(&p.0).is_err());
        let min_pixels = min_segment_pixels(
            df,
            model.diameter_m,
            seed.1.z,
            params.segment.min_pixels,
            params.budget.min_segment_frac,
        );
        if let Some(piece) = piece.filter(|c| c.len() >= min_pixels) {
            crops.push(piece);
        }
    }
    crops
}

/// Whether `a` and `b` place one instance of `model` (the duplicate test
/// of [`kept`]).
pub(crate) fn same_instance(a: &Rigid3, b: &Rigid3, model: &PartModel, params: &PipelineParams) -> bool {
    zerobp_core::frame::verify::same_instance(
        a,
        b,
        params.verify.duplicate_translation_frac * model.diameter_m,
        params.verify.duplicate_rotation_rad,
        !model.symmetries.continuous.is_empty(),
        &model.symmetries.discrete,
    )
}

/// Indices of `poses` that survive duplicate suppression (symmetry-aware).
pub(crate) fn kept(poses: &[(Rigid3, f64)], model: &PartModel, params: &PipelineParams) -> Vec<usize> {
    suppress_duplicates(poses, |a, b| same_instance(a, b, model, params))
}

/// Registers the frame's segments to `model` in three passes (see the module
/// documentation), verifies each pose against the depth and drops
/// duplicates.
///
/// `should_stop` is polled between registrations (a cancelled cycle stops
/// early).
pub fn register_segments(
    df: &DepthFrame,
    segs: &[Segment],
    model: &PartModel,
    params: &PipelineParams,
    should_stop: &(dyn Fn() -> bool + Sync),
) -> Registered {
    let budget = &params.budget;
    let sp = &params.second_pass;
    // Every segment may be a fragment; the largest are registered.
    let first: Vec<&[u32]> = segs.iter().map(|s| s.pixels.as_slice()).collect();
    let n_first = first.len().min(budget.max_instances);
    let threads = budget.threads;
    let reg = |pixels: &&[u32]| register_pixels(df, pixels, model, params);
    let mut poses: Vec<Option<(Rigid3, f64)>> = par_map(&first[..n_first], threads, should_stop, &reg);
    poses.resize(first.len(), None);
    // The pixels each pose was registered on.
    let mut sources: Vec<&[u32]> = first.clone();
    let mut registrations = poses.iter().filter(|p| p.is_some()).count();

    let centroids: Vec<Vector3<f64>> = first
        .iter()
        .map(|px| {
            let (sum, n) = px
                .iter()
                .filter_map(|&i| df.point_at(i as usize))
                .fold((Vector3::zeros(), 0usize), |(s, n), p| (s + p.coords, n + 1));
            sum / n.max(1) as f64
        })
        .collect();
    // Second pass: merges and remainders, from believable poses only.
    let tol = sp.explain_tol_frac * model.diameter_m;
    let mut fragment_of: Vec<Option<usize>> = vec![None; first.len()];
    let mut merged: Vec<Vec<usize>> = vec![Vec::new(); first.len()];
    let mut remainders: Vec<Vec<u32>> = Vec::new();
    let mut order: Vec<usize> =
        (0..first.len()).filter(|&i| poses[i].is_some_and(|p| p.1 >= sp.believable_score)).collect();
    order.sort_by(|&a, &b| poses[b].map_or(0.0, |p| p.1).total_cmp(&poses[a].map_or(0.0, |p| p.1)));
    for &i in &order {
        if fragment_of[i].is_some() || should_stop() {
            continue;
        }
        let (pose, score) = poses[i].unwrap_or((Rigid3::identity(), 0.0));
        for j in 0..first.len() {
            if j == i || fragment_of[j].is_some() || poses[j].is_some_and(|p| p.1 >= score) {
                continue;
            }
            // Only segments within reach of the part, probed sparsely.
            if (centroids[j] - pose.translation.vector).norm() > sp.reach_diameters * model.diameter_m {
                continue;
            }
            let probe: Vec<u32> = first[j].iter().step_by(sp.fragment_probe_stride.max(1)).copied().collect();
            let e = explained(df, &probe, &model.tree, &pose, tol);
            if e.iter().filter(|&&x| x).count() as f64 >= sp.fragment_share * e.len() as f64 {
                fragment_of[j] = Some(i);
                merged[i].push(j);
            }
        }
        remainders.extend(remainders_of(df, first[i], &pose, model, params));
    }
    // A segment no pose explains (its own registration failed
    // verification) may join several parts: split at its boundaries, while
    // the second pass has room after the merges and remainders.
    let room =
        budget.max_second_pass.saturating_sub(merged.iter().filter(|m| !m.is_empty()).count() + remainders.len());
    let mut splits: Vec<Vec<u32>> = Vec::new();
    for i in 0..n_first {
        if splits.len() >= room || should_stop() {
            break;
        }
        if fragment_of[i].is_some() || poses[i].is_some_and(|p| p.1 >= sp.failed_score) {
            continue;
        }
        splits.extend(split_pieces(df, &segs[i], model, params));
    }
    // Each merge competes with the pose it grew from; remainders are new.
    let mut second: Vec<(Option<usize>, Vec<u32>)> = Vec::new();
    for (i, m) in merged.iter().enumerate() {
        if !m.is_empty() {
            let mut lists: Vec<&[u32]> = vec![first[i]];
            lists.extend(m.iter().map(|&j| first[j]));
            second.push((Some(i), union_sorted(&lists)));
        }
    }
    let merges = second.len();
    let n_remainders = remainders.len();
    let n_splits = splits.len();
    second.extend(remainders.into_iter().map(|r| (None, r)));
    second.extend(splits.into_iter().map(|r| (None, r)));
    second.truncate(budget.max_second_pass);
    let reg2 = |s: &(Option<usize>, Vec<u32>)| register_pixels(df, &s.1, model, params);
    let again = par_map(&second, threads, should_stop, &reg2);
    registrations += again.iter().filter(|p| p.is_some()).count();
    // A fragment's own pose gives way once its merge was registered.
    for (j, f) in fragment_of.iter().enumerate() {
        if f.is_some_and(|i| second.iter().any(|s| s.0 == Some(i))) {
            poses[j] = None;
        }
    }
    for ((grown_from, pixels), r) in second.iter().zip(again) {
        let Some(r) = r else { continue };
        match grown_from {
            Some(i) if poses[*i].is_some_and(|p| p.1 >= r.1) => {}
            Some(i) => (poses[*i], sources[*i]) = (Some(r), pixels.as_slice()),
            None => {
                poses.push(Some(r));
                sources.push(pixels.as_slice());
            }
        }
    }
    // Third: crops at the top of what no believable pose explains.
    let (mut poses, mut sources): (Vec<(Rigid3, f64)>, Vec<&[u32]>) =
        poses.into_iter().zip(sources).filter_map(|(p, s)| Some((p?, s))).unzip();
    let crops = seed_crops(df, segs, &poses, model, params);
    let n_crops = crops.len();
    let third = par_map(&crops, threads, should_stop, &|c: &Vec<u32>| register_pixels(df, c, model, params));
    registrations += third.iter().filter(|p| p.is_some()).count();
    for (r, c) in third.into_iter().zip(&crops) {
        if let Some(r) = r {
            poses.push(r);
            sources.push(c);
        }
    }
    tracing::debug!(
        segments = first.len(),
        registered = n_first,
        merges,
        remainders = n_remainders,
        splits = n_splits,
        second_pass = second.len(),
        seed_crops = n_crops,
        "registration passes"
    );
    let keep = kept(&poses, model, params);
    let mut ranked: Vec<(Candidate, &[u32])> = keep
        .into_iter()
        .map(|k| (Candidate { camera_from_model: poses[k].0, score: poses[k].1 }, sources[k]))
        .collect();
    ranked.sort_by(|a, b| b.0.score.total_cmp(&a.0.score));
    rank_ambiguous(df, &mut ranked, model, params, should_stop);
    let candidates = ranked.into_iter().map(|(c, _)| c).collect();
    Registered { candidates, registrations, first_pass: n_first, merges, remainders: n_remainders, splits: n_splits }
}

/// Best first (`ranked` is sorted), the score of each pose that the cycle
/// would not send because a twin fits it as well ([`twin_ambiguous`] on
/// the pixels it was registered on) is multiplied by
/// `twins.ambiguous_factor`, until the best is one it would send (or
/// every pose was judged); `ranked` is sorted again. Each pose is judged
/// at most once, so the loop ends.
fn rank_ambiguous(
    df: &DepthFrame,
    ranked: &mut [(Candidate, &[u32])],
    model: &PartModel,
    params: &PipelineParams,
    should_stop: &(dyn Fn() -> bool + Sync),
) {
    let factor = params.twins.ambiguous_factor;
    if factor.is_nan() || factor >= 1.0 || params.twins.pick_margin <= 0.0 || model.near_symmetries.is_empty() {
        return;
    }
    let mut judged: Vec<Rigid3> = Vec::new();
    loop {
        let Some((c, pixels)) = ranked.first_mut() else { return };
        if judged.contains(&c.camera_from_model) || should_stop() {
            return;
        }
        judged.push(c.camera_from_model);
        if !twin_ambiguous(df, &pixel_points(df, pixels), model, &c.camera_from_model, params) {
            return;
        }
        c.score *= factor.max(0.0);
        ranked.sort_by(|a, b| b.0.score.total_cmp(&a.0.score));
    }
}

#[cfg(test)]
mod tests {
    use nalgebra::{Translation3, UnitQuaternion};
    use zerobp_core::geometry::mesh::TriMesh;

    use super::*;
    use crate::testkit::{Oracle, model_of, render};

    fn mm(x: f64, y: f64, z: f64) -> Point3<f64> {
        Point3::new(x / 1000.0, y / 1000.0, z / 1000.0)
    }

    /// A 60 × 40 × 8 mm plate with a 10 mm boss on one side, off centre: its
    /// half turns map almost all of the surface onto itself.
    fn plate_with_boss() -> TriMesh {
        TriMesh::cuboid(mm(-30.0, -20.0, -4.0), mm(30.0, 20.0, 4.0))
            .merged(&TriMesh::cuboid(mm(10.0, -5.0, 4.0), mm(20.0, 5.0, 10.0)))
    }

    /// An L-bracket with a boss: no rotational symmetry, 8 cm across.
    fn bracket() -> TriMesh {
        TriMesh::cuboid(mm(0.0, 0.0, 0.0), mm(80.0, 40.0, 6.0))
            .merged(&TriMesh::cuboid(mm(0.0, 0.0, 0.0), mm(6.0, 40.0, 50.0)))
            .merged(&TriMesh::cuboid(mm(50.0, 10.0, 6.0), mm(65.0, 20.0, 20.0)))
    }

    fn close(a: &Rigid3, b: &Rigid3, deg: f64, mm: f64) -> bool {
        a.rotation.angle_to(&b.rotation).to_degrees() < deg
            && (a.translation.vector - b.translation.vector).norm() * 1000.0 < mm
    }

    /// The plate with a boss alone in view, boss side towards the camera
    /// (model +z against the optical axis): its model, true pose, frame
    /// and measured points.
    fn plate_in_view() -> (PartModel, Rigid3, DepthFrame, Vec<Point3<f64>>) {
        let mesh = plate_with_boss();
        let model = model_of(&mesh);
        let truth = Rigid3::from_parts(
            Translation3::new(0.01, -0.005, 0.4),
            UnitQuaternion::from_euler_angles(std::f64::consts::PI + 0.3, -0.2, 0.4),
        );
        let (df, _) = render(&[(&mesh, truth)]);
        let points: Vec<Point3<f64>> = (0..df.depth_m().len()).filter_map(|i| df.point_at(i)).collect();
        (model, truth, df, points)
    }

    #[test]
    fn a_flipped_twin_is_turned_back() {
        let (model, truth, df, points) = plate_in_view();
        assert!(!model.near_symmetries.is_empty(), "the half turns of the plate are near-symmetries");
        let params = PipelineParams::default();
        for twin in &model.near_symmetries {
            let resolved = resolve_near_symmetry(&df, &points, &model, truth * twin, &params);
            assert!(close(&resolved, &truth, 3.0, 2.0), "from a twin: {resolved:?}");
        }
        // The right pose stays.
        let kept = resolve_near_symmetry(&df, &points, &model, truth, &params);
        assert!(close(&kept, &truth, 3.0, 2.0));
    }

    #[test]
    fn a_flipped_twin_is_turned_back_on_depth_noisier_than_the_fine_tolerance() {
        // The plate's frame with depth noise of 1.3 mm (σ) against the
        // judge's fine 1 % of d (0.73 mm, its floor lowered for the test;
        // the coarse tolerance twice that): at the fine one neither a twin
        // nor the truth agrees with anything, so the judge takes the coarse.
        let (model, truth, clean, _) = plate_in_view();
        // (Every seed from 1 to 10 passes; the noise is far from the edge.)
        let mut rng = zerobp_core::rng::SplitMix64::new(7);
        let noisy: Vec<f32> =
            clean.depth_m().iter().map(|&z| if z > 0.0 { z + (0.0013 * rng.normal()) as f32 } else { z }).collect();
        let df = DepthFrame::try_new(clean.intrinsics, noisy).expect("depth");
        let points: Vec<Point3<f64>> = (0..df.depth_m().len()).filter_map(|i| df.point_at(i)).collect();
        let mut params = PipelineParams::default();
        params.twins.judge_tol_min_m = 0.0005;
        let tw = &params.twins;
        assert!(tw.coarse_tol_m(model.diameter_m) > tw.judge_tol_m(model.diameter_m));
        let fine = Judged::new(&df, &points, &model, &truth, tw.judge_tol_m(model.diameter_m), &params).agreement;
        assert!(fine < tw.coarse_below, "the fine judge sees nothing: {fine}");
        for twin in &model.near_symmetries {
            let resolved = resolve_near_symmetry(&df, &points, &model, truth * twin, &params);
            assert!(close(&resolved, &truth, 3.0, 2.0), "from a twin: {resolved:?}");
        }
        let kept = resolve_near_symmetry(&df, &points, &model, truth, &params);
        assert!(close(&kept, &truth, 3.0, 2.0));
        // The fine judge alone keeps a twin.
        let mut fine_only = params.clone();
        fine_only.twins.coarse_below = 0.0;
        let kept_twins = model
            .near_symmetries
            .iter()
            .filter(|s| !close(&resolve_near_symmetry(&df, &points, &model, truth * *s, &fine_only), &truth, 3.0, 2.0))
            .count();
        assert!(kept_twins > 0, "without the coarse tolerance every twin is turned back too");
    }

    #[test]
    fn the_resolved_pose_has_no_better_twin() {
        // Starts a few degrees and millimetres off each twin and off the
        // truth: the answer is a fixed point of the judge (none of its own
        // twins agrees better) and the true pose.
        let (model, truth, df, points) = plate_in_view();
        let mut params = PipelineParams::default();
        params.twins.resolve_rounds = 3;
        let nudge = Rigid3::from_parts(
            Translation3::new(0.002, -0.001, 0.0),
            UnitQuaternion::from_euler_angles(0.05, -0.04, 0.06),
        );
        let mut starts = vec![truth * nudge];
        starts.extend(model.near_symmetries.iter().map(|s| truth * s * nudge));
        for start in starts {
            let resolved = resolve_near_symmetry(&df, &points, &model, start, &params);
            let judged = judge_twins(&df, &points, &model, &resolved, &params).expect("twins");
            let better = judged[1..].iter().filter(|t| t.agreement > judged[0].agreement).count();
            assert_eq!(better, 0, "a twin of the answer agrees better: {judged:?}");
            assert!(close(&resolved, &truth, 3.0, 2.0), "from {start:?}: {resolved:?}");
        }
    }

    #[test]
    fn the_pixels_a_small_boss_covers_tell_a_pose_from_its_twin() {
        // A plate with a 4 mm boss near one corner, boss side up: its half
        // turn about the normal fits all but the boss, so the whole-surface
        // judge calls the two a coin toss; the boss's pixels do not.
        let mesh = TriMesh::cuboid(mm(-30.0, -20.0, -4.0), mm(30.0, 20.0, 4.0))
            .merged(&TriMesh::cuboid(mm(20.0, 10.0, 4.0), mm(24.0, 14.0, 7.0)));
        let mut model = model_of(&mesh);
        model.symmetries = Default::default();
        let half_turn = Rigid3::rotation(Vector3::new(0.0, 0.0, std::f64::consts::PI));
        model.near_symmetries = vec![half_turn];
        let truth = Rigid3::from_parts(
            Translation3::new(0.005, -0.004, 0.4),
            UnitQuaternion::from_euler_angles(std::f64::consts::PI + 0.15, -0.1, 0.3),
        );
        let (df, _) = render(&[(&mesh, truth)]);
        let points: Vec<Point3<f64>> = (0..df.depth_m().len()).filter_map(|i| df.point_at(i)).collect();
        let twin = truth * half_turn;

        let ev = twin_evidence(&df, &points, &model, &truth, &twin, &PipelineParams::default());
        assert!(ev.for_pose >= 40 && ev.for_twin <= ev.for_pose / 10, "{ev:?}");
        let back = twin_evidence(&df, &points, &model, &twin, &truth, &PipelineParams::default());
        assert_eq!((back.for_pose, back.for_twin), (ev.for_twin, ev.for_pose), "the same pixels, the other way round");

        let mut margin_alone = PipelineParams::default();
        margin_alone.twins.evidence_min = 0;
        assert!(twin_ambiguous(&df, &points, &model, &truth, &margin_alone), "the whole surface cannot tell");
        let params = PipelineParams::default();
        assert!(params.twins.evidence_min > 0 && params.twins.pick_evidence_ratio >= 1.0);
        assert!(!twin_ambiguous(&df, &points, &model, &truth, &params), "the boss's pixels can: {ev:?}");
        // The twin is not sent: its rival, the truth, has the pixels; and
        // judged as a registration's answer it turns back onto the truth.
        assert!(twin_ambiguous(&df, &points, &model, &twin, &params));
        assert!(close(&resolve_near_symmetry(&df, &points, &model, twin, &params), &truth, 3.0, 2.0));
        assert!(close(&resolve_near_symmetry(&df, &points, &model, truth, &params), &truth, 3.0, 2.0));
        // A frame without the boss: both claim a boss the camera sees
        // through, one at each corner, and neither wins.
        let flat = TriMesh::cuboid(mm(-30.0, -20.0, -4.0), mm(30.0, 20.0, 4.0));
        let (plain, _) = render(&[(&flat, truth)]);
        let plain_points: Vec<Point3<f64>> = (0..plain.depth_m().len()).filter_map(|i| plain.point_at(i)).collect();
        let none = twin_evidence(&plain, &plain_points, &model, &truth, &twin, &params);
        assert!(!none.favours_pose(params.twins.evidence_min, params.twins.pick_evidence_ratio), "{none:?}");
        assert!(twin_ambiguous(&plain, &plain_points, &model, &truth, &params));
    }

    /// A backend that always answers `pose`, with every point an inlier.
    #[derive(Debug)]
    struct Answers(Rigid3);

    impl Registrar for Answers {
        fn name(&self) -> &str {
            "fixed"
        }
        fn register(
            &self,
            pts: &[Point3<f64>],
        ) -> Result<zerobp_core::registration::pac::PacResult, RegistrationError> {
            Ok(zerobp_core::registration::pac::PacResult {
                camera_from_model: self.0,
                inliers: pts.len(),
                inlier_fraction: 1.0,
                icp: None,
            })
        }
    }

    /// A backend that gives no pose.
    #[derive(Debug)]
    struct Fails;

    impl Registrar for Fails {
        fn name(&self) -> &str {
            "fails"
        }
        fn register(&self, _: &[Point3<f64>]) -> Result<zerobp_core::registration::pac::PacResult, RegistrationError> {
            Err("no pose".into())
        }
    }

    /// One bracket in view: its model, its pose, the frame and its pixels.
    fn one_bracket() -> (PartModel, Rigid3, DepthFrame, Vec<u32>) {
        let mesh = bracket();
        let model = model_of(&mesh);
        let truth = Rigid3::new(Vector3::new(0.005, -0.01, 0.42), Vector3::new(0.35, 0.2, 0.5));
        let (df, owner) = render(&[(&mesh, truth)]);
        let pixels: Vec<u32> = (0..owner.len()).filter(|&i| owner[i] == 1).map(|i| i as u32).collect();
        (model, truth, df, pixels)
    }

    #[test]
    fn a_poorly_verified_learned_pose_gets_the_fpfh_opinion_and_the_better_one_stays() {
        let (mut model, truth, df, pixels) = one_bracket();
        // What FPFH alone answers on this view.
        let fpfh = register_unsearched(&df, &pixels, &model, &PipelineParams::default()).expect("a pose");
        // A learned backend that answers far off the part.
        let wrong = Rigid3::translation(0.3, 0.0, 0.0) * truth;
        model.registrar = Box::new(Answers(wrong));
        model.fpfh_second_opinion = true;
        let mut params = PipelineParams::default();
        params.verify.second_opinion_below = 0.0;
        let alone = register_unsearched(&df, &pixels, &model, &params).expect("a pose");
        assert!(alone.found.1 < 0.1 && fpfh.found.1 > 0.3, "no second opinion at 0: {alone:?} {fpfh:?}");
        params.verify.second_opinion_below = 0.3;
        let asked = register_unsearched(&df, &pixels, &model, &params).expect("a pose");
        assert_eq!(asked, fpfh, "FPFH's pose verifies better and is kept");
        // A learned backend that gives no pose falls back to FPFH, at 0 too.
        model.registrar = Box::new(Fails);
        params.verify.second_opinion_below = 0.0;
        let fallen = register_unsearched(&df, &pixels, &model, &params).expect("FPFH's pose");
        assert_eq!(fallen, fpfh);
        params.verify.second_opinion_below = 0.3;
        // A learned pose that verifies well is not asked about.
        model.registrar = Box::new(Answers(truth));
        let right = register_unsearched(&df, &pixels, &model, &params).expect("a pose");
        assert_eq!(right.found.0, truth);
        // A part on FPFH alone has no second opinion.
        model.fpfh_second_opinion = false;
        assert!(model.second_opinion().is_none());
    }

    #[test]
    fn a_pose_turned_in_place_is_searched_back_to_the_frame() {
        let (mut model, truth, df, pixels) = one_bracket();
        let c = truth * model.centroid;
        let about = |axis: Vector3<f64>, angle: f64| rotation_about(&axis, &c, angle) * truth;
        // Turned in the image plane; flipped over about a principal axis.
        let axis = truth.rotation * model.principal_axes.column(0).into_owned();
        let params = PipelineParams::default();
        let mut off = params.clone();
        off.verify.rescue_below = 0.0;
        // The search alone: the flip is also one of the bracket's twins,
        // which would turn it back before any search.
        let twins = std::mem::take(&mut model.near_symmetries);
        assert!(!twins.is_empty(), "the bracket's half turns are loose symmetries");
        for wrong in [about(c.coords, 0.55), about(axis, std::f64::consts::PI)] {
            model.registrar = Box::new(Answers(wrong));
            let (kept, low) = register_pixels(&df, &pixels, &model, &off).expect("a pose");
            assert!(!close(&kept, &truth, 10.0, 5.0), "the wrong pose is the registrar's answer");
            let (found, score) = register_pixels(&df, &pixels, &model, &params).expect("a pose");
            assert!(close(&found, &truth, 3.0, 2.0), "searched back: {found:?}");
            assert!(score > low, "{low} → {score}");
            // Found by a search, it scores at most the discount.
            assert!(score <= params.verify.rescue_discount, "{score}");
        }
        // A right pose is not searched around.
        model.registrar = Box::new(Answers(truth));
        let (kept, _) = register_pixels(&df, &pixels, &model, &params).expect("a pose");
        assert!(close(&kept, &truth, 0.5, 0.5));
    }

    /// Two brackets side by side; the first is cut into a large and a small
    /// fragment, as a concave crease cuts a part in the segmentation.
    fn two_brackets_one_cut() -> (DepthFrame, Vec<Segment>, PartModel, [Rigid3; 2], Vec<usize>) {
        let mesh = bracket();
        let truths = [
            Rigid3::new(Vector3::new(-0.05, 0.0, 0.45), Vector3::new(0.3, 2.6, -0.4)),
            Rigid3::new(Vector3::new(0.06, 0.01, 0.45), Vector3::new(-1.1, 0.3, 0.8)),
        ];
        let (df, owner) = render(&[(&mesh, truths[0]), (&mesh, truths[1])]);
        let of = |n: u8| -> Vec<u32> { (0..owner.len()).filter(|&i| owner[i] == n).map(|i| i as u32).collect() };
        let first = of(1);
        let views = vec![first.len(), of(2).len()];
        // Cut the first part by image column: 70 % and 30 % of its pixels.
        let mut cols: Vec<u32> = first.iter().map(|&i| i % df.width()).collect();
        cols.sort_unstable();
        let cut = cols[cols.len() * 7 / 10];
        let (big, small): (Vec<u32>, Vec<u32>) = first.iter().partition(|&&i| i % df.width() < cut);
        let mut segs: Vec<Segment> = [big, of(2), small].into_iter().map(|px| Segment::from_pixels(&df, px)).collect();
        segs.sort_by_key(|s| std::cmp::Reverse(s.pixels.len()));
        (df, segs, model_of(&mesh), truths, views)
    }

    #[test]
    fn the_second_pass_merges_a_fragment_with_the_pose_that_explains_it() {
        let (df, segs, mut model, truths, full_view) = two_brackets_one_cut();
        let centroid_in_model = Point3::from(
            model.dense_points.iter().fold(Vector3::zeros(), |s, p| s + p.coords) / model.dense_points.len() as f64,
        );
        model.registrar = Box::new(Oracle { truths: truths.to_vec(), centroid_in_model, full_view });
        let params = PipelineParams::default();
        let r = register_segments(&df, &segs, &model, &params, &|| false);
        assert_eq!(r.first_pass, 3, "{r:?}");
        assert_eq!(r.merges, 1, "the fragments of the cut part are merged: {r:?}");
        // One candidate per part: the fragment's own pose gave way to the merge.
        assert_eq!(r.candidates.len(), 2, "{r:?}");
        for t in &truths {
            assert!(r.candidates.iter().any(|c| close(&c.camera_from_model, t, 0.1, 0.1)), "{r:?}");
        }
        // First pass only: the two fragments are two candidates of one part,
        // and suppression keeps the better one.
        let mut first_only = params.clone();
        first_only.budget.max_second_pass = 0;
        let r0 = register_segments(&df, &segs, &model, &first_only, &|| false);
        assert_eq!((r0.merges, r0.registrations, r0.candidates.len()), (1, 3, 2), "{r0:?}");
        // The merge scores higher than the larger fragment alone.
        let best = |r: &Registered| r.candidates.iter().map(|c| c.score).fold(0.0, f64::max);
        assert!(best(&r) >= best(&r0), "{r:?} {r0:?}");
    }

    #[test]
    fn a_segment_the_boundary_network_cut_splits_into_its_pieces() {
        // Both brackets in one segment, as a region growing that sees no
        // boundary between them gives; the network's pieces are the parts.
        let (df, segs, mut model, truths, full_view) = two_brackets_one_cut();
        let parts: Vec<Vec<u32>> = {
            let mut a = union_sorted(&[segs[0].pixels.as_slice(), segs[2].pixels.as_slice()]);
            let mut b = segs[1].pixels.clone();
            if b.len() > a.len() {
                std::mem::swap(&mut a, &mut b);
            }
            vec![a, b]
        };
        let mut merged = Segment::from_pixels(&df, union_sorted(&[parts[0].as_slice(), parts[1].as_slice()]));
        let params = PipelineParams::default();
        let without = split_pieces(&df, &merged, &model, &params);
        merged.cuts = parts.clone();
        assert_eq!(split_pieces(&df, &merged, &model, &params), parts, "the network's pieces, largest first");
        assert_ne!(without, parts, "the concave-boundary split alone does not find them");
        // One piece too small for the part: the boundary split decides.
        let mut one = merged.clone();
        one.cuts = vec![parts[0].clone(), parts[1][..10].to_vec()];
        assert_eq!(split_pieces(&df, &one, &model, &params), without);
        // Through the passes: the merged segment's own pose cannot explain
        // both parts, its pieces are registered, and both parts are found.
        let centroid_in_model = Point3::from(
            model.dense_points.iter().fold(Vector3::zeros(), |s, p| s + p.coords) / model.dense_points.len() as f64,
        );
        model.registrar = Box::new(Oracle { truths: truths.to_vec(), centroid_in_model, full_view });
        let r = register_segments(&df, std::slice::from_ref(&merged), &model, &params, &|| false);
        for t in &truths {
            assert!(r.candidates.iter().any(|c| close(&c.camera_from_model, t, 0.1, 0.1)), "{r:?}");
        }
    }

    #[test]
    fn the_poses_do_not_depend_on_the_thread_count() {
        let (df, segs, model, ..) = two_brackets_one_cut();
        let run = |threads| {
            let mut p = PipelineParams::default();
            p.budget.threads = threads;
            register_segments(&df, &segs, &model, &p, &|| false)
        };
        let one = run(1);
        assert!(!one.candidates.is_empty());
        assert_eq!(one, run(2));
        assert_eq!(one, run(3));
    }

    #[test]
    fn a_stopped_cycle_registers_nothing() {
        let (df, segs, model, ..) = two_brackets_one_cut();
        let r = register_segments(&df, &segs, &model, &PipelineParams::default(), &|| true);
        assert_eq!((r.registrations, r.candidates.len()), (0, 0));
    }

    /// Two 60 × 40 × 4 mm plates, the upper one (owner 2) lying across the
    /// lower one's end (owner 1): the plate, the upper pose, the frame, the
    /// owner of each pixel and the pixels of both.
    fn stacked_plates() -> (TriMesh, Rigid3, DepthFrame, Vec<u8>, Vec<u32>) {
        let plate = TriMesh::cuboid(Point3::new(-0.03, -0.02, -0.002), Point3::new(0.03, 0.02, 0.002));
        let lower = Rigid3::new(Vector3::new(-0.02, 0.0, 0.40), Vector3::new(0.0, 0.0, 0.0));
        let upper = Rigid3::new(Vector3::new(0.02, 0.005, 0.394), Vector3::new(0.0, 0.15, 0.3));
        let (df, owner) = render(&[(&plate, lower), (&plate, upper)]);
        let all: Vec<u32> = (0..owner.len()).filter(|&i| owner[i] > 0).map(|i| i as u32).collect();
        (plate, upper, df, owner, all)
    }

    #[test]
    fn the_footprint_of_the_upper_plate_holds_its_pixels_and_none_of_the_lower_one() {
        // One segment would hold both plates; the upper pose's footprint
        // holds what that pose places.
        let (plate, upper, df, owner, _) = stacked_plates();
        let model = model_of(&plate);
        let fp = footprint_pixels(&df, &model, &upper, 0.1 * model.diameter_m);
        assert!(fp.windows(2).all(|w| w[0] < w[1]), "sorted, no repeats");
        let on = |n: u8| fp.iter().filter(|&&i| owner[i as usize] == n).count();
        let upper_px = owner.iter().filter(|&&o| o == 2).count();
        assert!(on(2) as f64 >= 0.97 * upper_px as f64, "the upper plate's pixels: {} of {upper_px}", on(2));
        // At most the lower plate's seam just along the upper one's edge.
        assert!((on(1) as f64) < 0.03 * fp.len() as f64, "the lower plate's: {} of {}", on(1), fp.len());
        // Nothing where the pose places no surface.
        let elsewhere = Rigid3::new(Vector3::new(0.5, 0.0, 0.4), Vector3::zeros());
        assert!(footprint_pixels(&df, &model, &elsewhere, 0.01).is_empty());
    }

    #[test]
    fn a_twin_settled_on_its_footprint_turns_back_to_the_truth() {
        // The plate with a boss alone in view: from each of its flips, the
        // pose settled on its own footprint is the truth, whether every
        // twin is judged there or only the 4 that verify best unsettled.
        let (model, truth, df, _) = plate_in_view();
        let mut params = PipelineParams::default();
        params.twins.footprint_band_frac = 0.1;
        for twin in &model.near_symmetries {
            let from = truth * twin;
            for k in [0, 4] {
                params.twins.footprint_twins = k;
                let settled = settle_on_footprint(&df, &model, from, &params);
                assert!(close(&settled, &truth, 3.0, 2.0), "from a twin, {k} judged: {settled:?}");
            }
        }
        // Off: the pose as it came.
        params.twins.footprint_band_frac = 0.0;
        let from = truth * model.near_symmetries[0];
        assert_eq!(settle_on_footprint(&df, &model, from, &params), from);
    }

    #[test]
    fn the_top_crop_of_two_stacked_plates_holds_the_upper_one() {
        // Seen as one segment (no boundary between them).
        let (plate, _, df, owner, all) = stacked_plates();
        let d = plate.diameter();
        let crop = top_crop(&df, &all, d, 0.6, 50).expect("a crop");
        let on_upper = crop.iter().filter(|&&i| owner[i as usize] == 2).count();
        let upper_px = owner.iter().filter(|&&o| o == 2).count();
        assert!(on_upper as f64 >= 0.7 * crop.len() as f64, "mostly the upper plate: {on_upper} of {}", crop.len());
        assert!(on_upper as f64 >= 0.6 * upper_px as f64, "most of the upper plate: {on_upper} of {upper_px}");
        assert!(crop.len() < all.len(), "a crop, not the segment");
        // Off, or a crop that keeps nearly everything: none.
        assert_eq!(top_crop(&df, &all, d, 0.0, 50), None);
        assert_eq!(top_crop(&df, &all, d, 5.0, 50), None);
    }

    #[test]
    fn seed_crops_start_at_the_top_and_pass_over_what_a_pose_explains() {
        // The stacked plates of the top crop, as one segment.
        let (plate, upper, df, owner, all) = stacked_plates();
        let segs = vec![Segment::from_pixels(&df, all.clone())];
        let model = model_of(&plate);
        let mut params = PipelineParams::default();
        params.second_pass.seed_crop_frac = 0.6;
        let on = |crop: &[u32], n: u8| crop.iter().filter(|&&i| owner[i as usize] == n).count();
        let crops = |poses: &[(Rigid3, f64)], n: usize, params: &PipelineParams| {
            let mut params = params.clone();
            params.second_pass.seed_crops = n;
            seed_crops(&df, &segs, poses, &model, &params)
        };
        let first = crops(&[], 1, &params);
        assert_eq!(first.len(), 1, "one crop asked for");
        let top = &first[0];
        assert!(on(top, 2) as f64 >= 0.7 * top.len() as f64, "mostly the upper plate: {} of {}", on(top, 2), top.len());
        assert!(top.len() < all.len(), "a crop, not the segment");
        // Two crops are disjoint, the first at the top.
        let two = crops(&[], 2, &params);
        assert_eq!(two[0], *top);
        assert!(two.get(1).is_none_or(|c| c.iter().all(|p| top.binary_search(p).is_err())), "disjoint");
        // With the upper plate explained by a believable pose, the crop is
        // the lower one; a pose below the believable score explains nothing.
        let below = crops(&[(upper, 0.9)], 1, &params);
        assert_eq!(below.len(), 1);
        assert!(on(&below[0], 1) as f64 >= 0.9 * below[0].len() as f64, "the lower plate");
        assert_eq!(crops(&[(upper, 0.1)], 1, &params)[0], *top);
        // Off: none.
        assert!(crops(&[], 0, &params).is_empty());
        params.second_pass.seed_crop_frac = 0.0;
        assert!(crops(&[], 3, &params).is_empty());
    }

    #[test]
    fn components_are_four_connected_and_largest_first() {
        // Width 10: a 2 × 2 block at (0, 0) and a 3-pixel row at (5..8, 3);
        // pixel 9 (end of row 0) does not join 10 (start of row 1).
        let mut pixels = vec![0, 1, 10, 11, 35, 36, 37, 9];
        pixels.sort_unstable();
        let c = components(&pixels, 10);
        assert_eq!(c, vec![vec![0, 1, 10, 11], vec![35, 36, 37], vec![9]]);
        assert_eq!(union_sorted(&[&[1, 3, 5], &[2, 3, 9]]), vec![1, 2, 3, 5, 9]);
    }

    #[test]
    fn par_map_keeps_order_and_stops() {
        let items: Vec<u32> = (0..50).collect();
        let out = par_map(&items, 3, &|| false, &|x: &u32| Some(x * 2));
        assert_eq!(out, items.iter().map(|x| Some(x * 2)).collect::<Vec<_>>());
        let none = par_map(&items, 2, &|| true, &|x: &u32| Some(*x));
        assert!(none.iter().all(Option::is_none));
    }
}
