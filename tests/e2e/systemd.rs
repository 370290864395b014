//! The shipped unit file: `systemd-analyze verify` without a single
//! warning, a security exposure of at most 2.0, and the installer's layout.

use std::path::Path;
use std::process::Command;

fn repo() -> &'static Path {
    Path::new(concat!(env!("CARGO_MANIFEST_DIR"), "/.."))
}

/// The unit with ExecStart pointing at the freshly built binary.
fn unit_for_test(dir: &Path) -> std::path::PathBuf {
    let unit = std::fs::read_to_string(repo().join("systemd/zerobp.service")).expect("unit");
    assert!(unit.contains("ExecStart=/usr/local/bin/zerobp daemon"), "the unit runs the installed binary");
    let unit = unit.replace("/usr/local/bin/zerobp", env!("CARGO_BIN_EXE_zerobp"));
    let path = dir.join("zerobp.service");
    std::fs::write(&path, unit).expect("write unit");
    path
}

fn analyze(args: &[&str]) -> std::process::Output {
    Command::new("systemd-analyze")
        .args(args)
        .output()
        .expect("systemd-analyze not found: scripts/setup.sh installs systemd (apt install systemd)")
}

#[test]
fn unit_verifies_without_warnings() {
    let dir = tempfile::tempdir().expect("tempdir");
    let unit = unit_for_test(dir.path());
    let o = analyze(&["verify", unit.to_str().expect("utf8")]);
    let err = String::from_utf8_lossy(&o.stderr);
    // verify only warns about bad values: any output is a failure.
    assert!(o.status.success() && err.trim().is_empty(), "systemd-analyze verify: {err}");
    let text = std::fs::read_to_string(&unit).expect("unit");
    for key in ["Type=notify", "WatchdogSec=", "Restart=on-failure", "User=zerobp", "ProtectSystem=strict"] {
        assert!(text.contains(key), "unit lacks {key}");
    }
    assert!(text.contains("StateDirectory=zerobp") && text.contains("DeviceAllow=char-ttyUSB rw"));
    assert!(text.contains("PrivateNetwork=yes"), "no network");
}

#[test]
fn security_exposure_is_at_most_2() {
    let dir = tempfile::tempdir().expect("tempdir");
    let unit = unit_for_test(dir.path());
    let o = analyze(&["security", "--offline=true", unit.to_str().expect("utf8")]);
    let out = String::from_utf8_lossy(&o.stdout);
    let line = out.lines().find(|l| l.contains("Overall exposure level")).unwrap_or_else(|| panic!("{out}"));
    let level: f64 = line
        .split(':')
        .nth(1)
        .and_then(|s| s.split_whitespace().next())
        .and_then(|s| s.parse().ok())
        .unwrap_or_else(|| panic!("cannot parse: {line}"));
    eprintln!("systemd-analyze security: exposure {level}");
    assert!(level <= 2.0, "exposure {level} > 2.0:\n{out}");
}

#[test]
fn installer_lays_out_files_and_keeps_an_existing_config() {
    let dir = tempfile::tempdir().expect("tempdir");
    let dest = dir.path().join("root");
    let run = || {
        Command::new(repo().join("systemd/install.sh"))
            .args(["--binary", env!("CARGO_BIN_EXE_zerobp"), "--destdir", dest.to_str().expect("utf8")])
            .output()
            .expect("install.sh")
    };
    let o = run();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    for f in [
        "usr/local/bin/zerobp",
        "etc/systemd/system/zerobp.service",
        "etc/zerobp/zerobp.toml",
        "usr/local/share/zerobp/models/boundary/manifest.json",
        "usr/local/share/zerobp/models/boundary/boundary.onnx",
    ] {
        assert!(dest.join(f).is_file(), "{f} missing");
    }
    std::fs::write(dest.join("etc/zerobp/zerobp.toml"), "# site config\n").expect("edit");
    assert!(run().status.success(), "idempotent");
    let kept = std::fs::read_to_string(dest.join("etc/zerobp/zerobp.toml")).expect("config");
    assert_eq!(kept, "# site config\n", "an existing config is never overwritten");
    assert!(dest.join("etc/zerobp/zerobp.toml.example").is_file());
    let o = Command::new(repo().join("systemd/install.sh")).args(["--binary", "/nonexistent"]).output().expect("run");
    assert!(!o.status.success() && String::from_utf8_lossy(&o.stderr).contains("no zerobp binary at /nonexistent"));
}
