//! Overlay pictures, drawn in one place: depth in gray as the background,
//! segments in colours (`zerobp segment`), posed models red → green by
//! score with the picked one in cyan (`zerobp estimate`, the daemon).

use zerobp_core::frame::depth::DepthFrame;
use zerobp_core::frame::segment::Segment;
use zerobp_core::geometry::transform::Rigid3;
use zerobp_pipeline::PartModel;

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

/// Depth in gray with each estimate's visible model points drawn, red
/// (score 0) to green (score 1); `highlight` (the picked one) in cyan.
pub fn overlay(
    df: &DepthFrame,
    estimates: &[(&PartModel, Rigid3, f64)],
    highlight: Option<usize>,
    dim: Option<&[bool]>,
) -> image::RgbImage {
    let (w, h) = (df.width(), df.height());
    let mut img = depth_gray(df, dim);
    for (i, (m, camera_from_model, score)) in estimates.iter().enumerate() {
        let c = if highlight == Some(i) {
            image::Rgb([0, 220, 255])
        } else {
            image::Rgb([(255.0 * (1.0 - score)) as u8, (255.0 * score) as u8, 40])
        };
        for (p, n) in m.points.iter().zip(&m.normals) {
            let pc = camera_from_model * p;
            if (camera_from_model.rotation * n).dot(&pc.coords) >= 0.0 {
                continue;
            }
            if let Some(px) = df.intrinsics.project(&pc) {
                // 3×3 dots: visible at a glance on a full-size frame.
                for (du, dv) in [(0, 0), (-1, 0), (1, 0), (0, -1), (0, 1), (-1, -1), (1, 1), (-1, 1), (1, -1)] {
                    let (u, v) = (px.x.round() as i64 + du, px.y.round() as i64 + dv);
                    if u >= 0 && v >= 0 && (u as u32) < w && (v as u32) < h {
                        img.put_pixel(u as u32, v as u32, c);
                    }
                }
            }
        }
    }
    img
}
