//! `zerobp estimate`: the zero-shot pose pipeline on the frames of a BOP
//! dataset — bin, segmentation, PAC registration (handcrafted FPFH backend),
//! verification — writing a BOP result CSV and overlay pictures.
//!
//! The objects to look for in a frame are `--obj-id N`, else those of the
//! dataset's `test_targets*.json` (BOP's target lists), else those of the
//! scene's ground truth (the synthetic bins `zerobp synth` writes): a
//! recording of one's own needs no ground truth, only `scene_camera.json`
//! and its depth images. Ground truth is read only for `--oracle-segments`.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::{Context, Result};
use clap::Args;
use zerobp_bop::dataset::{Dataset, FrameRef, find_test_targets, model_path, read_test_targets};
use zerobp_bop::frames::{load_frame, read_depth_files, recorded_bin};
use zerobp_bop::results::{PoseEstimate, write_results_csv};
use zerobp_core::frame::bin::BinPrior;
use zerobp_core::frame::depth::DepthFrame;
use zerobp_core::frame::segment::Segment;
use zerobp_core::geometry::transform::Rigid3;
use zerobp_pipeline::{PartModel, PipelineParams, register_segments, segment_frame};

use crate::parts::part_from_mesh;

#[derive(Debug, Args)]
pub struct EstimateArgs {
    /// BOP dataset directory (its models/ hold the CAD models).
    #[arg(long, required_unless_present_any = ["depth", "print_params"], conflicts_with = "depth")]
    scene: Option<PathBuf>,
    /// Single-frame mode: a 16-bit depth PNG (value × depth_scale = mm)…
    #[arg(long, requires_all = ["intrinsics", "cad"])]
    depth: Option<PathBuf>,
    /// …its intrinsics, as BOP's camera.json: {"fx","fy","cx","cy","depth_scale"}…
    #[arg(long)]
    intrinsics: Option<PathBuf>,
    /// …and the part's CAD mesh (STL, PLY or OBJ, mm).
    #[arg(long)]
    cad: Option<PathBuf>,
    /// The object to look for. With --scene: the part models/obj_N.ply, in
    /// every frame (default: the objects of the dataset's
    /// test_targets*.json, else of its scene_gt.json). Single-frame mode:
    /// the obj_id written to the result CSV (default 1).
    #[arg(long)]
    obj_id: Option<u32>,
    #[arg(long, default_value = "test")]
    split: String,
    /// Result CSV (BOP format).
    #[arg(long, required_unless_present = "print_params")]
    out: Option<PathBuf>,
    /// Use the bin box the dataset records instead of detecting it.
    #[arg(long)]
    calibrated_bin: bool,
    /// With --calibrated-bin: check each frame's floor and walls against the
    /// recorded box first, as the daemon does a configured `[bin.box]`, with
    /// this tolerance (mm); a frame that fails is a NoPick(BinNotFound).
    #[arg(long, requires = "calibrated_bin", value_name = "MM")]
    check_bin: Option<f64>,
    /// Switch off the position-aware reweighting (the paper's ablation).
    #[arg(long)]
    no_position_aware: bool,
    /// Register at most this many segments per frame (largest first;
    /// default: `budget.max_instances`).
    #[arg(long)]
    max_instances: Option<usize>,
    /// Second-pass registrations per frame: segments merged with the
    /// fragments a first-pass pose explains, and what a pose leaves of its
    /// segment (0 = first pass only; default: `budget.max_second_pass`).
    #[arg(long)]
    max_second_pass: Option<usize>,
    /// Registration threads (default: one per core).
    #[arg(long)]
    threads: Option<usize>,
    /// Only the first N frames.
    #[arg(long)]
    limit: Option<usize>,
    /// Diagnostic: register the ground-truth visible masks (instances at
    /// least 10 % visible) instead of the segments, to measure the
    /// registration alone, without segmentation errors. Never a result to
    /// quote as the pipeline's. Needs the scenes' ground truth.
    #[arg(long)]
    oracle_segments: bool,
    /// Only these scenes (comma-separated ids).
    #[arg(long, value_delimiter = ',')]
    scenes: Vec<u32>,
    /// Write one overlay PNG per frame into this folder.
    #[arg(long)]
    overlay_dir: Option<PathBuf>,
    /// Write each registered segment as an ASCII PLY point cloud (camera
    /// frame, mm) named SCENE_IMAGE_OBJ_K.ply, so peer methods can be run
    /// on exactly the same instance clouds.
    #[arg(long)]
    export_segments: Option<PathBuf>,
    #[command(flatten)]
    learned: crate::cli::backend::BackendArgs,
    /// The method's tunables (TOML, any subset of `--print-params`);
    /// options given on the command line override the file.
    #[arg(long)]
    params: Option<PathBuf>,
    /// Print every tunable with its value (defaults, then --params and the
    /// options) as TOML, and exit.
    #[arg(long)]
    print_params: bool,
}

impl EstimateArgs {
    /// The tunables: defaults, then `--params`, then the options.
    fn pipeline_params(&self) -> Result<PipelineParams> {
        let mut p = match &self.params {
            Some(path) => crate::parts::read_pipeline_params(path)?,
            None => PipelineParams::default(),
        };
        if self.no_position_aware {
            p.pac.position_aware = false;
        }
        if let Some(n) = self.max_instances {
            p.budget.max_instances = n;
        }
        if let Some(n) = self.max_second_pass {
            p.budget.max_second_pass = n;
        }
        p.budget.threads = self.threads.unwrap_or_else(crate::paths::default_threads).max(1);
        Ok(p)
    }

    fn out(&self) -> Result<&Path> {
        self.out.as_deref().context("--out FILE is required")
    }
}

/// Writes the first-pass segments (the largest `max_instances`) as PLY
/// point clouds in millimetres, camera frame: `PREFIX_K.ply`.
fn export_segments(dir: &Path, prefix: &str, df: &DepthFrame, segs: &[Segment], params: &PipelineParams) -> Result<()> {
    std::fs::create_dir_all(dir).with_context(|| format!("cannot create {}", dir.display()))?;
    for (k, s) in segs.iter().take(params.budget.max_instances).enumerate() {
        let mm: Vec<[f32; 3]> = s
            .pixels
            .iter()
            .filter_map(|&i| df.point_at(i as usize))
            .map(|p| [(p.x * 1000.0) as f32, (p.y * 1000.0) as f32, (p.z * 1000.0) as f32])
            .collect();
        let path = dir.join(format!("{prefix}_{k:03}.ply"));
        let bytes = zerobp_cad::load::point_cloud_ply(&mm).with_context(|| format!("encoding {}", path.display()))?;
        zerobp_cad::store::write_atomic(&path, &bytes).with_context(|| format!("cannot write {}", path.display()))?;
    }
    Ok(())
}

/// Registers a frame's segments (exporting them first when asked).
fn register_frame(
    df: &DepthFrame,
    segs: &[Segment],
    model: &PartModel,
    params: &PipelineParams,
    a: &EstimateArgs,
    export_prefix: &str,
) -> Result<(Vec<(Rigid3, f64)>, usize)> {
    if let Some(dir) = &a.export_segments {
        export_segments(dir, export_prefix, df, segs, params)?;
    }
    let r = register_segments(df, segs, model, params, &|| false);
    Ok((r.candidates.into_iter().map(|c| (c.camera_from_model, c.score)).collect(), r.registrations))
}

/// Where the objects to look for in each frame come from.
#[derive(Debug, PartialEq)]
enum Targets {
    /// `--obj-id N`: that object in every frame.
    One(u32),
    /// BOP's target list: the objects per (scene, image); frames it does
    /// not list are skipped.
    Listed { path: PathBuf, by_frame: BTreeMap<(u32, u32), Vec<u32>> },
    /// The objects of each frame's ground truth (synthetic bins).
    GroundTruth,
}

impl Targets {
    /// `--obj-id`, else `test_targets*.json` in the dataset root, else the
    /// ground truth if every scene has it; else an error saying what to add.
    fn resolve(obj_id: Option<u32>, ds: &Dataset) -> Result<Targets> {
        if let Some(id) = obj_id {
            return Ok(Targets::One(id));
        }
        let root = ds.root();
        if let Some(path) = find_test_targets(root)? {
            let mut by_frame: BTreeMap<(u32, u32), Vec<u32>> = BTreeMap::new();
            for t in read_test_targets(&path)? {
                by_frame.entry((t.scene_id, t.im_id)).or_default().push(t.obj_id);
            }
            for ids in by_frame.values_mut() {
                ids.sort_unstable();
                ids.dedup();
            }
            return Ok(Targets::Listed { path, by_frame });
        }
        match ds.scenes_without_gt().first() {
            None => Ok(Targets::GroundTruth),
            Some(&scene) => anyhow::bail!(
                "{}: no objects to look for: the dataset has no test_targets*.json and {} is missing. \
                 Give --obj-id N (the part {}), or list the objects per image in {} as BOP does: \
                 [{{\"scene_id\": {scene}, \"im_id\": 0, \"obj_id\": N, \"inst_count\": 1}}, …]",
                root.display(),
                ds.scene_gt_path(scene).display(),
                root.join("models").join("obj_NNNNNN.ply").display(),
                root.join("test_targets_bop19.json").display()
            ),
        }
    }

    /// The objects to look for in `f`, sorted.
    fn of(&self, f: &FrameRef) -> Vec<u32> {
        match self {
            Targets::One(id) => vec![*id],
            Targets::Listed { by_frame, .. } => by_frame.get(&(f.scene_id, f.im_id)).cloned().unwrap_or_default(),
            Targets::GroundTruth => {
                let mut ids: Vec<u32> = f.gt.iter().map(|g| g.obj_id).collect();
                ids.sort_unstable();
                ids.dedup();
                ids
            }
        }
    }
}

/// Single-frame mode: one depth PNG, its intrinsics, one CAD part.
fn run_single(a: &EstimateArgs, depth: &Path, params: &PipelineParams) -> Result<()> {
    let (Some(intr_path), Some(cad)) = (&a.intrinsics, &a.cad) else {
        anyhow::bail!("--depth needs --intrinsics FILE and --cad MESH");
    };
    let out = a.out()?;
    let df = read_depth_files(depth, intr_path)?;
    let model = part_from_mesh(cad, params, a.learned.graphs()?.as_ref())?;
    let boundary = a.learned.boundary_net()?;
    let t = Instant::now();
    let what = depth.display().to_string();
    let (_, segs) = segment_frame(
        &df,
        &BinPrior::Detect,
        Some(model.diameter_m),
        params,
        crate::cli::backend::as_source(&boundary),
    )
    .with_context(|| format!("bin of {what}"))?;
    let obj_id = a.obj_id.unwrap_or(1);
    let (poses, _) = register_frame(&df, &segs, &model, params, a, &format!("000000_000000_{obj_id:06}"))?;
    let dt = t.elapsed().as_secs_f64();
    let results: Vec<PoseEstimate> =
        poses.iter().map(|(p, s)| PoseEstimate::from_camera_from_model(0, 0, obj_id, *s, p, dt)).collect();
    write_results_csv(out, &results)?;
    if let Some(dir) = &a.overlay_dir {
        std::fs::create_dir_all(dir).with_context(|| format!("cannot create {}", dir.display()))?;
        let models = BTreeMap::from([(obj_id, model)]);
        let est: Vec<(u32, Rigid3, f64)> = poses.iter().map(|(p, s)| (obj_id, *p, *s)).collect();
        let path = dir.join("000000_000000.png");
        overlay(&df, &est, &models).save(&path).with_context(|| format!("cannot write {}", path.display()))?;
    }
    eprintln!("{} poses from {} segments in {dt:.2} s, written to {}", results.len(), segs.len(), out.display());
    Ok(())
}

pub fn run(a: &EstimateArgs) -> Result<()> {
    let params = a.pipeline_params()?;
    if a.print_params {
        print!("{}", toml::to_string(&params).context("printing the parameters")?);
        return Ok(());
    }
    if let Some(depth) = &a.depth {
        return run_single(a, depth, &params);
    }
    let Some(root) = &a.scene else {
        anyhow::bail!("give --scene DATASET or --depth PNG --intrinsics FILE --cad MESH")
    };
    let out = a.out()?;
    // Ground truth is not needed to estimate (a recording has none).
    let ds = Dataset::open_recording(root, &a.split)?;
    if a.oracle_segments
        && let Some(&scene) = ds.scenes_without_gt().first()
    {
        anyhow::bail!(
            "--oracle-segments registers the ground-truth masks, but {} is missing: the diagnostic needs a \
             dataset with ground truth (zerobp synth writes one); leave the option out to estimate",
            ds.scene_gt_path(scene).display()
        );
    }
    let targets = Targets::resolve(a.obj_id, &ds)?;
    let chosen: Vec<&FrameRef> =
        ds.frames().iter().filter(|f| a.scenes.is_empty() || a.scenes.contains(&f.scene_id)).collect();
    let frames: Vec<&FrameRef> = match &targets {
        Targets::Listed { path, .. } => {
            let listed: Vec<&FrameRef> = chosen.iter().copied().filter(|f| !targets.of(f).is_empty()).collect();
            anyhow::ensure!(
                !listed.is_empty(),
                "{} lists none of the {} frames of {} (its scene_id / im_id must match the scene folders and \
                 scene_camera.json)",
                path.display(),
                chosen.len(),
                root.join(&a.split).display()
            );
            eprintln!("objects from {}: {} of {} frames listed", path.display(), listed.len(), chosen.len());
            listed
        }
        _ => chosen,
    };
    let frames: Vec<&FrameRef> = frames.into_iter().take(a.limit.unwrap_or(usize::MAX)).collect();
    let learned = a.learned.graphs()?;
    let boundary = a.learned.boundary_net()?;
    let mut models: BTreeMap<u32, PartModel> = BTreeMap::new();
    let mut results = Vec::new();
    let (mut total_s, mut instances) = (0.0, 0usize);
    for (n, f) in frames.iter().enumerate() {
        let obj_ids = targets.of(f);
        for &id in &obj_ids {
            if let std::collections::btree_map::Entry::Vacant(slot) = models.entry(id) {
                slot.insert(part_from_mesh(&model_path(root, id), &params, learned.as_ref())?);
            }
        }
        let prior = match (a.calibrated_bin, a.check_bin) {
            (true, Some(mm)) => BinPrior::Configured { bin: recorded_bin(root, &a.split, f)?, tolerance_m: mm / 1e3 },
            (true, None) => BinPrior::Calibrated(recorded_bin(root, &a.split, f)?),
            (false, _) => BinPrior::Detect,
        };
        let t = Instant::now();
        let mut frame_estimates: Vec<(u32, Rigid3, f64)> = Vec::new();
        let mut depth_for_overlay: Option<DepthFrame> = None;
        let frame_depth = load_frame(&ds, f);
        for &obj_id in &obj_ids {
            let model = &models[&obj_id];
            // Decoded once per frame; each part only re-runs bin and segmentation.
            let loaded = match &frame_depth {
                Ok((df, what)) => segment_frame(
                    df,
                    &prior,
                    Some(model.diameter_m),
                    &params,
                    crate::cli::backend::as_source(&boundary),
                )
                .map(|(_, segs)| (df.clone(), segs))
                .with_context(|| format!("bin of {what}")),
                Err(e) => Err(anyhow::anyhow!("{e}")),
            };
            let (df, segs) = match loaded {
                Ok(r) => r,
                Err(e) => {
                    eprintln!("[{}/{}] scene {} image {}: NoPick: {e:#}", n + 1, frames.len(), f.scene_id, f.im_id);
                    continue;
                }
            };
            let segs = if a.oracle_segments { oracle_segments(&ds, f, obj_id, &df)? } else { segs };
            let prefix = format!("{:06}_{:06}_{:06}", f.scene_id, f.im_id, obj_id);
            let (poses, registered) = register_frame(&df, &segs, model, &params, a, &prefix)?;
            instances += registered;
            frame_estimates.extend(poses.into_iter().map(|(p, s)| (obj_id, p, s)));
            depth_for_overlay.get_or_insert(df);
        }
        let dt = t.elapsed().as_secs_f64();
        total_s += dt;
        for (obj_id, pose, score) in &frame_estimates {
            results.push(PoseEstimate::from_camera_from_model(f.scene_id, f.im_id, *obj_id, *score, pose, dt));
        }
        if let (Some(dir), Some(df)) = (&a.overlay_dir, &depth_for_overlay) {
            std::fs::create_dir_all(dir).with_context(|| format!("cannot create {}", dir.display()))?;
            let path = dir.join(format!("{:06}_{:06}.png", f.scene_id, f.im_id));
            overlay(df, &frame_estimates, &models)
                .save(&path)
                .with_context(|| format!("cannot write {}", path.display()))?;
        }
        eprintln!(
            "[{}/{}] scene {} image {}: {} poses, best score {:.2}, {:.2} s",
            n + 1,
            frames.len(),
            f.scene_id,
            f.im_id,
            frame_estimates.len(),
            frame_estimates.iter().map(|e| e.2).fold(0.0, f64::max),
            dt
        );
    }
    write_results_csv(out, &results)?;
    eprintln!(
        "wrote {} estimates for {} frames to {} ({:.2} s per frame, {:.0} ms per registered instance)",
        results.len(),
        frames.len(),
        out.display(),
        total_s / frames.len().max(1) as f64,
        total_s / instances.max(1) as f64 * 1e3
    );
    Ok(())
}

/// The frame's ground-truth visible masks of `obj_id` as segments, largest
/// first (`--oracle-segments`).
fn oracle_segments(ds: &Dataset, f: &FrameRef, obj_id: u32, df: &DepthFrame) -> Result<Vec<Segment>> {
    let mut out = Vec::new();
    for (k, g) in f.gt.iter().enumerate() {
        let visib = f.gt_info.get(k).map_or(1.0, |i| i.visib_fract);
        if g.obj_id != obj_id || visib < 0.1 {
            continue;
        }
        let m = ds.read_mask(&f.mask_visib_paths[k])?;
        let pixels: Vec<u32> = m
            .pixels
            .iter()
            .enumerate()
            .filter(|&(i, p)| *p != 0 && df.point_at(i).is_some())
            .map(|(i, _)| i as u32)
            .collect();
        if pixels.len() >= 50 {
            out.push(Segment::from_pixels(df, pixels));
        }
    }
    out.sort_by_key(|s| std::cmp::Reverse(s.pixels.len()));
    Ok(out)
}

fn overlay(df: &DepthFrame, estimates: &[(u32, Rigid3, f64)], models: &BTreeMap<u32, PartModel>) -> image::RgbImage {
    let drawn: Vec<(&PartModel, Rigid3, f64)> =
        estimates.iter().filter_map(|(id, p, s)| models.get(id).map(|m| (m, *p, *s))).collect();
    crate::overlay::overlay(df, &drawn, None, None)
}
