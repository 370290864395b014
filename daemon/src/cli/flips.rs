//! `zerobp flips`: where a result CSV's poses are flips onto a
//! near-symmetric twin, and why the twin judge kept them.
//!
//! A flip is a top-layer target of an asymmetric part (models_info.json,
//! as `zerobp eval` reads it) that no estimate of its image places within
//! ADD < threshold × d while one places it within ADD-S, both on the
//! points `zerobp eval` scores (the targets `--add-s-all` forgives). For each, on
//! the target's ground-truth visible mask (the segment a perfect
//! segmentation would give) and the frame's depth, it prints how far the
//! flip is turned, whether one of the part's cached twins turns it back,
//! how the twin judge sees the estimate against the truth (the agreement
//! of each and the pixels that tell them apart), and whether the judge
//! itself, started from the estimate on that mask, comes to the truth,
//! and whether the estimate settled on its own footprint does
//! (`twins.footprint_band_frac` of `--params`).
//! That separates the causes: a twin the cache lacks, a view that cannot
//! tell the two apart, a judge that weighs the evidence wrongly, or a
//! segment that misled it. A diagnostic; it changes nothing.

use std::collections::BTreeMap;
use std::path::PathBuf;

use anyhow::{Context, Result};
use clap::Args;
use nalgebra::Point3;
use zerobp_bop::dataset::{Dataset, model_path};
use zerobp_bop::eval::{ModelNaming, gt_obj_ids, load_eval_models};
use zerobp_bop::frames::load_frame;
use zerobp_bop::results::read_results_csv;
use zerobp_core::geometry::transform::{Rigid3, rotation_error, translation_error};
use zerobp_core::metrics::{EvalParams, ObjectModel};
use zerobp_pipeline::passes::{judge_pair, resolve_near_symmetry, settle_on_footprint};
use zerobp_pipeline::{PartModel, PipelineParams};

use crate::parts::part_from_mesh;

#[derive(Debug, Args)]
pub struct FlipsArgs {
    /// BOP dataset with ground truth and visible masks.
    #[arg(long)]
    dataset: PathBuf,
    #[arg(long, default_value = "test")]
    split: String,
    /// BOP result CSV.
    #[arg(long)]
    results: PathBuf,
    /// Top-layer targets: at least this visible fraction (as `zerobp eval`).
    #[arg(long, default_value_t = EvalParams::default().visib_min)]
    visib_min: f64,
    /// Correct below this fraction of the diameter (as `zerobp eval`).
    #[arg(long, default_value_t = EvalParams::default().threshold_frac)]
    threshold: f64,
    /// The method's tunables (TOML), as `estimate --params`.
    #[arg(long)]
    params: Option<PathBuf>,
}

/// Per part: flips, and how many of them each cause explains.
#[derive(Debug, Default)]
struct Tally {
    targets: usize,
    flips: usize,
    twin_cached: usize,
    truth_agrees_better: usize,
    evidence_for_truth: usize,
    resolved_to_truth: usize,
    settled_to_truth: usize,
}

pub fn run(a: &FlipsArgs) -> Result<()> {
    let params = match &a.params {
        Some(p) => crate::parts::read_pipeline_params(p)?,
        None => PipelineParams::default(),
    };
    let ds = Dataset::open(&a.dataset, &a.split)?;
    let results = read_results_csv(&a.results)?;
    let mut by_image: BTreeMap<(u32, u32, u32), Vec<(f64, Rigid3)>> = BTreeMap::new();
    for e in &results {
        let pose =
            e.camera_from_model().with_context(|| format!("{}: a pose is not a rotation", a.results.display()))?;
        by_image.entry((e.scene_id, e.im_id, e.obj_id)).or_default().push((e.score, pose));
    }
    for v in by_image.values_mut() {
        v.sort_by(|x, y| y.0.total_cmp(&x.0));
    }
    // Which parts are symmetric, and their diameters, as `zerobp eval`
    // reads them (models_info.json).
    let eval_models = load_eval_models(&a.dataset.join("models"), &gt_obj_ids(ds.frames()), ModelNaming::Bop)?;
    // Per part: the pipeline's model (the twin judge's), and the part scored
    // with ADD-S as `zerobp eval --add-s-all` scores it.
    let mut models: BTreeMap<u32, (PartModel, ObjectModel)> = BTreeMap::new();
    let mut tally: BTreeMap<u32, Tally> = BTreeMap::new();
    println!(
        "| scene | image | obj | inst | turned ° | nearest twin ° / mm | agreement est / truth | pixels for est / truth | judge on the true mask | settled on its footprint |"
    );
    println!("|---:|---:|---:|---:|---:|---:|---:|---:|---|---|");
    for f in ds.frames() {
        let mut df = None;
        for (k, g) in f.gt.iter().enumerate() {
            let visib = f.gt_info.get(k).map_or(1.0, |i| i.visib_fract);
            if visib < a.visib_min {
                continue;
            }
            let Some(truth) = g.camera_from_model() else { continue };
            let Some(judged_by) = eval_models.models.get(&g.obj_id) else { continue };
            if judged_by.is_symmetric() {
                continue;
            }
            if let std::collections::btree_map::Entry::Vacant(slot) = models.entry(g.obj_id) {
                let part = part_from_mesh(&model_path(&a.dataset, g.obj_id), &params, None)?;
                let adds = ObjectModel::try_new(g.obj_id, judged_by.points().to_vec(), judged_by.diameter_m(), true)?;
                slot.insert((part, adds));
            }
            let (model, adds) = &models[&g.obj_id];
            let t = tally.entry(g.obj_id).or_default();
            t.targets += 1;
            let n_gt = f.gt.iter().filter(|h| h.obj_id == g.obj_id).count();
            let ests: Vec<Rigid3> = by_image
                .get(&(f.scene_id, f.im_id, g.obj_id))
                .map(|v| v.iter().take(n_gt).map(|e| e.1).collect())
                .unwrap_or_default();
            let limit = a.threshold * judged_by.diameter_m();
            let correct = |p: &Rigid3| judged_by.error_below(p, &truth, limit).is_some();
            if ests.iter().any(correct) {
                continue;
            }
            let flip = ests
                .iter()
                .filter_map(|e| adds.error_below(e, &truth, limit).map(|d| (d, *e)))
                .min_by(|x, y| x.0.total_cmp(&y.0));
            let Some((_, est)) = flip else { continue };
            t.flips += 1;
            if df.is_none() {
                df = Some(load_frame(&ds, f)?.0);
            }
            let depth = df.as_ref().expect("loaded");
            let mask = ds.read_mask(&f.mask_visib_paths[k])?;
            let points: Vec<Point3<f64>> = mask
                .pixels
                .iter()
                .enumerate()
                .filter(|(_, p)| **p != 0)
                .filter_map(|(i, _)| depth.point_at(i))
                .collect();
            let twin = model
                .near_symmetries
                .iter()
                .map(|s| (rotation_error(&(est * s), &truth), translation_error(&(est * s), &truth)))
                .min_by(|x, y| x.0.total_cmp(&y.0));
            if twin.is_some_and(|(r, _)| r.to_degrees() < 10.0) {
                t.twin_cached += 1;
            }
            let pj = judge_pair(depth, &points, model, &est, &truth, &params);
            if pj.other_agreement > pj.pose_agreement {
                t.truth_agrees_better += 1;
            }
            if pj.evidence.for_twin > pj.evidence.for_pose {
                t.evidence_for_truth += 1;
            }
            let resolved = resolve_near_symmetry(depth, &points, model, est, &params);
            let fixed = correct(&resolved);
            if fixed {
                t.resolved_to_truth += 1;
            }
            let settled = settle_on_footprint(depth, model, est, &params);
            let settles = correct(&settled);
            if settles {
                t.settled_to_truth += 1;
            }
            println!(
                "| {} | {} | {} | {k} | {:.0} | {} | {:.3} / {:.3} | {} / {} | {} | {} |",
                f.scene_id,
                f.im_id,
                g.obj_id,
                rotation_error(&est, &truth).to_degrees(),
                twin.map_or("no twins".into(), |(r, d)| format!("{:.0} / {:.1}", r.to_degrees(), d * 1e3)),
                pj.pose_agreement,
                pj.other_agreement,
                pj.evidence.for_pose,
                pj.evidence.for_twin,
                if fixed { "the truth" } else { "stays" },
                if settles { "the truth" } else { "stays" },
            );
        }
    }
    println!();
    println!(
        "| obj | top-layer targets | flips | a cached twin within 10° | truth agrees better | more pixels for the truth | judge on the true mask finds the truth | settled on its footprint: the truth |"
    );
    println!("|---:|---:|---:|---:|---:|---:|---:|---:|");
    for (id, t) in &tally {
        println!(
            "| {id} | {} | {} | {} | {} | {} | {} | {} |",
            t.targets,
            t.flips,
            t.twin_cached,
            t.truth_agrees_better,
            t.evidence_for_truth,
            t.resolved_to_truth,
            t.settled_to_truth
        );
    }
    Ok(())
}
