//! End-to-end tests of the `zerobp` binary: what an integrator types.

mod blackbox;
mod calibrate;
mod can;
mod closed_loop;
mod daemon;
mod estimate;
mod eval;
mod faults;
mod field;
mod pick_eval;
mod robot_frames;
mod segment;
mod synth;
mod systemd;

use std::path::{Path, PathBuf};
use std::process::{Command, Output};

fn zerobp() -> Command {
    let mut c = Command::new(env!("CARGO_BIN_EXE_zerobp"));
    // Never touch the developer's real store.
    c.env_remove("ZEROBP_STORE").env_remove("STATE_DIRECTORY").env("RUST_LOG", "warn");
    c
}

fn run(args: &[&str]) -> Output {
    zerobp().args(args).output().expect("run zerobp")
}

fn text(o: &Output) -> (String, String) {
    (String::from_utf8_lossy(&o.stdout).into_owned(), String::from_utf8_lossy(&o.stderr).into_owned())
}

/// A small synthetic bin dataset: the one argument list of `zerobp synth`
/// the tests share. `parts`: the part arguments (`--part FILE` or
/// `--procedural N --procedural-start K`); `image`: width, height, focal.
struct SmallBins<'a> {
    parts: Vec<String>,
    images: u32,
    count: &'a str,
    image: [u32; 3],
    seed: u32,
}

impl SmallBins<'_> {
    fn args(&self, out: &Path) -> Vec<String> {
        let mut a = vec!["synth".to_string(), "--out".into(), out.to_str().expect("utf8 path").into()];
        a.extend(self.parts.iter().cloned());
        for (k, v) in [
            ("--images", self.images.to_string()),
            ("--count", self.count.to_string()),
            ("--width", self.image[0].to_string()),
            ("--height", self.image[1].to_string()),
            ("--focal", self.image[2].to_string()),
            ("--seed", self.seed.to_string()),
        ] {
            a.push(k.into());
            a.push(v);
        }
        a
    }

    /// Writes the dataset to `out`, failing the test with synth's output if
    /// it fails.
    fn write(&self, out: &Path) {
        let args = self.args(out);
        let o = zerobp().args(&args).output().expect("run zerobp synth");
        assert!(o.status.success(), "zerobp {}: {:?}", args.join(" "), text(&o));
    }
}

/// `--part FILE` of a shared development part.
fn part_args(rel: &str) -> Vec<String> {
    vec!["--part".into(), shared_part(rel).to_str().expect("utf8 path").into()]
}

/// `--procedural N --procedural-start K`.
fn procedural_args(n: u32, start: u32) -> Vec<String> {
    vec!["--procedural".into(), n.to_string(), "--procedural-start".into(), start.to_string()]
}

fn shared_part(rel: &str) -> PathBuf {
    let p = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../shared/data/parts").join(rel);
    assert!(
        p.is_file(),
        "shared development part missing: {} (the tests expect shared/ beside the repository)",
        p.display()
    );
    p
}

#[test]
fn help_works_on_every_subcommand() {
    for args in [
        vec!["--help"],
        vec!["cad", "--help"],
        vec!["cad", "prepare", "--help"],
        vec!["cad", "info", "--help"],
        vec!["cad", "list", "--help"],
        vec!["bench", "--help"],
    ] {
        let o = run(&args);
        assert!(o.status.success(), "{args:?}: {:?}", text(&o));
        assert!(text(&o).0.contains("Usage"), "{args:?}");
    }
    assert!(run(&["--version"]).status.success());
    let o = run(&["no-such-command"]);
    assert!(!o.status.success());
}

#[test]
fn prepare_info_list_on_a_shared_part() {
    let store = tempfile::tempdir().expect("tempdir");
    let s = store.path().to_str().expect("utf8 path");
    let gear = shared_part("sileane/gear.stl");
    let o = run(&["cad", "prepare", gear.to_str().expect("utf8"), "--store", s]);
    let (out, err) = text(&o);
    assert!(o.status.success(), "{out}{err}");
    assert!(out.contains("model     gear  (built"), "{out}");
    assert!(out.contains("symmetry  1 discrete"), "{out}");
    // Second run: served from the cache.
    let o = run(&["cad", "prepare", gear.to_str().expect("utf8"), "--store", s]);
    assert!(text(&o).0.contains("cache hit"), "{:?}", text(&o));

    let o = run(&["cad", "info", "gear", "--store", s, "--json"]);
    assert!(o.status.success(), "{:?}", text(&o));
    let v: serde_json::Value = serde_json::from_slice(&o.stdout).expect("json");
    assert_eq!(v["name"], "gear");
    let d = v["diameter_mm"].as_f64().expect("diameter");
    assert!((100.0..130.0).contains(&d), "{d}");
    assert_eq!(v["discrete_symmetries"], 1);
    assert_eq!(v["stages"].as_array().map(Vec::len), Some(3));

    // The environment variable selects the store too.
    let o = zerobp().args(["cad", "list"]).env("ZEROBP_STORE", s).output().expect("run");
    let (out, _) = text(&o);
    assert!(o.status.success() && out.contains("gear") && out.contains(" ok"), "{out}");

    let o = run(&["cad", "info", "gear", "--store", s, "--explain"]);
    assert!(text(&o).0.contains("symmetry evidence"), "{:?}", text(&o));
}

#[test]
fn a_corrupted_artifact_is_rebuilt_and_said_so() {
    let store = tempfile::tempdir().expect("tempdir");
    let s = store.path().to_str().expect("utf8 path");
    let part = shared_part("itodd/obj_10.stl");
    assert!(run(&["cad", "prepare", part.to_str().expect("utf8"), "--store", s]).status.success());
    let artifact = store.path().join("obj_10.zbpm");
    let mut bytes = std::fs::read(&artifact).expect("artifact");
    let n = bytes.len();
    bytes[n - 50] ^= 0xff;
    std::fs::write(&artifact, &bytes).expect("write");
    let o = run(&["cad", "list", "--store", s]);
    assert!(text(&o).0.contains("UNUSABLE"), "{:?}", text(&o));
    let o = run(&["cad", "info", "obj_10", "--store", s]);
    let (out, err) = text(&o);
    assert!(o.status.success(), "{out}{err}");
    assert!(out.contains("rebuilt: artifact is corrupt"), "{out}");
    assert!(err.contains("rebuilding prepared model"), "{err}");
}

#[test]
fn bad_meshes_fail_clearly_and_the_batch_goes_on() {
    let dir = tempfile::tempdir().expect("tempdir");
    let s = dir.path().join("store");
    let bad = dir.path().join("broken.stl");
    std::fs::write(&bad, b"solid nothing\nendsolid nothing\n").expect("write");
    let noise = dir.path().join("noise.ply");
    std::fs::write(&noise, [0u8; 64]).expect("write");
    let good = shared_part("itodd/obj_10.stl");
    let o = run(&[
        "cad",
        "prepare",
        bad.to_str().expect("utf8"),
        noise.to_str().expect("utf8"),
        good.to_str().expect("utf8"),
        "--store",
        s.to_str().expect("utf8"),
    ]);
    let (out, err) = text(&o);
    assert!(!o.status.success());
    assert!(err.contains("broken.stl") && err.contains("no facets"), "{err}");
    assert!(err.contains("noise.ply") && err.contains("not a mesh"), "{err}");
    assert!(err.contains("2 of 3 meshes could not be prepared"), "{err}");
    assert!(out.contains("model     obj_10"), "the good part is still prepared: {out}");

    let o = run(&["cad", "info", "nonexistent", "--store", s.to_str().expect("utf8")]);
    let (_, err) = text(&o);
    assert!(!o.status.success());
    assert!(err.contains("not in the store") && err.contains("zerobp cad prepare"), "{err}");

    let o = run(&["cad", "prepare", good.to_str().expect("utf8"), "--units", "furlong"]);
    assert!(!o.status.success());
    assert!(text(&o).1.contains("unknown unit"), "{:?}", text(&o));
    let o =
        run(&["cad", "prepare", good.to_str().expect("utf8"), "--units", "m", "--store", s.to_str().expect("utf8")]);
    assert!(text(&o).1.contains("--units"), "{:?}", text(&o));
}
