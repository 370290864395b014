//! The frames poses go out in, end to end: a camera on the flange
//! (eye-in-hand) gives the same grasp in the robot base frame as a fixed
//! camera calibrated to the same `base_from_camera`, whether the flange
//! pose comes with the trigger (TriggerAt) or from the config.

use std::path::Path;
use std::time::Duration;

use nalgebra::{Isometry3, Translation3, UnitQuaternion, Vector3};

use super::daemon::{Daemon, PtyPair, gear_piles, gear_store, plc};
use super::zerobp;

/// A pose file as the hand-eye calibration writes it (`mode`, `transform`,
/// the table); mm and w, x, y, z.
fn hand_eye_file(path: &Path, mode: &str, name: &str, t: &Isometry3<f64>) {
    let v = t.translation.vector * 1000.0;
    let q = t.rotation;
    std::fs::write(
        path,
        format!(
            "mode = \"{mode}\"\ntransform = \"{name}\"\n\n[{name}]\ntranslation_mm = [{:.9}, {:.9}, {:.9}]\n\
             quaternion_wxyz = [{:.12}, {:.12}, {:.12}, {:.12}]\n",
            v.x, v.y, v.z, q.w, q.i, q.j, q.k
        ),
    )
    .expect("write the hand-eye file");
}

fn config(dir: &Path, device: &Path, robot: &str) -> std::path::PathBuf {
    let cfg = dir.join("zerobp.toml");
    std::fs::write(
        &cfg,
        format!(
            "[camera]\nsource = \"sim\"\npart = \"gear\"\ncount = [4, 5]\nseed = 3\nscale = 0.5\n\n[link]\ndevice = \"{}\"\n\n\
             [cycle]\nbudget_ms = 30000\ncapture_ms = 15000\nestimate_ms = 25000\nreply_ms = 500\nmax_instances = 4\n\n\
             [store]\ndir = \"{}\"\n\n[parts]\n7 = \"gear\"\n\n[robot]\n{robot}\n",
            device.display(),
            dir.join("store").display()
        ),
    )
    .expect("config");
    cfg
}

/// Starts the daemon on `robot`'s config, sends the triggers of each
/// `zerobp plc` argument list in turn, stops it; every cycle line.
fn cycles(dir: &Path, robot: &str, sessions: &[&[&str]]) -> (Vec<serde_json::Value>, String) {
    let pty = PtyPair::start(dir);
    let cfg = config(dir, &pty.daemon, robot);
    let mut d = Daemon::start(&cfg, &[]);
    d.wait_log("link up", 1, Duration::from_secs(60));
    let mut lines = Vec::new();
    for args in sessions {
        let mut a = vec!["--part", "7", "--count", "1", "--timeout-ms", "60000"];
        a.extend_from_slice(args);
        lines.extend(plc(&pty.plc, &a).0);
    }
    assert!(d.stop().success(), "clean exit on SIGTERM:\n{}", d.log());
    (lines, d.log())
}

fn grasp(l: &serde_json::Value, log: &str) -> [f64; 7] {
    assert_eq!(l["status"], "OK", "{l}\n{log}");
    let g = l["grasp"].as_array().unwrap_or_else(|| panic!("no grasp: {l}"));
    std::array::from_fn(|i| g[i].as_f64().unwrap_or(f64::NAN))
}

fn assert_same_grasp(a: &[f64; 7], b: &[f64; 7], what: &str) {
    let dt = ((a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2) + (a[2] - b[2]).powi(2)).sqrt();
    let dq: f64 = (3..7).map(|i| (a[i] - b[i]).abs()).fold(0.0, f64::max);
    assert!(dt < 0.05 && dq < 1e-4, "{what}: {a:?} vs {b:?} ({dt:.4} mm, {dq:.2e})");
}

#[test]
fn eye_in_hand_composes_the_flange_pose_of_the_trigger_or_the_config() {
    let dir = tempfile::tempdir().expect("tempdir");
    gear_store(dir.path());
    // The camera 100 mm out on the flange, turned 90° about the flange's z;
    // the flange 900 mm over the base, pointing down. The wire carries the
    // flange pose in f32: these values are exact there.
    let flange_from_camera = Isometry3::from_parts(
        Translation3::new(0.0, 0.05, 0.1),
        UnitQuaternion::from_axis_angle(&Vector3::z_axis(), std::f64::consts::FRAC_PI_2),
    );
    let base_from_flange = Isometry3::from_parts(
        Translation3::new(0.35, -0.0125, 0.9),
        UnitQuaternion::from_axis_angle(&Vector3::x_axis(), std::f64::consts::PI),
    );
    let flange_arg = "--flange=350,-12.5,900,0,1,0,0";
    let fixed = dir.path().join("base_from_camera.toml");
    hand_eye_file(&fixed, "eye-to-hand", "base_from_camera", &(base_from_flange * flange_from_camera));
    let on_flange = dir.path().join("flange_from_camera.toml");
    hand_eye_file(&on_flange, "eye-in-hand", "flange_from_camera", &flange_from_camera);

    // A fixed camera calibrated to the composed transform: the reference.
    let (lines, log) = cycles(dir.path(), &format!("base_from_camera = \"{}\"", fixed.display()), &[&[]]);
    let reference = grasp(&lines[0], &log);
    // The camera is 800 mm over the base, looking down: the grasp is below it.
    assert!(reference[2] > 0.0 && reference[2] < 800.0, "a grasp below the camera: {reference:?}");

    // On the flange: the pose of each TriggerAt; a plain Trigger without a
    // configured capture pose is Fault(Config), without a pose.
    let robot = format!("flange_from_camera = \"{}\"", on_flange.display());
    let (lines, log) = cycles(dir.path(), &robot, &[&[flange_arg, "--first-seq", "1"], &["--first-seq", "2"]]);
    assert_same_grasp(&grasp(&lines[0], &log), &reference, "TriggerAt on the flange vs the fixed camera");
    assert_eq!(lines[1]["code"], 203, "Fault(Config): {}\n{log}", lines[1]);
    assert!(lines[1]["grasp"].is_null());
    let text = lines[1]["fault_text"].as_str().unwrap_or("");
    assert!(text.contains("TriggerAt") && text.contains("robot.capture_flange"), "{text}");
    assert!(log.contains("camera on the flange"), "said at startup:\n{log}");

    // A taught capture pose in the config serves plain Triggers.
    let robot = format!(
        "{robot}\ncapture_flange = {{ translation_mm = [350.0, -12.5, 900.0], quaternion_wxyz = [0.0, 1.0, 0.0, 0.0] }}"
    );
    let (lines, log) = cycles(dir.path(), &robot, &[&[]]);
    assert_same_grasp(&grasp(&lines[0], &log), &reference, "robot.capture_flange vs the fixed camera");

    // The files are checked against the keys they are given as.
    let wrong =
        config(dir.path(), &dir.path().join("nowhere"), &format!("base_from_camera = \"{}\"", on_flange.display()));
    let o = zerobp().args(["daemon", "--check", "--config", wrong.to_str().expect("utf8")]).output().expect("check");
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(!o.status.success() && err.contains("robot.flange_from_camera instead"), "{err}");
}

/// `camera_from_bin` of image 0 of scene 1 of a synthetic dataset, as the
/// config's translation_mm and quaternion_wxyz, moved by `shift_mm` along
/// the bin's x.
fn recorded_box(ds: &Path, shift_mm: f64) -> (String, String) {
    let cams: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(ds.join("test/000001/scene_camera.json")).expect("scene_camera.json"),
    )
    .expect("json");
    let r: Vec<f64> = cams["0"]["cam_R_w2c"].as_array().expect("R").iter().filter_map(|v| v.as_f64()).collect();
    let t: Vec<f64> = cams["0"]["cam_t_w2c"].as_array().expect("t").iter().filter_map(|v| v.as_f64()).collect();
    let rot = nalgebra::Rotation3::from_matrix(&nalgebra::Matrix3::from_row_slice(&r));
    let q = UnitQuaternion::from_rotation_matrix(&rot);
    let t = Vector3::new(t[0], t[1], t[2]) + rot * Vector3::new(shift_mm, 0.0, 0.0);
    (format!("[{}, {}, {}]", t.x, t.y, t.z), format!("[{}, {}, {}, {}]", q.w, q.i, q.j, q.k))
}

#[test]
fn a_configured_bin_is_used_and_a_moved_one_is_no_pick_bin_not_found() {
    let dir = tempfile::tempdir().expect("tempdir");
    let ds = gear_piles(dir.path(), 2, "4..5", 5, &["--camera-jitter-deg", "0"]);
    let store = gear_store(dir.path());
    let inner: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(ds.join("test/000001/scene_bin.json")).expect("scene_bin.json"))
            .expect("json");
    let inner = inner["inner_mm"].to_string();
    let run = |shift_mm: f64| {
        let pty = PtyPair::start(dir.path());
        let (t, q) = recorded_box(&ds, shift_mm);
        let cfg = dir.path().join("zerobp.toml");
        std::fs::write(
            &cfg,
            format!(
                "[camera]\nsource = \"replay\"\ndataset = \"{}\"\n\n[link]\ndevice = \"{}\"\n\n\
                 [cycle]\nbudget_ms = 30000\ncapture_ms = 15000\nestimate_ms = 25000\nreply_ms = 500\nmax_instances = 3\n\n\
                 [store]\ndir = \"{}\"\n\n[parts]\n1 = \"gear\"\n\n[robot]\nframe = \"bin\"\n\n\
                 [bin.box]\nframe = \"camera\"\ntranslation_mm = {t}\nquaternion_wxyz = {q}\ninner_mm = {inner}\n",
                ds.display(),
                pty.daemon.display(),
                store.display()
            ),
        )
        .expect("config");
        let mut d = Daemon::start(&cfg, &[]);
        d.wait_log("link up", 1, Duration::from_secs(60));
        let (lines, _) = plc(&pty.plc, &["--part", "1", "--count", "2", "--timeout-ms", "60000"]);
        assert!(d.stop().success(), "clean exit on SIGTERM:\n{}", d.log());
        (lines, d.log())
    };
    // Where it is (the camera of image 1 is 5 mm off image 0's): used.
    let (lines, log) = run(0.0);
    for l in &lines {
        assert_ne!(l["status"], "NoPick(BinNotFound)", "{l}\n{log}");
        assert!(l["status"] == "OK" || l["status"].as_str().is_some_and(|s| s.starts_with("NoPick")), "{l}\n{log}");
    }
    assert!(lines.iter().any(|l| l["status"] == "OK"), "{lines:?}\n{log}");
    // Configured 30 mm off: every frame says the bin moved, and how far.
    let (lines, log) = run(30.0);
    for l in &lines {
        assert_eq!(l["status"], "NoPick(BinNotFound)", "{l}\n{log}");
        assert!(l["grasp"].is_null());
    }
    let said: Vec<f64> = log
        .lines()
        .filter(|l| l.contains("WARN") && l.contains("not where [bin.box] puts it"))
        .filter_map(|l| l.split("moved about ").nth(1)?.split(' ').next()?.parse().ok())
        .collect();
    assert_eq!(said.len(), 2, "a warning per frame with the distance:\n{log}");
    assert!(said.iter().all(|m| (22.0..=38.0).contains(m)), "moved {said:?} mm, configured 30 mm off:\n{log}");
}
