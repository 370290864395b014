//! `zerobp demo --closed-loop`: the simulated cell with memory.

use super::{run, text};

#[test]
fn the_closed_loop_cell_counts_every_trigger_and_removes_only_good_picks() {
    let dir = tempfile::tempdir().expect("tempdir");
    let out = dir.path().join("cell");
    let json = dir.path().join("summary.json");
    let part = super::shared_part("sileane/gear.stl");
    let o = run(&[
        "demo",
        "--closed-loop",
        "--part",
        part.to_str().expect("utf8"),
        "--out",
        out.to_str().expect("utf8"),
        "--scale",
        "0.5",
        "--count",
        "5..6",
        "--seed",
        "1",
        "--bins",
        "2",
        "--max-triggers",
        "3",
        "--summary-json",
        json.to_str().expect("utf8"),
    ]);
    let (stdout, stderr) = text(&o);
    assert!(o.status.success(), "{stdout}{stderr}");
    assert!(stderr.contains("[bin 1/2 trigger 1]") && stderr.contains("vision"), "progress per trigger: {stderr}");
    let s: serde_json::Value =
        serde_json::from_slice(&std::fs::read(&json).expect("summary written")).expect("summary is JSON");
    let n = |k: &str| s[k].as_u64().unwrap_or_else(|| panic!("summary has no numeric {k:?}: {s}"));
    let nopicks: u64 = s["nopicks"].as_object().expect("nopicks by reason").values().filter_map(|v| v.as_u64()).sum();
    // Every trigger is a good pick, a wrong pick or a NoPick with a reason.
    assert_eq!(n("good_picks") + n("wrong_picks") + nopicks, n("triggers"), "{s}");
    assert!(n("triggers") >= 2 && n("triggers") <= 6, "{s}");
    // Only good picks take parts out of the bins.
    assert_eq!(n("parts_start") - n("parts_left"), n("good_picks"), "{s}");
    assert_eq!(s["bins"].as_array().map(Vec::len), Some(2), "{s}");
    // Every NoPick the true poses could have answered says where its part
    // was lost.
    let lost: u64 =
        s["nopicks_truth_lost"].as_object().expect("lost parts by stage").values().filter_map(|v| v.as_u64()).sum();
    assert_eq!(lost, n("nopicks_truth_pickable"), "{s}");
    for k in ["vision_ms_p50", "vision_ms_p99", "capture_ms_p50"] {
        assert!(s[k].as_f64().is_some_and(|v| v > 0.0), "{k}: {s}");
    }
    assert!(s["vision_ms_p99"].as_f64() >= s["vision_ms_p50"].as_f64(), "{s}");
    // Options of the closed loop need it.
    let o = run(&["demo", "--bins", "2"]);
    assert!(!o.status.success() && text(&o).1.contains("--closed-loop"), "{:?}", text(&o));
}
