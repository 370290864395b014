//! `zerobp segment`: bin localisation and zero-shot instance segmentation on
//! a BOP dataset, scored against its visible masks.

use std::path::PathBuf;
use std::time::Instant;

use anyhow::{Context, Result};
use clap::Args;
use zerobp_bop::dataset::{Dataset, FrameRef};
use zerobp_core::bin::{BinBox, BinPrior};
use zerobp_core::camera::Intrinsics;
use zerobp_core::depth::DepthFrame;
use zerobp_core::segment::{Miss, Segment, SegmentParams, classify_miss, segment_matches};

#[derive(Debug, Args)]
pub struct SegmentArgs {
    /// BOP dataset directory.
    #[arg(long)]
    dataset: PathBuf,
    #[arg(long, default_value = "test")]
    split: String,
    /// Use the bin box the dataset records (synthetic scenes) instead of
    /// detecting it.
    #[arg(long)]
    calibrated_bin: bool,
    /// Ground-truth instances count as targets from this visible fraction.
    #[arg(long, default_value_t = 0.5)]
    visib_min: f64,
    /// Only the first N frames.
    #[arg(long)]
    limit: Option<usize>,
    /// Region growing: neighbours within this angle always link (degrees).
    #[arg(long, default_value_t = SegmentParams::default().smooth_deg)]
    smooth_deg: f64,
    /// Region growing: pixel step of the normal estimate.
    #[arg(long, default_value_t = SegmentParams::default().normal_step)]
    normal_step: u32,
    /// Region growing: absolute tangent-plane tolerance, mm.
    #[arg(long, default_value_t = SegmentParams::default().depth_jump_abs_m * 1000.0)]
    jump_mm: f64,
    /// Write one PNG per frame: depth in gray, each segment in a colour,
    /// pixels outside the bin ROI darkened.
    #[arg(long)]
    overlay_dir: Option<PathBuf>,
}

/// A colour per segment id (golden-angle hues).
fn colour(k: usize) -> [u8; 3] {
    let h = (k as f64 * 137.508) % 360.0;
    let x = 1.0 - ((h / 60.0) % 2.0 - 1.0).abs();
    let (r, g, b) = match (h / 60.0) as u32 {
        0 => (1.0, x, 0.0),
        1 => (x, 1.0, 0.0),
        2 => (0.0, 1.0, x),
        3 => (0.0, x, 1.0),
        4 => (x, 0.0, 1.0),
        _ => (1.0, 0.0, x),
    };
    [(r * 230.0) as u8 + 25, (g * 230.0) as u8 + 25, (b * 230.0) as u8 + 25]
}

/// Depth as gray (near = bright, missing = black), the background of every
/// overlay; pixels where `dim` is false are darkened.
pub fn depth_gray(df: &DepthFrame, dim: Option<&[bool]>) -> image::RgbImage {
    let (w, h) = (df.width(), df.height());
    let valid = df.depth_m().iter().copied().filter(|&z| z > 0.0);
    let (lo, hi) = valid.fold((f32::INFINITY, 0.0f32), |(lo, hi), z| (lo.min(z), hi.max(z)));
    let mut img = image::RgbImage::new(w, h);
    for (i, px) in img.pixels_mut().enumerate() {
        let z = df.depth_at(i);
        let g = if z > 0.0 { (230.0 - 200.0 * (z - lo) / (hi - lo).max(1e-6)) as u8 } else { 0 };
        let g = if dim.is_none_or(|keep| keep[i]) { g } else { g / 3 };
        *px = image::Rgb([g, g, g]);
    }
    img
}

/// Depth as gray, segments coloured, outside the ROI dark.
pub fn segment_overlay(df: &DepthFrame, roi: &[bool], segs: &[Segment]) -> image::RgbImage {
    let w = df.width();
    let mut img = depth_gray(df, Some(roi));
    for (k, s) in segs.iter().enumerate() {
        let c = colour(k);
        for &i in &s.pixels {
            let p = img.get_pixel_mut(i % w, i / w);
            for ch in 0..3 {
                p.0[ch] = ((p.0[ch] as u16 + 2 * c[ch] as u16) / 3) as u8;
            }
        }
    }
    img
}

/// Intrinsics of a BOP frame from its `cam_K` and depth image size.
pub fn frame_intrinsics(frame: &FrameRef, width: u32, height: u32) -> Result<Intrinsics> {
    Intrinsics::from_bop_cam_k(&frame.camera.cam_k, width, height)
        .with_context(|| format!("cam_K of scene {} image {}", frame.scene_id, frame.im_id))
}

/// The calibrated bin of a synthetic scene: `scene_bin.json` plus the
/// frame's `camera_from_world` (world = bin).
pub fn recorded_bin(ds_root: &std::path::Path, split: &str, frame: &FrameRef) -> Result<BinBox> {
    let path = ds_root.join(split).join(format!("{:06}", frame.scene_id)).join("scene_bin.json");
    let text = std::fs::read_to_string(&path).with_context(|| format!("--calibrated-bin needs {}", path.display()))?;
    let v: serde_json::Value =
        serde_json::from_str(&text).with_context(|| format!("{} is not valid JSON", path.display()))?;
    let inner: Vec<f64> = v["inner_mm"]
        .as_array()
        .map(|a| a.iter().filter_map(|x| x.as_f64()).map(|x| x / 1000.0).collect())
        .unwrap_or_default();
    anyhow::ensure!(inner.len() == 3, "{}: inner_mm must hold three lengths", path.display());
    let camera_from_bin = frame.camera.camera_from_world().with_context(|| {
        format!("scene {} image {} has no cam_R_w2c/cam_t_w2c for the bin pose", frame.scene_id, frame.im_id)
    })?;
    Ok(BinBox { camera_from_bin, inner_m: [inner[0], inner[1], inner[2]] })
}

/// Runs localisation and segmentation on one frame.
/// `diameter_m`: of the part expected in the bin; fragments smaller than 2 %
/// of its projected bounding square at the floor's depth are dropped.
pub fn segment_frame(
    ds: &Dataset,
    frame: &FrameRef,
    prior: &BinPrior,
    diameter_m: Option<f64>,
    params: SegmentParams,
) -> Result<(DepthFrame, zerobp_core::bin::BinDetection, Vec<Segment>)> {
    let (df, what) = load_frame(ds, frame)?;
    segment_loaded(df, prior, diameter_m, params, &what)
}

/// The validated depth frame of a BOP frame, and its name for messages.
pub fn load_frame(ds: &Dataset, frame: &FrameRef) -> Result<(DepthFrame, String)> {
    let depth = ds.read_depth_mm(frame)?;
    let k = frame_intrinsics(frame, depth.width, depth.height)?;
    let what = format!("scene {} image {}", frame.scene_id, frame.im_id);
    let df = DepthFrame::from_mm(k, &depth.depth_mm).with_context(|| format!("depth of {what}"))?;
    Ok((df, what))
}

/// Bin localisation and segmentation of a loaded frame; `what` names the
/// frame in errors.
pub fn segment_loaded(
    df: DepthFrame,
    prior: &BinPrior,
    diameter_m: Option<f64>,
    params: SegmentParams,
    what: &str,
) -> Result<(DepthFrame, zerobp_core::bin::BinDetection, Vec<Segment>)> {
    let (det, segs) = crate::pipeline::segment_frame(&df, prior, diameter_m, params, what)?;
    Ok((df, det, segs))
}

pub fn run(a: &SegmentArgs) -> Result<()> {
    let ds = Dataset::open(&a.dataset, &a.split)?;
    let info = zerobp_bop::dataset::models_info(&a.dataset).unwrap_or_default();
    let frames: Vec<&FrameRef> = ds.frames().iter().take(a.limit.unwrap_or(usize::MAX)).collect();
    let (mut matched, mut matched_any, mut n_seg, mut n_gt, mut seconds) = (0usize, 0usize, 0usize, 0usize, 0.0f64);
    let mut failures = 0;
    let (mut merged, mut split, mut lost) = (0usize, 0usize, 0usize);
    println!("| scene | image | segments | targets | targets matched (IoU ≥ 0.5) | precision | recall | ms |");
    println!("|---:|---:|---:|---:|---:|---:|---:|---:|");
    for (n, f) in frames.iter().enumerate() {
        let prior = if a.calibrated_bin {
            BinPrior::Calibrated(recorded_bin(&a.dataset, &a.split, f)?)
        } else {
            BinPrior::Detect
        };
        let t = Instant::now();
        let diameter = f.gt.first().and_then(|g| info.get(&g.obj_id)).map(|m| m.diameter / 1000.0);
        let params = SegmentParams {
            smooth_deg: a.smooth_deg,
            normal_step: a.normal_step,
            depth_jump_abs_m: a.jump_mm / 1000.0,
            ..SegmentParams::default()
        };
        let result = segment_frame(&ds, f, &prior, diameter, params);
        let dt = t.elapsed().as_secs_f64();
        let (df, det, segs) = match result {
            Ok(r) => r,
            Err(e) => {
                eprintln!("[{}/{}] NoPick: {e:#}", n + 1, frames.len());
                failures += 1;
                continue;
            }
        };
        seconds += dt;
        if let Some(dir) = &a.overlay_dir {
            std::fs::create_dir_all(dir).with_context(|| format!("cannot create {}", dir.display()))?;
            let path = dir.join(format!("{:06}_{:06}.png", f.scene_id, f.im_id));
            segment_overlay(&df, &det.roi, &segs)
                .save(&path)
                .with_context(|| format!("cannot write {}", path.display()))?;
        }
        // Segments are matched against every visible instance (a segment of
        // a buried part is not a false positive); recall counts top-layer
        // targets (visib ≥ --visib-min) only.
        let mut gts = Vec::new();
        let mut is_target = Vec::new();
        for (k, info) in f.gt_info.iter().enumerate() {
            if info.px_count_visib == 0 {
                continue;
            }
            let m = ds.read_mask(&f.mask_visib_paths[k])?;
            gts.push(
                m.pixels.iter().enumerate().filter(|(_, p)| **p != 0).map(|(i, _)| i as u32).collect::<Vec<u32>>(),
            );
            is_target.push(info.visib_fract >= a.visib_min);
        }
        let matches = segment_matches(&segs, &gts, 0.5);
        let m_any = matches.len();
        let m = matches.iter().filter(|&&(_, g)| is_target[g]).count();
        for (g, gt) in gts.iter().enumerate() {
            if is_target[g] && !matches.iter().any(|&(_, mg)| mg == g) {
                match classify_miss(&segs, gt) {
                    Miss::Merged => merged += 1,
                    Miss::Split => split += 1,
                    Miss::Lost => lost += 1,
                }
            }
        }
        let s = segs.len();
        let g = is_target.iter().filter(|&&t| t).count();
        matched += m;
        matched_any += m_any;
        n_seg += s;
        n_gt += g;
        println!(
            "| {} | {} | {s} | {g} | {m} | {:.2} | {:.2} | {:.0} |",
            f.scene_id,
            f.im_id,
            m_any as f64 / s.max(1) as f64,
            m as f64 / g.max(1) as f64,
            dt * 1e3
        );
        eprintln!("[{}/{}] scene {} image {}: {s} segments, {m}/{g} targets", n + 1, frames.len(), f.scene_id, f.im_id);
    }
    let done = frames.len() - failures;
    println!();
    println!(
        "segments {n_seg} ({matched_any} match an instance), top-layer targets {n_gt} ({matched} matched): precision {:.3}, recall {:.3}; {:.0} ms per image; {failures} frames without a bin",
        matched_any as f64 / n_seg.max(1) as f64,
        matched as f64 / n_gt.max(1) as f64,
        seconds / done.max(1) as f64 * 1e3
    );
    println!(
        "unmatched targets: {merged} merged with neighbours, {split} cut into pieces, {lost} mostly outside every segment"
    );
    Ok(())
}
