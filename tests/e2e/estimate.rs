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
