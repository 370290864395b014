//! `zerobp eval` on a small BOP dataset written with zerobp-bop.

use std::f64::consts::PI;
use std::path::Path;

use nalgebra::{Point3, Translation3, UnitQuaternion};
use zerobp_bop::dataset::{CameraParams, FrameData, GtInfo, GtPose, ModelInfo, SceneWriter, write_models};
use zerobp_bop::results::{PoseEstimate, write_results_csv};
use zerobp_core::geometry::mesh::TriMesh;
use zerobp_core::geometry::symmetry::Symmetries;
use zerobp_core::geometry::transform::Rigid3;

use super::{run, text};

/// One image with two instances of a 50×30×10 mm box (diameter 59.2 mm,
/// threshold 5.9 mm): A on top (visib 0.9), B buried (0.2). Estimates: 2 mm
/// off A (correct, top-scored) and 20 mm off B (wrong).
fn write_fixture(root: &Path) -> std::path::PathBuf {
    let part = TriMesh::cuboid(Point3::new(-0.025, -0.015, -0.005), Point3::new(0.025, 0.015, 0.005));
    write_models(root, &[(1, &part, ModelInfo::from_mesh(&part, &Symmetries::default()))]).expect("models");
    let a = Rigid3::from_parts(Translation3::new(0.0, 0.0, 0.6), UnitQuaternion::from_euler_angles(0.1, 0.2, 0.3));
    let b = Rigid3::from_parts(Translation3::new(0.15, 0.0, 0.62), UnitQuaternion::from_euler_angles(1.0, 0.0, 0.3));
    let n = 6 * 4;
    let info = |visib_fract: f64| GtInfo {
        bbox_obj: [0, 0, 2, 2],
        bbox_visib: [0, 0, 2, 2],
        px_count_all: 4,
        px_count_valid: 4,
        px_count_visib: 4,
        visib_fract,
    };
    let mut w = SceneWriter::create(root, "test", 1).expect("scene");
    w.write_frame(&FrameData {
        im_id: 0,
        width: 6,
        height: 4,
        depth: vec![6000; n],
        gray: None,
        camera: CameraParams {
            cam_k: [500.0, 0.0, 3.0, 0.0, 500.0, 2.0, 0.0, 0.0, 1.0],
            depth_scale: 0.1,
            cam_r_w2c: None,
            cam_t_w2c: None,
        },
        gt: vec![GtPose::from_camera_from_model(1, &a), GtPose::from_camera_from_model(1, &b)],
        gt_info: vec![info(0.9), info(0.2)],
        masks_visib: vec![vec![0; n], vec![0; n]],
    })
    .expect("frame");
    w.finish().expect("finish");
    let results = root.join("results.csv");
    write_results_csv(
        &results,
        &[
            PoseEstimate::from_camera_from_model(1, 0, 1, 0.9, &(Rigid3::translation(0.002, 0.0, 0.0) * a), 0.5),
            PoseEstimate::from_camera_from_model(1, 0, 1, 0.8, &(Rigid3::translation(0.0, 0.02, 0.0) * b), 0.5),
        ],
    )
    .expect("results");
    results
}

#[test]
fn eval_prints_the_table_and_json() {
    let dir = tempfile::tempdir().expect("tempdir");
    let results = write_fixture(dir.path());
    let (d, r) = (dir.path().to_str().expect("utf8"), results.to_str().expect("utf8"));
    let o = run(&["eval", "--dataset", d, "--results", r]);
    let (out, err) = text(&o);
    assert!(o.status.success(), "{out}{err}");
    assert!(out.contains("| obj_id | error | diameter mm | targets | AR top-layer | instances | AR all |"), "{out}");
    assert!(out.contains("| 1 | ADD | 59.2 | 1 | 1.000 | 2 | 0.500 |"), "{out}");
    assert!(out.contains("| mean | | | | 1.000 | | 0.500 |"), "{out}");
    assert!(out.contains("pick precision  1.000 (1 of 1 images"), "{out}");
    assert!(out.contains("mean time       0.500 s per image"), "{out}");
    assert!(out.contains("images 1 · estimates 2: 1 matched, 1 unmatched"), "{out}");

    // A looser criterion makes the 20 mm miss correct (0.5 × 59.2 mm).
    let o = run(&["eval", "--dataset", d, "--results", r, "--threshold", "0.5", "--json"]);
    let (out, err) = text(&o);
    assert!(o.status.success(), "{out}{err}");
    let v: serde_json::Value = serde_json::from_str(&out).expect("json");
    assert_eq!(v["report"]["objects"][0]["recall_all"], 1.0);
    assert_eq!(v["report"]["pick_precision"], 1.0);
    assert_eq!(v["objects"][0]["error"], "ADD");
    assert_eq!(v["layout"], "BOP split test");

    // With visib-min 0.1 the buried B becomes a (missed) target.
    let o = run(&["eval", "--dataset", d, "--results", r, "--visib-min", "0.1"]);
    assert!(text(&o).0.contains("| 1 | ADD | 59.2 | 2 | 0.500 | 2 | 0.500 |"), "{:?}", text(&o));

    // A flipped onto its half-turn twin: wrong by ADD (the part is declared
    // asymmetric), right by ADD-S, which --add-s-all applies to every part.
    let a = Rigid3::from_parts(Translation3::new(0.0, 0.0, 0.6), UnitQuaternion::from_euler_angles(0.1, 0.2, 0.3));
    let flip = a * Rigid3::from_parts(Translation3::identity(), UnitQuaternion::from_euler_angles(0.0, 0.0, PI));
    let flipped = dir.path().join("flipped.csv");
    write_results_csv(&flipped, &[PoseEstimate::from_camera_from_model(1, 0, 1, 0.9, &flip, 0.5)]).expect("results");
    let f = flipped.to_str().expect("utf8");
    let o = run(&["eval", "--dataset", d, "--results", f]);
    assert!(text(&o).0.contains("| 1 | ADD | 59.2 | 1 | 0.000 | 2 | 0.000 |"), "{:?}", text(&o));
    let o = run(&["eval", "--dataset", d, "--results", f, "--add-s-all"]);
    assert!(text(&o).0.contains("| 1 | ADD-S (--add-s-all) | 59.2 | 1 | 1.000 | 2 | 0.500 |"), "{:?}", text(&o));
}

#[test]
fn flips_lists_the_flipped_target_and_not_the_right_one() {
    let dir = tempfile::tempdir().expect("tempdir");
    let results = write_fixture(dir.path());
    let d = dir.path().to_str().expect("utf8");
    let header = "| obj | top-layer targets | flips |";
    // A is placed right (2 mm off): a target, no flip.
    let o = run(&["--log", "error", "flips", "--dataset", d, "--results", results.to_str().expect("utf8")]);
    let (out, err) = text(&o);
    assert!(o.status.success(), "{out}{err}");
    assert!(out.contains(header), "{out}");
    assert!(out.contains("\n| 1 | 1 | 0 |"), "one target, no flip: {out}");
    // A turned onto its half-turn twin: one flip, 180° off.
    let a = Rigid3::from_parts(Translation3::new(0.0, 0.0, 0.6), UnitQuaternion::from_euler_angles(0.1, 0.2, 0.3));
    let flip = a * Rigid3::from_parts(Translation3::identity(), UnitQuaternion::from_euler_angles(0.0, 0.0, PI));
    let flipped = dir.path().join("flipped.csv");
    write_results_csv(&flipped, &[PoseEstimate::from_camera_from_model(1, 0, 1, 0.9, &flip, 0.5)]).expect("results");
    let o = run(&["--log", "error", "flips", "--dataset", d, "--results", flipped.to_str().expect("utf8")]);
    let (out, err) = text(&o);
    assert!(o.status.success(), "{out}{err}");
    assert!(out.contains("| 1 | 0 | 1 | 0 | 180 |"), "the flip, 180° off: {out}");
    assert!(out.contains("\n| 1 | 1 | 1 |"), "one target, one flip: {out}");
}

#[test]
fn eval_errors_name_the_file() {
    let dir = tempfile::tempdir().expect("tempdir");
    let results = write_fixture(dir.path());
    let d = dir.path().to_str().expect("utf8");
    let missing = dir.path().join("nope.csv");
    let o = run(&["eval", "--dataset", d, "--results", missing.to_str().expect("utf8")]);
    let (_, err) = text(&o);
    assert!(!o.status.success());
    assert!(err.contains("reading the results") && err.contains("nope.csv is missing"), "{err}");

    let bad = dir.path().join("bad.csv");
    std::fs::write(&bad, "scene_id,im_id,obj_id,score,R,t,time\n1,0,1,0.5,1 0 0,0 0 0,-1\n").expect("write");
    let o = run(&["eval", "--dataset", d, "--results", bad.to_str().expect("utf8")]);
    let (_, err) = text(&o);
    assert!(!o.status.success() && err.contains("bad.csv:2: R has 3 values"), "{err}");

    let o = run(&["eval", "--dataset", d, "--split", "val", "--results", results.to_str().expect("utf8")]);
    let (_, err) = text(&o);
    assert!(!o.status.success() && err.contains("reading the BOP dataset") && err.contains("val"), "{err}");

    std::fs::remove_file(dir.path().join("models/models_info.json")).expect("rm");
    let o = run(&["eval", "--dataset", d, "--results", results.to_str().expect("utf8")]);
    let (_, err) = text(&o);
    assert!(!o.status.success() && err.contains("models_info.json is missing"), "{err}");

    let o = run(&["eval", "--dataset", d, "--results", "x.csv", "--robi-sensor", "realsense"]);
    assert!(!o.status.success() && text(&o).1.contains("--robi"), "--robi-sensor needs --robi: {:?}", text(&o));
    let o = run(&["eval", "--help"]);
    assert!(o.status.success() && text(&o).0.contains("--visib-min"), "{:?}", text(&o));
}

/// A one-view ROBI fixture (Gear, Scene_1, view_4) scored with the real
/// Ensenso camera file of the ROBI toolkit; the model comes as BOP's
/// obj_000003.ply with models_info.json in DATASET/models.
#[test]
fn eval_runs_on_the_robi_layout() {
    let dir = tempfile::tempdir().expect("tempdir");
    let root = dir.path();
    let cam = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../shared/data/robi/cam/Ensenso_DEPTH.yml");
    assert!(cam.is_file(), "shared ROBI camera file missing: {}", cam.display());
    let part = TriMesh::cuboid(Point3::new(-0.02, -0.02, -0.005), Point3::new(0.02, 0.02, 0.005));
    write_models(root, &[(3, &part, ModelInfo::from_mesh(&part, &Symmetries::default()))]).expect("models");
    let mm = |p: &Rigid3| {
        let m = p.to_homogeneous();
        let rows: Vec<Vec<f64>> = (0..4)
            .map(|r| (0..4).map(|c| if c == 3 && r < 3 { m[(r, c)] * 1000.0 } else { m[(r, c)] }).collect())
            .collect();
        serde_json::json!(rows)
    };
    let world_from_camera =
        Rigid3::from_parts(Translation3::new(0.1, 0.0, 0.8), UnitQuaternion::from_euler_angles(3.0, 0.1, 0.0));
    let world_from_objects = [Rigid3::translation(0.0, 0.0, 0.02), Rigid3::translation(0.1, 0.05, 0.02)];
    let scene = root.join("Gear/Scene_1");
    std::fs::create_dir_all(scene.join("Ensenso/Depth")).expect("mkdir");
    let gt = serde_json::json!({ "Object_1": mm(&world_from_objects[0]), "Object_2": mm(&world_from_objects[1]) });
    std::fs::write(scene.join("GT_world2obj.json"), gt.to_string()).expect("gt");
    std::fs::write(scene.join("Ensenso/list.txt"), "view_4\n").expect("list");
    let view = serde_json::json!({ "cam_pose": mm(&world_from_camera) });
    std::fs::write(scene.join("Ensenso/Depth/DEPTH_view_4.json"), view.to_string()).expect("view");
    // Object_1 exactly, in the camera frame; scene_id 100 × 3 + 1.
    let camera_from_model = world_from_camera.inverse() * world_from_objects[0];
    let results = root.join("robi.csv");
    write_results_csv(&results, &[PoseEstimate::from_camera_from_model(301, 4, 3, 1.0, &camera_from_model, 2.0)])
        .expect("results");
    let o = run(&[
        "eval",
        "--robi",
        "--dataset",
        root.to_str().expect("utf8"),
        "--robi-cam",
        cam.to_str().expect("utf8"),
        "--results",
        results.to_str().expect("utf8"),
    ]);
    let (out, err) = text(&o);
    assert!(o.status.success(), "{out}{err}");
    assert!(out.contains("(ROBI, Ensenso)"), "{out}");
    // ROBI has no visibility: no top-layer targets, recall over all 1 of 2.
    assert!(out.contains("| 3 | ADD | 57.4 | 0 | – | 2 | 0.500 |"), "{out}");
    assert!(out.contains("pick precision  1.000"), "{out}");
    assert!(out.contains("2 instances have no visib_fract"), "{out}");
}
