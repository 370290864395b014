//! The fault matrix: one daemon over a socat pty pair with an `exec` camera
//! that copies a synthetic bin frame (so cycles produce real poses), and
//! each fault injected in turn. For every fault the table records cycles
//! run, faults injected, the status codes the PLC received, stale or
//! duplicate poses (must be 0) and the time to recover. It asserts the
//! invariants and writes the table to `target/fault-matrix.md`
//! (BENCHMARKS.md quotes it).

use std::collections::BTreeMap;
use std::path::Path;
use std::time::{Duration, Instant};

use super::daemon::{Daemon, PtyPair, plc};
use super::{shared_part, zerobp};

#[derive(Default)]
struct Row {
    cycles: u64,
    injected: String,
    codes: BTreeMap<String, u64>,
    stale: u64,
    duplicate: u64,
    recover_ms: Option<f64>,
}

impl Row {
    fn add(&mut self, lines: &[serde_json::Value], summary: &serde_json::Value) {
        for l in lines {
            self.cycles += 1;
            *self.codes.entry(l["status"].as_str().unwrap_or("?").to_string()).or_default() += 1;
        }
        self.stale += counter(summary, "stale_poses");
        self.duplicate += counter(summary, "duplicate_poses");
    }
}

/// A counter of the PLC's summary line: a missing or non-numeric one is a
/// failure, never a silent zero.
fn counter(summary: &serde_json::Value, key: &str) -> u64 {
    summary[key].as_u64().unwrap_or_else(|| panic!("the PLC summary has no numeric {key:?}: {summary}"))
}

fn ok_or_nopick(l: &serde_json::Value) -> bool {
    let s = l["status"].as_str().unwrap_or("");
    s == "OK" || (s.starts_with("NoPick") && s != "NoPick(UnknownPart)")
}

fn sh(cmd: &str) {
    let s = std::process::Command::new("sh").args(["-c", cmd]).status().expect("sh");
    assert!(s.success(), "{cmd}");
}

#[test]
fn fault_matrix() {
    let dir = tempfile::tempdir().expect("tempdir");
    let d = dir.path();
    // The gear: flat faces, so it gets automatic suction grasps.
    let part = shared_part("sileane/gear.stl");
    // The same gear with another 80-byte STL header: a new version of the
    // part (another sha256) with the same geometry, for the kill tests.
    let other = d.join("gear-v2.stl");
    let mut bytes = std::fs::read(&part).expect("gear");
    bytes[..20].copy_from_slice(b"zerobp gear rev. 2  ");
    std::fs::write(&other, bytes).expect("gear v2");
    let store = d.join("store");
    let s = store.to_str().expect("utf8");
    // A synthetic bin frame for the exec camera to hand over.
    let o = zerobp()
        .args(["synth", "--part", part.to_str().expect("utf8"), "--images", "1", "--count", "4..6", "--seed", "3"])
        .args(["--width", "480", "--height", "384", "--focal", "406", "--no-gray"])
        .args(["--out", d.join("ds").to_str().expect("utf8")])
        .output()
        .expect("synth");
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let frame = d.join("frame");
    std::fs::create_dir_all(&frame).expect("dir");
    std::fs::copy(d.join("ds/test/000001/depth/000000.png"), frame.join("depth.png")).expect("copy");
    std::fs::copy(d.join("ds/camera.json"), frame.join("camera.json")).expect("copy");
    let o = zerobp().args(["cad", "install", part.to_str().expect("utf8"), "--id", "1", "--store", s]).output();
    assert!(o.expect("install").status.success());
    // The camera hangs while HANG exists and fails while FAIL exists.
    let flag = |n: &str| d.join(n).display().to_string();
    let camera = format!(
        "if [ -e {h} ]; then sleep 5; fi; if [ -e {f} ]; then echo 'sensor offline' >&2; exit 2; fi; cp {fr}/* \"$0\"",
        h = flag("HANG"),
        f = flag("FAIL"),
        fr = frame.display()
    );
    let mut pty = PtyPair::start(d);
    let he = d.join("he.toml");
    std::fs::write(&he, "translation_mm = [0.0, 0.0, 1000.0]\nquaternion_wxyz = [0.0, 1.0, 0.0, 0.0]\n").expect("he");
    let cfg = d.join("zerobp.toml");
    std::fs::write(
        &cfg,
        format!(
            "[camera]\nsource = \"exec\"\ncommand = [\"sh\", \"-c\", {camera:?}, \"{{out}}\"]\ntimeout_ms = 500\n\n\
             [link]\ndevice = \"{}\"\nheartbeat_interval_ms = 100\nheartbeat_timeout_ms = 400\nreopen_interval_ms = 50\n\n\
             [cycle]\nbudget_ms = 8000\ncapture_ms = 1000\nestimate_ms = 7000\nreply_ms = 300\nmax_instances = 3\n\n\
             [store]\ndir = \"{s}\"\n\n[parts]\n2 = \"missing-model\"\n\n[robot]\nbase_from_camera = \"{}\"\n\n\
             [pick]\nmin_score = 0.0\nmax_reach_mm = 5000.0\n",
            pty.daemon.display(),
            he.display()
        ),
    )
    .expect("config");
    let mut daemon = Daemon::start(&cfg, &[]);
    daemon.wait_log("link up", 1, Duration::from_secs(30));
    let mut rows: Vec<(&str, Row)> = Vec::new();
    let mut seq = 1u32;
    let session = |args: &[&str], count: u32, seq: &mut u32| {
        let first = seq.to_string();
        let n = count.to_string();
        let mut all = vec!["--count", &n, "--first-seq", &first];
        all.extend_from_slice(args);
        let r = plc(&pty_plc(d), &all);
        *seq += count;
        r
    };

    // Baseline.
    let mut row = Row { injected: "—".into(), ..Row::default() };
    let (l, sum) = session(&[], 4, &mut seq);
    assert!(l.iter().all(ok_or_nopick), "{l:?}\n{}", daemon.log());
    assert!(l.iter().any(|l| l["status"] == "OK"), "the synthetic bin gives poses: {l:?}");
    row.add(&l, &sum);
    rows.push(("none (baseline)", row));

    // Camera hangs past its timeout, then fails outright, then recovers.
    let mut row = Row { injected: "2 hangs, 2 failures".into(), ..Row::default() };
    sh(&format!("touch {}", flag("HANG")));
    let (l, sum) = session(&[], 2, &mut seq);
    assert!(l.iter().all(|l| l["code"] == 200), "Fault(Camera): {l:?}");
    row.add(&l, &sum);
    sh(&format!("rm {}; touch {}", flag("HANG"), flag("FAIL")));
    let (l, sum) = session(&[], 2, &mut seq);
    assert!(l.iter().all(|l| l["code"] == 200 && l["fault_text"].as_str().unwrap_or("").contains("sensor offline")));
    row.add(&l, &sum);
    sh(&format!("rm {}", flag("FAIL")));
    let t = Instant::now();
    let (l, sum) = session(&[], 2, &mut seq);
    assert!(l.iter().all(ok_or_nopick), "{l:?}");
    row.recover_ms = Some(t.elapsed().as_secs_f64() * 1e3 / 2.0);
    row.add(&l, &sum);
    rows.push(("camera timeout / failure", row));

    // A noisy line: the PLC's frames corrupted at 1 % and 10 %, with retries.
    for (name, permille) in [("corrupt frames 1 %", "10"), ("corrupt frames 10 %", "100")] {
        let (l, sum) =
            session(&["--corrupt-permille", permille, "--retries", "6", "--timeout-ms", "2500"], 12, &mut seq);
        let mut row = Row {
            injected: format!(
                "{} corrupted frames, {} re-sent triggers",
                counter(&sum, "corrupted_sent"),
                counter(&sum, "retries_used")
            ),
            ..Row::default()
        };
        assert_eq!(sum["timeouts"], 0, "every trigger answered in the end: {l:?}");
        assert!(l.iter().all(ok_or_nopick), "{l:?}");
        row.add(&l, &sum);
        rows.push((name, row));
    }

    // Unplug the cable, plug it back in.
    let mut row = Row { injected: "1 unplug (500 ms)".into(), ..Row::default() };
    pty.unplug();
    daemon.wait_log("link down", 1, Duration::from_secs(5));
    std::thread::sleep(Duration::from_millis(500));
    let _replugged = PtyPair::start(d);
    let t = Instant::now();
    daemon.wait_log("link up", 2, Duration::from_secs(10));
    let (l, sum) = session(&[], 2, &mut seq);
    row.recover_ms = Some(
        t.elapsed().as_secs_f64() * 1e3 - l.iter().map(|l| l["round_trip_ms"].as_f64().unwrap_or(0.0)).sum::<f64>(),
    );
    assert!(l.iter().all(ok_or_nopick), "{l:?}");
    row.add(&l, &sum);
    rows.push(("unplug / replug", row));

    // The PLC falls silent.
    let mut row = Row { injected: "1.2 s without heartbeats".into(), ..Row::default() };
    let (_, sum) = session(&["--heartbeat-ms", "0", "--duration-ms", "1200"], 0, &mut seq);
    row.add(&[], &sum);
    daemon.wait_log("link lost (no frame from the PLC", 1, Duration::from_secs(5));
    let t = Instant::now();
    let (l, sum) = session(&[], 1, &mut seq);
    daemon.wait_log("PLC heard again", 1, Duration::from_secs(5));
    row.recover_ms = Some(t.elapsed().as_secs_f64() * 1e3 - l[0]["round_trip_ms"].as_f64().unwrap_or(0.0));
    assert!(ok_or_nopick(&l[0]), "{l:?}");
    row.add(&l, &sum);
    rows.push(("heartbeat loss", row));

    // A corrupt CAD file is refused; the part keeps its model.
    let mut row = Row { injected: "1 corrupt STL".into(), ..Row::default() };
    let bad = d.join("bad.stl");
    std::fs::write(&bad, b"solid broken\nfacet normal 0 0\nendsolid\n").expect("bad");
    let o = zerobp().args(["cad", "install", bad.to_str().expect("utf8"), "--id", "1", "--store", s]).output();
    let o = o.expect("install");
    assert!(!o.status.success() && String::from_utf8_lossy(&o.stderr).contains("nothing was changed"));
    let (l, sum) = session(&[], 2, &mut seq);
    assert!(l.iter().all(ok_or_nopick), "{l:?}");
    row.add(&l, &sum);
    rows.push(("corrupt CAD file", row));

    // An install killed midway: the daemon serves the old or the new part.
    let mut row = Row { injected: "3 installs killed at 30/60/90 %".into(), ..Row::default() };
    let t = Instant::now();
    let o = zerobp().args(["cad", "install", other.to_str().expect("utf8"), "--id", "3", "--store", s]).output();
    assert!(o.expect("install").status.success());
    let full = t.elapsed();
    for frac in [0.3, 0.6, 0.9] {
        let mesh = if frac == 0.6 { &part } else { &other };
        let mut child = zerobp()
            .args(["cad", "install", mesh.to_str().expect("utf8"), "--id", "1", "--store", s])
            .stdout(std::process::Stdio::null())
            .stderr(std::process::Stdio::null())
            .spawn()
            .expect("spawn");
        std::thread::sleep(full.mul_f64(frac));
        let _ = child.kill();
        let _ = child.wait();
        let (l, sum) = session(&[], 1, &mut seq);
        assert!(ok_or_nopick(&l[0]), "after a kill at {frac}: {l:?}\n{}", daemon.log());
        row.add(&l, &sum);
    }
    rows.push(("CAD install killed midway", row));

    // A configured part whose model file is missing: Fault(Model) for it,
    // served once it is installed (noticed within a second, then loaded).
    let mut row = Row { injected: "1 part without its model file".into(), ..Row::default() };
    let (l, sum) = session(&["--part", "2"], 2, &mut seq);
    assert!(l.iter().all(|l| l["code"] == 201), "Fault(Model): {l:?}");
    assert!(l[0]["fault_text"].as_str().unwrap_or("").contains("missing-model"), "{l:?}");
    row.add(&l, &sum);
    let t = Instant::now();
    let o = zerobp().args(["cad", "install", part.to_str().expect("utf8"), "--id", "2", "--store", s]).output();
    assert!(o.expect("install").status.success());
    // The time is measured and reported above; the limit only has to hold
    // a debug build loading the part while other tests share the cores.
    daemon.wait_log("now serving the newly installed model part_id=2", 1, Duration::from_secs(30));
    let (l, sum) = session(&["--part", "2"], 1, &mut seq);
    row.recover_ms = Some(t.elapsed().as_secs_f64() * 1e3 - l[0]["round_trip_ms"].as_f64().unwrap_or(0.0));
    assert!(ok_or_nopick(&l[0]), "{l:?}");
    row.add(&l, &sum);
    rows.push(("model file missing", row));

    assert!(daemon.stop().success(), "clean exit:\n{}", daemon.log());

    // The learned backend configured, but no ONNX Runtime library: the
    // daemon says so and serves with the handcrafted backend.
    let mut row = Row { injected: "libonnxruntime missing".into(), ..Row::default() };
    let text = std::fs::read_to_string(&cfg).expect("config")
        + "\n[estimator]\nbackend = \"learned-int8\"\nort_library = \"/nonexistent/libonnxruntime.so.1.31.1\"\n";
    let cfg2 = d.join("zerobp-learned.toml");
    std::fs::write(&cfg2, text).expect("config");
    let t = Instant::now();
    let mut daemon = Daemon::start(&cfg2, &[]);
    daemon.wait_log("link up", 1, Duration::from_secs(30));
    row.recover_ms = Some(t.elapsed().as_secs_f64() * 1e3);
    assert!(daemon.log().contains("serving with the handcrafted FPFH backend"), "{}", daemon.log());
    assert!(daemon.log().contains("/nonexistent/libonnxruntime.so.1.31.1"), "the error names the library");
    let (l, sum) = session(&[], 2, &mut seq);
    assert!(l.iter().all(ok_or_nopick), "{l:?}");
    row.add(&l, &sum);
    rows.push(("ONNX Runtime library missing", row));
    assert!(daemon.stop().success());
    let mut table = String::from(
        "| fault | cycles | injected | status codes received | stale poses | duplicate poses | time to recover |\n\
         |---|---|---|---|---|---|---|\n",
    );
    for (name, r) in &rows {
        let codes: Vec<String> = r.codes.iter().map(|(k, v)| format!("{k} ×{v}")).collect();
        table += &format!(
            "| {name} | {} | {} | {} | {} | {} | {} |\n",
            r.cycles,
            r.injected,
            if codes.is_empty() { "—".into() } else { codes.join(", ") },
            r.stale,
            r.duplicate,
            r.recover_ms.map(|m| format!("{m:.0} ms")).unwrap_or_else(|| "—".into())
        );
        assert_eq!((r.stale, r.duplicate), (0, 0), "{name}: stale or duplicate poses");
    }
    eprintln!("{table}");
    let out = Path::new(env!("CARGO_MANIFEST_DIR")).join("../target/fault-matrix.md");
    let _ = std::fs::write(out, table);
}

fn pty_plc(d: &Path) -> std::path::PathBuf {
    d.join("plc")
}
