//! Field updates of CAD models: `zerobp cad install` into a running
//! daemon's store, taken without a restart; a bad new model leaves the old
//! one serving; an installer killed at any moment leaves the old or the new
//! part, never half of one.

use std::path::Path;
use std::time::{Duration, Instant};

use super::daemon::{Daemon, PtyPair, exec_config, plc, write_flat_frame};
use super::{shared_part, zerobp};

fn install(store: &Path, mesh: &Path, id: &str) -> std::process::Output {
    zerobp()
        .args(["cad", "install", mesh.to_str().expect("utf8"), "--id", id, "--store", store.to_str().expect("utf8")])
        .output()
        .expect("cad install")
}

fn installed(store: &Path) -> Vec<serde_json::Value> {
    let o = zerobp()
        .args(["cad", "installed", "--json", "--store", store.to_str().expect("utf8")])
        .output()
        .expect("cad installed");
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    serde_json::from_slice(&o.stdout).expect("json")
}

#[test]
fn a_running_daemon_takes_a_new_part_and_keeps_the_old_one_when_the_new_is_bad() {
    let dir = tempfile::tempdir().expect("tempdir");
    let frames = dir.path().join("frame");
    write_flat_frame(&frames);
    let store = dir.path().join("store");
    let o = zerobp()
        .args([
            "cad",
            "prepare",
            shared_part("itodd/obj_10.stl").to_str().expect("utf8"),
            "--name",
            "nothing-installed",
        ])
        .args(["--store", store.to_str().expect("utf8")])
        .output()
        .expect("prepare");
    assert!(o.status.success());
    let pty = PtyPair::start(dir.path());
    let cfg = exec_config(dir.path(), &pty.daemon, &format!("cp {}/* \"$0\"", frames.display()), "");
    let mut d = Daemon::start(&cfg, &[]);
    d.wait_log("link up", 1, Duration::from_secs(30));
    let (l, _) = plc(&pty.plc, &["--part", "9", "--first-seq", "1"]);
    assert_eq!(l[0]["status"], "NoPick(UnknownPart)", "{l:?}");

    let o = install(&store, &shared_part("itodd/obj_04.stl"), "9");
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    d.wait_log("now serving the newly installed model", 1, Duration::from_secs(20));
    let (l, _) = plc(&pty.plc, &["--part", "9", "--first-seq", "2"]);
    let status = l[0]["status"].as_str().unwrap_or("");
    assert!(status.starts_with("NoPick") && status != "NoPick(UnknownPart)", "part 9 is served now: {l:?}");

    // The installed artifact is damaged (a disk error, a hand edit): the
    // daemon refuses it and keeps serving the model it has.
    let rows = installed(&store);
    let model = rows[0]["model"].as_str().expect("model").to_string();
    let artifact = store.join(format!("{model}.zbpm"));
    let mut bytes = std::fs::read(&artifact).expect("artifact");
    let n = bytes.len();
    bytes[n / 3] ^= 0x55;
    std::fs::write(&artifact, &bytes).expect("damage");
    let _ = std::process::Command::new("kill").args(["-HUP", &d_pid(&d)]).status();
    d.wait_log("keeping the previous model", 1, Duration::from_secs(20));
    let (l, _) = plc(&pty.plc, &["--part", "9", "--first-seq", "3"]);
    assert_ne!(l[0]["status"], "NoPick(UnknownPart)", "the old model still serves: {l:?}");
    assert_eq!(installed(&store)[0]["ok"], false, "cad installed reports the damage");
    assert!(d.stop().success());
}

fn d_pid(d: &Daemon) -> String {
    d.pid().to_string()
}

#[test]
fn an_installer_killed_at_any_moment_leaves_the_old_or_the_new_part() {
    let dir = tempfile::tempdir().expect("tempdir");
    let store = dir.path().join("store");
    let meshes = [shared_part("itodd/obj_10.stl"), shared_part("itodd/obj_04.stl")];
    let o = install(&store, &meshes[0], "3");
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    // How long one install takes here, to spread the kills over it.
    let t = Instant::now();
    assert!(install(&store, &meshes[1], "3").status.success());
    let full = t.elapsed().as_millis() as u64;
    let mut state = 0x2545_f491_4f6c_dd1d_u64;
    let (mut killed, mut finished) = (0, 0);
    for k in 0..16 {
        state ^= state << 13;
        state ^= state >> 7;
        state ^= state << 17;
        let delay = state % (full + 1);
        let before = installed(&store);
        let mut child = zerobp()
            .args(["cad", "install", meshes[k % 2].to_str().expect("utf8"), "--id", "3"])
            .args(["--store", store.to_str().expect("utf8")])
            .stdout(std::process::Stdio::null())
            .stderr(std::process::Stdio::null())
            .spawn()
            .expect("spawn install");
        std::thread::sleep(Duration::from_millis(delay));
        match child.try_wait().expect("wait") {
            Some(_) => finished += 1,
            None => {
                let _ = child.kill();
                killed += 1;
            }
        }
        let _ = child.wait();
        let after = installed(&store);
        assert_eq!(after.len(), 1, "{after:?}");
        assert_eq!(after[0]["ok"], true, "kill #{k} after {delay} ms left a damaged part: {after:?}");
        let model = after[0]["model"].as_str().unwrap_or("");
        let was = before[0]["model"].as_str().unwrap_or("");
        assert!(model == was || model.starts_with(if k % 2 == 0 { "obj_10" } else { "obj_04" }), "old or new");
    }
    eprintln!("{killed} installs killed midway, {finished} finished (one install takes {full} ms here)");
    assert!(killed >= 4, "the kills should mostly land inside an install");
}

/// `cad install --learned-manifest` runs the network's model-side backbone
/// once and stores its features with the part (fp32 and int8 graphs), and
/// `cad info` lists them; a part the network cannot take installs anyway.
#[test]
fn an_install_caches_the_learned_backbone_features() {
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("..");
    let manifest = root.join("models/manifest.json");
    if let Err(e) = zerobp_learned::locate_library(None) {
        if std::env::var("ZEROBP_SKIP_ORT").is_ok_and(|v| v == "1") {
            println!("SKIPPED (ZEROBP_SKIP_ORT=1): {e}");
            return;
        }
        panic!("{e}\n(set ZEROBP_SKIP_ORT=1 to skip the ONNX Runtime tests)");
    }
    let dir = tempfile::tempdir().expect("tempdir");
    let store = dir.path().join("store");
    let learned = |part: &str, id: &str| {
        zerobp()
            .args(["cad", "install", shared_part(part).to_str().expect("utf8"), "--id", id])
            .args(["--store", store.to_str().expect("utf8"), "--learned-manifest", manifest.to_str().expect("utf8")])
            .output()
            .expect("cad install")
    };
    let o = learned("itodd/obj_10.stl", "3");
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(o.status.success(), "{err}");
    assert!(err.contains("caching the learned backbone features"), "{err}");
    let model = installed(&store)[0]["model"].as_str().expect("model").to_owned();
    let o = zerobp()
        .args(["cad", "info", &model, "--json", "--store", store.to_str().expect("utf8")])
        .output()
        .expect("cad info");
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let v: serde_json::Value = serde_json::from_slice(&o.stdout).expect("json");
    let blocks: Vec<&str> =
        v["descriptors"].as_array().expect("descriptors").iter().filter_map(|d| d.as_str()).collect();
    assert!(blocks.iter().any(|b| b.starts_with("fpfh")), "{blocks:?}");
    for precision in ["fp32", "int8"] {
        assert!(blocks.iter().any(|b| b.contains(precision)), "no {precision} backbone block in {blocks:?}");
    }
}
