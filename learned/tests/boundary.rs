//! The boundary network through ort: a bad manifest is a named error, and
//! the committed network (`models/boundary/manifest.json`) runs on a frame
//! of the host's own making and sees the step between two plates where
//! the geometric segmentation sees one surface.
//!
//! ONNX Runtime missing = failure with the fix, unless `ZEROBP_SKIP_ORT=1`
//! (then SKIPPED), as in `parity.rs`.

use std::path::{Path, PathBuf};

use zerobp_core::frame::depth::DepthFrame;
use zerobp_core::frame::segment::BoundaryMap;
use zerobp_core::geometry::camera::Intrinsics;
use zerobp_learned::{BoundaryError, BoundaryNet, locate_library};

fn root() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("..")
}

#[test]
fn a_missing_or_damaged_network_is_a_named_error() {
    let dir = tempfile::tempdir().expect("tempdir");
    let missing = dir.path().join("nothing.json");
    let e = BoundaryNet::open(&missing, None, 1).expect_err("no manifest");
    assert!(e.to_string().contains("nothing.json"), "{e}");
    let manifest = dir.path().join("manifest.json");
    std::fs::write(dir.path().join("boundary.onnx"), b"not a graph").expect("write");
    std::fs::write(&manifest, r#"{"format": "zerobp-boundary-onnx v1", "file": "boundary.onnx", "sha256": "00"}"#)
        .expect("write");
    let e = BoundaryNet::open(&manifest, None, 1).expect_err("checksum");
    assert!(matches!(e, BoundaryError::Manifest(_)) && e.to_string().contains("boundary.onnx"), "{e}");
    std::fs::write(&manifest, r#"{"format": "something else", "file": "boundary.onnx", "sha256": "00"}"#)
        .expect("write");
    let e = BoundaryNet::open(&manifest, None, 1).expect_err("format");
    assert!(e.to_string().contains("something else"), "{e}");
}

#[test]
fn the_committed_network_sees_a_step_between_two_plates() {
    let manifest = root().join(zerobp_learned::DEFAULT_BOUNDARY_MANIFEST);
    if !manifest.is_file() {
        println!("SKIPPED: no {} (models/README.md, boundary network)", manifest.display());
        return;
    }
    if let Err(e) = locate_library(None) {
        if std::env::var("ZEROBP_SKIP_ORT").is_ok_and(|v| v == "1") {
            println!("SKIPPED (ZEROBP_SKIP_ORT=1): {e}");
            return;
        }
        panic!("{e}\n(set ZEROBP_SKIP_ORT=1 to skip the ONNX Runtime tests)");
    }
    let net = BoundaryNet::open(&manifest, None, 1).unwrap_or_else(|e| panic!("{e}"));
    // A floor at 0.5 m, two 60 mm plates side by side on it, 20 mm and
    // 22 mm thick: a 2 mm step at u = 160, under the region growing's
    // tangent-plane tolerance (1.5 mm + 0.2 % of the depth).
    let k = Intrinsics { width: 320, height: 240, fx: 540.0, fy: 540.0, cx: 160.0, cy: 120.0 };
    let mut d = vec![0.5f32; 320 * 240];
    for v in 60..180usize {
        for u in 100..220usize {
            d[v * 320 + u] = if u < 160 { 0.480 } else { 0.478 };
        }
    }
    let f = DepthFrame::try_new(k, d).expect("valid");
    let window = BoundaryMap::window_of([0, 0, 320, 240], 320, 240);
    let map = net.run(&f, window).unwrap_or_else(|e| panic!("{e}"));
    assert_eq!(map.logits.len(), 160 * 120);
    assert!(map.logits.iter().all(|l| l.is_finite()));
    let at = |u: u32, v: u32| map.logit_at(320, (v * 320 + u) as usize);
    let seam: f32 = (70..170).map(|v| at(159, v).max(at(160, v))).sum::<f32>() / 100.0;
    let inside: f32 = (70..170).map(|v| at(130, v)).sum::<f32>() / 100.0;
    assert!(seam > inside + 1.0, "seam {seam}, plate {inside}");
    // An odd window is refused, not run.
    assert!(matches!(net.run(&f, [1, 0, 10, 10]), Err(BoundaryError::Window { .. })));
}
