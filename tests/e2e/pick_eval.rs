//! `zerobp pick-eval` on a small synthetic bin, with the ground truth as the
//! result file: every pick is on a correctly posed part, so the estimated
//! and the ground-truth rows agree, and a pose shifted by 5 cm never counts.

use zerobp_bop::dataset::Dataset;
use zerobp_bop::results::{PoseEstimate, write_results_csv};
use zerobp_core::geometry::transform::Rigid3;

use super::{run, text};

#[test]
fn the_ground_truth_picks_correct_parts_and_shifted_poses_do_not() {
    let dir = tempfile::tempdir().expect("tempdir");
    let root = dir.path().join("bins");
    super::SmallBins {
        parts: super::part_args("itodd/obj_10.stl"),
        images: 3,
        count: "6..8",
        image: [320, 256, 280],
        seed: 7,
    }
    .write(&root);
    let ds = Dataset::open(&root, "test").expect("dataset");
    let gt_results = |offset: &Rigid3| -> Vec<PoseEstimate> {
        ds.frames()
            .iter()
            .flat_map(|f| {
                f.gt.iter().map(move |g| (f, g)).filter_map(|(f, g)| {
                    let camera_from_model = g.camera_from_model()?;
                    Some(PoseEstimate::from_camera_from_model(
                        f.scene_id,
                        f.im_id,
                        g.obj_id,
                        0.5,
                        &(offset * camera_from_model),
                        -1.0,
                    ))
                })
            })
            .collect()
    };
    let results = dir.path().join("oracle.csv");
    write_results_csv(&results, &gt_results(&Rigid3::identity())).expect("write");
    let args = |csv: &std::path::Path| {
        run(&[
            "pick-eval",
            "--dataset",
            root.to_str().expect("utf8"),
            "--results",
            csv.to_str().expect("utf8"),
            "--json",
        ])
    };
    let o = args(&results);
    let (out, err) = text(&o);
    assert!(o.status.success(), "{out}{err}");
    let v: serde_json::Value = serde_json::from_str(&out).expect("json");
    let (est, oracle) = (&v["estimated"], &v["ground_truth_poses"]);
    assert_eq!(est["frames"], 3);
    assert_eq!(est["wrong_pose"], 0, "{v}");
    assert!(est["successes"].as_u64().is_some_and(|n| n >= 1), "{v}");
    assert_eq!(est["picks"], est["in_contact"], "every pick touches its part: {v}");
    // Perfect estimates: only the scores differ from the ground-truth row.
    assert_eq!(est["picks"], oracle["picks"], "{v}");
    assert!(v["base_frame"].as_str().is_some_and(|s| s.contains("bin (world) frame")));

    // 5 cm off along the camera axis: still pickable-looking, never correct.
    let shifted = dir.path().join("shifted.csv");
    write_results_csv(&shifted, &gt_results(&Rigid3::translation(0.0, 0.0, -0.05))).expect("write");
    let o = args(&shifted);
    let v: serde_json::Value = serde_json::from_slice(&o.stdout).expect("json");
    assert_eq!(v["estimated"]["successes"], 0, "{v}");
}
