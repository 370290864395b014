//! `zerobp segment`: bin localisation and zero-shot instance segmentation on
//! a BOP dataset, scored against its visible masks.

use std::path::PathBuf;
use std::time::Instant;

use anyhow::{Context, Result};
use clap::Args;
use zerobp_bop::dataset::{Dataset, FrameRef};
use zerobp_bop::frames::{load_frame, recorded_bin};
use zerobp_core::frame::bin::{BinDetection, BinPrior, localize_bin};
use zerobp_core::frame::depth::DepthFrame;
use zerobp_core::frame::segment::{BoundaryUse, Miss, Segment, SegmentParams, classify_miss, segment_matches};
use zerobp_pipeline::PipelineParams;

use crate::overlay::segment_overlay;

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
    /// Region growing: link across up to this many pixels without depth.
    #[arg(long, default_value_t = SegmentParams::default().max_gap_px)]
    max_gap_px: u32,
    /// --segmenter learned: cut links where the boundary logit is above this.
    #[arg(long, default_value_t = SegmentParams::default().boundary_cut)]
    boundary_cut: f32,
    /// --segmenter learned: link concave creases where the logit is below this.
    #[arg(long)]
    boundary_join: Option<f32>,
    /// --segmenter learned: give the closed pixels back to the segments.
    #[arg(long)]
    boundary_regrow: bool,
    /// Score the segmentation the boundary network cuts (`[segment]
    /// boundary_use = "cut"`) instead of the geometric one whose pieces
    /// the pipeline registers (the default, "pieces").
    #[arg(long)]
    cut: bool,
    /// Write one PNG per frame: depth in gray, each segment in a colour,
    /// pixels outside the bin ROI darkened.
    #[arg(long)]
    overlay_dir: Option<PathBuf>,
    #[command(flatten)]
    segmenter: crate::cli::backend::SegmenterArgs,
    /// ONNX Runtime library for --segmenter learned (see `estimate --ort-lib`).
    #[arg(long)]
    ort_lib: Option<PathBuf>,
}

/// Bin localisation and segmentation of one BOP frame.
/// `diameter_m`: of the part expected in the bin; fragments smaller than
/// `budget.min_segment_frac` of its projected bounding square at the floor's
/// depth are dropped.
fn segment_frame(
    ds: &Dataset,
    frame: &FrameRef,
    prior: &BinPrior,
    diameter_m: Option<f64>,
    params: &PipelineParams,
    boundaries: Option<&dyn zerobp_pipeline::BoundarySource>,
) -> Result<(DepthFrame, BinDetection, Vec<Segment>)> {
    let (df, what) = load_frame(ds, frame)?;
    let (det, segs) = zerobp_pipeline::segment_frame(&df, prior, diameter_m, params, boundaries)
        .with_context(|| format!("bin of {what}"))?;
    Ok((df, det, segs))
}

pub fn run(a: &SegmentArgs) -> Result<()> {
    let ds = Dataset::open(&a.dataset, &a.split)?;
    let info = zerobp_bop::dataset::models_info(&a.dataset).unwrap_or_default();
    let frames: Vec<&FrameRef> = ds.frames().iter().take(a.limit.unwrap_or(usize::MAX)).collect();
    let net = a.segmenter.open(a.ort_lib.as_deref(), 1)?;
    let (mut matched, mut matched_any, mut n_seg, mut n_gt, mut seconds) = (0usize, 0usize, 0usize, 0usize, 0.0f64);
    let mut failures = 0;
    let (mut merged, mut split, mut lost) = (0usize, 0usize, 0usize);
    let mut matched_or_piece = 0usize;
    let mut bins = BinScore::default();
    println!(
        "| scene | image | segments | targets | targets matched (IoU ≥ 0.5) | precision | recall | ms | bin floor off, mm | bin ROI IoU | bin walls mm (recorded) |"
    );
    println!("|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|");
    for (n, f) in frames.iter().enumerate() {
        let prior = if a.calibrated_bin {
            BinPrior::Calibrated(recorded_bin(&a.dataset, &a.split, f)?)
        } else {
            BinPrior::Detect
        };
        let t = Instant::now();
        let diameter = f.gt.first().and_then(|g| info.get(&g.obj_id)).map(|m| m.diameter / 1000.0);
        let mut params = PipelineParams::default();
        params.segment = SegmentParams {
            smooth_deg: a.smooth_deg,
            normal_step: a.normal_step,
            depth_jump_abs_m: a.jump_mm / 1000.0,
            max_gap_px: a.max_gap_px,
            boundary_cut: a.boundary_cut,
            boundary_join: a.boundary_join,
            boundary_regrow: a.boundary_regrow,
            boundary_use: if a.cut { BoundaryUse::Cut } else { BoundaryUse::Pieces },
            ..params.segment
        };
        let result = segment_frame(&ds, f, &prior, diameter, &params, crate::cli::backend::as_source(&net));
        let dt = t.elapsed().as_secs_f64();
        let (df, det, segs) = match result {
            Ok(r) => r,
            Err(e) => {
                eprintln!("[{}/{}] NoPick: {e:#}", n + 1, frames.len());
                failures += 1;
                bins.failed += 1;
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
        // The boundary network's pieces are further hypotheses: targets
        // that a segment or a piece matches.
        let pieces: Vec<Segment> =
            segs.iter().flat_map(|s| s.cuts.iter().map(|p| Segment::from_pixels(&df, p.clone()))).collect();
        let by_piece = segment_matches(&pieces, &gts, 0.5);
        matched_or_piece += (0..gts.len())
            .filter(|&g| {
                is_target[g] && (matches.iter().any(|&(_, mg)| mg == g) || by_piece.iter().any(|&(_, pg)| pg == g))
            })
            .count();
        for (g, gt) in gts.iter().enumerate() {
            if is_target[g] && !matches.iter().any(|&(_, mg)| mg == g) {
                match classify_miss(&segs, gt) {
                    Miss::Merged => merged += 1,
                    Miss::Split => split += 1,
                    Miss::Lost => lost += 1,
                }
            }
        }
        // A detected bin against the one the scene records, where it does.
        let recorded = match prior {
            BinPrior::Detect => recorded_bin(&a.dataset, &a.split, f).ok(),
            _ => None,
        };
        let agreement = match recorded {
            Some(rec) => {
                let rec = localize_bin(&df, &BinPrior::Calibrated(rec), &params.bin)?;
                let targets: Vec<&Vec<u32>> = gts.iter().zip(&is_target).filter(|(_, t)| **t).map(|(g, _)| g).collect();
                Some(bins.add(&det, &rec, &targets))
            }
            None => None,
        };
        let s = segs.len();
        let g = is_target.iter().filter(|&&t| t).count();
        matched += m;
        matched_any += m_any;
        n_seg += s;
        n_gt += g;
        let (floor, iou) =
            agreement.map_or(("–".into(), "–".into()), |(off, iou)| (format!("{off:+.1}"), format!("{iou:.2}")));
        let walls = match recorded {
            Some(rec) => format!("{:.1} ({:.1})", det.bin.inner_m[2] * 1e3, rec.inner_m[2] * 1e3),
            None => "–".into(),
        };
        println!(
            "| {} | {} | {s} | {g} | {m} | {:.2} | {:.2} | {:.0} | {floor} | {iou} | {walls} |",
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
    if let Some(line) = bins.summary() {
        println!("{line}");
    }
    if matched_or_piece > matched {
        println!(
            "top-layer targets a segment or one of the boundary network's pieces matches: {matched_or_piece} (recall {:.3})",
            matched_or_piece as f64 / n_gt.max(1) as f64
        );
    }
    Ok(())
}

/// Detected bins scored against the boxes the scenes record.
#[derive(Debug, Default)]
struct BinScore {
    /// Per frame: the recorded floor's offset from the detected floor plane
    /// (mm, positive: the detected floor is nearer the camera), the IoU of
    /// the two ROIs.
    frames: Vec<(f64, f64)>,
    /// Per frame whose walls were seen (a detected height above 0): the
    /// detected wall height less the recorded one, mm.
    walls_mm: Vec<f64>,
    /// Top-layer target pixels: all, inside the detected ROI, inside the
    /// recorded one.
    target_px: [usize; 3],
    /// Frames where no bin was found.
    failed: usize,
}

impl BinScore {
    /// Within this the floor and ROI are called right.
    const FLOOR_MM: f64 = 5.0;
    const ROI_IOU: f64 = 0.9;

    fn add(&mut self, det: &BinDetection, rec: &BinDetection, targets: &[&Vec<u32>]) -> (f64, f64) {
        let n = det.bin.camera_from_bin.rotation * nalgebra::Vector3::z();
        let off =
            n.dot(&(det.bin.camera_from_bin.translation.vector - rec.bin.camera_from_bin.translation.vector)) * 1e3;
        let both = det.roi.iter().zip(&rec.roi).filter(|(a, b)| **a && **b).count();
        let either = det.roi.iter().zip(&rec.roi).filter(|(a, b)| **a || **b).count();
        let iou = both as f64 / either.max(1) as f64;
        for t in targets {
            self.target_px[0] += t.len();
            self.target_px[1] += t.iter().filter(|&&i| det.roi[i as usize]).count();
            self.target_px[2] += t.iter().filter(|&&i| rec.roi[i as usize]).count();
        }
        self.frames.push((off, iou));
        if det.bin.inner_m[2] > 0.0 {
            self.walls_mm.push((det.bin.inner_m[2] - rec.bin.inner_m[2]) * 1e3);
        }
        (off, iou)
    }

    fn summary(&self) -> Option<String> {
        if self.frames.is_empty() {
            return None;
        }
        let right = self.frames.iter().filter(|(o, i)| o.abs() <= Self::FLOOR_MM && *i >= Self::ROI_IOU).count();
        let mut offs: Vec<f64> = self.frames.iter().map(|f| f.0.abs()).collect();
        let mut ious: Vec<f64> = self.frames.iter().map(|f| f.1).collect();
        offs.sort_by(f64::total_cmp);
        ious.sort_by(f64::total_cmp);
        let px = |k: usize| self.target_px[k] as f64 / self.target_px[0].max(1) as f64 * 100.0;
        let mut walls: Vec<f64> = self.walls_mm.iter().map(|w| w.abs()).collect();
        walls.sort_by(f64::total_cmp);
        let walls = match (walls.get(walls.len() / 2), walls.last()) {
            (Some(m), Some(w)) => format!(
                "; wall height found in {} frames, off by {m:.1} mm median, {w:.1} mm worst ({} frames too low)",
                walls.len(),
                self.walls_mm.iter().filter(|w| **w < 0.0).count()
            ),
            _ => "; no wall height found".to_string(),
        };
        Some(format!(
            "bin detected against the recorded box: right (floor within {} mm, ROI IoU ≥ {}) in {right} of {} frames{}; floor off by {:.1} mm median, {:.1} mm worst; ROI IoU {:.3} median, {:.3} lowest; top-layer target pixels inside the ROI {:.1} % (recorded box {:.1} %){walls}",
            Self::FLOOR_MM,
            Self::ROI_IOU,
            self.frames.len() + self.failed,
            if self.failed > 0 { format!(" ({} without a bin)", self.failed) } else { String::new() },
            offs[offs.len() / 2],
            offs[offs.len() - 1],
            ious[ious.len() / 2],
            ious[0],
            px(1),
            px(2),
        ))
    }
}
