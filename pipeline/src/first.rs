//! The pick-first cycle: register the most pickable segments first and
//! answer as soon as no segment left can give a better grasp.
//!
//! A cycle needs one good pick, not every pose in the bin. Before any
//! registration each segment gets a pickability prior from the depth alone
//! ([`segment_priors`]): how high its top lies over the bin floor, how much
//! of its outline is exposed (the depth falls away outside it rather than
//! rising over it), its size against the part's, and its distance to the
//! walls. Segments are registered in that order, a wave of
//! [`PickFirst::wave`] at a time; every verified pose is grasp-checked at
//! once against the whole scene cloud (unregistered parts are obstacles like
//! any other points). After each wave the best feasible grasp's rank is
//! compared with [`zerobp_core::grasp::rank_bound`] of every segment still
//! waiting — its highest point plus an allowance, the best score, full
//! clearance, the first priority — and the cycle answers once no waiting
//! segment can beat it, or when the registration budget is spent.
//!
//! The second pass works locally: a segment whose pose fails verification
//! is split at its boundaries and the pieces join the queue; what a good
//! pose leaves of its own segment joins it as a new segment; a waiting
//! segment that a believable pose already explains is that part's fragment
//! and is not registered. When nothing picks from the segments, the seed
//! crops ([`crate::passes::seed_crops`]) join the queue once. Full-frame
//! mode ([`crate::passes::register_segments`]) stays for `estimate` and
//! `eval`, where every pose counts.

use nalgebra::Point3;
use zerobp_core::frame::bin::BinBox;
use zerobp_core::frame::depth::DepthFrame;
use zerobp_core::frame::segment::Segment;
use zerobp_core::geometry::transform::Rigid3;
use zerobp_core::grasp::{
    GraspHurdle, NoPick as GraspNoPick, PickChoice, PickScene, PoseCandidate, RejectionCounts, choose_grasp,
    dominant_reason, rank_bound,
};

use crate::params::{PickFirst, PipelineParams};
use crate::part::{PickSettings, PickablePart};
use crate::passes::{
    Candidate, explained, kept, par_map, pixel_points, pose_distance, register_unsearched, remainders_of, rescue,
    seed_crops, split_pieces, twin_ambiguous,
};
use crate::recall::Recalled;

/// A segment's pickability before registration.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SegmentPrior {
    /// Height of the segment's highest points over the bin floor (the 95th
    /// percentile, against single noisy pixels).
    pub top_m: f64,
    /// Share of the outline where the depth outside is farther (or missing):
    /// the segment lies on top there.
    pub exposure: f64,
    /// Pixels against the part's expected visible pixels, capped at 1.
    pub size: f64,
    /// Distance of the centroid to the nearest wall per part diameter,
    /// capped at 1.
    pub walls: f64,
    /// The weighted sum, higher first.
    pub prior: f64,
}

/// The pickability prior of each of `segs` (see the module documentation).
pub fn segment_priors(
    df: &DepthFrame,
    segs: &[Segment],
    bin: &BinBox,
    diameter_m: f64,
    p: &PickFirst,
) -> Vec<SegmentPrior> {
    let label = Labels::of(df, segs);
    segs.iter().enumerate().map(|(k, s)| prior_of(df, s, k as u32, &label.map, bin, diameter_m, p)).collect()
}

/// Each pixel's segment (`u32::MAX`: none), and the next free label: a
/// piece split off later gets a label of its own over its pixels, so the
/// outline test of its prior sees where it ends (the pieces it came from
/// have their priors already).
struct Labels {
    map: Vec<u32>,
    next: u32,
}

impl Labels {
    fn of(df: &DepthFrame, segs: &[Segment]) -> Self {
        let mut map = vec![u32::MAX; df.width() as usize * df.height() as usize];
        for (k, s) in segs.iter().enumerate() {
            for &i in &s.pixels {
                map[i as usize] = k as u32;
            }
        }
        Self { map, next: segs.len() as u32 }
    }
}

fn prior_of(
    df: &DepthFrame,
    s: &Segment,
    k: u32,
    label: &[u32],
    bin: &BinBox,
    diameter_m: f64,
    p: &PickFirst,
) -> SegmentPrior {
    let (w, h) = (df.width() as usize, df.height() as usize);
    let bin_from_camera = bin.camera_from_bin.inverse();
    let in_bin: Vec<Point3<f64>> =
        s.pixels.iter().filter_map(|&i| df.point_at(i as usize)).map(|q| bin_from_camera * q).collect();
    let mut heights: Vec<f64> = in_bin.iter().map(|q| q.z).collect();
    heights.sort_by(f64::total_cmp);
    let top_m = heights.get(((heights.len().max(1) - 1) as f64 * 0.95) as usize).copied().unwrap_or(0.0);
    // The outline: segment pixels with a 4-neighbour outside the segment.
    let step = 0.003f32;
    let (mut exposed, mut covered) = (0usize, 0usize);
    for &i in &s.pixels {
        let i = i as usize;
        let (u, v) = (i % w, i / w);
        let z = df.depth_at(i);
        let neighbours =
            [(u > 0).then(|| i - 1), (u + 1 < w).then(|| i + 1), (v > 0).then(|| i - w), (v + 1 < h).then(|| i + w)];
        for j in neighbours.into_iter().flatten() {
            if label[j] == k {
                continue;
            }
            let zn = df.depth_at(j);
            if zn <= 0.0 || zn > z + step {
                exposed += 1;
            } else if zn < z - step {
                covered += 1;
            }
        }
    }
    let exposure = if exposed + covered == 0 { 0.5 } else { exposed as f64 / (exposed + covered) as f64 };
    let z = s.mean_depth_m.max(0.1);
    let expected =
        0.25 * std::f64::consts::PI * (diameter_m * df.intrinsics.fx / z) * (diameter_m * df.intrinsics.fy / z);
    let size = (s.pixels.len() as f64 / (0.5 * expected).max(1.0)).min(1.0);
    let centroid = in_bin.iter().fold(nalgebra::Vector3::zeros(), |a, q| a + q.coords) / in_bin.len().max(1) as f64;
    let [ix, iy, iz] = bin.inner_m;
    let to_wall = (ix / 2.0 - centroid.x.abs()).min(iy / 2.0 - centroid.y.abs()).max(0.0);
    let walls = (to_wall / diameter_m.max(1e-6)).min(1.0);
    let depth = if iz > 0.0 { iz } else { 0.1 };
    let prior =
        p.prior_height * top_m / depth + p.prior_exposure * exposure + p.prior_size * size + p.prior_walls * walls;
    SegmentPrior { top_m, exposure, size, walls, prior }
}

/// A segment waiting for registration.
struct Waiting {
    seg: Segment,
    prior: SegmentPrior,
    /// A piece of a split or a remainder: not split again.
    derived: bool,
}

/// What the pick-first loop found.
#[derive(Debug)]
pub struct FirstResult {
    /// Verified candidates (duplicates suppressed), best first.
    pub candidates: Vec<Candidate>,
    /// Per candidate: every `reuse.pixel_stride`-th pixel it was registered
    /// on (or, recalled, the pixels it explained last cycle).
    pub pixels: Vec<Vec<u32>>,
    /// Recalled poses offered (re-verified on this frame).
    pub reused: usize,
    /// Unchanged segments that no recalled pose explains, left for last.
    pub deferred: usize,
    /// The best pick, or the grasp hurdles of every candidate tried.
    pub choice: Result<PickChoice, GraspNoPick>,
    /// Candidates that reached the score threshold and were grasp-checked.
    pub checked: usize,
    pub registrations: usize,
    /// Segments (and pieces) still waiting when the cycle answered.
    pub left_waiting: usize,
    /// Waiting segments skipped as fragments of a found part.
    pub fragments: usize,
    /// The cycle answered on the bound, before the queue or budget ran out.
    pub stopped_on_bound: bool,
    /// Poses searched around ([`crate::passes::rescue`]) after nothing
    /// else picked.
    pub searched: usize,
    /// Registrations done when the chosen pose was found (0: a recalled
    /// pose); the rest were spent making sure nothing ranked higher.
    pub found_after: Option<usize>,
    /// Poses not picked because they place the instance of a missed pick.
    pub repeats_of_misses: usize,
    /// Poses not picked because a twin agrees nearly as well
    /// ([`crate::params::Twins::pick_margin`]).
    pub ambiguous: usize,
    /// Crops at the top of what no believable pose explained, queued once
    /// nothing picked from the segments ([`crate::passes::seed_crops`]).
    pub seed_crops: usize,
}

/// The best pick so far and what the grasp checks saw.
#[derive(Default)]
struct Tried {
    /// The best pick, with the index of the pose it grasps.
    best: Option<(PickChoice, usize)>,
    rejections: RejectionCounts,
    considered: usize,
    /// Poses grasp-checked.
    checked: usize,
    /// Missed picks of earlier cycles ([`Recalled::missed`]): a pose that
    /// places the part where one of these does is never picked…
    missed: Vec<Rigid3>,
    /// …and these were not.
    repeats: usize,
    /// Feasible picks refused because the pose's twin agrees nearly as well.
    ambiguous: usize,
}

impl Tried {
    /// Whether `pose` repeats a missed pick: it places the part within
    /// `twins.pick_distinct_frac` of the diameter of a missed pose
    /// ([`pose_distance`], the pick judge's measure). The missed part still
    /// lies there, so the same answer would miss again; a pose of it that
    /// far from every missed one is another answer (the missed pose may
    /// have been a twin, or turned), and it is tried once in its turn.
    fn repeats_a_miss(&self, pose: &Rigid3, part: &PickablePart, params: &PipelineParams) -> bool {
        let within = params.twins.pick_distinct_frac * part.part.diameter_m;
        self.missed.iter().any(|m| pose_distance(&part.part, pose, m) < within)
    }

    /// Grasp-checks `poses[k]` for `ks` (those scoring at least the pick
    /// threshold) and keeps the better pick. A pick whose pose a twin fits
    /// nearly as well (judged on `pixels[k]`) is refused and the next best
    /// taken.
    #[allow(clippy::too_many_arguments)]
    fn check(
        &mut self,
        df: &DepthFrame,
        poses: &[(Rigid3, f64)],
        pixels: &[Vec<u32>],
        ks: impl Iterator<Item = usize>,
        part: &PickablePart,
        scene: &PickScene<'_>,
        (pick, params): (&PickSettings, &PipelineParams),
    ) {
        let ks: Vec<usize> = ks.filter(|&k| poses[k].1 >= pick.min_score).collect();
        let before = ks.len();
        let mut ks: Vec<usize> = ks.into_iter().filter(|&k| !self.repeats_a_miss(&poses[k].0, part, params)).collect();
        self.repeats += before - ks.len();
        let mut first = true;
        while !ks.is_empty() {
            let new: Vec<PoseCandidate> = ks
                .iter()
                .map(|&k| PoseCandidate { model_id: 0, camera_from_model: poses[k].0, score: poses[k].1 })
                .collect();
            let choice = choose_grasp(&new, &part.pick, &part.gripper, scene, &pick.params);
            // The grasp checks of the candidates left are those counted.
            if first {
                self.checked += new.len();
                let (considered, rejections) = match &choice {
                    Ok(c) => (c.considered, c.rejections),
                    Err(np) => (np.considered, np.rejections),
                };
                self.considered += considered;
                self.rejections += rejections;
                first = false;
            }
            let Ok(c) = choice else { return };
            let k = ks[c.candidate];
            if self.best.as_ref().is_some_and(|b| c.rank <= b.0.rank) {
                return;
            }
            if twin_ambiguous(df, &pixel_points(df, &pixels[k]), &part.part, &poses[k].0, params) {
                self.ambiguous += 1;
                ks.remove(c.candidate);
                continue;
            }
            self.best = Some((c, k));
            return;
        }
    }
}

/// Registers `segs` in pickability order until the best feasible grasp can
/// no longer be beaten (see the module documentation). `recalled`: the
/// last cycle's poses re-verified on `df` (offered first) and which
/// segments kept their depth ([`crate::recall::recheck`]).
#[allow(clippy::too_many_arguments)]
pub fn pick_first(
    df: &DepthFrame,
    segs: &[Segment],
    bin: &BinBox,
    scene: &PickScene<'_>,
    part: &PickablePart,
    params: &PipelineParams,
    pick: &PickSettings,
    recalled: Option<&Recalled>,
    should_stop: &(dyn Fn() -> bool + Sync),
) -> FirstResult {
    let model = &part.part;
    let pf = &params.pick_first;
    let sp = &params.second_pass;
    let budget = params.budget.max_instances + params.budget.max_second_pass;
    let threads = params.budget.threads;
    let mut labels = Labels::of(df, segs);
    let unchanged = |k: usize| recalled.is_some_and(|r| r.unchanged.get(k).copied().unwrap_or(false));
    let (mut queue, mut deferred): (Vec<Waiting>, Vec<Waiting>) = (Vec::new(), Vec::new());
    for (k, s) in segs.iter().enumerate() {
        let prior = prior_of(df, s, k as u32, &labels.map, bin, model.diameter_m, pf);
        let wt = Waiting { seg: s.clone(), prior, derived: false };
        if unchanged(k) { deferred.push(wt) } else { queue.push(wt) }
    }
    let explain_tol = sp.explain_tol_frac * model.diameter_m;
    // Every pose kept so far, with (a sample of) the pixels of its part.
    let stride = params.reuse.pixel_stride.max(1);
    let mut poses: Vec<(Rigid3, f64)> = Vec::new();
    let mut sources: Vec<Vec<u32>> = Vec::new();
    // Registrations done when each pose was found (0: recalled).
    let mut found_at: Vec<usize> = Vec::new();
    let mut tried = Tried {
        missed: recalled.map(|r| r.missed.iter().map(|m| m.0).collect()).unwrap_or_default(),
        ..Tried::default()
    };
    // The recalled poses first: re-verified on this frame, they need no
    // registration; their parts' segments are fragments below.
    let reused = recalled.map_or(0, |r| r.poses.len());
    if let Some(r) = recalled {
        for (pose, score, pixels) in &r.poses {
            poses.push((*pose, *score));
            sources.push(pixels.clone());
            found_at.push(0);
        }
        let keep = kept(&poses, model, params);
        tried.check(df, &poses, &sources, keep.into_iter(), part, scene, (pick, params));
    }
    let deferred_at_start = deferred.len();
    let (mut registrations, mut fragments) = (0usize, 0usize);
    let mut stopped_on_bound = false;
    // Poses that failed verification, with their segment's pixels: searched
    // around only when nothing else picks (the search is as costly as a
    // registration and its poses are picked only at a high verification).
    let mut to_search: Vec<(Vec<u32>, (Rigid3, f64))> = Vec::new();
    // Crops at the top of what no believable pose explains, queued once
    // nothing picks from the segments.
    let (mut seeded, mut n_seeds) = (false, 0usize);
    while registrations < budget && !should_stop() {
        // A waiting segment mostly explained by a believable pose is that
        // part's fragment.
        let believable: Vec<Rigid3> = poses.iter().filter(|p| p.1 >= sp.believable_score).map(|p| p.0).collect();
        let before = queue.len();
        queue.retain(|wt| {
            if believable.is_empty() {
                return true;
            }
            let probe: Vec<u32> = wt.seg.pixels.iter().step_by(sp.fragment_probe_stride.max(1)).copied().collect();
            !believable
                .iter()
                .any(|pose| share(&explained(df, &probe, &model.tree, pose, explain_tol)) >= sp.fragment_share)
        });
        fragments += before - queue.len();
        if queue.is_empty() {
            if tried.best.is_none() {
                // Nothing picks from the segments: crops at the top of what
                // no believable pose explains, once — before the unchanged
                // segments, which gave no pick on this same depth last
                // cycle (a retry tries what it has not tried).
                if !seeded {
                    seeded = true;
                    let crops = seed_crops(df, segs, &poses, model, params);
                    n_seeds = crops.len();
                    for c in crops {
                        queue.push(derived(df, c, &mut labels, bin, model.diameter_m, pf));
                    }
                    if n_seeds > 0 {
                        continue;
                    }
                }
                // Unchanged segments no recalled pose explains gave no pose
                // on this same depth last cycle: tried only when nothing
                // picks.
                if !deferred.is_empty() {
                    queue.append(&mut deferred);
                    continue;
                }
            }
            break;
        }
        queue.sort_by(|a, b| b.prior.prior.total_cmp(&a.prior.prior));
        if let Some((b, _)) = &tried.best {
            let bound = queue
                .iter()
                .map(|wt| rank_bound(&pick.params, scene.bin, wt.prior.top_m + pf.height_allowance_m, pf.waiting_score))
                .fold(f64::NEG_INFINITY, f64::max);
            tracing::debug!(
                rank = b.rank,
                bound,
                score = b.score,
                waiting = queue.len(),
                registrations,
                "pick-first bound"
            );
            if b.rank >= bound {
                stopped_on_bound = true;
                break;
            }
        }
        let n = pf.wave.max(1).min(queue.len()).min(budget - registrations);
        let wave: Vec<Waiting> = queue.drain(..n).collect();
        let reg = |wt: &Waiting| register_unsearched(df, &wt.seg.pixels, model, params);
        let results = par_map(&wave, threads, should_stop, &reg);
        registrations += results.iter().filter(|r| r.is_some()).count();
        let mut fresh: Vec<(Rigid3, f64, Vec<u32>)> = Vec::new();
        for (wt, r) in wave.into_iter().zip(results) {
            if let Some(u) = &r {
                tracing::debug!(
                    top_m = wt.prior.top_m,
                    exposure = wt.prior.exposure,
                    size = wt.prior.size,
                    walls = wt.prior.walls,
                    prior = wt.prior.prior,
                    derived = wt.derived,
                    score = u.found.1,
                    "pick-first registered"
                );
            }
            if let Some(u) = r.filter(|u| u.needs_search) {
                to_search.push((wt.seg.pixels.clone(), u.found));
            }
            match r.map(|u| u.found) {
                Some((pose, score)) if score >= sp.failed_score || wt.derived => {
                    if score >= sp.believable_score {
                        for c in remainders_of(df, &wt.seg.pixels, &pose, model, params) {
                            queue.push(derived(df, c, &mut labels, bin, model.diameter_m, pf));
                        }
                    }
                    fresh.push((pose, score, wt.seg.pixels));
                }
                _ if wt.derived => {}
                _ => {
                    // No believable pose: it may join several parts.
                    for piece in split_pieces(df, &wt.seg, model, params) {
                        queue.push(derived(df, piece, &mut labels, bin, model.diameter_m, pf));
                    }
                }
            }
        }
        // Grasp-check the new poses that are not duplicates of better ones.
        let start = poses.len();
        for (pose, score, pixels) in fresh {
            poses.push((pose, score));
            sources.push(pixels.iter().step_by(stride).copied().collect());
            found_at.push(registrations);
        }
        let keep = kept(&poses, model, params);
        tried.check(df, &poses, &sources, keep.into_iter().filter(|&k| k >= start), part, scene, (pick, params));
    }
    let mut searched = 0;
    if tried.best.is_none() && !to_search.is_empty() && !should_stop() {
        let search = |(pixels, found): &(Vec<u32>, (Rigid3, f64))| {
            let better = rescue(df, &pixel_points(df, pixels), model, *found, params);
            Some((better.1 > found.1).then_some(better))
        };
        let results = par_map(&to_search, threads, should_stop, &search);
        searched = results.iter().filter(|r| r.is_some()).count();
        let start = poses.len();
        for ((pixels, _), r) in to_search.into_iter().zip(results) {
            if let Some(Some(pose)) = r {
                poses.push(pose);
                sources.push(pixels.iter().step_by(stride).copied().collect());
                found_at.push(registrations);
            }
        }
        let keep = kept(&poses, model, params);
        tried.check(df, &poses, &sources, keep.into_iter().filter(|&k| k >= start), part, scene, (pick, params));
    }
    let mut keep = kept(&poses, model, params);
    keep.sort_by(|&a, &b| poses[b].1.total_cmp(&poses[a].1));
    let mut candidates: Vec<Candidate> =
        keep.iter().map(|&k| Candidate { camera_from_model: poses[k].0, score: poses[k].1 }).collect();
    let mut pixels: Vec<Vec<u32>> = keep.iter().map(|&k| std::mem::take(&mut sources[k])).collect();
    let Tried { best, rejections, considered, checked, repeats, ambiguous, .. } = tried;
    let found_after = best.as_ref().map(|(_, k)| found_at[*k]);
    let choice = match best {
        Some((mut c, k)) => {
            let chosen = Candidate { camera_from_model: poses[k].0, score: poses[k].1 };
            // A later, better-scored duplicate may have suppressed the
            // chosen pose; its grasp ranked lower, so the pick stands and
            // its pose is listed.
            let at = match candidates.iter().position(|k| *k == chosen) {
                Some(at) => at,
                None => {
                    let at = candidates.iter().position(|k| k.score < chosen.score).unwrap_or(candidates.len());
                    candidates.insert(at, chosen);
                    pixels.insert(at, std::mem::take(&mut sources[k]));
                    at
                }
            };
            c.candidate = at;
            c.considered = considered;
            c.rejections = rejections;
            Ok(c)
        }
        None => Err(GraspNoPick {
            // A feasible pick refused as ambiguous: the pose, not the
            // grasp, stood in the way.
            reason: if checked == 0 || ambiguous > 0 {
                GraspHurdle::NoCandidates
            } else {
                dominant_reason(&rejections)
            },
            considered,
            rejections,
        }),
    };
    tracing::debug!(
        registrations,
        checked,
        fragments,
        reused,
        deferred = deferred_at_start,
        left = queue.len() + deferred.len(),
        stopped_on_bound,
        searched,
        found_after,
        repeats,
        ambiguous,
        seed_crops = n_seeds,
        "pick-first cycle"
    );
    FirstResult {
        candidates,
        pixels,
        reused,
        deferred: deferred_at_start,
        choice,
        checked,
        registrations,
        left_waiting: queue.len() + deferred.len(),
        fragments,
        stopped_on_bound,
        searched,
        found_after,
        repeats_of_misses: repeats,
        ambiguous,
        seed_crops: n_seeds,
    }
}

/// The share of `true` in `flags` (0 for none).
fn share(flags: &[bool]) -> f64 {
    flags.iter().filter(|&&x| x).count() as f64 / flags.len().max(1) as f64
}

/// A piece of a split or a remainder, with its own prior.
fn derived(
    df: &DepthFrame,
    pixels: Vec<u32>,
    labels: &mut Labels,
    bin: &BinBox,
    diameter_m: f64,
    p: &PickFirst,
) -> Waiting {
    let seg = Segment::from_pixels(df, pixels);
    let k = labels.next;
    labels.next += 1;
    for &i in &seg.pixels {
        labels.map[i as usize] = k;
    }
    let prior = prior_of(df, &seg, k, &labels.map, bin, diameter_m, p);
    Waiting { seg, prior, derived: true }
}

#[cfg(test)]
mod tests {
    use std::collections::BTreeMap;

    use nalgebra::{Translation3, UnitQuaternion, Vector3};
    use zerobp_core::geometry::mesh::TriMesh;
    use zerobp_core::grasp::{ApproachLimits, AutoGraspParams, PickModel};

    use super::*;
    use crate::passes::{register_segments, same_instance};
    use crate::pick::auto_suction;
    use crate::recall::{Recall, recheck};
    use crate::testkit::{Oracle, model_of, render};
    use zerobp_core::frame::verify::verify_pose;

    /// Five 60 × 40 × 8 mm plates lying flat in a bin 0.5 m under the
    /// camera: four on the floor, one `lift_m` higher in the middle.
    struct Pile {
        df: DepthFrame,
        segs: Vec<Segment>,
        bin: BinBox,
        part: PickablePart,
        truths: Vec<Rigid3>,
        scene_points: Vec<Point3<f64>>,
    }

    fn plate() -> TriMesh {
        TriMesh::cuboid(Point3::new(-0.03, -0.02, -0.004), Point3::new(0.03, 0.02, 0.004))
    }

    fn bin_box() -> BinBox {
        BinBox {
            camera_from_bin: Rigid3::new(Vector3::new(0.0, 0.0, 0.5), Vector3::new(std::f64::consts::PI, 0.0, 0.0)),
            inner_m: [0.26, 0.19, 0.15],
        }
    }

    /// A plate at (x, y) over the floor, `z` higher, turned `yaw` about
    /// the vertical.
    fn at(x: f64, y: f64, z: f64, yaw: f64) -> Rigid3 {
        bin_box().camera_from_bin * Rigid3::new(Vector3::new(x, y, 0.004 + z), Vector3::new(0.0, 0.0, yaw))
    }

    fn pile(lift_m: f64) -> Pile {
        pile_at(vec![
            at(0.0, 0.0, lift_m, 0.0),
            at(-0.065, -0.045, 0.0, 0.0),
            at(0.065, -0.045, 0.0, 0.0),
            at(-0.065, 0.045, 0.0, 0.0),
            at(0.065, 0.045, 0.0, 0.0),
        ])
    }

    /// Plates at `truths` (camera_from_model) on the bin's floor, rendered
    /// and segmented by their true pixels, with a backend that knows them.
    fn pile_at(truths: Vec<Rigid3>) -> Pile {
        let mesh = plate();
        let bin = bin_box();
        let floor = TriMesh::cuboid(Point3::new(-0.13, -0.095, -0.01), Point3::new(0.13, 0.095, 0.0));
        let mut parts: Vec<(&TriMesh, Rigid3)> = truths.iter().map(|t| (&mesh, *t)).collect();
        parts.push((&floor, bin.camera_from_bin));
        let (df, owner) = render(&parts);
        let of = |n: u8| -> Vec<u32> { (0..owner.len()).filter(|&i| owner[i] == n).map(|i| i as u32).collect() };
        let segs: Vec<Segment> = (1..=truths.len() as u8).map(|n| Segment::from_pixels(&df, of(n))).collect();
        let full_view = segs.iter().map(|s| s.pixels.len()).collect();
        let mut model = model_of(&mesh);
        let centroid_in_model = Point3::origin();
        model.registrar = Box::new(Oracle { truths: truths.clone(), centroid_in_model, full_view });
        let auto = auto_suction(
            &model.points,
            &model.normals,
            &model.symmetries,
            &[0.01],
            0.1,
            45f64.to_radians(),
            &AutoGraspParams::default(),
        )
        .expect("cup");
        let pick = PickModel::new(&auto.grasps, &model.symmetries, 12, ApproachLimits::default(), model.points.clone())
            .expect("pick model");
        let part = PickablePart { part: model, pick: BTreeMap::from([(0, pick)]), gripper: auto.gripper };
        let scene_points = (0..df.depth_m().len()).filter_map(|i| df.point_at(i)).collect();
        Pile { df, segs, bin, part, truths, scene_points }
    }

    fn run(p: &Pile, params: &PipelineParams) -> FirstResult {
        run_recalling(p, params, None)
    }

    fn run_recalling(p: &Pile, params: &PipelineParams, recalled: Option<&Recalled>) -> FirstResult {
        let base = p.bin.camera_from_bin.inverse();
        let scene =
            PickScene { points_in_camera: &p.scene_points, bin: &p.bin, base_from_camera: &base, depth: Some(&p.df) };
        pick_first(&p.df, &p.segs, &p.bin, &scene, &p.part, params, &PickSettings::default(), recalled, &|| false)
    }

    /// One cycle of the daemon's: re-verify what `last` left, pick first,
    /// remember.
    fn cycle(p: &Pile, last: Option<&Recall>) -> (FirstResult, Recall) {
        let params = PipelineParams::default();
        let pixels: Vec<&[u32]> = p.segs.iter().map(|s| s.pixels.as_slice()).collect();
        let recalled = last.map(|l| recheck(&p.df, l, &pixels, &p.part.part, &params));
        let r = run_recalling(p, &params, recalled.as_ref());
        let sent = r.choice.as_ref().ok().map(|c| r.candidates[c.candidate].camera_from_model);
        let poses: Vec<(Rigid3, f64, &[u32])> =
            r.candidates.iter().zip(&r.pixels).map(|(c, px)| (c.camera_from_model, c.score, px.as_slice())).collect();
        let missed = recalled.as_ref().map_or(&[][..], |r| r.missed.as_slice());
        let recall = Recall::remember(&p.df, &poses, sent, missed, &p.part.part, &params);
        (r, recall)
    }

    fn picked_pose(r: &FirstResult) -> Rigid3 {
        r.candidates[r.choice.as_ref().expect("a pick").candidate].camera_from_model
    }

    /// What a cycle did, in one line (the candidates' pixels are long).
    fn brief(r: &FirstResult) -> String {
        format!(
            "reused {}, deferred {}, registrations {}, candidates {:?}, pick {:?}",
            r.reused,
            r.deferred,
            r.registrations,
            r.candidates.iter().map(|c| (c.camera_from_model.translation.vector, c.score)).collect::<Vec<_>>(),
            r.choice.as_ref().map(|c| c.candidate)
        )
    }

    #[test]
    fn a_part_that_did_not_move_is_reused_and_one_that_moved_is_registered_again() {
        let p1 = pile(0.0);
        let (r1, m1) = cycle(&p1, None);
        assert_eq!((r1.registrations, r1.reused), (5, 0), "{}", brief(&r1));
        let sent = picked_pose(&r1);
        let k = p1.truths.iter().position(|t| same(t, &sent)).expect("the pick is on a true pose");

        // The pick took that part; nothing else moved: the other four are
        // offered again, re-verified, and nothing is registered.
        let mut rest = p1.truths.clone();
        rest.remove(k);
        let p2 = pile_at(rest.clone());
        let (r2, m2) = cycle(&p2, Some(&m1));
        assert_eq!((r2.reused, r2.registrations), (4, 0), "{}", brief(&r2));
        let second = picked_pose(&r2);
        assert!(rest.iter().any(|t| same(t, &second)), "{}", brief(&r2));
        // Re-verified on the new depth, which agrees with the old one there.
        for c in &r2.candidates {
            let was = r1.candidates.iter().find(|k| same(&k.camera_from_model, &c.camera_from_model)).expect("kept");
            assert!((c.score - was.score).abs() < 1e-9 && c.score > 0.5, "{}", brief(&r2));
        }
        // A pose reused again keeps its pixels (it explains them still).
        for m in &m2.poses {
            let was = m1.poses.iter().find(|k| same(&k.camera_from_model, &m.camera_from_model)).expect("remembered");
            assert!(
                !m.pixels.is_empty() && m.pixels == was.pixels,
                "{} against {} pixels",
                m.pixels.len(),
                was.pixels.len()
            );
        }

        // The second pick missed (its part is still there) and a corner part
        // turned 15° in place: the missed pose and the moved part's old pose
        // are not offered again; the moved part is registered afresh.
        // A corner part (the middle one has no room to turn).
        let j = rest
            .iter()
            .position(|t| !same(t, &second) && t.translation.vector.xy().norm() > 0.05)
            .expect("another corner part");
        let old = rest[j];
        let b = (bin_box().camera_from_bin.inverse() * old).translation.vector;
        let mut moved = rest.clone();
        moved[j] = at(b.x, b.y, 0.0, 15f64.to_radians());
        let p3 = pile_at(moved.clone());
        let (r3, _) = cycle(&p3, Some(&m2));
        assert_eq!(r3.reused, 2, "four remembered, the missed one and the moved one dropped: {}", brief(&r3));
        assert!(r3.registrations >= 1, "{}", brief(&r3));
        assert!(
            !r3.candidates.iter().any(|c| same(&c.camera_from_model, &old)),
            "the moved part's old pose is offered: {}",
            brief(&r3)
        );
        assert!(r3.candidates.iter().any(|c| same(&c.camera_from_model, &moved[j])), "{}", brief(&r3));
        assert!(!same(&picked_pose(&r3), &old));
    }

    #[test]
    fn a_missed_pick_is_not_sent_again_until_its_part_moves() {
        // One plate alone: the robot misses it, so the next captures see it
        // where it lay. Nothing else can be picked, yet the pose that was
        // missed is not sent again — however it is found — while its pixels
        // keep their depth; once the part has moved it is registered and
        // picked afresh.
        let here = at(0.0, 0.0, 0.0, 0.3);
        let p = pile_at(vec![here]);
        let (r1, m1) = cycle(&p, None);
        assert!(same(&picked_pose(&r1), &here), "{}", brief(&r1));
        assert_eq!(r1.repeats_of_misses, 0);
        let (r2, m2) = cycle(&p, Some(&m1));
        assert!(r2.choice.is_err(), "the missed pose was sent again: {}", brief(&r2));
        assert_eq!(r2.registrations, 1, "registered afresh (nothing else picks): {}", brief(&r2));
        assert_eq!(r2.repeats_of_misses, 1, "{}", brief(&r2));
        // The memory lasts while the part lies still.
        assert_eq!(m2.missed.len(), 1);
        let (r3, m3) = cycle(&p, Some(&m2));
        assert!(r3.choice.is_err() && r3.repeats_of_misses == 1, "{}", brief(&r3));
        // Turned 15° in place (a robot that nudged it): a new situation.
        let turned = at(0.0, 0.0, 0.0, 0.3 + 15f64.to_radians());
        let (r4, m4) = cycle(&pile_at(vec![turned]), Some(&m3));
        assert!(same(&picked_pose(&r4), &turned), "{}", brief(&r4));
        assert_eq!(r4.repeats_of_misses, 0);
        assert!(m4.missed.is_empty());
    }

    #[test]
    fn only_the_missed_answer_is_not_sent_again() {
        // A missed pose is not sent again, nor one a few millimetres and
        // degrees from it; a pose of the same part turned 27° in its plane
        // (its surface more than 0.1 d elsewhere on average) is another
        // answer.
        // The plate taken as asymmetric: its poses measured by ADD.
        let mut p = pile(0.05);
        p.part.part.symmetries = Default::default();
        let (model, d) = (&p.part.part, p.part.part.diameter_m);
        let missed = p.truths[0];
        let tried = Tried { missed: vec![missed], ..Tried::default() };
        let params = PipelineParams::default();
        let near = missed
            * Rigid3::from_parts(Translation3::new(0.002, 0.0, 0.0), UnitQuaternion::from_euler_angles(0.0, 0.0, 0.05));
        let turned = missed * Rigid3::rotation(Vector3::new(0.0, 0.0, 27f64.to_radians()));
        assert!(pose_distance(model, &turned, &missed) > params.twins.pick_distinct_frac * d);
        assert!(tried.repeats_a_miss(&missed, &p.part, &params));
        assert!(tried.repeats_a_miss(&near, &p.part, &params));
        assert!(!tried.repeats_a_miss(&turned, &p.part, &params));
        // The duplicate test would call the turned pose the same instance.
        assert!(same_instance(&turned, &missed, model, &params));
    }

    #[test]
    fn nothing_is_reused_from_another_camera() {
        let p1 = pile(0.0);
        let (_, m1) = cycle(&p1, None);
        // The same parts, the camera 5 mm farther: every depth changed.
        let shifted: Vec<Rigid3> = p1.truths.iter().map(|t| Rigid3::translation(0.0, 0.0, 0.005) * t).collect();
        let p2 = pile_at(shifted);
        let (r2, _) = cycle(&p2, Some(&m1));
        assert_eq!(r2.reused, 0, "{}", brief(&r2));
        assert_eq!(r2.registrations, 5, "{}", brief(&r2));
    }

    fn same(a: &Rigid3, b: &Rigid3) -> bool {
        a.rotation.angle_to(&b.rotation) < 1e-6 && (a.translation.vector - b.translation.vector).norm() < 1e-6
    }

    #[test]
    fn the_part_on_top_is_picked_before_the_rest_is_registered() {
        let p = pile(0.05);
        let params = PipelineParams::default();
        let r = run(&p, &params);
        let c = r.choice.as_ref().expect("a pick");
        assert!(same(&r.candidates[c.candidate].camera_from_model, &p.truths[0]), "{r:?}");
        assert!(r.stopped_on_bound, "{r:?}");
        assert_eq!(r.registrations, params.pick_first.wave, "one wave: {r:?}");
        // The full-frame cycle registers all five and picks the same grasp.
        let full = register_segments(&p.df, &p.segs, &p.part.part, &params, &|| false);
        assert_eq!(full.registrations, 5);
        let base = p.bin.camera_from_bin.inverse();
        let scene =
            PickScene { points_in_camera: &p.scene_points, bin: &p.bin, base_from_camera: &base, depth: Some(&p.df) };
        let cands: Vec<PoseCandidate> = full
            .candidates
            .iter()
            .map(|k| PoseCandidate { model_id: 0, camera_from_model: k.camera_from_model, score: k.score })
            .collect();
        let f = choose_grasp(&cands, &p.part.pick, &p.part.gripper, &scene, &PickSettings::default().params)
            .expect("a full-frame pick");
        assert!(same(&f.camera_from_gripper, &c.camera_from_gripper), "{f:?} vs {c:?}");
        assert!((f.rank - c.rank).abs() < 1e-12);
    }

    #[test]
    fn without_a_part_standing_out_every_segment_is_registered() {
        let p = pile(0.0);
        let r = run(&p, &PipelineParams::default());
        assert!(r.choice.is_ok(), "{r:?}");
        assert!(!r.stopped_on_bound, "no waiting part can be ruled out: {r:?}");
        assert_eq!((r.registrations, r.candidates.len()), (5, 5), "{r:?}");
    }

    #[test]
    fn a_lower_waiting_score_answers_after_the_first_wave() {
        // A flat pile: no waiting plate can be ruled out (above) while any
        // could score 1. The first wave's pick scores 1 with 12 of the
        // clearance's 30 mm (rank 1.11); taking a waiting pose to score at
        // most 0.8 (bound 1.09 with full clearance), it stands.
        let p = pile(0.0);
        let mut params = PipelineParams::default();
        params.pick_first.waiting_score = 0.8;
        let r = run(&p, &params);
        assert!(r.stopped_on_bound, "{r:?}");
        assert_eq!((r.registrations, r.found_after), (params.pick_first.wave, Some(params.pick_first.wave)), "{r:?}");
        assert!(p.truths.iter().any(|t| same(t, &picked_pose(&r))), "{}", brief(&r));
    }

    /// The oracle, except that part `k` comes back turned a quarter about
    /// its own vertical: a pose in the right place, turned wrong.
    #[derive(Debug)]
    struct TurnedOne {
        oracle: Oracle,
        k: usize,
    }

    impl zerobp_core::registration::pac::Registrar for TurnedOne {
        fn name(&self) -> &str {
            "turned oracle"
        }
        fn register(
            &self,
            pts: &[Point3<f64>],
        ) -> Result<zerobp_core::registration::pac::PacResult, zerobp_core::registration::pac::RegistrationError>
        {
            let mut r = self.oracle.register(pts)?;
            if same(&r.camera_from_model, &self.oracle.truths[self.k]) {
                r.camera_from_model *= Rigid3::rotation(Vector3::new(0.0, 0.0, std::f64::consts::FRAC_PI_2));
            }
            Ok(r)
        }
    }

    fn turned(mut p: Pile, k: usize) -> Pile {
        let full_view = p.segs.iter().map(|s| s.pixels.len()).collect();
        let oracle = Oracle { truths: p.truths.clone(), centroid_in_model: Point3::origin(), full_view };
        p.part.part.registrar = Box::new(TurnedOne { oracle, k });
        p
    }

    #[test]
    fn a_pose_that_fails_is_searched_around_only_when_nothing_else_picks() {
        // One plate, registered turned: it fails verification, nothing
        // picks, so the search turns it back and that pose is picked.
        let mut p = turned(pile_at(vec![at(0.0, 0.0, 0.0, 0.3)]), 0);
        // The quarter turn of a plate is one of its twins: without them the
        // search has to find it.
        p.part.part.near_symmetries.clear();
        let mut no_seeds = PipelineParams::default();
        no_seeds.second_pass.seed_crops = 0;
        let r = run(&p, &no_seeds);
        assert_eq!((r.registrations, r.searched, r.seed_crops), (1, 1, 0), "{}", brief(&r));
        let tol = PipelineParams::default().verify.tol_m(p.part.part.diameter_m);
        let on_plate = |r: &FirstResult| {
            let pose = picked_pose(r);
            verify_pose(&p.df, &p.part.part.points, &p.part.part.normals, &pose, tol)
        };
        let v = on_plate(&r);
        assert!(v.score > 0.9, "the searched pose lies on the plate: {v:?}");
        assert_eq!(r.found_after, Some(1));
        // With the seed crops, the plate's crop is registered first (this
        // registrar turns it the same way) and the search comes after.
        let r = run(&p, &PipelineParams::default());
        assert_eq!((r.registrations, r.seed_crops), (2, 1), "{}", brief(&r));
        assert!(r.searched >= 1, "{}", brief(&r));
        let v = on_plate(&r);
        assert!(v.score > 0.9, "the searched pose lies on the plate: {v:?}");
        // Beside a plate that registers right, the turned one is not
        // searched: the other is picked.
        let p = turned(pile_at(vec![at(-0.05, 0.0, 0.0, 0.3), at(0.05, 0.0, 0.0, 0.0)]), 0);
        let r = run(&p, &PipelineParams::default());
        assert_eq!((r.registrations, r.searched), (2, 0), "{}", brief(&r));
        assert!(same(&picked_pose(&r), &p.truths[1]), "{}", brief(&r));
    }

    #[test]
    fn a_pose_a_distinct_twin_fits_as_well_is_not_sent() {
        // Plates taken as asymmetric, with their half turn about the normal
        // as a twin: it fits the depth exactly as well and places every
        // corner elsewhere, so the view cannot tell the two apart.
        let mut p = pile(0.05);
        p.part.part.symmetries = Default::default();
        p.part.part.near_symmetries = vec![Rigid3::rotation(Vector3::new(0.0, 0.0, std::f64::consts::PI))];
        let (pose, twin) = (p.truths[0], p.truths[0] * p.part.part.near_symmetries[0]);
        let d = p.part.part.diameter_m;
        assert!(pose_distance(&p.part.part, &pose, &twin) > 0.3 * d);
        assert!(pose_distance(&p.part.part, &pose, &pose) < 1e-9);
        let mut params = PipelineParams::default();
        params.twins.pick_margin = 0.0;
        let sent = run(&p, &params);
        assert!(sent.choice.is_ok() && sent.ambiguous == 0, "without the margin it is sent: {}", brief(&sent));
        params.twins.pick_margin = PipelineParams::default().twins.pick_margin;
        assert!(params.twins.pick_margin > 0.0);
        let r = run(&p, &params);
        assert!(r.choice.is_err(), "{}", brief(&r));
        assert_eq!(r.ambiguous, r.checked, "every plate refused: {}", brief(&r));
        assert_eq!(r.choice.as_ref().err().map(|e| e.reason), Some(GraspHurdle::NoCandidates));
        // Taken as exactly symmetric (as a plate is), the half turn places
        // it where the pose does: no rival, the pick is sent.
        p.part.part.symmetries.discrete = vec![p.part.part.near_symmetries[0]];
        assert!(pose_distance(&p.part.part, &pose, &twin) < 0.01 * d);
        let r = run(&p, &params);
        assert!(r.choice.is_ok() && r.ambiguous == 0, "{}", brief(&r));
    }

    #[test]
    fn the_full_frame_passes_halve_a_pose_a_twin_fits_as_well() {
        // The plates of the test above, their half turn a distinct twin:
        // every pose is a coin toss, and its score says so.
        let mut p = pile(0.05);
        p.part.part.symmetries = Default::default();
        p.part.part.near_symmetries = vec![Rigid3::rotation(Vector3::new(0.0, 0.0, std::f64::consts::PI))];
        let scores = |p: &Pile, factor: f64| {
            let mut params = PipelineParams::default();
            params.twins.ambiguous_factor = factor;
            let r = register_segments(&p.df, &p.segs, &p.part.part, &params, &|| false);
            r.candidates.iter().map(|c| c.score).collect::<Vec<f64>>()
        };
        let (verified, ranked) = (scores(&p, 1.0), scores(&p, 0.5));
        assert!(!verified.is_empty() && verified.len() == ranked.len(), "{verified:?} {ranked:?}");
        for (v, r) in verified.iter().zip(&ranked) {
            assert!(*v > 0.5 && (r - 0.5 * v).abs() < 1e-12, "{verified:?} {ranked:?}");
        }
        // Exactly symmetric, the half turn is the same answer: untouched.
        p.part.part.symmetries.discrete = vec![p.part.part.near_symmetries[0]];
        assert_eq!(scores(&p, 0.5), scores(&p, 1.0));
    }

    #[test]
    fn the_cycle_does_not_depend_on_the_thread_count() {
        let p = pile(0.05);
        let run_with = |threads| {
            let mut params = PipelineParams::default();
            params.budget.threads = threads;
            let r = run(&p, &params);
            (r.candidates, r.choice, r.registrations, r.stopped_on_bound)
        };
        assert_eq!(run_with(1), run_with(2));
    }

    #[test]
    fn the_prior_ranks_the_higher_exposed_segment_first() {
        let p = pile(0.05);
        let priors = segment_priors(&p.df, &p.segs, &p.bin, p.part.part.diameter_m, &PickFirst::default());
        assert!((priors[0].top_m - 0.058).abs() < 0.002, "{priors:?}");
        for q in &priors[1..] {
            assert!(q.top_m < 0.01 && q.prior < priors[0].prior, "{priors:?}");
            assert!(q.exposure > 0.9, "lying free on the floor: {q:?}");
        }
    }
}
