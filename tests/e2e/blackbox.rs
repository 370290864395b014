//! The daemon's black box end to end: the ring keeps the last cycles within
//! its cap, `zerobp replay-cycle` reproduces a recorded cycle's result
//! exactly (and refuses a torn record by name), and `zerobp estimate` runs
//! on the ring as a dataset.

use std::time::Duration;

use super::daemon::{Daemon, PtyPair, gear_piles, gear_store, plc};
use super::zerobp;

#[test]
fn the_black_box_keeps_the_last_cycles_and_replays_them_exactly() {
    let dir = tempfile::tempdir().expect("tempdir");
    let ds = gear_piles(dir.path(), 3, "3..4", 8, &[]);
    let store = gear_store(dir.path());
    let ring = dir.path().join("blackbox");
    let pty = PtyPair::start(dir.path());
    let cfg = dir.path().join("zerobp.toml");
    std::fs::write(
        &cfg,
        format!(
            "[camera]\nsource = \"replay\"\ndataset = \"{}\"\n\n[link]\ndevice = \"{}\"\n\n\
             [cycle]\nbudget_ms = 30000\ncapture_ms = 15000\nestimate_ms = 25000\nreply_ms = 500\nmax_instances = 2\n\n\
             [store]\ndir = \"{}\"\n\n[parts]\n1 = \"gear\"\n\n[robot]\nframe = \"bin\"\n\n[bin]\ncalibrated = true\n\n\
             [output]\nblackbox_dir = \"{}\"\nblackbox_cycles = 4\n",
            ds.display(),
            pty.daemon.display(),
            store.display(),
            ring.display()
        ),
    )
    .expect("config");
    let mut d = Daemon::start(&cfg, &[]);
    d.wait_log("link up", 1, Duration::from_secs(60));
    let (lines, _) = plc(&pty.plc, &["--part", "1", "--count", "6", "--timeout-ms", "60000"]);
    assert_eq!(lines.len(), 6);
    // The writer runs after each reply: give it the last cycle's time.
    std::thread::sleep(Duration::from_millis(1500));
    assert!(d.stop().success(), "clean exit on SIGTERM:\n{}", d.log());
    assert!(d.log().contains("black box: the last 4 cycles"), "said at startup:\n{}", d.log());

    // The ring: the newest 4 of 6 cycles, complete.
    let mut kept: Vec<String> = std::fs::read_dir(ring.join("test"))
        .expect("ring")
        .filter_map(|e| e.ok()?.file_name().into_string().ok())
        .collect();
    kept.sort();
    assert_eq!(kept, ["000003", "000004", "000005", "000006"], "the newest 4 of 6");
    for c in &kept {
        for f in ["cycle.json", "depth.f32", "overlay.png", "scene_camera.json", "depth/000000.png"] {
            assert!(ring.join("test").join(c).join(f).is_file(), "cycle {c} lacks {f}");
        }
    }
    // Every kept cycle replays to what the daemon sent.
    for (c, line) in kept.iter().zip(&lines[2..]) {
        let cycle = ring.join("test").join(c);
        let o = zerobp()
            .args([
                "--log",
                "warn",
                "replay-cycle",
                cycle.to_str().expect("utf8"),
                "--store",
                store.to_str().expect("utf8"),
            ])
            .output()
            .expect("replay-cycle");
        let out = String::from_utf8_lossy(&o.stdout);
        assert!(
            o.status.success() && out.contains("reproduced exactly"),
            "cycle {c}: {out}{}",
            String::from_utf8_lossy(&o.stderr)
        );
        let status = line["status"].as_str().unwrap_or("");
        assert!(out.contains(&format!("| status | {status} | {status} |")), "cycle {c} vs the PLC's {line}: {out}");
    }
    // The ring is a dataset.
    let csv = dir.path().join("ring.csv");
    let o = zerobp()
        .args([
            "--log",
            "warn",
            "estimate",
            "--scene",
            ring.to_str().expect("utf8"),
            "--out",
            csv.to_str().expect("utf8"),
        ])
        .args(["--max-instances", "1", "--max-second-pass", "0"])
        .output()
        .expect("estimate");
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    assert!(String::from_utf8_lossy(&o.stderr).contains("for 4 frames"), "{}", String::from_utf8_lossy(&o.stderr));
    // A torn record is named, never replayed.
    let torn = ring.join("test").join(&kept[0]).join("depth.f32");
    let bytes = std::fs::read(&torn).expect("depth.f32");
    std::fs::write(&torn, &bytes[..bytes.len() / 2]).expect("tear");
    let o = zerobp()
        .args([
            "replay-cycle",
            torn.parent().and_then(|p| p.to_str()).expect("utf8"),
            "--store",
            store.to_str().expect("utf8"),
        ])
        .output()
        .expect("replay-cycle");
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(!o.status.success() && err.contains("depth.f32") && err.contains("torn or truncated"), "{err}");
}
