//! `zerobp calibrate hand-eye` on synthetic pose pairs of a known cell.

use nalgebra::{Translation3, UnitQuaternion, Vector3};
use zerobp_calibration::files::{pairs_json, parse_hand_eye_toml};
use zerobp_calibration::handeye::{HandEyeMode, PosePair};
use zerobp_core::geometry::transform::{Rigid3, rotation_error, translation_error};
use zerobp_core::rng::SplitMix64;

use super::{run, text};

fn rigid(w: [f64; 3], t: [f64; 3]) -> Rigid3 {
    Rigid3::from_parts(Translation3::new(t[0], t[1], t[2]), UnitQuaternion::from_scaled_axis(Vector3::from(w)))
}

/// 15 stations of an eye-to-hand cell (camera 0.8 m above the stations),
/// noise 0.1 mm / 0.02° RMS on every pose.
fn eye_to_hand_pairs(base_from_camera: &Rigid3, flange_from_target: &Rigid3) -> Vec<PosePair> {
    let mut rng = SplitMix64::new(2026);
    // A perturbation with RMS angle 0.02° and RMS offset 0.1 mm.
    let noisy = |t: Rigid3, rng: &mut SplitMix64| {
        let mut g = |sigma: f64| [rng.normal(), rng.normal(), rng.normal()].map(|v| v * sigma / 3f64.sqrt());
        let w = g(0.02f64.to_radians());
        t * rigid(w, g(1e-4))
    };
    (0..15)
        .map(|_| {
            let mut u = || 2.0 * rng.next_f64() - 1.0;
            let base_from_flange =
                rigid([0.5 * u(), 0.5 * u(), 1.5 * u()], [0.5 + 0.15 * u(), 0.15 * u(), 0.4 + 0.15 * u()]);
            let camera_from_target = base_from_camera.inverse() * base_from_flange * flange_from_target;
            PosePair {
                base_from_flange: noisy(base_from_flange, &mut rng),
                camera_from_target: noisy(camera_from_target, &mut rng),
            }
        })
        .collect()
}

#[test]
fn hand_eye_writes_base_from_camera_within_half_a_millimetre() {
    let dir = tempfile::tempdir().expect("tempdir");
    let base_from_camera = rigid([std::f64::consts::PI, 0.0, 0.2], [0.55, 0.02, 1.2]);
    let flange_from_target = rigid([0.0, 0.0, 0.3], [0.01, -0.02, 0.05]);
    let pairs = eye_to_hand_pairs(&base_from_camera, &flange_from_target);
    let pairs_path = dir.path().join("pairs.json");
    std::fs::write(&pairs_path, pairs_json(None, &pairs)).expect("write pairs");
    let out = dir.path().join("base_from_camera.toml");

    let o = run(&[
        "calibrate",
        "hand-eye",
        "--pairs",
        pairs_path.to_str().expect("utf8"),
        "--out",
        out.to_str().expect("utf8"),
        "--mode",
        "eye-to-hand",
    ]);
    let (stdout, stderr) = text(&o);
    assert!(o.status.success(), "{stdout}{stderr}");
    assert!(stdout.contains("EyeToHand: base_from_camera (15 pairs)"), "{stdout}");
    assert!(stdout.contains("residuals    RMS"), "{stdout}");
    assert!(stdout.contains("expected     error") && !stdout.contains("warning "), "{stdout}");

    let toml = std::fs::read_to_string(&out).expect("output written");
    assert!(toml.contains("[base_from_camera]") && toml.contains("quaternion_wxyz"), "{toml}");
    assert!(toml.contains("expected_translation_mm = ") && toml.contains("warnings = []"), "{toml}");
    let (mode, solved) = parse_hand_eye_toml(&toml).expect("the output reads back");
    assert_eq!(mode, HandEyeMode::EyeToHand);
    let (dr, dt) =
        (rotation_error(&solved, &base_from_camera).to_degrees(), translation_error(&solved, &base_from_camera) * 1e3);
    assert!(dr < 0.1 && dt < 0.5, "{dr:.4}° {dt:.4} mm");
}

#[test]
fn degenerate_or_broken_pairs_fail_clearly_and_write_nothing() {
    let dir = tempfile::tempdir().expect("tempdir");
    let out = dir.path().join("out.toml");
    let base_from_camera = rigid([std::f64::consts::PI, 0.0, 0.0], [0.5, 0.0, 1.2]);
    // Only turns about the vertical: the height of the camera is unobservable.
    let pairs: Vec<PosePair> = (0..8)
        .map(|k| {
            let base_from_flange = rigid([0.0, 0.0, 0.4 * k as f64], [0.4 + 0.03 * k as f64, 0.02 * k as f64, 0.4]);
            PosePair { base_from_flange, camera_from_target: base_from_camera.inverse() * base_from_flange }
        })
        .collect();
    let pairs_path = dir.path().join("pairs.json");
    std::fs::write(&pairs_path, pairs_json(Some(HandEyeMode::EyeToHand), &pairs)).expect("write");
    let args = |p: &std::path::Path| {
        vec![
            "calibrate".to_string(),
            "hand-eye".into(),
            "--pairs".into(),
            p.to_str().expect("utf8").into(),
            "--out".into(),
            out.to_str().expect("utf8").into(),
        ]
    };
    let o = run(&args(&pairs_path).iter().map(String::as_str).collect::<Vec<_>>());
    let (_, err) = text(&o);
    assert!(!o.status.success());
    assert!(err.contains("degenerate motions") && err.contains("two different axes"), "{err}");
    assert!(!out.exists());

    std::fs::write(&pairs_path, r#"{"pairs": [{"base_from_flange": {"translation_mm": [0, 0, 0], "quaternion_wxyz": [2, 0, 0, 0]}, "camera_from_target": {"translation_mm": [0, 0, 0], "quaternion_wxyz": [1, 0, 0, 0]}}]}"#)
        .expect("write");
    let o = run(&args(&pairs_path).iter().map(String::as_str).collect::<Vec<_>>());
    let (_, err) = text(&o);
    assert!(!o.status.success());
    assert!(err.contains("pairs.json") && err.contains("pairs[0].base_from_flange"), "{err}");

    let mut eye_in_hand = args(&pairs_path);
    eye_in_hand.extend(["--mode".into(), "eye-in-hand".into()]);
    std::fs::write(&pairs_path, pairs_json(Some(HandEyeMode::EyeToHand), &pairs)).expect("write");
    let o = run(&eye_in_hand.iter().map(String::as_str).collect::<Vec<_>>());
    assert!(text(&o).1.contains("contradicts"), "{:?}", text(&o));
}
