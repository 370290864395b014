//! One frame's stages before registration: the bin and the segments.

use zerobp_core::frame::bin::{BinDetection, BinError, BinPrior, localize_bin};
use zerobp_core::frame::depth::DepthFrame;
use zerobp_core::frame::segment::{Segment, segment_depth};

use crate::params::PipelineParams;

/// Bin localisation and segmentation; `diameter_m` of the expected part
/// sets the smallest segment (`budget.min_segment_frac` of its projected
/// bounding square at the bin floor's depth).
pub fn segment_frame(
    df: &DepthFrame,
    prior: &BinPrior,
    diameter_m: Option<f64>,
    params: &PipelineParams,
) -> Result<(BinDetection, Vec<Segment>), BinError> {
    let det = localize_bin(df, prior, &params.bin)?;
    let mut seg = params.segment;
    if let Some(d) = diameter_m {
        let z = det.bin.camera_from_bin.translation.vector.norm();
        seg.min_pixels = min_segment_pixels(df, d, z, seg.min_pixels, params.budget.min_segment_frac);
    }
    let segs = segment_depth(df, &det.roi, &seg);
    Ok((det, segs))
}

/// The smallest segment worth registering for a part of `diameter_m` at
/// depth `z_m`: `frac` of its projected bounding square, and `floor` pixels.
pub fn min_segment_pixels(df: &DepthFrame, diameter_m: f64, z_m: f64, floor: usize, frac: f64) -> usize {
    let side_px = diameter_m * df.intrinsics.fx / z_m.max(0.1);
    floor.max((frac * side_px * side_px) as usize)
}
