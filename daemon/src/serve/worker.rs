//! The pipeline worker: one OS thread that owns the camera and the
//! estimator and runs one cycle at a time, reporting each stage to the
//! controller. Cancellation is cooperative: a cycle the controller has
//! given up on is stopped between stages and between instances, and its
//! report is discarded by the controller anyway.

use std::collections::{BTreeMap, BTreeSet, HashMap};
use std::path::PathBuf;
use std::sync::Arc;
use std::sync::atomic::{AtomicU64, Ordering};

use anyhow::{Context, Result};
use tokio::sync::mpsc::UnboundedSender;
use zerobp_cad::grasps::grasp_file_path;
use zerobp_cad::store::ModelStore;
use zerobp_core::frame::bin::BinPrior;
use zerobp_core::geometry::transform::Rigid3;
use zerobp_core::grasp::{ApproachLimits, PickModel};
use zerobp_pipeline::{CycleFrame, PickSettings, PickablePart, PipelineParams, Recall, Stage, pick_in_frame};
use zerobp_protocol::{FaultCode, NoPickReason, PoseMm};

use crate::parts::{OwnCup, find_grasp_file, part_from_body, resolve_grasps};
use crate::serve::camera::{Camera, Capture};
use crate::serve::cycle::{Outcome, ReloadReport, WorkerReport};

/// Estimates the pick for one captured frame.
pub trait Estimator: Send {
    /// Loads what `part_id` needs ahead of the first trigger; an error is
    /// reported at startup and again as `Fault(Model)` on each trigger.
    fn preload(&mut self, part_id: u16) -> Result<()>;
    /// The pick for `request` in `capture`.
    fn estimate(&mut self, capture: &Capture, request: &Request, should_stop: &(dyn Fn() -> bool + Sync)) -> Outcome;
    /// The slow half of a reload — re-reading the installed parts and
    /// loading new models — as a job for another thread, so cycles go on
    /// meanwhile.
    fn begin_reload(&self) -> Box<dyn FnOnce() -> PreparedReload + Send>;
    /// The quick half, between cycles (no cycle sees half a change): switch
    /// to what was loaded; a part whose new model failed keeps its old one.
    fn finish_reload(&mut self, prepared: PreparedReload) -> ReloadReport;
    /// Both halves at once (at startup).
    fn reload(&mut self) -> ReloadReport {
        let job = self.begin_reload();
        self.finish_reload(job())
    }
    /// The part ids currently served.
    fn part_ids(&self) -> BTreeSet<u16>;
}

/// What a trigger asks of a cycle.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Request {
    pub seq: u32,
    pub part_id: u16,
    /// `base_from_flange` at capture, when the trigger carried it
    /// (eye-in-hand, `TriggerAt`).
    pub flange: Option<PoseMm>,
}

/// Models loaded off the pipeline thread for a reload.
pub struct PreparedReload {
    /// The new part table (or why it could not be read), and installed
    /// parts that failed verification.
    table: Result<zerobp_cad::install::PartTable, String>,
    /// Newly loaded models by name (or why each failed).
    loaded: HashMap<String, Result<Arc<PickablePart>, String>>,
}

impl std::fmt::Debug for PreparedReload {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("PreparedReload").field("loaded", &self.loaded.keys().collect::<Vec<_>>()).finish()
    }
}

/// Where the poses sent go: the robot's base frame, or the bin's.
#[derive(Debug, Clone, Copy)]
pub enum BaseFrame {
    /// From hand-eye calibration.
    Calibrated(Rigid3),
    /// The bin frame of sources that know it (sim, synthetic replay), said
    /// so explicitly (`robot.frame = "bin"`, the demo).
    Bin,
    /// A camera on the flange (eye-in-hand): `base_from_camera =
    /// base_from_flange · flange_from_camera`, the flange pose from the
    /// trigger or else the configured capture pose.
    EyeInHand { flange_from_camera: Rigid3, capture_flange: Option<Rigid3> },
    /// Neither: every cycle is a `Fault(Config)`.
    Missing,
}

/// `base_from_flange` from the wire's pose: millimetres and a quaternion
/// that must be unit to 1e-3 (a PLC's REAL arithmetic keeps 1e-6), or the
/// `Fault(Config)` text saying what is wrong with it.
pub fn flange_pose(p: &PoseMm) -> Result<Rigid3, String> {
    let v = [p.x_mm, p.y_mm, p.z_mm, p.qw, p.qx, p.qy, p.qz];
    if !v.iter().all(|x| x.is_finite()) {
        return Err("TriggerAt flange pose is not finite (NaN or infinity)".into());
    }
    let q = nalgebra::Quaternion::new(p.qw as f64, p.qx as f64, p.qy as f64, p.qz as f64);
    let n = q.norm();
    if (n - 1.0).abs() > 1e-3 {
        return Err(format!("TriggerAt flange quaternion has norm {n:.4}: send a unit quaternion (w, x, y, z)"));
    }
    if v[..3].iter().any(|x| x.abs() > 1e5) {
        return Err(format!(
            "TriggerAt flange at ({:.0}, {:.0}, {:.0}) mm: more than 100 m out",
            p.x_mm, p.y_mm, p.z_mm
        ));
    }
    let mm = zerobp_core::geometry::transform::MM_PER_M;
    let t = nalgebra::Translation3::new(p.x_mm as f64 / mm, p.y_mm as f64 / mm, p.z_mm as f64 / mm);
    Ok(Rigid3::from_parts(t, nalgebra::UnitQuaternion::from_quaternion(q)))
}

impl BaseFrame {
    /// `base_from_camera` for a frame whose bin the camera knows (or not),
    /// captured with the flange where the trigger says (`flange`, used
    /// only eye-in-hand), or the `Fault(Config)` text saying what to
    /// configure or send.
    pub fn base_from_camera(
        &self,
        bin: Option<&zerobp_core::frame::bin::BinBox>,
        frame: &str,
        flange: Option<&PoseMm>,
    ) -> Result<Rigid3, String> {
        // The texts go on the wire too (at most 100 bytes there).
        match (self, bin) {
            (BaseFrame::Calibrated(t), _) => Ok(*t),
            (BaseFrame::EyeInHand { flange_from_camera, capture_flange }, _) => {
                let base_from_flange = match (flange, capture_flange) {
                    (Some(p), _) => flange_pose(p)?,
                    (None, Some(fixed)) => *fixed,
                    (None, None) => {
                        return Err(
                            "eye-in-hand: send TriggerAt with the flange pose, or set robot.capture_flange".into()
                        );
                    }
                };
                Ok(zerobp_calibration::handeye::HandEyeMode::EyeInHand
                    .base_from_camera(flange_from_camera, &base_from_flange))
            }
            (BaseFrame::Bin, Some(b)) => Ok(b.camera_from_bin.inverse()),
            (BaseFrame::Bin, None) => {
                Err(format!("robot.frame = \"bin\" but {frame} has no known bin: set robot.base_from_camera"))
            }
            (BaseFrame::Missing, _) => {
                Err("no hand-eye calibration: set robot.base_from_camera, or robot.frame = \"bin\" (sim cell)".into())
            }
        }
    }

    /// For the startup log and STATUS: where the poses go.
    pub fn describe(&self) -> &'static str {
        match self {
            BaseFrame::Calibrated(_) => "poses in the robot base frame",
            BaseFrame::EyeInHand { capture_flange: None, .. } => {
                "poses in the robot base frame; camera on the flange: each trigger must carry the flange pose \
                 (TriggerAt)"
            }
            BaseFrame::EyeInHand { capture_flange: Some(_), .. } => {
                "poses in the robot base frame; camera on the flange: the flange pose of TriggerAt, else \
                 robot.capture_flange"
            }
            BaseFrame::Bin => "poses in the bin frame (robot.frame = \"bin\", a sim cell)",
            BaseFrame::Missing => {
                "no hand-eye calibration: every trigger answers Fault(Config) (set robot.base_from_camera from \
                 zerobp calibrate hand-eye --out FILE, or robot.frame = \"bin\" for a sim cell)"
            }
        }
    }
}

/// The bin box of the config (`[bin.box]`).
#[derive(Debug, Clone, Copy)]
pub struct ConfiguredBin {
    /// `base_from_bin` (`in_base`) or `camera_from_bin`.
    pub pose: Rigid3,
    pub in_base: bool,
    pub inner_m: [f64; 3],
    pub tolerance_m: f64,
}

impl ConfiguredBin {
    /// The prior for a frame taken with `base_from_camera`.
    pub fn prior(&self, base_from_camera: &Rigid3) -> BinPrior {
        let camera_from_bin = if self.in_base { base_from_camera.inverse() * self.pose } else { self.pose };
        BinPrior::Configured {
            bin: zerobp_core::frame::bin::BinBox { camera_from_bin, inner_m: self.inner_m },
            tolerance_m: self.tolerance_m,
        }
    }
}

/// How grasps are chosen (from `[pick]`): the gripper, and the pipeline's
/// grasp settings.
#[derive(Debug, Clone)]
pub struct PickConfig {
    pub gripper: String,
    pub settings: PickSettings,
}

impl Default for PickConfig {
    fn default() -> Self {
        Self { gripper: "suction".into(), settings: PickSettings::default() }
    }
}

/// The zero-shot pipeline behind [`Estimator`]: the part's model from the
/// store (kept in memory), bin, segmentation, PAC, verification, grasp.
#[derive(Debug)]
pub struct PacEstimator {
    pub store: ModelStore,
    /// The config's `[parts]`; installed parts overlay it.
    pub configured: BTreeMap<u16, String>,
    /// The table in use.
    pub parts: BTreeMap<u16, String>,
    /// The method's tunables (budgets and threads included).
    pub params: PipelineParams,
    pub base: BaseFrame,
    pub calibrated_bin: bool,
    /// A fixed cell's configured bin (`[bin.box]`), checked every frame.
    pub configured_bin: Option<ConfiguredBin>,
    /// The last cycles on disk (`[output] blackbox_*`).
    pub blackbox: Option<crate::serve::blackbox::BlackBox>,
    pub overlay_dir: Option<PathBuf>,
    pub pick: PickConfig,
    /// The learned network, when configured and loadable (else FPFH).
    pub graphs: Option<Arc<zerobp_learned::PacGraphs>>,
    /// The learned boundary network, when configured and loadable (else
    /// the geometric segmentation alone).
    pub boundaries: Option<Arc<zerobp_learned::BoundaryNet>>,
    models: HashMap<String, Arc<PickablePart>>,
    cycles: u64,
    /// What the last cycle left for reuse ([`zerobp_pipeline::recall`]),
    /// with the loaded model it was made with: re-verified on the next
    /// capture with that very model (a reload makes a new one), never sent
    /// as it is.
    recall: Option<(std::sync::Weak<PickablePart>, Recall)>,
}

impl PacEstimator {
    pub fn new(store: ModelStore, parts: BTreeMap<u16, String>, base: BaseFrame) -> Self {
        Self {
            store,
            configured: parts.clone(),
            parts,
            // The daemon's default budget (cycle.max_instances = 8), one
            // registration thread per core.
            params: PipelineParams {
                budget: serving_budget(crate::serve::config::CycleConfig::default().max_instances),
                ..PipelineParams::default()
            },
            base,
            calibrated_bin: false,
            configured_bin: None,
            blackbox: None,
            overlay_dir: None,
            pick: PickConfig::default(),
            graphs: None,
            boundaries: None,
            models: HashMap::new(),
            cycles: 0,
            recall: None,
        }
    }

    fn model(&mut self, part_id: u16) -> Result<Arc<PickablePart>> {
        let name = self
            .parts
            .get(&part_id)
            .with_context(|| format!("part {part_id} is not configured ([parts] in the config)"))?
            .clone();
        self.load_named(&name, part_id)
    }

    /// Applies the installed parts on top of the config's table (at start).
    pub fn apply_installed(&mut self) -> ReloadReport {
        self.reload()
    }

    fn load_named(&mut self, name: &str, part_id: u16) -> Result<Arc<PickablePart>> {
        if let Some(m) = self.models.get(name) {
            return Ok(m.clone());
        }
        let m = Arc::new(self.loader().load(name, part_id)?);
        self.models.insert(name.to_string(), m.clone());
        Ok(m)
    }

    fn loader(&self) -> Loader {
        Loader {
            store: self.store.clone(),
            params: self.params.clone(),
            gripper: self.pick.gripper.clone(),
            graphs: self.graphs.clone(),
        }
    }
}

/// Loads parts: what a reload thread needs of the estimator.
#[derive(Debug, Clone)]
struct Loader {
    store: ModelStore,
    params: PipelineParams,
    gripper: String,
    graphs: Option<Arc<zerobp_learned::PacGraphs>>,
}

/// The registration budget of a serving cycle: `max_instances` first-pass
/// segments (`cycle.max_instances`), half as many second-pass
/// registrations, one thread per core.
pub fn serving_budget(max_instances: usize) -> zerobp_pipeline::params::Budget {
    zerobp_pipeline::params::Budget {
        threads: crate::paths::default_threads(),
        ..zerobp_pipeline::params::Budget::for_instances(max_instances)
    }
}

/// Loads model `name` of `store` as the daemon serves it: its grasps for
/// `gripper`, the registration backend (learned when `graphs` is given and
/// the part fits), every tunable from `params`.
pub fn load_part(
    store: &ModelStore,
    name: &str,
    gripper: &str,
    params: &PipelineParams,
    graphs: Option<&Arc<zerobp_learned::PacGraphs>>,
) -> Result<PickablePart> {
    let loader =
        Loader { store: store.clone(), params: params.clone(), gripper: gripper.to_string(), graphs: graphs.cloned() };
    loader.load(name, 0)
}

impl Loader {
    fn load(&self, name: &str, part_id: u16) -> Result<PickablePart> {
        let prepared = self.store.load(name, None).with_context(|| format!("model '{name}' of part {part_id}"))?;
        let source = prepared.model.header.source_path.clone();
        let body = prepared.model.body;
        // Installed into the store beside its artifact, else beside the CAD
        // file it was prepared from.
        let file = find_grasp_file(&[grasp_file_path(&self.store.path_of(name)), grasp_file_path(&source)])?;
        let g = resolve_grasps(
            file.as_ref(),
            &self.gripper,
            &body.samples.points,
            &body.samples.normals,
            &body.symmetries,
            &OwnCup::default(),
            ApproachLimits::default(),
        )
        .with_context(|| format!("grasps of '{name}' (pick.gripper = \"{}\")", self.gripper))?;
        if g.grasps.is_empty() {
            // Still served: poses are estimated, cycles answer NoPick(NoGrasp).
            tracing::warn!(
                model = %name,
                "no flat patch for a suction cup: cycles will answer NoPick(NoGrasp) until the part has a \
                 grasp file (zerobp cad install --grasps FILE, or {})",
                grasp_file_path(&source).display()
            );
        }
        let mut pick =
            PickModel::new(&g.grasps, &body.symmetries, g.continuous_steps, g.approach, body.samples.points.clone())
                .with_context(|| format!("grasps of '{name}'"))?;
        crate::parts::drop_unsupported_cups(&mut pick, &g.gripper, name);
        if !zerobp_cad::store::has_twin_block(&body) {
            tracing::warn!(
                model = %name,
                "the near-symmetric twins are not cached in this model's artifact (an older zerobp prepared it): \
                 they are searched at every load; install the part again (zerobp cad install) to cache them"
            );
        }
        let part = part_from_body(&body, &self.params, self.graphs.as_ref(), name)?;
        tracing::info!(part_id, model = %name, backend = part.backend_name(), grasps = pick.grasps().len(), "loaded ({})", g.from);
        Ok(PickablePart { part, pick: BTreeMap::from([(0, pick)]), gripper: g.gripper })
    }
}

/// A pose as the PLC gets it: millimetres and a unit quaternion (w, x, y, z).
pub fn pose_mm(base_from_x: &Rigid3) -> PoseMm {
    let t = base_from_x.translation.vector;
    let q = base_from_x.rotation;
    PoseMm::from_metres([t.x, t.y, t.z], [q.w, q.i, q.j, q.k])
}

impl Estimator for PacEstimator {
    fn preload(&mut self, part_id: u16) -> Result<()> {
        self.model(part_id).map(|_| ())
    }

    fn part_ids(&self) -> BTreeSet<u16> {
        self.parts.keys().copied().collect()
    }

    fn begin_reload(&self) -> Box<dyn FnOnce() -> PreparedReload + Send> {
        let loader = self.loader();
        let configured = self.configured.clone();
        let current = self.parts.clone();
        let cached: BTreeSet<String> = self.models.keys().cloned().collect();
        Box::new(move || {
            let table = zerobp_cad::install::part_table(&loader.store, &configured).map_err(|e| e.to_string());
            let mut loaded = HashMap::new();
            if let Ok((t, _)) = &table {
                for (id, name) in t {
                    if current.get(id) != Some(name) && !cached.contains(name) && !loaded.contains_key(name) {
                        let r = loader.load(name, *id).map(Arc::new).map_err(|e| format!("{e:#}"));
                        loaded.insert(name.clone(), r);
                    }
                }
            }
            PreparedReload { table, loaded }
        })
    }

    fn finish_reload(&mut self, prepared: PreparedReload) -> ReloadReport {
        let mut report = ReloadReport::default();
        let (table, bad) = match prepared.table {
            Ok(t) => t,
            Err(e) => {
                report.errors.push(format!("{e}; keeping every part as it was"));
                report.known = self.part_ids();
                return report;
            }
        };
        let mut loaded = prepared.loaded;
        let mut next = BTreeMap::new();
        for (id, e) in bad {
            report.errors.push(format!("part {id}: {e}; keeping the previous model"));
            if let Some(old) = self.parts.get(&id) {
                next.insert(id, old.clone());
            }
        }
        for (id, name) in table {
            if next.contains_key(&id) {
                continue;
            }
            if self.parts.get(&id) == Some(&name) {
                next.insert(id, name);
                continue;
            }
            let result = match loaded.remove(&name) {
                Some(r) => r,
                None => self.load_named(&name, id).map_err(|e| format!("{e:#}")),
            };
            match result {
                Ok(m) => {
                    self.models.insert(name.clone(), m);
                    report.changed.push((id, name.clone()));
                    next.insert(id, name);
                }
                Err(e) => {
                    report
                        .errors
                        .push(format!("part {id}: new model '{name}' cannot be used ({e}); keeping the previous one"));
                    if let Some(old) = self.parts.get(&id) {
                        next.insert(id, old.clone());
                    }
                }
            }
        }
        report.removed = self.parts.keys().filter(|id| !next.contains_key(id)).copied().collect();
        self.parts = next;
        let live: BTreeSet<&String> = self.parts.values().collect();
        self.models.retain(|n, _| live.contains(n));
        report.known = self.part_ids();
        report
    }

    fn estimate(&mut self, capture: &Capture, request: &Request, should_stop: &(dyn Fn() -> bool + Sync)) -> Outcome {
        self.cycles += 1;
        let loaded = match self.model(request.part_id) {
            Ok(m) => m,
            Err(e) => return Outcome::Fault { code: FaultCode::Model, text: format!("{e:#}") },
        };
        let base_from_camera =
            match self.base.base_from_camera(capture.bin.as_ref(), &capture.name, request.flange.as_ref()) {
                Ok(t) => t,
                Err(text) => return Outcome::Fault { code: FaultCode::Config, text },
            };
        let prior = match (&self.configured_bin, &capture.bin, self.calibrated_bin) {
            (Some(c), _, _) => c.prior(&base_from_camera),
            (None, Some(b), true) => BinPrior::Calibrated(*b),
            _ => BinPrior::Detect,
        };
        let df = &capture.depth;
        let t0 = std::time::Instant::now();
        let mut stages: Vec<(Stage, u64)> = Vec::with_capacity(3);
        let mut on_stage = |s: Stage| stages.push((s, t0.elapsed().as_millis() as u64));
        // The last cycle's poses, when it was of this same loaded model.
        let last =
            self.recall.take().filter(|(m, _)| std::sync::Weak::ptr_eq(m, &Arc::downgrade(&loaded))).map(|r| r.1);
        let cycle_frame = CycleFrame {
            depth: df,
            prior: &prior,
            base_from_camera: &base_from_camera,
            last: last.as_ref(),
            boundaries: crate::cli::backend::as_source(&self.boundaries),
        };
        let mut frame =
            pick_in_frame(&cycle_frame, &loaded, &self.params, &self.pick.settings, should_stop, &mut on_stage);
        // A cancelled cycle's poses are incomplete: the next one starts afresh.
        if !should_stop() {
            self.recall = frame.recall.take().map(|r| (Arc::downgrade(&loaded), r));
        }
        tracing::debug!(
            segments = frame.segments,
            candidates = frame.candidates.len(),
            registrations = frame.registrations,
            reused = frame.reused,
            stages = ?stages,
            "stages (ms since capture)"
        );
        if let (Some(dir), Some(det)) = (&self.overlay_dir, &frame.detection) {
            let model = &loaded.part;
            let drawn: Vec<(&zerobp_pipeline::PartModel, Rigid3, f64)> =
                frame.candidates.iter().map(|c| (model, c.camera_from_model, c.score)).collect();
            let picked = frame.outcome.as_ref().ok().map(|c| c.candidate);
            let img = crate::overlay::overlay(df, &drawn, picked, Some(&det.roi));
            let path = dir.join(format!("cycle{:06}_{}.png", self.cycles, capture.name));
            if let Err(e) = std::fs::create_dir_all(dir).and_then(|_| img.save(&path).map_err(std::io::Error::other)) {
                tracing::warn!(path = %path.display(), "cannot write overlay: {e}");
            }
        }
        let outcome = outcome_of(&frame.outcome, frame.found, &capture.name);
        if let (Outcome::NoPick { reason: NoPickReason::BinNotFound, text, .. }, Some(_)) =
            (&outcome, &self.configured_bin)
        {
            tracing::warn!("{text}");
        }
        if let Some(bb) = self.blackbox.as_mut() {
            let meta = crate::serve::blackbox::CycleRecord {
                format: crate::serve::blackbox::FORMAT,
                producer: format!("zerobp {}", env!("CARGO_PKG_VERSION")),
                cycle: 0,
                unix_ms: std::time::SystemTime::now()
                    .duration_since(std::time::UNIX_EPOCH)
                    .map_or(0, |d| d.as_millis() as u64),
                seq: request.seq,
                part_id: request.part_id,
                model: self.parts.get(&request.part_id).cloned().unwrap_or_default(),
                model_source_sha256: String::new(),
                backend: loaded.part.backend_name().to_string(),
                boundary_sha256: self.boundaries.as_ref().map(|n| n.sha256.clone()),
                capture: capture.name.clone(),
                flange: request.flange,
                base_from_camera,
                prior,
                intrinsics: df.intrinsics,
                params: self.params.clone(),
                pick: self.pick.settings,
                gripper: self.pick.gripper.clone(),
                recall: last.is_some(),
                stages_ms: stages.iter().map(|(s, ms)| (format!("{s:?}"), *ms)).collect(),
                vision_ms: t0.elapsed().as_millis() as u64,
                outcome: crate::serve::blackbox::RecordedOutcome::of(&outcome),
            };
            bb.record(crate::serve::blackbox::Record {
                meta,
                depth: df.clone(),
                recall: last,
                part: loaded.clone(),
                poses: frame.candidates.iter().map(|c| (c.camera_from_model, c.score)).collect(),
                picked: frame.outcome.as_ref().ok().map(|c| c.candidate),
                roi: frame.detection.as_ref().map(|d| d.roi.clone()),
                bin: frame.detection.as_ref().map(|d| d.bin),
            });
        }
        outcome
    }
}

/// The wire's outcome of a frame's pick: the grasp in mm, or the NoPick
/// with its reason (a missing bin named by the capture's frame).
pub fn outcome_of(
    outcome: &Result<zerobp_core::grasp::PickChoice, zerobp_pipeline::NoPick>,
    found: usize,
    capture: &str,
) -> Outcome {
    let n = found.min(u16::MAX as usize) as u16;
    match outcome {
        Ok(c) => Outcome::Pick { grasp: pose_mm(&c.base_from_gripper), score: c.score as f32, candidates: n },
        Err(np) => {
            let text = match np.reason {
                NoPickReason::BinNotFound => format!("bin of {capture}: {}", np.text),
                _ => np.text.clone(),
            };
            Outcome::NoPick { reason: np.reason, candidates: n, text }
        }
    }
}

/// Work for the pipeline thread.
#[derive(Debug)]
pub enum Job {
    Cycle {
        seq: u32,
        part_id: u16,
        /// The trigger's flange pose (eye-in-hand).
        flange: Option<PoseMm>,
        /// The run loop's number of this cycle (from 1), for [`CancelFlag`].
        job: u64,
    },
    /// Re-read the installed parts: loads new models on a helper thread.
    Reload,
    /// The helper thread's result, applied between cycles.
    Apply(PreparedReload),
    /// Finish: the daemon is stopping.
    Stop,
}

/// Which cycles the controller has cancelled, by job number: the run loop
/// numbers every cycle job from 1 upwards, so the flag holds the highest
/// cancelled one (0: none). A cancel that reaches the flag before the worker
/// starts its cycle still holds when it starts, and an old cancel never
/// touches a later cycle — even one whose trigger reuses the seq.
#[derive(Debug, Clone, Default)]
pub struct CancelFlag(Arc<AtomicU64>);

impl CancelFlag {
    /// Cancels cycle job `job` (and any older one still running).
    pub fn cancel(&self, job: u64) {
        self.0.fetch_max(job, Ordering::SeqCst);
    }
    /// Cancels every cycle, running or queued (the daemon is stopping).
    pub fn cancel_all(&self) {
        self.0.store(u64::MAX, Ordering::SeqCst);
    }
    pub fn is_cancelled(&self, job: u64) -> bool {
        self.0.load(Ordering::SeqCst) >= job
    }
}

/// Runs jobs until [`Job::Stop`] (or the job channel closes).
pub fn run_worker(
    mut camera: Box<dyn Camera>,
    mut estimator: Box<dyn Estimator>,
    jobs: std::sync::mpsc::Receiver<Job>,
    requeue: std::sync::mpsc::Sender<Job>,
    reports: UnboundedSender<WorkerReport>,
    cancel: CancelFlag,
) {
    while let Ok(job) = jobs.recv() {
        let (seq, request, job) = match job {
            Job::Cycle { seq, part_id, flange, job } => (seq, Request { seq, part_id, flange }, job),
            Job::Reload => {
                let job = estimator.begin_reload();
                let back = requeue.clone();
                let spawned = std::thread::Builder::new().name("zerobp-reload".into()).spawn(move || {
                    let _ = back.send(Job::Apply(job()));
                });
                if let Err(e) = spawned {
                    tracing::error!("cannot start the reload thread: {e}");
                }
                continue;
            }
            Job::Stop => break,
            Job::Apply(prepared) => {
                let r = estimator.finish_reload(prepared);
                let _ = reports.send(WorkerReport::Reloaded(r));
                continue;
            }
        };
        let span = tracing::info_span!("cycle", seq, part_id = request.part_id);
        let _enter = span.enter();
        let capture = match camera.capture() {
            Ok(c) => c,
            Err(e) => {
                tracing::debug!("capture failed: {e:#}");
                let _ = reports.send(WorkerReport::CaptureFailed { seq, text: format!("{e:#}") });
                continue;
            }
        };
        tracing::debug!(frame = %capture.name, "captured");
        if reports.send(WorkerReport::Captured { seq }).is_err() {
            continue;
        }
        // A cycle cancelled during its capture still ends with a report: it
        // tells the controller the worker is free again (and is discarded).
        let outcome = if cancel.is_cancelled(job) {
            Outcome::Fault { code: FaultCode::Timeout, text: "cancelled before or during the capture".into() }
        } else {
            estimator.estimate(&capture, &request, &|| cancel.is_cancelled(job))
        };
        let _ = reports.send(WorkerReport::Done { seq, outcome });
        camera.prepare_next();
        crate::memory::release_free_heap();
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::{Translation3, Vector3};

    /// A camera whose capture outlasts the controller's patience: the
    /// cycle is cancelled while it captures.
    struct CancelledWhileCapturing(CancelFlag);

    impl Camera for CancelledWhileCapturing {
        fn capture(&mut self) -> Result<Capture> {
            self.0.cancel(1);
            still()
        }
        fn describe(&self) -> String {
            "cancelled while capturing".into()
        }
    }

    /// A camera that captures at once.
    struct Still;

    impl Camera for Still {
        fn capture(&mut self) -> Result<Capture> {
            still()
        }
        fn describe(&self) -> String {
            "still".into()
        }
    }

    /// A 2×2 frame at 1 m.
    fn still() -> Result<Capture> {
        let intrinsics =
            zerobp_core::geometry::camera::Intrinsics { width: 2, height: 2, fx: 100.0, fy: 100.0, cx: 1.0, cy: 1.0 };
        let depth = zerobp_core::frame::depth::DepthFrame::try_new(intrinsics, vec![1.0; 4])?;
        Ok(Capture { depth, name: "late".into(), bin: None })
    }

    /// Runs cycle jobs `(seq, job)` of part 1 (then a stop) through a
    /// worker with `camera` and [`NeverEstimates`], `before` called once
    /// they are queued; the worker's reports in order.
    fn run_jobs(
        camera: Box<dyn Camera>,
        jobs: &[(u32, u64)],
        cancel: &CancelFlag,
        before: impl FnOnce(),
    ) -> Vec<WorkerReport> {
        let (job_tx, job_rx) = std::sync::mpsc::channel();
        let (rep_tx, mut rep_rx) = tokio::sync::mpsc::unbounded_channel();
        for &(seq, job) in jobs {
            job_tx.send(Job::Cycle { seq, part_id: 1, flange: None, job }).expect("queue the job");
        }
        job_tx.send(Job::Stop).expect("queue the stop");
        before();
        run_worker(camera, Box::new(NeverEstimates), job_rx, job_tx.clone(), rep_tx, cancel.clone());
        let mut reports = Vec::new();
        while let Ok(r) = rep_rx.try_recv() {
            reports.push(r);
        }
        reports
    }

    struct NeverEstimates;

    impl Estimator for NeverEstimates {
        fn preload(&mut self, _: u16) -> Result<()> {
            Ok(())
        }
        fn estimate(&mut self, _: &Capture, _: &Request, _: &(dyn Fn() -> bool + Sync)) -> Outcome {
            Outcome::Pick {
                grasp: PoseMm { x_mm: 0.0, y_mm: 0.0, z_mm: 0.0, qw: 1.0, qx: 0.0, qy: 0.0, qz: 0.0 },
                score: 1.0,
                candidates: 1,
            }
        }
        fn begin_reload(&self) -> Box<dyn FnOnce() -> PreparedReload + Send> {
            Box::new(|| PreparedReload { table: Err("no store".into()), loaded: HashMap::new() })
        }
        fn finish_reload(&mut self, _: PreparedReload) -> ReloadReport {
            ReloadReport::default()
        }
        fn part_ids(&self) -> BTreeSet<u16> {
            BTreeSet::from([1])
        }
    }

    #[test]
    fn a_cycle_cancelled_during_its_capture_still_reports_its_end() {
        // Without the final report the controller would wait for this
        // worker forever (every later trigger Busy, then the watchdog).
        let cancel = CancelFlag::default();
        let camera = Box::new(CancelledWhileCapturing(cancel.clone()));
        let reports = run_jobs(camera, &[(5, 1)], &cancel, || {});
        assert_eq!(reports.len(), 2, "{reports:?}");
        assert_eq!(reports[0], WorkerReport::Captured { seq: 5 });
        assert!(
            matches!(
                &reports[1],
                WorkerReport::Done { seq: 5, outcome: Outcome::Fault { code: FaultCode::Timeout, .. } }
            ),
            "the end is reported, without a pose: {reports:?}"
        );
    }

    #[test]
    fn a_cancel_before_the_cycle_starts_holds_and_never_reaches_a_later_cycle() {
        let cancel = CancelFlag::default();
        // Job 1 is cancelled while it waits in the queue (the worker is
        // still busy elsewhere); job 2 retries the same seq.
        let reports = run_jobs(Box::new(Still), &[(7, 1), (7, 2)], &cancel, || cancel.cancel(1));
        let done: Vec<Outcome> = reports
            .into_iter()
            .filter_map(|r| match r {
                WorkerReport::Done { outcome, .. } => Some(outcome),
                _ => None,
            })
            .collect();
        assert_eq!(done.len(), 2, "{done:?}");
        assert!(matches!(done[0], Outcome::Fault { code: FaultCode::Timeout, .. }), "{done:?}");
        assert!(matches!(done[1], Outcome::Pick { .. }), "the old cancel reached the retry: {done:?}");
        cancel.cancel_all();
        assert!(cancel.is_cancelled(u64::MAX - 1));
    }

    #[test]
    fn without_a_hand_eye_file_poses_go_out_only_when_the_bin_frame_is_said() {
        use zerobp_core::frame::bin::BinBox;
        let camera_from_bin = Rigid3::from_parts(
            Translation3::new(0.1, -0.05, 1.0),
            nalgebra::UnitQuaternion::from_axis_angle(&Vector3::x_axis(), std::f64::consts::PI),
        );
        let bin = BinBox { camera_from_bin, inner_m: [0.4, 0.3, 0.2] };
        // Neither a hand-eye file nor robot.frame = "bin": Fault(Config), bin or no bin.
        for known in [Some(&bin), None] {
            let e = BaseFrame::Missing.base_from_camera(known, "f", None).expect_err("no frame");
            assert!(e.contains("robot.base_from_camera") && e.contains("robot.frame = \"bin\""), "{e}");
            assert!(e.len() <= 100, "fits the wire's fault text: {e}");
        }
        // Said explicitly: the bin frame, where the camera knows the bin.
        let t = BaseFrame::Bin.base_from_camera(Some(&bin), "f", None).unwrap_or_else(|e| panic!("{e}"));
        let p_in_bin = t * (camera_from_bin * nalgebra::Point3::new(0.01, 0.02, 0.03));
        assert!((p_in_bin - nalgebra::Point3::new(0.01, 0.02, 0.03)).norm() < 1e-12);
        let e = BaseFrame::Bin.base_from_camera(None, "scene000001_im000002", None).expect_err("no bin");
        assert!(e.contains("scene000001_im000002") && e.len() <= 100, "{e}");
        // A hand-eye file wins over any bin.
        let he = Rigid3::from_parts(Translation3::new(0.5, 0.0, 1.2), nalgebra::UnitQuaternion::identity());
        let t = BaseFrame::Calibrated(he).base_from_camera(Some(&bin), "f", None).unwrap_or_else(|e| panic!("{e}"));
        assert!((t.translation.vector - he.translation.vector).norm() < 1e-12);
    }

    #[test]
    fn eye_in_hand_composes_the_flange_pose_of_the_trigger_else_the_configured_one() {
        use std::f64::consts::FRAC_PI_2;
        let flange_from_camera = Rigid3::from_parts(
            Translation3::new(0.0, 0.05, 0.1),
            nalgebra::UnitQuaternion::from_axis_angle(&Vector3::z_axis(), FRAC_PI_2),
        );
        let base_from_flange = Rigid3::from_parts(
            Translation3::new(0.35, -0.0125, 0.64),
            nalgebra::UnitQuaternion::from_axis_angle(&Vector3::x_axis(), std::f64::consts::PI),
        );
        let on_wire = pose_mm(&base_from_flange);
        let eih = BaseFrame::EyeInHand { flange_from_camera, capture_flange: None };
        let t = eih.base_from_camera(None, "f", Some(&on_wire)).unwrap_or_else(|e| panic!("{e}"));
        // A point 1 m in front of the camera, by hand: camera → flange → base.
        let p = nalgebra::Point3::new(0.0, 0.0, 1.0);
        let by_hand = base_from_flange * (flange_from_camera * p);
        assert!((t * p - by_hand).norm() < 1e-6, "{:?} vs {by_hand:?}", t * p);
        // A plain Trigger: the configured capture pose, or Fault(Config).
        let e = eih.base_from_camera(None, "f", None).expect_err("no flange pose");
        assert!(e.contains("TriggerAt") && e.contains("robot.capture_flange") && e.len() <= 100, "{e}");
        let fixed = BaseFrame::EyeInHand { flange_from_camera, capture_flange: Some(base_from_flange) };
        let t2 = fixed.base_from_camera(None, "f", None).unwrap_or_else(|e| panic!("{e}"));
        assert!((t2 * p - by_hand).norm() < 1e-9);
        // The trigger's pose wins over the configured one.
        let moved = PoseMm { x_mm: on_wire.x_mm + 100.0, ..on_wire };
        let t3 = fixed.base_from_camera(None, "f", Some(&moved)).unwrap_or_else(|e| panic!("{e}"));
        assert!(((t3 * p - by_hand) - Vector3::new(0.1, 0.0, 0.0)).norm() < 1e-6);
        // Bad poses are named, never used.
        for (bad, says) in [
            (PoseMm { qw: 0.5, ..on_wire }, "norm"),
            (PoseMm { x_mm: f32::NAN, ..on_wire }, "not finite"),
            (PoseMm { z_mm: 2e5, ..on_wire }, "100 m"),
        ] {
            let e = eih.base_from_camera(None, "f", Some(&bad)).expect_err("bad pose");
            assert!(e.contains(says) && e.len() <= 100, "{e}");
        }
        // A fixed camera ignores a flange pose.
        let fixed_cam = BaseFrame::Calibrated(flange_from_camera);
        let t4 = fixed_cam.base_from_camera(None, "f", Some(&on_wire)).unwrap_or_else(|e| panic!("{e}"));
        assert!((t4 * p - flange_from_camera * p).norm() < 1e-12);
    }

    #[test]
    fn poses_go_out_in_mm_with_w_non_negative() {
        let r = nalgebra::UnitQuaternion::from_axis_angle(&Vector3::z_axis(), 3.0);
        let t = Rigid3::from_parts(Translation3::new(0.4125, -0.02, 0.133), r);
        let p = pose_mm(&t);
        assert!((p.x_mm - 412.5).abs() < 1e-3 && (p.y_mm + 20.0).abs() < 1e-3 && (p.z_mm - 133.0).abs() < 1e-3);
        assert!(p.qw >= 0.0);
        let flipped = nalgebra::UnitQuaternion::new_unchecked(-r.into_inner());
        let p2 = pose_mm(&Rigid3::from_parts(Translation3::new(0.4125, -0.02, 0.133), flipped));
        assert_eq!(p, p2);
        let n = (p.qw * p.qw + p.qx * p.qx + p.qy * p.qy + p.qz * p.qz).sqrt();
        assert!((n - 1.0).abs() < 1e-6);
    }
}
