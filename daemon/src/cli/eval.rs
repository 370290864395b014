//! `zerobp eval`: scores a BOP result CSV against the ground truth of a BOP
//! dataset (or of ROBI, read into the same frames).
//!
//! The binary only reads files and prints: matching and scoring are the pure
//! `zerobp_core::metrics::evaluate`, with bop_toolkit's rules (see there),
//! so a number printed here can be reproduced from the same inputs in a test.

use std::path::PathBuf;
use std::time::{Duration, Instant};

use anyhow::{Context, Result, bail};
use clap::Args;
use serde::Serialize;
use zerobp_bop::dataset::{Dataset, FrameRef};
use zerobp_bop::eval::{EvalModels, ModelNaming, estimates, ground_truth, gt_obj_ids, load_eval_models};
use zerobp_bop::results::read_results_csv;
use zerobp_bop::robi::{RobiDataset, RobiSensor};
use zerobp_core::metrics::{EstimateLimit, EvalParams, EvalReport, ObjectModel, evaluate_with_progress};

#[derive(Debug, Args)]
pub struct EvalArgs {
    /// Dataset root: a BOP dataset (holds <split>/ and models/) or, with
    /// --robi, the ROBI root (one folder per object).
    #[arg(long)]
    dataset: PathBuf,
    /// BOP split to score.
    #[arg(long, default_value = "test")]
    split: String,
    /// BOP result CSV: scene_id,im_id,obj_id,score,R,t,time (mm, s).
    #[arg(long)]
    results: PathBuf,
    /// Top-layer targets are instances with at least this visible fraction.
    #[arg(long, default_value_t = EvalParams::default().visib_min)]
    visib_min: f64,
    /// An estimate is correct when its ADD (ADD-S for symmetric parts) is
    /// below this fraction of the part's diameter.
    #[arg(long, default_value_t = EvalParams::default().threshold_frac)]
    threshold: f64,
    /// Estimates per image and object taken into the matching: gt (as many
    /// as there are instances, as BOP), all, or a number.
    #[arg(long, default_value = "gt", value_parser = parse_limit)]
    max_estimates: EstimateLimit,
    /// Directory of the part meshes [default: DATASET/models]: BOP's
    /// obj_XXXXXX.ply with models_info.json, or for ROBI <Object>.stl (the
    /// diameter and symmetries are then derived from the mesh unless a
    /// models_info.json is there).
    #[arg(long)]
    models: Option<PathBuf>,
    /// Read DATASET in the ROBI layout (obj_id 1–7 = Zigzag, Chrome_screw,
    /// Gear, Eye_bolt, Tube_fitting, DIN_connector, DSub_connector;
    /// scene_id = 100 × obj_id + scene number; im_id = view number).
    #[arg(long)]
    robi: bool,
    /// ROBI depth sensor: ensenso or realsense.
    #[arg(long, default_value = "ensenso", requires = "robi")]
    robi_sensor: RobiSensor,
    /// ROBI depth camera file [default: DATASET/cam/<Sensor>_DEPTH.yml]; the
    /// ROBI toolkit's cam/ folder has them.
    #[arg(long, requires = "robi")]
    robi_cam: Option<PathBuf>,
    /// Score every part with ADD-S, symmetric or not: beside the default
    /// run, the gap per part shows how many poses are flips onto a
    /// (near-)symmetric twin rather than wrong placements.
    #[arg(long)]
    add_s_all: bool,
    /// Print JSON instead of text.
    #[arg(long)]
    json: bool,
}

fn parse_limit(s: &str) -> Result<EstimateLimit, String> {
    match s {
        "gt" => Ok(EstimateLimit::GtCount),
        "all" => Ok(EstimateLimit::All),
        n => match n.parse::<usize>() {
            Ok(n) if n > 0 => Ok(EstimateLimit::Top(n)),
            _ => Err(format!("'{n}' is not gt, all or a positive number")),
        },
    }
}

#[derive(Serialize)]
struct ObjectSummary {
    obj_id: u32,
    mesh: PathBuf,
    points: usize,
    diameter_mm: f64,
    error: &'static str,
    symmetries: String,
    /// `models_info.json`, or `derived from the mesh`.
    info: String,
}

#[derive(Serialize)]
struct Output<'a> {
    dataset: &'a PathBuf,
    layout: String,
    results: &'a PathBuf,
    objects: Vec<ObjectSummary>,
    report: &'a EvalReport,
}

pub fn run(a: &EvalArgs) -> Result<()> {
    if !(a.threshold > 0.0 && a.threshold <= 1.0) {
        bail!("--threshold must be a fraction of the diameter in (0, 1], got {}", a.threshold);
    }
    if !(0.0..=1.0).contains(&a.visib_min) {
        bail!("--visib-min must be in [0, 1], got {}", a.visib_min);
    }
    let params = EvalParams { threshold_frac: a.threshold, visib_min: a.visib_min, limit: a.max_estimates };

    let (frames, layout, naming): (Vec<FrameRef>, String, ModelNaming) = if a.robi {
        let ds = RobiDataset::open(&a.dataset, a.robi_sensor, a.robi_cam.as_deref())
            .with_context(|| format!("reading the ROBI dataset {}", a.dataset.display()))?;
        (ds.frames().to_vec(), format!("ROBI, {}", a.robi_sensor.dir_name()), ModelNaming::Robi)
    } else {
        let ds = Dataset::open(&a.dataset, &a.split)
            .with_context(|| format!("reading the BOP dataset {}", a.dataset.display()))?;
        (ds.frames().to_vec(), format!("BOP split {}", a.split), ModelNaming::Bop)
    };
    let images =
        ground_truth(&frames).with_context(|| format!("reading the ground truth of {}", a.dataset.display()))?;

    let results =
        read_results_csv(&a.results).with_context(|| format!("reading the results {}", a.results.display()))?;
    let estimates = estimates(&results, &a.results)?;

    let models_dir = a.models.clone().unwrap_or_else(|| a.dataset.join("models"));
    let obj_ids = gt_obj_ids(&frames);
    let t = Instant::now();
    let mut models = load_eval_models(&models_dir, &obj_ids, naming)
        .with_context(|| format!("loading the part models from {}", models_dir.display()))?;
    let mut objects = summarise(&models);
    if a.add_s_all {
        for (&obj_id, m) in models.models.iter_mut() {
            *m = ObjectModel::try_new(obj_id, m.points().to_vec(), m.diameter_m(), true)?;
        }
        for o in &mut objects {
            o.error = "ADD-S (--add-s-all)";
        }
    }
    for o in &objects {
        if o.info.starts_with("derived") {
            tracing::info!(obj_id = o.obj_id, symmetries = %o.symmetries, "no models_info.json: diameter {:.2} mm and symmetries derived from {}", o.diameter_mm, o.mesh.display());
        }
    }
    for o in models.objects.values() {
        if (o.diameter_m - o.mesh_diameter_m).abs() > 0.02 * o.diameter_m {
            tracing::warn!(
                obj_id = o.obj_id,
                "models_info.json gives a diameter of {:.2} mm but the mesh {} measures {:.2} mm: check its units",
                o.diameter_m * 1e3,
                o.mesh_path.display(),
                o.mesh_diameter_m * 1e3
            );
        }
    }
    tracing::debug!(seconds = t.elapsed().as_secs_f64(), "models loaded");

    let start = Instant::now();
    let mut last = start;
    let report = evaluate_with_progress(&images, &estimates, &models.models, &params, &mut |done, total| {
        if last.elapsed() >= Duration::from_secs(2) {
            last = Instant::now();
            eprintln!("eval: {done}/{total} images ({:.0} s)", start.elapsed().as_secs_f64());
        }
    })
    .with_context(|| format!("scoring {} against {}", a.results.display(), a.dataset.display()))?;

    if report.estimates_unknown_image > 0 {
        tracing::warn!(
            "{} of {} estimates are for images the dataset does not have (check scene_id/im_id{})",
            report.estimates_unknown_image,
            report.estimates,
            if a.robi { "; ROBI scene_id = 100 × obj_id + scene number" } else { "" }
        );
    }
    if a.json {
        let out = Output { dataset: &a.dataset, layout, results: &a.results, objects, report: &report };
        println!("{}", serde_json::to_string_pretty(&out)?);
    } else {
        print!("{}", text(a, &layout, &objects, &report));
    }
    Ok(())
}

fn summarise(models: &EvalModels) -> Vec<ObjectSummary> {
    models
        .objects
        .values()
        .map(|o| ObjectSummary {
            obj_id: o.obj_id,
            mesh: o.mesh_path.clone(),
            points: o.points,
            diameter_mm: o.diameter_m * 1e3,
            error: if o.symmetries.is_asymmetric() { "ADD" } else { "ADD-S" },
            symmetries: o.symmetries.summary(),
            info: match &o.info_from {
                Some(p) => p.display().to_string(),
                None => "derived from the mesh".into(),
            },
        })
        .collect()
}

fn fraction(v: Option<f64>) -> String {
    v.map_or_else(|| "–".into(), |v| format!("{v:.3}"))
}

fn text(a: &EvalArgs, layout: &str, objects: &[ObjectSummary], r: &EvalReport) -> String {
    let limit = match r.params.limit {
        EstimateLimit::GtCount => "as many as instances".to_owned(),
        EstimateLimit::All => "all".to_owned(),
        EstimateLimit::Top(n) => format!("the top {n}"),
    };
    let mut s = format!(
        "dataset   {} ({layout})\nresults   {}\ncriterion ADD(-S) < {} × diameter; top layer: visib_fract ≥ {}; estimates per image and object: {limit}\n\n",
        a.dataset.display(),
        a.results.display(),
        r.params.threshold_frac,
        r.params.visib_min,
    );
    s += "| obj_id | error | diameter mm | targets | AR top-layer | instances | AR all |\n";
    s += "|---:|:---|---:|---:|---:|---:|---:|\n";
    for o in &r.objects {
        let (error, diameter) = objects
            .iter()
            .find(|x| x.obj_id == o.obj_id)
            .map_or(("?", String::new()), |x| (x.error, format!("{:.1}", x.diameter_mm)));
        s += &format!(
            "| {} | {error} | {diameter} | {} | {} | {} | {} |\n",
            o.obj_id,
            o.targets_top,
            fraction(o.recall_top),
            o.instances,
            fraction(o.recall_all)
        );
    }
    let targets: usize = r.objects.iter().map(|o| o.targets_top).sum();
    let instances: usize = r.objects.iter().map(|o| o.instances).sum();
    s += &format!("| mean | | | | {} | | {} |\n", fraction(r.mean_recall_top), fraction(r.mean_recall_all));
    s += &format!(
        "| pooled | | | {targets} | {} | {instances} | {} |\n\n",
        fraction(r.overall_recall_top),
        fraction(r.overall_recall_all)
    );
    s += &format!(
        "pick precision  {} ({} of {} images with estimates: the top-scored estimate is correct)\n",
        fraction(r.pick_precision),
        r.picks_correct,
        r.images_with_estimates
    );
    if r.pick_curve.iter().any(|p| p.images_picked > 0) {
        s += "\npick only when the top estimate scores at least:\n\n| score ≥ | images picked | correct | precision | coverage |\n|---:|---:|---:|---:|---:|\n";
        for p in &r.pick_curve {
            s += &format!(
                "| {:.1} | {} | {} | {} | {} |\n",
                p.threshold,
                p.images_picked,
                p.picks_correct,
                fraction(p.precision),
                fraction(p.coverage)
            );
        }
        s += "\n";
    }
    s += &match r.mean_time_per_image_s {
        Some(t) => format!(
            "mean time       {t:.3} s per image ({} of {} images with estimates give a time)\n",
            r.images_timed, r.images_with_estimates
        ),
        None => "mean time       unknown (no estimate gives a time)\n".to_owned(),
    };
    s += &format!(
        "images {} · estimates {}: {} matched, {} unmatched, {} over the per-object limit, {} for images not in the dataset\n",
        r.images,
        r.estimates,
        r.estimates_matched,
        r.estimates_unmatched,
        r.estimates_over_limit,
        r.estimates_unknown_image
    );
    if r.images_time_inconsistent > 0 {
        s += &format!(
            "note: in {} images the estimates disagree on the time (BOP wants one per image); the largest was used\n",
            r.images_time_inconsistent
        );
    }
    if r.instances_without_visibility > 0 {
        s += &format!(
            "note: {} instances have no visib_fract (no scene_gt_info.json, or ROBI): they count only in AR all\n",
            r.instances_without_visibility
        );
    }
    s
}
