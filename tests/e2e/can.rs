//! The daemon's CAN link over real socketcan. The development hosts' kernel
//! has no CAN, so `tests/can-vm/daemon-can.sh` boots a VM (tests/can-vm)
//! with vcan0 and runs `zerobp daemon` (link.transport = "can"), `zerobp plc
//! --can` and can-utils (candump, cansend with hand-encoded frames) there,
//! once classic and once CAN FD, in one boot. Its host-side halves are the
//! two `#[ignore]`d tests here, run by the script with `ZEROBP_CAN_WORK`:
//! `vcan_prepare` (store, depth frame, configs) before the boot and
//! `vcan_check` (decodes the bus logs with the protocol crate's `CanCodec`,
//! checks the PLC's JSON lines and the daemon's logs) after it.
//!
//! `daemon_and_plc_over_vcan_in_a_vm` runs the script; it is `#[ignore]`d
//! unless asked for (`ZEROBP_CAN_VM=1 cargo test -p zerobp-daemon --test e2e
//! -- --ignored --exact can::daemon_and_plc_over_vcan_in_a_vm`, 45-60 s under
//! TCG on 2 busy cores), as `.ci/run` does.

use std::path::{Path, PathBuf};
use std::process::Command;

use zerobp_protocol::Message;
use zerobp_protocol::can::{CanCodec, CanError, CanFrame, End};

use super::zerobp;

/// The trigger seq 7, part 1 as the script sends it with cansend, encoded
/// by hand from docs/protocol.md: classic `seq u32 · part_id u16 · version · 0`.
const CLASSIC_TRIGGER: &str = "300#0700000001000100";
/// The same as one CAN FD frame at base + 8: `length (12) · version · type 0 ·
/// seq · part_id · crc32`, padded to 16 bytes. Flags nibble 0 (no BRS).
const FD_TRIGGER: &str = "308##00C01000700000001000EDE96AD000000";
/// Frames of ours too short to decode, one per mode: each must be dropped
/// (and counted) by the daemon, once.
const CLASSIC_SHORT: &str = "300#07";
const FD_SHORT: &str = "308##00501";

/// The work folder tests/can-vm/daemon-can.sh shares with its two host
/// halves; run without it, they fail rather than pass having checked nothing.
fn work() -> PathBuf {
    PathBuf::from(std::env::var_os("ZEROBP_CAN_WORK").unwrap_or_else(|| {
        panic!("a half of tests/can-vm/daemon-can.sh: run that script (it sets ZEROBP_CAN_WORK), not this test alone")
    }))
}

/// Ignored by default (this kernel has no CAN: the test needs the VM of
/// tests/can-vm, 45-60 s under TCG). Run it with
/// `ZEROBP_CAN_VM=1 cargo test -p zerobp-daemon --test e2e -- --ignored --exact can::daemon_and_plc_over_vcan_in_a_vm`;
/// `.ci/run` does.
#[test]
#[ignore = "boots a qemu VM with a CAN kernel (45-60 s): see the doc comment for the command"]
fn daemon_and_plc_over_vcan_in_a_vm() {
    assert_eq!(
        std::env::var("ZEROBP_CAN_VM").as_deref(),
        Ok("1"),
        "set ZEROBP_CAN_VM=1 to run the CAN VM test (it boots qemu for 45-60 s)"
    );
    let repo = Path::new(env!("CARGO_MANIFEST_DIR")).join("..");
    let exe = std::env::current_exe().expect("the test binary's path");
    let st = Command::new(repo.join("tests/can-vm/daemon-can.sh"))
        .env("ZEROBP_BIN", env!("CARGO_BIN_EXE_zerobp"))
        .env("ZEROBP_E2E_BIN", exe)
        .status()
        .expect("run tests/can-vm/daemon-can.sh");
    assert!(st.success(), "tests/can-vm/daemon-can.sh failed ({st}): see its output above");
}

/// A 40 mm cube (ASCII STL): any model will do, the frame holds no parts.
fn cube_stl() -> String {
    let v = |i: usize| [(i >> 2) & 1, (i >> 1) & 1, i & 1].map(|b| b as f32 * 40.0);
    let faces = [[0, 1, 3], [0, 3, 2], [4, 6, 7], [4, 7, 5], [0, 4, 5], [0, 5, 1]];
    let faces = faces.iter().chain(&[[2, 3, 7], [2, 7, 6], [0, 2, 6], [0, 6, 4], [1, 5, 7], [1, 7, 3]]);
    let mut s = String::from("solid cube\n");
    for f in faces {
        s += " facet normal 0 0 0\n  outer loop\n";
        for i in f {
            let [x, y, z] = v(*i);
            s += &format!("   vertex {x} {y} {z}\n");
        }
        s += "  endloop\n endfacet\n";
    }
    s + "endsolid cube\n"
}

#[test]
#[ignore = "the host half of tests/can-vm/daemon-can.sh (ZEROBP_CAN_WORK)"]
fn vcan_prepare() {
    let w = work();
    std::fs::create_dir_all(&w).expect("work dir");
    let frame = w.join("frame");
    std::fs::create_dir_all(&frame).expect("frame dir");
    // A flat table at 800 mm: the exec camera copies it; every cycle is NoPick.
    let img = image::ImageBuffer::<image::Luma<u16>, _>::from_fn(160, 120, |_, _| image::Luma([8000u16]));
    img.save(frame.join("depth.png")).expect("png");
    std::fs::write(frame.join("camera.json"), r#"{"fx":150,"fy":150,"cx":80,"cy":60,"depth_scale":0.1}"#)
        .expect("camera.json");
    std::fs::write(w.join("cube.stl"), cube_stl()).expect("stl");
    let store = w.join("store");
    let o = zerobp()
        .args(["cad", "prepare", w.join("cube.stl").to_str().expect("utf8"), "--name", "cube"])
        .args(["--store", store.to_str().expect("utf8")])
        .output()
        .expect("zerobp cad prepare");
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let he = w.join("base_from_camera.toml");
    std::fs::write(&he, "translation_mm = [0.0, 0.0, 1000.0]\nquaternion_wxyz = [0.0, 1.0, 0.0, 0.0]\n").expect("he");
    for (name, fd) in [("classic", false), ("fd", true)] {
        // Generous deadlines: the VM emulates its CPU (TCG), 5-20x slower.
        let cfg = format!(
            r#"[camera]
source = "exec"
command = ["sh", "-c", "cp {frame}/* \"$0\"", "{{out}}"]
timeout_ms = 10000

[link]
transport = "can"
interface = "vcan0"
can_base_id = 0x300
can_fd = {fd}
heartbeat_interval_ms = 200
heartbeat_timeout_ms = 5000
reopen_interval_ms = 100

[cycle]
budget_ms = 30000
capture_ms = 10000
estimate_ms = 25000
reply_ms = 5000
max_instances = 2

[store]
dir = "{store}"

[parts]
1 = "cube"

[robot]
base_from_camera = "{he}"
"#,
            frame = frame.display(),
            store = store.display(),
            he = he.display(),
        );
        let path = w.join(format!("{name}.toml"));
        std::fs::write(&path, cfg).expect("config");
        let o = zerobp().args(["daemon", "--check", "--config", path.to_str().expect("utf8")]).output().expect("check");
        assert!(o.status.success(), "{name}.toml: {}", String::from_utf8_lossy(&o.stderr));
    }
    println!("prepared {}", w.display());
}

/// One line of `candump -L`: `(ts) vcan0 ID#DATA` or `(ts) vcan0 ID##F DATA`.
fn parse_candump(line: &str) -> Option<(String, CanFrame)> {
    let rec = line.split_whitespace().nth(2)?;
    let (id, rest) = rec.split_once('#')?;
    let id = u16::from_str_radix(id, 16).ok().filter(|id| *id <= 0x7FF)?; // extended ids: not ours
    let (fd, hex) = match rest.strip_prefix('#') {
        Some(r) => (true, r.get(1..)?),
        None => (false, rest),
    };
    let data = (0..hex.len() / 2).map(|i| u8::from_str_radix(&hex[2 * i..2 * i + 2], 16)).collect::<Result<_, _>>();
    Some((rec.to_string(), CanFrame { id, data: data.ok()?, fd }))
}

fn read(path: &Path) -> String {
    std::fs::read_to_string(path).unwrap_or_else(|e| panic!("{}: {e}", path.display()))
}

/// The PLC's JSON lines: the cycle lines and the summary.
fn plc_lines(path: &Path) -> (Vec<serde_json::Value>, serde_json::Value) {
    let mut lines: Vec<serde_json::Value> = read(path)
        .lines()
        .filter(|l| l.starts_with('{'))
        .map(|l| serde_json::from_str(l).unwrap_or_else(|e| panic!("{}: {e}: {l}", path.display())))
        .collect();
    let summary = lines.pop().map(|s| s["summary"].clone()).unwrap_or_default();
    (lines, summary)
}

fn median(v: &mut [f64]) -> f64 {
    v.sort_by(f64::total_cmp);
    let n = v.len();
    if n == 0 {
        f64::NAN
    } else if n % 2 == 1 {
        v[n / 2]
    } else {
        (v[n / 2 - 1] + v[n / 2]) / 2.0
    }
}

#[test]
#[ignore = "the host half of tests/can-vm/daemon-can.sh (ZEROBP_CAN_WORK)"]
fn vcan_check() {
    let w = work();
    let (mut all_rtt, mut all_link) = (Vec::new(), Vec::new());
    let mut report = Vec::new();
    for (mode, fd, trigger, short) in
        [("classic", false, CLASSIC_TRIGGER, CLASSIC_SHORT), ("fd", true, FD_TRIGGER, FD_SHORT)]
    {
        // The hand-encoded trigger is what the protocol crate encodes.
        let t = parse_candump(&format!("(0) vcan0 {trigger}")).expect("trigger").1;
        let ours = CanCodec::new(0x300, fd, End::Plc).encode(&Message::Trigger { seq: 7, part_id: 1 });
        assert_eq!(ours, vec![t.clone()], "{mode}: the hand-encoded trigger differs from CanCodec's");

        let bus = read(&w.join(format!("{mode}-bus.log")));
        let frames: Vec<(String, CanFrame)> = bus.lines().filter_map(parse_candump).collect();
        let short = parse_candump(&format!("(0) vcan0 {short}")).expect("short frame").1;
        // candump shows FD flags as received (FDF set): compare frames, not text.
        let pos = frames.iter().position(|(_, f)| *f == t);
        let Some(pos) = pos else { panic!("{mode}: the trigger {trigger} is not in the bus log:\n{bus}") };
        // Everything the daemon sent, decoded as the PLC does.
        let mut plc = CanCodec::new(0x300, fd, End::Plc);
        let mut msgs = Vec::new();
        let mut daemon_hb_before_trigger = 0;
        let mut result_frames = 0;
        for (i, (_, f)) in frames.iter().enumerate() {
            // In FD both ends use base + 8: the PLC's frames decode too.
            let from_daemon = if fd { f.id == 0x308 } else { (0x302..=0x305).contains(&f.id) };
            if !from_daemon || *f == short {
                continue;
            }
            if f.id == 0x304 {
                result_frames += 1;
            }
            match plc.push(f) {
                Ok(Some(m)) => {
                    if i < pos && matches!(m, Message::Heartbeat { .. }) {
                        daemon_hb_before_trigger += 1;
                    }
                    msgs.push(m)
                }
                Ok(None) => {}
                // FD: the PLC's triggers share base + 8 and are refused here.
                Err(CanError::Direction { kind: "trigger" | "trigger-at" }) if fd => {}
                Err(e) => panic!("{mode}: undecodable frame {f:?}: {e}"),
            }
        }
        let acks: Vec<u32> =
            msgs.iter().filter_map(|m| if let Message::Ack { seq } = m { Some(*seq) } else { None }).collect();
        let results: Vec<&zerobp_protocol::PickResult> =
            msgs.iter().filter_map(|m| if let Message::Result(r) = m { Some(r) } else { None }).collect();
        let seqs: Vec<u32> = results.iter().map(|r| r.seq).collect();
        assert!(acks.contains(&7), "{mode}: no Ack for seq 7 from the daemon: {acks:?}");
        let r7 = results.iter().find(|r| r.seq == 7).unwrap_or_else(|| panic!("{mode}: no Result for seq 7: {seqs:?}"));
        assert!(matches!(r7.status, zerobp_protocol::Status::NoPick(_)) && r7.grasp.is_none(), "{mode}: {r7:?}");
        assert!(
            daemon_hb_before_trigger >= 2,
            "{mode}: {daemon_hb_before_trigger} daemon heartbeats before the trigger"
        );
        for s in [1, 2, 3, 200] {
            assert!(
                seqs.contains(&s) && acks.contains(&s),
                "{mode}: seq {s} not acked and answered on the bus: {seqs:?}"
            );
        }
        if !fd {
            assert!(result_frames >= 4 * 4, "classic: each NoPick result is 4+ segments at 0x304, saw {result_frames}");
        }
        report.push(format!(
            "PASS: {mode}: bus log {} frames: Ack seq 7, Result seq 7 {} reassembled{}, results for seqs {seqs:?}, \
             {daemon_hb_before_trigger} daemon heartbeats before the trigger",
            frames.len(),
            r7.status,
            if fd { " from one FD frame".to_string() } else { format!(" ({result_frames} segments at 0x304 in all)") },
        ));

        // The PLC peer: its own JSON lines.
        let (lines, sum) = plc_lines(&w.join(format!("{mode}-plc.jsonl")));
        let got: Vec<i64> = lines.iter().map(|l| l["seq"].as_i64().unwrap_or(-1)).collect();
        assert_eq!(got, vec![1, 2, 3], "{mode}: zerobp plc --can lines: {lines:?}");
        for l in &lines {
            assert!(l["status"].as_str().unwrap_or("").starts_with("NoPick") && l["acked"] == true, "{mode}: {l}");
        }
        assert_eq!((sum["results"].as_i64(), sum["timeouts"].as_i64()), (Some(3), Some(0)), "{mode}: {sum}");
        let mut rtt: Vec<f64> = lines.iter().filter_map(|l| l["round_trip_ms"].as_f64()).collect();
        all_rtt.extend(&rtt);
        // What the link adds: round trip minus the daemon's own cycle time.
        all_link.extend(lines.iter().filter_map(|l| Some(l["round_trip_ms"].as_f64()? - l["cycle_ms"].as_f64()?)));
        let cycle: Vec<i64> = lines.iter().filter_map(|l| l["cycle_ms"].as_i64()).collect();
        let m = median(&mut rtt);
        report.push(format!("PASS: {mode}: zerobp plc --can seqs {got:?}, round trip median {m:.1} ms {rtt:.1?} (daemon cycle_ms {cycle:?})"));

        // The daemon: one deliberately short frame dropped, foreign frames not
        // counted, and the link re-opened after the interface came back.
        let log = read(&w.join(format!("{mode}-daemon.log")));
        assert_eq!(log.matches("dropped a frame").count(), 1, "{mode}: exactly the one short frame:\n{log}");
        let down = log.find("link down").unwrap_or_else(|| panic!("{mode}: no link down in the daemon log:\n{log}"));
        assert!(log[down..].contains("link up"), "{mode}: the link did not come back up:\n{log}");
        let (after, _) = plc_lines(&w.join(format!("{mode}-plc-after.jsonl")));
        assert_eq!(after.first().and_then(|l| l["seq"].as_i64()), Some(100), "{mode}: after re-open: {after:?}");
        let (at, _) = plc_lines(&w.join(format!("{mode}-plc-at.jsonl")));
        let at = at.first().unwrap_or_else(|| panic!("{mode}: no line for the TriggerAt seq 200"));
        assert!(
            at["seq"] == 200 && at["acked"] == true && at["status"].as_str().is_some_and(|s| s != "no reply"),
            "{mode}: {at}"
        );
        if !fd {
            let segments = frames.iter().filter(|(_, f)| f.id == 0x306).count();
            assert_eq!(segments, 8, "classic: the TriggerAt is 8 segments at 0x306");
        }
        let why = log[down..].lines().next().unwrap_or_default();
        report.push(format!(
            "PASS: {mode}: 1 frame dropped (the short one), re-opened and answered seq 100 after: {why}"
        ));
    }
    for r in &report {
        println!("{r}");
    }
    let (m, link) = (median(&mut all_rtt), median(&mut all_link));
    println!(
        "latency: trigger -> result over vcan in the TCG VM: median {m:.1} ms of {} cycles \
         (round trip minus the daemon's cycle_ms: median {link:.1} ms)",
        all_rtt.len()
    );
}
