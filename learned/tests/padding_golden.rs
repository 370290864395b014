//! The host-side padding against the Python export's
//! `padded_backbone_inputs` (data/padding_golden.json, made by
//! gen_padding_golden.py): index tensors bit for bit (SHA-256 of the
//! int64 tensors, pad index rewritten to the fixed sizes), coordinates and
//! normals within 1e-6 / 1e-5. Needs no ONNX Runtime.

use nalgebra::{Point3, Vector3};
use serde_json::Value;
use zerobp_core::geometry::cloud::{normals_pca, voxel_subsample};
use zerobp_core::registration::pyramid::{PyramidParams, build_pyramid};
use zerobp_learned::Input;
use zerobp_learned::manifest::sha256_hex;
use zerobp_learned::padding::{backbone_inputs, centre_of};

fn scene_cloud() -> Vec<Point3<f64>> {
    let mut pts = Vec::new();
    for i in 0..60u32 {
        for j in 0..40u32 {
            pts.push(Point3::new(
                f64::from(i) * 0.0015 + 0.00001 * f64::from((i * 7 + j * 13) % 11),
                f64::from(j) * 0.0015 + 0.0003 * f64::from(i % 3),
                0.6 + 0.001 * f64::from((i * j) % 5) + 0.00001 * f64::from((i * 5 + j * 3) % 17),
            ));
        }
    }
    pts
}

fn model_cloud() -> (Vec<Point3<f64>>, Vec<Vector3<f64>>) {
    let (a, b, c) = (0.06, 0.04, 0.02);
    let n = 40u32;
    let (mut pts, mut nrm) = (Vec::new(), Vec::new());
    for u in 0..n {
        for v in 0..n {
            let s = (f64::from(u) + 0.5) / f64::from(n);
            let t = (f64::from(v) + 0.5) / f64::from(n);
            for sign in 0..2u32 {
                let sg = f64::from(sign);
                let o = 2.0 * sg - 1.0;
                pts.push(Point3::new(s * a, t * b, sg * c));
                nrm.push(Vector3::new(0.0, 0.0, o));
                pts.push(Point3::new(s * a, sg * b, t * c));
                nrm.push(Vector3::new(0.0, o, 0.0));
                pts.push(Point3::new(sg * a, s * b, t * c));
                nrm.push(Vector3::new(o, 0.0, 0.0));
            }
        }
    }
    (pts, nrm)
}

fn model_normals(samples: &[Point3<f64>], normals: &[Vector3<f64>], voxel: f64) -> Vec<Vector3<f64>> {
    let vs = voxel_subsample(samples, voxel).expect("voxels");
    let mut sums = vec![Vector3::zeros(); vs.points.len()];
    for (i, &a) in vs.assignment.iter().enumerate() {
        if a != u32::MAX {
            sums[a as usize] += normals[i];
        }
    }
    sums.iter().map(|s| s.try_normalize(1e-12).unwrap_or_else(Vector3::z)).collect()
}

fn check(side: &str, golden: &Value, inputs: Vec<(&'static str, Input)>, real: [usize; 3]) {
    let g = &golden[side];
    let want_real: Vec<usize> =
        g["real"].as_array().expect("real").iter().map(|v| v.as_u64().expect("int") as usize).collect();
    assert_eq!(real.to_vec(), want_real, "{side}: real row counts");
    for (name, input) in inputs {
        let t = &g["tensors"][name];
        match input {
            Input::I64(v) => {
                let bytes: Vec<u8> = v.iter().flat_map(|x| x.to_le_bytes()).collect();
                assert_eq!(
                    sha256_hex(&bytes),
                    t["sha256"].as_str().expect("sha"),
                    "{side}.{name}: index tensor differs"
                );
            }
            Input::F32(v) => {
                let rows = match name {
                    "points1" => real[1],
                    "points2" => real[2],
                    _ => real[0],
                };
                let tol = if name == "normals0" { 1e-5 } else { 1e-6 };
                let every8 = t["every8"].as_array().expect("every8");
                let mut max_d = 0f64;
                for (k, row) in every8.iter().enumerate() {
                    for (c, want) in row.as_array().expect("row").iter().enumerate() {
                        let got = f64::from(v[k * 8 * 3 + c]);
                        let want = want.as_f64().expect("f");
                        // PCA normals are defined up to numerical noise only.
                        max_d = max_d.max((got - want).abs());
                    }
                }
                assert!(max_d <= tol, "{side}.{name}: max |Δ| {max_d:e} > {tol:e}");
                assert!(v[rows * 3..].iter().all(|&x| x == 0.0), "{side}.{name}: padding rows not zero");
                let sum: f64 = v[..rows * 3].iter().map(|&x| f64::from(x)).sum();
                let want = t["sum"].as_f64().expect("sum");
                assert!((sum - want).abs() <= tol * (rows * 3) as f64, "{side}.{name}: sum {sum} vs {want}");
                println!("{side}.{name}: every-8th-row max |Δ| = {max_d:.2e}");
            }
        }
    }
}

#[test]
fn padded_inputs_match_the_python_export() {
    let golden: Value =
        serde_json::from_str(include_str!("data/padding_golden.json")).expect("padding_golden.json parses");
    let params = PyramidParams::default();

    let scene = scene_cloud();
    let pyr = build_pyramid(&scene, 0.1, &params).expect("scene pyramid");
    let p0 = &pyr.stages[0].points;
    let normals = normals_pca(p0, 10, &Point3::origin()).expect("normals");
    let inp = backbone_inputs(&pyr, &normals, &centre_of(p0), 0.1, [2048, 640, 256]).expect("fits");
    let real = inp.real;
    check("scene", &golden, inp.into_inputs(), real);

    let (samples, sample_normals) = model_cloud();
    let d = 0.075;
    let pyr = build_pyramid(&samples, d, &params).expect("model pyramid");
    let normals = model_normals(&samples, &sample_normals, pyr.stages[0].voxel_m);
    let p0 = &pyr.stages[0].points;
    let inp = backbone_inputs(&pyr, &normals, &centre_of(p0), d, [4096, 1280, 384]).expect("fits");
    let real = inp.real;
    check("model", &golden, inp.into_inputs(), real);
}
