//! `zerobp daemon`: the async shell around the cycle controller.
//!
//! One current-thread tokio loop moves events between the link task, the
//! worker thread and the controller, executes the controller's actions, and
//! feeds the systemd watchdog — from this loop only, and only while the
//! controller says the daemon is healthy, so a wedged loop or estimator
//! stops the pings and systemd restarts the service.

use std::collections::BTreeSet;
use std::path::PathBuf;
use std::sync::Arc;
use std::time::Duration;

use anyhow::{Context, Result};
use clap::Args;
use tokio::sync::mpsc;
use zerobp_cad::store::ModelStore;

use crate::serve::camera::{Camera, ExecCamera, ReplayCamera, SimCamera};
use crate::serve::config::{CameraConfig, Config, PoseFrame, Transport};
use crate::serve::cycle::{Action, Clock, Controller, Event, Input, MonotonicClock, Timing};
use crate::serve::link::{LinkEvent, Opener, Outgoing, run_link};
use crate::serve::notify::{Notifier, SdNotifier};
use crate::serve::worker::{BaseFrame, CancelFlag, Estimator, Job, PacEstimator, run_worker};

#[derive(Debug, Args)]
pub struct DaemonArgs {
    /// The configuration file (see systemd/zerobp.toml).
    #[arg(long, default_value = "/etc/zerobp/zerobp.toml")]
    config: PathBuf,
    /// Validate the configuration (and that the models load), then exit.
    #[arg(long)]
    check: bool,
}

/// Everything a serving daemon is made of, handed in at construction.
pub struct Parts {
    pub timing: Timing,
    pub reopen: Duration,
    pub part_ids: BTreeSet<u16>,
    pub camera: Box<dyn Camera>,
    pub estimator: Box<dyn Estimator>,
    pub opener: Opener,
    pub notifier: Box<dyn Notifier>,
    pub clock: Arc<dyn Clock>,
    /// The store's manifest: when it changes (a field install) or on
    /// SIGHUP, the installed parts are re-read without a restart.
    pub watch: Option<PathBuf>,
    /// Where the poses go (the estimator's own copy decides; this one is
    /// said at startup and in STATUS).
    pub base: BaseFrame,
}

impl std::fmt::Debug for Parts {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Parts").field("timing", &self.timing).field("parts", &self.part_ids).finish_non_exhaustive()
    }
}

/// Reads a hand-eye result as `zerobp calibrate hand-eye` writes it, or by
/// hand (see `zerobp_calibration::files::parse_hand_eye_file`), named by its
/// config key `robot.{key}`, which says the mode the file must have.
pub fn read_hand_eye(
    path: &std::path::Path,
    mode: zerobp_calibration::handeye::HandEyeMode,
) -> Result<zerobp_core::geometry::transform::Rigid3> {
    use zerobp_calibration::handeye::HandEyeMode;
    let key = mode.solved_name();
    let text = std::fs::read_to_string(path).with_context(|| format!("cannot read robot.{key} {}", path.display()))?;
    let (found, t) = zerobp_calibration::files::parse_hand_eye_file(&text)
        .with_context(|| format!("robot.{key} {}", path.display()))?;
    if found != mode {
        let (is, other) = match found {
            HandEyeMode::EyeInHand => ("an eye-in-hand calibration (camera on the flange)", "flange_from_camera"),
            HandEyeMode::EyeToHand => ("an eye-to-hand calibration (camera fixed over the cell)", "base_from_camera"),
        };
        anyhow::bail!("robot.{key} {}: the file is {is}: set it as robot.{other} instead", path.display());
    }
    Ok(t)
}

/// Reads the eye-to-hand result (`robot.base_from_camera`).
pub fn read_base_from_camera(path: &std::path::Path) -> Result<zerobp_core::geometry::transform::Rigid3> {
    read_hand_eye(path, zerobp_calibration::handeye::HandEyeMode::EyeToHand)
}

/// Builds the serving parts from a validated config.
pub fn parts_from_config(cfg: &Config) -> Result<Parts> {
    let store_dir = crate::paths::resolve_store(cfg.store.dir.clone());
    let store = ModelStore::open(&store_dir)?;
    let ids = cfg.part_ids()?;
    let camera: Box<dyn Camera> = match &cfg.camera {
        CameraConfig::Replay { dataset, split, looped } => Box::new(ReplayCamera::open(dataset, split, *looped)?),
        CameraConfig::Sim { part, count, seed, scale } => {
            let m = store.load(part, None).with_context(|| format!("camera.part = \"{part}\""))?;
            let mesh = m.model.body.mesh().with_context(|| format!("mesh of model {part}"))?;
            Box::new(SimCamera::new(part, &mesh, *count, *seed, *scale)?)
        }
        CameraConfig::Exec { command, timeout_ms } => {
            let work = std::env::var_os("RUNTIME_DIRECTORY")
                .map(PathBuf::from)
                .unwrap_or_else(|| std::env::temp_dir().join(format!("zerobp-{}", std::process::id())));
            Box::new(ExecCamera::new(command.clone(), *timeout_ms, work))
        }
    };
    // Validated: a hand-eye file and frame = "bin" never come together.
    let r = &cfg.robot;
    let base = match (&r.base_from_camera, &r.flange_from_camera, r.frame) {
        (Some(p), _, _) => BaseFrame::Calibrated(read_base_from_camera(p)?),
        (None, Some(p), _) => BaseFrame::EyeInHand {
            flange_from_camera: read_hand_eye(p, zerobp_calibration::handeye::HandEyeMode::EyeInHand)?,
            capture_flange: match &r.capture_flange {
                Some(f) => Some(f.to_rigid("robot.capture_flange")?),
                None => None,
            },
        },
        (None, None, PoseFrame::Bin) => BaseFrame::Bin,
        (None, None, PoseFrame::Base) => BaseFrame::Missing,
    };
    let manifest = store.dir().join(zerobp_cad::install::MANIFEST);
    let blackbox = match (&cfg.output.blackbox_dir, std::env::var_os("STATE_DIRECTORY")) {
        _ if cfg.output.blackbox_cycles == 0 => None,
        (Some(d), _) => Some(d.clone()),
        (None, Some(state)) => Some(PathBuf::from(state).join("blackbox")),
        (None, None) => None,
    };
    let blackbox = match blackbox {
        Some(dir) => {
            let bb = crate::serve::blackbox::BlackBox::open(
                crate::serve::blackbox::BlackBoxConfig {
                    dir: dir.clone(),
                    max_cycles: cfg.output.blackbox_cycles,
                    max_bytes: cfg.output.blackbox_mb * 1_000_000,
                },
                store.clone(),
            )?;
            tracing::info!(
                dir = %dir.display(),
                "black box: the last {} cycles (at most {} MB), from cycle {}",
                cfg.output.blackbox_cycles,
                cfg.output.blackbox_mb,
                bb.next_cycle()
            );
            Some(bb)
        }
        None => None,
    };
    let mut est = PacEstimator::new(store, ids.clone(), base);
    est.blackbox = blackbox;
    est.calibrated_bin = cfg.bin.calibrated;
    if let Some(b) = &cfg.bin.configured {
        est.configured_bin = Some(crate::serve::worker::ConfiguredBin {
            pose: b.pose()?,
            in_base: b.frame == crate::serve::config::BinBoxFrame::Base,
            inner_m: b.inner_mm.map(|v| v / zerobp_core::geometry::transform::MM_PER_M),
            tolerance_m: b.tolerance_mm / zerobp_core::geometry::transform::MM_PER_M,
        });
    }
    let e = &cfg.estimator;
    if let Some(precision) = e.backend.precision() {
        let manifest = e.learned_manifest.clone().unwrap_or_else(|| PathBuf::from(zerobp_learned::DEFAULT_MANIFEST));
        let options = zerobp_learned::SessionOptions { intra_threads: e.ort_threads };
        match zerobp_learned::PacGraphs::open(&manifest, precision, e.ort_library.as_deref(), &options) {
            Ok(g) => {
                tracing::info!(backend = %e.backend, manifest = %manifest.display(), "learned backend loaded");
                est.graphs = Some(Arc::new(g));
            }
            // Degraded, not down: the handcrafted backend needs nothing.
            Err(err) => tracing::error!(
                "estimator.backend = \"{}\" cannot be used ({err:#}); serving with the handcrafted FPFH backend",
                e.backend
            ),
        }
    }
    if e.segmenter == crate::serve::config::SegmenterChoice::Learned {
        let manifest = e.boundary_manifest.clone().unwrap_or_else(zerobp_learned::default_boundary_manifest);
        match zerobp_learned::BoundaryNet::open(&manifest, e.ort_library.as_deref(), e.ort_threads) {
            Ok(n) => {
                tracing::info!(manifest = %manifest.display(), sha256 = %n.sha256, "boundary network loaded");
                est.boundaries = Some(Arc::new(n));
            }
            // Degraded, not down: the geometric segmentation needs nothing.
            Err(err) => {
                tracing::error!("estimator.segmenter = \"learned\" cannot be used ({err:#}); segmenting geometrically")
            }
        }
    }
    let mut params = match &e.params {
        Some(p) => crate::parts::read_pipeline_params(p).context("estimator.params")?,
        None => zerobp_pipeline::PipelineParams::default(),
    };
    params.budget = crate::serve::worker::serving_budget(cfg.cycle.max_instances);
    est.params = params;
    est.overlay_dir = cfg.output.overlay_dir.clone();
    est.pick = crate::serve::worker::PickConfig {
        gripper: cfg.pick.gripper.clone(),
        settings: zerobp_pipeline::PickSettings {
            params: zerobp_core::grasp::PickParams {
                strategy: cfg.pick.strategy.strategy(),
                max_reach_m: cfg.pick.max_reach_mm.map(|r| r / zerobp_core::geometry::transform::MM_PER_M),
                surface_check: cfg.pick.surface_check,
                ..Default::default()
            },
            min_score: cfg.pick.min_score,
        },
    };
    for e in est.apply_installed().errors {
        tracing::error!("{e}");
    }
    let part_ids = Estimator::part_ids(&est);
    let l = &cfg.link;
    let opener = match l.transport {
        Transport::Can => {
            Opener::Can { interface: l.interface.clone().unwrap_or_default(), base_id: l.can_base_id, fd: l.can_fd }
        }
        Transport::Serial => Opener::Serial { path: l.device.clone().unwrap_or_default(), baud: l.baud },
    };
    Ok(Parts {
        timing: Timing {
            budget_ms: cfg.cycle.budget_ms,
            capture_ms: cfg.cycle.capture_ms,
            estimate_ms: cfg.cycle.estimate_ms,
            reply_ms: cfg.cycle.reply_ms,
            heartbeat_interval_ms: l.heartbeat_interval_ms,
            heartbeat_timeout_ms: l.heartbeat_timeout_ms,
        },
        reopen: Duration::from_millis(l.reopen_interval_ms),
        part_ids,
        camera,
        estimator: Box::new(est),
        opener,
        notifier: Box::new(SdNotifier),
        clock: Arc::new(MonotonicClock::default()),
        watch: Some(manifest),
        base,
    })
}

pub fn run(a: &DaemonArgs) -> Result<()> {
    let cfg = Config::load(&a.config)?;
    let mut parts = parts_from_config(&cfg)?;
    let mut failed = 0;
    for id in parts.part_ids.clone() {
        if let Err(e) = parts.estimator.preload(id) {
            failed += 1;
            tracing::error!(part_id = id, "{e:#}");
        }
    }
    if a.check {
        anyhow::ensure!(failed == 0, "{failed} configured part(s) cannot be loaded (see above)");
        println!("{}: valid; {} part(s) load", a.config.display(), parts.part_ids.len());
        return Ok(());
    }
    let rt = tokio::runtime::Builder::new_current_thread().enable_all().build().context("tokio runtime")?;
    rt.block_on(async {
        let shutdown = async {
            use tokio::signal::unix::{SignalKind, signal};
            let (Ok(mut term), Ok(mut int)) = (signal(SignalKind::terminate()), signal(SignalKind::interrupt())) else {
                return std::future::pending().await;
            };
            tokio::select! { _ = term.recv() => {}, _ = int.recv() => {} }
        };
        serve(parts, shutdown, |_| {}).await
    })?;
    Ok(())
}

/// Serves until `shutdown` resolves; `on_event` sees each operator event
/// (the demo prints them). Returns the controller's counters.
pub async fn serve(
    parts: Parts,
    shutdown: impl Future<Output = ()>,
    mut on_event: impl FnMut(&Event),
) -> Result<crate::serve::cycle::Counters> {
    let Parts { timing, reopen, part_ids, camera, estimator, opener, notifier, clock, watch, base } = parts;
    // Said once at startup, and in every STATUS unless it is the robot's frame.
    let frame_note = match base {
        BaseFrame::Calibrated(_) | BaseFrame::EyeInHand { .. } => {
            tracing::info!("{}", base.describe());
            None
        }
        BaseFrame::Bin => {
            tracing::info!("{}", base.describe());
            Some(base.describe())
        }
        BaseFrame::Missing => {
            tracing::warn!("{}", base.describe());
            Some(base.describe())
        }
    };
    let stamp = |p: &PathBuf| std::fs::metadata(p).ok().map(|m| (m.modified().ok(), m.len()));
    let mut watched = watch.as_ref().map(stamp);
    let mut watch_tick = tokio::time::interval(Duration::from_secs(1));
    watch_tick.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
    let mut hup = tokio::signal::unix::signal(tokio::signal::unix::SignalKind::hangup()).ok();
    let (ev_tx, mut ev_rx) = mpsc::channel::<LinkEvent>(256);
    let (out_tx, out_rx) = mpsc::channel::<Outgoing>(64);
    let (rep_tx, mut rep_rx) = mpsc::unbounded_channel();
    let (job_tx, job_rx) = std::sync::mpsc::channel::<Job>();
    let requeue = job_tx.clone();
    let cancel = CancelFlag::default();
    let worker_cancel = cancel.clone();
    let worker = std::thread::Builder::new()
        .name("zerobp-pipeline".into())
        .spawn(move || run_worker(camera, estimator, job_rx, requeue, rep_tx, worker_cancel))
        .context("cannot start the pipeline thread")?;
    let link = tokio::spawn(run_link(opener, reopen, clock.clone(), ev_tx, out_rx));

    let mut ctl = Controller::new(timing, part_ids, clock.now_ms());
    let wd_period = notifier.watchdog_period();
    let mut next_wd = 0;
    // The last cycle's times, for STATUS.
    let mut last_cycle: Option<String> = None;
    // Cycle jobs are numbered from 1; the controller cancels by seq, which
    // a PLC may reuse, so a cancel goes to the job last started for it.
    let (mut jobs, mut job_of_seq): (u64, Option<(u32, u64)>) = (0, None);
    let mut link_up = false;
    let mut dropped_frames = 0u64;
    notifier.ready();
    notifier.status(&format!("ready: waiting for the PLC{}", frame_note.map(|n| format!("; {n}")).unwrap_or_default()));
    tracing::info!("ready");
    tokio::pin!(shutdown);
    loop {
        let now = clock.now_ms();
        let wait = ctl.next_due().saturating_sub(now).clamp(1, 100);
        let input = tokio::select! {
            _ = &mut shutdown => break,
            ev = ev_rx.recv() => match ev {
                Some(LinkEvent::Message(m)) => Some(Input::Received(m)),
                Some(LinkEvent::Up(what)) => {
                    link_up = true;
                    tracing::info!("link up: {what}");
                    notifier.status(&format!("link up: {what}"));
                    Some(Input::LinkUp)
                }
                Some(LinkEvent::Down(why)) => {
                    if link_up { tracing::warn!("link down: {why}") } else { tracing::debug!("link down: {why}") }
                    link_up = false;
                    notifier.status(&format!("link down: {why}; re-opening"));
                    Some(Input::LinkDown)
                }
                Some(LinkEvent::Dropped(why)) => {
                    dropped_frames += 1;
                    tracing::warn!(dropped_frames, "dropped a frame: {why}");
                    None
                }
                Some(LinkEvent::Expired(m)) => {
                    tracing::warn!(seq = ?m.seq(), "not sent, reply deadline passed: {m:?}");
                    None
                }
                None => break,
            },
            r = rep_rx.recv() => match r {
                Some(r) => Some(Input::Worker(r)),
                None => anyhow::bail!("the pipeline thread stopped"),
            },
            _ = tokio::time::sleep(Duration::from_millis(wait)) => Some(Input::Tick),
            _ = watch_tick.tick(), if watch.is_some() => {
                let now_stamp = watch.as_ref().map(stamp);
                if now_stamp != watched {
                    watched = now_stamp;
                    tracing::info!("installed parts changed: reloading");
                    job_tx.send(Job::Reload).context("the pipeline thread stopped")?;
                }
                None
            }
            _ = async { match hup.as_mut() { Some(h) => { h.recv().await; } None => std::future::pending().await } } => {
                tracing::info!("SIGHUP: reloading the installed parts");
                job_tx.send(Job::Reload).context("the pipeline thread stopped")?;
                None
            }
        };
        let now = clock.now_ms();
        if let Some(input) = input {
            for action in ctl.handle(now, input) {
                match action {
                    Action::Send { msg, expires_ms } => {
                        if let Err(e) = out_tx.try_send(Outgoing { msg, expires_ms }) {
                            tracing::warn!("link queue full, message dropped: {e}");
                        }
                    }
                    Action::StartCycle { seq, part_id, flange } => {
                        tracing::debug!(seq, part_id, ?flange, "trigger");
                        jobs += 1;
                        job_of_seq = Some((seq, jobs));
                        job_tx
                            .send(Job::Cycle { seq, part_id, flange, job: jobs })
                            .context("the pipeline thread stopped")?;
                    }
                    Action::Cancel { seq } => match job_of_seq {
                        Some((s, job)) if s == seq => cancel.cancel(job),
                        _ => tracing::warn!(seq, "cancel of a cycle that was never started"),
                    },
                    Action::Event(ev) => {
                        log_event(&ev);
                        if let Event::CycleDone { cycle_ms, capture_ms, .. } = ev {
                            last_cycle = Some(cycle_times(cycle_ms, capture_ms));
                        }
                        if let Event::CycleDone { .. } | Event::LinkLost { .. } | Event::LinkRestored = ev {
                            notifier.status(&status_line(
                                ctl.link_lost(),
                                &ctl.counters,
                                last_cycle.as_deref(),
                                frame_note,
                            ));
                        }
                        on_event(&ev);
                    }
                }
            }
        }
        if let Some(p) = wd_period
            && now >= next_wd
            && ctl.healthy(now)
        {
            notifier.watchdog();
            next_wd = now + (p.as_millis() as u64 / 2).max(1);
        }
    }
    notifier.stopping();
    tracing::info!("stopping");
    // The worker holds a sender itself (reload results): tell it to stop.
    let _ = job_tx.send(Job::Stop);
    drop(job_tx);
    drop(out_tx);
    let _ = link.await;
    // The worker finishes its current cycle (bounded by the estimator's own
    // cancellation) and exits when the job channel closes.
    cancel.cancel_all();
    let _ = tokio::task::spawn_blocking(move || worker.join()).await;
    Ok(ctl.counters)
}

/// The STATUS line after a cycle or a change of the link: the link first
/// ("link lost" as docs/protocol.md says), then the counts, the last
/// cycle's times, and where the poses go unless it is the robot's frame.
fn status_line(
    link_lost: bool,
    c: &crate::serve::cycle::Counters,
    last_cycle: Option<&str>,
    frame_note: Option<&str>,
) -> String {
    let link = if link_lost { "link lost (PLC silent)" } else { "link ok" };
    format!(
        "{link}; cycles {} (ok {}, no-pick {}, fault {}){}{}",
        c.ok + c.no_pick + c.faults,
        c.ok,
        c.no_pick,
        c.faults,
        last_cycle.map(|t| format!("; last cycle {t}")).unwrap_or_default(),
        frame_note.map(|n| format!("; {n}")).unwrap_or_default()
    )
}

/// A cycle's time as STATUS shows it: the whole, and capture apart from
/// vision.
fn cycle_times(cycle_ms: u64, capture_ms: Option<u64>) -> String {
    match capture_ms {
        Some(c) => format!("{cycle_ms} ms (capture {c} ms, vision {} ms)", cycle_ms.saturating_sub(c)),
        None => format!("{cycle_ms} ms (no frame captured)"),
    }
}

fn log_event(ev: &Event) {
    match ev {
        Event::CycleDone { seq, part_id, status, cycle_ms, capture_ms, candidates, score, text } => {
            let span = tracing::info_span!("cycle", seq, part_id);
            let _e = span.enter();
            let vision_ms = capture_ms.map(|c| cycle_ms.saturating_sub(c));
            match status {
                zerobp_protocol::Status::Fault(_) => {
                    tracing::warn!(status = %status, cycle_ms, capture_ms, vision_ms, "{text}")
                }
                _ => tracing::info!(status = %status, cycle_ms, capture_ms, vision_ms, candidates, score, "{text}"),
            }
        }
        Event::LinkLost { silent_ms } => {
            tracing::warn!(silent_ms, "link lost (no frame from the PLC for {:.1} s)", *silent_ms as f64 / 1e3)
        }
        Event::LinkRestored => tracing::info!("link restored (PLC heard again)"),
        Event::LateResultDiscarded { seq } => tracing::warn!(seq, "late result discarded"),
        Event::Reloaded(r) => {
            for (id, model) in &r.changed {
                tracing::info!(part_id = id, model = %model, "now serving the newly installed model");
            }
            for id in &r.removed {
                tracing::info!(part_id = id, "part no longer served");
            }
            for e in &r.errors {
                tracing::error!("{e}");
            }
            tracing::info!(parts = ?r.known, "reloaded");
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn status_says_link_lost_as_the_protocol_document_does() {
        let c = crate::serve::cycle::Counters { ok: 2, faults: 1, ..Default::default() };
        let lost = status_line(true, &c, Some("900 ms (capture 100 ms, vision 800 ms)"), None);
        assert!(lost.starts_with("link lost"), "{lost}");
        assert!(lost.contains("cycles 3 (ok 2, no-pick 0, fault 1); last cycle 900 ms"), "{lost}");
        let ok = status_line(false, &c, None, None);
        assert!(ok.starts_with("link ok") && !ok.contains("lost"), "{ok}");
        // A sim cell says its poses are in the bin frame.
        let sim = status_line(false, &c, None, Some(BaseFrame::Bin.describe()));
        assert!(sim.ends_with("; poses in the bin frame (robot.frame = \"bin\", a sim cell)"), "{sim}");
    }

    #[test]
    fn hand_eye_files_are_read_as_calibrate_writes_them_and_flat() {
        let dir = tempfile::tempdir().unwrap_or_else(|e| panic!("{e}"));
        let written = dir.path().join("he.toml");
        std::fs::write(
            &written,
            "mode = \"eye-to-hand\"\ntransform = \"base_from_camera\"\n\n[base_from_camera]\n\
             translation_mm = [550.0, 20.0, 1200.0]\nquaternion_wxyz = [0.0, 0.995004165, 0.099833417, 0.0]\n\
             rotation_row_major = [0.980066578, 0.198669331, 0.0, 0.198669331, -0.980066578, 0.0, 0.0, 0.0, -1.0]\n",
        )
        .expect("write the hand-eye file");
        let t = read_base_from_camera(&written).unwrap_or_else(|e| panic!("{e:#}"));
        assert!((t.translation.vector - nalgebra::Vector3::new(0.55, 0.02, 1.2)).norm() < 1e-9);
        let flat = dir.path().join("flat.toml");
        std::fs::write(&flat, "translation_mm = [0.0, 0.0, 1000.0]\nquaternion_wxyz = [0.0, 1.0, 0.0, 0.0]\n")
            .expect("write the hand-eye file");
        let t = read_base_from_camera(&flat).unwrap_or_else(|e| panic!("{e:#}"));
        assert!((t * nalgebra::Point3::new(0.0, 0.0, 1.0) - nalgebra::Point3::new(0.0, 0.0, 0.0)).norm() < 1e-9);
        let bad = dir.path().join("bad.toml");
        std::fs::write(&bad, "translation_mm = [0.0, 0.0]\n").expect("write the bad file");
        let e = format!("{:#}", read_base_from_camera(&bad).err().map(|e| format!("{e:#}")).unwrap_or_default());
        assert!(e.contains("bad.toml") && e.contains("quaternion_wxyz"), "{e}");
        let eih = dir.path().join("eih.toml");
        std::fs::write(
            &eih,
            "mode = \"eye-in-hand\"\ntransform = \"flange_from_camera\"\n\n[flange_from_camera]\n\
             translation_mm = [0.0, 0.0, 100.0]\nquaternion_wxyz = [1.0, 0.0, 0.0, 0.0]\n\
             rotation_row_major = [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0]\n",
        )
        .expect("write the eye-in-hand file");
        let e = read_base_from_camera(&eih).err().map(|e| format!("{e:#}")).unwrap_or_default();
        assert!(e.contains("eye-in-hand") && e.contains("robot.flange_from_camera instead"), "{e}");
        let t = read_hand_eye(&eih, zerobp_calibration::handeye::HandEyeMode::EyeInHand)
            .unwrap_or_else(|e| panic!("{e:#}"));
        assert!((t.translation.vector - nalgebra::Vector3::new(0.0, 0.0, 0.1)).norm() < 1e-12);
        let e = read_hand_eye(&written, zerobp_calibration::handeye::HandEyeMode::EyeInHand)
            .err()
            .map(|e| format!("{e:#}"))
            .unwrap_or_default();
        assert!(e.contains("robot.flange_from_camera") && e.contains("robot.base_from_camera instead"), "{e}");
    }
}
