//! `zerobp estimate` then `zerobp eval` on a small synthetic dataset.

use super::{run, text};

#[test]
fn estimate_writes_results_that_eval_reads() {
    let dir = tempfile::tempdir().expect("tempdir");
    let ds = dir.path().join("ds");
    super::SmallBins { parts: super::procedural_args(1, 4), images: 1, count: "4", image: [480, 384, 420], seed: 2 }
        .write(&ds);
    let csv = dir.path().join("results.csv");
    let overlays = dir.path().join("overlays");
    let o = run(&[
        "estimate",
        "--scene",
        ds.to_str().expect("utf8"),
        "--out",
        csv.to_str().expect("utf8"),
        "--calibrated-bin",
        "--overlay-dir",
        overlays.to_str().expect("utf8"),
    ]);
    let (out, err) = text(&o);
    assert!(o.status.success(), "{out}{err}");
    assert!(err.contains("[1/1]"), "progress: {err}");
    let rows = zerobp_bop::results::read_results_csv(&csv).expect("valid BOP result CSV");
    assert!(!rows.is_empty(), "some pose is estimated");
    assert!(rows.iter().all(|r| (0.0..=1.0).contains(&r.score) && r.time_s > 0.0));
    assert_eq!(std::fs::read_dir(&overlays).expect("overlays").count(), 1);
    let o = run(&["eval", "--dataset", ds.to_str().expect("utf8"), "--results", csv.to_str().expect("utf8")]);
    assert!(o.status.success(), "{:?}", text(&o));
    assert!(text(&o).0.contains("pick precision"), "{:?}", text(&o));

    own_recording_without_ground_truth(&ds, dir.path(), rows.len());

    // Single-frame mode on the same image: a depth PNG, camera.json and the mesh.
    let depth = ds.join("test/000001/depth/000000.png");
    let intr = ds.join("camera.json");
    let cad = ds.join("models/obj_000001.ply");
    let single = dir.path().join("single.csv");
    let o = run(&[
        "estimate",
        "--depth",
        depth.to_str().expect("utf8"),
        "--intrinsics",
        intr.to_str().expect("utf8"),
        "--cad",
        cad.to_str().expect("utf8"),
        "--out",
        single.to_str().expect("utf8"),
        "--overlay-dir",
        dir.path().join("one").to_str().expect("utf8"),
    ]);
    assert!(o.status.success(), "{:?}", text(&o));
    let rows = zerobp_bop::results::read_results_csv(&single).expect("valid CSV");
    assert!(!rows.is_empty() && rows.iter().all(|r| r.obj_id == 1 && r.scene_id == 0));
    let single_frame = |depth: &str, intrinsics: &str| {
        let (cad, out) = (cad.to_str().expect("utf8"), single.to_str().expect("utf8"));
        run(&["estimate", "--depth", depth, "--intrinsics", intrinsics, "--cad", cad, "--out", out])
    };
    // An 8-bit image is not depth; a missing intrinsics file is named.
    let mask = ds.join("test/000001/mask_visib/000000_000000.png");
    let o = single_frame(mask.to_str().expect("utf8"), intr.to_str().expect("utf8"));
    assert!(!o.status.success() && text(&o).1.contains("16-bit"), "{:?}", text(&o));
    let o = single_frame(depth.to_str().expect("utf8"), "/nonexistent/camera.json");
    assert!(!o.status.success() && text(&o).1.contains("/nonexistent/camera.json"), "{:?}", text(&o));
    let o = run(&["estimate", "--depth", depth.to_str().expect("utf8"), "--out", single.to_str().expect("utf8")]);
    assert!(!o.status.success(), "--intrinsics and --cad are required with --depth");

    // An all-zero frame (camera covered) and depth in the wrong unit are
    // named, never a panic and never a pose.
    let zeros = dir.path().join("zeros.png");
    image::ImageBuffer::<image::Luma<u16>, Vec<u16>>::new(64, 48).save(&zeros).expect("write png");
    let o = single_frame(zeros.to_str().expect("utf8"), intr.to_str().expect("utf8"));
    assert!(!o.status.success() && text(&o).1.contains("empty"), "{:?}", text(&o));
    let wrong_unit = dir.path().join("camera_m.json");
    std::fs::write(&wrong_unit, r#"{"fx": 420, "fy": 420, "cx": 240, "cy": 192, "depth_scale": 100.0}"#)
        .expect("write");
    let o = single_frame(depth.to_str().expect("utf8"), wrong_unit.to_str().expect("utf8"));
    assert!(!o.status.success() && text(&o).1.contains("wrong unit"), "{:?}", text(&o));
}

/// Regression: a bare output file name (no folder) used to fail in the
/// atomic write ("No such file or directory": the parent of `x.csv` is "").
#[test]
fn bare_output_file_names_are_written_in_the_working_directory() {
    let dir = tempfile::tempdir().expect("tempdir");
    let part = super::shared_part("itodd/obj_10.stl");
    let o = super::zerobp()
        .current_dir(dir.path())
        .args(["synth", "--part", part.to_str().expect("utf8"), "--images", "1", "--count", "3..3"])
        .args(["--width", "320", "--height", "256", "--focal", "270", "--no-gray", "--out", "ds"])
        .output()
        .expect("synth");
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let o = super::zerobp()
        .current_dir(dir.path())
        .args(["estimate", "--depth", "ds/test/000001/depth/000000.png", "--intrinsics", "ds/camera.json"])
        .args(["--cad", part.to_str().expect("utf8"), "--max-instances", "1", "--out", "x.csv"])
        .output()
        .expect("estimate");
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    assert!(dir.path().join("x.csv").is_file());
}

/// The same frame as a recording of one's own: a copy of the dataset
/// without scene_gt.json, scene_gt_info.json and masks. `with_gt` is how
/// many estimates the dataset with ground truth gave.
fn own_recording_without_ground_truth(ds: &std::path::Path, dir: &std::path::Path, with_gt: usize) {
    let own = dir.join("own");
    let o = std::process::Command::new("cp").args(["-r"]).arg(ds).arg(&own).output().expect("cp");
    assert!(o.status.success(), "{o:?}");
    let scene = own.join("test/000001");
    std::fs::remove_file(scene.join("scene_gt.json")).expect("remove scene_gt.json");
    std::fs::remove_file(scene.join("scene_gt_info.json")).expect("remove scene_gt_info.json");
    std::fs::remove_dir_all(scene.join("mask_visib")).expect("remove the masks");
    let csv = dir.join("own.csv");
    let estimate = |extra: &[&str]| {
        let mut args = vec!["estimate", "--scene", own.to_str().expect("utf8"), "--out", csv.to_str().expect("utf8")];
        args.extend_from_slice(&["--calibrated-bin"]);
        args.extend_from_slice(extra);
        run(&args)
    };
    // Nothing says what to look for: the error names the file and the ways out.
    let o = estimate(&[]);
    let (_, err) = text(&o);
    assert!(!o.status.success(), "{err}");
    assert!(
        err.contains("000001/scene_gt.json") && err.contains("--obj-id N") && err.contains("test_targets"),
        "{err}"
    );
    // The oracle diagnostic needs the ground truth and says so.
    let o = estimate(&["--obj-id", "1", "--oracle-segments"]);
    let (_, err) = text(&o);
    assert!(!o.status.success() && err.contains("--oracle-segments") && err.contains("scene_gt.json"), "{err}");
    // --obj-id: the same estimates as with the ground truth's object list.
    let o = estimate(&["--obj-id", "1"]);
    assert!(o.status.success(), "{:?}", text(&o));
    let rows = zerobp_bop::results::read_results_csv(&csv).expect("valid CSV");
    assert_eq!(rows.len(), with_gt);
    assert!(rows.iter().all(|r| (r.scene_id, r.im_id, r.obj_id) == (1, 0, 1)));
    // BOP's target list in the dataset root does the same.
    std::fs::write(
        own.join("test_targets_bop19.json"),
        r#"[{"scene_id": 1, "im_id": 0, "obj_id": 1, "inst_count": 4}]"#,
    )
    .expect("write the targets");
    let o = estimate(&[]);
    let (_, err) = text(&o);
    assert!(o.status.success() && err.contains("test_targets_bop19.json: 1 of 1 frames listed"), "{err}");
    assert_eq!(zerobp_bop::results::read_results_csv(&csv).expect("valid CSV").len(), with_gt);
    // A list that names no frame of the dataset is refused by name.
    std::fs::write(own.join("test_targets_bop19.json"), r#"[{"scene_id": 9, "im_id": 0, "obj_id": 1}]"#)
        .expect("write the targets");
    let o = estimate(&[]);
    let (_, err) = text(&o);
    assert!(!o.status.success() && err.contains("test_targets_bop19.json lists none of the 1 frames"), "{err}");
    // Scoring still needs the ground truth, and names it.
    let o = run(&["eval", "--dataset", own.to_str().expect("utf8"), "--results", csv.to_str().expect("utf8")]);
    let (out, err) = text(&o);
    assert!(!o.status.success() && err.contains("scene_gt.json"), "{out}{err}");
}
