//! `zerobp synth`: determinism per seed, and every file read back.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use super::{run, text};

fn files(root: &Path) -> BTreeMap<PathBuf, Vec<u8>> {
    let mut out = BTreeMap::new();
    let mut stack = vec![root.to_path_buf()];
    while let Some(d) = stack.pop() {
        for e in std::fs::read_dir(&d).expect("read dir").flatten() {
            let p = e.path();
            if p.is_dir() {
                stack.push(p);
            } else {
                let rel = p.strip_prefix(root).expect("under root").to_path_buf();
                out.insert(rel, std::fs::read(&p).expect("read"));
            }
        }
    }
    out
}

fn synth(out: &Path, seed: u32) -> std::process::Output {
    let mut parts = super::part_args("itodd/obj_10.stl");
    parts.extend(["--procedural".to_string(), "1".into()]);
    let bins = super::SmallBins { parts, images: 2, count: "4..6", image: [256, 208, 220], seed };
    super::zerobp().args(bins.args(out)).output().expect("run zerobp synth")
}

#[test]
fn synth_is_deterministic_and_readable() {
    let dir = tempfile::tempdir().expect("tempdir");
    let (a, b, c) = (dir.path().join("a"), dir.path().join("b"), dir.path().join("c"));
    let o = synth(&a, 7);
    assert!(o.status.success(), "{:?}", text(&o));
    assert!(text(&o).1.contains("[4/4]"), "progress is shown: {}", text(&o).1);
    assert!(synth(&b, 7).status.success());
    assert!(synth(&c, 8).status.success());
    let (fa, fb, fc) = (files(&a), files(&b), files(&c));
    assert_eq!(fa.keys().collect::<Vec<_>>(), fb.keys().collect::<Vec<_>>());
    for (k, v) in &fa {
        assert!(fb[k] == *v, "{} differs between two runs with the same seed", k.display());
    }
    let depth = Path::new("test/000001/depth/000000.png");
    assert_ne!(fa[depth], fc[depth], "another seed, another pile");

    // Read everything back through the BOP loader.
    let ds = zerobp_bop::dataset::Dataset::open(&a, "test").expect("open dataset");
    let frames = ds.frames();
    assert_eq!(frames.len(), 4);
    let info = zerobp_bop::dataset::models_info(&a).expect("models_info");
    assert_eq!(info.len(), 2);
    for f in frames {
        assert!((4..=6).contains(&f.gt.len()));
        assert_eq!(f.gt.len(), f.gt_info.len());
        assert_eq!(f.gt.len(), f.mask_visib_paths.len());
        let d = ds.read_depth_mm(f).expect("depth");
        assert_eq!((d.width, d.height), (256, 208));
        let valid = d.depth_mm.iter().filter(|&&z| z > 0.0).count();
        assert!(valid > 256 * 208 / 2, "mostly valid depth: {valid}");
        for (k, g) in f.gt.iter().enumerate() {
            let pose = g.camera_from_model().expect("proper rotation");
            assert!(pose.translation.vector.z > 0.1, "in front of the camera");
            let mask = ds.read_mask(&f.mask_visib_paths[k]).expect("mask");
            let visible = mask.iter().filter(|&&m| m > 0).count() as u64;
            assert_eq!(visible, f.gt_info[k].px_count_visib);
        }
    }
    for obj_id in [1, 2] {
        let ply = zerobp_bop::dataset::model_path(&a, obj_id);
        let m = zerobp_cad::load::load_mesh(&ply, zerobp_cad::load::Units::Millimetres).expect("model PLY");
        assert!((m.mesh.diameter() * 1000.0 - info[&obj_id].diameter).abs() < 0.01);
    }
}

#[test]
fn synth_rejects_bad_options_clearly() {
    let dir = tempfile::tempdir().expect("tempdir");
    let o = run(&["synth", "--out", dir.path().to_str().expect("utf8")]);
    assert!(!o.status.success());
    assert!(text(&o).1.contains("nothing to synthesise"), "{:?}", text(&o));
    let o = run(&["synth", "--out", dir.path().to_str().expect("utf8"), "--procedural", "1", "--count", "9..3"]);
    assert!(text(&o).1.contains("--count"), "{:?}", text(&o));
    let o = run(&["synth", "--out", dir.path().to_str().expect("utf8"), "--part", "/nonexistent.stl"]);
    assert!(text(&o).1.contains("/nonexistent.stl"), "{:?}", text(&o));
}
