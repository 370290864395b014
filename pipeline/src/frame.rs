//! One frame's stages before registration: the bin and the segments.

use zerobp_core::frame::bin::{BinDetection, BinError, BinPrior, localize_bin};
use zerobp_core::frame::depth::DepthFrame;
use zerobp_core::frame::segment::{
    BoundaryMap, BoundaryUse, Segment, pixel_bbox, segment_depth_cut, segment_depth_with_pieces,
};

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
    tracing::debug!(
        calibrated = det.calibrated,
        centre_mm = ?(det.bin.camera_from_bin.translation.vector * 1e3).map(|x| x.round()).as_slice(),
        inner_mm = ?det.bin.inner_m.map(|x| (x * 1e3).round()),
        roi_pixels = det.roi_pixels,
        "bin"
    );
    let mut seg = params.segment;
    if let Some(d) = diameter_m {
        let z = det.bin.camera_from_bin.translation.vector.norm();
        seg.min_pixels = min_segment_pixels(df, d, z, seg.min_pixels, params.budget.min_segment_frac);
    }
    let map = boundaries.and_then(|b| {
        let roi = (0..det.roi.len() as u32).filter(|&i| det.roi[i as usize]);
        let window = BoundaryMap::window_of(pixel_bbox(df.width(), roi), df.width(), df.height());
        if window[2] < 2 || window[3] < 2 {
            return None;
        }
        b.boundaries(df, window).map_err(|e| tracing::warn!("boundary network failed, segmenting without it: {e}")).ok()
    });
    let segs = match (&map, seg.boundary_use) {
        (Some(m), BoundaryUse::Pieces) => segment_depth_with_pieces(df, &det.roi, &seg, m),
        _ => segment_depth_cut(df, &det.roi, &seg, map.as_ref()),
    };
    Ok((det, segs))
}

/// The smallest segment worth registering for a part of `diameter_m` at
/// depth `z_m`: `frac` of its projected bounding square, and `floor` pixels.
pub fn min_segment_pixels(df: &DepthFrame, diameter_m: f64, z_m: f64, floor: usize, frac: f64) -> usize {
    let side_px = diameter_m * df.intrinsics.fx / z_m.max(0.1);
    floor.max((frac * side_px * side_px) as usize)
}
