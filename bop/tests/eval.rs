//! The measuring stick end to end: a small BOP dataset written with
//! `SceneWriter` and `write_models`, a result CSV with known correct and
//! wrong poses, read back and scored; every number below is worked out by
//! hand in the comments.

use std::collections::BTreeMap;
use std::f64::consts::{FRAC_PI_2, PI};
use std::path::Path;

use nalgebra::{Point3, Translation3, UnitQuaternion, Vector3};
use zerobp_bop::dataset::{
    CameraParams, Dataset, FrameData, GtInfo, GtPose, ModelInfo, SceneWriter, models_info, write_models,
};
use zerobp_bop::eval::{ModelNaming, estimates, ground_truth, gt_obj_ids, load_eval_models};
use zerobp_bop::results::{PoseEstimate, read_results_csv, write_results_csv};
use zerobp_core::geometry::mesh::TriMesh;
use zerobp_core::geometry::symmetry::{ContinuousSymmetry, Symmetries};
use zerobp_core::geometry::transform::Rigid3;
use zerobp_core::metrics::{EstimateLimit, EvalParams, EvalReport, evaluate};

/// An L of two boxes with unequal arms (60 and 40 mm, 20 mm thick): no
/// rotational symmetry. Diameter √(60² + 40² + 20²) = 74.83 mm.
fn l_part() -> TriMesh {
    let a = TriMesh::cuboid(Point3::new(0.0, 0.0, 0.0), Point3::new(0.06, 0.01, 0.02));
    let b = TriMesh::cuboid(Point3::new(0.0, 0.0, 0.0), Point3::new(0.01, 0.04, 0.02));
    a.merged(&b)
}

/// A 36-sided prism about z, radius 15 mm, height 30 mm, with cap centres:
/// diameter √(30² + 30²) = 42.43 mm; a 90° turn maps vertices onto vertices.
fn round_part() -> TriMesh {
    let n = 36u32;
    let mut v = Vec::new();
    for z in [-0.015, 0.015] {
        for k in 0..n {
            let a = f64::from(k) * 2.0 * PI / f64::from(n);
            v.push(Point3::new(0.015 * a.cos(), 0.015 * a.sin(), z));
        }
    }
    v.push(Point3::new(0.0, 0.0, -0.015));
    v.push(Point3::new(0.0, 0.0, 0.015));
    let (bottom, top) = (2 * n, 2 * n + 1);
    let mut t = Vec::new();
    for k in 0..n {
        let k1 = (k + 1) % n;
        t.push([k, k1, n + k1]);
        t.push([k, n + k1, n + k]);
        t.push([bottom, k1, k]);
        t.push([top, n + k, n + k1]);
    }
    TriMesh::try_new(v, t).expect("valid prism")
}

fn pose(x: f64, y: f64, z: f64, roll: f64, pitch: f64, yaw: f64) -> Rigid3 {
    Rigid3::from_parts(Translation3::new(x, y, z), UnitQuaternion::from_euler_angles(roll, pitch, yaw))
}

fn a_pose() -> Rigid3 {
    pose(0.0, 0.0, 0.6, 0.2, -0.1, 0.4)
}
fn b_pose() -> Rigid3 {
    pose(0.2, 0.0, 0.6, 0.0, 0.3, 1.0)
}
fn c_pose() -> Rigid3 {
    pose(-0.1, 0.05, 0.65, 0.5, 0.2, 0.0)
}
fn a2_pose() -> Rigid3 {
    pose(0.05, -0.05, 0.62, -0.3, 0.1, 2.0)
}
fn c2_pose() -> Rigid3 {
    pose(-0.05, 0.1, 0.6, 1.0, 0.0, 0.5)
}

fn frame(im_id: u32, instances: &[(u32, Rigid3, f64)]) -> FrameData {
    let (width, height) = (8u32, 6u32);
    let n = (width * height) as usize;
    FrameData {
        im_id,
        width,
        height,
        depth: vec![6000; n],
        gray: None,
        camera: CameraParams {
            cam_k: [600.0, 0.0, 4.0, 0.0, 600.0, 3.0, 0.0, 0.0, 1.0],
            depth_scale: 0.1,
            cam_r_w2c: None,
            cam_t_w2c: None,
        },
        gt: instances.iter().map(|(obj, p, _)| GtPose::from_camera_from_model(*obj, p)).collect(),
        gt_info: instances
            .iter()
            .map(|(_, _, visib)| GtInfo {
                bbox_obj: [0, 0, 4, 4],
                bbox_visib: [0, 0, 2, 2],
                px_count_all: 16,
                px_count_valid: 16,
                px_count_visib: (16.0 * visib) as u64,
                visib_fract: *visib,
            })
            .collect(),
        masks_visib: vec![vec![0; n]; instances.len()],
    }
}

/// Scene 1: image 0 holds L-parts A (visib 0.9) and B (0.3) and round part
/// C (0.8); image 1 holds L-part A2 (0.7) and round part C2 (0.2).
/// Scene 2: image 0 holds L-part A (1.0).
fn write_dataset(root: &Path, round_symmetric: bool) {
    let round_symmetries = if round_symmetric {
        Symmetries {
            continuous: vec![ContinuousSymmetry { axis: Vector3::z(), point: Point3::origin() }],
            discrete: vec![],
        }
    } else {
        Symmetries::default()
    };
    let (l, round) = (l_part(), round_part());
    write_models(
        root,
        &[
            (1, &l, ModelInfo::from_mesh(&l, &Symmetries::default())),
            (2, &round, ModelInfo::from_mesh(&round, &round_symmetries)),
        ],
    )
    .expect("models");
    let mut w = SceneWriter::create(root, "test", 1).expect("scene 1");
    w.write_frame(&frame(0, &[(1, a_pose(), 0.9), (1, b_pose(), 0.3), (2, c_pose(), 0.8)])).expect("frame");
    w.write_frame(&frame(1, &[(1, a2_pose(), 0.7), (2, c2_pose(), 0.2)])).expect("frame");
    w.finish().expect("finish");
    let mut w = SceneWriter::create(root, "test", 2).expect("scene 2");
    w.write_frame(&frame(0, &[(1, a_pose(), 1.0)])).expect("frame");
    w.finish().expect("finish");
}

fn results() -> Vec<PoseEstimate> {
    let e =
        |scene, im, obj, score, p: Rigid3, time| PoseEstimate::from_camera_from_model(scene, im, obj, score, &p, time);
    vec![
        // Image 1/0. 1 mm off A: correct (threshold 7.48 mm).
        e(1, 0, 1, 0.9, Rigid3::translation(0.001, 0.0, 0.0) * a_pose(), 0.2),
        // The same pose again: A is taken, B is 200 mm away: a false positive.
        e(1, 0, 1, 0.8, Rigid3::translation(0.001, 0.0, 0.0) * a_pose(), 0.2),
        // C turned 90° about its axis: ADD-S = 0, correct; the top pick.
        e(1, 0, 2, 0.95, c_pose() * Rigid3::rotation(Vector3::z() * FRAC_PI_2), 0.2),
        // Image 1/1. 30 mm off A2, the top pick: wrong.
        e(1, 1, 1, 0.99, Rigid3::translation(0.0, 0.03, 0.0) * a2_pose(), 0.4),
        // C2 exactly (a buried instance): correct.
        e(1, 1, 2, 0.5, c2_pose(), 0.4),
        // An image that does not exist.
        e(9, 9, 1, 1.0, a_pose(), 5.0),
    ]
}

fn run(root: &Path, params: &EvalParams) -> EvalReport {
    let ds = Dataset::open(root, "test").expect("open");
    let path = root.join("results.csv");
    write_results_csv(&path, &results()).expect("write results");
    let read = read_results_csv(&path).expect("read results");
    assert_eq!(read.len(), 6);
    let ests = estimates(&read, &path).expect("estimates");
    let images = ground_truth(ds.frames()).expect("gt");
    let models = load_eval_models(&root.join("models"), &gt_obj_ids(ds.frames()), ModelNaming::Bop).expect("models");
    assert_eq!(models.objects[&1].points, 16);
    assert_eq!(models.objects[&2].points, 74);
    assert!((models.objects[&1].diameter_m - 5600f64.sqrt() / 1000.0).abs() < 1e-6);
    assert!((models.objects[&2].diameter_m - models.objects[&2].mesh_diameter_m).abs() < 1e-9);
    evaluate(&images, &ests, &models.models, params).expect("evaluate")
}

fn close(a: Option<f64>, b: f64) -> bool {
    a.is_some_and(|a| (a - b).abs() < 1e-12)
}

#[test]
fn scores_a_written_dataset() {
    let dir = tempfile::tempdir().expect("tempdir");
    write_dataset(dir.path(), true);
    let r = run(dir.path(), &EvalParams::default());

    // L-part: top-layer targets A (0.9), A2 (0.7), scene-2 A (1.0); only
    // A is matched → 1/3. All instances: A, B, A2, A → 1/4.
    let l = &r.objects[0];
    assert_eq!((l.obj_id, l.targets_top, l.matched_top, l.instances, l.matched_all), (1, 3, 1, 4, 1));
    assert!(close(l.recall_top, 1.0 / 3.0) && close(l.recall_all, 0.25));
    // Round part: target C matched → 1; all: C and C2 matched → 1.
    let c = &r.objects[1];
    assert_eq!((c.obj_id, c.targets_top, c.matched_top, c.instances, c.matched_all), (2, 1, 1, 2, 2));
    assert!(close(r.mean_recall_top, (1.0 / 3.0 + 1.0) / 2.0));
    assert!(close(r.mean_recall_all, (0.25 + 1.0) / 2.0));
    assert!(close(r.overall_recall_top, 2.0 / 4.0));
    assert!(close(r.overall_recall_all, 3.0 / 6.0));
    // Top picks: C in 1/0 (right), the 30 mm miss in 1/1 (wrong).
    assert_eq!((r.images, r.images_with_estimates, r.picks_correct), (3, 2, 1));
    assert!(close(r.pick_precision, 0.5));
    // (0.2 + 0.4) / 2 s; the unknown image's time does not count.
    assert!(close(r.mean_time_per_image_s, 0.3) && r.images_timed == 2);
    assert_eq!(
        (r.estimates, r.estimates_matched, r.estimates_unmatched, r.estimates_over_limit, r.estimates_unknown_image),
        (6, 3, 2, 0, 1)
    );
    assert_eq!(r.instances_without_visibility, 0);
}

#[test]
fn symmetry_flag_comes_from_models_info() {
    // Declared asymmetric, the quarter-turned C is a 20 mm ADD miss.
    let dir = tempfile::tempdir().expect("tempdir");
    write_dataset(dir.path(), false);
    assert!(!models_info(dir.path()).expect("info")[&2].is_symmetric());
    let r = run(dir.path(), &EvalParams::default());
    let c = &r.objects[1];
    assert_eq!((c.matched_top, c.matched_all), (0, 1));
    // Image 1/0's top pick is now wrong too.
    assert_eq!(r.picks_correct, 0);
}

#[test]
fn threshold_visibility_and_limit_are_parameters() {
    let dir = tempfile::tempdir().expect("tempdir");
    write_dataset(dir.path(), true);
    // 0.5 × 74.8 mm = 37 mm: the 30 mm miss on A2 is now correct.
    let r = run(dir.path(), &EvalParams { threshold_frac: 0.5, ..EvalParams::default() });
    assert_eq!((r.objects[0].matched_top, r.picks_correct), (2, 2));
    // visib_min 0.25: B (0.3) becomes a target (unmatched); C2 (0.2) still is not.
    let r = run(dir.path(), &EvalParams { visib_min: 0.25, ..EvalParams::default() });
    assert_eq!((r.objects[0].targets_top, r.objects[1].targets_top), (4, 1));
    // One estimate per image and object: the duplicate in 1/0 is ignored.
    let r = run(dir.path(), &EvalParams { limit: EstimateLimit::Top(1), ..EvalParams::default() });
    assert_eq!((r.estimates_over_limit, r.estimates_unmatched, r.estimates_matched), (1, 1, 3));
}

#[test]
fn derived_model_info_without_models_info_json() {
    // A ROBI-style models folder: meshes only; diameter and symmetry are
    // derived from the geometry.
    let dir = tempfile::tempdir().expect("tempdir");
    write_dataset(dir.path(), true);
    let models_dir = dir.path().join("models");
    std::fs::remove_file(models_dir.join("models_info.json")).expect("rm");
    let ids = [1u32, 2].into_iter().collect();
    let e = load_eval_models(&models_dir, &ids, ModelNaming::Bop).expect_err("BOP needs models_info");
    assert!(e.to_string().contains("models_info.json is missing"), "{e}");
    let m = load_eval_models(&models_dir, &ids, ModelNaming::Robi).expect("derived");
    let (l, round) = (&m.objects[&1], &m.objects[&2]);
    assert!(l.info_from.is_none() && round.info_from.is_none());
    assert!((l.diameter_m - 5600f64.sqrt() / 1000.0).abs() < 1e-6);
    assert!(l.symmetries.is_asymmetric(), "{}", l.symmetries.summary());
    assert!(!round.symmetries.is_asymmetric(), "{}", round.symmetries.summary());
    assert!(m.models[&2].is_symmetric() && !m.models[&1].is_symmetric());
    // An object without a mesh names the files looked for.
    let ids = [5u32].into_iter().collect();
    let e = load_eval_models(&models_dir, &ids, ModelNaming::Robi).expect_err("no mesh").to_string();
    assert!(e.contains("Tube_fitting.stl") && e.contains("obj_000005.ply"), "{e}");
}

#[test]
fn inconsistent_models_info_is_named() {
    let dir = tempfile::tempdir().expect("tempdir");
    write_dataset(dir.path(), true);
    let l = l_part();
    // models_info.json that lacks object 2.
    write_models(dir.path(), &[(1, &l, ModelInfo::from_mesh(&l, &Symmetries::default()))]).expect("models");
    let ds = Dataset::open(dir.path(), "test").expect("open");
    let e = load_eval_models(&dir.path().join("models"), &gt_obj_ids(ds.frames()), ModelNaming::Bop)
        .expect_err("object 2")
        .to_string();
    assert!(e.contains("models_info.json") && e.contains("object 2 has ground truth but no entry"), "{e}");
    let per_object: BTreeMap<u32, usize> =
        ds.frames().iter().flat_map(|f| f.gt.iter()).fold(BTreeMap::new(), |mut m, g| {
            *m.entry(g.obj_id).or_default() += 1;
            m
        });
    assert_eq!(per_object, BTreeMap::from([(1, 4), (2, 2)]));
}
