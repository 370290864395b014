//! The daemon's TOML configuration: parsed strictly (unknown keys are
//! errors, so a typo never silently falls back to a default), then
//! validated as a whole, each error naming the file, the key and the fix.
//!
//! An example with every key is `systemd/zerobp.toml`.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use anyhow::{Context, Result, bail};
use serde::{Deserialize, Serialize};
use zerobp_core::grasp::{PickParams, PickStrategy};
pub use zerobp_pipeline::Backend;

/// How the PLC is connected.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Deserialize, Serialize)]
#[serde(rename_all = "lowercase")]
pub enum Transport {
    /// A serial port (`link.device`, `link.baud`).
    #[default]
    Serial,
    /// A socketcan interface (`link.interface`, `link.can_base_id`).
    Can,
}

/// How feasible grasps are ranked (`pick.strategy`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Deserialize, Serialize)]
#[serde(rename_all = "kebab-case")]
pub enum StrategyName {
    /// Height, score and clearance together.
    #[default]
    Weighted,
    HighestPart,
    HighestGrasp,
    BestScore,
}

impl StrategyName {
    /// The grasp ranking this names.
    pub fn strategy(self) -> PickStrategy {
        match self {
            StrategyName::Weighted => PickParams::default().strategy,
            StrategyName::HighestPart => PickStrategy::HighestPart,
            StrategyName::HighestGrasp => PickStrategy::HighestGrasp,
            StrategyName::BestScore => PickStrategy::BestScore,
        }
    }
}

#[derive(Debug, Clone, Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
pub struct Config {
    pub camera: CameraConfig,
    pub link: LinkConfig,
    #[serde(default)]
    pub cycle: CycleConfig,
    #[serde(default)]
    pub store: StoreConfig,
    /// PLC part id → model name in the store (`zerobp cad list`).
    pub parts: BTreeMap<String, String>,
    #[serde(default)]
    pub robot: RobotConfig,
    #[serde(default)]
    pub bin: BinConfig,
    #[serde(default)]
    pub output: OutputConfig,
    #[serde(default)]
    pub pick: PickConfig,
    #[serde(default)]
    pub estimator: EstimatorConfig,
}

/// The registration backend.
#[derive(Debug, Clone, Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
pub struct EstimatorConfig {
    /// "fpfh" (handcrafted, the default), "learned" (ONNX fp32),
    /// "learned-int8" (static int8) or "learned-dyn8" (dynamic int8). When
    /// the learned network cannot be loaded (no ONNX Runtime library, wrong
    /// version, damaged graphs) the daemon says why and serves with "fpfh".
    #[serde(default)]
    pub backend: Backend,
    /// The method's tunables (TOML, any subset of `zerobp estimate
    /// --print-params`); `cycle.max_instances` sets the budget.
    pub params: Option<PathBuf>,
    /// libonnxruntime.so.1.31.x; default: $ORT_DYLIB_PATH, then the
    /// documented paths (see learned/).
    pub ort_library: Option<PathBuf>,
    /// The learned network's manifest.json (default: models/manifest.json).
    pub learned_manifest: Option<PathBuf>,
    #[serde(default = "default_ort_threads")]
    pub ort_threads: usize,
    /// "learned" (the default: region growing on depth, and each segment's
    /// pieces where the boundary network sees parts end, registered when
    /// no pose explains the whole segment) or "geometric" (region growing
    /// alone). When the network cannot be loaded the daemon says why and
    /// segments geometrically.
    #[serde(default)]
    pub segmenter: SegmenterChoice,
    /// The boundary network's manifest.json (default:
    /// models/boundary/manifest.json under the working directory, else
    /// /usr/local/share/zerobp/models/boundary/manifest.json).
    pub boundary_manifest: Option<PathBuf>,
}

/// `[estimator] segmenter`.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Deserialize, Serialize)]
#[serde(rename_all = "lowercase")]
pub enum SegmenterChoice {
    Geometric,
    #[default]
    Learned,
}

impl Default for EstimatorConfig {
    fn default() -> Self {
        Self {
            backend: Backend::default(),
            params: None,
            ort_library: None,
            learned_manifest: None,
            ort_threads: default_ort_threads(),
            segmenter: SegmenterChoice::default(),
            boundary_manifest: None,
        }
    }
}

/// One: see `zerobp_learned::SessionOptions::intra_threads`.
fn default_ort_threads() -> usize {
    zerobp_learned::SessionOptions::default().intra_threads
}

/// Where depth frames come from.
#[derive(Debug, Clone, Deserialize, Serialize)]
#[serde(tag = "source", rename_all = "lowercase", deny_unknown_fields)]
pub enum CameraConfig {
    /// Frames of a BOP (or `zerobp synth`) dataset, in order.
    Replay {
        dataset: PathBuf,
        #[serde(default = "default_split")]
        split: String,
        /// Start again at the first frame after the last (else: camera fault).
        #[serde(default = "yes", rename = "loop")]
        looped: bool,
    },
    /// A live synthetic bin: a new physics pile of the part for every capture.
    Sim {
        /// Model name in the store to pile up.
        part: String,
        #[serde(default = "default_count")]
        count: [usize; 2],
        #[serde(default)]
        seed: u64,
        /// Scale of the image (1.0 = 1280×1024, 0.5 = 640×512).
        #[serde(default = "one")]
        scale: f64,
    },
    /// A vendor capture command: run with `{out}` replaced by an empty
    /// folder, it must write `depth.png` (16-bit) and `camera.json`
    /// (fx, fy, cx, cy, depth_scale) there and exit 0.
    Exec {
        command: Vec<String>,
        #[serde(default = "default_exec_timeout")]
        timeout_ms: u64,
    },
}

#[derive(Debug, Clone, Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
pub struct LinkConfig {
    #[serde(default)]
    pub transport: Transport,
    /// Serial device (e.g. /dev/ttyUSB0, /dev/serial/by-id/…).
    pub device: Option<PathBuf>,
    #[serde(default = "default_baud")]
    pub baud: u32,
    #[serde(default = "default_hb_interval")]
    pub heartbeat_interval_ms: u64,
    #[serde(default = "default_hb_timeout")]
    pub heartbeat_timeout_ms: u64,
    #[serde(default = "default_reopen")]
    pub reopen_interval_ms: u64,
    /// CAN interface (transport "can"), e.g. "can0".
    pub interface: Option<String>,
    /// First of the CAN identifiers base + 0..=8 (docs/protocol.md).
    #[serde(default = "default_can_base_id")]
    pub can_base_id: u16,
    /// CAN FD: every message in one FD frame (needs an FD-capable interface).
    #[serde(default)]
    pub can_fd: bool,
}

#[derive(Debug, Clone, Copy, Deserialize, Serialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct CycleConfig {
    /// Trigger → reply, all stages together.
    pub budget_ms: u64,
    pub capture_ms: u64,
    pub estimate_ms: u64,
    /// Time to get the reply onto the link; an older reply is dropped.
    pub reply_ms: u64,
    /// Register at most this many instances per cycle (largest first).
    pub max_instances: usize,
}

#[derive(Debug, Clone, Default, Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
pub struct StoreConfig {
    /// Model store; default: `$STATE_DIRECTORY/models` under systemd.
    pub dir: Option<PathBuf>,
}

#[derive(Debug, Clone, Default, Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
pub struct RobotConfig {
    /// Eye-to-hand (a camera fixed over the cell): the hand-eye result
    /// (`zerobp calibrate hand-eye --out`), poses go out in the robot's
    /// base frame. Without it, `flange_from_camera` or `frame = "bin"`,
    /// every trigger is answered `Fault(Config)`; an `exec` camera requires
    /// one of the two files at startup.
    pub base_from_camera: Option<PathBuf>,
    /// Eye-in-hand (the camera on the flange): the hand-eye result of
    /// `zerobp calibrate hand-eye --mode eye-in-hand --out`. Each cycle
    /// composes `base_from_flange · flange_from_camera` with the flange pose
    /// at capture: the one the trigger carries (`TriggerAt`,
    /// docs/protocol.md), else `capture_flange`.
    pub flange_from_camera: Option<PathBuf>,
    /// Eye-in-hand: the flange pose at capture for plain Triggers (a robot
    /// that always captures from one taught pose), `{ translation_mm = [x,
    /// y, z], quaternion_wxyz = [w, x, y, z] }` in the base frame. Without
    /// it a plain Trigger is answered `Fault(Config)`.
    pub capture_flange: Option<zerobp_calibration::files::PoseMm>,
    /// The frame poses go out in: `"base"` (the default: the robot's, by
    /// the hand-eye file) or `"bin"` (sim cells only: the bin frame of a
    /// camera that knows the bin, sim or synthetic replay; said at startup
    /// and in STATUS).
    #[serde(default)]
    pub frame: PoseFrame,
}

impl RobotConfig {
    /// Whether a hand-eye file (either mode) is configured.
    pub fn has_hand_eye(&self) -> bool {
        self.base_from_camera.is_some() || self.flange_from_camera.is_some()
    }
}

/// The frame poses are sent in (`robot.frame`).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Deserialize, Serialize)]
#[serde(rename_all = "kebab-case")]
pub enum PoseFrame {
    /// The robot's base frame, from `robot.base_from_camera`.
    #[default]
    Base,
    /// The bin frame (sim cells: no robot).
    Bin,
}

#[derive(Debug, Clone, Default, Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
pub struct BinConfig {
    /// Use the bin pose the camera source knows (sim, synthetic replay)
    /// instead of detecting the bin in each frame.
    #[serde(default)]
    pub calibrated: bool,
    /// A fixed cell's bin (`[bin.box]`): used as the calibrated bin, and
    /// every frame's floor and walls are checked against it first; a moved,
    /// missing or covered bin is `NoPick(BinNotFound)` saying how far it
    /// moved.
    #[serde(rename = "box")]
    pub configured: Option<BinBoxConfig>,
}

/// The frame `[bin.box]`'s pose is given in.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Deserialize, Serialize)]
#[serde(rename_all = "kebab-case")]
pub enum BinBoxFrame {
    /// The robot's base frame, through the hand-eye file (the default: it
    /// stays right when the camera is re-mounted and re-calibrated).
    #[default]
    Base,
    /// The camera frame (a fixed camera only).
    Camera,
}

/// The bin's inner box: the pose of its frame (origin at the inner floor's
/// centre, z up out of the bin, x along its length) and its inner size.
#[derive(Debug, Clone, Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
pub struct BinBoxConfig {
    #[serde(default)]
    pub frame: BinBoxFrame,
    pub translation_mm: [f64; 3],
    pub quaternion_wxyz: [f64; 4],
    /// Inner length (x), width (y) and wall height (z), mm.
    pub inner_mm: [f64; 3],
    /// How far the frame's floor and walls may lie behind where the box
    /// puts them, mm (sensor noise and the bin's play in its fixture).
    #[serde(default = "default_bin_tolerance")]
    pub tolerance_mm: f64,
}

impl BinBoxConfig {
    /// The pose (`frame_from_bin`, metres) of the box.
    pub fn pose(&self) -> Result<zerobp_core::geometry::transform::Rigid3> {
        let p = zerobp_calibration::files::PoseMm {
            translation_mm: self.translation_mm,
            quaternion_wxyz: Some(self.quaternion_wxyz),
            rotation_row_major: None,
        };
        p.to_rigid("bin.box").map_err(|e| anyhow::anyhow!("{e}"))
    }
}

fn default_bin_tolerance() -> f64 {
    10.0
}

#[derive(Debug, Clone, Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
pub struct OutputConfig {
    /// Write an overlay PNG of every cycle here (for commissioning).
    pub overlay_dir: Option<PathBuf>,
    /// The black box: the last cycles on disk (capture, intrinsics, bin,
    /// result, timings, overlay; `zerobp replay-cycle DIR/test/NNNNNN`
    /// reproduces one, `zerobp estimate --scene DIR` runs on all). Default:
    /// `$STATE_DIRECTORY/blackbox` under systemd, else none.
    pub blackbox_dir: Option<PathBuf>,
    /// Cycles the black box keeps (0: no black box).
    #[serde(default = "default_blackbox_cycles")]
    pub blackbox_cycles: usize,
    /// Megabytes the black box keeps, all cycles together.
    #[serde(default = "default_blackbox_mb")]
    pub blackbox_mb: u64,
}

impl Default for OutputConfig {
    fn default() -> Self {
        Self {
            overlay_dir: None,
            blackbox_dir: None,
            blackbox_cycles: default_blackbox_cycles(),
            blackbox_mb: default_blackbox_mb(),
        }
    }
}

fn default_blackbox_cycles() -> usize {
    50
}
fn default_blackbox_mb() -> u64 {
    1000
}

/// Grasp choice (see `zerobp_core::grasp`).
#[derive(Debug, Clone, Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
pub struct PickConfig {
    /// "weighted" (height, score and clearance together; the default),
    /// "highest-part", "highest-grasp" or "best-score".
    #[serde(default)]
    pub strategy: StrategyName,
    /// Gripper name from the parts' grasp files; "suction" is zerobp's
    /// default 20 mm cup when a file defines none.
    #[serde(default = "default_gripper")]
    pub gripper: String,
    /// Largest distance of a grasp from the robot base origin.
    pub max_reach_mm: Option<f64>,
    /// Poses scoring below this are not picked (0..1).
    #[serde(default = "default_min_score")]
    pub min_score: f64,
    /// A suction cup's surface must show in the measured depth where the
    /// pose puts it (within 2.5 mm over the cup's disc); false: not tested.
    #[serde(default = "default_true")]
    pub surface_check: bool,
}

impl Default for PickConfig {
    fn default() -> Self {
        Self {
            strategy: StrategyName::default(),
            gripper: default_gripper(),
            max_reach_mm: None,
            min_score: default_min_score(),
            surface_check: true,
        }
    }
}

fn default_gripper() -> String {
    "suction".into()
}
fn default_true() -> bool {
    true
}

fn default_min_score() -> f64 {
    0.2
}

fn default_split() -> String {
    "test".into()
}
fn yes() -> bool {
    true
}
fn one() -> f64 {
    1.0
}
fn default_count() -> [usize; 2] {
    [6, 12]
}
fn default_exec_timeout() -> u64 {
    3000
}
fn default_baud() -> u32 {
    115_200
}
fn default_hb_interval() -> u64 {
    1000
}
fn default_hb_timeout() -> u64 {
    3500
}
fn default_reopen() -> u64 {
    1000
}
fn default_can_base_id() -> u16 {
    zerobp_protocol::can::DEFAULT_BASE_ID
}

impl Default for CycleConfig {
    fn default() -> Self {
        Self { budget_ms: 5000, capture_ms: 2000, estimate_ms: 4000, reply_ms: 200, max_instances: 8 }
    }
}

impl Config {
    /// Reads, parses and validates `path`.
    pub fn load(path: &Path) -> Result<Self> {
        let text = std::fs::read_to_string(path).with_context(|| {
            format!("cannot read config {} (see systemd/zerobp.toml for an example)", path.display())
        })?;
        Self::parse(&text, &path.display().to_string())
    }

    /// Parses and validates `text`; `what` names the file in errors.
    pub fn parse(text: &str, what: &str) -> Result<Self> {
        let cfg: Config = toml::from_str(text).map_err(|e| anyhow::anyhow!("{what}: {e}"))?;
        cfg.validate().map_err(|e| anyhow::anyhow!("{what}: {e}"))?;
        Ok(cfg)
    }

    /// The part table with numeric ids.
    pub fn part_ids(&self) -> Result<BTreeMap<u16, String>> {
        self.parts
            .iter()
            .map(|(k, v)| {
                k.parse::<u16>()
                    .map(|id| (id, v.clone()))
                    .map_err(|_| anyhow::anyhow!("parts.{k}: part ids are numbers 0..=65535 (the PLC's part_id)"))
            })
            .collect()
    }

    fn validate(&self) -> Result<()> {
        fn range(key: &str, v: u64, lo: u64, hi: u64) -> Result<()> {
            if v < lo || v > hi {
                bail!("{key} = {v} is out of range: must be {lo}..={hi}");
            }
            Ok(())
        }
        let c = &self.cycle;
        range("cycle.budget_ms", c.budget_ms, 100, 600_000)?;
        range("cycle.capture_ms", c.capture_ms, 10, c.budget_ms)?;
        range("cycle.estimate_ms", c.estimate_ms, 10, c.budget_ms)?;
        range("cycle.reply_ms", c.reply_ms, 1, c.budget_ms)?;
        range("cycle.max_instances", c.max_instances as u64, 1, 100)?;
        let l = &self.link;
        match l.transport {
            Transport::Serial => {
                if l.device.is_none() {
                    bail!("link.device is missing: the serial device, e.g. device = \"/dev/ttyUSB0\"");
                }
            }
            Transport::Can => {
                let Some(iface) = l.interface.as_deref() else {
                    bail!(
                        "link.interface is missing: the CAN interface, e.g. interface = \"can0\" (`ip link show type can`)"
                    );
                };
                // IFNAMSIZ - 1; no '/', no spaces: what the kernel accepts.
                if iface.is_empty() || iface.len() > 15 || iface.contains(['/', ' ', '\t', ':']) {
                    bail!("link.interface = {iface:?} is not an interface name: e.g. \"can0\" (at most 15 characters)");
                }
                if l.can_base_id > crate::serve::can_link::MAX_BASE_ID {
                    bail!(
                        "link.can_base_id = {:#x} leaves no room for the 9 identifiers base + 0..=8: must be at most {:#x}",
                        l.can_base_id,
                        crate::serve::can_link::MAX_BASE_ID
                    );
                }
            }
        }
        const BAUDS: [u32; 9] = [9600, 19_200, 38_400, 57_600, 115_200, 230_400, 460_800, 921_600, 1_000_000];
        if !BAUDS.contains(&l.baud) {
            bail!("link.baud = {}: use one of {BAUDS:?}", l.baud);
        }
        range("link.heartbeat_interval_ms", l.heartbeat_interval_ms, 50, 60_000)?;
        range("link.heartbeat_timeout_ms", l.heartbeat_timeout_ms, 2 * l.heartbeat_interval_ms, 600_000)?;
        range("link.reopen_interval_ms", l.reopen_interval_ms, 10, 60_000)?;
        match &self.camera {
            CameraConfig::Exec { command, timeout_ms } => {
                if command.is_empty() {
                    bail!("camera.command is empty: give the capture program and its arguments");
                }
                range("camera.timeout_ms", *timeout_ms, 10, 600_000)?;
                if self.robot.frame == PoseFrame::Bin {
                    bail!(
                        "robot.frame = \"bin\" needs a camera that knows the bin (sim, or replay of a synthetic \
                         dataset); a real camera needs robot.base_from_camera (zerobp calibrate hand-eye --out FILE)"
                    );
                }
                if !self.robot.has_hand_eye() {
                    bail!(
                        "robot.base_from_camera is missing: a real camera needs the hand-eye calibration \
                         (zerobp calibrate hand-eye --out FILE; robot.flange_from_camera for a camera on the \
                         flange)"
                    );
                }
                if self.bin.calibrated {
                    bail!("bin.calibrated = true needs a camera that knows the bin pose (sim or replay)");
                }
            }
            CameraConfig::Sim { count, scale, .. } => {
                if count[0] == 0 || count[0] > count[1] || count[1] > 60 {
                    bail!("camera.count = {count:?}: must be [min, max] with 1 ≤ min ≤ max ≤ 60");
                }
                if !(0.2..=1.0).contains(scale) {
                    bail!("camera.scale = {scale}: must be 0.2..=1.0");
                }
            }
            CameraConfig::Replay { .. } => {}
        }
        let r = &self.robot;
        if r.frame == PoseFrame::Bin && r.has_hand_eye() {
            let key = if r.base_from_camera.is_some() { "base_from_camera" } else { "flange_from_camera" };
            bail!(
                "robot.frame = \"bin\" and robot.{key} contradict each other: poses go out in the \
                 robot's base frame (keep the hand-eye file, drop frame) or in the bin frame (a sim cell: drop \
                 {key})"
            );
        }
        if r.base_from_camera.is_some() && r.flange_from_camera.is_some() {
            bail!(
                "robot.base_from_camera and robot.flange_from_camera are both set: the camera is fixed over the \
                 cell (eye-to-hand, keep base_from_camera) or on the flange (eye-in-hand, keep flange_from_camera)"
            );
        }
        if let Some(p) = &r.capture_flange {
            if r.flange_from_camera.is_none() {
                bail!(
                    "robot.capture_flange is a flange pose for a camera on the flange: set \
                     robot.flange_from_camera too, or drop capture_flange (a fixed camera needs no flange pose)"
                );
            }
            p.to_rigid("robot.capture_flange").map_err(|e| anyhow::anyhow!("{e}"))?;
        }
        if let Some(b) = &self.bin.configured {
            if self.bin.calibrated {
                bail!(
                    "bin.calibrated = true and [bin.box] contradict each other: the camera source's bin (sim, \
                     replay) or the configured box, not both"
                );
            }
            b.pose()?;
            if !b.inner_mm.iter().all(|v| v.is_finite() && *v > 10.0 && *v < 5000.0) {
                bail!("bin.box.inner_mm = {:?}: inner length, width and wall height, each 10..5000 mm", b.inner_mm);
            }
            if !(1.0..=100.0).contains(&b.tolerance_mm) {
                bail!("bin.box.tolerance_mm = {}: must be 1..=100", b.tolerance_mm);
            }
            match b.frame {
                BinBoxFrame::Base if !r.has_hand_eye() => bail!(
                    "bin.box is in the robot's base frame (frame = \"base\", the default), which needs the \
                     hand-eye file (robot.base_from_camera); or give the pose in the camera frame: frame = \"camera\""
                ),
                BinBoxFrame::Camera if r.flange_from_camera.is_some() => bail!(
                    "bin.box.frame = \"camera\" with a camera on the flange: the camera moves, the bin does not; \
                     give the box in the robot's base frame (frame = \"base\")"
                ),
                _ => {}
            }
        }
        range("output.blackbox_cycles", self.output.blackbox_cycles as u64, 0, 100_000)?;
        range("output.blackbox_mb", self.output.blackbox_mb, 10, 1_000_000)?;
        range("estimator.ort_threads", self.estimator.ort_threads as u64, 1, 64)?;
        if !(0.0..=1.0).contains(&self.pick.min_score) {
            bail!("pick.min_score = {}: must be 0..=1", self.pick.min_score);
        }
        if let Some(r) = self.pick.max_reach_mm.filter(|r| !(*r > 0.0 && *r < 10_000.0)) {
            bail!("pick.max_reach_mm = {r}: must be in (0, 10000)");
        }
        if self.parts.is_empty() {
            bail!("[parts] is empty: map at least one PLC part id to a model, e.g. 1 = \"gear\"");
        }
        self.part_ids()?;
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const GOOD: &str = r#"
[camera]
source = "sim"
part = "gear"
count = [4, 8]

[link]
device = "/dev/ttyUSB0"

[parts]
1 = "gear"
"#;

    #[test]
    fn a_minimal_config_takes_defaults() {
        let c = Config::parse(GOOD, "t.toml").unwrap_or_else(|e| panic!("{e:#}"));
        assert_eq!(c.cycle, CycleConfig::default());
        assert_eq!(c.link.baud, 115_200);
        assert_eq!(c.part_ids().ok().and_then(|p| p.get(&1).cloned()).as_deref(), Some("gear"));
    }

    fn err(text: &str) -> String {
        format!("{:#}", Config::parse(text, "z.toml").err().map(|e| format!("{e:#}")).unwrap_or_default())
    }

    #[test]
    fn unknown_keys_are_rejected_with_their_name() {
        let e = err(&GOOD.replace("[link]", "[link]\nbaudrate = 9600"));
        assert!(e.contains("z.toml") && e.contains("baudrate"), "{e}");
        let e = err(&format!(
            "{GOOD}\n[cycle]\nbudget_ms = 100\ncapture_ms = 10\nestimate_ms = 10\nreply_ms = 1\nmax_instances = 1\nretries = 3\n"
        ));
        assert!(e.contains("retries"), "{e}");
    }

    #[test]
    fn ranges_and_cross_checks_name_the_key() {
        let e = err(&GOOD.replace("[link]", "[link]\nbaud = 1234"));
        assert!(e.contains("link.baud = 1234"), "{e}");
        let e = err(&GOOD.replace("[link]", "[link]\nheartbeat_interval_ms = 1000\nheartbeat_timeout_ms = 1500"));
        assert!(e.contains("link.heartbeat_timeout_ms"), "{e}");
        let e = err(&GOOD.replace("count = [4, 8]", "count = [9, 8]"));
        assert!(e.contains("camera.count"), "{e}");
        let e = err(&GOOD.replace("1 = \"gear\"", "one = \"gear\""));
        assert!(e.contains("parts.one"), "{e}");
        let exec =
            GOOD.replace("source = \"sim\"\npart = \"gear\"\ncount = [4, 8]", "source = \"exec\"\ncommand = [\"cap\"]");
        let e = err(&exec);
        assert!(e.contains("robot.base_from_camera"), "{e}");
        let e = err(&GOOD.replace("device = \"/dev/ttyUSB0\"", ""));
        assert!(e.contains("link.device"), "{e}");
    }

    #[test]
    fn the_pose_frame_is_said_explicitly_and_checked() {
        let c = Config::parse(GOOD, "t.toml").unwrap_or_else(|e| panic!("{e:#}"));
        assert_eq!((c.robot.frame, c.robot.base_from_camera.as_ref()), (PoseFrame::Base, None));
        let bin = format!("{GOOD}\n[robot]\nframe = \"bin\"\n");
        let c = Config::parse(&bin, "t.toml").unwrap_or_else(|e| panic!("{e:#}"));
        assert_eq!(c.robot.frame, PoseFrame::Bin);
        let e = err(&format!("{bin}base_from_camera = \"/etc/zerobp/he.toml\"\n"));
        assert!(e.contains("robot.frame = \"bin\" and robot.base_from_camera contradict"), "{e}");
        let exec =
            bin.replace("source = \"sim\"\npart = \"gear\"\ncount = [4, 8]", "source = \"exec\"\ncommand = [\"cap\"]");
        let e = err(&exec);
        assert!(e.contains("robot.frame = \"bin\" needs a camera that knows the bin"), "{e}");
        let e = err(&bin.replace("\"bin\"", "\"world\""));
        assert!(e.contains("world") && e.contains("`bin`"), "{e}");
    }

    #[test]
    fn a_camera_on_the_flange_is_configured_by_its_own_keys() {
        let exec =
            GOOD.replace("source = \"sim\"\npart = \"gear\"\ncount = [4, 8]", "source = \"exec\"\ncommand = [\"cap\"]");
        let eih = format!("{exec}\n[robot]\nflange_from_camera = \"/etc/zerobp/flange_from_camera.toml\"\n");
        let c = Config::parse(&eih, "t.toml").unwrap_or_else(|e| panic!("{e:#}"));
        assert!(c.robot.has_hand_eye() && c.robot.capture_flange.is_none());
        let taught = format!(
            "{eih}capture_flange = {{ translation_mm = [350.0, 0.0, 900.0], quaternion_wxyz = [0.0, 1.0, 0.0, 0.0] }}\n"
        );
        let c = Config::parse(&taught, "t.toml").unwrap_or_else(|e| panic!("{e:#}"));
        assert_eq!(c.robot.capture_flange.map(|p| p.translation_mm), Some([350.0, 0.0, 900.0]));
        let e = err(&taught.replace("[0.0, 1.0, 0.0, 0.0]", "[0.0, 2.0, 0.0, 0.0]"));
        assert!(e.contains("robot.capture_flange"), "{e}");
        let e = err(&format!("{eih}base_from_camera = \"/etc/zerobp/he.toml\"\n"));
        assert!(e.contains("both set") && e.contains("eye-in-hand"), "{e}");
        let sim = format!(
            "{GOOD}\n[robot]\ncapture_flange = {{ translation_mm = [0.0, 0.0, 0.0], quaternion_wxyz = [1.0, 0.0, 0.0, 0.0] }}\n"
        );
        let e = err(&sim);
        assert!(e.contains("robot.capture_flange is a flange pose"), "{e}");
    }

    #[test]
    fn a_configured_bin_box_is_checked_against_its_frame() {
        let boxed = format!(
            "{GOOD}\n[bin.box]\nframe = \"camera\"\ntranslation_mm = [0.0, 0.0, 1000.0]\n\
             quaternion_wxyz = [0.0, 1.0, 0.0, 0.0]\ninner_mm = [300.0, 200.0, 150.0]\n"
        );
        let c = Config::parse(&boxed, "t.toml").unwrap_or_else(|e| panic!("{e:#}"));
        let b = c.bin.configured.as_ref().expect("box");
        assert_eq!((b.frame, b.tolerance_mm), (BinBoxFrame::Camera, 10.0));
        let t = b.pose().unwrap_or_else(|e| panic!("{e:#}"));
        assert!((t.translation.vector.z - 1.0).abs() < 1e-12);
        let e = err(&boxed.replace("frame = \"camera\"\n", ""));
        assert!(e.contains("robot.base_from_camera") && e.contains("frame = \"camera\""), "{e}");
        let e = err(&boxed.replace("[300.0, 200.0, 150.0]", "[300.0, 200.0, 0.0]"));
        assert!(e.contains("bin.box.inner_mm"), "{e}");
        let e = err(&boxed.replace("[bin.box]", "[bin]\ncalibrated = true\n\n[bin.box]"));
        assert!(e.contains("contradict"), "{e}");
        let e = err(&format!("{boxed}tolerance_mm = 0.1\n"));
        assert!(e.contains("bin.box.tolerance_mm"), "{e}");
        let e = err(&boxed.replace("[0.0, 1.0, 0.0, 0.0]", "[0.0, 0.0, 0.0, 0.0]"));
        assert!(e.contains("bin.box"), "{e}");
    }

    #[test]
    fn can_transport_keys_default_and_validate() {
        let can = GOOD.replace("device = \"/dev/ttyUSB0\"", "transport = \"can\"\ninterface = \"can0\"");
        let c = Config::parse(&can, "t.toml").unwrap_or_else(|e| panic!("{e:#}"));
        assert_eq!((c.link.interface.as_deref(), c.link.can_base_id, c.link.can_fd), (Some("can0"), 0x300, false));
        let c = Config::parse(&can.replace("[link]", "[link]\ncan_base_id = 0x7F7\ncan_fd = true"), "t.toml")
            .unwrap_or_else(|e| panic!("{e:#}"));
        assert_eq!((c.link.can_base_id, c.link.can_fd), (0x7F7, true));
        let e = err(&can.replace("interface = \"can0\"", ""));
        assert!(e.contains("link.interface is missing"), "{e}");
        let e = err(&can.replace("\"can0\"", "\"/dev/can0\""));
        assert!(e.contains("link.interface = \"/dev/can0\""), "{e}");
        let e = err(&can.replace("[link]", "[link]\ncan_base_id = 0x7F8"));
        assert!(e.contains("link.can_base_id = 0x7f8") && e.contains("0x7f7"), "{e}");
        let e = err(&can.replace("\"can\"", "\"canbus\""));
        assert!(e.contains("transport = \"canbus\"") && e.contains("`can`"), "{e}");
    }

    #[test]
    fn choices_are_typed_and_a_wrong_one_lists_the_right_ones() {
        let c = Config::parse(
            &GOOD.replace(
                "[parts]",
                "[pick]\nstrategy = \"best-score\"\n\n[estimator]\nbackend = \"learned-int8\"\n\n[parts]",
            ),
            "t.toml",
        )
        .unwrap_or_else(|e| panic!("{e:#}"));
        assert_eq!((c.pick.strategy, c.estimator.backend), (StrategyName::BestScore, Backend::LearnedInt8));
        assert_eq!(c.pick.strategy.strategy(), PickStrategy::BestScore);
        let e = err(&GOOD.replace("[parts]", "[pick]\nstrategy = \"highest\"\n\n[parts]"));
        assert!(e.contains("z.toml") && e.contains("highest") && e.contains("`highest-part`"), "{e}");
        let e = err(&GOOD.replace("[parts]", "[estimator]\nbackend = \"onnx\"\n\n[parts]"));
        assert!(e.contains("onnx") && e.contains("`learned-int8`"), "{e}");
    }

    #[test]
    fn the_shipped_example_is_valid() {
        let text = include_str!("../../../systemd/zerobp.toml");
        Config::parse(text, "systemd/zerobp.toml").unwrap_or_else(|e| panic!("{e:#}"));
    }
}
