//! `zerobp demo`: the whole daemon loop with no hardware — a live simulated
//! bin as the camera and an in-process PLC on the other end of the same
//! framed link the serial port uses. Prints every cycle and leaves an
//! overlay picture of each.

use std::collections::{BTreeMap, BTreeSet};
use std::path::PathBuf;
use std::sync::Arc;
use std::time::Duration;

use anyhow::{Context, Result};
use clap::Args;
use zerobp_cad::load::Units;
use zerobp_cad::store::{ModelStore, PrepareParams};

use crate::cli::plc::{SessionArgs, session};
use crate::serve::camera::SimCamera;
use crate::serve::cycle::{MonotonicClock, Timing};
use crate::serve::link::Opener;
use crate::serve::run::{Parts, serve};
use crate::serve::worker::{BaseFrame, PacEstimator};

#[derive(Debug, Args)]
pub struct DemoArgs {
    /// The part's CAD mesh (mm); default: the shared Siléane gear.
    #[arg(long)]
    part: Option<PathBuf>,
    /// Cycles to run.
    #[arg(long, default_value_t = 5)]
    cycles: u32,
    /// Parts per simulated pile, MIN..MAX.
    #[arg(long, default_value = "6..10")]
    count: String,
    #[arg(long, default_value_t = 7)]
    seed: u64,
    /// Image scale of the simulated camera (1.0 = 1280×1024).
    #[arg(long, default_value_t = 1.0)]
    scale: f64,
    /// Detect the bin in each frame instead of using its calibrated pose.
    #[arg(long)]
    detect_bin: bool,
    /// Output folder: the model store and one overlay PNG per cycle
    /// (default: target/demo in a checkout, else zerobp-demo in the temp
    /// directory).
    #[arg(long)]
    out: Option<PathBuf>,
    /// A closed-loop cell instead of the PLC loop: the simulator judges each
    /// pick against the true parts, a good pick removes its part and the
    /// rest settle before the next capture (see `--bins`, `--max-triggers`,
    /// `--nopick-limit`, `--summary-json`).
    #[arg(long)]
    closed_loop: bool,
    /// Closed loop: fresh bins in a row (seeds --seed, --seed + 1, …).
    #[arg(long, default_value_t = 1, requires = "closed_loop")]
    bins: u32,
    /// Closed loop: at most this many triggers per bin.
    #[arg(long, default_value_t = 40, requires = "closed_loop")]
    max_triggers: u32,
    /// Closed loop: a bin ends after this many triggers in a row without a
    /// good pick.
    #[arg(long, default_value_t = 3, requires = "closed_loop")]
    nopick_limit: u32,
    /// Closed loop: write the summary (triggers, good and wrong picks,
    /// NoPicks by reason, parts, vision and capture times) as JSON.
    #[arg(long, requires = "closed_loop")]
    summary_json: Option<PathBuf>,
    /// Closed loop: register every segment before choosing a grasp (the
    /// full-frame cycle) instead of pick-first.
    #[arg(long, requires = "closed_loop")]
    full_frame: bool,
    /// Closed loop: do not test that a suction cup's surface shows in the
    /// measured depth (`[pick] surface_check = false`).
    #[arg(long, requires = "closed_loop")]
    no_surface_check: bool,
    /// Closed loop: register every trigger from scratch instead of
    /// re-verifying the poses of the trigger before (`[reuse] enabled =
    /// false` in the pipeline's parameters).
    #[arg(long, requires = "closed_loop")]
    no_reuse: bool,
    /// Closed loop: the method's tunables (TOML, as `zerobp estimate
    /// --params` and the daemon's `estimator.params` read them); the
    /// registration budget stays the daemon's, and `--full-frame` and
    /// `--no-reuse` still apply.
    #[arg(long, requires = "closed_loop")]
    params: Option<PathBuf>,
    /// Closed loop: write two pictures per trigger into OUT/closed-loop/
    /// (the segments, coloured; the poses kept, red to green by score, the
    /// picked one cyan), drawn after the trigger's vision time is taken.
    #[arg(long, requires = "closed_loop")]
    overlays: bool,
    #[command(flatten)]
    learned: crate::cli::backend::BackendArgs,
}

pub fn run(a: &DemoArgs) -> Result<()> {
    let part = match &a.part {
        Some(p) => p.clone(),
        None => {
            let p = crate::paths::default_parts_dir().join("sileane/gear.stl");
            anyhow::ensure!(
                p.exists(),
                "no --part given and the shared gear is not at {}: pass --part MESH",
                p.display()
            );
            p
        }
    };
    let (lo, hi) = a
        .count
        .split_once("..")
        .and_then(|(l, h)| Some((l.parse::<usize>().ok()?, h.parse::<usize>().ok()?)))
        .filter(|(l, h)| *l >= 1 && l <= h && *h <= 60)
        .with_context(|| format!("--count {}: expected MIN..MAX with 1 ≤ MIN ≤ MAX ≤ 60", a.count))?;
    let out = match &a.out {
        Some(d) => d.clone(),
        None => {
            let cwd = std::env::current_dir().context("the current directory")?;
            crate::paths::default_demo_out(&cwd)
        }
    };
    eprintln!("writing the model store and overlays to {} (--out DIR to choose)", out.display());
    let store = ModelStore::open(out.join("store"))?;
    let prepared = store.prepare(&part, None, Units::Millimetres, &PrepareParams::default())?;
    let name = prepared.model.header.name.clone();
    let mesh = prepared.model.body.mesh()?;
    eprintln!(
        "model '{name}' from {} ({}; diameter {:.1} mm)",
        part.display(),
        if prepared.rebuilt.is_some() { "prepared" } else { "cached" },
        prepared.model.body.diameter_m * 1e3
    );
    let graphs = a.learned.graphs()?;
    if a.closed_loop {
        let mut params = match &a.params {
            Some(path) => crate::parts::read_pipeline_params(path)?,
            None => zerobp_pipeline::PipelineParams::default(),
        };
        params.budget =
            crate::serve::worker::serving_budget(crate::serve::config::CycleConfig::default().max_instances);
        params.pick_first.enabled &= !a.full_frame;
        params.reuse.enabled &= !a.no_reuse;
        let mut settings = zerobp_pipeline::PickSettings::default();
        settings.params.surface_check = !a.no_surface_check;
        let loaded = crate::serve::worker::load_part(&store, &name, "suction", &params, graphs.as_ref())?;
        let cell = crate::cli::closed_loop::CellArgs {
            count: [lo, hi],
            seed: a.seed,
            scale: a.scale,
            bins: a.bins,
            max_triggers: a.max_triggers,
            nopick_limit: a.nopick_limit,
            detect_bin: a.detect_bin,
            overlay_dir: a.overlays.then(|| out.join("closed-loop")),
            boundaries: a.learned.boundary_net()?,
        };
        let summary =
            crate::cli::closed_loop::run_cell(&name, &prepared.model.body, &loaded, &params, &settings, &cell)?;
        return crate::cli::closed_loop::report(&summary, a.summary_json.as_deref());
    }
    let camera = SimCamera::new(&name, &mesh, [lo, hi], a.seed, a.scale)?;
    eprintln!("camera: {}", crate::serve::camera::Camera::describe(&camera));
    let mut est = PacEstimator::new(store, BTreeMap::from([(1, name.clone())]), BaseFrame::Bin);
    est.calibrated_bin = !a.detect_bin;
    est.graphs = graphs;
    est.boundaries = a.learned.boundary_net()?;
    est.overlay_dir = Some(out.join("overlays"));
    // Loaded before the first trigger, as the daemon does before READY.
    crate::serve::worker::Estimator::preload(&mut est, 1)?;
    let (daemon_end, plc_end) = tokio::io::duplex(4096);
    let parts = Parts {
        timing: Timing {
            budget_ms: 10_000,
            capture_ms: 5000,
            estimate_ms: 8000,
            reply_ms: 200,
            heartbeat_interval_ms: 500,
            heartbeat_timeout_ms: 2000,
        },
        reopen: Duration::from_millis(200),
        part_ids: BTreeSet::from([1]),
        camera: Box::new(camera),
        estimator: Box::new(est),
        opener: Opener::Stream(Some(daemon_end)),
        notifier: Box::new(crate::serve::notify::SdNotifier),
        clock: Arc::new(MonotonicClock::default()),
        watch: None,
        // No robot: the demo says so itself (robot.frame = "bin" of a config).
        base: BaseFrame::Bin,
    };
    let plc = SessionArgs {
        part: 1,
        count: a.cycles,
        first_seq: 1,
        interval_ms: 0,
        heartbeat_ms: 500,
        timeout_ms: 15_000,
        settle_ms: 100,
        duration_ms: 0,
        noise_hex: None,
        corrupt_permille: 0,
        retries: 0,
        json: false,
        flange: None,
    };
    let rt = tokio::runtime::Builder::new_current_thread().enable_all().build().context("tokio runtime")?;
    let (lines, summary) = rt.block_on(async {
        let (stop_tx, stop_rx) = tokio::sync::oneshot::channel::<()>();
        let daemon = tokio::spawn(async move {
            serve(
                parts,
                async {
                    let _ = stop_rx.await;
                },
                |_| {},
            )
            .await
        });
        eprintln!(
            "PLC: {} triggers for part 1 ({name}); the grasp is the picked part's pose in the bin frame",
            a.cycles
        );
        let mut lines = Vec::new();
        let summary = session(Box::new(plc_end), &plc, |l| {
            println!("{}", l.text());
            lines.push(l.clone());
        })
        .await;
        let _ = stop_tx.send(());
        let counters = daemon.await.context("daemon task")??;
        Ok::<_, anyhow::Error>((lines, (summary?, counters)))
    })?;
    let (sum, counters) = summary;
    let mut times: Vec<u32> = lines.iter().filter(|l| l.code != u16::MAX).map(|l| l.cycle_ms).collect();
    times.sort_unstable();
    let median = times.get(times.len() / 2).copied().unwrap_or(0);
    println!(
        "{} cycles: {} OK, {} NoPick, {} Fault, {} without reply; median cycle {} ms; overlays in {}",
        sum.sent,
        counters.ok,
        counters.no_pick,
        counters.faults,
        sum.timeouts,
        median,
        out.join("overlays").display()
    );
    anyhow::ensure!(sum.results == sum.sent, "{} trigger(s) got no result", sum.sent - sum.results);
    Ok(())
}
