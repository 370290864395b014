//! `zerobp segment` on a small synthetic dataset.

use super::{run, text};

#[test]
fn segments_a_synthetic_bin_and_scores_it() {
    let dir = tempfile::tempdir().expect("tempdir");
    let out = dir.path().join("ds");
    super::SmallBins { parts: super::procedural_args(2, 3), images: 1, count: "5", image: [480, 384, 400], seed: 4 }
        .write(&out);
    let overlays = dir.path().join("overlays");
    for extra in [&["--calibrated-bin"][..], &[][..]] {
        let mut args = vec![
            "segment",
            "--dataset",
            out.to_str().expect("utf8"),
            "--overlay-dir",
            overlays.to_str().expect("utf8"),
        ];
        args.extend_from_slice(extra);
        let o = run(&args);
        let (stdout, stderr) = text(&o);
        assert!(o.status.success(), "{stdout}{stderr}");
        let summary = stdout.lines().find(|l| l.starts_with("segments ")).expect("summary line");
        // Five well-separated parts per bin: some targets must be found.
        let matched: usize = summary
            .split("targets ")
            .nth(1)
            .and_then(|s| s.split('(').nth(1))
            .and_then(|s| s.split(' ').next())
            .and_then(|s| s.parse().ok())
            .expect("matched count");
        assert!(matched >= 1, "{summary}");
        // Every unmatched target is told why.
        let targets: usize = summary
            .split("top-layer targets ")
            .nth(1)
            .and_then(|s| s.split(' ').next())
            .and_then(|s| s.parse().ok())
            .expect("target count");
        let misses = stdout.lines().find(|l| l.starts_with("unmatched targets: ")).expect("miss line");
        let told: usize = misses
            .trim_start_matches("unmatched targets: ")
            .split(", ")
            .filter_map(|part| part.split(' ').next()?.parse::<usize>().ok())
            .sum();
        assert_eq!(told, targets - matched, "{summary}\n{misses}");
        // A detected bin is scored against the box the scene records.
        let bin = stdout.lines().find(|l| l.starts_with("bin detected against the recorded box"));
        if extra.is_empty() {
            let bin = bin.unwrap_or_else(|| panic!("no bin line:\n{stdout}"));
            assert!(bin.contains(" of 2 frames"), "{bin}");
            let worst: f64 = bin
                .split(" mm median, ")
                .nth(1)
                .and_then(|s| s.split(' ').next())
                .and_then(|s| s.parse().ok())
                .unwrap_or_else(|| panic!("worst floor offset: {bin}"));
            assert!(worst < 5.0, "{bin}");
        } else {
            assert!(bin.is_none(), "{stdout}");
        }
    }
    assert_eq!(std::fs::read_dir(&overlays).expect("overlays").count(), 2);
    let o = run(&["segment", "--dataset", dir.path().join("nope").to_str().expect("utf8")]);
    assert!(!o.status.success());
    assert!(text(&o).1.contains("nope"), "{:?}", text(&o));
}
