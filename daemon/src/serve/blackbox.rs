//! The black box: the last cycles on disk, in a ring capped by count and
//! size, so a field engineer can send one folder that shows what the cell
//! saw and `zerobp replay-cycle` can reproduce any of its results exactly.
//!
//! The ring is a BOP dataset (`<dir>/test/<cycle:06>/`, one image per
//! cycle, `test_targets_bop19.json` naming each cycle's part, the parts'
//! meshes under `models/`), so `zerobp estimate --scene <dir>` runs on it.
//! Each cycle's folder also holds what the BOP files cannot carry exactly:
//!
//! | file | what |
//! |---|---|
//! | `cycle.json` | seq, part, model (name, source sha256), flange pose, `base_from_camera`, the bin prior, every tunable, the grasp settings, stage times, the result sent (written last: a folder without it is incomplete and removed at startup) |
//! | `depth.f32` | the depth the pipeline saw, metres, little-endian f32, row-major (the PNG is rounded to 0.1 mm) |
//! | `recall.bin` | what the cycle reused of the one before (postcard), when it did |
//! | `overlay.png` | the poses and the pick drawn on the depth |
//!
//! Records are written by a thread of their own after the reply is on its
//! way; when it falls behind, a cycle is left out (and said so), never the
//! reply delayed.

use std::collections::{BTreeMap, BTreeSet};
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::sync::mpsc::{Receiver, SyncSender, TrySendError};

use anyhow::{Context, Result};
use serde::{Deserialize, Serialize};
use zerobp_bop::dataset::{CameraParams, FrameData, ModelInfo, SceneWriter, TestTarget};
use zerobp_cad::store::ModelStore;
use zerobp_core::frame::bin::{BinBox, BinPrior};
use zerobp_core::frame::depth::DepthFrame;
use zerobp_core::geometry::camera::Intrinsics;
use zerobp_core::geometry::transform::Rigid3;
use zerobp_pipeline::{PickSettings, PickablePart, PipelineParams, Recall};
use zerobp_protocol::PoseMm;

use crate::serve::cycle::{Outcome, Reply};

/// Split of the ring's BOP layout.
pub const SPLIT: &str = "test";
/// `cycle.json`'s layout version.
pub const FORMAT: u32 = 1;
/// Depth PNG units, mm (BOP's `depth_scale`).
const PNG_DEPTH_SCALE: f64 = 0.1;

/// Where and how much (`[output] blackbox_*`).
#[derive(Debug, Clone)]
pub struct BlackBoxConfig {
    pub dir: PathBuf,
    /// Cycles kept (the oldest go first).
    pub max_cycles: usize,
    /// Bytes kept, all cycles together.
    pub max_bytes: u64,
}

/// The result a cycle sent, as recorded.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RecordedOutcome {
    /// "OK", "NoPick(NoGrasp)", … as in the log.
    pub status: String,
    /// 0 OK, 100 + reason, 200 + fault (docs/protocol.md).
    pub code: u16,
    pub grasp: Option<PoseMm>,
    pub score: f32,
    pub candidates: u16,
    pub text: String,
}

impl RecordedOutcome {
    pub fn of(o: &Outcome) -> Self {
        let Reply { status, grasp, score, candidates, text } = o.clone().reply();
        Self { status: status.to_string(), code: status.code(), grasp, score, candidates, text }
    }
}

/// `cycle.json`: everything a replay needs besides the depth and the model.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct CycleRecord {
    pub format: u32,
    pub producer: String,
    /// The ring's number of this cycle (its BOP scene id).
    pub cycle: u32,
    /// Wall clock at the end of the cycle, ms since the Unix epoch.
    pub unix_ms: u64,
    pub seq: u32,
    pub part_id: u16,
    pub model: String,
    /// The model's CAD source as installed (sha256), to tell a replay on a
    /// changed model.
    pub model_source_sha256: String,
    pub backend: String,
    /// The boundary network's ONNX sha256 when the cycle ran the learned
    /// segmenter (absent: geometric, or a recording made before it).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub boundary_sha256: Option<String>,
    pub capture: String,
    pub flange: Option<PoseMm>,
    pub base_from_camera: Rigid3,
    pub prior: BinPrior,
    pub intrinsics: Intrinsics,
    pub params: PipelineParams,
    pub pick: PickSettings,
    pub gripper: String,
    /// Whether `recall.bin` holds what the cycle reused.
    pub recall: bool,
    /// (stage, ms since capture).
    pub stages_ms: Vec<(String, u64)>,
    pub vision_ms: u64,
    pub outcome: RecordedOutcome,
}

/// One cycle to record (the worker's copy of what the cycle used).
#[derive(Debug)]
pub struct Record {
    pub meta: CycleRecord,
    pub depth: DepthFrame,
    pub recall: Option<Recall>,
    /// For the overlay and the ring's model.
    pub part: Arc<PickablePart>,
    pub poses: Vec<(Rigid3, f64)>,
    pub picked: Option<usize>,
    pub roi: Option<Vec<bool>>,
    /// The bin the cycle used (for the BOP camera pose and `scene_bin.json`).
    pub bin: Option<BinBox>,
}

/// The ring's writer: records are queued to its thread.
#[derive(Debug)]
pub struct BlackBox {
    tx: SyncSender<Record>,
    next: u32,
}

impl BlackBox {
    /// Opens (or creates) the ring at `cfg.dir`: incomplete cycles of an
    /// earlier run (no `cycle.json`) are removed, numbering goes on after
    /// the highest kept, and the writer thread starts.
    pub fn open(cfg: BlackBoxConfig, store: ModelStore) -> Result<Self> {
        let split = cfg.dir.join(SPLIT);
        std::fs::create_dir_all(&split)
            .with_context(|| format!("cannot create the black box {} (output.blackbox_dir)", split.display()))?;
        let mut ring = Ring { cfg, sizes: BTreeMap::new(), parts: BTreeMap::new(), models: BTreeMap::new(), store };
        for (id, dir) in ring.scenes()? {
            if dir.join("cycle.json").is_file() {
                ring.sizes.insert(id, dir_bytes(&dir));
                if let Ok(r) = read_record(&dir) {
                    ring.parts.insert(id, r.part_id);
                }
            } else {
                tracing::warn!(dir = %dir.display(), "black box: removing an incomplete cycle of an earlier run");
                let _ = std::fs::remove_dir_all(&dir);
            }
        }
        let next = ring.sizes.keys().next_back().map_or(1, |id| id + 1);
        let (tx, rx) = std::sync::mpsc::sync_channel(2);
        std::thread::Builder::new()
            .name("zerobp-blackbox".into())
            .spawn(move || ring.run(rx))
            .context("cannot start the black box thread")?;
        Ok(Self { tx, next })
    }

    /// The number the next recorded cycle gets.
    pub fn next_cycle(&self) -> u32 {
        self.next
    }

    /// Queues `r` (numbered [`BlackBox::next_cycle`]); a full queue drops it
    /// with a warning.
    pub fn record(&mut self, mut r: Record) {
        r.meta.cycle = self.next;
        let seq = r.meta.seq;
        match self.tx.try_send(r) {
            Ok(()) => self.next += 1,
            Err(TrySendError::Full(_)) => {
                tracing::warn!(seq, "black box: still writing the cycles before; this cycle is not recorded")
            }
            Err(TrySendError::Disconnected(_)) => tracing::warn!(seq, "black box: the writer stopped (see above)"),
        }
    }
}

struct Ring {
    cfg: BlackBoxConfig,
    /// Kept cycles and their bytes.
    sizes: BTreeMap<u32, u64>,
    /// Kept cycles' part ids (for the target list).
    parts: BTreeMap<u32, u16>,
    /// Part ids whose model this run wrote.
    models: BTreeMap<u16, RingModel>,
    store: ModelStore,
}

struct RingModel {
    name: String,
    sha: String,
    mesh: zerobp_core::geometry::mesh::TriMesh,
    info: ModelInfo,
}

impl Ring {
    fn scenes(&self) -> Result<Vec<(u32, PathBuf)>> {
        let split = self.cfg.dir.join(SPLIT);
        let mut out = Vec::new();
        for e in std::fs::read_dir(&split).with_context(|| format!("cannot read {}", split.display()))? {
            let e = e?;
            if let Some(id) = e.file_name().to_str().and_then(|n| n.parse::<u32>().ok())
                && e.path().is_dir()
            {
                out.push((id, e.path()));
            }
        }
        out.sort();
        Ok(out)
    }

    fn run(mut self, rx: Receiver<Record>) {
        while let Ok(r) = rx.recv() {
            let (cycle, seq) = (r.meta.cycle, r.meta.seq);
            match self.write(r) {
                Ok(bytes) => {
                    self.sizes.insert(cycle, bytes);
                    self.prune();
                    if let Err(e) = self.write_targets() {
                        tracing::warn!("black box: {e:#}");
                    }
                }
                Err(e) => tracing::warn!(seq, cycle, "black box: cycle not recorded: {e:#}"),
            }
        }
    }

    /// Writes one cycle; its bytes on disk.
    fn write(&mut self, mut r: Record) -> Result<u64> {
        let id = r.meta.cycle;
        let root = self.cfg.dir.clone();
        let sha = self.model_of(r.meta.part_id, &r.meta.model)?;
        r.meta.model_source_sha256 = sha;
        let df = &r.depth;
        let k = df.intrinsics;
        let depth: Vec<u16> = df
            .depth_m()
            .iter()
            .map(|&d| (d as f64 * 1000.0 / PNG_DEPTH_SCALE).round().clamp(0.0, u16::MAX as f64) as u16)
            .collect();
        let (cam_r, cam_t) = match &r.bin {
            Some(b) => {
                let (rot, t) = zerobp_core::geometry::transform::to_bop(&b.camera_from_bin);
                (Some(rot), Some(t))
            }
            None => (None, None),
        };
        let mut scene = SceneWriter::replace(&root, SPLIT, id)?;
        scene.write_frame(&FrameData {
            im_id: 0,
            width: k.width,
            height: k.height,
            depth,
            gray: None,
            camera: CameraParams {
                cam_k: [k.fx, 0.0, k.cx, 0.0, k.fy, k.cy, 0.0, 0.0, 1.0],
                depth_scale: PNG_DEPTH_SCALE,
                cam_r_w2c: cam_r,
                cam_t_w2c: cam_t,
            },
            gt: Vec::new(),
            gt_info: Vec::new(),
            masks_visib: Vec::new(),
        })?;
        let dir = scene.scene_dir().to_path_buf();
        scene.finish()?;
        if let Some(b) = &r.bin {
            let bin = zerobp_bop::frames::SceneBin {
                inner_mm: b.inner_m.map(|v| v * 1000.0),
                wall_mm: 0.0,
                floor_mm: 0.0,
                frame: zerobp_bop::frames::SCENE_BIN_FRAME.into(),
            };
            zerobp_bop::frames::write_scene_bin(&dir.join("scene_bin.json"), &bin)?;
        }
        let raw: Vec<u8> = df.depth_m().iter().flat_map(|d| d.to_le_bytes()).collect();
        write(&dir.join("depth.f32"), &raw)?;
        if let Some(recall) = &r.recall {
            write(&dir.join("recall.bin"), &postcard::to_stdvec(recall).context("encoding recall.bin")?)?;
        }
        let drawn: Vec<(&zerobp_pipeline::PartModel, Rigid3, f64)> =
            r.poses.iter().map(|(p, s)| (&r.part.part, *p, *s)).collect();
        let img = crate::overlay::overlay(df, &drawn, r.picked, r.roi.as_deref());
        img.save(dir.join("overlay.png")).map_err(|e| anyhow::anyhow!("overlay.png: {e}"))?;
        // Last: the record makes the folder complete.
        let json = serde_json::to_vec_pretty(&r.meta).context("encoding cycle.json")?;
        write(&dir.join("cycle.json"), &json)?;
        self.parts.insert(id, r.meta.part_id);
        Ok(dir_bytes(&dir))
    }

    /// Writes the part's mesh into the ring (once per run and part); its
    /// source sha256.
    fn model_of(&mut self, part_id: u16, name: &str) -> Result<String> {
        if let Some(m) = self.models.get(&part_id)
            && m.name == name
        {
            return Ok(m.sha.clone());
        }
        let prepared = self.store.load(name, None).with_context(|| format!("model '{name}'"))?;
        let body = &prepared.model.body;
        let mesh = body.mesh().with_context(|| format!("mesh of model '{name}'"))?;
        let sha = prepared.model.header.source_sha256.clone();
        let info = ModelInfo::from_prepared(body);
        self.models.insert(part_id, RingModel { name: name.to_string(), sha: sha.clone(), mesh, info });
        // Every part of this run, so models_info.json lists them all.
        let all: Vec<(u32, &zerobp_core::geometry::mesh::TriMesh, ModelInfo)> =
            self.models.iter().map(|(id, m)| (u32::from(*id), &m.mesh, m.info.clone())).collect();
        zerobp_bop::dataset::write_models(&self.cfg.dir, &all)?;
        Ok(sha)
    }

    /// Drops the oldest cycles beyond the count or the size cap (the newest
    /// is always kept).
    fn prune(&mut self) {
        while self.sizes.len() > 1
            && (self.sizes.len() > self.cfg.max_cycles || self.sizes.values().sum::<u64>() > self.cfg.max_bytes)
        {
            let Some((&oldest, _)) = self.sizes.iter().next() else { break };
            let dir = zerobp_bop::dataset::scene_dir(&self.cfg.dir, SPLIT, oldest);
            if let Err(e) = std::fs::remove_dir_all(&dir) {
                tracing::warn!(dir = %dir.display(), "black box: cannot remove the oldest cycle: {e}");
                break;
            }
            self.sizes.remove(&oldest);
            self.parts.remove(&oldest);
        }
    }

    /// `test_targets_bop19.json`: each kept cycle's part (for `estimate`).
    fn write_targets(&self) -> Result<()> {
        let with_model: BTreeSet<u16> = self.models.keys().copied().collect();
        let targets: Vec<TestTarget> = self
            .parts
            .iter()
            .filter(|(_, p)| with_model.contains(p))
            .map(|(&scene_id, &p)| TestTarget { scene_id, im_id: 0, obj_id: u32::from(p), inst_count: Some(1) })
            .collect();
        if targets.is_empty() {
            return Ok(());
        }
        write(&self.cfg.dir.join("test_targets_bop19.json"), &serde_json::to_vec(&targets)?)
    }
}

fn write(path: &Path, bytes: &[u8]) -> Result<()> {
    zerobp_cad::store::write_atomic(path, bytes).with_context(|| format!("cannot write {}", path.display()))
}

fn dir_bytes(dir: &Path) -> u64 {
    walk(dir).iter().filter_map(|p| std::fs::metadata(p).ok()).map(|m| m.len()).sum()
}

fn walk(dir: &Path) -> Vec<PathBuf> {
    let mut out = Vec::new();
    if let Ok(entries) = std::fs::read_dir(dir) {
        for e in entries.flatten() {
            let p = e.path();
            if p.is_dir() { out.extend(walk(&p)) } else { out.push(p) }
        }
    }
    out
}

/// Reads a recorded cycle's `cycle.json`.
pub fn read_record(dir: &Path) -> Result<CycleRecord> {
    let path = dir.join("cycle.json");
    let text = std::fs::read(&path).with_context(|| {
        format!("{} is not a recorded cycle (no cycle.json: incomplete, or not a cycle folder)", dir.display())
    })?;
    let r: CycleRecord = serde_json::from_slice(&text).with_context(|| format!("cannot read {}", path.display()))?;
    anyhow::ensure!(r.format == FORMAT, "{}: format {} (this zerobp reads {FORMAT})", path.display(), r.format);
    Ok(r)
}

/// The exact depth of a recorded cycle (`depth.f32`).
pub fn read_depth(dir: &Path, k: Intrinsics) -> Result<DepthFrame> {
    let path = dir.join("depth.f32");
    let raw = std::fs::read(&path).with_context(|| format!("cannot read {}", path.display()))?;
    let n = (k.width * k.height) as usize;
    anyhow::ensure!(
        raw.len() == 4 * n,
        "{}: {} bytes, a {}×{} frame needs {} (torn or truncated)",
        path.display(),
        raw.len(),
        k.width,
        k.height,
        4 * n
    );
    let d: Vec<f32> = raw.chunks_exact(4).map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]])).collect();
    DepthFrame::try_new(k, d).with_context(|| format!("{}", path.display()))
}

/// What a recorded cycle reused (`recall.bin`), if it reused anything.
pub fn read_recall(dir: &Path, record: &CycleRecord) -> Result<Option<Recall>> {
    if !record.recall {
        return Ok(None);
    }
    let path = dir.join("recall.bin");
    let bytes = std::fs::read(&path).with_context(|| format!("cannot read {}", path.display()))?;
    // A recording of a build before the missed-pick memory has no list of
    // missed picks; it reads as one that missed none.
    let recall = postcard::from_bytes::<Recall>(&bytes).or_else(|e| {
        postcard::from_bytes::<zerobp_pipeline::recall::RecallBeforeMisses>(&bytes).map(Recall::from).map_err(|_| e)
    });
    Ok(Some(recall.with_context(|| {
        format!(
            "cannot decode {} (torn, or written by another zerobp version: replay it with that build)",
            path.display()
        )
    })?))
}
