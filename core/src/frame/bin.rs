//! Picking-box-aware detection, step one: find the bin and keep only what is
//! inside it.
//!
//! ZeroBP's first stage localises the box before looking for parts, because
//! bin walls and the table are the largest, most part-like structures in the
//! frame. With a calibrated bin box (its pose in the camera and its inner
//! size) the ROI is exact; without one, the bin floor is found as the
//! farthest plane facing the camera in the centre of the image (where the
//! bin is and the table is not) that has support, levelled by its own
//! surface normals; the inner rectangle is the visible floor's outline,
//! turned to the walls and moved out to them where parts hide the floor in
//! front of a wall; the walls are cut away by a margin. A bin whose floor
//! cannot be seen at all is an explicit error, not a guess.

use nalgebra::{Point3, Rotation3, UnitQuaternion, Vector2, Vector3};
use serde::{Deserialize, Serialize};
use thiserror::Error;

use crate::frame::depth::DepthFrame;
use crate::geometry::plane::{PlaneError, RansacParams, ransac_plane};
use crate::geometry::transform::Rigid3;

/// A bin box: `camera_from_bin` (origin at the inner floor centre, z up into
/// the bin's open side) and the inner size, metres.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct BinBox {
    pub camera_from_bin: Rigid3,
    pub inner_m: [f64; 3],
}

/// How to find the bin.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub enum BinPrior {
    /// Calibrated at installation: trust it.
    Calibrated(BinBox),
    /// Configured for a fixed cell: used as calibrated, but every frame's
    /// floor and walls are checked against it first ([`check_bin`]); a
    /// frame whose surfaces lie more than `tolerance_m` behind where the
    /// box puts them (a moved or missing bin) is
    /// [`BinError::NotWhereConfigured`].
    Configured { bin: BinBox, tolerance_m: f64 },
    /// Detect the floor and inner rectangle in every frame.
    Detect,
}

/// Settings of bin localisation.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct BinParams {
    /// Floor normals may tilt this much from the optical axis.
    pub max_floor_tilt_deg: f64,
    pub ransac_iterations: usize,
    /// Floor inlier distance.
    pub floor_threshold_m: f64,
    /// Planes with more than 10 % of their points in the outer
    /// (1 − centre_window)/8 of the image are the table, not the floor.
    pub centre_window: f64,
    /// Points closer than this to a wall are dropped (wall surface, noise).
    pub wall_margin_m: f64,
    /// Points less than this above the floor are floor.
    pub floor_clearance_m: f64,
    /// Pixel stride when sampling points for the floor fit.
    pub stride: u32,
    pub seed: u64,
    /// A detected bin's walls are kept this much taller, and this much
    /// further in, for the grasp checks ([`BinDetection::grasp_box`]).
    pub detected_wall_margin_m: f64,
}

impl Default for BinParams {
    fn default() -> Self {
        Self {
            max_floor_tilt_deg: 25.0,
            ransac_iterations: 300,
            floor_threshold_m: 0.003,
            centre_window: 0.6,
            wall_margin_m: 0.008,
            floor_clearance_m: 0.004,
            stride: 4,
            seed: 0xb1a,
            detected_wall_margin_m: 0.005,
        }
    }
}

/// Why the bin was not found.
#[derive(Debug, Error, Clone, PartialEq)]
pub enum BinError {
    #[error("no bin floor visible: {0} (configure the calibrated bin box if the bin is often full)")]
    NoFloor(PlaneError),
    #[error("the visible floor covers only {found} sampled points, at least {required} needed to outline the bin")]
    FloorTooSmall { found: usize, required: usize },
    #[error("the bin is not where [bin.box] puts it: {0}")]
    NotWhereConfigured(BinCheck),
}

/// One of the configured box's inner surfaces, as [`check_bin`] saw it.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
pub struct SurfaceCheck {
    /// Sampled pixels whose measured point lies on the surface (within the
    /// tolerance).
    pub on: usize,
    /// Sampled pixels that see past it: the surface is not there.
    pub behind: usize,
}

impl SurfaceCheck {
    fn decided(&self) -> usize {
        self.on + self.behind
    }
    fn behind_share(&self) -> f64 {
        self.behind as f64 / self.decided().max(1) as f64
    }
}

/// The frame's floor and walls against a configured box: the floor and
/// the walls at −x, +x, −y, +y of the bin frame.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct BinCheck {
    pub floor: SurfaceCheck,
    pub walls: [SurfaceCheck; 4],
    pub tolerance_m: f64,
    /// Where the box is not in place: the shift in its own floor plane (x,
    /// y of the bin frame, metres) that puts it in place, when one within
    /// [`SHIFT_SEARCH_M`] does.
    pub shift_m: Option<[f64; 2]>,
}

/// A surface needs this many decided samples to be judged.
const MIN_DECIDED: usize = 20;
/// A surface with more than this share of its decided samples behind it
/// is not where configured (in place, only noise and dropouts see past it).
const MAX_BEHIND: f64 = 0.2;
/// How far a moved bin is looked for, in its floor plane.
pub const SHIFT_SEARCH_M: f64 = 0.06;

impl BinCheck {
    /// The check of per-surface `counts` (floor, walls −x, +x, −y, +y),
    /// before any shift is looked for.
    fn of(counts: [SurfaceCheck; 5], tolerance_m: f64) -> Self {
        let [floor, walls @ ..] = counts;
        Self { floor, walls, tolerance_m, shift_m: None }
    }

    const NAMES: [&'static str; 5] = ["floor", "wall -x", "wall +x", "wall -y", "wall +y"];

    fn surfaces(&self) -> [&SurfaceCheck; 5] {
        [&self.floor, &self.walls[0], &self.walls[1], &self.walls[2], &self.walls[3]]
    }

    /// Whether the bin is where configured: none of the surfaces seen well
    /// enough to judge is missing. A frame that shows none of them (a bin
    /// filled over its walls, or covered) cannot be judged and passes: its
    /// parts are looked for in the configured box, and a cover gives no
    /// verified pose.
    pub fn in_place(&self) -> bool {
        self.surfaces().iter().filter(|s| s.decided() >= MIN_DECIDED).all(|s| s.behind_share() <= MAX_BEHIND)
    }

    /// Surfaces seen well enough to judge (0: the frame could not be
    /// checked against the box).
    pub fn judged(&self) -> usize {
        self.surfaces().iter().filter(|s| s.decided() >= MIN_DECIDED).count()
    }

    /// How far the bin moved in its floor plane, metres, when a shift
    /// within [`SHIFT_SEARCH_M`] puts it back in place.
    pub fn moved_m(&self) -> Option<f64> {
        self.shift_m.map(|[x, y]| x.hypot(y))
    }
}

impl std::fmt::Display for BinCheck {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        if self.judged() == 0 {
            return write!(f, "none of its inner surfaces in view where configured (filled over or covered)");
        }
        match self.shift_m {
            Some([x, y]) => write!(
                f,
                "moved about {:.0} mm (x {:+.0} mm, y {:+.0} mm in the bin frame); ",
                x.hypot(y) * 1e3,
                x * 1e3,
                y * 1e3
            )?,
            None => write!(
                f,
                "not found within {:.0} mm of where configured (gone, moved farther or tilted); ",
                SHIFT_SEARCH_M * 1e3
            )?,
        }
        let parts: Vec<String> = Self::NAMES
            .into_iter()
            .zip(self.surfaces())
            .filter(|(_, s)| s.decided() >= MIN_DECIDED)
            .map(|(n, s)| format!("{n} {:.0} % missing", 100.0 * s.behind_share()))
            .collect();
        write!(f, "{}", parts.join(", "))
    }
}

/// Checks a configured bin box against the frame: each sampled pixel's
/// ray is followed into the box through its open top to the first inner
/// surface it meets (floor or wall, away from the corners and edges); the
/// measured point is on that surface (within `tolerance_m`), behind it
/// (the surface is not there: the bin moved or is gone) or in front of it
/// (a part, undecided). A box that is not in place is searched for in its
/// floor plane (within [`SHIFT_SEARCH_M`]) to say how far it moved.
pub fn check_bin(frame: &DepthFrame, bin: &BinBox, tolerance_m: f64, params: &BinParams) -> BinCheck {
    // Twice as dense as the floor fit: the walls are seen edge-on.
    let stride = (params.stride / 2).max(1) as usize;
    let mut points = Vec::new();
    for v in (0..frame.height()).step_by(stride) {
        for u in (0..frame.width()).step_by(stride) {
            points.extend(frame.point(u, v));
        }
    }
    let edge = tolerance_m.max(params.wall_margin_m);
    let (counts, _) = surface_counts(&points, bin, tolerance_m, edge);
    let mut check = BinCheck::of(counts, tolerance_m);
    if check.in_place() {
        return check;
    }
    // Coarse to fine over shifts in the floor plane, on a quarter of the
    // samples: the shift whose box the samples fit best.
    let few: Vec<Point3<f64>> = points.iter().step_by(4).copied().collect();
    let shifted = |[x, y]: [f64; 2]| BinBox {
        camera_from_bin: bin.camera_from_bin
            * Rigid3::from_parts(Vector3::new(x, y, 0.0).into(), UnitQuaternion::identity()),
        inner_m: bin.inner_m,
    };
    let score = |shift: [f64; 2]| surface_counts(&few, &shifted(shift), tolerance_m, edge).1;
    let mut best = ([0.0, 0.0], score([0.0, 0.0]));
    for (step, reach, centre) in [(0.01, SHIFT_SEARCH_M, [0.0, 0.0]), (0.002, 0.01, [f64::NAN; 2])] {
        let c = if centre[0].is_nan() { best.0 } else { centre };
        let n = (reach / step).round() as i32;
        for i in -n..=n {
            for j in -n..=n {
                let s = [c[0] + i as f64 * step, c[1] + j as f64 * step];
                let v = score(s);
                if v > best.1 {
                    best = (s, v);
                }
            }
        }
    }
    let (at, _) = surface_counts(&points, &shifted(best.0), tolerance_m, edge);
    let moved = BinCheck::of(at, tolerance_m);
    if moved.in_place() {
        check.shift_m = Some(best.0);
    }
    check
}

/// Per inner surface of `bin` (floor, walls −x, +x, −y, +y), the camera
/// points on it and behind it; rays within `edge` of an edge or corner are
/// left out. Also the fit: the points on a surface, each weighted by how
/// close (1 on it, 0 at the tolerance), less the points behind one.
fn surface_counts(points: &[Point3<f64>], bin: &BinBox, tolerance_m: f64, edge: f64) -> ([SurfaceCheck; 5], f64) {
    let bin_from_camera = bin.camera_from_bin.inverse();
    let o = bin_from_camera * Point3::origin();
    let [ix, iy, iz] = bin.inner_m;
    let (hx, hy) = (ix / 2.0, iy / 2.0);
    let mut counts = [SurfaceCheck::default(); 5];
    let mut fit = 0.0;
    if o.z <= iz {
        // The camera below the rim cannot look in through the top.
        return (counts, fit);
    }
    for p in points {
        let m = bin_from_camera * p;
        let d = m - o;
        // Down through the open top; a point over the rim is in front of
        // every inner surface.
        if d.z >= 0.0 || m.z > iz + tolerance_m {
            continue;
        }
        let top = o + d * ((iz - o.z) / d.z);
        if top.x.abs() > hx || top.y.abs() > hy {
            continue;
        }
        // The first inner surface the ray meets, where, and how far the
        // measured point lies behind it along its inward normal.
        let mut hit = (0usize, -o.z / d.z, -m.z);
        for (k, (axis, sign, half)) in
            [(0, -1.0, hx), (0, 1.0, hx), (1, -1.0, hy), (1, 1.0, hy)].into_iter().enumerate()
        {
            let dk = d[axis] * sign;
            if dk > 0.0 {
                let t = (half - o[axis] * sign) / dk;
                if t < hit.1 {
                    hit = (k + 1, t, m[axis] * sign - half);
                }
            }
        }
        let (surface, t, behind_by) = hit;
        let h = o + d * t;
        let inside = match surface {
            0 => h.x.abs() < hx - edge && h.y.abs() < hy - edge,
            1 | 2 => h.y.abs() < hy - edge && h.z > edge && h.z < iz - edge,
            _ => h.x.abs() < hx - edge && h.z > edge && h.z < iz - edge,
        };
        if !inside {
            continue;
        }
        // Perpendicular to the surface, not along the ray: the walls are
        // seen at grazing angles, where a few mm of play is many along it.
        if behind_by.abs() <= tolerance_m {
            counts[surface].on += 1;
            fit += 1.0 - behind_by.abs() / tolerance_m;
        } else if behind_by > tolerance_m {
            counts[surface].behind += 1;
            fit -= 1.0;
        }
    }
    (counts, fit)
}

/// The bin found in a frame.
#[derive(Debug, Clone, PartialEq)]
pub struct BinDetection {
    pub bin: BinBox,
    /// Per pixel: inside the bin, above the floor, away from the walls.
    pub roi: Vec<bool>,
    /// Pixels in the ROI.
    pub roi_pixels: usize,
    /// Whether the box came from calibration (true) or detection.
    pub calibrated: bool,
}

impl BinDetection {
    /// The box the grasp checks keep the gripper out of. A calibrated box
    /// as it is: the cell's judge and the daemon agree on it. A detected
    /// one stands where the depth shows it, within a millimetre or two
    /// (its wall height is found 0.5–1 mm low in most frames of the dev
    /// and val suites): its walls are `margin_m` taller and each `margin_m`
    /// further in, so that a grasp passing a wall by a hair in the measured
    /// box is not one that grazes the real wall. A detected bin whose walls
    /// showed no top keeps them without one (as tall as any gripper).
    pub fn grasp_box(&self, margin_m: f64) -> BinBox {
        if self.calibrated {
            return self.bin;
        }
        let [ix, iy, iz] = self.bin.inner_m;
        let m = margin_m.max(0.0);
        BinBox {
            camera_from_bin: self.bin.camera_from_bin,
            inner_m: [(ix - 2.0 * m).max(0.0), (iy - 2.0 * m).max(0.0), if iz > 0.0 { iz + m } else { 0.0 }],
        }
    }
}

/// Finds the bin in `frame` and the ROI of pixels that can be parts.
pub fn localize_bin(frame: &DepthFrame, prior: &BinPrior, params: &BinParams) -> Result<BinDetection, BinError> {
    let (bin, calibrated) = match prior {
        BinPrior::Calibrated(b) => (*b, true),
        BinPrior::Configured { bin, tolerance_m } => {
            let check = check_bin(frame, bin, *tolerance_m, params);
            if !check.in_place() {
                return Err(BinError::NotWhereConfigured(check));
            }
            (*bin, true)
        }
        BinPrior::Detect => (detect_bin(frame, params)?, false),
    };
    let bin_from_camera = bin.camera_from_bin.inverse();
    let [ix, iy, iz] = bin.inner_m;
    let (hx, hy) = (ix / 2.0 - params.wall_margin_m, iy / 2.0 - params.wall_margin_m);
    let top = if iz > 0.0 { iz + 0.5 } else { f64::INFINITY };
    let mut roi = vec![false; frame.depth_m().len()];
    let mut roi_pixels = 0;
    for (i, r) in roi.iter_mut().enumerate() {
        let Some(p) = frame.point_at(i) else { continue };
        let q = bin_from_camera * p;
        if q.x.abs() < hx && q.y.abs() < hy && q.z > params.floor_clearance_m && q.z < top {
            *r = true;
            roi_pixels += 1;
        }
    }
    Ok(BinDetection { bin, roi, roi_pixels, calibrated })
}

/// The points detection samples (every `stride` pixels), their pixels, and
/// whether each lies in the image's outer band (where the table is).
struct Samples {
    points: Vec<Point3<f64>>,
    pixels: Vec<(u32, u32)>,
    at_border: Vec<bool>,
}

impl Samples {
    fn of(frame: &DepthFrame, params: &BinParams) -> Samples {
        let (w, h) = (frame.width(), frame.height());
        let stride = params.stride.max(1) as usize;
        let band = |n: u32| ((1.0 - params.centre_window) / 2.0 * n as f64).max(1.0) as u32;
        let (bu, bv) = (band(w) / 4 + 1, band(h) / 4 + 1);
        let mut s = Samples { points: Vec::new(), pixels: Vec::new(), at_border: Vec::new() };
        for v in (0..h).step_by(stride) {
            for u in (0..w).step_by(stride) {
                if let Some(p) = frame.point(u, v) {
                    s.points.push(p);
                    s.pixels.push((u, v));
                    s.at_border.push(u < bu || v < bv || u + bu >= w || v + bv >= h);
                }
            }
        }
        s
    }
}

fn detect_bin(frame: &DepthFrame, params: &BinParams) -> Result<BinBox, BinError> {
    let samples = Samples::of(frame, params);
    let (points, at_border) = (&samples.points, &samples.at_border);
    let ransac = RansacParams {
        iterations: params.ransac_iterations,
        threshold_m: params.floor_threshold_m,
        min_inliers: 30,
        max_tilt_rad: params.max_floor_tilt_deg.to_radians(),
        seed: params.seed,
    };
    // Up to six planes facing the camera, peeled off one after the other:
    // typically the table around the bin, the bin floor, the rim and the
    // tops of flat parts. The table is the one that reaches the image
    // border; the floor is the farthest of the others with real support,
    // or a plane farther still behind which nothing is seen (below).
    let mut remaining: Vec<usize> = (0..points.len()).collect();
    let mut candidates: Vec<(crate::geometry::plane::Plane, usize, f64)> = Vec::new();
    let mut first_error = None;
    for _ in 0..6 {
        let subset: Vec<Point3<f64>> = remaining.iter().map(|&i| points[i]).collect();
        // Table, floor and rim are parallel: after the best-supported plane
        // the others are searched parallel to it, so that a plane slanted
        // through the floor on one side and the table on the other (20 mm
        // apart, both within the inlier distance somewhere) cannot win.
        let found = match candidates.first() {
            Some(first) => parallel_plane(&subset, &first.0.normal, params.floor_threshold_m, ransac.min_inliers),
            None => ransac_plane(&subset, Some(&Vector3::z()), &ransac),
        };
        match found {
            Ok((plane, inliers)) => {
                let border = inliers.iter().filter(|&&k| at_border[remaining[k]]).count() as f64 / inliers.len() as f64;
                candidates.push((plane.facing(&Point3::origin()), inliers.len(), border));
                let taken: std::collections::HashSet<usize> = inliers.iter().map(|&k| remaining[k]).collect();
                remaining.retain(|i| !taken.contains(i));
            }
            Err(e) => {
                first_error.get_or_insert(e);
                break;
            }
        }
    }
    let inner: Vec<&(crate::geometry::plane::Plane, usize, f64)> = candidates.iter().filter(|c| c.2 < 0.1).collect();
    let best_support = inner.iter().map(|c| c.1).max().unwrap_or(0);
    let floor = inner
        .iter()
        .filter(|c| c.1 * 4 >= best_support)
        .max_by(|a, b| a.0.offset.abs().total_cmp(&b.0.offset.abs()))
        .map(|c| c.0);
    // A pile up to the rim hides most of the floor: the planes of its top
    // layer can outnumber the floor's gaps many times over, but nothing is
    // seen behind the floor. The farthest plane with support (and not the
    // table, which reaches the border) is the floor.
    let normal = candidates.first().map(|c| c.0.normal);
    let deep = normal.and_then(|n| deepest_plane(points, at_border, &n, params.floor_threshold_m, ransac.min_inliers));
    let floor = match (floor, deep) {
        (Some(f), Some(d)) if d.offset < f.offset - 2.0 * params.floor_threshold_m => Some(d),
        (None, Some(d)) => Some(d),
        (f, _) => f,
    };
    let Some(floor) = floor else {
        return Err(BinError::NoFloor(first_error.unwrap_or(PlaneError::NoConsensus {
            best: 0,
            required: 30,
            threshold_m: params.floor_threshold_m,
        })));
    };
    let floor = level_floor(frame, &samples, floor, params.floor_threshold_m, ransac.min_inliers);
    finish_detection(frame, floor, params)
}

/// The plane with normal `normal` holding the most `points` within
/// `threshold_m`: a one-dimensional search over the points' heights along
/// the normal. The offset is the median height of the inliers.
fn parallel_plane(
    points: &[Point3<f64>],
    normal: &Vector3<f64>,
    threshold_m: f64,
    min_inliers: usize,
) -> Result<(crate::geometry::plane::Plane, Vec<usize>), PlaneError> {
    let mut heights: Vec<(f64, usize)> = points.iter().enumerate().map(|(i, p)| (normal.dot(&p.coords), i)).collect();
    heights.sort_by(|a, b| a.0.total_cmp(&b.0));
    let (mut best, mut lo) = ((0usize, 0usize), 0usize);
    for hi in 0..heights.len() {
        while heights[hi].0 - heights[lo].0 > 2.0 * threshold_m {
            lo += 1;
        }
        if hi + 1 - lo > best.1 - best.0 {
            best = (lo, hi + 1);
        }
    }
    let window = &heights[best.0..best.1];
    if window.len() < min_inliers.max(3) {
        return Err(PlaneError::NoConsensus { best: window.len(), required: min_inliers.max(3), threshold_m });
    }
    let offset = window[window.len() / 2].0;
    let inliers = heights.iter().filter(|h| (h.0 - offset).abs() <= threshold_m).map(|h| h.1).collect();
    Ok((crate::geometry::plane::Plane { normal: *normal, offset }, inliers))
}

/// The farthest plane along `normal` (facing the camera) that holds at
/// least `min_support` points within `threshold_m`, fewer than a tenth of
/// them at the image border: the bin's floor, whatever covers it.
fn deepest_plane(
    points: &[Point3<f64>],
    at_border: &[bool],
    normal: &Vector3<f64>,
    threshold_m: f64,
    min_support: usize,
) -> Option<crate::geometry::plane::Plane> {
    // Heights along the normal: the farther from the camera, the lower.
    let mut heights: Vec<(f64, bool)> =
        points.iter().zip(at_border).map(|(p, &b)| (normal.dot(&p.coords), b)).collect();
    heights.sort_by(|a, b| a.0.total_cmp(&b.0));
    let (mut hi, mut border) = (0usize, 0usize);
    let mut best: Option<(usize, usize)> = None;
    for lo in 0..heights.len() {
        while hi < heights.len() && heights[hi].0 - heights[lo].0 <= 2.0 * threshold_m {
            border += heights[hi].1 as usize;
            hi += 1;
        }
        let n = hi - lo;
        let qualifies = n >= min_support.max(3) && border * 10 < n;
        match best {
            // Past the first qualifying window's reach: done.
            Some((blo, _)) if heights[lo].0 - heights[blo].0 > 2.0 * threshold_m => break,
            Some((_, bn)) if qualifies && n > bn => best = Some((lo, n)),
            None if qualifies => best = Some((lo, n)),
            _ => {}
        }
        border -= heights[lo].1 as usize;
    }
    let (lo, n) = best?;
    let offset = heights[lo + n / 2].0;
    Some(crate::geometry::plane::Plane { normal: *normal, offset })
}

/// The floor levelled by its own surface. Every plane is searched along
/// the normal of the best-supported one, and a plane slanted through the
/// table on one side and the floor on the other can be that one: its
/// inliers are a strip of each, and no plane fitted to them tells the slant.
/// Their surface normals do: the floor's and the table's face straight up.
/// Where the mean surface normal of the floor's inliers turns more than 1°
/// from the plane's, the floor is searched again along it (at most three
/// times); a floor whose surface agrees is returned as it is.
fn level_floor(
    frame: &DepthFrame,
    samples: &Samples,
    mut floor: crate::geometry::plane::Plane,
    threshold_m: f64,
    min_support: usize,
) -> crate::geometry::plane::Plane {
    // Normals over ±4 pixels: a few degrees of noise each, averaged over
    // hundreds of pixels or more.
    const STEP: u32 = 4;
    let agree = 1f64.to_radians().cos();
    let window = 20f64.to_radians().cos();
    for _ in 0..3 {
        let mut sum = Vector3::zeros();
        let mut n = 0usize;
        for (p, &(u, v)) in samples.points.iter().zip(&samples.pixels) {
            if floor.signed_distance(p).abs() > threshold_m {
                continue;
            }
            if let Some(m) = frame.normal(u, v, STEP).filter(|m| m.dot(&floor.normal) >= window) {
                sum += m;
                n += 1;
            }
        }
        let Some(surface) = sum.try_normalize(1e-12).filter(|_| n >= min_support) else { break };
        if surface.dot(&floor.normal) >= agree {
            break;
        }
        match deepest_plane(&samples.points, &samples.at_border, &surface, threshold_m, min_support) {
            Some(d) => floor = d,
            None => break,
        }
    }
    floor
}

/// From the floor plane, the bin frame and inner rectangle: all floor-plane
/// points of the frame are collected, and the minimum-area rectangle around
/// them is the inner floor.
fn finish_detection(
    frame: &DepthFrame,
    floor: crate::geometry::plane::Plane,
    params: &BinParams,
) -> Result<BinBox, BinError> {
    let floor = floor.facing(&Point3::origin());
    let z_axis = floor.normal; // towards the camera: up out of the bin
    let mut pts = Vec::new();
    let s = params.stride.max(1);
    for v in (0..frame.height()).step_by(s as usize) {
        for u in (0..frame.width()).step_by(s as usize) {
            if let Some(p) = frame.point(u, v).filter(|p| floor.signed_distance(p).abs() <= params.floor_threshold_m) {
                pts.push(p);
            }
        }
    }
    if pts.len() < 30 {
        return Err(BinError::FloorTooSmall { found: pts.len(), required: 30 });
    }
    // In-plane axes: any orthonormal pair, then the rectangle angle.
    let x0 = z_axis.cross(&Vector3::y()).try_normalize(1e-9).unwrap_or_else(|| z_axis.cross(&Vector3::x()).normalize());
    let y0 = z_axis.cross(&x0);
    let origin = Point3::from(z_axis * floor.offset);
    let flat: Vec<Vector2<f64>> =
        pts.iter().map(|p| Vector2::new((p - origin).dot(&x0), (p - origin).dot(&y0))).collect();
    let angle = wall_angle(frame, &floor, &x0, &y0, params).unwrap_or_else(|| min_area_rectangle(&flat).0);
    // Robust extent along the rectangle's axes: stray floor-height points
    // (noise at the foot of a wall, a flying pixel) must not widen the bin.
    let (ca, sa) = (angle.cos(), angle.sin());
    let mut xs: Vec<f64> = flat.iter().map(|p| ca * p.x + sa * p.y).collect();
    let mut ys: Vec<f64> = flat.iter().map(|p| -sa * p.x + ca * p.y).collect();
    xs.sort_by(f64::total_cmp);
    ys.sort_by(f64::total_cmp);
    let q = |v: &[f64], f: f64| v[((v.len() - 1) as f64 * f).round() as usize];
    let (min, max) = (Vector2::new(q(&xs, 0.005), q(&ys, 0.005)), Vector2::new(q(&xs, 0.995), q(&ys, 0.995)));
    let (c, sn) = (angle.cos(), angle.sin());
    let x_axis = x0 * c + y0 * sn;
    let y_axis = z_axis.cross(&x_axis);
    // Samples are `stride` pixels apart: the true edge lies up to one
    // spacing beyond the outermost sample, half a spacing on average.
    let spacing = s as f64 * floor.offset.abs() / frame.intrinsics.fx;
    let upright: Vec<(Point3<f64>, Vector3<f64>)> = upright_points(frame, &floor, params, 4).collect();
    let axes = [&x_axis, &y_axis];
    let (min, max) = walls_beyond(&upright, &origin, axes, (min, max), 0.25 * spacing);
    let centre2 = (min + max) / 2.0;
    let centre = origin + x_axis * centre2.x + y_axis * centre2.y;
    let rot = Rotation3::from_basis_unchecked(&[x_axis, y_axis, z_axis]);
    let camera_from_bin = Rigid3::from_parts(centre.coords.into(), UnitQuaternion::from_rotation_matrix(&rot));
    let size = max - min + Vector2::repeat(0.5 * spacing);
    let half = Vector2::repeat(0.25 * spacing);
    let height = rim_height(&upright, &floor, &origin, axes, (min - half, max + half));
    Ok(BinBox { camera_from_bin, inner_m: [size.x, size.y, height] })
}

/// The sides of the rectangle `min`–`max` (along `axes` from `origin`)
/// whose inner face an upright point with normal `n` could be part of,
/// with how far beyond that side it lies (negative: inside): beyond the
/// max side facing back in (−axis), beyond the min side facing +axis.
/// Sides are numbered [x−, x+, y−, y+].
fn facing_sides<'a>(
    p: &'a Point3<f64>,
    n: &'a Vector3<f64>,
    origin: &'a Point3<f64>,
    axes: [&'a Vector3<f64>; 2],
    (min, max): (&'a Vector2<f64>, &'a Vector2<f64>),
) -> impl Iterator<Item = (usize, f64)> + 'a {
    axes.into_iter().enumerate().filter_map(move |(k, axis)| {
        let (along, facing) = ((p - origin).dot(axis), n.dot(axis));
        if facing < -0.9 {
            Some((2 * k + 1, along - max[k]))
        } else if facing > 0.9 {
            Some((2 * k, min[k] - along))
        } else {
            None
        }
    })
}

/// The walls' height above the floor: the top of their inner faces, which
/// a camera over the bin sees down to where the pile hides them. Per side,
/// the upright points facing the centre within 8 mm of the wall's plane;
/// the 99th percentile of their heights; the highest of the sides with at
/// least 100 such points, since a gripper must clear the tallest wall.
/// 0, which the grasp checks read as walls without a top, when no side
/// shows its face.
fn rim_height(
    upright: &[(Point3<f64>, Vector3<f64>)],
    floor: &crate::geometry::plane::Plane,
    origin: &Point3<f64>,
    axes: [&Vector3<f64>; 2],
    (min, max): (Vector2<f64>, Vector2<f64>),
) -> f64 {
    const BAND_M: f64 = 0.008;
    const MIN_SUPPORT: usize = 100;
    let mut heights: [Vec<f64>; 4] = Default::default();
    for (p, n) in upright {
        for (side, off) in facing_sides(p, n, origin, axes, (&min, &max)) {
            if off.abs() <= BAND_M {
                heights[side].push(floor.signed_distance(p));
            }
        }
    }
    heights
        .iter_mut()
        .filter(|h| h.len() >= MIN_SUPPORT)
        .map(|h| {
            h.sort_by(f64::total_cmp);
            h[((h.len() - 1) as f64 * 0.99).round() as usize]
        })
        .fold(0.0, f64::max)
}

/// The floor's outline moved out to the walls where parts hide the floor in
/// front of them. Each wall's inner face is a long upright surface facing
/// the bin's centre; its points pile up at one distance along the axis it
/// faces, while the flanks of parts scatter. A side whose wall stands more
/// than 5 mm beyond the outermost floor seen is moved to the wall (less
/// `inset`, the half spacing the caller adds back); a side without clear
/// wall evidence, or whose wall agrees with the floor, keeps the floor's.
fn walls_beyond(
    upright: &[(Point3<f64>, Vector3<f64>)],
    origin: &Point3<f64>,
    axes: [&Vector3<f64>; 2],
    (mut min, mut max): (Vector2<f64>, Vector2<f64>),
    inset: f64,
) -> (Vector2<f64>, Vector2<f64>) {
    const BIN_M: f64 = 0.002;
    const REACH_M: f64 = 0.25;
    const MIN_SUPPORT: f64 = 100.0;
    // Histograms of wall candidates beyond each side: [x−, x+, y−, y+].
    let n_bins = (REACH_M / BIN_M) as usize;
    let mut votes = vec![vec![0.0f64; n_bins]; 4];
    for (p, n) in upright {
        // From 20 mm inside the floor's edge outwards.
        for (side, beyond) in facing_sides(p, n, origin, axes, (&min, &max)) {
            let b = ((beyond + 0.02) / BIN_M).floor();
            if b >= 0.0 && (b as usize) < n_bins {
                votes[side][b as usize] += 1.0;
            }
        }
    }
    for (side, hist) in votes.iter().enumerate() {
        // The strongest 3-bin window (6 mm) is the wall.
        let Some((peak, support)) =
            (1..n_bins - 1).map(|b| (b, hist[b - 1] + hist[b] + hist[b + 1])).max_by(|a, b| a.1.total_cmp(&b.1))
        else {
            continue;
        };
        if support < MIN_SUPPORT {
            continue;
        }
        let beyond = (peak as f64 + 0.5) * BIN_M - 0.02;
        if beyond <= 0.005 {
            continue;
        }
        let (k, out) = (side / 2, beyond - inset);
        if side % 2 == 1 {
            max[k] += out;
        } else {
            min[k] -= out;
        }
    }
    (min, max)
}

/// The sampled points (every `stride` pixels) standing upright on the
/// floor, with their normals over ±`step` pixels: above the floor's
/// clearance twice over, the normal within 15° of horizontal. Walls and
/// the flanks of parts.
fn upright_points<'a>(
    frame: &'a DepthFrame,
    floor: &'a crate::geometry::plane::Plane,
    params: &BinParams,
    step: u32,
) -> impl Iterator<Item = (Point3<f64>, Vector3<f64>)> + 'a {
    let s = params.stride.max(1) as usize;
    let clearance = 2.0 * params.floor_clearance_m;
    (0..frame.height()).step_by(s).flat_map(move |v| {
        (0..frame.width()).step_by(s).filter_map(move |u| {
            let p = frame.point(u, v).filter(|p| floor.signed_distance(p) > clearance)?;
            let n = frame.normal(u, v, step).filter(|n| n.dot(&floor.normal).abs() <= 0.26)?;
            Some((p, n))
        })
    })
}

/// The bin's orientation in the floor plane (angle of its x axis from `x0`
/// towards `y0`, in [0, π/2)) from its walls: surfaces standing upright on
/// the floor vote with their horizontal normal, folded modulo 90°. The
/// floor's own outline is cut up by the parts lying on it, so a rectangle
/// fitted to it can turn; four walls of a bin outvote the flanks of the
/// parts. `None` without clear wall evidence.
fn wall_angle(
    frame: &DepthFrame,
    floor: &crate::geometry::plane::Plane,
    x0: &Vector3<f64>,
    y0: &Vector3<f64>,
    params: &BinParams,
) -> Option<f64> {
    const BINS: usize = 180; // 0.5° each over 90°
    let quarter = std::f64::consts::FRAC_PI_2;
    let mut votes = vec![0.0f64; BINS];
    for (_, n) in upright_points(frame, floor, params, 2) {
        let a = n.dot(y0).atan2(n.dot(x0)).rem_euclid(quarter);
        votes[((a / quarter * BINS as f64) as usize).min(BINS - 1)] += 1.0;
    }
    let total: f64 = votes.iter().sum();
    if total < 100.0 {
        return None;
    }
    // ±2° window, circular over the 90° period.
    let window = |k: usize| (0..9).map(|d| votes[(k + BINS + d - 4) % BINS]).sum::<f64>();
    let (peak, support) = (0..BINS).map(|k| (k, window(k))).max_by(|a, b| a.1.total_cmp(&b.1)).unwrap_or((0, 0.0));
    // A clear peak: uniform votes would put 5 % of them in the window.
    if support < 0.2 * total {
        return None;
    }
    // Vote-weighted mean inside the window, unwrapped around the peak.
    let (mut sum, mut weight) = (0.0, 0.0);
    for d in 0..9 {
        let k = (peak + BINS + d - 4) % BINS;
        let offset = d as f64 - 4.0;
        sum += votes[k] * (peak as f64 + offset + 0.5);
        weight += votes[k];
    }
    Some((sum / weight / BINS as f64 * quarter).rem_euclid(quarter))
}

/// The minimum-area rectangle (angle in [0, π/2), min and max corner in the
/// rotated frame) around 2D points, by a 0.5° scan and a local refinement.
fn min_area_rectangle(points: &[Vector2<f64>]) -> (f64, Vector2<f64>, Vector2<f64>) {
    let extent = |a: f64| {
        let (c, s) = (a.cos(), a.sin());
        let mut min = Vector2::repeat(f64::INFINITY);
        let mut max = Vector2::repeat(f64::NEG_INFINITY);
        for p in points {
            let q = Vector2::new(c * p.x + s * p.y, -s * p.x + c * p.y);
            min = min.inf(&q);
            max = max.sup(&q);
        }
        (min, max)
    };
    let area = |a: f64| {
        let (min, max) = extent(a);
        (max - min).product()
    };
    let mut best = (0.0, f64::INFINITY);
    for k in 0..180 {
        let a = (k as f64 * 0.5).to_radians();
        let ar = area(a);
        if ar < best.1 {
            best = (a, ar);
        }
    }
    let mut a = best.0;
    let mut step = 0.25f64.to_radians();
    for _ in 0..12 {
        for cand in [a - step, a + step] {
            if area(cand) < area(a) {
                a = cand;
            }
        }
        step /= 2.0;
    }
    let (min, max) = extent(a);
    (a, min, max)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::camera::Intrinsics;

    /// A synthetic top-down frame, ray-cast: table at 1.02 m, bin floor at
    /// 1.0 m inside a rotated 0.3 × 0.2 m rectangle, vertical walls 1 cm thick
    /// rising to 0.85 m, and a box part 4 cm tall on the floor.
    fn frame(rot_deg: f64) -> (DepthFrame, [f64; 2]) {
        frame_with(rot_deg, false)
    }

    /// `covered`: a 3 cm slab also covers the floor where x + 2y > −0.05 m
    /// (bin coordinates), leaving a slanted strip of floor in view.
    fn frame_with(rot_deg: f64, covered: bool) -> (DepthFrame, [f64; 2]) {
        let k = Intrinsics { width: 320, height: 240, fx: 300.0, fy: 300.0, cx: 160.0, cy: 120.0 };
        let (c, s) = (rot_deg.to_radians().cos(), rot_deg.to_radians().sin());
        let mut d = vec![0f32; 320 * 240];
        for v in 0..240 {
            for u in 0..320 {
                let ray = Vector3::new((u as f64 - 160.0) / 300.0, (v as f64 - 120.0) / 300.0, 1.0);
                // Ray direction per unit depth in bin coordinates.
                let (a, b) = (c * ray.x + s * ray.y, -s * ray.x + c * ray.y);
                let inside = |z: f64, hx: f64, hy: f64| (a * z).abs() < hx && (b * z).abs() < hy;
                let z = if inside(0.96, 0.03, 0.02) {
                    0.96
                } else if covered && inside(0.97, 0.15, 0.1) && 0.97 * (a + 2.0 * b) > -0.05 {
                    0.97
                } else if inside(1.0, 0.15, 0.1) {
                    1.0
                } else if inside(0.85, 0.15, 0.1) {
                    // Through the opening onto a vertical inner wall.
                    (0.15 / a.abs()).min(0.1 / b.abs())
                } else if inside(0.85, 0.16, 0.11) {
                    0.85
                } else {
                    1.02
                };
                d[v * 320 + u] = z as f32;
            }
        }
        (DepthFrame::try_new(k, d).expect("valid"), [0.3, 0.2])
    }

    #[test]
    fn detects_a_rotated_bin_and_keeps_only_the_part() {
        for rot in [0.0, 20.0] {
            let (f, [sx, sy]) = frame(rot);
            let det = localize_bin(&f, &BinPrior::Detect, &BinParams::default()).expect("bin");
            assert!(!det.calibrated);
            let [ix, iy, _] = det.bin.inner_m;
            let (a, b) = if ix > iy { (ix, iy) } else { (iy, ix) };
            assert!((a - sx).abs() < 0.01 && (b - sy).abs() < 0.01, "inner {ix} × {iy}");
            let z = det.bin.camera_from_bin.translation.vector.z;
            assert!((z - 1.0).abs() < 0.002, "floor at {z}");
            // The ROI is the part's top: 6 × 4 cm at 0.96 m ≈ 18.75 × 12.5 px.
            let expected = (0.06 * 300.0 / 0.96) * (0.04 * 300.0 / 0.96);
            assert!((det.roi_pixels as f64 - expected).abs() < 0.2 * expected, "{} vs {expected}", det.roi_pixels);
        }
    }

    /// The box of [`frame_with`]'s bin at `rot_deg`, moved by `shift_m`
    /// along its x and turned by `turn_deg` about its z.
    fn configured(rot_deg: f64, shift_m: f64, turn_deg: f64) -> BinBox {
        let r = (rot_deg + turn_deg).to_radians();
        let x = Vector3::new(r.cos(), r.sin(), 0.0);
        let z = -Vector3::z();
        let y = z.cross(&x);
        let rot = Rotation3::from_basis_unchecked(&[x, y, z]);
        let t = Vector3::new(0.0, 0.0, 1.0)
            + Vector3::new(rot_deg.to_radians().cos(), rot_deg.to_radians().sin(), 0.0) * shift_m;
        BinBox {
            camera_from_bin: Rigid3::from_parts(t.into(), UnitQuaternion::from_rotation_matrix(&rot)),
            inner_m: [0.3, 0.2, 0.15],
        }
    }

    #[test]
    fn a_configured_bin_in_place_passes_even_when_its_floor_is_covered() {
        let p = BinParams::default();
        for (rot, covered) in [(0.0, false), (20.0, false), (20.0, true)] {
            let (f, _) = frame_with(rot, covered);
            let c = check_bin(&f, &configured(rot, 0.0, 0.0), 0.01, &p);
            assert!(c.in_place() && c.shift_m.is_none(), "rot {rot}, covered {covered}: {c}\n{c:?}");
            let prior = BinPrior::Configured { bin: configured(rot, 0.0, 0.0), tolerance_m: 0.01 };
            let det = localize_bin(&f, &prior, &p).unwrap_or_else(|e| panic!("{e}"));
            assert!(det.calibrated && det.roi_pixels > 0);
        }
    }

    #[test]
    fn a_moved_turned_or_missing_bin_is_not_where_configured() {
        let p = BinParams::default();
        let (f, _) = frame_with(20.0, false);
        // Moved 3 cm along its length: the wall it moved away from is 3 cm out.
        let c = check_bin(&f, &configured(20.0, -0.03, 0.0), 0.01, &p);
        assert!(!c.in_place(), "{c}");
        let moved = c.moved_m().unwrap_or_else(|| panic!("not found: {c}"));
        assert!((moved - 0.03).abs() < 0.004, "{c}");
        let e = localize_bin(&f, &BinPrior::Configured { bin: configured(20.0, -0.03, 0.0), tolerance_m: 0.01 }, &p)
            .expect_err("moved");
        let text = e.to_string();
        assert!(text.contains("[bin.box]") && text.contains("moved about 3") && text.contains("x +3"), "{text}");
        // Turned 12° in place: its ends are off by more than the tolerance.
        let c = check_bin(&f, &configured(20.0, 0.0, 12.0), 0.01, &p);
        assert!(!c.in_place(), "{c}");
        // Gone: the table 2 cm under where the floor was, no walls.
        let k = f.intrinsics;
        let table = DepthFrame::try_new(k, vec![1.02; 320 * 240]).expect("valid");
        let c = check_bin(&table, &configured(20.0, 0.0, 0.0), 0.01, &p);
        assert!(!c.in_place() && c.floor.behind > c.floor.on && c.moved_m().is_none(), "{c}\n{c:?}");
        assert!(c.to_string().contains("not found within 60 mm"), "{c}");
        // Covered by a board over the rim (or filled over its walls):
        // nothing to judge it by, so it is not called moved.
        let board = DepthFrame::try_new(k, vec![0.8; 320 * 240]).expect("valid");
        let c = check_bin(&board, &configured(20.0, 0.0, 0.0), 0.01, &p);
        assert!(c.in_place() && c.judged() == 0 && c.to_string().contains("none of its inner surfaces"), "{c}");
    }

    #[test]
    fn the_walls_orient_a_bin_whose_floor_is_mostly_covered() {
        for rot in [0.0, 20.0, 35.0] {
            let (f, _) = frame_with(rot, true);
            let det = localize_bin(&f, &BinPrior::Detect, &BinParams::default()).expect("bin");
            let x = det.bin.camera_from_bin.rotation * Vector3::x();
            // The bin's x axis, folded modulo 90° against the true one.
            let angle = x.y.atan2(x.x).to_degrees();
            let off = (angle - rot).rem_euclid(90.0);
            let off = off.min(90.0 - off);
            // (The outline of the visible floor alone turns the rectangle by
            // up to 20° here.)
            assert!(off < 2.0, "rotation {rot}°: bin axis at {angle:.1}°");
            let z = det.bin.camera_from_bin.translation.vector.z;
            assert!((z - 1.0).abs() < 0.002, "floor at {z}");
        }
    }

    /// A flat top over the floor: its depth, and whether it covers a point
    /// (x, y) of the bin.
    type Top<'a> = (f64, &'a dyn Fn(f64, f64) -> bool);

    /// A top-down frame, 640 × 480 px, of a bin 0.3 × 0.2 m inside with its
    /// floor at 1.0 m and its rim at 0.7 m (deep enough that its walls
    /// show at this size), on a table at 1.02 m, whose floor is covered by
    /// flat tops: `(depth, covers(x, y))` in bin coordinates, the nearest
    /// first. Rays inside the opening that reach neither a top nor the
    /// floor end on a wall.
    fn frame_tops(rot_deg: f64, tops: &[Top]) -> DepthFrame {
        let k = Intrinsics { width: 640, height: 480, fx: 600.0, fy: 600.0, cx: 320.0, cy: 240.0 };
        let (c, s) = (rot_deg.to_radians().cos(), rot_deg.to_radians().sin());
        let mut d = vec![0f32; 640 * 480];
        for v in 0..480 {
            for u in 0..640 {
                let ray = Vector3::new((u as f64 - 320.0) / 600.0, (v as f64 - 240.0) / 600.0, 1.0);
                let (a, b) = (c * ray.x + s * ray.y, -s * ray.x + c * ray.y);
                let inside = |z: f64, hx: f64, hy: f64| (a * z).abs() < hx && (b * z).abs() < hy;
                let z = if !inside(0.7, 0.15, 0.1) {
                    if inside(0.7, 0.16, 0.11) { 0.7 } else { 1.02 }
                } else if let Some(&(z, _)) =
                    tops.iter().find(|(z, covers)| inside(*z, 0.15, 0.1) && covers(a * z, b * z))
                {
                    z
                } else if inside(1.0, 0.15, 0.1) {
                    1.0
                } else {
                    (0.15 / a.abs()).min(0.1 / b.abs())
                };
                d[v * 640 + u] = z as f32;
            }
        }
        DepthFrame::try_new(k, d).expect("valid")
    }

    /// [`frame_tops`]'s bin, square to the camera and turned 20°, is
    /// detected whole: its floor at 1.0 m, its inner size 0.3 × 0.2 m, its
    /// walls 0.3 m high.
    fn detects_the_whole_bin(tops: &[Top]) {
        for rot in [0.0, 20.0] {
            let f = frame_tops(rot, tops);
            let det = localize_bin(&f, &BinPrior::Detect, &BinParams::default()).unwrap_or_else(|e| panic!("{e}"));
            let [ix, iy, _] = det.bin.inner_m;
            let ([a, b], z) = ([ix.max(iy), ix.min(iy)], det.bin.camera_from_bin.translation.vector.z);
            assert!((z - 1.0).abs() < 0.002, "rotation {rot}°: floor at {z}");
            assert!((a - 0.3).abs() < 0.01 && (b - 0.2).abs() < 0.01, "rotation {rot}°: inner {a} × {b}");
            // The walls stand from the floor at 1.0 m to the rim at 0.7 m.
            let h = det.bin.inner_m[2];
            assert!((h - 0.3).abs() < 0.01, "rotation {rot}°: walls {h} m high");
        }
    }

    #[test]
    fn a_detected_bin_keeps_the_gripper_further_from_its_walls_than_a_calibrated_one() {
        let f = frame_tops(0.0, &[]);
        let det = localize_bin(&f, &BinPrior::Detect, &BinParams::default()).expect("bin");
        let [ix, iy, iz] = det.bin.inner_m;
        let [gx, gy, gz] = det.grasp_box(0.005).inner_m;
        assert!((ix - gx - 0.01).abs() < 1e-12 && (iy - gy - 0.01).abs() < 1e-12, "{ix} {iy} → {gx} {gy}");
        assert!((gz - iz - 0.005).abs() < 1e-12, "{iz} → {gz}");
        assert_eq!(det.grasp_box(0.005).camera_from_bin, det.bin.camera_from_bin);
        let cal = localize_bin(&f, &BinPrior::Calibrated(det.bin), &BinParams::default()).expect("bin");
        assert_eq!(cal.grasp_box(0.005), cal.bin);
        // Walls without a top stay without one.
        let open = BinDetection { bin: BinBox { inner_m: [ix, iy, 0.0], ..det.bin }, ..det };
        assert_eq!(open.grasp_box(0.005).inner_m[2], 0.0);
    }

    #[test]
    fn a_pile_up_to_the_rim_leaves_the_floor_the_farthest_plane() {
        // Two layers of flat tops cover all but 1.2 cm strips along the
        // walls and a 3 cm gap in the middle; each layer has several times
        // the floor's visible support.
        let layer = |left: bool| {
            move |x: f64, y: f64| {
                x.abs() < 0.138 && y.abs() < 0.088 && !(x.abs() < 0.015 && y.abs() < 0.015) && (x < 0.0) == left
            }
        };
        let (l0, l1) = (layer(true), layer(false));
        let tops: [Top; 2] = [(0.9, &l0), (0.93, &l1)];
        detects_the_whole_bin(&tops);
    }

    #[test]
    fn parts_against_a_wall_do_not_move_it_in() {
        // A slab 6 cm wide along the bin's +x wall, 5 cm off the floor: the
        // floor ends 6 cm short of that wall, the wall stands above it.
        let slab = |x: f64, _: f64| x > 0.09;
        let tops: [Top; 1] = [(0.95, &slab)];
        detects_the_whole_bin(&tops);
    }

    #[test]
    fn a_slanted_floor_guess_is_levelled_by_the_surface() {
        // A guess turned 5° about the y axis through the true floor's centre:
        // its inliers are a strip of the floor, which its surface normals
        // show to face straight up.
        let (f, _) = frame(0.0);
        let samples = Samples::of(&f, &BinParams::default());
        let t = 5f64.to_radians();
        let n = Vector3::new(t.sin(), 0.0, -t.cos());
        let guess = crate::geometry::plane::Plane { normal: n, offset: n.dot(&Vector3::new(0.0, 0.0, 1.0)) };
        let floor = level_floor(&f, &samples, guess, 0.003, 30);
        let turn = floor.normal.dot(&-Vector3::z()).acos().to_degrees();
        assert!(turn < 0.2, "normal still {turn:.2}° off");
        assert!((floor.offset + 1.0).abs() < 0.002, "floor at {}", -floor.offset);
        // A floor that agrees with its surface is left as it is.
        let level = crate::geometry::plane::Plane { normal: -Vector3::z(), offset: -1.0 };
        assert_eq!(level_floor(&f, &samples, level, 0.003, 30), level);
    }

    #[test]
    fn parallel_planes_are_found_by_height() {
        // A floor at 1.0 m (600 points), a table 2 cm farther (900), and a
        // slanted board between them (300): searched along the table's
        // normal, the floor comes out level and with its own points only.
        let mut pts = Vec::new();
        for i in 0..30 {
            for j in 0..30 {
                let (x, y) = (i as f64 * 0.01, j as f64 * 0.01);
                pts.push(Point3::new(x, y, 1.02));
                if j < 20 {
                    pts.push(Point3::new(x, y, 1.0 + 0.0005 * ((i + j) % 3) as f64));
                }
                if j < 10 {
                    // 0.99 m to 1.03 m across the patch.
                    pts.push(Point3::new(x, y, 0.99 + 0.138 * x));
                }
            }
        }
        let up = -Vector3::z();
        let (table, t_in) = parallel_plane(&pts, &up, 0.003, 30).expect("table");
        // The table and the few board points at its height.
        assert!((900..950).contains(&t_in.len()), "{} inliers", t_in.len());
        assert!((table.offset + 1.02).abs() < 1e-9);
        let rest: Vec<Point3<f64>> = (0..pts.len()).filter(|i| !t_in.contains(i)).map(|i| pts[i]).collect();
        let (floor, f_in) = parallel_plane(&rest, &up, 0.003, 30).expect("floor");
        assert!((floor.offset + 1.0005).abs() < 0.001, "floor at {}", -floor.offset);
        assert!((600..650).contains(&f_in.len()), "{} inliers", f_in.len());
        assert!(parallel_plane(&rest[..10], &up, 0.003, 30).is_err());
    }

    #[test]
    fn calibrated_box_and_missing_floor() {
        let (f, _) = frame(0.0);
        let bin_from_camera = Rigid3::from_parts(
            Vector3::new(0.0, 0.0, 1.0).into(),
            UnitQuaternion::from_axis_angle(&Vector3::x_axis(), std::f64::consts::PI),
        );
        let bin = BinBox { camera_from_bin: bin_from_camera.inverse(), inner_m: [0.3, 0.2, 0.15] };
        let det = localize_bin(&f, &BinPrior::Calibrated(bin), &BinParams::default()).expect("bin");
        assert!(det.calibrated && det.roi_pixels > 150);
        // A frame that is all table far from a plane facing the camera… a
        // steep ramp: no floor within the allowed tilt.
        let k = Intrinsics { width: 64, height: 48, fx: 60.0, fy: 60.0, cx: 32.0, cy: 24.0 };
        let ramp: Vec<f32> = (0..64 * 48).map(|i| 0.5 + 0.05 * (i % 64) as f32).collect();
        let f = DepthFrame::try_new(k, ramp).expect("valid");
        assert!(matches!(localize_bin(&f, &BinPrior::Detect, &BinParams::default()), Err(BinError::NoFloor(_))));
    }
}
