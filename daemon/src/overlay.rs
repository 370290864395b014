//! Overlay pictures, drawn in one place: depth in gray as the background,
//! segments in colours (`zerobp segment`), posed models red → green by
//! score with the picked one in cyan (`zerobp estimate`, the daemon), a
//! part's grasps from the six axis views (`zerobp cad grasps`).

use nalgebra::{Point3, Vector3};
use zerobp_core::frame::depth::DepthFrame;
use zerobp_core::frame::segment::Segment;
use zerobp_core::geometry::mesh::TriMesh;
use zerobp_core::geometry::transform::Rigid3;
use zerobp_core::grasp::{Grasp, Gripper, GripperShape};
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

/// Side of one tile of [`grasp_views`] (pixels).
pub const GRASP_TILE_PX: u32 = 320;
/// The band at the top of a tile that holds its label.
const LABEL_BAND_PX: u32 = 24;
/// Free space around the part in a tile.
const PART_MARGIN_PX: f64 = 22.0;
const BACKGROUND: [u8; 3] = [26, 28, 34];
/// Grasps approaching within this angle of the viewing direction are drawn.
const MAX_VIEW_ANGLE_DEG: f64 = 60.0;
/// A grasp's TCP is hidden when the surface in front of it is nearer than
/// this fraction of the part's diameter.
const HIDDEN_TOLERANCE_FRAC: f64 = 0.01;

/// One orthographic axis view: the direction towards the viewer and the
/// screen's right and up (right × up = towards the viewer).
struct AxisView {
    label: &'static str,
    toward: Vector3<f64>,
    right: Vector3<f64>,
    up: Vector3<f64>,
}

/// The six axis views in tile order: columns x, y, z; the + view above the
/// − view.
fn axis_views() -> [AxisView; 6] {
    let (x, y, z) = (Vector3::x(), Vector3::y(), Vector3::z());
    [
        AxisView { label: "view from +x", toward: x, right: y, up: z },
        AxisView { label: "view from -x", toward: -x, right: -y, up: z },
        AxisView { label: "view from +y", toward: y, right: -x, up: z },
        AxisView { label: "view from -y", toward: -y, right: x, up: z },
        AxisView { label: "view from +z", toward: z, right: x, up: y },
        AxisView { label: "view from -z", toward: -z, right: x, up: -y },
    ]
}

/// Where view `k`'s tile starts in the picture (pixels).
fn tile_origin(k: usize) -> (u32, u32) {
    ((k / 2) as u32 * GRASP_TILE_PX, (k % 2) as u32 * GRASP_TILE_PX)
}

/// The common scale of all tiles (the part's largest extent fits each) and
/// the projection of a model point into a tile.
struct Projection {
    centre: Point3<f64>,
    px_per_m: f64,
}

impl Projection {
    fn fitting(mesh: &TriMesh) -> Self {
        let aabb = mesh.aabb();
        let size = aabb.size().max().max(1e-9);
        let avail = (GRASP_TILE_PX - LABEL_BAND_PX) as f64 - 2.0 * PART_MARGIN_PX;
        Self { centre: aabb.center(), px_per_m: avail / size }
    }

    /// Pixel coordinates in the whole picture (u right, v down) and the
    /// nearness (larger = nearer the viewer, metres) of `p` in view `k`.
    fn project(&self, k: usize, view: &AxisView, p: &Point3<f64>) -> (f64, f64, f64) {
        let (ox, oy) = tile_origin(k);
        let cu = ox as f64 + GRASP_TILE_PX as f64 / 2.0;
        let cv = oy as f64 + LABEL_BAND_PX as f64 + (GRASP_TILE_PX - LABEL_BAND_PX) as f64 / 2.0;
        let d = p - self.centre;
        (cu + d.dot(&view.right) * self.px_per_m, cv - d.dot(&view.up) * self.px_per_m, d.dot(&view.toward))
    }
}

/// Nearness per pixel of one tile (−∞ where no surface is).
struct DepthTile {
    origin: (u32, u32),
    near: Vec<f64>,
}

impl DepthTile {
    fn at(&self, u: f64, v: f64) -> Option<f64> {
        let (x, y) = (u.floor() - self.origin.0 as f64, v.floor() - self.origin.1 as f64);
        let n = GRASP_TILE_PX as f64;
        (x >= 0.0 && y >= 0.0 && x < n && y < n).then(|| self.near[y as usize * GRASP_TILE_PX as usize + x as usize])
    }
}

/// Draws the triangles of `mesh` into tile `k`, gray by Lambert shading
/// with the light at the viewer, and returns the tile's z-buffer.
fn shade_tile(img: &mut image::RgbImage, mesh: &TriMesh, proj: &Projection, k: usize, view: &AxisView) -> DepthTile {
    let n = GRASP_TILE_PX as usize;
    let origin = tile_origin(k);
    let mut near = vec![f64::NEG_INFINITY; n * n];
    let vertices = mesh.vertices();
    for t in mesh.triangles() {
        let [a, b, c] = t.map(|i| vertices[i as usize]);
        let normal = (b - a).cross(&(c - a));
        let Some(normal) = normal.try_normalize(1e-300) else { continue };
        let facing = normal.dot(&view.toward).abs();
        if facing < 0.1 {
            // Edge-on (a wall seen along itself): a sliver that would only
            // z-fight with the faces it borders.
            continue;
        }
        let gray = (45.0 + 165.0 * facing).round() as u8;
        let [pa, pb, pc] = [a, b, c].map(|p| proj.project(k, view, &p));
        let area = (pb.0 - pa.0) * (pc.1 - pa.1) - (pb.1 - pa.1) * (pc.0 - pa.0);
        if area.abs() < 1e-12 {
            continue;
        }
        let lo = |f: fn(&(f64, f64, f64)) -> f64, o: u32| {
            ([pa, pb, pc].iter().map(f).fold(f64::INFINITY, f64::min).floor() - o as f64).max(0.0) as usize
        };
        let hi = |f: fn(&(f64, f64, f64)) -> f64, o: u32| {
            ([pa, pb, pc].iter().map(f).fold(f64::NEG_INFINITY, f64::max).ceil() - o as f64).clamp(0.0, n as f64)
                as usize
        };
        let (x0, x1) = (lo(|p| p.0, origin.0), hi(|p| p.0, origin.0));
        let (y0, y1) = (lo(|p| p.1, origin.1), hi(|p| p.1, origin.1));
        for y in y0..y1 {
            for x in x0..x1 {
                let (u, v) = (origin.0 as f64 + x as f64 + 0.5, origin.1 as f64 + y as f64 + 0.5);
                let edge = |p: (f64, f64, f64), q: (f64, f64, f64)| (q.0 - p.0) * (v - p.1) - (q.1 - p.1) * (u - p.0);
                let (wa, wb, wc) = (edge(pb, pc) / area, edge(pc, pa) / area, edge(pa, pb) / area);
                // A little inside-out slack: a pixel centre on a shared edge
                // must not fall through both triangles (cracks).
                if wa < -1e-6 || wb < -1e-6 || wc < -1e-6 {
                    continue;
                }
                let z = wa * pa.2 + wb * pb.2 + wc * pc.2;
                let i = y * n + x;
                if z > near[i] {
                    near[i] = z;
                    img.put_pixel(origin.0 + x as u32, origin.1 + y as u32, image::Rgb([gray; 3]));
                }
            }
        }
    }
    DepthTile { origin, near }
}

/// The colour of a grasp of priority `priority` among priorities
/// `lo..=hi`: green for the most preferred fading to orange for the last.
fn priority_colour(priority: u32, lo: u32, hi: u32) -> image::Rgb<u8> {
    let t = if hi > lo { (priority.saturating_sub(lo)) as f64 / (hi - lo) as f64 } else { 0.0 };
    let mix = |a: f64, b: f64| (a + (b - a) * t.clamp(0.0, 1.0)).round() as u8;
    image::Rgb([mix(40.0, 255.0), mix(215.0, 140.0), mix(70.0, 20.0)])
}

/// Pen for one tile: pixels outside it are not touched.
struct Pen<'a> {
    img: &'a mut image::RgbImage,
    x0: f64,
    y0: f64,
}

impl Pen<'_> {
    fn dot(&mut self, u: f64, v: f64, radius: i64, c: image::Rgb<u8>) {
        let (cu, cv) = (u.floor() as i64, v.floor() as i64);
        for dv in -radius..=radius {
            for du in -radius..=radius {
                if du * du + dv * dv > radius * radius + radius {
                    continue;
                }
                let (x, y) = (cu + du, cv + dv);
                let n = GRASP_TILE_PX as f64;
                if (x as f64) >= self.x0
                    && (y as f64) >= self.y0
                    && (x as f64) < self.x0 + n
                    && (y as f64) < self.y0 + n
                {
                    self.img.put_pixel(x as u32, y as u32, c);
                }
            }
        }
    }

    fn line(&mut self, a: (f64, f64), b: (f64, f64), radius: i64, c: image::Rgb<u8>) {
        let steps = ((b.0 - a.0).abs().max((b.1 - a.1).abs()).ceil() as usize).clamp(1, 4 * GRASP_TILE_PX as usize);
        for s in 0..=steps {
            let t = s as f64 / steps as f64;
            self.dot(a.0 + (b.0 - a.0) * t, a.1 + (b.1 - a.1) * t, radius, c);
        }
    }

    /// `text` in the 5×7 font at `scale`, its top left at (u, v), with a
    /// dark outline so it reads on the part and on the background.
    fn text(&mut self, u: f64, v: f64, text: &str, scale: i64, c: image::Rgb<u8>) {
        for pass in 0..2 {
            for (i, ch) in text.chars().enumerate() {
                let rows = glyph(ch);
                for (r, bits) in rows.iter().enumerate() {
                    for col in 0..5 {
                        if bits & (0b10000 >> col) == 0 {
                            continue;
                        }
                        for sy in 0..scale {
                            for sx in 0..scale {
                                let x = u + ((i as i64 * 6 + col) * scale + sx) as f64;
                                let y = v + (r as i64 * scale + sy) as f64;
                                if pass == 0 {
                                    self.dot(x, y, 1, image::Rgb([0, 0, 0]));
                                } else {
                                    self.dot(x, y, 0, c);
                                }
                            }
                        }
                    }
                }
            }
        }
    }
}

/// 5×7 glyphs (rows top down, bit 4 = leftmost column) of the characters
/// the pictures need; others are blank.
fn glyph(c: char) -> [u8; 7] {
    match c {
        '0' => [0b01110, 0b10001, 0b10011, 0b10101, 0b11001, 0b10001, 0b01110],
        '1' => [0b00100, 0b01100, 0b00100, 0b00100, 0b00100, 0b00100, 0b01110],
        '2' => [0b01110, 0b10001, 0b00001, 0b00010, 0b00100, 0b01000, 0b11111],
        '3' => [0b11111, 0b00010, 0b00100, 0b00010, 0b00001, 0b10001, 0b01110],
        '4' => [0b00010, 0b00110, 0b01010, 0b10010, 0b11111, 0b00010, 0b00010],
        '5' => [0b11111, 0b10000, 0b11110, 0b00001, 0b00001, 0b10001, 0b01110],
        '6' => [0b00110, 0b01000, 0b10000, 0b11110, 0b10001, 0b10001, 0b01110],
        '7' => [0b11111, 0b00001, 0b00010, 0b00100, 0b01000, 0b01000, 0b01000],
        '8' => [0b01110, 0b10001, 0b10001, 0b01110, 0b10001, 0b10001, 0b01110],
        '9' => [0b01110, 0b10001, 0b10001, 0b01111, 0b00001, 0b00010, 0b01100],
        '+' => [0b00000, 0b00100, 0b00100, 0b11111, 0b00100, 0b00100, 0b00000],
        '-' => [0b00000, 0b00000, 0b00000, 0b11111, 0b00000, 0b00000, 0b00000],
        'a' => [0b00000, 0b00000, 0b01110, 0b00001, 0b01111, 0b10001, 0b01111],
        'e' => [0b00000, 0b00000, 0b01110, 0b10001, 0b11111, 0b10000, 0b01110],
        'f' => [0b00110, 0b01001, 0b01000, 0b11100, 0b01000, 0b01000, 0b01000],
        'g' => [0b00000, 0b00000, 0b01111, 0b10001, 0b01111, 0b00001, 0b01110],
        'i' => [0b00100, 0b00000, 0b01100, 0b00100, 0b00100, 0b00100, 0b01110],
        'm' => [0b00000, 0b00000, 0b11010, 0b10101, 0b10101, 0b10001, 0b10001],
        'o' => [0b00000, 0b00000, 0b01110, 0b10001, 0b10001, 0b10001, 0b01110],
        'p' => [0b00000, 0b00000, 0b11110, 0b10001, 0b11110, 0b10000, 0b10000],
        'r' => [0b00000, 0b00000, 0b10110, 0b11001, 0b10000, 0b10000, 0b10000],
        's' => [0b00000, 0b00000, 0b01111, 0b10000, 0b01110, 0b00001, 0b11110],
        'v' => [0b00000, 0b00000, 0b10001, 0b10001, 0b10001, 0b01010, 0b00100],
        'w' => [0b00000, 0b00000, 0b10001, 0b10001, 0b10101, 0b10101, 0b01010],
        'x' => [0b00000, 0b00000, 0b10001, 0b01010, 0b00100, 0b01010, 0b10001],
        'y' => [0b00000, 0b00000, 0b10001, 0b01010, 0b00100, 0b00100, 0b01000],
        'z' => [0b00000, 0b00000, 0b11111, 0b00010, 0b00100, 0b01000, 0b11111],
        _ => [0; 7],
    }
}

/// The part from the six axis views (+x, −x, +y, −y, +z, −z; a 3 × 2 grid
/// of [`GRASP_TILE_PX`] tiles, each labelled), orthographic and shaded,
/// with every grasp that comes from the viewer (its approach within 60° of
/// the viewing direction) and whose TCP is not hidden behind the part:
/// a suction cup as the circle of its radius, a parallel jaw as its two
/// fingers' marks at ±opening/2 along the gripper's x; coloured green
/// (priority 1) to orange (the last priority), numbered 1, 2, … in the
/// order of `grasps`.
pub fn grasp_views(mesh: &TriMesh, gripper: &Gripper, grasps: &[Grasp]) -> image::RgbImage {
    let mut img = image::RgbImage::from_pixel(3 * GRASP_TILE_PX, 2 * GRASP_TILE_PX, image::Rgb(BACKGROUND));
    let proj = Projection::fitting(mesh);
    let tolerance = HIDDEN_TOLERANCE_FRAC * mesh.diameter();
    let lo = grasps.iter().map(|g| g.priority).min().unwrap_or(1);
    let hi = grasps.iter().map(|g| g.priority).max().unwrap_or(1);
    // Least preferred first, so priority 1 ends on top.
    let mut order: Vec<usize> = (0..grasps.len()).collect();
    order.sort_by_key(|&i| std::cmp::Reverse((grasps[i].priority, i)));
    let min_cos = MAX_VIEW_ANGLE_DEG.to_radians().cos();
    for (k, view) in axis_views().iter().enumerate() {
        let depth = shade_tile(&mut img, mesh, &proj, k, view);
        let (ox, oy) = tile_origin(k);
        let mut pen = Pen { img: &mut img, x0: ox as f64, y0: oy as f64 };
        let visible = |p: &Point3<f64>| {
            let (u, v, z) = proj.project(k, view, p);
            depth.at(u, v).is_none_or(|front| z >= front - tolerance)
        };
        for &i in &order {
            let g = &grasps[i];
            if g.approach_in_model().dot(&-view.toward) <= min_cos {
                continue;
            }
            let colour = priority_colour(g.priority, lo, hi);
            let tcp = Point3::from(g.model_from_grasp.translation.vector);
            let gx = g.model_from_grasp.rotation * Vector3::x();
            let gy = g.model_from_grasp.rotation * Vector3::y();
            let at = |p: Point3<f64>| {
                let (u, v, _) = proj.project(k, view, &p);
                (u, v)
            };
            let (u, v) = at(tcp);
            let reach_px = match gripper.shape {
                GripperShape::Suction { radius_m, .. } => {
                    if !visible(&tcp) {
                        continue;
                    }
                    let rim: Vec<(f64, f64)> = (0..=64)
                        .map(|s| {
                            let t = std::f64::consts::TAU * s as f64 / 64.0;
                            at(tcp + radius_m * (t.cos() * gx + t.sin() * gy))
                        })
                        .collect();
                    for w in rim.windows(2) {
                        pen.line(w[0], w[1], 1, colour);
                    }
                    pen.dot(u, v, 1, colour);
                    radius_m * proj.px_per_m
                }
                GripperShape::ParallelJaw { max_opening_m, finger_m, .. } => {
                    let half = g.opening_m.unwrap_or(max_opening_m).min(max_opening_m) / 2.0;
                    let fingers = [tcp + half * gx, tcp - half * gx];
                    if !visible(&tcp) && !fingers.iter().any(&visible) {
                        continue;
                    }
                    // Marks at least 10 px long, whatever the finger width.
                    let half_width = (finger_m[1] / 2.0).max(5.0 / proj.px_per_m);
                    for f in fingers {
                        pen.line(at(f - half_width * gy), at(f + half_width * gy), 1, colour);
                    }
                    pen.line(at(fingers[0]), at(fingers[1]), 0, colour);
                    pen.dot(u, v, 1, colour);
                    // The number beside the TCP, not out at a finger.
                    3.0
                }
            };
            let off = reach_px * std::f64::consts::FRAC_1_SQRT_2 + 2.0;
            pen.text(u + off, v - off - 7.0, &(i + 1).to_string(), 1, colour);
        }
        pen.text(ox as f64 + 8.0, oy as f64 + 6.0, view.label, 2, image::Rgb([235, 235, 235]));
        // Tile borders.
        for t in 0..GRASP_TILE_PX {
            for (x, y) in [(ox + t, oy), (ox, oy + t)] {
                img.put_pixel(x, y, image::Rgb([70, 72, 84]));
            }
        }
    }
    img
}

#[cfg(test)]
mod tests {
    use super::*;

    /// 60 × 40 × 20 mm about the origin.
    fn block() -> TriMesh {
        TriMesh::cuboid(Point3::new(-0.03, -0.02, -0.01), Point3::new(0.03, 0.02, 0.01))
    }

    fn grasp(name: &str, gripper: &str, at: [f64; 3], approach: [f64; 3], priority: u32) -> Grasp {
        Grasp::from_approach(
            name,
            gripper,
            Point3::from(at),
            Vector3::from(approach),
            Some(Vector3::x()),
            priority,
            None,
        )
        .expect("grasp")
    }

    /// Pixel position of model point `p` in view `k`.
    fn pixel(mesh: &TriMesh, k: usize, p: [f64; 3]) -> (f64, f64) {
        let (u, v, _) = Projection::fitting(mesh).project(k, &axis_views()[k], &Point3::from(p));
        (u, v)
    }

    fn is_grasp_colour(p: &image::Rgb<u8>) -> bool {
        let [r, g, b] = p.0;
        r.max(g).max(b) - r.min(g).min(b) > 80
    }

    /// Grasp-coloured pixels of tile `k` within `radius` px of (u, v)
    /// (anywhere in the tile for an infinite radius).
    fn grasp_pixels(img: &image::RgbImage, k: usize, (u, v): (f64, f64), radius: f64) -> usize {
        let (ox, oy) = tile_origin(k);
        let mut n = 0;
        for y in oy..oy + GRASP_TILE_PX {
            for x in ox..ox + GRASP_TILE_PX {
                let d = ((x as f64 + 0.5 - u).powi(2) + (y as f64 + 0.5 - v).powi(2)).sqrt();
                if d <= radius && is_grasp_colour(img.get_pixel(x, y)) {
                    n += 1;
                }
            }
        }
        n
    }

    const TOP: usize = 4;
    const BOTTOM: usize = 5;

    #[test]
    fn a_cup_on_the_top_face_shows_from_above_only() {
        let mesh = block();
        let cup = Gripper::try_suction("suction", 0.005, 0.1).expect("cup");
        let tcp = [0.01, 0.005, 0.01];
        let img = grasp_views(&mesh, &cup, &[grasp("top", "suction", tcp, [0.0, 0.0, -1.0], 1)]);
        assert_eq!(img.dimensions(), (3 * GRASP_TILE_PX, 2 * GRASP_TILE_PX));

        // The cup's circle (radius 5 mm) around the projected TCP, green.
        let px_per_m = Projection::fitting(&mesh).px_per_m;
        let centre = pixel(&mesh, TOP, tcp);
        let near = grasp_pixels(&img, TOP, centre, 0.005 * px_per_m + 3.0);
        assert!(near > 50, "{near} grasp pixels around the TCP");
        let rim = img.get_pixel((centre.0 + 0.005 * px_per_m) as u32, centre.1 as u32);
        assert!(is_grasp_colour(rim) && rim.0[1] > rim.0[0], "rim pixel {rim:?} is not green");
        // Nothing else coloured in that tile but the grasp's number beside
        // it, nothing at all in the others
        // (from below and from the sides the cup does not come from the viewer).
        let with_number = grasp_pixels(&img, TOP, centre, 0.005 * px_per_m + 20.0);
        assert_eq!(grasp_pixels(&img, TOP, centre, f64::INFINITY), with_number);
        for k in [0, 1, 2, 3, BOTTOM] {
            assert_eq!(grasp_pixels(&img, k, (0.0, 0.0), f64::INFINITY), 0, "{}", axis_views()[k].label);
        }

        // The part is shaded gray where it is, the background elsewhere; the
        // face towards the viewer is bright.
        for (k, p) in
            [(TOP, [-0.02, -0.01, 0.01]), (BOTTOM, [0.0, 0.0, -0.01]), (0, [0.03, 0.0, 0.0]), (3, [0.0, -0.02, 0.0])]
        {
            let (u, v) = pixel(&mesh, k, p);
            let c = img.get_pixel(u as u32, v as u32).0;
            assert!(c[0] == c[1] && c[1] == c[2] && c[0] >= 180, "{}: part pixel {c:?}", axis_views()[k].label);
        }
        let (u, v) = pixel(&mesh, TOP, [0.036, 0.0, 0.01]);
        assert_eq!(img.get_pixel(u as u32, v as u32).0, BACKGROUND);

        // Every tile is labelled (light text in its top band).
        for k in 0..6 {
            let (ox, oy) = tile_origin(k);
            let light = (oy..oy + LABEL_BAND_PX)
                .flat_map(|y| (ox..ox + GRASP_TILE_PX).map(move |x| (x, y)))
                .filter(|&(x, y)| img.get_pixel(x, y).0.iter().all(|&c| c > 200))
                .count();
            assert!(light > 100, "{}: {light} label pixels", axis_views()[k].label);
        }
    }

    #[test]
    fn hidden_grasps_are_not_drawn() {
        let mesh = block();
        let cup = Gripper::try_suction("suction", 0.005, 0.1).expect("cup");
        // Inside the block, approaching from above: the top face hides it.
        let inside = grasp("inside", "suction", [0.0, 0.0, 0.0], [0.0, 0.0, -1.0], 1);
        // On the bottom face, approaching from below: seen from −z only.
        let bottom = grasp("bottom", "suction", [-0.01, 0.0, -0.01], [0.0, 0.0, 1.0], 2);
        let img = grasp_views(&mesh, &cup, &[inside, bottom]);
        assert_eq!(grasp_pixels(&img, TOP, (0.0, 0.0), f64::INFINITY), 0);
        let below = pixel(&mesh, BOTTOM, [-0.01, 0.0, -0.01]);
        let px_per_m = Projection::fitting(&mesh).px_per_m;
        assert!(grasp_pixels(&img, BOTTOM, below, 0.005 * px_per_m + 3.0) > 50);
        // The only drawn grasp is the last priority: orange.
        let rim = img.get_pixel((below.0 + 0.005 * px_per_m) as u32, below.1 as u32);
        assert!(rim.0[0] > rim.0[1] && rim.0[1] > rim.0[2], "rim pixel {rim:?} is not orange");
    }

    #[test]
    fn jaw_fingers_are_marked_at_half_the_opening() {
        let mesh = block();
        let jaw = Gripper::try_parallel_jaw("jaw", 0.08, [0.01, 0.02, 0.04], [0.1, 0.04, 0.03]).expect("jaw");
        // The TCP inside the block, the fingers beside it (opening 70 mm).
        let mut g = grasp("across", "jaw", [0.0, 0.0, 0.0], [0.0, 0.0, -1.0], 1);
        g.opening_m = Some(0.07);
        let img = grasp_views(&mesh, &jaw, &[g]);
        for x in [-0.035, 0.035] {
            let at = pixel(&mesh, TOP, [x, 0.0, 0.0]);
            assert!(grasp_pixels(&img, TOP, at, 3.0) > 5, "no finger mark at x = {x}");
            let beside = pixel(&mesh, TOP, [x, 0.015, 0.0]);
            assert!(grasp_pixels(&img, TOP, beside, 2.0) == 0, "finger mark longer than the finger");
        }
        assert_eq!(grasp_pixels(&img, BOTTOM, (0.0, 0.0), f64::INFINITY), 0);
    }
}
