//! Pose accuracy: ADD / ADD-S, BOP's greedy matching, recall and pick
//! precision.
//!
//! The design decision: the evaluator is **one pure function over plain
//! data** — ground-truth instances per image, estimates, and per object the
//! model points, diameter and whether it is symmetric — so the same numbers
//! come out whether the data was read from a BOP dataset, a ROBI folder or
//! written by a test, and nothing here can depend on a file or a clock.
//!
//! The semantics follow bop_toolkit (`pose_matching.match_poses`), so a
//! recall printed here means what it means in a BOP paper:
//!
//! - per image and object, estimates are taken in descending score (ties in
//!   input order), at most as many as there are ground-truth instances of
//!   that object in the image ([`EstimateLimit::GtCount`], BOP's `n_top = -1`);
//! - each estimate is matched to the not-yet-matched instance of its object
//!   with the smallest error, if that error is `< threshold_frac × diameter`;
//!   matching is one-to-one, so a duplicate estimate is a false positive;
//! - every instance takes part in the matching (an estimate on a buried part
//!   is not a false positive), but the top-layer recall only counts instances
//!   with `visib_fract ≥ visib_min`.
//!
//! Pick precision is the bin-picking question the recall does not answer:
//! of the images with at least one estimate, in how many is the single
//! highest-scored estimate (the part the robot would pick) correct, i.e.
//! within the threshold of some instance of its object?
//!
//! Errors are exact but computed lazily: a cheap lower bound (the distance
//! of the transformed centroids, minus the model's radius for ADD-S) and a
//! running sum rule out pairs that cannot be under the threshold without
//! touching most model points, which is what keeps a cluttered bin (tens of
//! instances × tens of estimates) fast.

use std::collections::{BTreeMap, BTreeSet};

use nalgebra::Point3;
use serde::{Deserialize, Serialize};
use thiserror::Error;

use crate::geometry::spatial::KdTree3;
use crate::geometry::transform::Rigid3;

/// Why an evaluation cannot be run.
#[derive(Debug, Error, Clone, PartialEq)]
pub enum MetricsError {
    /// An object model has no points, or a diameter that is not positive and
    /// finite.
    #[error("object {obj_id}: {detail}")]
    BadModel { obj_id: u32, detail: String },
    /// A ground-truth instance refers to an object that has no model.
    #[error("image {scene_id}/{im_id} has a ground-truth instance of object {obj_id}, which has no model")]
    UnknownGtObject { scene_id: u32, im_id: u32, obj_id: u32 },
    /// The same image is listed twice.
    #[error("image {scene_id}/{im_id} is listed twice")]
    DuplicateImage { scene_id: u32, im_id: u32 },
    /// An estimate or instance carries a non-finite score, pose or
    /// visibility.
    #[error("image {scene_id}/{im_id}: {detail}")]
    NotFinite { scene_id: u32, im_id: u32, detail: String },
    /// A parameter is outside its range.
    #[error("bad evaluation parameter: {0}")]
    BadParams(String),
}

/// Mean distance between the model points under the two poses (ADD), metres.
/// `model_points`: N, model frame, metres. No points give +∞ (no evidence of
/// a match), never NaN.
pub fn add(model_points: &[Point3<f64>], est: &Rigid3, gt: &Rigid3) -> f64 {
    if model_points.is_empty() {
        return f64::INFINITY;
    }
    model_points.iter().map(|p| (est * p - gt * p).norm()).sum::<f64>() / model_points.len() as f64
}

/// Mean distance from each model point under `gt` to the nearest model point
/// under `est` (ADD-S, bop_toolkit's direction), metres. `model_points`: N,
/// model frame, metres. No points give +∞.
pub fn adds(model_points: &[Point3<f64>], est: &Rigid3, gt: &Rigid3) -> f64 {
    if model_points.is_empty() {
        return f64::INFINITY;
    }
    adds_with_tree(&KdTree3::new(model_points), model_points, est, gt, f64::INFINITY).unwrap_or(f64::INFINITY)
}

/// ADD-S with a tree over the model points (model frame): the nearest
/// `est`-transformed point to `gt * p` is the nearest model point to
/// `est⁻¹ · gt · p`, so one tree serves every pose pair (`points`, the
/// queries, may be a sample of the tree's). `None` once the mean is certain
/// to reach `below`.
pub fn adds_with_tree(tree: &KdTree3, points: &[Point3<f64>], est: &Rigid3, gt: &Rigid3, below: f64) -> Option<f64> {
    let est_from_gt = est.inverse() * gt;
    let budget = below * points.len() as f64;
    let mut sum = 0.0;
    for p in points {
        sum += tree.nearest(&(est_from_gt * p))?.distance;
        if sum >= budget {
            return None;
        }
    }
    Some(sum / points.len() as f64)
}

/// One object as the evaluator sees it: model points (model frame, metres;
/// BOP uses the mesh vertices), diameter (metres) and which error applies.
#[derive(Debug)]
pub struct ObjectModel {
    points: Vec<Point3<f64>>,
    diameter_m: f64,
    symmetric: bool,
    /// Only for symmetric objects (ADD-S).
    tree: Option<KdTree3>,
    centroid: Point3<f64>,
    /// Largest distance of a point from the centroid.
    radius_m: f64,
}

impl ObjectModel {
    /// Validates the points and diameter; a `symmetric` object is scored
    /// with ADD-S, any other with ADD.
    pub fn try_new(
        obj_id: u32,
        points: Vec<Point3<f64>>,
        diameter_m: f64,
        symmetric: bool,
    ) -> Result<Self, MetricsError> {
        if points.is_empty() {
            return Err(MetricsError::BadModel { obj_id, detail: "the model has no points".into() });
        }
        if !(diameter_m.is_finite() && diameter_m > 0.0) {
            return Err(MetricsError::BadModel {
                obj_id,
                detail: format!("diameter must be positive and finite, got {diameter_m} m"),
            });
        }
        if let Some(i) = points.iter().position(|p| !p.coords.iter().all(|c| c.is_finite())) {
            return Err(MetricsError::BadModel { obj_id, detail: format!("model point {i} is not finite") });
        }
        let centroid =
            Point3::from(points.iter().map(|p| p.coords).sum::<nalgebra::Vector3<f64>>() / points.len() as f64);
        let radius_m = points.iter().map(|p| (p - centroid).norm()).fold(0.0, f64::max);
        let tree = symmetric.then(|| KdTree3::new(&points));
        Ok(Self { points, diameter_m, symmetric, tree, centroid, radius_m })
    }

    pub fn points(&self) -> &[Point3<f64>] {
        &self.points
    }

    pub fn diameter_m(&self) -> f64 {
        self.diameter_m
    }

    pub fn is_symmetric(&self) -> bool {
        self.symmetric
    }

    /// ADD (asymmetric) or ADD-S (symmetric) of `est` against `gt`, metres.
    pub fn error(&self, est: &Rigid3, gt: &Rigid3) -> f64 {
        self.error_below(est, gt, f64::INFINITY).unwrap_or(f64::INFINITY)
    }

    /// The error if it is `< threshold_m`, else `None`; exact, but skips
    /// most of the work for pairs that cannot be under the threshold.
    pub fn error_below(&self, est: &Rigid3, gt: &Rigid3, threshold_m: f64) -> Option<f64> {
        // Mean of norms ≥ norm of the mean: ADD ≥ |est·c − gt·c|; each
        // nearest-point distance of ADD-S is at least that minus the radius.
        let centroid_gap = (est * self.centroid - gt * self.centroid).norm();
        let lower_bound = if self.symmetric { centroid_gap - self.radius_m } else { centroid_gap };
        if lower_bound >= threshold_m {
            return None;
        }
        let error = match &self.tree {
            Some(tree) => adds_with_tree(tree, &self.points, est, gt, threshold_m)?,
            None => {
                let budget = threshold_m * self.points.len() as f64;
                let mut sum = 0.0;
                for p in &self.points {
                    sum += (est * p - gt * p).norm();
                    if sum >= budget {
                        return None;
                    }
                }
                sum / self.points.len() as f64
            }
        };
        (error < threshold_m).then_some(error)
    }
}

/// One ground-truth instance in an image.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct GtInstance {
    pub obj_id: u32,
    pub camera_from_model: Rigid3,
    /// Visible fraction of the instance's silhouette (BOP `visib_fract`);
    /// `None` where the dataset does not say (ROBI): such an instance counts
    /// in the recall over all instances but is never a top-layer target.
    pub visib_fract: Option<f64>,
}

/// The ground truth of one image.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ImageGt {
    pub scene_id: u32,
    pub im_id: u32,
    pub instances: Vec<GtInstance>,
}

/// One pose estimate.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Estimate {
    pub scene_id: u32,
    pub im_id: u32,
    pub obj_id: u32,
    /// Higher is more confident.
    pub score: f64,
    pub camera_from_model: Rigid3,
    /// Seconds the method spent on the whole image (BOP's `time`); `None`
    /// when unknown (BOP's −1).
    pub time_s: Option<f64>,
}

/// How many estimates per image and object take part in the matching.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub enum EstimateLimit {
    /// As many as there are ground-truth instances of the object in the
    /// image (BOP's `n_top = -1`): extra estimates cannot raise the recall.
    GtCount,
    /// Every estimate.
    All,
    /// The `n` highest-scored.
    Top(usize),
}

/// Settings of the evaluation.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct EvalParams {
    /// An estimate is correct when its error is `< threshold_frac × diameter`.
    pub threshold_frac: f64,
    /// Top-layer targets have `visib_fract ≥ visib_min`.
    pub visib_min: f64,
    pub limit: EstimateLimit,
}

impl Default for EvalParams {
    fn default() -> Self {
        Self { threshold_frac: 0.1, visib_min: 0.5, limit: EstimateLimit::GtCount }
    }
}

impl EvalParams {
    fn validate(&self) -> Result<(), MetricsError> {
        if !(self.threshold_frac.is_finite() && self.threshold_frac > 0.0) {
            return Err(MetricsError::BadParams(format!(
                "threshold must be a positive fraction of the diameter, got {}",
                self.threshold_frac
            )));
        }
        if !(0.0..=1.0).contains(&self.visib_min) {
            return Err(MetricsError::BadParams(format!("visib_min must be in [0, 1], got {}", self.visib_min)));
        }
        Ok(())
    }
}

/// What became of one estimate.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub enum EstimateOutcome {
    /// Matched to ground-truth instance `gt_index` (into the image's list)
    /// with this error (metres).
    Matched { gt_index: usize, error_m: f64 },
    /// Taken into the matching but matched to nothing (a false positive;
    /// also an estimate of an object without a model).
    Unmatched,
    /// Beyond the [`EstimateLimit`] for its image and object: ignored. With
    /// [`EstimateLimit::GtCount`] that is every estimate of an object the
    /// image does not contain.
    OverLimit,
}

/// The matching of one image.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ImageMatches {
    /// One per estimate, in the order given.
    pub outcomes: Vec<EstimateOutcome>,
    /// Per ground-truth instance: the index of the estimate matched to it.
    pub gt_matched_by: Vec<Option<usize>>,
    /// Index of the highest-scored estimate and whether it is correct;
    /// `None` without estimates.
    pub top_pick: Option<(usize, bool)>,
    /// Seconds of the image from its estimates (the largest known time).
    pub time_s: Option<f64>,
    /// The estimates of the image disagree on its time (BOP requires one
    /// time per image).
    pub time_inconsistent: bool,
}

fn check_finite_pose(p: &Rigid3) -> bool {
    p.translation.vector.iter().chain(p.rotation.coords.iter()).all(|c| c.is_finite())
}

/// Matches the estimates of one image to its ground truth (see the module
/// docs for the rules).
pub fn match_image(
    image: &ImageGt,
    estimates: &[Estimate],
    models: &BTreeMap<u32, ObjectModel>,
    params: &EvalParams,
) -> Result<ImageMatches, MetricsError> {
    params.validate()?;
    let (scene_id, im_id) = (image.scene_id, image.im_id);
    let not_finite = |detail: String| MetricsError::NotFinite { scene_id, im_id, detail };
    for (k, g) in image.instances.iter().enumerate() {
        if !models.contains_key(&g.obj_id) {
            return Err(MetricsError::UnknownGtObject { scene_id, im_id, obj_id: g.obj_id });
        }
        if !check_finite_pose(&g.camera_from_model) || g.visib_fract.is_some_and(|v| !v.is_finite()) {
            return Err(not_finite(format!("ground-truth instance {k} has a non-finite pose or visib_fract")));
        }
    }
    for (k, e) in estimates.iter().enumerate() {
        if !e.score.is_finite() || !check_finite_pose(&e.camera_from_model) {
            return Err(not_finite(format!("estimate {k} (object {}) has a non-finite score or pose", e.obj_id)));
        }
    }

    // Descending score; the sort is stable, so ties keep the input order.
    let mut order: Vec<usize> = (0..estimates.len()).collect();
    order.sort_by(|&a, &b| estimates[b].score.total_cmp(&estimates[a].score));

    let mut gt_count: BTreeMap<u32, usize> = BTreeMap::new();
    for g in &image.instances {
        *gt_count.entry(g.obj_id).or_default() += 1;
    }
    let mut taken: BTreeMap<u32, usize> = BTreeMap::new();
    let mut outcomes = vec![EstimateOutcome::Unmatched; estimates.len()];
    let mut gt_matched_by: Vec<Option<usize>> = vec![None; image.instances.len()];
    for &ei in &order {
        let e = &estimates[ei];
        let limit = match params.limit {
            EstimateLimit::GtCount => gt_count.get(&e.obj_id).copied().unwrap_or(0),
            EstimateLimit::All => usize::MAX,
            EstimateLimit::Top(n) => n,
        };
        let count = taken.entry(e.obj_id).or_default();
        if *count >= limit {
            outcomes[ei] = EstimateOutcome::OverLimit;
            continue;
        }
        *count += 1;
        let Some(model) = models.get(&e.obj_id) else { continue };
        let threshold_m = params.threshold_frac * model.diameter_m;
        let mut best: Option<(usize, f64)> = None;
        for (gi, g) in image.instances.iter().enumerate() {
            if g.obj_id != e.obj_id || gt_matched_by[gi].is_some() {
                continue;
            }
            let bound = best.map_or(threshold_m, |(_, err)| err);
            if let Some(err) = model.error_below(&e.camera_from_model, &g.camera_from_model, bound) {
                best = Some((gi, err));
            }
        }
        if let Some((gt_index, error_m)) = best {
            gt_matched_by[gt_index] = Some(ei);
            outcomes[ei] = EstimateOutcome::Matched { gt_index, error_m };
        }
    }

    let top_pick = order.first().map(|&ei| {
        let e = &estimates[ei];
        let correct = models.get(&e.obj_id).is_some_and(|model| {
            let threshold_m = params.threshold_frac * model.diameter_m;
            image.instances.iter().any(|g| {
                g.obj_id == e.obj_id
                    && model.error_below(&e.camera_from_model, &g.camera_from_model, threshold_m).is_some()
            })
        });
        (ei, correct)
    });

    let times: Vec<f64> = estimates.iter().filter_map(|e| e.time_s).filter(|t| t.is_finite() && *t >= 0.0).collect();
    let time_s = times.iter().copied().reduce(f64::max);
    let spread = match (time_s, times.iter().copied().reduce(f64::min)) {
        (Some(max), Some(min)) => max - min > 1e-6 * max.max(1.0),
        _ => false,
    };
    let time_inconsistent = spread || (time_s.is_some() && times.len() < estimates.len());

    Ok(ImageMatches { outcomes, gt_matched_by, top_pick, time_s, time_inconsistent })
}

/// Recall of one object.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ObjectRecall {
    pub obj_id: u32,
    /// Instances with `visib_fract ≥ visib_min`.
    pub targets_top: usize,
    pub matched_top: usize,
    /// All instances.
    pub instances: usize,
    pub matched_all: usize,
    /// `matched_top / targets_top`; `None` without targets.
    pub recall_top: Option<f64>,
    pub recall_all: Option<f64>,
}

/// The result of an evaluation.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EvalReport {
    pub params: EvalParams,
    /// One per object with at least one ground-truth instance, by obj_id.
    pub objects: Vec<ObjectRecall>,
    /// Mean of the per-object recalls (objects without targets left out).
    pub mean_recall_top: Option<f64>,
    pub mean_recall_all: Option<f64>,
    /// Matched targets over all targets, all objects pooled.
    pub overall_recall_top: Option<f64>,
    pub overall_recall_all: Option<f64>,
    /// Images whose highest-scored estimate is correct, over
    /// `images_with_estimates`.
    pub pick_precision: Option<f64>,
    pub picks_correct: usize,
    /// Pick precision against coverage when only an image whose top
    /// estimate scores at least a threshold gets a pick, for each of
    /// [`PICK_CURVE_THRESHOLDS`]: how a score threshold trades picks for
    /// precision.
    #[serde(default)]
    pub pick_curve: Vec<PickAtThreshold>,
    pub images: usize,
    pub images_with_estimates: usize,
    /// Mean over the images with a known time, seconds.
    pub mean_time_per_image_s: Option<f64>,
    pub images_timed: usize,
    /// Images whose estimates disagree on the time (or give it only for
    /// some); their largest time is used.
    pub images_time_inconsistent: usize,
    /// Every estimate handed in.
    pub estimates: usize,
    pub estimates_matched: usize,
    /// Taken into the matching but matched to nothing.
    pub estimates_unmatched: usize,
    /// Ignored because of the [`EstimateLimit`].
    pub estimates_over_limit: usize,
    /// Of an image that is not in the ground truth (ignored).
    pub estimates_unknown_image: usize,
    /// Ground-truth instances without `visib_fract` (never top-layer).
    pub instances_without_visibility: usize,
}

/// The score thresholds of [`EvalReport::pick_curve`].
pub const PICK_CURVE_THRESHOLDS: [f64; 8] = [0.2, 0.3, 0.4, 0.5, 0.6, 0.7, 0.8, 0.9];

/// Picks at one score threshold: images whose top estimate scores at least
/// `threshold`, how many of those are correct, and the shares.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct PickAtThreshold {
    pub threshold: f64,
    pub images_picked: usize,
    pub picks_correct: usize,
    /// `picks_correct / images_picked`.
    pub precision: Option<f64>,
    /// `images_picked / images`.
    pub coverage: Option<f64>,
}

#[derive(Debug, Default, Clone, Copy)]
struct Tally {
    targets_top: usize,
    matched_top: usize,
    instances: usize,
    matched_all: usize,
}

fn ratio(num: usize, den: usize) -> Option<f64> {
    (den > 0).then(|| num as f64 / den as f64)
}

fn mean(values: impl Iterator<Item = f64>) -> Option<f64> {
    let (sum, n) = values.fold((0.0, 0usize), |(s, n), v| (s + v, n + 1));
    (n > 0).then(|| sum / n as f64)
}

/// Evaluates `estimates` against the ground truth of `images`; see
/// [`evaluate_with_progress`].
pub fn evaluate(
    images: &[ImageGt],
    estimates: &[Estimate],
    models: &BTreeMap<u32, ObjectModel>,
    params: &EvalParams,
) -> Result<EvalReport, MetricsError> {
    evaluate_with_progress(images, estimates, models, params, &mut |_, _| {})
}

/// [`evaluate`], calling `progress(done, total)` after each image so a
/// caller can report on long runs.
pub fn evaluate_with_progress(
    images: &[ImageGt],
    estimates: &[Estimate],
    models: &BTreeMap<u32, ObjectModel>,
    params: &EvalParams,
    progress: &mut dyn FnMut(usize, usize),
) -> Result<EvalReport, MetricsError> {
    params.validate()?;
    let mut seen = BTreeSet::new();
    for im in images {
        if !seen.insert((im.scene_id, im.im_id)) {
            return Err(MetricsError::DuplicateImage { scene_id: im.scene_id, im_id: im.im_id });
        }
    }
    let mut by_image: BTreeMap<(u32, u32), Vec<Estimate>> = BTreeMap::new();
    let mut estimates_unknown_image = 0;
    for e in estimates {
        if seen.contains(&(e.scene_id, e.im_id)) {
            by_image.entry((e.scene_id, e.im_id)).or_default().push(*e);
        } else {
            estimates_unknown_image += 1;
        }
    }

    let mut tallies: BTreeMap<u32, Tally> = BTreeMap::new();
    let mut report = EvalReport {
        params: *params,
        objects: Vec::new(),
        mean_recall_top: None,
        mean_recall_all: None,
        overall_recall_top: None,
        overall_recall_all: None,
        pick_precision: None,
        picks_correct: 0,
        pick_curve: Vec::new(),
        images: images.len(),
        images_with_estimates: 0,
        mean_time_per_image_s: None,
        images_timed: 0,
        images_time_inconsistent: 0,
        estimates: estimates.len(),
        estimates_matched: 0,
        estimates_unmatched: 0,
        estimates_over_limit: 0,
        estimates_unknown_image,
        instances_without_visibility: 0,
    };
    let mut time_sum = 0.0;
    // Per image with estimates: its top estimate's score and correctness.
    let mut tops: Vec<(f64, bool)> = Vec::new();
    for (done, im) in images.iter().enumerate() {
        let ests = by_image.remove(&(im.scene_id, im.im_id)).unwrap_or_default();
        let m = match_image(im, &ests, models, params)?;
        for (g, matched_by) in im.instances.iter().zip(&m.gt_matched_by) {
            let t = tallies.entry(g.obj_id).or_default();
            let top = g.visib_fract.is_some_and(|v| v >= params.visib_min);
            let matched = matched_by.is_some();
            t.instances += 1;
            t.matched_all += usize::from(matched);
            t.targets_top += usize::from(top);
            t.matched_top += usize::from(top && matched);
            report.instances_without_visibility += usize::from(g.visib_fract.is_none());
        }
        for o in &m.outcomes {
            match o {
                EstimateOutcome::Matched { .. } => report.estimates_matched += 1,
                EstimateOutcome::Unmatched => report.estimates_unmatched += 1,
                EstimateOutcome::OverLimit => report.estimates_over_limit += 1,
            }
        }
        if let Some((ei, correct)) = m.top_pick {
            report.images_with_estimates += 1;
            report.picks_correct += usize::from(correct);
            tops.push((ests[ei].score, correct));
        }
        if let Some(t) = m.time_s {
            report.images_timed += 1;
            time_sum += t;
        }
        report.images_time_inconsistent += usize::from(m.time_inconsistent);
        progress(done + 1, images.len());
    }

    report.objects = tallies
        .iter()
        .map(|(&obj_id, t)| ObjectRecall {
            obj_id,
            targets_top: t.targets_top,
            matched_top: t.matched_top,
            instances: t.instances,
            matched_all: t.matched_all,
            recall_top: ratio(t.matched_top, t.targets_top),
            recall_all: ratio(t.matched_all, t.instances),
        })
        .collect();
    report.mean_recall_top = mean(report.objects.iter().filter_map(|o| o.recall_top));
    report.mean_recall_all = mean(report.objects.iter().filter_map(|o| o.recall_all));
    let pooled = tallies.values().fold(Tally::default(), |a, t| Tally {
        targets_top: a.targets_top + t.targets_top,
        matched_top: a.matched_top + t.matched_top,
        instances: a.instances + t.instances,
        matched_all: a.matched_all + t.matched_all,
    });
    report.overall_recall_top = ratio(pooled.matched_top, pooled.targets_top);
    report.overall_recall_all = ratio(pooled.matched_all, pooled.instances);
    report.pick_precision = ratio(report.picks_correct, report.images_with_estimates);
    report.pick_curve = PICK_CURVE_THRESHOLDS
        .iter()
        .map(|&threshold| {
            let picked: Vec<bool> = tops.iter().filter(|t| t.0 >= threshold).map(|t| t.1).collect();
            let correct = picked.iter().filter(|&&c| c).count();
            PickAtThreshold {
                threshold,
                images_picked: picked.len(),
                picks_correct: correct,
                precision: ratio(correct, picked.len()),
                coverage: ratio(picked.len(), report.images),
            }
        })
        .collect();
    report.mean_time_per_image_s = (report.images_timed > 0).then(|| time_sum / report.images_timed as f64);
    Ok(report)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::rng::SplitMix64;
    use nalgebra::{Translation3, UnitQuaternion, Vector3};
    use std::f64::consts::{FRAC_PI_2, PI};

    fn at(x: f64, y: f64, z: f64) -> Rigid3 {
        Rigid3::translation(x, y, z)
    }

    /// The 8 corners of a 0.1 × 0.06 × 0.02 m box about the origin: not
    /// symmetric under a quarter turn about z.
    fn box_points() -> Vec<Point3<f64>> {
        let mut v = Vec::new();
        for x in [-0.05, 0.05] {
            for y in [-0.03, 0.03] {
                for z in [-0.01, 0.01] {
                    v.push(Point3::new(x, y, z));
                }
            }
        }
        v
    }

    /// Points on a cylinder of radius 0.02 m and height 0.04 m about z,
    /// 360 per ring (1° apart).
    fn cylinder_points() -> Vec<Point3<f64>> {
        let mut v = Vec::new();
        for z in [-0.02, 0.0, 0.02] {
            for k in 0..360 {
                let a = k as f64 * PI / 180.0;
                v.push(Point3::new(0.02 * a.cos(), 0.02 * a.sin(), z));
            }
        }
        v
    }

    fn models_one(obj_id: u32, points: Vec<Point3<f64>>, diameter: f64, symmetric: bool) -> BTreeMap<u32, ObjectModel> {
        BTreeMap::from([(obj_id, ObjectModel::try_new(obj_id, points, diameter, symmetric).expect("valid model"))])
    }

    fn est(obj_id: u32, score: f64, pose: Rigid3) -> Estimate {
        Estimate { scene_id: 1, im_id: 0, obj_id, score, camera_from_model: pose, time_s: None }
    }

    fn inst(obj_id: u32, pose: Rigid3, visib: f64) -> GtInstance {
        GtInstance { obj_id, camera_from_model: pose, visib_fract: Some(visib) }
    }

    #[test]
    fn identity_gives_zero() {
        let p = box_points();
        let pose =
            Rigid3::from_parts(Translation3::new(0.1, -0.2, 0.7), UnitQuaternion::from_euler_angles(0.3, -1.0, 2.0));
        assert_eq!(add(&p, &pose, &pose), 0.0);
        assert!(adds(&p, &pose, &pose) < 1e-12);
    }

    #[test]
    fn translation_offset_is_the_error() {
        let p = box_points();
        let gt = Rigid3::from_parts(Translation3::new(0.0, 0.0, 0.5), UnitQuaternion::from_euler_angles(0.2, 0.1, 0.0));
        // 3 mm along x and 4 mm along y: every point moves 5 mm.
        let est = at(0.003, 0.004, 0.0) * gt;
        assert!((add(&p, &est, &gt) - 0.005).abs() < 1e-12);
        // Corners are ≥ 20 mm apart, so each one's nearest is its own image.
        assert!((adds(&p, &est, &gt) - 0.005).abs() < 1e-12);
    }

    #[test]
    fn symmetric_part_rotated_about_its_axis() {
        let p = cylinder_points();
        let gt = at(0.0, 0.0, 0.6);
        // 90° about the axis: every point lands on another sample point.
        let est = gt * Rigid3::rotation(Vector3::z() * FRAC_PI_2);
        assert!(adds(&p, &est, &gt) < 1e-12, "{}", adds(&p, &est, &gt));
        // ADD sees the quarter turn: each point moves the chord r·√2.
        assert!((add(&p, &est, &gt) - 0.02 * 2f64.sqrt()).abs() < 1e-9);
        // Half a degree: ADD-S is at most the half-gap chord, far below ADD.
        let est = gt * Rigid3::rotation(Vector3::z() * (0.5 * PI / 180.0));
        let s = adds(&p, &est, &gt);
        assert!(s > 0.0 && s <= 2.0 * 0.02 * (0.25 * PI / 180.0).sin() + 1e-12, "{s}");
        // The model picks ADD-S for a symmetric part and ADD otherwise.
        let quarter = gt * Rigid3::rotation(Vector3::z() * FRAC_PI_2);
        let sym = ObjectModel::try_new(1, p.clone(), 0.045, true).expect("model");
        let asym = ObjectModel::try_new(1, p, 0.045, false).expect("model");
        assert!(sym.error(&quarter, &gt) < 1e-12);
        assert!((asym.error(&quarter, &gt) - 0.02 * 2f64.sqrt()).abs() < 1e-9);
    }

    #[test]
    fn empty_model_is_infinite_not_nan() {
        assert_eq!(add(&[], &at(0.0, 0.0, 0.0), &at(0.0, 0.0, 0.0)), f64::INFINITY);
        assert_eq!(adds(&[], &at(0.0, 0.0, 0.0), &at(0.0, 0.0, 0.0)), f64::INFINITY);
        assert!(ObjectModel::try_new(3, Vec::new(), 0.1, false).is_err());
        assert!(ObjectModel::try_new(3, box_points(), 0.0, false).is_err());
        assert!(ObjectModel::try_new(3, box_points(), f64::NAN, false).is_err());
    }

    /// The pruning (centroid bound, running sum) never changes a decision or
    /// a value below the threshold.
    #[test]
    fn error_below_agrees_with_the_full_error() {
        let mut rng = SplitMix64::new(7);
        let mut pts = Vec::new();
        for _ in 0..300 {
            pts.push(Point3::new(rng.next_f64() * 0.08 - 0.04, rng.next_f64() * 0.03, rng.next_f64() * 0.01));
        }
        let (mut kept, mut pruned) = (0, 0);
        for symmetric in [false, true] {
            let model = ObjectModel::try_new(1, pts.clone(), 0.09, symmetric).expect("model");
            for _ in 0..300 {
                let mut r = || rng.next_f64() - 0.5;
                let gt = Rigid3::from_parts(
                    Translation3::new(r() * 0.2, r() * 0.2, 0.5),
                    UnitQuaternion::from_scaled_axis(Vector3::new(r(), r(), r()) * 6.0),
                );
                let est = gt
                    * Rigid3::from_parts(
                        Translation3::new(r() * 0.02, r() * 0.02, r() * 0.02),
                        UnitQuaternion::from_scaled_axis(Vector3::new(r(), r(), r()) * 0.5),
                    );
                // Near the truth, and 60 mm off (where the centroid bound
                // alone decides).
                for est in [est, at(0.06, 0.0, 0.0) * est] {
                    let full = if symmetric { adds(&pts, &est, &gt) } else { add(&pts, &est, &gt) };
                    for threshold in [0.002, 0.009, 0.02] {
                        match model.error_below(&est, &gt, threshold) {
                            Some(e) => {
                                assert!((e - full).abs() < 1e-12 && full < threshold);
                                kept += 1;
                            }
                            None => {
                                assert!(full >= threshold, "pruned {full} < {threshold}");
                                pruned += 1;
                            }
                        }
                    }
                }
            }
        }
        // Both branches were exercised.
        assert!(kept > 50 && pruned > 50, "{kept} kept, {pruned} pruned");
    }

    #[test]
    fn duplicate_estimates_only_one_matches() {
        let models = models_one(1, box_points(), 0.12, false);
        let gt = at(0.0, 0.0, 0.5);
        let image = ImageGt { scene_id: 1, im_id: 0, instances: vec![inst(1, gt, 1.0)] };
        let near = at(0.001, 0.0, 0.0) * gt;
        let ests = [est(1, 0.9, near), est(1, 0.8, near)];
        let all = EvalParams { limit: EstimateLimit::All, ..EvalParams::default() };
        let m = match_image(&image, &ests, &models, &all).expect("match");
        assert!(matches!(m.outcomes[0], EstimateOutcome::Matched { gt_index: 0, .. }), "{:?}", m.outcomes);
        assert_eq!(m.outcomes[1], EstimateOutcome::Unmatched);
        assert_eq!(m.gt_matched_by, vec![Some(0)]);
        // With BOP's default limit (one instance → one estimate) the
        // duplicate is not even considered.
        let m = match_image(&image, &ests, &models, &EvalParams::default()).expect("match");
        assert_eq!(m.outcomes[1], EstimateOutcome::OverLimit);
    }

    #[test]
    fn higher_scored_wrong_estimate_first() {
        // Two instances 0.2 m apart; diameter 0.12 m → threshold 12 mm.
        let models = models_one(1, box_points(), 0.12, false);
        let a = at(0.0, 0.0, 0.5);
        let b = at(0.2, 0.0, 0.5);
        let image = ImageGt { scene_id: 1, im_id: 0, instances: vec![inst(1, a, 0.9), inst(1, b, 0.2)] };
        // Highest score: 30 mm off A (wrong). Then 1 mm off A, 2 mm off B.
        let ests = [
            est(1, 0.99, at(0.03, 0.0, 0.0) * a),
            est(1, 0.5, at(0.001, 0.0, 0.0) * a),
            est(1, 0.4, at(0.0, 0.002, 0.0) * b),
        ];
        let m = match_image(&image, &ests, &models, &EvalParams { limit: EstimateLimit::All, ..EvalParams::default() })
            .expect("match");
        assert_eq!(m.outcomes[0], EstimateOutcome::Unmatched);
        assert!(
            matches!(m.outcomes[1], EstimateOutcome::Matched { gt_index: 0, error_m } if (error_m - 0.001).abs() < 1e-12)
        );
        assert!(matches!(m.outcomes[2], EstimateOutcome::Matched { gt_index: 1, .. }));
        assert_eq!(m.top_pick, Some((0, false)));

        // The BOP limit (2 instances → 2 estimates) drops the third, so B
        // stays unmatched.
        let report = evaluate(&[image], &ests, &models, &EvalParams::default()).expect("eval");
        let o = &report.objects[0];
        assert_eq!((o.targets_top, o.matched_top, o.instances, o.matched_all), (1, 1, 2, 1));
        assert_eq!(o.recall_top, Some(1.0));
        assert_eq!(o.recall_all, Some(0.5));
        assert_eq!((report.estimates_matched, report.estimates_unmatched, report.estimates_over_limit), (1, 1, 1));
        assert_eq!(report.pick_precision, Some(0.0));
    }

    #[test]
    fn greedy_takes_the_closest_free_instance() {
        // Estimate 1 is 4 mm from A and 6 mm from B: it takes A, the
        // closer one. Estimate 2 (lower score) is 1 mm from A, but only B is
        // left, 11 mm away: under the 12 mm threshold, so it matches B.
        let models = models_one(1, box_points(), 0.12, false);
        let a = at(0.0, 0.0, 0.5);
        let b = at(0.01, 0.0, 0.5);
        let image = ImageGt { scene_id: 1, im_id: 0, instances: vec![inst(1, a, 1.0), inst(1, b, 1.0)] };
        let ests = [est(1, 0.9, at(0.004, 0.0, 0.0) * a), est(1, 0.8, at(-0.001, 0.0, 0.0) * a)];
        let m = match_image(&image, &ests, &models, &EvalParams::default()).expect("match");
        assert!(matches!(m.outcomes[0], EstimateOutcome::Matched { gt_index: 0, .. }));
        // 11 mm from B: still under the 12 mm threshold.
        assert!(
            matches!(m.outcomes[1], EstimateOutcome::Matched { gt_index: 1, error_m } if (error_m - 0.011).abs() < 1e-12)
        );
    }

    #[test]
    fn objects_do_not_mix() {
        let mut models = models_one(1, box_points(), 0.12, false);
        models.insert(2, ObjectModel::try_new(2, box_points(), 0.12, false).expect("model"));
        let a = at(0.0, 0.0, 0.5);
        let image = ImageGt { scene_id: 1, im_id: 0, instances: vec![inst(1, a, 1.0)] };
        // Object 2 at the exact pose of an object-1 instance: wrong object.
        let m = match_image(
            &image,
            &[est(2, 1.0, a)],
            &models,
            &EvalParams { limit: EstimateLimit::All, ..Default::default() },
        )
        .expect("match");
        assert_eq!(m.outcomes[0], EstimateOutcome::Unmatched);
        assert_eq!(m.top_pick, Some((0, false)));
        // An object without a model is a false positive, not an error.
        let m = match_image(
            &image,
            &[est(9, 1.0, a)],
            &models,
            &EvalParams { limit: EstimateLimit::All, ..Default::default() },
        )
        .expect("match");
        assert_eq!(m.outcomes[0], EstimateOutcome::Unmatched);
        // A ground-truth object without a model is an error.
        let bad = ImageGt { scene_id: 1, im_id: 0, instances: vec![inst(7, a, 1.0)] };
        assert!(matches!(
            match_image(&bad, &[], &models, &EvalParams::default()),
            Err(MetricsError::UnknownGtObject { obj_id: 7, .. })
        ));
    }

    #[test]
    fn pick_precision_and_time() {
        let models = models_one(1, box_points(), 0.12, false);
        let a = at(0.0, 0.0, 0.5);
        let b = at(0.2, 0.0, 0.5);
        let image = |im_id| ImageGt { scene_id: 3, im_id, instances: vec![inst(1, a, 1.0), inst(1, b, 0.1)] };
        let images = [image(0), image(1), image(2), image(3)];
        let e = |im_id, score, pose, time_s| Estimate {
            scene_id: 3,
            im_id,
            obj_id: 1,
            score,
            camera_from_model: pose,
            time_s,
        };
        let ests = [
            // Image 0: the top pick is correct (on the buried instance B:
            // still a correct pose), the second is wrong.
            e(0, 0.9, b, Some(0.5)),
            e(0, 0.1, at(0.05, 0.0, 0.0) * a, Some(0.5)),
            // Image 1: the top pick is wrong although a lower one is right.
            e(1, 0.9, at(0.05, 0.0, 0.0) * a, Some(1.5)),
            e(1, 0.2, a, Some(1.5)),
            // Image 2: no estimates. Image 3: one correct, time unknown.
            e(3, 0.3, a, None),
            // An image that does not exist.
            e(99, 1.0, a, Some(7.0)),
        ];
        let report = evaluate(&images, &ests, &models, &EvalParams::default()).expect("eval");
        assert_eq!(report.images, 4);
        assert_eq!(report.images_with_estimates, 3);
        assert_eq!(report.picks_correct, 2);
        assert_eq!(report.pick_precision, Some(2.0 / 3.0));
        // Tops: image 0 at 0.9 (correct), image 1 at 0.9 (wrong), image 3
        // at 0.3 (correct).
        let at_score = |t: f64| *report.pick_curve.iter().find(|p| (p.threshold - t).abs() < 1e-12).expect("threshold");
        let low = at_score(0.3);
        assert_eq!((low.images_picked, low.picks_correct, low.coverage), (3, 2, Some(0.75)));
        let high = at_score(0.5);
        assert_eq!((high.images_picked, high.picks_correct, high.precision), (2, 1, Some(0.5)));
        assert_eq!(at_score(0.9).images_picked, 2, "a threshold includes its own score");
        assert_eq!(report.images_timed, 2);
        assert_eq!(report.mean_time_per_image_s, Some(1.0));
        assert_eq!(report.images_time_inconsistent, 0);
        assert_eq!(report.estimates, 6);
        assert_eq!(report.estimates_unknown_image, 1);
        assert_eq!((report.estimates_matched, report.estimates_unmatched), (3, 2));
        // Top layer: A in 4 images, matched in images 1 and 3 (image 0
        // matched the buried B) → 2/4; all instances: 8, 3 matched.
        let o = &report.objects[0];
        assert_eq!((o.targets_top, o.matched_top), (4, 2));
        assert_eq!((o.instances, o.matched_all), (8, 3));
        assert_eq!(report.mean_recall_top, Some(0.5));
        assert_eq!(report.overall_recall_all, Some(3.0 / 8.0));
    }

    #[test]
    fn inconsistent_times_and_missing_visibility() {
        let models = models_one(1, box_points(), 0.12, false);
        let a = at(0.0, 0.0, 0.5);
        let image = ImageGt {
            scene_id: 1,
            im_id: 0,
            instances: vec![GtInstance { obj_id: 1, camera_from_model: a, visib_fract: None }],
        };
        let mut e1 = est(1, 1.0, a);
        e1.time_s = Some(1.0);
        let mut e2 = est(1, 0.5, a);
        e2.time_s = Some(2.0);
        let report = evaluate(std::slice::from_ref(&image), &[e1, e2], &models, &EvalParams::default()).expect("eval");
        assert_eq!(report.images_time_inconsistent, 1);
        assert_eq!(report.mean_time_per_image_s, Some(2.0));
        assert_eq!(report.instances_without_visibility, 1);
        assert_eq!(report.objects[0].recall_top, None);
        assert_eq!(report.objects[0].recall_all, Some(1.0));
        assert_eq!(report.mean_recall_top, None);
    }

    #[test]
    fn bad_inputs_are_errors() {
        let models = models_one(1, box_points(), 0.12, false);
        let image = ImageGt { scene_id: 1, im_id: 0, instances: vec![] };
        let bad = EvalParams { threshold_frac: 0.0, ..EvalParams::default() };
        assert!(matches!(evaluate(&[], &[], &models, &bad), Err(MetricsError::BadParams(_))));
        let bad = EvalParams { visib_min: 1.5, ..EvalParams::default() };
        assert!(matches!(evaluate(&[], &[], &models, &bad), Err(MetricsError::BadParams(_))));
        assert!(matches!(
            evaluate(&[image.clone(), image.clone()], &[], &models, &EvalParams::default()),
            Err(MetricsError::DuplicateImage { .. })
        ));
        let nan = est(1, f64::NAN, at(0.0, 0.0, 0.0));
        assert!(matches!(
            match_image(&image, &[nan], &models, &EvalParams::default()),
            Err(MetricsError::NotFinite { .. })
        ));
    }
}
