//! The pipeline worker: one OS thread that owns the camera and the
//! estimator and runs one cycle at a time, reporting each stage to the
//! controller. Cancellation is cooperative: a cycle the controller has
//! given up on is stopped between stages and between instances, and its
//! report is discarded by the controller anyway.

use std::collections::{BTreeMap, BTreeSet, HashMap};
use std::path::PathBuf;
use std::sync::Arc;
use std::sync::atomic::{AtomicU64, Ordering};

use anyhow::{Context, Result, bail};
use nalgebra::UnitQuaternion;
use tokio::sync::mpsc::UnboundedSender;
use zerobp_cad::grasps::{DEFAULT_CONTINUOUS_STEPS, GraspFile, grasp_file_path, read_grasp_file};
use zerobp_cad::store::ModelStore;
use zerobp_core::bin::BinPrior;
use zerobp_core::cloud::voxel_subsample;
use zerobp_core::grasp::{
    AutoGraspParams, Grasp, Gripper, NoPickReason as GraspNoPick, PickModel, PickParams, PickScene, PoseCandidate,
    choose_grasp, default_suction_grasps,
};
use zerobp_core::pac::PacParams;
use zerobp_core::segment::SegmentParams;
use zerobp_core::transform::{MM_PER_M, Rigid3};
use zerobp_protocol::{FaultCode, NoPickReason, PoseMm};

use crate::camera::{Camera, Capture};
use crate::cycle::{Outcome, WorkerReport};
use crate::pipeline::{PartModel, RegisterParams, register_segments, segment_frame};

/// Estimates the pick for one captured frame.
pub trait Estimator: Send {
    /// Loads what `part_id` needs ahead of the first trigger; an error is
    /// reported at startup and again as `Fault(Model)` on each trigger.
    fn preload(&mut self, part_id: u16) -> Result<()>;
    fn estimate(&mut self, capture: &Capture, part_id: u16, should_stop: &(dyn Fn() -> bool + Sync)) -> Outcome;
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

/// Models loaded off the pipeline thread for a reload.
pub struct PreparedReload {
    /// The new part table (or why it could not be read), and installed
    /// parts that failed verification.
    table: Result<zerobp_cad::install::PartTable, String>,
    /// Newly loaded models by name (or why each failed).
    loaded: HashMap<String, Result<Arc<LoadedPart>, String>>,
}

impl std::fmt::Debug for PreparedReload {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("PreparedReload").field("loaded", &self.loaded.keys().collect::<Vec<_>>()).finish()
    }
}

/// What a reload did.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct ReloadReport {
    pub known: BTreeSet<u16>,
    /// (part id, model) now served by a new model.
    pub changed: Vec<(u16, String)>,
    pub removed: Vec<u16>,
    /// Problems; the affected parts keep what they had.
    pub errors: Vec<String>,
}

/// Where the robot's base frame is.
#[derive(Debug, Clone, Copy)]
pub enum BaseFrame {
    /// From hand-eye calibration.
    Calibrated(Rigid3),
    /// The bin frame of sources that know it (sim, synthetic replay).
    Bin,
}

/// How grasps are chosen (from `[pick]`).
#[derive(Debug, Clone)]
pub struct PickSettings {
    pub gripper: String,
    pub params: PickParams,
    pub min_score: f64,
}

impl Default for PickSettings {
    fn default() -> Self {
        Self { gripper: "suction".into(), params: PickParams::default(), min_score: 0.2 }
    }
}

/// A part ready for a cycle: registration model, grasps, gripper.
#[derive(Debug)]
pub struct LoadedPart {
    pub part: PartModel,
    /// The grasp model under key 0 (the shape `choose_grasp` takes).
    pub pick: BTreeMap<u32, PickModel>,
    pub gripper: Gripper,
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
    pub params: PacParams,
    pub base: BaseFrame,
    pub calibrated_bin: bool,
    /// Segments registered per cycle, threads.
    pub register: RegisterParams,
    pub overlay_dir: Option<PathBuf>,
    pub pick: PickSettings,
    /// The learned network, when configured and loadable (else FPFH).
    pub graphs: Option<Arc<zerobp_learned::PacGraphs>>,
    models: HashMap<String, Arc<LoadedPart>>,
    cycles: u64,
}

/// The grasp file of model `name`: installed into the store beside its
/// artifact, else beside the CAD file it was prepared from.
fn grasp_file_of(store: &ModelStore, name: &str, source: &std::path::Path) -> Result<Option<(GraspFile, String)>> {
    for path in [grasp_file_path(&store.path_of(name)), grasp_file_path(source)] {
        if path.exists() {
            return Ok(Some((read_grasp_file(&path)?, path.display().to_string())));
        }
    }
    Ok(None)
}

impl PacEstimator {
    pub fn new(store: ModelStore, parts: BTreeMap<u16, String>, base: BaseFrame) -> Self {
        Self {
            store,
            configured: parts.clone(),
            parts,
            params: PacParams::default(),
            base,
            calibrated_bin: false,
            register: RegisterParams::new(8),
            overlay_dir: None,
            pick: PickSettings::default(),
            graphs: None,
            models: HashMap::new(),
            cycles: 0,
        }
    }

    fn model(&mut self, part_id: u16) -> Result<Arc<LoadedPart>> {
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

    fn load_named(&mut self, name: &str, part_id: u16) -> Result<Arc<LoadedPart>> {
        if let Some(m) = self.models.get(name) {
            return Ok(m.clone());
        }
        let m = Arc::new(self.loader().load(name, part_id)?);
        self.models.insert(name.to_string(), m.clone());
        Ok(m)
    }

    fn loader(&self) -> Loader {
        Loader { store: self.store.clone(), params: self.params, pick: self.pick.clone(), graphs: self.graphs.clone() }
    }
}

/// Loads parts: what a reload thread needs of the estimator.
#[derive(Debug, Clone)]
struct Loader {
    store: ModelStore,
    params: PacParams,
    pick: PickSettings,
    graphs: Option<Arc<zerobp_learned::PacGraphs>>,
}

impl Loader {
    fn load(&self, name: &str, part_id: u16) -> Result<LoadedPart> {
        let name = name.to_string();
        let prepared = self.store.load(&name, None).with_context(|| format!("model '{name}' of part {part_id}"))?;
        let source = prepared.model.header.source_path.clone();
        let body = prepared.model.body;
        let file = grasp_file_of(&self.store, &name, &source)?;
        let gname = &self.pick.gripper;
        let file_gripper = file.as_ref().and_then(|(f, _)| f.gripper(gname)).cloned();
        if file_gripper.is_none() && gname != "suction" {
            bail!(
                "gripper '{gname}' (pick.gripper) is not defined in the grasp file of '{name}' ({})",
                file.as_ref().map(|(_, p)| p.as_str()).unwrap_or("none found")
            );
        }
        let (gripper, grasps, approach, steps, from) = match (&file, file_gripper) {
            (Some((f, path)), g) if f.grasps.iter().any(|x| &x.gripper == gname) => {
                let grasps: Vec<Grasp> = f.grasps.iter().filter(|x| &x.gripper == gname).cloned().collect();
                (g.unwrap_or_else(Gripper::default_suction), grasps, f.approach, f.continuous_steps, path.clone())
            }
            (Some((_, path)), Some(_)) => bail!("{path} has no grasp for gripper '{gname}' (pick.gripper)"),
            (file, g) => {
                // Automatic suction grasps. With zerobp's own cup, the largest
                // of a few standard cup sizes that finds at least 3 flat
                // patches (else the one finding most), as the benchmark does.
                let radii: &[f64] = if g.is_some() { &[0.0] } else { &[0.010, 0.0075, 0.006, 0.005, 0.004] };
                let mut best: Option<(Gripper, Vec<Grasp>)> = None;
                for &r in radii {
                    let cup = match &g {
                        Some(g) => g.clone(),
                        None => Gripper::try_suction("suction", r, 0.1).with_context(|| format!("cup of {r} m"))?,
                    };
                    let found = default_suction_grasps(
                        &body.samples.points,
                        &body.samples.normals,
                        &cup,
                        &AutoGraspParams::default(),
                    );
                    let enough = found.len() >= 3;
                    if best.as_ref().is_none_or(|(_, b)| found.len() > b.len()) {
                        best = Some((cup, found));
                    }
                    if enough {
                        break;
                    }
                }
                let (cup, grasps) = best.unwrap_or_else(|| (Gripper::default_suction(), Vec::new()));
                if grasps.is_empty() {
                    // Still served: poses are estimated, cycles answer NoPick(NoGrasp).
                    tracing::warn!(
                        model = %name,
                        "no flat patch for a suction cup: cycles will answer NoPick(NoGrasp) until the part has a \
                         grasp file (zerobp cad install --grasps FILE, or {})",
                        grasp_file_path(&source).display()
                    );
                }
                let approach = file.as_ref().map(|(f, _)| f.approach).unwrap_or_default();
                (cup, grasps, approach, DEFAULT_CONTINUOUS_STEPS, "automatic suction grasps".to_string())
            }
        };
        let pick = PickModel::new(&grasps, &body.symmetries, steps, approach, body.samples.points.clone())
            .with_context(|| format!("grasps of '{name}'"))?;
        let mut part = PartModel::from_body(&body, &self.params, &name)?;
        if let Some(g) = &self.graphs {
            // A part the network cannot take keeps the FPFH backend.
            match crate::pipeline::LearnedPart::from_body(g, &body, &name) {
                Ok(l) => part.learned = Some(l),
                Err(e) => tracing::warn!(model = %name, "learned backend unavailable for this part, using FPFH: {e:#}"),
            }
        }
        tracing::info!(part_id, model = %name, grasps = pick.grasps().len(), "loaded ({from})");
        Ok(LoadedPart { part, pick: BTreeMap::from([(0, pick)]), gripper })
    }
}

/// A pose as the PLC gets it: millimetres and a unit quaternion (w, x, y, z).
pub fn pose_mm(base_from_x: &Rigid3) -> PoseMm {
    let t = base_from_x.translation.vector * MM_PER_M;
    let q: UnitQuaternion<f64> = base_from_x.rotation;
    // One hemisphere (w ≥ 0) so equal rotations compare equal on the PLC.
    let s = if q.w < 0.0 { -1.0 } else { 1.0 };
    PoseMm {
        x_mm: t.x as f32,
        y_mm: t.y as f32,
        z_mm: t.z as f32,
        qw: (s * q.w) as f32,
        qx: (s * q.i) as f32,
        qy: (s * q.j) as f32,
        qz: (s * q.k) as f32,
    }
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

    fn estimate(&mut self, capture: &Capture, part_id: u16, should_stop: &(dyn Fn() -> bool + Sync)) -> Outcome {
        self.cycles += 1;
        let loaded = match self.model(part_id) {
            Ok(m) => m,
            Err(e) => return Outcome::Fault { code: FaultCode::Model, text: format!("{e:#}") },
        };
        let model = &loaded.part;
        let base_from_camera = match (self.base, &capture.bin) {
            (BaseFrame::Calibrated(t), _) => t,
            (BaseFrame::Bin, Some(b)) => b.camera_from_bin.inverse(),
            (BaseFrame::Bin, None) => {
                return Outcome::Fault {
                    code: FaultCode::Config,
                    text: "no robot.base_from_camera and the camera does not know the bin: calibrate hand-eye".into(),
                };
            }
        };
        let prior = match (&capture.bin, self.calibrated_bin) {
            (Some(b), true) => BinPrior::Calibrated(*b),
            _ => BinPrior::Detect,
        };
        let df = &capture.depth;
        let t0 = std::time::Instant::now();
        let (det, segs) =
            match segment_frame(df, &prior, Some(model.diameter_m), SegmentParams::default(), &capture.name) {
                Ok(r) => r,
                Err(e) => {
                    return Outcome::NoPick {
                        reason: NoPickReason::BinNotFound,
                        candidates: 0,
                        text: format!("{e:#}"),
                    };
                }
            };
        if segs.is_empty() {
            return Outcome::NoPick {
                reason: NoPickReason::NoParts,
                candidates: 0,
                text: format!("no part-sized regions among {} bin pixels", det.roi_pixels),
            };
        }
        let t_segment = t0.elapsed();
        let registered =
            register_segments(df, &segs, model, &self.params, &self.register, should_stop, &mut |_, _| Ok(()));
        let (mut cands, _) = match registered {
            Ok(r) => r,
            Err(e) => return Outcome::Fault { code: FaultCode::Model, text: format!("{e:#}") },
        };
        let t_register = t0.elapsed() - t_segment;
        let found = cands.len();
        cands.retain(|c| c.score >= self.pick.min_score);
        let n = found.min(u16::MAX as usize) as u16;
        // The obstacles: every bin pixel's point, thinned to 3 mm voxels.
        let roi_points: Vec<_> =
            det.roi.iter().enumerate().filter(|(_, r)| **r).filter_map(|(i, _)| df.point_at(i)).collect();
        let scene_points = voxel_subsample(&roi_points, 0.003).map(|v| v.points).unwrap_or(roi_points);
        let candidates: Vec<PoseCandidate> = cands
            .iter()
            .map(|c| PoseCandidate { model_id: 0, camera_from_model: c.camera_from_model, score: c.score })
            .collect();
        let scene = PickScene { points_in_camera: &scene_points, bin: &det.bin, base_from_camera: &base_from_camera };
        let t1 = std::time::Instant::now();
        let choice = choose_grasp(&candidates, &loaded.pick, &loaded.gripper, &scene, &self.pick.params);
        tracing::debug!(
            segments = segs.len(),
            candidates = cands.len(),
            scene_points = scene_points.len(),
            segment_ms = t_segment.as_millis() as u64,
            register_ms = t_register.as_millis() as u64,
            grasp_ms = t1.elapsed().as_millis() as u64,
            "stages"
        );
        if let Some(dir) = &self.overlay_dir {
            let drawn: Vec<(&PartModel, Rigid3, f64)> =
                cands.iter().map(|c| (model, c.camera_from_model, c.score)).collect();
            let picked = choice.as_ref().ok().map(|c| c.candidate);
            let img = crate::pipeline::overlay(df, &drawn, picked, Some(&det.roi));
            let path = dir.join(format!("cycle{:06}_{}.png", self.cycles, capture.name));
            if let Err(e) = std::fs::create_dir_all(dir).and_then(|_| img.save(&path).map_err(std::io::Error::other)) {
                tracing::warn!(path = %path.display(), "cannot write overlay: {e}");
            }
        }
        match choice {
            Ok(c) => Outcome::Pick { grasp: pose_mm(&c.base_from_gripper), score: c.score as f32, candidates: n },
            Err(np) if np.reason == GraspNoPick::NoCandidates => Outcome::NoPick {
                reason: NoPickReason::NoPose,
                candidates: n,
                text: format!(
                    "no pose verified among {} regions ({found} registered, none scoring ≥ {})",
                    segs.len(),
                    self.pick.min_score
                ),
            },
            Err(np) => Outcome::NoPick { reason: NoPickReason::NoGrasp, candidates: n, text: np.to_string() },
        }
    }
}

/// Work for the pipeline thread.
#[derive(Debug)]
pub enum Job {
    Cycle {
        seq: u32,
        part_id: u16,
    },
    /// Re-read the installed parts: loads new models on a helper thread.
    Reload,
    /// The helper thread's result, applied between cycles.
    Apply(PreparedReload),
    /// Finish: the daemon is stopping.
    Stop,
}

/// The seq the controller has cancelled (u64::MAX: none).
#[derive(Debug, Clone, Default)]
pub struct CancelFlag(Arc<AtomicU64>);

impl CancelFlag {
    pub fn cancel(&self, seq: u32) {
        self.0.store(seq as u64, Ordering::SeqCst);
    }
    pub fn is_cancelled(&self, seq: u32) -> bool {
        self.0.load(Ordering::SeqCst) == seq as u64
    }
    fn clear(&self) {
        self.0.store(u64::MAX, Ordering::SeqCst);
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
        let (seq, part_id) = match job {
            Job::Cycle { seq, part_id } => (seq, part_id),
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
        let span = tracing::info_span!("cycle", seq, part_id);
        let _enter = span.enter();
        cancel.clear();
        let capture = match camera.capture() {
            Ok(c) => c,
            Err(e) => {
                tracing::debug!("capture failed: {e:#}");
                let _ = reports.send(WorkerReport::CaptureFailed { seq, text: format!("{e:#}") });
                continue;
            }
        };
        tracing::debug!(frame = %capture.name, "captured");
        if reports.send(WorkerReport::Captured { seq }).is_err() || cancel.is_cancelled(seq) {
            continue;
        }
        let outcome = estimator.estimate(&capture, part_id, &|| cancel.is_cancelled(seq));
        let _ = reports.send(WorkerReport::Done { seq, outcome });
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::{Translation3, Vector3};

    #[test]
    fn poses_go_out_in_mm_with_w_non_negative() {
        let r = UnitQuaternion::from_axis_angle(&Vector3::z_axis(), 3.0);
        let t = Rigid3::from_parts(Translation3::new(0.4125, -0.02, 0.133), r);
        let p = pose_mm(&t);
        assert!((p.x_mm - 412.5).abs() < 1e-3 && (p.y_mm + 20.0).abs() < 1e-3 && (p.z_mm - 133.0).abs() < 1e-3);
        assert!(p.qw >= 0.0);
        let flipped = UnitQuaternion::new_unchecked(-r.into_inner());
        let p2 = pose_mm(&Rigid3::from_parts(Translation3::new(0.4125, -0.02, 0.133), flipped));
        assert_eq!(p, p2);
        let n = (p.qw * p.qw + p.qx * p.qx + p.qy * p.qy + p.qz * p.qz).sqrt();
        assert!((n - 1.0).abs() < 1e-6);
    }
}
