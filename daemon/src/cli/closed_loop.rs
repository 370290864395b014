//! `zerobp demo --closed-loop`: a simulated cell with memory. Each trigger
//! captures the bin as it lies now, runs the pipeline exactly as the daemon
//! does, and lets the simulator judge the chosen grasp against the true
//! parts ([`zerobp_pipeline::judge`]): a good pick takes the part out of the
//! bin and the physics lets the rest settle before the next capture; a
//! wrong pick is counted and, like a real robot that misses, changes
//! nothing. A bin ends when it is empty, after `--nopick-limit` triggers in
//! a row without a good pick, or after `--max-triggers`.

use std::collections::BTreeMap;
use std::path::Path;
use std::time::Instant;

use anyhow::{Context, Result};
use serde::Serialize;
use zerobp_cad::store::ModelBody;
use zerobp_core::frame::bin::BinPrior;
use zerobp_core::geometry::transform::{Rigid3, rotation_error, translation_error};
use zerobp_core::grasp::{GraspHurdle, PickChoice, PickScene, PoseCandidate, choose_grasp};
use zerobp_core::metrics::ObjectModel;
use zerobp_pipeline::judge::{Judge, TrueScene, judge_pick};
use zerobp_pipeline::pick::obstacle_points;
use zerobp_pipeline::{CycleFrame, PickSettings, PipelineParams, pick_in_frame};
use zerobp_sim::scene::{LiveBin, SimPart};

use crate::serve::camera::{sim_capture, sim_config};

/// What the cell is asked to do.
#[derive(Debug, Clone)]
pub struct CellArgs {
    pub count: [usize; 2],
    pub seed: u64,
    pub scale: f64,
    pub bins: u32,
    pub max_triggers: u32,
    pub nopick_limit: u32,
    pub detect_bin: bool,
    /// Per-trigger pictures of the segments and the poses.
    pub overlay_dir: Option<std::path::PathBuf>,
    /// The learned boundary network (`--segmenter learned`).
    pub boundaries: Option<std::sync::Arc<zerobp_learned::BoundaryNet>>,
}

/// What happened to the triggers of one bin, or of all bins together.
#[derive(Debug, Default, Clone, Serialize)]
pub struct Tally {
    pub parts_start: usize,
    pub parts_left: usize,
    pub triggers: u32,
    pub good_picks: u32,
    pub wrong_picks: u32,
    /// NoPick answers by reason.
    pub nopicks: BTreeMap<String, u32>,
    /// NoPick(NoGrasp) answers by the grasp test that rejected most grasps.
    pub nograsp_hurdles: BTreeMap<String, u32>,
    /// Wrong picks by what the judge found.
    pub wrong: BTreeMap<String, u32>,
    /// NoPick answers where the true poses, grasp-checked against the same
    /// frame, would have given a pick (the pose was what failed)…
    pub nopicks_truth_pickable: u32,
    /// …and, for the others, the test that rejected most of the true
    /// poses' grasps (the pile held nothing this gripper could pick).
    pub nopicks_truth_hurdles: BTreeMap<String, u32>,
    /// Where the pickable part of those NoPicks was lost ([`Lost`]).
    pub nopicks_truth_lost: BTreeMap<String, u32>,
}

impl Tally {
    fn add(&mut self, other: &Tally) {
        self.parts_start += other.parts_start;
        self.parts_left += other.parts_left;
        self.triggers += other.triggers;
        self.good_picks += other.good_picks;
        self.wrong_picks += other.wrong_picks;
        self.nopicks_truth_pickable += other.nopicks_truth_pickable;
        for (mine, theirs) in [
            (&mut self.nopicks, &other.nopicks),
            (&mut self.nograsp_hurdles, &other.nograsp_hurdles),
            (&mut self.wrong, &other.wrong),
            (&mut self.nopicks_truth_hurdles, &other.nopicks_truth_hurdles),
            (&mut self.nopicks_truth_lost, &other.nopicks_truth_lost),
        ] {
            for (k, v) in theirs {
                *mine.entry(k.clone()).or_default() += v;
            }
        }
    }
}

fn count(map: &mut BTreeMap<String, u32>, key: String) {
    *map.entry(key).or_default() += 1;
}

/// One bin's run.
#[derive(Debug, Default, Clone, Serialize)]
pub struct BinRun {
    pub seed: u64,
    #[serde(flatten)]
    pub tally: Tally,
}

/// The summary `--summary-json` writes: the bins' tallies added up (at the
/// top level), rates, times, and each bin.
#[derive(Debug, Default, Serialize)]
pub struct Summary {
    pub part: String,
    /// The registration backend that ran (`fpfh`, `pac-int8`, …).
    pub backend: String,
    pub image: [u32; 2],
    pub bin_detected: bool,
    #[serde(flatten)]
    pub total: Tally,
    /// Picks until fewer than 2 parts remained: good ones over triggers.
    pub good_pick_rate_until_2_left: f64,
    /// Share of each bin's parts picked, averaged over the bins.
    pub cleared_mean: f64,
    /// Pipeline time per trigger (capture excluded), and the sim's render.
    pub vision_ms_p50: f64,
    pub vision_ms_p99: f64,
    pub capture_ms_p50: f64,
    /// Registrations per trigger (mean), and the triggers answered on the
    /// pick-first rank bound with segments still waiting.
    pub registrations_mean: f64,
    /// Poses of the previous trigger re-verified and offered, per trigger.
    pub reused_mean: f64,
    pub bound_stops: u32,
    /// Poses searched around per trigger (only when nothing else picked).
    pub searched_mean: f64,
    pub bins: Vec<BinRun>,
}

fn percentile(v: &[f64], q: f64) -> f64 {
    if v.is_empty() {
        return 0.0;
    }
    let mut s = v.to_vec();
    s.sort_by(f64::total_cmp);
    s[((s.len() - 1) as f64 * q).round() as usize]
}

/// Runs the cell for `name` (a prepared model of the store, `body`) with
/// the pipeline's `part` as the daemon would load it.
pub fn run_cell(
    name: &str,
    body: &ModelBody,
    part: &zerobp_pipeline::PickablePart,
    params: &PipelineParams,
    settings: &PickSettings,
    a: &CellArgs,
) -> Result<Summary> {
    let mesh = body.mesh().with_context(|| format!("mesh of {name}"))?;
    let cfg = sim_config(a.count, a.scale)?;
    let model = ObjectModel::try_new(0, mesh.vertices().to_vec(), body.diameter_m, !body.symmetries.is_asymmetric())
        .with_context(|| format!("evaluation model of {name}"))?;
    let surface: Vec<_> = body.samples.points.iter().step_by(4).copied().collect();
    let judge = Judge {
        model: &model,
        surface: &surface,
        contact_surface: &body.samples.points,
        threshold: 0.1,
        contact_m: 0.003,
        params: &settings.params,
    };
    let approach = *part.pick[&0].approach();
    let mut sim_part = SimPart::from_cad(&mesh, 32).with_context(|| format!("collision shape of {name}"))?;
    let mut summary = Summary {
        part: name.to_string(),
        backend: part.part.backend_name().to_string(),
        image: [cfg.intrinsics.width, cfg.intrinsics.height],
        bin_detected: a.detect_bin,
        ..Summary::default()
    };
    let (mut vision_ms, mut capture_ms) = (Vec::new(), Vec::new());
    let (mut registrations, mut reused, mut searched) = (Vec::new(), Vec::new(), Vec::new());
    let (mut triggers_until_2, mut good_until_2) = (0u32, 0u32);
    let mut cleared = Vec::new();
    for b in 0..a.bins {
        let seed = a.seed.wrapping_add(b as u64);
        let mut live = LiveBin::new(sim_part, &cfg, seed).with_context(|| format!("bin {} of {name}", b + 1))?;
        let mut run = Tally { parts_start: live.parts_left(), ..Tally::default() };
        let mut streak = 0;
        // What the last trigger left for reuse (a fresh bin starts afresh).
        let mut last = None;
        while run.triggers < a.max_triggers && streak < a.nopick_limit {
            let left = live.parts_left();
            if left == 0 {
                break;
            }
            run.triggers += 1;
            let t = Instant::now();
            let (scene, ids) = live.capture(seed.wrapping_mul(1000).wrapping_add(run.triggers as u64));
            let capture = sim_capture(&scene, format!("bin{}-{}", b + 1, run.triggers))?;
            capture_ms.push(t.elapsed().as_secs_f64() * 1e3);
            let bin = capture.bin.context("the sim knows its bin")?;
            let prior = if a.detect_bin { BinPrior::Detect } else { BinPrior::Calibrated(bin) };
            let base_from_camera = bin.camera_from_bin.inverse();
            let frame = CycleFrame {
                depth: &capture.depth,
                prior: &prior,
                base_from_camera: &base_from_camera,
                last: last.as_ref(),
                boundaries: crate::cli::backend::as_source(&a.boundaries),
            };
            let truths: Vec<Rigid3> = scene.instances.iter().map(|i| i.camera_from_model).collect();
            let t = Instant::now();
            let mut result = pick_in_frame(&frame, part, params, settings, &|| false, &mut |_| {});
            let ms = t.elapsed().as_secs_f64() * 1e3;
            last = result.recall.take();
            vision_ms.push(ms);
            registrations.push(result.registrations as f64);
            reused.push(result.reused as f64);
            searched.push(result.searched as f64);
            summary.bound_stops += u32::from(result.stopped_on_bound);
            let (good, status) = match &result.outcome {
                Err(np) => {
                    count(&mut run.nopicks, format!("{:?}", np.reason));
                    if let Some(h) = np.hurdle {
                        count(&mut run.nograsp_hurdles, format!("{h:?}"));
                    }
                    let truth = match &result.detection {
                        Some(det) => {
                            match truth_pick(&capture.depth, det, &truths, part, settings, &base_from_camera, params) {
                                Ok(c) => {
                                    run.nopicks_truth_pickable += 1;
                                    let t = &truths[c.candidate];
                                    let near = nearest(t, result.candidates.iter().map(|e| &e.camera_from_model))
                                        .map(|(k, r, d)| (r, d, result.candidates[k].score));
                                    let missed = why_missed(
                                        &Missed {
                                            depth: &capture.depth,
                                            det,
                                            mask_visib: &scene.instances[c.candidate].mask_visib,
                                            truth: t,
                                            kept: &result.candidates,
                                            min_score: settings.min_score,
                                            threshold: judge.threshold,
                                            prior: &prior,
                                            boundaries: crate::cli::backend::as_source(&a.boundaries),
                                        },
                                        part,
                                        params,
                                    );
                                    count(&mut run.nopicks_truth_lost, missed.lost.to_string());
                                    let why = missed.text;
                                    format!(
                                        "the true poses could pick (instance {}, grasp {} tilted {:.0}°; nearest pose {}; {why})",
                                        c.candidate,
                                        c.grasp_name,
                                        c.tilt_rad.to_degrees(),
                                        near.map_or("none".to_string(), |(r, d, s)| format!(
                                            "{:.0}° {:.1} mm off, score {s:.2}",
                                            r.to_degrees(),
                                            d * 1e3
                                        ))
                                    )
                                }
                                Err(h) => {
                                    count(&mut run.nopicks_truth_hurdles, format!("{h:?}"));
                                    format!("the true poses could not either ({h:?})")
                                }
                            }
                        }
                        None => "no bin, the true poses not tried".to_string(),
                    };
                    (false, format!("NoPick({:?}: {}); {truth}", np.reason, np.text))
                }
                Ok(c) => {
                    let cand = &result.candidates[c.candidate];
                    let opening = part.pick[&0].grasps().get(c.grasp).and_then(|g| g.opening_m);
                    let v = judge_pick(
                        &judge,
                        &cand.camera_from_model,
                        &c.camera_from_gripper,
                        opening,
                        &part.gripper,
                        &approach,
                        &TrueScene {
                            truths: &truths,
                            other_parts: &[],
                            bin: &bin,
                            base_from_camera: &base_from_camera,
                        },
                    );
                    let nearest_truth = nearest(&cand.camera_from_model, truths.iter());
                    let near = nearest_truth.map_or((0.0, 0.0), |(_, r, d)| (r, d));
                    let detail = format!(
                        "score {:.2}, {} tilted {:.0}°, nearest true pose {:.0}° {:.1} mm off",
                        cand.score,
                        c.grasp_name,
                        c.tilt_rad.to_degrees(),
                        near.0.to_degrees(),
                        near.1 * 1e3
                    );
                    match (v.is_good(), v.target) {
                        (true, Some((k, _))) => {
                            live.pick(ids[k]);
                            run.good_picks += 1;
                            (true, format!("good pick ({detail})"))
                        }
                        _ => {
                            let why = match (v.target, v.in_contact, v.rejected) {
                                (None, _, _) => "wrong pose".to_string(),
                                (_, false, _) => {
                                    "not on the part (the cup's disc or the jaw's centre off its true surface)"
                                        .to_string()
                                }
                                (_, _, Some(r)) => format!("{r:?} in the true scene"),
                                _ => "judged bad".to_string(),
                            };
                            count(&mut run.wrong, why.clone());
                            run.wrong_picks += 1;
                            let against = nearest_truth.map_or(String::new(), |(k, _, _)| {
                                wrong_pose_evidence(&capture.depth, part, params, &cand.camera_from_model, &truths[k])
                            });
                            (false, format!("WRONG pick ({why}; {detail}{against})"))
                        }
                    }
                }
            };
            if let (Some(dir), Some(det)) = (&a.overlay_dir, &result.detection) {
                let stem = format!("bin{}-t{:02}", b + 1, run.triggers);
                draw_trigger(
                    dir,
                    &stem,
                    &capture.depth,
                    det,
                    &prior,
                    part,
                    params,
                    crate::cli::backend::as_source(&a.boundaries),
                    &result,
                )?;
            }
            streak = if good { 0 } else { streak + 1 };
            if left >= 2 {
                triggers_until_2 += 1;
                good_until_2 += u32::from(good);
            }
            eprintln!(
                "[bin {}/{} trigger {}] {status}; {} parts were in the bin; {} registrations{}, {} reused, {} searched, {} seed crops, {} repeats of a missed pick not sent, {} ambiguous not sent, {} segments{}; vision {ms:.0} ms, capture {:.0} ms",
                b + 1,
                a.bins,
                run.triggers,
                left,
                result.registrations,
                result.found_after.map(|n| format!(" (the pick found after {n})")).unwrap_or_default(),
                result.reused,
                result.searched,
                result.seed_crops,
                result.repeats_of_misses,
                result.ambiguous,
                result.segments,
                if result.stopped_on_bound { " (pick-first bound)" } else { "" },
                capture_ms.last().copied().unwrap_or(0.0)
            );
        }
        run.parts_left = live.parts_left();
        cleared.push(1.0 - run.parts_left as f64 / run.parts_start.max(1) as f64);
        summary.total.add(&run);
        summary.bins.push(BinRun { seed, tally: run });
        sim_part = live.into_part();
    }
    summary.good_pick_rate_until_2_left = good_until_2 as f64 / triggers_until_2.max(1) as f64;
    summary.cleared_mean = cleared.iter().sum::<f64>() / cleared.len().max(1) as f64;
    summary.vision_ms_p50 = percentile(&vision_ms, 0.5);
    summary.vision_ms_p99 = percentile(&vision_ms, 0.99);
    summary.capture_ms_p50 = percentile(&capture_ms, 0.5);
    summary.registrations_mean = registrations.iter().sum::<f64>() / registrations.len().max(1) as f64;
    summary.reused_mean = reused.iter().sum::<f64>() / reused.len().max(1) as f64;
    summary.searched_mean = searched.iter().sum::<f64>() / searched.len().max(1) as f64;
    Ok(summary)
}

/// The pictures of one trigger: `STEM-segments.png` (the segmentation
/// redone on the same frame, outside the timed vision) and `STEM-poses.png`.
#[allow(clippy::too_many_arguments)]
fn draw_trigger(
    dir: &Path,
    stem: &str,
    depth: &zerobp_core::frame::depth::DepthFrame,
    det: &zerobp_core::frame::bin::BinDetection,
    prior: &BinPrior,
    part: &zerobp_pipeline::PickablePart,
    params: &PipelineParams,
    boundaries: Option<&dyn zerobp_pipeline::BoundarySource>,
    result: &zerobp_pipeline::FramePick,
) -> Result<()> {
    std::fs::create_dir_all(dir).with_context(|| format!("cannot create the overlay folder {}", dir.display()))?;
    let segs = zerobp_pipeline::segment_frame(depth, prior, Some(part.part.diameter_m), params, boundaries)
        .map(|(_, s)| s)
        .unwrap_or_default();
    let save = |img: image::RgbImage, what: &str| -> Result<()> {
        let path = dir.join(format!("{stem}-{what}.png"));
        img.save(&path).with_context(|| format!("cannot write {}", path.display()))
    };
    save(crate::overlay::segment_overlay(depth, &det.roi, &segs), "segments")?;
    let drawn: Vec<_> = result.candidates.iter().map(|c| (&part.part, c.camera_from_model, c.score)).collect();
    let picked = result.outcome.as_ref().ok().map(|c| c.candidate);
    save(crate::overlay::overlay(depth, &drawn, picked, Some(&det.roi)), "poses")
}

/// The pose of `poses` nearest to `pose` (by translation, a degree
/// counting as 0.17 mm): its index, rotation error (rad) and translation
/// error (m).
fn nearest<'a>(pose: &Rigid3, poses: impl Iterator<Item = &'a Rigid3>) -> Option<(usize, f64, f64)> {
    poses
        .enumerate()
        .map(|(k, p)| (k, rotation_error(p, pose), translation_error(p, pose)))
        .min_by(|a, b| (a.2 + a.1 * 0.01).total_cmp(&(b.2 + b.1 * 0.01)))
}

/// For a wrong pick: how the sent pose and `truth`, the nearest true pose, compare
/// on the pixels where the two place the part differently (the twin
/// judge's evidence, on the measured points within a diameter of the sent
/// pose's centre), and whether that truth is one of the sent pose's
/// near-symmetric twins — the diagnosis of a flip: the evidence misled the
/// judge, or the judge never saw the true turn.
fn wrong_pose_evidence(
    depth: &zerobp_core::frame::depth::DepthFrame,
    part: &zerobp_pipeline::PickablePart,
    params: &PipelineParams,
    sent: &Rigid3,
    truth: &Rigid3,
) -> String {
    let model = &part.part;
    let centre = sent * model.centroid;
    let reach2 = model.diameter_m * model.diameter_m;
    let points: Vec<_> = (0..depth.width() as usize * depth.height() as usize)
        .filter_map(|i| depth.point_at(i))
        .filter(|q| (q - centre).norm_squared() <= reach2)
        .collect();
    let ev = zerobp_pipeline::passes::twin_evidence(depth, &points, model, sent, truth, params);
    let twin = model
        .near_symmetries
        .iter()
        .map(|s| (rotation_error(&(sent * s), truth), translation_error(&(sent * s), truth)))
        .min_by(|a, b| a.0.total_cmp(&b.0));
    let twin = twin.map_or("no twins".to_string(), |(r, d)| {
        format!("its nearest twin {:.0}° {:.1} mm from the truth", r.to_degrees(), d * 1e3)
    });
    format!(
        "; where it and the nearest truth differ, {} measured points or pixels speak for it and {} for the truth; {twin}",
        ev.for_pose, ev.for_twin
    )
}

/// Where the part the true poses would have picked was lost, for a NoPick
/// they could have answered: the first of these that holds.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Lost {
    /// A kept pose lies within the judge's 0.1·d of it: the pose was found
    /// and not sent (a twin fits nearly as well, a missed pick's repeat,
    /// or no grasp under it passed).
    PoseNotSent,
    /// Less than half its visible surface lies in the bin's region of
    /// interest (on the floor's clearance, against a wall).
    OutsideRoi,
    /// Its true pose verifies below `pick.min_score`: no pose of it could
    /// be sent.
    TrueScoreLow,
    /// No segment holds half of its visible surface.
    SegmentPartial,
    /// Registered on its own true pixels, it lands farther than 0.1·d or
    /// verifies below `pick.min_score`.
    RegistrationWrong,
    /// Segmented and registrable, yet the cycle kept no pose of it.
    InTheCycle,
}

impl std::fmt::Display for Lost {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(match self {
            Lost::PoseNotSent => "pose kept, not sent",
            Lost::OutsideRoi => "outside the ROI",
            Lost::TrueScoreLow => "true pose verifies below min_score",
            Lost::SegmentPartial => "segment holds < 50 %",
            Lost::RegistrationWrong => "wrong on its own pixels",
            Lost::InTheCycle => "lost in the cycle",
        })
    }
}

/// What [`why_missed`] looks at: the frame, the detection and the true
/// visible mask and pose of the part the true poses picked, and what the
/// cycle kept.
struct Missed<'a> {
    depth: &'a zerobp_core::frame::depth::DepthFrame,
    det: &'a zerobp_core::frame::bin::BinDetection,
    mask_visib: &'a [u8],
    truth: &'a Rigid3,
    kept: &'a [zerobp_pipeline::Candidate],
    min_score: f64,
    /// The judge's ADD(-S) threshold, a fraction of the diameter.
    threshold: f64,
    prior: &'a BinPrior,
    boundaries: Option<&'a dyn zerobp_pipeline::frame::BoundarySource>,
}

/// The diagnosis of one missed pick.
struct MissedWhy {
    lost: Lost,
    text: String,
}

/// Where a pickable part was lost: how much of its visible surface lies in
/// the bin's region of interest, how much of it the best segment holds (and
/// how pure that segment is), how well its true pose verifies, and what
/// registering its true visible pixels (the ROI's share of them) gives —
/// segmentation, verification and registration told apart. Run outside
/// the trigger's vision time.
fn why_missed(m: &Missed<'_>, part: &zerobp_pipeline::PickablePart, params: &PipelineParams) -> MissedWhy {
    let model = &part.part;
    let (depth, mask) = (m.depth, m.mask_visib);
    let visible: Vec<u32> =
        (0..mask.len()).filter(|&i| mask[i] > 0 && depth.depth_at(i) > 0.0).map(|i| i as u32).collect();
    let in_roi: Vec<u32> = visible.iter().copied().filter(|&i| m.det.roi.get(i as usize) == Some(&true)).collect();
    let share = |n: usize, of: usize| n as f64 / of.max(1) as f64;
    let close =
        |pose: &Rigid3| zerobp_pipeline::passes::pose_distance(model, pose, m.truth) < m.threshold * model.diameter_m;
    let segments = zerobp_pipeline::frame::segment_frame(depth, m.prior, Some(model.diameter_m), params, m.boundaries);
    let held = match &segments {
        Ok((_, segs)) => {
            segs.iter().map(|s| (s.pixels.iter().filter(|&&i| mask[i as usize] > 0).count(), s.pixels.len())).max()
        }
        Err(_) => None,
    };
    let segment = match (&segments, held) {
        (Err(e), _) => format!("no segments ({e})"),
        (Ok(_), None) => "no segments".to_string(),
        (Ok(_), Some((h, n))) => format!(
            "the best segment holds {:.0} % of it ({:.0} % pure)",
            100.0 * share(h, in_roi.len()),
            100.0 * share(h, n)
        ),
    };
    let tol = params.verify.tol_m(model.diameter_m);
    let true_score = zerobp_core::frame::verify::verify_pose(depth, &model.points, &model.normals, m.truth, tol).score;
    let own = zerobp_pipeline::passes::register_pixels(depth, &in_roi, model, params);
    let registered = match &own {
        Some((pose, score)) => format!(
            "registered on them {:.0}° {:.1} mm off, score {score:.2}",
            rotation_error(pose, m.truth).to_degrees(),
            translation_error(pose, m.truth) * 1e3
        ),
        None => "registration on them failed".to_string(),
    };
    let lost = if m.kept.iter().any(|c| close(&c.camera_from_model)) {
        Lost::PoseNotSent
    } else if share(in_roi.len(), visible.len()) < 0.5 {
        Lost::OutsideRoi
    } else if true_score < m.min_score {
        Lost::TrueScoreLow
    } else if held.is_none_or(|(h, _)| share(h, in_roi.len()) < 0.5) {
        Lost::SegmentPartial
    } else if !own.is_some_and(|(pose, score)| close(&pose) && score >= m.min_score) {
        Lost::RegistrationWrong
    } else {
        Lost::InTheCycle
    };
    let text = format!(
        "lost: {lost}; {} px visible, {:.0} % in the ROI; {segment}; the true pose verifies {true_score:.2}; {registered}",
        visible.len(),
        100.0 * share(in_roi.len(), visible.len())
    );
    MissedWhy { lost, text }
}

/// The pick the true poses give on this frame: every instance offered at
/// score 1 to the same grasp choice, against the same obstacles and
/// measured depth as the pipeline's own candidates — what a perfect
/// perception would have answered. Err: the hurdle that rejected most.
fn truth_pick(
    depth: &zerobp_core::frame::depth::DepthFrame,
    det: &zerobp_core::frame::bin::BinDetection,
    truths: &[Rigid3],
    part: &zerobp_pipeline::PickablePart,
    settings: &PickSettings,
    base_from_camera: &Rigid3,
    params: &PipelineParams,
) -> Result<PickChoice, GraspHurdle> {
    let points = obstacle_points(depth, det);
    let walls = det.grasp_box(params.bin.detected_wall_margin_m);
    let scene = PickScene { points_in_camera: &points, bin: &walls, base_from_camera, depth: Some(depth) };
    let cands: Vec<PoseCandidate> =
        truths.iter().map(|t| PoseCandidate { model_id: 0, camera_from_model: *t, score: 1.0 }).collect();
    choose_grasp(&cands, &part.pick, &part.gripper, &scene, &settings.params).map_err(|np| np.reason)
}

/// Prints the summary and writes it as JSON when asked.
pub fn report(s: &Summary, json: Option<&Path>) -> Result<()> {
    println!(
        "{} ({}): {} triggers, {} good picks, {} wrong picks, NoPick {:?} (NoGrasp by hurdle {:?}; the true poses could pick in {} of them, lost {:?}; the others {:?}); parts {} → {} ({:.0} % cleared on average); \
         good picks until 2 parts left {:.0} % of triggers; vision p50 {:.0} ms, p99 {:.0} ms; capture p50 {:.0} ms",
        s.part,
        s.backend,
        s.total.triggers,
        s.total.good_picks,
        s.total.wrong_picks,
        s.total.nopicks,
        s.total.nograsp_hurdles,
        s.total.nopicks_truth_pickable,
        s.total.nopicks_truth_lost,
        s.total.nopicks_truth_hurdles,
        s.total.parts_start,
        s.total.parts_left,
        100.0 * s.cleared_mean,
        100.0 * s.good_pick_rate_until_2_left,
        s.vision_ms_p50,
        s.vision_ms_p99,
        s.capture_ms_p50
    );
    if let Some(path) = json {
        let text = serde_json::to_string_pretty(s).context("summary as JSON")?;
        zerobp_cad::store::write_atomic(path, text.as_bytes())
            .with_context(|| format!("cannot write the summary {}", path.display()))?;
    }
    Ok(())
}
