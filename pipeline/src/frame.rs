//! One frame's stages before registration: the bin and the segments.

use zerobp_core::frame::bin::{BinDetection, BinError, BinPrior, localize_bin};
use zerobp_core::frame::depth::DepthFrame;
use zerobp_core::frame::segment::{BoundaryMap, BoundaryUse, Segment, cut_pieces, segment_depth_cut};

use crate::params::PipelineParams;

/// Where parts end, by a learned network the caller holds (the daemon's
/// `zerobp_learned::BoundaryNet`): the logits over an even window of the
/// frame, or why not.
pub trait BoundarySource: Sync + std::fmt::Debug {
    fn boundaries(&self, df: &DepthFrame, window: [u32; 4]) -> Result<BoundaryMap, String>;
}

impl BoundarySource for zerobp_learned::BoundaryNet {
    fn boundaries(&self, df: &DepthFrame, window: [u32; 4]) -> Result<BoundaryMap, String> {
        self.run(df, window).map_err(|e| e.to_string())
    }
}

/// Bin localisation and segmentation; `diameter_m` of the expected part
/// sets the smallest segment (`budget.min_segment_frac` of its projected
/// bounding square at the bin floor's depth). With `boundaries`, the region
/// growing is also cut where the network sees parts end, over the bin's
/// bounding window; a network that fails is logged and the frame is
/// segmented without it.
pub fn segment_frame(
    df: &DepthFrame,
    prior: &BinPrior,
    diameter_m: Option<f64>,
    params: &PipelineParams,
    boundaries: Option<&dyn BoundarySource>,
) -> Result<(BinDetection, Vec<Segment>), BinError> {
    let det = localize_bin(df, prior, &params.bin)?;
    let mut seg = params.segment;
    if let Some(d) = diameter_m {
        let z = det.bin.camera_from_bin.translation.vector.norm();
        seg.min_pixels = min_segment_pixels(df, d, z, seg.min_pixels, params.budget.min_segment_frac);
    }
    let map = boundaries.and_then(|b| {
        let window = BoundaryMap::window_of(roi_bbox(df.width(), &det.roi), df.width(), df.height());
        if window[2] < 2 || window[3] < 2 {
            return None;
        }
        b.boundaries(df, window).map_err(|e| tracing::warn!("boundary network failed, segmenting without it: {e}")).ok()
    });
    let segs = match (&map, seg.boundary_use) {
        (Some(m), BoundaryUse::Pieces) => {
            let mut segs = segment_depth_cut(df, &det.roi, &seg, None);
            let cut = segment_depth_cut(df, &det.roi, &seg, Some(m));
            cut_pieces(&mut segs, &cut, df.depth_m().len(), seg.min_pixels);
            segs
        }
        _ => segment_depth_cut(df, &det.roi, &seg, map.as_ref()),
    };
    Ok((det, segs))
}

/// (x, y, w, h) of the pixels set in `roi` (a frame `width` wide); all
/// zero for none.
fn roi_bbox(width: u32, roi: &[bool]) -> [u32; 4] {
    let (mut u0, mut v0, mut u1, mut v1) = (u32::MAX, u32::MAX, 0, 0);
    for (i, _) in roi.iter().enumerate().filter(|(_, r)| **r) {
        let (u, v) = (i as u32 % width, i as u32 / width);
        u0 = u0.min(u);
        v0 = v0.min(v);
        u1 = u1.max(u);
        v1 = v1.max(v);
    }
    if u0 == u32::MAX {
        return [0; 4];
    }
    [u0, v0, u1 - u0 + 1, v1 - v0 + 1]
}

/// The smallest segment worth registering for a part of `diameter_m` at
/// depth `z_m`: `frac` of its projected bounding square, and `floor` pixels.
pub fn min_segment_pixels(df: &DepthFrame, diameter_m: f64, z_m: f64, floor: usize, frac: f64) -> usize {
    let side_px = diameter_m * df.intrinsics.fx / z_m.max(0.1);
    floor.max((frac * side_px * side_px) as usize)
}
