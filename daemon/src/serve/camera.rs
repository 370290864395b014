//! Depth sources behind one trait, handed to the worker at construction:
//! `replay` (frames of a BOP dataset), `sim` (a new synthetic pile per
//! capture) and `exec` (a vendor capture program with a timeout).
//!
//! A capture either returns a validated frame or an error that names the
//! source and what to do; the cycle turns it into `Fault(Camera)`. The exec
//! camera kills a program that overruns its timeout, so a hung vendor tool
//! never hangs a cycle or leaks processes.

use std::os::unix::process::CommandExt;
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::sync::Arc;
use std::time::{Duration, Instant};

use anyhow::{Context, Result, bail};
use zerobp_bop::dataset::Dataset;
use zerobp_core::frame::bin::BinBox;
use zerobp_core::frame::depth::DepthFrame;
use zerobp_core::geometry::camera::Intrinsics;
use zerobp_core::geometry::mesh::TriMesh;
use zerobp_sim::scene::{SceneConfig, SimPart, synth_scene};

/// One captured frame.
#[derive(Debug)]
pub struct Capture {
    pub depth: DepthFrame,
    /// Names the frame in logs and overlay file names.
    pub name: String,
    /// The bin pose, when the source knows it (sim, synthetic replay).
    pub bin: Option<BinBox>,
}

/// A depth camera.
pub trait Camera: Send {
    fn capture(&mut self) -> Result<Capture>;
    /// The cycle's reply is out: a source that needs time to produce a
    /// frame may start the next one now, while the robot moves (the sim
    /// camera renders its next pile; a real camera's exposure is the
    /// capture itself). Whatever is left of that time shows as capture
    /// time in the next cycle, never as vision time.
    fn prepare_next(&mut self) {}
    /// For the startup log line.
    fn describe(&self) -> String;
}

/// Frames of a BOP dataset in order, optionally looped.
#[derive(Debug)]
pub struct ReplayCamera {
    ds: Dataset,
    next: usize,
    looped: bool,
}

impl ReplayCamera {
    pub fn open(root: &Path, split: &str, looped: bool) -> Result<Self> {
        // Frames only: a recording of one's own has no ground truth.
        let ds = Dataset::open_recording(root, split)
            .with_context(|| format!("replay camera: dataset {}", root.display()))?;
        if ds.frames().is_empty() {
            bail!("replay camera: {} has no frames in split {split}", root.display());
        }
        Ok(Self { ds, next: 0, looped })
    }
}

impl Camera for ReplayCamera {
    fn capture(&mut self) -> Result<Capture> {
        if self.next >= self.ds.frames().len() {
            if !self.looped {
                bail!("replay camera: all {} frames used (set loop = true to start again)", self.ds.frames().len());
            }
            self.next = 0;
        }
        let f = &self.ds.frames()[self.next];
        self.next += 1;
        let (depth, _) = zerobp_bop::frames::load_frame(&self.ds, f).context("replay camera")?;
        // Synthetic datasets record the bin; real ones do not (then: detect).
        let bin = zerobp_bop::frames::recorded_bin(self.ds.root(), self.ds.split(), f).ok();
        Ok(Capture { depth, name: format!("scene{:06}_im{:06}", f.scene_id, f.im_id), bin })
    }

    fn describe(&self) -> String {
        format!("replay of {} ({} frames)", self.ds.root().display(), self.ds.frames().len())
    }
}

/// A rendered synthetic bin as a capture: the sensor's depth and the bin the
/// simulator knows.
pub fn sim_capture(out: &zerobp_sim::scene::SceneOutput, name: String) -> Result<Capture> {
    let mm: Vec<f32> = out.depth.depth.iter().map(|&d| (d as f64 * out.depth.depth_scale_mm) as f32).collect();
    let depth = DepthFrame::from_mm(out.intrinsics, &mm).context("sim camera: rendered depth")?;
    let bin = BinBox { camera_from_bin: out.camera_from_bin, inner_m: out.bin.inner_m };
    Ok(Capture { depth, name, bin: Some(bin) })
}

/// The sim camera's scene settings for a part (`scale` shrinks the image
/// and focal length for quicker demos).
pub fn sim_config(count: [usize; 2], scale: f64) -> Result<SceneConfig> {
    let base = SceneConfig::default();
    let k = base.intrinsics;
    let w = (k.width as f64 * scale).round() as u32;
    let h = (k.height as f64 * scale).round() as u32;
    let intrinsics = Intrinsics::try_new(w, h, k.fx * scale, k.fy * scale, k.cx * scale, k.cy * scale)
        .context("sim camera: scaled intrinsics")?;
    Ok(SceneConfig { intrinsics, count_min: count[0], count_max: count[1], threads: 1, ..base })
}

/// A live synthetic bin: every capture drops a fresh pile. The next pile is
/// rendered on a thread of its own between a cycle's reply and the next
/// trigger ([`Camera::prepare_next`]).
#[derive(Debug)]
pub struct SimCamera {
    part: Arc<SimPart>,
    cfg: SceneConfig,
    seed: u64,
    n: u64,
    name: String,
    next: Option<std::thread::JoinHandle<Result<Capture>>>,
}

impl SimCamera {
    /// `scale` shrinks the image (and focal length) for quicker demos.
    pub fn new(name: &str, mesh: &TriMesh, count: [usize; 2], seed: u64, scale: f64) -> Result<Self> {
        let part = SimPart::from_cad(mesh, 32).with_context(|| format!("sim camera: collision shape of {name}"))?;
        let cfg = sim_config(count, scale)?;
        Ok(Self { part: Arc::new(part), cfg, seed, n: 0, name: name.to_string(), next: None })
    }

    /// Pile `n` (1-based) of this camera's sequence.
    fn render(part: &SimPart, cfg: &SceneConfig, seed: u64, n: u64) -> Result<Capture> {
        let seed = seed.wrapping_mul(0x9E37_79B9_7F4A_7C15) ^ (n - 1);
        let out = synth_scene(part, cfg, seed).with_context(|| format!("sim camera: pile {n}"))?;
        sim_capture(&out, format!("sim{n:06}"))
    }
}

impl Camera for SimCamera {
    fn capture(&mut self) -> Result<Capture> {
        self.n += 1;
        match self.next.take() {
            Some(h) => h.join().unwrap_or_else(|_| bail!("sim camera: the render of pile {} panicked", self.n)),
            None => Self::render(&self.part, &self.cfg, self.seed, self.n),
        }
    }

    fn prepare_next(&mut self) {
        if self.next.is_some() {
            return;
        }
        let (part, cfg, seed, n) = (self.part.clone(), self.cfg, self.seed, self.n + 1);
        match std::thread::Builder::new()
            .name("zerobp-sim-render".into())
            .spawn(move || Self::render(&part, &cfg, seed, n))
        {
            Ok(h) => self.next = Some(h),
            // Rendered at the next capture instead.
            Err(e) => tracing::warn!("sim camera: cannot start the render thread ({e}); rendering at capture"),
        }
    }

    fn describe(&self) -> String {
        let k = self.cfg.intrinsics;
        format!(
            "sim bin of {} ({}–{} parts, {}×{})",
            self.name, self.cfg.count_min, self.cfg.count_max, k.width, k.height
        )
    }
}

/// A vendor capture program. `{out}` in its arguments is replaced by an
/// empty folder; it must write `depth.png` and `camera.json` there.
#[derive(Debug)]
pub struct ExecCamera {
    command: Vec<String>,
    timeout: Duration,
    work: PathBuf,
    n: u64,
}

impl ExecCamera {
    pub fn new(command: Vec<String>, timeout_ms: u64, work: PathBuf) -> Self {
        Self { command, timeout: Duration::from_millis(timeout_ms), work, n: 0 }
    }
}

impl Camera for ExecCamera {
    fn capture(&mut self) -> Result<Capture> {
        self.n += 1;
        let out = self.work.join("capture");
        if out.exists() {
            std::fs::remove_dir_all(&out).with_context(|| format!("exec camera: cannot clear {}", out.display()))?;
        }
        std::fs::create_dir_all(&out).with_context(|| format!("exec camera: cannot create {}", out.display()))?;
        let args: Vec<String> = self.command.iter().map(|a| a.replace("{out}", &out.display().to_string())).collect();
        // Its own process group, so a timeout kills whatever it started too.
        let mut child = Command::new(&args[0])
            .args(&args[1..])
            .process_group(0)
            .stdin(Stdio::null())
            .stdout(Stdio::null())
            .stderr(Stdio::piped())
            .spawn()
            .with_context(|| format!("exec camera: cannot start {} (check camera.command)", args[0]))?;
        let start = Instant::now();
        let status = loop {
            if let Some(s) = child.try_wait().context("exec camera: waiting for the capture program")? {
                break s;
            }
            if start.elapsed() > self.timeout {
                let group = nix::unistd::Pid::from_raw(child.id() as i32);
                let _ = nix::sys::signal::killpg(group, nix::sys::signal::Signal::SIGKILL);
                let _ = child.kill();
                let _ = child.wait();
                bail!("exec camera: {} did not finish within {} ms (killed)", args[0], self.timeout.as_millis());
            }
            std::thread::sleep(Duration::from_millis(5));
        };
        if !status.success() {
            let mut err = String::new();
            if let Some(mut e) = child.stderr.take() {
                use std::io::Read;
                let _ = e.read_to_string(&mut err);
            }
            let last = err.lines().last().unwrap_or("").trim().to_string();
            bail!(
                "exec camera: {} failed ({status}){}",
                args[0],
                if last.is_empty() { String::new() } else { format!(": {last}") }
            );
        }
        let depth = read_depth_dir(&out)?;
        Ok(Capture { depth, name: format!("exec{:06}", self.n), bin: None })
    }

    fn describe(&self) -> String {
        format!("exec `{}` (timeout {} ms)", self.command.join(" "), self.timeout.as_millis())
    }
}

/// Reads `depth.png` + `camera.json` (fx, fy, cx, cy, depth_scale) from `dir`.
pub fn read_depth_dir(dir: &Path) -> Result<DepthFrame> {
    Ok(zerobp_bop::frames::read_depth_files(&dir.join("depth.png"), &dir.join("camera.json"))?)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn write_frame(dir: &Path) {
        std::fs::create_dir_all(dir).expect("write the test fixture");
        let img = image::ImageBuffer::<image::Luma<u16>, _>::from_fn(64, 48, |_, _| image::Luma([8000u16]));
        img.save(dir.join("depth.png")).expect("write the test fixture");
        std::fs::write(dir.join("camera.json"), r#"{"fx":50,"fy":50,"cx":32,"cy":24,"depth_scale":0.1}"#)
            .expect("write the test fixture");
    }

    #[test]
    fn the_sim_camera_renders_the_same_piles_ahead_of_time() {
        let mesh =
            TriMesh::cuboid(nalgebra::Point3::new(-0.03, -0.02, -0.005), nalgebra::Point3::new(0.03, 0.02, 0.005));
        let mut on_demand = SimCamera::new("plate", &mesh, [2, 3], 11, 0.2).expect("sim camera");
        let mut ahead = SimCamera::new("plate", &mesh, [2, 3], 11, 0.2).expect("sim camera");
        for _ in 0..2 {
            let a = on_demand.capture().expect("capture");
            ahead.prepare_next();
            assert!(ahead.next.is_some(), "the next pile renders in the background");
            let b = ahead.capture().expect("capture");
            assert_eq!((a.name.as_str(), a.depth.depth_m()), (b.name.as_str(), b.depth.depth_m()));
        }
    }

    #[test]
    fn exec_camera_reads_what_the_program_wrote() {
        let tmp = tempfile::tempdir().unwrap_or_else(|e| panic!("{e}"));
        let src = tmp.path().join("src");
        write_frame(&src);
        let cmd = vec!["sh".into(), "-c".into(), format!("cp {}/* \"$0\"", src.display()), "{out}".into()];
        let mut cam = ExecCamera::new(cmd, 5000, tmp.path().join("work"));
        let c = cam.capture().unwrap_or_else(|e| panic!("{e:#}"));
        assert_eq!((c.depth.width(), c.depth.height()), (64, 48));
    }

    #[test]
    fn exec_camera_failures_are_named() {
        let tmp = tempfile::tempdir().unwrap_or_else(|e| panic!("{e}"));
        let fail = |cmd: &[&str], timeout| {
            let mut cam = ExecCamera::new(cmd.iter().map(|s| s.to_string()).collect(), timeout, tmp.path().join("w"));
            format!("{:#}", cam.capture().err().map(|e| format!("{e:#}")).unwrap_or_default())
        };
        let e = fail(&["sh", "-c", "echo sensor not connected >&2; exit 3"], 5000);
        assert!(e.contains("exit status: 3") && e.contains("sensor not connected"), "{e}");
        let t = Instant::now();
        let e = fail(&["sleep", "5"], 200);
        assert!(e.contains("did not finish within 200 ms"), "{e}");
        assert!(t.elapsed() < Duration::from_secs(4), "the hung program was killed");
        let e = fail(&["/nonexistent/capture"], 200);
        assert!(e.contains("cannot start /nonexistent/capture"), "{e}");
        let e = fail(&["true"], 1000);
        assert!(e.contains("camera.json"), "{e}");
    }
}
