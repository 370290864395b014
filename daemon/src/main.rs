//! # zerobp: the binary
//!
//! One executable, many subcommands (`cad`, `bench`, and as the product grows
//! `daemon`, `demo`, `estimate`, `eval`, `synth`, `calibrate`, `plc`). The key
//! decision of this crate: it is the only place that owns process concerns —
//! argument parsing, logging, exit codes, the environment — and it turns
//! library errors into one `anyhow` chain per failure, printed once, with the
//! file or setting that caused it and what to do about it.

mod cli;
mod memory;
mod overlay;
mod parts;
mod paths;
mod serve;

use std::process::ExitCode;

use clap::{Parser, Subcommand};

/// Zero-shot bin picking from CAD models.
#[derive(Debug, Parser)]
#[command(name = "zerobp", version, about, long_about = None)]
struct Cli {
    /// Log filter (error, warn, info, debug, trace or a tracing directive);
    /// RUST_LOG overrides it.
    #[arg(long, global = true, default_value = "info")]
    log: String,
    #[command(subcommand)]
    command: Command,
}

#[derive(Debug, Subcommand)]
enum Command {
    /// Prepare, inspect and list CAD models in the model store.
    #[command(subcommand)]
    Cad(cli::cad::CadCommand),
    /// Calibrate the camera to the robot: hand-eye (AX = XB) from pose
    /// pairs, eye-to-hand or eye-in-hand.
    #[command(subcommand)]
    Calibrate(cli::calibrate::CalibrateCommand),
    /// Run the micro-benchmarks of the geometry core and the model store and
    /// print a table with ratios against baselines measured in this process.
    Bench(cli::bench::BenchArgs),
    /// Score a BOP result CSV against a BOP dataset's (or ROBI's) ground
    /// truth: recall per part (top layer and all instances), pick precision,
    /// time per image.
    Eval(cli::eval::EvalArgs),
    /// Diagnostic: where a result CSV's poses are flips onto a
    /// near-symmetric twin, and why the twin judge kept them.
    Flips(cli::flips::FlipsArgs),
    /// Write a BOP-format dataset of synthetic bin-picking scenes: physics
    /// piles of CAD or procedural parts, ray-cast depth with a
    /// structured-light noise model, masks and ground truth.
    Synth(cli::synth::SynthArgs),
    /// Localise the bin and segment the parts in every frame of a BOP
    /// dataset; score the segments against the visible masks.
    Segment(cli::segment::SegmentArgs),
    /// Estimate 6D poses zero-shot from the CAD models in every frame of a
    /// BOP dataset: bin, segmentation, PAC registration, verification; a BOP
    /// result CSV and overlay pictures.
    Estimate(cli::estimate::EstimateArgs),
    /// Serve the PLC: trigger → capture → poses → grasp → reply, with
    /// heartbeats and the systemd watchdog (run by systemd/zerobp.service).
    Daemon(serve::run::DaemonArgs),
    /// The whole daemon loop on a simulated bin with an in-process PLC, no
    /// hardware: prints each cycle and writes overlay pictures.
    Demo(cli::demo::DemoArgs),
    /// The PLC's side of the protocol over a serial port, for bring-up:
    /// sends heartbeats and triggers, prints each result.
    Plc(cli::plc::PlcArgs),
    /// Grasp success proxy on a BOP dataset of bins: the grasp chosen from
    /// a result CSV must be on a correctly posed part and collision-free in
    /// the ground truth (bin frame as the robot base).
    PickEval(cli::pick_eval::PickEvalArgs),
    /// Run a cycle the daemon's black box recorded again and check that it
    /// gives the result the daemon sent.
    ReplayCycle(cli::replay_cycle::ReplayCycleArgs),
}

fn init_logging(filter: &str) {
    let filter = tracing_subscriber::EnvFilter::try_from_default_env()
        .or_else(|_| tracing_subscriber::EnvFilter::try_new(filter))
        .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new("info"));
    let fmt = tracing_subscriber::fmt().with_env_filter(filter).with_writer(std::io::stderr).with_target(false);
    if std::env::var_os("JOURNAL_STREAM").is_some() {
        // Under systemd: journald stamps the time; no colour codes.
        fmt.without_time().with_ansi(false).init();
    } else {
        // Colour only on a terminal: log files and pipes get plain text.
        use std::io::IsTerminal;
        fmt.with_ansi(std::io::stderr().is_terminal()).init();
    }
}

fn main() -> ExitCode {
    let cli = Cli::parse();
    // The demo prints each cycle itself: its log shows only what went wrong.
    let quiet_demo = matches!(cli.command, Command::Demo(_)) && cli.log == "info";
    init_logging(if quiet_demo { "warn" } else { &cli.log });
    let result = match cli.command {
        Command::Cad(c) => cli::cad::run(c),
        Command::Calibrate(c) => cli::calibrate::run(&c),
        Command::Bench(b) => cli::bench::run(&b),
        Command::Eval(e) => cli::eval::run(&e),
        Command::Flips(f) => cli::flips::run(&f),
        Command::Synth(s) => cli::synth::run(&s),
        Command::Segment(s) => cli::segment::run(&s),
        Command::Estimate(e) => cli::estimate::run(&e),
        Command::Daemon(d) => serve::run::run(&d),
        Command::Demo(d) => cli::demo::run(&d),
        Command::Plc(p) => cli::plc::run(&p),
        Command::PickEval(p) => cli::pick_eval::run(&p),
        Command::ReplayCycle(r) => cli::replay_cycle::run(&r),
    };
    match result {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {e:#}");
            ExitCode::FAILURE
        }
    }
}
