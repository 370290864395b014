//! The learned rows of `zerobp bench`: per-instance registration latency of
//! the learned backend (fp32, static int8 and dynamic int8 graphs) against
//! the handcrafted FPFH backend on the same synthetic partial views, timed
//! interleaved in this process (fp32, int8, dyn8, FPFH, fp32, …) so the
//! ratios are comparable on a noisy machine. Skipped with a line saying why
//! when ONNX Runtime or the exported network is missing.

use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::Instant;

use anyhow::{Context, Result};
use nalgebra::Vector3;
use zerobp_cad::load::{Units, load_mesh};
use zerobp_cad::store::{PrepareParams, prepare_body};
use zerobp_core::geometry::transform::Rigid3;
use zerobp_core::metrics::add;
use zerobp_core::registration::pac::{FpfhBackend, PacModel, PacParams, register};
use zerobp_learned::{LearnedModel, LearnedParams, PacGraphs, Precision, SessionOptions};

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    v.get(v.len() / 2).copied().unwrap_or(f64::NAN)
}

/// Prints the latency table; `parts` are mesh files (mm).
pub fn run(parts: &[PathBuf], reps: usize, manifest: &Path, ort_lib: Option<&Path>) -> Result<()> {
    let options = SessionOptions::default();
    let open = |p| PacGraphs::open(manifest, p, ort_lib, &options);
    let (fp32, int8, dyn8) = match (open(Precision::Fp32), open(Precision::Int8), open(Precision::Dyn8)) {
        (Ok(a), Ok(b), Ok(c)) => (Arc::new(a), Arc::new(b), Arc::new(c)),
        (Err(e), _, _) | (_, Err(e), _) | (_, _, Err(e)) => {
            println!("\nlearned backend rows skipped: {e}");
            return Ok(());
        }
    };
    let poses = [
        Rigid3::new(Vector3::new(0.01, -0.02, 0.6), Vector3::new(0.3, 2.0, -0.4)),
        Rigid3::new(Vector3::new(-0.05, 0.0, 0.7), Vector3::new(-1.2, 0.2, 0.9)),
        Rigid3::new(Vector3::new(0.0, 0.03, 0.65), Vector3::new(2.5, -0.5, 0.1)),
    ];
    let params = PacParams::default();
    let lp = LearnedParams::default();
    println!();
    println!(
        "| instance | points | FPFH | learned fp32 | learned int8 | learned dyn8 | FPFH / fp32 | FPFH / int8 | FPFH / dyn8 | fp32 / int8 | fp32 / dyn8 | ADD<0.1d fpfh/fp32/int8/dyn8 |"
    );
    println!("|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---|");
    let mut stages: Vec<(&str, zerobp_learned::register::Timings)> = Vec::new();
    for part in parts {
        let mesh = load_mesh(part, Units::Millimetres)?.mesh;
        let body = prepare_body(&mesh, &PrepareParams::default()).context("preparing the bench part")?;
        let d = body.diameter_m;
        let fpfh_model = PacModel::new(&body.samples.points, &body.samples.normals, d, &FpfhBackend, &params)?;
        // The model side at each precision, timed.
        let model_at = |graphs: &PacGraphs| -> Result<(LearnedModel, f64)> {
            let t = Instant::now();
            let m = LearnedModel::new(graphs, &body.samples.points, &body.samples.normals, d, &lp)?;
            Ok((m, t.elapsed().as_secs_f64()))
        };
        let (m32, model_fp32_s) = model_at(&fp32)?;
        let (m8, model_int8_s) = model_at(&int8)?;
        let (md8, model_dyn8_s) = model_at(&dyn8)?;
        let name = part.file_stem().map(|s| s.to_string_lossy().into_owned()).unwrap_or_default();
        println!(
            "| {name}: model side (once per CAD model) | {} | - | {:.1} ms | {:.1} ms | {:.1} ms | - | - | - | {:.2}× | {:.2}× | |",
            body.samples.points.len(),
            model_fp32_s * 1e3,
            model_int8_s * 1e3,
            model_dyn8_s * 1e3,
            model_fp32_s / model_int8_s,
            model_fp32_s / model_dyn8_s
        );
        let view_samples = mesh.sample_surface(6000, 9);
        for (k, truth) in poses.iter().enumerate() {
            let scene = view_samples.facing_camera(truth);
            // Times per precision (fp32, int8, dyn8), then FPFH's.
            let learned = [("fp32", &m32, &fp32), ("int8", &m8, &int8), ("dyn8", &md8, &dyn8)];
            let mut times: [Vec<f64>; 4] = Default::default();
            let mut ok = [false; 4];
            for _ in 0..reps {
                for (slot, (which, model, graphs)) in learned.iter().enumerate() {
                    let t = Instant::now();
                    let r = zerobp_learned::register::register_report(model, &scene, graphs, &lp);
                    times[slot].push(t.elapsed().as_secs_f64());
                    if let Ok(r) = &r {
                        ok[slot + 1] = add(mesh.vertices(), &r.result.camera_from_model, truth) < 0.1 * d;
                        stages.push((which, r.timings));
                    }
                }
                let t = Instant::now();
                let r = register(&fpfh_model, &scene, &FpfhBackend, &params);
                times[3].push(t.elapsed().as_secs_f64());
                if let Ok(r) = &r {
                    ok[0] = add(mesh.vertices(), &r.camera_from_model, truth) < 0.1 * d;
                }
            }
            let [fp32_s, int8_s, dyn8_s, fpfh_s] = times.map(median);
            let yn = |x: bool| if x { "y" } else { "n" };
            println!(
                "| {name} view {k} | {} | {:.1} ms | {:.1} ms | {:.1} ms | {:.1} ms | {:.2}× | {:.2}× | {:.2}× | {:.2}× | {:.2}× | {}/{}/{}/{} |",
                scene.len(),
                fpfh_s * 1e3,
                fp32_s * 1e3,
                int8_s * 1e3,
                dyn8_s * 1e3,
                fpfh_s / fp32_s,
                fpfh_s / int8_s,
                fpfh_s / dyn8_s,
                fp32_s / int8_s,
                fp32_s / dyn8_s,
                yn(ok[0]),
                yn(ok[1]),
                yn(ok[2]),
                yn(ok[3])
            );
        }
    }
    println!();
    println!(
        "| learned, per instance (median) | pyramid + normals | backbone | 3 PA layers | fine + hypotheses | ICP |"
    );
    println!("|---|---:|---:|---:|---:|---:|");
    for which in ["fp32", "int8", "dyn8"] {
        let of = |f: fn(&zerobp_learned::register::Timings) -> f64| {
            median(stages.iter().filter(|s| s.0 == which).map(|s| f(&s.1)).collect()) * 1e3
        };
        println!(
            "| {which} | {:.1} ms | {:.1} ms | {:.1} ms | {:.1} ms | {:.1} ms |",
            of(|t| t.pyramid_s),
            of(|t| t.backbone_s),
            of(|t| t.pa_s),
            of(|t| t.fine_s),
            of(|t| t.icp_s)
        );
    }
    Ok(())
}
