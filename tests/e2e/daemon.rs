//! The daemon end to end, as it runs in a cell: `zerobp daemon` on one end
//! of a socat pty pair, `zerobp plc` (the PLC-side peer) on the other.

use std::io::Read;
use std::os::unix::net::UnixDatagram;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use super::{shared_part, zerobp};

/// A socat pty pair: `dir/daemon` ⇄ `dir/plc`. Killed on drop.
pub(crate) struct PtyPair {
    child: Child,
    pub(crate) daemon: PathBuf,
    pub(crate) plc: PathBuf,
    /// Keeps the PLC end open between `zerobp plc` runs: socat ends the
    /// pair when a pty's last holder closes it.
    hold: Option<std::fs::File>,
}

impl PtyPair {
    pub(crate) fn start(dir: &Path) -> Self {
        let (daemon, plc) = (dir.join("daemon"), dir.join("plc"));
        let _ = std::fs::remove_file(&daemon);
        let _ = std::fs::remove_file(&plc);
        let child = Command::new("socat")
            .args([
                format!("pty,raw,echo=0,link={}", daemon.display()),
                format!("pty,raw,echo=0,link={}", plc.display()),
            ])
            .stdout(Stdio::null())
            .stderr(Stdio::null())
            .spawn()
            .expect("socat not found: scripts/setup.sh installs it (apt install socat)");
        let t = Instant::now();
        while !(daemon.exists() && plc.exists()) {
            assert!(t.elapsed() < Duration::from_secs(10), "socat did not create the ptys");
            std::thread::sleep(Duration::from_millis(20));
        }
        let hold = std::fs::OpenOptions::new().read(true).write(true).open(&plc).ok();
        Self { child, daemon, plc, hold }
    }

    /// Pulls the cable: both ends vanish.
    pub(crate) fn unplug(&mut self) {
        self.hold = None;
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

impl Drop for PtyPair {
    fn drop(&mut self) {
        self.unplug();
    }
}

/// A running daemon with its log captured; SIGTERM on drop.
pub(crate) struct Daemon {
    child: Child,
    log: PathBuf,
}

impl Daemon {
    pub(crate) fn start(config: &Path, env: &[(&str, &str)]) -> Self {
        let log = config.with_extension("log");
        let f = std::fs::File::create(&log).expect("log file");
        let child = zerobp()
            .args(["daemon", "--config", config.to_str().expect("utf8")])
            .env("RUST_LOG", "info")
            .envs(env.iter().copied())
            .stdout(Stdio::null())
            .stderr(f)
            .spawn()
            .expect("start zerobp daemon");
        Self { child, log }
    }

    pub(crate) fn pid(&self) -> u32 {
        self.child.id()
    }

    pub(crate) fn log(&self) -> String {
        std::fs::read_to_string(&self.log).unwrap_or_default()
    }

    /// Waits until the log contains `needle` `times` times.
    pub(crate) fn wait_log(&mut self, needle: &str, times: usize, limit: Duration) {
        let t = Instant::now();
        while self.log().matches(needle).count() < times {
            if let Ok(Some(s)) = self.child.try_wait() {
                panic!("daemon exited ({s}) before logging '{needle}':\n{}", self.log());
            }
            assert!(t.elapsed() < limit, "no '{needle}' ×{times} within {limit:?}:\n{}", self.log());
            std::thread::sleep(Duration::from_millis(25));
        }
    }

    pub(crate) fn stop(&mut self) -> std::process::ExitStatus {
        let _ = Command::new("kill").args(["-TERM", &self.child.id().to_string()]).status();
        let t = Instant::now();
        loop {
            if let Ok(Some(s)) = self.child.try_wait() {
                return s;
            }
            if t.elapsed() > Duration::from_secs(20) {
                let _ = self.child.kill();
                panic!("daemon did not stop on SIGTERM:\n{}", self.log());
            }
            std::thread::sleep(Duration::from_millis(20));
        }
    }
}

impl Drop for Daemon {
    fn drop(&mut self) {
        if let Ok(None) = self.child.try_wait() {
            let _ = self.child.kill();
            let _ = self.child.wait();
        }
    }
}

/// One cycle line of `zerobp plc --json`.
pub(crate) fn plc(device: &Path, args: &[&str]) -> (Vec<serde_json::Value>, serde_json::Value) {
    let o = zerobp()
        .args(["plc", "--device", device.to_str().expect("utf8"), "--json"])
        .args(args)
        .output()
        .expect("run zerobp plc");
    let out = String::from_utf8_lossy(&o.stdout).into_owned();
    assert!(o.status.success(), "zerobp plc failed: {out}{}", String::from_utf8_lossy(&o.stderr));
    let mut lines: Vec<serde_json::Value> =
        out.lines().map(|l| serde_json::from_str(l).unwrap_or_else(|e| panic!("{e}: {l}"))).collect();
    let summary = lines.pop().expect("summary line")["summary"].clone();
    (lines, summary)
}

/// The shared gear prepared into `dir/store`; the store.
pub(crate) fn gear_store(dir: &Path) -> PathBuf {
    let store = dir.join("store");
    let gear = shared_part("sileane/gear.stl");
    let o = zerobp()
        .args(["cad", "prepare", gear.to_str().expect("utf8"), "--store", store.to_str().expect("utf8")])
        .output()
        .expect("prepare");
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    store
}

/// `images` small (320×256) synthetic piles of `count` gears at
/// `dir/frames`, with `extra` synth options; the dataset.
pub(crate) fn gear_piles(dir: &Path, images: u32, count: &str, seed: u64, extra: &[&str]) -> PathBuf {
    let ds = dir.join("frames");
    let gear = shared_part("sileane/gear.stl");
    let o = zerobp()
        .args(["--log", "warn", "synth", "--out", ds.to_str().expect("utf8"), "--part", gear.to_str().expect("utf8")])
        .args(["--images", &images.to_string(), "--count", count, "--seed", &seed.to_string()])
        .args(["--width", "320", "--height", "256", "--focal", "270.774", "--threads", "1"])
        .args(extra)
        .output()
        .expect("synth");
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    ds
}

/// A small depth frame (a flat table at 800 mm) the exec camera copies.
pub(crate) fn write_flat_frame(dir: &Path) {
    std::fs::create_dir_all(dir).expect("dir");
    let img = image::ImageBuffer::<image::Luma<u16>, _>::from_fn(160, 120, |_, _| image::Luma([8000u16]));
    img.save(dir.join("depth.png")).expect("png");
    std::fs::write(dir.join("camera.json"), r#"{"fx":150,"fy":150,"cx":80,"cy":60,"depth_scale":0.1}"#).expect("json");
}

pub(crate) fn exec_config(dir: &Path, device: &Path, camera_cmd: &str, extra: &str) -> PathBuf {
    let he = dir.join("base_from_camera.toml");
    std::fs::write(&he, "translation_mm = [0.0, 0.0, 1000.0]\nquaternion_wxyz = [0.0, 1.0, 0.0, 0.0]\n").expect("he");
    let cfg = dir.join("zerobp.toml");
    std::fs::write(
        &cfg,
        format!(
            r#"
[camera]
source = "exec"
command = ["sh", "-c", {camera_cmd:?}, "{{out}}"]
timeout_ms = 400

[link]
device = "{}"
heartbeat_interval_ms = 100
heartbeat_timeout_ms = 400
reopen_interval_ms = 50

[cycle]
budget_ms = 3000
capture_ms = 1000
estimate_ms = 2500
reply_ms = 200
max_instances = 2

[store]
dir = "{}"

[parts]
1 = "nothing-installed"

[robot]
base_from_camera = "{}"
{extra}
"#,
            device.display(),
            dir.join("store").display(),
            he.display()
        ),
    )
    .expect("config");
    cfg
}

#[test]
fn sim_camera_trigger_gets_a_pose_with_its_seq() {
    let dir = tempfile::tempdir().expect("tempdir");
    let store = gear_store(dir.path());
    let pty = PtyPair::start(dir.path());
    let cfg = dir.path().join("zerobp.toml");
    std::fs::write(
        &cfg,
        format!(
            "[camera]\nsource = \"sim\"\npart = \"gear\"\ncount = [5, 8]\nscale = 0.5\n\n[link]\ndevice = \"{}\"\n\n\
             [cycle]\nbudget_ms = 30000\ncapture_ms = 15000\nestimate_ms = 25000\nreply_ms = 500\nmax_instances = 6\n\n\
             [store]\ndir = \"{}\"\n\n[parts]\n7 = \"gear\"\n\n[robot]\nframe = \"bin\"\n\n[bin]\ncalibrated = true\n",
            pty.daemon.display(),
            store.display()
        ),
    )
    .expect("config");
    let mut d = Daemon::start(&cfg, &[]);
    d.wait_log("link up", 1, Duration::from_secs(60));
    let (lines, sum) = plc(&pty.plc, &["--part", "7", "--count", "4", "--first-seq", "41", "--timeout-ms", "60000"]);
    assert_eq!(lines.len(), 4, "{lines:?}");
    let mut picks = 0;
    for (l, seq) in lines.iter().zip(41..) {
        assert_eq!(l["seq"], seq, "{l}");
        assert_eq!(l["part_id"], 7);
        assert_eq!(l["acked"], true);
        // A pile of gears in view: a grasp, or NoPick with a reason (every
        // grasp of this pile blocked or tilted) — never a fault.
        let status = l["status"].as_str().unwrap_or("");
        assert!(status == "OK" || status.starts_with("NoPick("), "{l}\n{}", d.log());
        if status != "OK" {
            assert!(l["grasp"].is_null(), "a pose only with OK: {l}");
            continue;
        }
        picks += 1;
        let g = l["grasp"].as_array().expect("grasp");
        let z = g[2].as_f64().expect("z");
        assert!((-50.0..400.0).contains(&z), "grasp height {z} mm above the bin floor: {l}");
        let q: f64 = g[3..7].iter().map(|v| v.as_f64().unwrap_or(0.0).powi(2)).sum();
        assert!((q - 1.0).abs() < 1e-4, "unit quaternion: {l}");
    }
    assert!(picks >= 1, "piles of gears have pickable ones: {lines:?}\n{}", d.log());
    assert_eq!(sum["timeouts"], 0);
    let unknown = plc(&pty.plc, &["--part", "3", "--first-seq", "50"]).0;
    assert_eq!(unknown[0]["status"], "NoPick(UnknownPart)", "{unknown:?}");
    assert!(unknown[0]["grasp"].is_null());
    assert!(d.stop().success(), "clean exit on SIGTERM:\n{}", d.log());
    assert!(d.log().contains("poses in the bin frame"), "said at startup:\n{}", d.log());

    // The same sim cell without robot.frame = "bin" and without a hand-eye
    // file: no pose in an unstated frame, Fault(Config) as documented.
    drop(pty);
    let pty = PtyPair::start(dir.path());
    let text = std::fs::read_to_string(&cfg).expect("config");
    let unstated = text.replace("[robot]\nframe = \"bin\"\n\n", "");
    assert_ne!(unstated, text);
    std::fs::write(&cfg, unstated).expect("config");
    let mut d = Daemon::start(&cfg, &[]);
    d.wait_log("link up", 1, Duration::from_secs(60));
    let (lines, _) = plc(&pty.plc, &["--part", "7", "--count", "1", "--first-seq", "60", "--timeout-ms", "60000"]);
    assert_eq!(lines[0]["code"], 203, "Fault(Config): {lines:?}\n{}", d.log());
    assert!(lines[0]["grasp"].is_null(), "{lines:?}");
    let fault = lines[0]["fault_text"].as_str().unwrap_or("");
    assert!(fault.contains("robot.base_from_camera") && fault.contains("robot.frame"), "{fault}");
    assert!(d.stop().success(), "clean exit on SIGTERM:\n{}", d.log());
    assert!(d.log().contains("no hand-eye calibration"), "warned at startup:\n{}", d.log());
}

#[test]
fn garbage_and_torn_frames_are_dropped_without_losing_sync() {
    let dir = tempfile::tempdir().expect("tempdir");
    let frames = dir.path().join("frame");
    write_flat_frame(&frames);
    let pty = PtyPair::start(dir.path());
    let cfg = exec_config(dir.path(), &pty.daemon, &format!("cp {}/* \"$0\"", frames.display()), "");
    // The part must exist for a cycle to run: any model will do.
    let part = shared_part("itodd/obj_10.stl");
    let store = dir.path().join("store");
    let o = zerobp()
        .args(["cad", "prepare", part.to_str().expect("utf8"), "--name", "nothing-installed"])
        .args(["--store", store.to_str().expect("utf8")])
        .output()
        .expect("prepare");
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let mut d = Daemon::start(&cfg, &[]);
    d.wait_log("link up", 1, Duration::from_secs(30));
    // Junk, then the first half of a valid frame (torn), then a frame with
    // a flipped bit, before every trigger.
    let torn = zerobp_protocol::encode_frame(&zerobp_protocol::Message::Trigger { seq: 999, part_id: 1 });
    let mut flipped = zerobp_protocol::encode_frame(&zerobp_protocol::Message::Trigger { seq: 998, part_id: 1 });
    flipped[3] ^= 0x10;
    let mut noise: Vec<u8> = b"\x13\x37garbage\xff".to_vec();
    noise.extend(&torn[..torn.len() / 2]);
    noise.extend(&flipped);
    let hex: Vec<String> = noise.iter().map(|b| format!("{b:02x}")).collect();
    let (lines, sum) = plc(&pty.plc, &["--count", "5", "--first-seq", "1", "--noise-hex", &hex.join(" ")]);
    let seqs: Vec<i64> = lines.iter().map(|l| l["seq"].as_i64().unwrap_or(-1)).collect();
    assert_eq!(seqs, vec![1, 2, 3, 4, 5], "every trigger answered, in order, with its seq: {lines:?}");
    for l in &lines {
        // A flat table and no bin: an explicit NoPick, never a pose.
        assert!(l["status"].as_str().unwrap_or("").starts_with("NoPick"), "{l}");
        assert!(l["grasp"].is_null());
    }
    assert_eq!(sum["timeouts"], 0);
    // Each noise burst: the junk+torn run and the flipped frame → 2 drops.
    d.wait_log("dropped a frame", 10, Duration::from_secs(10));
    assert!(!d.log().contains("seq=999") && !d.log().contains("seq=998"), "a damaged trigger never runs");
    assert!(d.stop().success());
}

#[test]
fn unplug_replug_heartbeat_loss_and_camera_faults() {
    let dir = tempfile::tempdir().expect("tempdir");
    let mut pty = PtyPair::start(dir.path());
    let cfg = exec_config(dir.path(), &pty.daemon, "echo 'sensor not connected' >&2; exit 3", "");
    let part = shared_part("itodd/obj_10.stl");
    let store = dir.path().join("store");
    assert!(
        zerobp()
            .args(["cad", "prepare", part.to_str().expect("utf8"), "--name", "nothing-installed"])
            .args(["--store", store.to_str().expect("utf8")])
            .output()
            .expect("prepare")
            .status
            .success()
    );
    // systemd's side of NOTIFY_SOCKET, read all the time as systemd does
    // (a full datagram queue would block the sender).
    let sock_path = dir.path().join("notify.sock");
    let sock = UnixDatagram::bind(&sock_path).expect("notify socket");
    sock.set_read_timeout(Some(Duration::from_millis(100))).expect("timeout");
    let (stop_tx, stop_rx) = std::sync::mpsc::channel::<()>();
    let reader = std::thread::spawn(move || {
        let mut msgs = Vec::new();
        let mut buf = [0u8; 4096];
        let mut stopping = false;
        loop {
            match sock.recv(&mut buf) {
                Ok(n) => msgs.push(String::from_utf8_lossy(&buf[..n]).into_owned()),
                Err(_) if stopping => return msgs,
                Err(_) => stopping = stop_rx.try_recv().is_ok(),
            }
        }
    });
    let mut d =
        Daemon::start(&cfg, &[("NOTIFY_SOCKET", sock_path.to_str().expect("utf8")), ("WATCHDOG_USEC", "300000")]);
    d.wait_log("link up", 1, Duration::from_secs(30));

    // Camera failure: a Fault(Camera) result with the program's own words.
    let (lines, _) = plc(&pty.plc, &["--count", "1", "--first-seq", "1"]);
    assert_eq!((lines[0]["seq"].as_i64(), lines[0]["code"].as_i64()), (Some(1), Some(200)), "{lines:?}");
    let text = lines[0]["fault_text"].as_str().unwrap_or("");
    assert!(text.contains("exit status: 3") && text.contains("sensor not connected"), "{text}");

    // Heartbeat loss: a PLC that stays silent.
    let _ = plc(&pty.plc, &["--count", "0", "--heartbeat-ms", "0", "--duration-ms", "800"]);
    d.wait_log("link lost (no frame from the PLC", 1, Duration::from_secs(5));
    let (lines, _) = plc(&pty.plc, &["--count", "1", "--first-seq", "2"]);
    assert_eq!((lines[0]["seq"].as_i64(), lines[0]["code"].as_i64()), (Some(2), Some(200)), "{lines:?}\n{}", d.log());
    d.wait_log("PLC heard again", 1, Duration::from_secs(5));

    // Unplug: both ptys vanish; the daemon keeps re-opening until the
    // cable is back, then serves again.
    pty.unplug();
    d.wait_log("link down", 1, Duration::from_secs(5));
    std::thread::sleep(Duration::from_millis(300));
    let pty = PtyPair::start(dir.path());
    d.wait_log("link up", 2, Duration::from_secs(10));
    let (lines, _) = plc(&pty.plc, &["--count", "2", "--first-seq", "10"]);
    let seqs: Vec<i64> = lines.iter().map(|l| l["seq"].as_i64().unwrap_or(-1)).collect();
    assert_eq!(seqs, vec![10, 11]);

    // What systemd was told.
    assert!(d.stop().success());
    let _ = stop_tx.send(());
    let msgs = reader.join().expect("notify reader");
    let count = |p: &str| msgs.iter().filter(|m| m.starts_with(p)).count();
    assert_eq!(count("READY=1"), 1, "{msgs:?}");
    assert!(count("WATCHDOG=1") >= 5, "the loop pings every 150 ms: {msgs:?}");
    assert!(msgs.iter().any(|m| m.starts_with("STATUS=") && m.contains("fault 1")), "{msgs:?}");
    // The silent PLC, in the words of docs/protocol.md.
    assert!(msgs.iter().any(|m| m.starts_with("STATUS=link lost")), "{msgs:?}");
    assert_eq!(msgs.last().map(|m| m.trim()), Some("STOPPING=1"), "{msgs:?}");
}

#[test]
fn a_hung_camera_is_killed_and_answered_with_a_fault() {
    let dir = tempfile::tempdir().expect("tempdir");
    let pty = PtyPair::start(dir.path());
    // A duration no other program on a shared machine is likely to sleep,
    // matched exactly below (a looser pattern once matched a shell's
    // `sleep 300` beside the tests).
    const HUNG: &str = "sleep 31.25";
    let cfg = exec_config(dir.path(), &pty.daemon, HUNG, "");
    let part = shared_part("itodd/obj_10.stl");
    let store = dir.path().join("store");
    assert!(
        zerobp()
            .args(["cad", "prepare", part.to_str().expect("utf8"), "--name", "nothing-installed"])
            .args(["--store", store.to_str().expect("utf8")])
            .output()
            .expect("prepare")
            .status
            .success()
    );
    let mut d = Daemon::start(&cfg, &[]);
    d.wait_log("link up", 1, Duration::from_secs(30));
    let t = Instant::now();
    let (lines, _) = plc(&pty.plc, &["--count", "2", "--first-seq", "1"]);
    assert!(t.elapsed() < Duration::from_secs(10), "the exec timeout (400 ms) bounds each cycle");
    for l in &lines {
        assert_eq!(l["code"], 200, "Fault(Camera): {l}");
        assert!(l["fault_text"].as_str().unwrap_or("").contains("did not finish within 400 ms"), "{l}");
    }
    assert!(d.stop().success());
    let mut ps = String::new();
    let _ = Command::new("pgrep").args(["-fx", HUNG]).stdout(Stdio::piped()).spawn().map(|mut c| {
        let _ = c.stdout.take().map(|mut o| o.read_to_string(&mut ps));
        let _ = c.wait();
    });
    assert!(ps.trim().is_empty(), "no orphaned capture programs: {ps}");
}

#[test]
fn bad_configs_fail_before_serving_and_name_the_key() {
    let dir = tempfile::tempdir().expect("tempdir");
    let cfg = exec_config(dir.path(), Path::new("/dev/null"), "true", "[cycle2]\nx = 1\n");
    let o = zerobp().args(["daemon", "--config", cfg.to_str().expect("utf8"), "--check"]).output().expect("run");
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(!o.status.success() && err.contains("zerobp.toml") && err.contains("cycle2"), "{err}");
    let o = zerobp().args(["daemon", "--config", "/nonexistent/zerobp.toml"]).output().expect("run");
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(!o.status.success() && err.contains("cannot read config /nonexistent/zerobp.toml"), "{err}");
    // A part whose model is not installed: --check says which and how.
    let cfg = exec_config(dir.path(), Path::new("/dev/null"), "true", "");
    let o = zerobp().args(["daemon", "--config", cfg.to_str().expect("utf8"), "--check"]).output().expect("run");
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(!o.status.success() && err.contains("nothing-installed") && err.contains("zerobp cad prepare"), "{err}");
}
