//! `zerobp calibrate hand-eye`: pose pairs in, `base_from_camera.toml` out.
//!
//! The binary's part is the files and the words: it reads `pairs.json`,
//! runs the pure solver (`zerobp_calibration::handeye`), prints the residual
//! table the integrator judges the calibration by, and writes the result
//! atomically. Weak motions are a WARN with what to do; degenerate ones an
//! error and nothing written. Formats: `docs/calibration.md`.

use std::path::PathBuf;

use anyhow::{Context, Result, bail};
use clap::{Args, Subcommand, ValueEnum};
use zerobp_calibration::files::{hand_eye_toml, parse_pairs_json};
use zerobp_calibration::handeye::{HandEyeMode, HandEyeParams, calibrate_hand_eye};

#[derive(Debug, Subcommand)]
pub enum CalibrateCommand {
    /// Hand-eye calibration (AX = XB) from robot/camera pose pairs:
    /// eye-to-hand (camera fixed, target on the flange) gives
    /// base_from_camera, eye-in-hand (camera on the flange) gives
    /// flange_from_camera.
    HandEye(HandEyeArgs),
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum Mode {
    EyeToHand,
    EyeInHand,
}

impl From<Mode> for HandEyeMode {
    fn from(m: Mode) -> Self {
        match m {
            Mode::EyeToHand => HandEyeMode::EyeToHand,
            Mode::EyeInHand => HandEyeMode::EyeInHand,
        }
    }
}

#[derive(Debug, Args)]
pub struct HandEyeArgs {
    /// Pose pairs: {"mode"?, "pairs": [{"base_from_flange": POSE,
    /// "camera_from_target": POSE}, …]}, POSE = {"translation_mm": [x,y,z],
    /// "quaternion_wxyz": [w,x,y,z]} or {"translation_mm", "rotation_row_major": [9]}.
    #[arg(long)]
    pairs: PathBuf,
    /// Where to write the calibrated transform (TOML, mm + quaternion).
    #[arg(long)]
    out: PathBuf,
    /// Camera mounting [default: the file's "mode", else eye-to-hand].
    #[arg(long, value_enum)]
    mode: Option<Mode>,
    /// Expected rotation noise of one pose pair, degrees (weights the
    /// refinement).
    #[arg(long, default_value_t = 0.02)]
    rotation_sigma_deg: f64,
    /// Expected translation noise of one pose pair, mm.
    #[arg(long, default_value_t = 0.1)]
    translation_sigma_mm: f64,
    /// Print the per-pair residuals and the result as JSON.
    #[arg(long)]
    json: bool,
}

pub fn run(c: &CalibrateCommand) -> Result<()> {
    match c {
        CalibrateCommand::HandEye(a) => hand_eye(a),
    }
}

fn hand_eye(a: &HandEyeArgs) -> Result<()> {
    if !(a.rotation_sigma_deg > 0.0 && a.translation_sigma_mm > 0.0) {
        bail!("--rotation-sigma-deg and --translation-sigma-mm must be positive");
    }
    let text = std::fs::read_to_string(&a.pairs)
        .with_context(|| format!("cannot read the pose pairs {}", a.pairs.display()))?;
    let (file_mode, pairs) = parse_pairs_json(&text).with_context(|| format!("in {}", a.pairs.display()))?;
    let mode: HandEyeMode = match (a.mode, file_mode) {
        (Some(m), Some(f)) if HandEyeMode::from(m) != f => {
            bail!("--mode {:?} contradicts \"mode\" in {} ({f:?})", m, a.pairs.display())
        }
        (Some(m), _) => m.into(),
        (None, Some(f)) => f,
        (None, None) => HandEyeMode::EyeToHand,
    };
    let params = HandEyeParams {
        rotation_sigma_rad: a.rotation_sigma_deg.to_radians(),
        translation_sigma_m: a.translation_sigma_mm / 1000.0,
        ..HandEyeParams::default()
    };
    let s = calibrate_hand_eye(&pairs, mode, &params)
        .with_context(|| format!("hand-eye calibration from {} ({} pairs)", a.pairs.display(), pairs.len()))?;
    for w in &s.warnings {
        tracing::warn!("{w}");
    }
    let out = hand_eye_toml(&s);
    zerobp_cad::store::write_atomic(&a.out, out.as_bytes())
        .with_context(|| format!("cannot write {}", a.out.display()))?;

    if a.json {
        println!("{}", serde_json::to_string_pretty(&s)?);
        return Ok(());
    }
    let t = s.solved.translation.vector * 1000.0;
    let q = s.solved.rotation;
    println!("mode         {mode:?}: {} ({} pairs)", mode.solved_name(), pairs.len());
    println!("translation  [{:.3}, {:.3}, {:.3}] mm", t.x, t.y, t.z);
    println!("quaternion   [{:.6}, {:.6}, {:.6}, {:.6}] (w, x, y, z)", q.w, q.i, q.j, q.k);
    println!("motions      axis spread {:.1}°, largest rotation {:.1}°", s.axis_spread_deg, s.max_rotation_deg);
    let e = &s.expected;
    let d = e.loosest_direction;
    println!(
        "expected     error {:.3} mm / {:.4}° (1σ from the residuals and motions); loosest {:.3} mm along \
         [{:.2}, {:.2}, {:.2}] of the {} frame",
        e.translation_mm,
        e.rotation_deg,
        e.loosest_mm,
        d[0],
        d[1],
        d[2],
        mode.left_frame()
    );
    for w in &s.warnings {
        println!("warning      {w}");
    }
    println!(
        "residuals    RMS {:.4}° {:.4} mm (closed form {:.4}° {:.4} mm, {} refinement iterations)",
        s.residuals.rms_rotation_deg,
        s.residuals.rms_translation_mm,
        s.closed_form.rms_rotation_deg,
        s.closed_form.rms_translation_mm,
        s.iterations
    );
    println!("pair  rotation °  translation mm");
    for (k, r) in s.residuals.per_pair.iter().enumerate() {
        println!("{k:>4}  {:>10.4}  {:>14.4}", r.rotation_deg, r.translation_mm);
    }
    println!("wrote        {}", a.out.display());
    Ok(())
}
