//! `zerobp pick-eval`: the grasp success proxy on a BOP dataset of bins.
//!
//! For every frame the grasp choice (`zerobp_core::grasp::choose_grasp`)
//! runs on the estimates of a result CSV, against the frame's depth cloud
//! and its recorded bin, exactly as a cycle would; the frame counts as a
//! success when the chosen grasp is on a **correctly posed part** (ADD(-S)
//! of the chosen estimate below 0.1·d against the nearest ground-truth
//! instance of that part, as `zerobp eval` scores it) **and is collision-free
//! in the ground-truth scene** (`check_grasp_pose` with every other
//! ground-truth instance as the obstacles, and the same bin, tilt and
//! approach tests). A NoPick is a failure with its reason counted.
//!
//! The decision that makes the number readable: two baselines are run in
//! the same process on the same frames — the ground-truth poses as the
//! candidates (what the grasp planner achieves with perfect perception) and
//! a naive pick (the best-scored estimate, its first grasp, no checks) —
//! so the table separates perception errors from planning errors.
//!
//! The synthetic bins have no robot: the bin (world) frame serves as the
//! robot base frame, `base_from_camera = inverse(camera_from_bin)`.

use std::collections::BTreeMap;
use std::path::PathBuf;
use std::time::Instant;

use anyhow::{Context, Result, bail};
use clap::{Args, ValueEnum};
use nalgebra::{Point3, Vector3};
use serde::Serialize;
use zerobp_bop::dataset::{Dataset, FrameRef};
use zerobp_bop::eval::{ModelNaming, estimates, ground_truth, gt_obj_ids, load_eval_models};
use zerobp_bop::frames::{load_frame, recorded_bin};
use zerobp_bop::results::read_results_csv;
use zerobp_cad::grasps::grasp_file_path;
use zerobp_cad::load::{Units, load_mesh};
use zerobp_core::frame::bin::{BinBox, BinParams, BinPrior, localize_bin};
use zerobp_core::geometry::cloud::voxel_subsample;
use zerobp_core::geometry::transform::Rigid3;
use zerobp_core::grasp::{
    ApproachLimits, GraspHurdle, Gripper, PickChoice, PickModel, PickParams, PickScene, PickStrategy, PoseCandidate,
    Rejection, choose_grasp,
};
use zerobp_core::metrics::{Estimate, ImageGt, ObjectModel};

use zerobp_pipeline::judge::{Judge, TrueScene, judge_pick};

use crate::parts::{OwnCup, find_grasp_file, resolve_grasps};

#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum Strategy {
    HighestPart,
    HighestGrasp,
    BestScore,
    /// 0.5 × grasp height / bin depth + 1.0 × score + 0.25 × clearance / 30 mm
    /// − 0.02 × (priority − 1).
    Weighted,
}

#[derive(Debug, Args)]
pub struct PickEvalArgs {
    /// BOP dataset of synthetic bins (needs scene_bin.json and cam_R_w2c).
    #[arg(long)]
    dataset: PathBuf,
    #[arg(long, default_value = "test")]
    split: String,
    /// BOP result CSV, as `zerobp estimate` writes it.
    #[arg(long)]
    results: PathBuf,
    /// Pick order among feasible grasps.
    #[arg(long, value_enum, default_value = "weighted")]
    strategy: Strategy,
    /// With --strategy weighted: the weights HEIGHT,SCORE,CLEARANCE,PRIORITY
    /// instead of the default ones (an experiment on the tuning suite).
    #[arg(long, value_name = "H,S,C,P")]
    weights: Option<String>,
    /// Gripper: a [[gripper]] name of the parts' grasp files, or "suction"
    /// for the built-in cup sized by --suction-radius-mm/--suction-length-mm.
    #[arg(long, default_value = "suction")]
    gripper: String,
    /// Radius of the built-in suction cup [default: per part, the largest
    /// of 10, 7.5, 6, 5 and 4 mm with at least 3 automatic grasps, as an
    /// integrator sizes the cup to the part].
    #[arg(long)]
    suction_radius_mm: Option<f64>,
    #[arg(long, default_value_t = 100.0)]
    suction_length_mm: f64,
    /// Largest approach tilt from the vertical for parts without a grasp file.
    #[arg(long, default_value_t = 45.0)]
    max_tilt_deg: f64,
    /// Voxel size of the scene cloud the collision test uses.
    #[arg(long, default_value_t = 3.0)]
    voxel_mm: f64,
    /// A chosen estimate is correct when its ADD(-S) is below this fraction
    /// of the diameter.
    #[arg(long, default_value_t = 0.1)]
    threshold: f64,
    /// Only the first N frames.
    #[arg(long)]
    limit: Option<usize>,
    /// Print JSON instead of text.
    #[arg(long)]
    json: bool,
}

/// Outcome counts of one way of choosing.
#[derive(Debug, Default, Clone, Serialize)]
struct Tally {
    frames: usize,
    picks: usize,
    /// Correct pose and collision-free in the ground truth.
    successes: usize,
    wrong_pose: usize,
    /// Correct pose, but the grasp hits something in the ground-truth scene.
    gt_rejected: BTreeMap<String, usize>,
    no_pick: BTreeMap<String, usize>,
    /// Picks whose tool centre point is within 3 mm of the true part surface.
    in_contact: usize,
}

impl Tally {
    fn success_rate(&self) -> f64 {
        self.successes as f64 / self.frames.max(1) as f64
    }
    fn precision(&self) -> Option<f64> {
        (self.picks > 0).then(|| self.successes as f64 / self.picks as f64)
    }
}

#[derive(Serialize)]
struct Report {
    dataset: PathBuf,
    results: PathBuf,
    base_frame: &'static str,
    /// Per part.
    grippers: BTreeMap<u32, String>,
    strategy: String,
    estimated: Tally,
    ground_truth_poses: Tally,
    naive_best_score: Tally,
    seconds_per_frame: f64,
}

struct Part {
    pick: PickModel,
    gripper: Gripper,
    /// Ground-truth obstacle samples (fewer than for the own-point test).
    obstacle_points: Vec<Point3<f64>>,
    approach: ApproachLimits,
}

pub fn run(a: &PickEvalArgs) -> Result<()> {
    if !(a.threshold > 0.0 && a.threshold <= 1.0) {
        bail!("--threshold must be in (0, 1], got {}", a.threshold);
    }
    if a.voxel_mm.is_nan() || a.voxel_mm <= 0.0 {
        bail!("--voxel-mm must be positive");
    }
    let ds = Dataset::open(&a.dataset, &a.split)
        .with_context(|| format!("reading the BOP dataset {}", a.dataset.display()))?;
    let frames: Vec<FrameRef> = ds.frames().iter().take(a.limit.unwrap_or(usize::MAX)).cloned().collect();
    let gts = ground_truth(&frames)?;
    let results =
        read_results_csv(&a.results).with_context(|| format!("reading the results {}", a.results.display()))?;
    let ests = estimates(&results, &a.results)?;
    let models_dir = a.dataset.join("models");
    let eval = load_eval_models(&models_dir, &gt_obj_ids(&frames), ModelNaming::Bop)
        .with_context(|| format!("loading the part models from {}", models_dir.display()))?;

    let default_approach = ApproachLimits { max_tilt_rad: a.max_tilt_deg.to_radians(), ..ApproachLimits::default() };
    let own_cup = OwnCup {
        radii_m: a.suction_radius_mm.map_or_else(|| OwnCup::default().radii_m, |r| vec![r / 1000.0]),
        length_m: a.suction_length_mm / 1000.0,
    };
    let mut parts: BTreeMap<u32, Part> = BTreeMap::new();
    for (obj_id, o) in &eval.objects {
        let mesh = load_mesh(&o.mesh_path, Units::Millimetres)?.mesh;
        let samples = mesh.sample_surface(20_000, 0x9a5b);
        let file = find_grasp_file(&[grasp_file_path(&o.mesh_path)])?;
        let g = resolve_grasps(
            file.as_ref(),
            &a.gripper,
            &samples.points,
            &samples.normals,
            &o.symmetries,
            &own_cup,
            default_approach,
        )
        .with_context(|| format!("grasps of {}", o.mesh_path.display()))?;
        let (gripper, grasps, approach, steps, source) = (g.gripper, g.grasps, g.approach, g.continuous_steps, g.from);
        tracing::info!(obj_id, grasps = grasps.len(), gripper = ?gripper.shape, symmetries = %o.symmetries.summary(), "{source}");
        let mut pick = PickModel::new(&grasps, &o.symmetries, steps, approach, samples.points.clone())?;
        crate::parts::drop_unsupported_cups(&mut pick, &gripper, &o.mesh_path.display().to_string());
        let obstacle_points = samples.points.iter().step_by(4).copied().collect();
        parts.insert(*obj_id, Part { pick, gripper, obstacle_points, approach });
    }
    let grippers: BTreeMap<u32, Gripper> = parts.iter().map(|(id, p)| (*id, p.gripper.clone())).collect();
    let mut models: BTreeMap<u32, PickModel> = BTreeMap::new();
    let mut approaches: BTreeMap<u32, ApproachLimits> = BTreeMap::new();
    let mut obstacles: BTreeMap<u32, Vec<Point3<f64>>> = BTreeMap::new();
    for (id, p) in parts {
        models.insert(id, p.pick);
        approaches.insert(id, p.approach);
        obstacles.insert(id, p.obstacle_points);
    }

    let params = PickParams {
        strategy: match a.strategy {
            Strategy::HighestPart => PickStrategy::HighestPart,
            Strategy::HighestGrasp => PickStrategy::HighestGrasp,
            Strategy::BestScore => PickStrategy::BestScore,
            Strategy::Weighted => match &a.weights {
                None => PickParams::default().strategy,
                Some(w) => {
                    let v: Vec<f64> = w
                        .split(',')
                        .map(|x| x.trim().parse::<f64>())
                        .collect::<Result<_, _>>()
                        .ok()
                        .filter(|v: &Vec<f64>| v.len() == 4 && v.iter().all(|x| x.is_finite()))
                        .with_context(|| format!("--weights {w}: expected four numbers H,S,C,P"))?;
                    PickStrategy::Weighted { height: v[0], score: v[1], clearance: v[2], priority: v[3] }
                }
            },
        },
        ..PickParams::default()
    };
    let mut by_image: BTreeMap<(u32, u32), Vec<&Estimate>> = BTreeMap::new();
    for e in &ests {
        by_image.entry((e.scene_id, e.im_id)).or_default().push(e);
    }
    let ctx = Ctx {
        models: &models,
        approaches: &approaches,
        obstacles: &obstacles,
        eval: &eval.models,
        params: &params,
        threshold: a.threshold,
    };
    let (mut estimated, mut oracle, mut naive) = (Tally::default(), Tally::default(), Tally::default());
    let start = Instant::now();
    for (k, (frame, gt)) in frames.iter().zip(&gts).enumerate() {
        let bin = recorded_bin(&a.dataset, &a.split, frame)?;
        let (df, what) = load_frame(&ds, frame)?;
        let det = localize_bin(&df, &BinPrior::Calibrated(bin), &BinParams::default())
            .with_context(|| format!("bin of {what}"))?;
        let roi_points: Vec<Point3<f64>> =
            det.roi.iter().enumerate().filter(|(_, r)| **r).filter_map(|(i, _)| df.point_at(i)).collect();
        let cloud = if roi_points.is_empty() {
            Vec::new()
        } else {
            voxel_subsample(&roi_points, a.voxel_mm / 1000.0).with_context(|| format!("cloud of {what}"))?.points
        };
        let base_from_camera = bin.camera_from_bin.inverse();
        // The cell's gripper is the one for the bin's part (one part per
        // scene in the synthetic suites: the most frequent in the truth).
        let mut counts: BTreeMap<u32, usize> = BTreeMap::new();
        for g in &gt.instances {
            *counts.entry(g.obj_id).or_default() += 1;
        }
        let Some(gripper) = counts.iter().max_by_key(|(_, n)| **n).and_then(|(id, _)| grippers.get(id)) else {
            continue;
        };
        let scene =
            PickScene { points_in_camera: &cloud, bin: &bin, base_from_camera: &base_from_camera, depth: Some(&df) };

        let candidates: Vec<PoseCandidate> = by_image
            .get(&(frame.scene_id, frame.im_id))
            .into_iter()
            .flatten()
            .map(|e| PoseCandidate { model_id: e.obj_id, camera_from_model: e.camera_from_model, score: e.score })
            .collect();
        let choice = choose_grasp(&candidates, &models, gripper, &scene, &params);
        let picked = choice.as_ref().map(|c| (candidates[c.candidate], c)).map_err(|e| reason_name(e.reason));
        ctx.score(&mut estimated, picked, gripper, gt, &bin, &scene);

        let gt_candidates: Vec<PoseCandidate> = gt
            .instances
            .iter()
            .map(|g| PoseCandidate {
                model_id: g.obj_id,
                camera_from_model: g.camera_from_model,
                score: g.visib_fract.unwrap_or(1.0),
            })
            .collect();
        let choice = choose_grasp(&gt_candidates, &models, gripper, &scene, &params);
        let picked = choice.as_ref().map(|c| (gt_candidates[c.candidate], c)).map_err(|e| reason_name(e.reason));
        ctx.score(&mut oracle, picked, gripper, gt, &bin, &scene);

        let naive_choice = naive_pick(&candidates, &models, gripper, &base_from_camera);
        let picked = naive_choice.as_ref().map(|(c, p)| (*c, p)).ok_or("no estimate with an upward grasp");
        ctx.score(&mut naive, picked, gripper, gt, &bin, &scene);
        tracing::debug!(frame = k, %what, "scored");
    }
    let report = Report {
        dataset: a.dataset.clone(),
        results: a.results.clone(),
        base_frame: "bin (world) frame of the dataset: base_from_camera = inverse(camera_from_bin)",
        grippers: grippers.iter().map(|(id, g)| (*id, format!("{:?}", g.shape))).collect(),
        strategy: format!("{:?}", a.strategy),
        estimated,
        ground_truth_poses: oracle,
        naive_best_score: naive,
        seconds_per_frame: start.elapsed().as_secs_f64() / frames.len().max(1) as f64,
    };
    if a.json {
        println!("{}", serde_json::to_string_pretty(&report)?);
        return Ok(());
    }
    println!("dataset   {} ({} frames), results {}", a.dataset.display(), frames.len(), a.results.display());
    println!("strategy  {:?}; base frame = bin frame; grippers per part:", a.strategy);
    for (id, g) in &report.grippers {
        println!("  obj {id:>2}: {g}, {} grasps after symmetry expansion", models[id].grasps().len());
    }
    println!();
    println!("| choice | frames | picks | grasp success | precision of picks | wrong pose | GT collision | NoPick |");
    println!("|---|---:|---:|---:|---:|---:|---:|---|");
    for (name, t) in [
        ("zerobp grasp choice on the estimates", &report.estimated),
        ("same choice on the ground-truth poses", &report.ground_truth_poses),
        ("naive: best-scored estimate, first grasp, no checks", &report.naive_best_score),
    ] {
        let collide: usize = t.gt_rejected.values().sum();
        let nopick: Vec<String> = t.no_pick.iter().map(|(k, v)| format!("{k} {v}")).collect();
        println!(
            "| {name} | {} | {} | {:.3} | {} | {} | {collide} | {} |",
            t.frames,
            t.picks,
            t.success_rate(),
            t.precision().map_or("-".into(), |p| format!("{p:.3}")),
            t.wrong_pose,
            if nopick.is_empty() { "-".into() } else { nopick.join(", ") }
        );
    }
    println!();
    for (name, t) in [("estimated", &report.estimated), ("ground truth", &report.ground_truth_poses)] {
        let rejected: Vec<String> = t.gt_rejected.iter().map(|(k, v)| format!("{k} {v}")).collect();
        println!(
            "{name}: {} of {} picks touch the true surface (within 3 mm: a jaw's centre, every probe of a cup's disc); GT re-check failures: {}",
            t.in_contact,
            t.picks,
            if rejected.is_empty() { "none".into() } else { rejected.join(", ") }
        );
    }
    println!("{:.3} s per frame (three choices and their checks)", report.seconds_per_frame);
    Ok(())
}

struct Ctx<'a> {
    models: &'a BTreeMap<u32, PickModel>,
    approaches: &'a BTreeMap<u32, ApproachLimits>,
    obstacles: &'a BTreeMap<u32, Vec<Point3<f64>>>,
    eval: &'a BTreeMap<u32, ObjectModel>,
    params: &'a PickParams,
    threshold: f64,
}

impl Ctx<'_> {
    /// Scores one frame's choice: the candidate picked and the choice, or
    /// why there was none.
    fn score(
        &self,
        t: &mut Tally,
        choice: Result<(PoseCandidate, &PickChoice), &'static str>,
        gripper: &Gripper,
        gt: &ImageGt,
        bin: &BinBox,
        scene: &PickScene<'_>,
    ) {
        t.frames += 1;
        let (cand, c) = match choice {
            Ok(x) => x,
            Err(reason) => {
                *t.no_pick.entry(reason.into()).or_default() += 1;
                return;
            }
        };
        t.picks += 1;
        let Some(model) = self.eval.get(&cand.model_id) else {
            t.wrong_pose += 1;
            return;
        };
        // The judge of the closed-loop cell, on the instances of that part;
        // the other parts' instances are obstacles too.
        let truths: Vec<Rigid3> =
            gt.instances.iter().filter(|g| g.obj_id == cand.model_id).map(|g| g.camera_from_model).collect();
        let other_parts: Vec<Point3<f64>> = gt
            .instances
            .iter()
            .filter(|g| g.obj_id != cand.model_id)
            .filter_map(|g| self.obstacles.get(&g.obj_id).map(|pts| (g, pts)))
            .flat_map(|(g, pts)| pts.iter().map(move |p| g.camera_from_model * p))
            .collect();
        let judge = Judge {
            model,
            surface: &self.obstacles[&cand.model_id],
            contact_surface: self.models[&cand.model_id].points_in_model(),
            threshold: self.threshold,
            contact_m: 0.003,
            params: self.params,
        };
        let opening = self.models.get(&cand.model_id).and_then(|m| m.grasps().get(c.grasp)).and_then(|g| g.opening_m);
        let approach = self.approaches.get(&cand.model_id).copied().unwrap_or_default();
        let truth =
            TrueScene { truths: &truths, other_parts: &other_parts, bin, base_from_camera: scene.base_from_camera };
        let v =
            judge_pick(&judge, &cand.camera_from_model, &c.camera_from_gripper, opening, gripper, &approach, &truth);
        let Some((_, err)) = v.target else {
            t.wrong_pose += 1;
            return;
        };
        if v.in_contact {
            t.in_contact += 1;
        } else {
            tracing::debug!(obj_id = cand.model_id, grasp = %c.grasp_name, "the chosen grasp's centre is off the true surface");
        }
        match v.rejected {
            None => t.successes += 1,
            Some(r) => *t.gt_rejected.entry(rejection_name(r).into()).or_default() += 1,
        }
        tracing::trace!(err_mm = err * 1e3, "chosen estimate");
    }
}

fn rejection_name(r: Rejection) -> &'static str {
    match r {
        Rejection::OutsideBin => "outside bin",
        Rejection::TooTilted => "too tilted",
        Rejection::OutOfReach => "out of reach",
        Rejection::WallCollision => "wall",
        Rejection::NoSurface => "surface not in the depth",
        Rejection::SceneCollision => "other parts",
    }
}

fn reason_name(r: GraspHurdle) -> &'static str {
    match r {
        GraspHurdle::NoCandidates => "no candidates",
        GraspHurdle::NoGrasps => "no grasps",
        GraspHurdle::OutsideBin => "outside bin",
        GraspHurdle::TooTilted => "too tilted",
        GraspHurdle::OutOfReach => "out of reach",
        GraspHurdle::WallCollision => "walls",
        GraspHurdle::NoSurface => "surface not in the depth",
        GraspHurdle::SceneCollision => "collisions",
    }
}

/// The naive baseline: the best-scored candidate and its most preferred
/// grasp for this gripper, with no test at all.
fn naive_pick(
    candidates: &[PoseCandidate],
    models: &BTreeMap<u32, PickModel>,
    gripper: &Gripper,
    base_from_camera: &Rigid3,
) -> Option<(PoseCandidate, PickChoice)> {
    let cand = candidates.iter().max_by(|a, b| a.score.total_cmp(&b.score))?;
    let model = models.get(&cand.model_id)?;
    let (gi, g) = model
        .grasps()
        .iter()
        .enumerate()
        .filter(|(_, g)| g.gripper == gripper.name)
        // The most preferred grasp facing up (a naive picker still grasps
        // from above).
        .filter(|(_, g)| (cand.camera_from_model * g.approach_in_model()).dot(&Vector3::z()) > 0.0)
        .min_by_key(|(_, g)| g.priority)?;
    let camera_from_gripper = cand.camera_from_model * g.model_from_grasp;
    Some((
        *cand,
        PickChoice {
            base_from_gripper: base_from_camera * camera_from_gripper,
            camera_from_gripper,
            candidate: 0,
            model_id: cand.model_id,
            grasp: gi,
            grasp_name: g.name.clone(),
            score: cand.score,
            clearance_m: 0.0,
            height_m: 0.0,
            tilt_rad: 0.0,
            rank: 0.0,
            considered: 1,
            feasible: 1,
            rejections: Default::default(),
        },
    ))
}
