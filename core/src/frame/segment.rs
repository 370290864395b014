//! Zero-shot instance segmentation of the parts in the bin, on the depth
//! image alone.
//!
//! No network and no part model are needed: two neighbouring pixels belong
//! to the same part when their depths are continuous and the surface between
//! them is smooth or convex. Touching parts meet in concave creases (their
//! normals turn towards each other) or at depth jumps, so region growing over
//! these links separates them; a part's own sharp convex edges stay linked.
//! This is the locally-convex criterion of LCCP, applied on the pixel grid.
//! Over-segmentation (one part split into faces) is tolerated: registration
//! rejects fragments it cannot explain. A metal face seen obliquely loses
//! pixels to sensor dropouts in speckles; links may reach across a few
//! missing pixels (`max_gap_px`, off by default) so such a face stays one
//! region.

use nalgebra::Vector3;
use serde::{Deserialize, Serialize};

use crate::frame::depth::DepthFrame;

/// Settings of the region growing.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct SegmentParams {
    /// Largest distance of a neighbour from the pixel's tangent plane:
    /// `abs + rel·z`, metres.
    pub depth_jump_abs_m: f64,
    pub depth_jump_rel: f64,
    /// Neighbours whose normals differ by less than this are always linked…
    pub smooth_deg: f64,
    /// …and beyond it only across a convex edge, up to this angle.
    pub convex_max_deg: f64,
    /// Pixels whose surface is seen more obliquely than this never link.
    pub max_view_angle_deg: f64,
    /// Pixel step of the normal estimate.
    pub normal_step: u32,
    /// Segments with fewer pixels are dropped.
    pub min_pixels: usize,
    /// [`split_by_boundaries`]: two smooth patches merge when at least this
    /// fraction of the links along their boundary cross a convex edge…
    #[serde(default = "default_convex_boundary_frac")]
    pub convex_boundary_frac: f64,
    /// …and at least this many do.
    #[serde(default = "default_min_boundary_links")]
    pub min_boundary_links: u32,
    /// A pixel links across up to this many pixels without depth to the
    /// first one with depth beyond them: an oblique face whose sensor
    /// drops out in speckles stays one region instead of crumbling into
    /// pieces too small to keep. 0 (the default): only the four
    /// neighbours. 2 raised dev-suite AR by 0.017 and left the validation
    /// suite's unchanged, but it also joins more touching parts, and the
    /// closed-loop cell picked wrong twice as often (BENCHMARKS.md,
    /// session 11).
    #[serde(default = "default_max_gap_px")]
    pub max_gap_px: u32,
    /// With a learned [`BoundaryMap`] ([`segment_depth_cut`]): a link is
    /// cut where the map's logit at either pixel is above this, however
    /// smooth or convex the surface there looks.
    #[serde(default = "default_boundary_cut")]
    pub boundary_cut: f32,
    /// With a learned [`BoundaryMap`]: a concave crease is linked where the
    /// logit at both pixels is below this (the network sees one part, as a
    /// part with inner corners is); `None` (the default): never.
    #[serde(default)]
    pub boundary_join: Option<f32>,
    /// With a learned [`BoundaryMap`]: after the growing, the pixels the
    /// network closed are given back to the segments they link to
    /// smoothly (nearest first), so a cut band costs a part none of its
    /// own edge; they never join two segments.
    #[serde(default)]
    pub boundary_regrow: bool,
    /// What a learned [`BoundaryMap`] does to the frame's segments.
    #[serde(default)]
    pub boundary_use: BoundaryUse,
}

/// What a learned [`BoundaryMap`] does to the frame's segments.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum BoundaryUse {
    /// The segments are those of the region growing alone; each records
    /// the pieces the network cuts it into ([`Segment::cuts`]), which the
    /// pipeline registers when no pose explains the whole segment.
    #[default]
    Pieces,
    /// The region growing itself is cut where the network sees a boundary.
    Cut,
}

fn default_boundary_cut() -> f32 {
    0.0
}

fn default_max_gap_px() -> u32 {
    0
}

fn default_convex_boundary_frac() -> f64 {
    0.4
}

fn default_min_boundary_links() -> u32 {
    3
}

impl Default for SegmentParams {
    fn default() -> Self {
        Self {
            depth_jump_abs_m: 0.0015,
            depth_jump_rel: 0.002,
            smooth_deg: 12.0,
            convex_max_deg: 80.0,
            max_view_angle_deg: 78.0,
            normal_step: 2,
            min_pixels: 150,
            convex_boundary_frac: default_convex_boundary_frac(),
            min_boundary_links: default_min_boundary_links(),
            max_gap_px: default_max_gap_px(),
            boundary_cut: default_boundary_cut(),
            boundary_join: None,
            boundary_regrow: false,
            boundary_use: BoundaryUse::default(),
        }
    }
}

/// One instance candidate.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Segment {
    /// Pixel indices (row-major), sorted.
    pub pixels: Vec<u32>,
    /// (x, y, w, h) in pixels.
    pub bbox: [u32; 4],
    /// Mean depth, metres.
    pub mean_depth_m: f64,
    /// The pieces a learned boundary network cuts this segment into
    /// ([`cut_pieces`]), largest first: empty without a network, or when
    /// it leaves the segment whole.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub cuts: Vec<Vec<u32>>,
}

impl Segment {
    /// The segment of `pixels` (non-empty) in `frame`, with its bounding box
    /// and mean depth.
    pub fn from_pixels(frame: &DepthFrame, mut pixels: Vec<u32>) -> Self {
        pixels.sort_unstable();
        let z: f64 = pixels.iter().map(|&i| frame.depth_at(i as usize) as f64).sum();
        let mean_depth_m = z / pixels.len().max(1) as f64;
        Segment { bbox: pixel_bbox(frame.width(), pixels.iter().copied()), mean_depth_m, pixels, cuts: Vec::new() }
    }
}

/// (x, y, w, h) of the pixel indices `pixels` (row-major, `width` wide);
/// all zero for none.
pub fn pixel_bbox(width: u32, pixels: impl IntoIterator<Item = u32>) -> [u32; 4] {
    let (mut u0, mut v0, mut u1, mut v1) = (u32::MAX, u32::MAX, 0, 0);
    for i in pixels {
        let (u, v) = (i % width, i / width);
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

/// Where a learned network sees parts end: one logit per 2×2 block of a
/// window of the frame (> 0: a boundary), as `models/zerobp_seg` computes
/// it from [`BoundaryMap::input`].
#[derive(Debug, Clone, PartialEq)]
pub struct BoundaryMap {
    /// The window, in full-resolution pixels: (u0, v0, width, height), all even.
    pub window: [u32; 4],
    /// `window` width / 2 × height / 2 logits, row-major.
    pub logits: Vec<f32>,
}

impl BoundaryMap {
    /// The even-aligned window covering `bbox` (x, y, w, h) inside a frame
    /// of `width` × `height`.
    pub fn window_of(bbox: [u32; 4], width: u32, height: u32) -> [u32; 4] {
        let u0 = bbox[0] & !1;
        let v0 = bbox[1] & !1;
        let u1 = ((bbox[0] + bbox[2] + 1) & !1).min(width & !1);
        let v1 = ((bbox[1] + bbox[3] + 1) & !1).min(height & !1);
        [u0, v0, u1.saturating_sub(u0), v1.saturating_sub(v0)]
    }

    /// The network's input over `window` (from [`Self::window_of`]): each
    /// 2×2 block's mean depth in metres over its pixels with depth, 0 where
    /// none has any; row-major, `window` width / 2 wide. The training
    /// data's rule (`models/zerobp_seg/data.py`, `half_depth`).
    pub fn input(frame: &DepthFrame, window: [u32; 4]) -> Vec<f32> {
        let [u0, v0, w, h] = window;
        let fw = frame.width() as usize;
        let mut out = Vec::with_capacity((w / 2 * (h / 2)) as usize);
        for bv in 0..h / 2 {
            for bu in 0..w / 2 {
                let (mut s, mut n) = (0.0f64, 0u32);
                for (du, dv) in [(0, 0), (1, 0), (0, 1), (1, 1)] {
                    let (u, v) = ((u0 + 2 * bu + du) as usize, (v0 + 2 * bv + dv) as usize);
                    let z = frame.depth_at(v * fw + u);
                    if z > 0.0 {
                        s += z as f64;
                        n += 1;
                    }
                }
                out.push(if n > 0 { (s / n as f64) as f32 } else { 0.0 });
            }
        }
        out
    }

    /// The logit at full-resolution pixel `i` of a frame `frame_width`
    /// wide; −∞ outside the window.
    pub fn logit_at(&self, frame_width: u32, i: usize) -> f32 {
        let (u, v) = ((i as u32) % frame_width, (i as u32) / frame_width);
        let [u0, v0, w, h] = self.window;
        if u < u0 || v < v0 || u >= u0 + w || v >= v0 + h {
            return f32::NEG_INFINITY;
        }
        let (bu, bv) = ((u - u0) / 2, (v - v0) / 2);
        self.logits.get((bv * (w / 2) + bu) as usize).copied().unwrap_or(f32::NEG_INFINITY)
    }
}

/// Segments the pixels of `roi` in `frame`, largest first.
pub fn segment_depth(frame: &DepthFrame, roi: &[bool], params: &SegmentParams) -> Vec<Segment> {
    segment_depth_cut(frame, roi, params, None)
}

/// [`segment_depth`], with the links also cut wherever `boundaries` sees a
/// part end (logit above [`SegmentParams::boundary_cut`] at either pixel).
pub fn segment_depth_cut(
    frame: &DepthFrame,
    roi: &[bool],
    params: &SegmentParams,
    boundaries: Option<&BoundaryMap>,
) -> Vec<Segment> {
    // Only pixels of the region are ever linked.
    let normals = frame.normals_where(roi, params.normal_step);
    grow(frame, roi, &normals, params, boundaries)
}

/// [`segment_depth`], each segment with the pieces that `boundaries` cuts
/// it into ([`cut_pieces`]): both growings over the same normals.
pub fn segment_depth_with_pieces(
    frame: &DepthFrame,
    roi: &[bool],
    params: &SegmentParams,
    boundaries: &BoundaryMap,
) -> Vec<Segment> {
    let normals = frame.normals_where(roi, params.normal_step);
    let mut segments = grow(frame, roi, &normals, params, None);
    let cut = grow(frame, roi, &normals, params, Some(boundaries));
    cut_pieces(&mut segments, &cut, roi.len(), params.min_pixels);
    segments
}

/// The region growing of [`segment_depth_cut`] over the pixels' `normals`.
fn grow(
    frame: &DepthFrame,
    roi: &[bool],
    normals: &[Option<Vector3<f64>>],
    params: &SegmentParams,
    boundaries: Option<&BoundaryMap>,
) -> Vec<Segment> {
    let (w, h) = (frame.width() as usize, frame.height() as usize);
    let cos = Cosines::of(params);
    // Per pixel: may it link at all, and across a concave crease?
    let (open, joins): (Option<Vec<bool>>, Option<Vec<bool>>) = match boundaries {
        None => (None, None),
        Some(b) => {
            let logits: Vec<f32> = (0..w * h).map(|i| b.logit_at(frame.width(), i)).collect();
            let open = logits.iter().map(|&l| l <= params.boundary_cut).collect();
            let joins = params.boundary_join.map(|t| logits.iter().map(|&l| l < t).collect());
            (Some(open), joins)
        }
    };
    let linked = |a: usize, b: usize| {
        roi[a]
            && roi[b]
            && open.as_ref().is_none_or(|o| o[a] && o[b])
            && match classify_link(frame, a, b, (normals[a], normals[b]), params, &cos) {
                Link::Smooth | Link::Convex => true,
                Link::Concave => joins.as_ref().is_some_and(|j| j[a] && j[b]),
                Link::Jump | Link::None => false,
            }
    };
    let closed = |i: usize| open.as_ref().is_some_and(|o| !o[i]);
    let mut label = vec![u32::MAX; w * h];
    let mut segments: Vec<Vec<u32>> = Vec::new();
    let mut queue = Vec::new();
    for start in 0..w * h {
        if !roi[start] || label[start] != u32::MAX || closed(start) {
            continue;
        }
        let id = segments.len() as u32;
        label[start] = id;
        queue.clear();
        queue.push(start);
        let mut pixels = Vec::new();
        while let Some(i) = queue.pop() {
            pixels.push(i as u32);
            let (u, v) = (i % w, i / w);
            let mut visit = |j: usize| {
                if label[j] == u32::MAX && linked(i, j) {
                    label[j] = id;
                    queue.push(j);
                }
            };
            // The four neighbours; across missing pixels (sensor
            // dropouts), the first pixel with depth beyond them.
            for (du, dv) in [(-1i64, 0i64), (1, 0), (0, -1), (0, 1)] {
                for k in 1..=(params.max_gap_px as i64 + 1) {
                    let (uu, vv) = (u as i64 + du * k, v as i64 + dv * k);
                    if uu < 0 || vv < 0 || uu >= w as i64 || vv >= h as i64 {
                        break;
                    }
                    let j = vv as usize * w + uu as usize;
                    if frame.depth_at(j) > 0.0 {
                        visit(j);
                        break;
                    }
                }
            }
        }
        segments.push(pixels);
    }
    if params.boundary_regrow && open.is_some() {
        // Breadth first from every segment at once: a closed pixel goes to
        // the segment that reaches it first over a smooth or convex link.
        let mut fifo: std::collections::VecDeque<usize> = segments.iter().flatten().map(|&p| p as usize).collect();
        while let Some(i) = fifo.pop_front() {
            let id = label[i];
            let (u, v) = (i % w, i / w);
            let neighbours = [
                (u > 0).then(|| i - 1),
                (u + 1 < w).then(|| i + 1),
                (v > 0).then(|| i - w),
                (v + 1 < h).then(|| i + w),
            ];
            for j in neighbours.into_iter().flatten() {
                if roi[j]
                    && label[j] == u32::MAX
                    && closed(j)
                    && matches!(
                        classify_link(frame, i, j, (normals[i], normals[j]), params, &cos),
                        Link::Smooth | Link::Convex
                    )
                {
                    label[j] = id;
                    segments[id as usize].push(j as u32);
                    fifo.push_back(j);
                }
            }
        }
    }
    let mut out: Vec<Segment> = segments
        .into_iter()
        .filter(|p| p.len() >= params.min_pixels)
        .map(|pixels| Segment::from_pixels(frame, pixels))
        .collect();
    out.sort_by(|a, b| b.pixels.len().cmp(&a.pixels.len()).then(a.pixels[0].cmp(&b.pixels[0])));
    out
}

/// Records in each of `segments` (from [`segment_depth`]) the pieces that
/// `cut` (from [`segment_depth_cut`] on the same frame and region, whose
/// links are a subset of those) divides it into: the pieces of at least
/// `min_pixels`, largest first, when there are two or more.
pub fn cut_pieces(segments: &mut [Segment], cut: &[Segment], frame_len: usize, min_pixels: usize) {
    let mut owner = vec![u32::MAX; frame_len];
    for (k, c) in cut.iter().enumerate() {
        for &p in &c.pixels {
            owner[p as usize] = k as u32;
        }
    }
    for seg in segments.iter_mut() {
        let mut by: std::collections::BTreeMap<u32, Vec<u32>> = std::collections::BTreeMap::new();
        for &p in &seg.pixels {
            if owner[p as usize] != u32::MAX {
                by.entry(owner[p as usize]).or_default().push(p);
            }
        }
        let mut pieces: Vec<Vec<u32>> = by.into_values().filter(|p| p.len() >= min_pixels).collect();
        pieces.sort_by(|a, b| b.len().cmp(&a.len()).then(a[0].cmp(&b[0])));
        seg.cuts = if pieces.len() >= 2 { pieces } else { Vec::new() };
    }
}

/// How two neighbouring pixels relate.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Link {
    /// Continuous with normals within `smooth_deg`, or continuous next to a
    /// hole (no normal): one surface.
    Smooth,
    /// Continuous across a convex edge: a part's own edge.
    Convex,
    /// Continuous across a concave crease, or beyond `convex_max_deg`.
    Concave,
    /// A depth jump off the tangent planes: an occlusion step.
    Jump,
    /// Nothing to say: no depth, or a pixel seen edge-on.
    None,
}

/// The angle limits of [`SegmentParams`] as cosines, computed once.
struct Cosines {
    smooth: f64,
    convex: f64,
    facing: f64,
}

impl Cosines {
    fn of(params: &SegmentParams) -> Self {
        Self {
            smooth: params.smooth_deg.to_radians().cos(),
            convex: params.convex_max_deg.to_radians().cos(),
            facing: params.max_view_angle_deg.to_radians().cos(),
        }
    }
}

/// The link between pixels `a` and `b` (indices into `frame`) with their
/// normals.
fn classify_link(
    frame: &DepthFrame,
    a: usize,
    b: usize,
    (na, nb): (Option<Vector3<f64>>, Option<Vector3<f64>>),
    params: &SegmentParams,
    cos: &Cosines,
) -> Link {
    let tol = params.depth_jump_abs_m + params.depth_jump_rel * frame.depth_at(a) as f64;
    let (Some(pa), Some(pb)) = (frame.point_at(a), frame.point_at(b)) else { return Link::None };
    let d: Vector3<f64> = pb - pa;
    let (Some(na), Some(nb)) = (na, nb) else {
        // Without normals (near holes) depth continuity alone decides.
        return if d.z.abs() <= tol { Link::Smooth } else { Link::Jump };
    };
    // Silhouettes and flying pixels (mixed returns at occlusion edges) are
    // seen almost edge-on: they never link, so they cannot bridge an upper
    // part to the one below it.
    let ray_a = pa.coords / pa.coords.norm();
    let ray_b = pb.coords / pb.coords.norm();
    if na.dot(&ray_a).abs() < cos.facing || nb.dot(&ray_b).abs() < cos.facing {
        return Link::None;
    }
    // Continuity off both tangent planes, so steep flanks (large depth steps
    // between pixels) stay connected but occlusion steps do not.
    if na.dot(&d).abs().max(nb.dot(&d).abs()) > tol {
        return Link::Jump;
    }
    let c = na.dot(&nb);
    if c >= cos.smooth {
        Link::Smooth
    } else if c >= cos.convex && (nb - na).dot(&d) > 0.0 {
        // Convex when the normals diverge along the step from a to b.
        Link::Convex
    } else {
        Link::Concave
    }
}

/// Union-find root with path halving.
fn find(parent: &mut [u32], mut i: u32) -> u32 {
    while parent[i as usize] != i {
        let g = parent[parent[i as usize] as usize];
        parent[i as usize] = g;
        i = g;
    }
    i
}

fn union(parent: &mut [u32], a: u32, b: u32) {
    let (ra, rb) = (find(parent, a), find(parent, b));
    if ra != rb {
        parent[ra.max(rb) as usize] = ra.min(rb);
    }
}

/// Splits one segment (`pixels`, sorted) where it joins several parts,
/// largest piece first; pieces under `params.min_pixels` are dropped.
///
/// Two stages, as LCCP does on supervoxels: smooth links grow surface
/// patches, then two touching patches merge when at least
/// `convex_boundary_frac` of the links along their whole boundary cross a
/// convex edge. [`segment_depth`] decides link by link, so one noisy
/// convex-looking link in a concave crease joins two parts; deciding by the
/// whole boundary does not, but it also cuts parts with concave features of
/// their own (threads, inner corners) into pieces. The pipeline therefore
/// uses it only on a segment that no pose explains.
pub fn split_by_boundaries(frame: &DepthFrame, pixels: &[u32], params: &SegmentParams) -> Vec<Segment> {
    if pixels.is_empty() {
        return Vec::new();
    }
    let fw = frame.width();
    let [u0, v0, bw, bh] = pixel_bbox(fw, pixels.iter().copied());
    let (w, h) = (bw as usize, bh as usize);
    let local = |i: u32| ((i / fw - v0) as usize) * w + (i % fw - u0) as usize;
    let global = |l: usize| (v0 + (l / w) as u32) * fw + u0 + (l % w) as u32;
    let mut inside = vec![false; w * h];
    for &i in pixels {
        inside[local(i)] = true;
    }
    let normals: Vec<Option<Vector3<f64>>> =
        (0..w * h)
            .map(|l| {
                if inside[l] {
                    frame.normal(u0 + (l % w) as u32, v0 + (l / w) as u32, params.normal_step)
                } else {
                    None
                }
            })
            .collect();
    let cos = Cosines::of(params);
    let link = |a: usize, b: usize| -> Link {
        if !inside[a] || !inside[b] {
            return Link::None;
        }
        classify_link(frame, global(a) as usize, global(b) as usize, (normals[a], normals[b]), params, &cos)
    };
    let mut links = Vec::new();
    let mut parent: Vec<u32> = (0..(w * h) as u32).collect();
    for a in 0..w * h {
        if !inside[a] {
            continue;
        }
        let right = (a % w + 1 < w).then(|| a + 1);
        let down = (a / w + 1 < h).then(|| a + w);
        for b in [right, down].into_iter().flatten() {
            // Concave creases and jumps vote against a merge.
            match link(a, b) {
                Link::Smooth => union(&mut parent, a as u32, b as u32),
                Link::None => {}
                l => links.push((a as u32, b as u32, l == Link::Convex)),
            }
        }
    }
    // Boundary votes between patches: [convex, against].
    let mut votes: std::collections::HashMap<(u32, u32), [u32; 2]> = std::collections::HashMap::new();
    for (a, b, convex) in links {
        let (ra, rb) = (find(&mut parent, a), find(&mut parent, b));
        if ra != rb {
            votes.entry((ra.min(rb), ra.max(rb))).or_default()[usize::from(!convex)] += 1;
        }
    }
    let mut merges: Vec<(u32, u32)> = votes
        .into_iter()
        .filter(|(_, [convex, against])| {
            *convex >= params.min_boundary_links
                && *convex as f64 >= params.convex_boundary_frac * (*convex + *against) as f64
        })
        .map(|(k, _)| k)
        .collect();
    merges.sort_unstable();
    for (a, b) in merges {
        union(&mut parent, a, b);
    }
    let mut by_root: std::collections::HashMap<u32, Vec<u32>> = std::collections::HashMap::new();
    for l in 0..w * h {
        if inside[l] {
            by_root.entry(find(&mut parent, l as u32)).or_default().push(global(l));
        }
    }
    let mut out: Vec<Segment> = by_root
        .into_values()
        .filter(|p| p.len() >= params.min_pixels)
        .map(|p| Segment::from_pixels(frame, p))
        .collect();
    out.sort_by(|a, b| b.pixels.len().cmp(&a.pixels.len()).then(a.pixels[0].cmp(&b.pixels[0])));
    out
}

/// Instance precision and recall of `segments` against ground-truth masks
/// (pixel index lists) at IoU ≥ `min_iou`, one-to-one by descending IoU:
/// (matched, segments, masks).
pub fn segmentation_scores(segments: &[Segment], gt_masks: &[Vec<u32>], min_iou: f64) -> (usize, usize, usize) {
    (segment_matches(segments, gt_masks, min_iou).len(), segments.len(), gt_masks.len())
}

/// The one-to-one (segment, mask) matches at IoU ≥ `min_iou`, greedily by
/// descending IoU.
pub fn segment_matches(segments: &[Segment], gt_masks: &[Vec<u32>], min_iou: f64) -> Vec<(usize, usize)> {
    let mut pairs = Vec::new();
    for (s, seg) in segments.iter().enumerate() {
        for (g, gt) in gt_masks.iter().enumerate() {
            let inter = sorted_intersection(&seg.pixels, gt);
            if inter == 0 {
                continue;
            }
            let iou = inter as f64 / (seg.pixels.len() + gt.len() - inter) as f64;
            if iou >= min_iou {
                pairs.push((iou, s, g));
            }
        }
    }
    pairs.sort_by(|a, b| b.0.total_cmp(&a.0));
    let (mut used_s, mut used_g) = (vec![false; segments.len()], vec![false; gt_masks.len()]);
    let mut matches = Vec::new();
    for (_, s, g) in pairs {
        if !used_s[s] && !used_g[g] {
            used_s[s] = true;
            used_g[g] = true;
            matches.push((s, g));
        }
    }
    matches
}

/// Why a ground-truth mask found no segment at IoU ≥ 0.5.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Miss {
    /// Half of the mask lies in one segment that is more than twice its
    /// size: it was merged with its neighbours.
    Merged,
    /// No segment holds half of the mask but together they hold half: the
    /// part was cut into pieces.
    Split,
    /// Less than half of the mask lies in any segment (outside the region of
    /// interest, dropped as too small, or unlinked silhouette pixels).
    Lost,
}

/// Classifies the mask `gt` that no segment matched.
pub fn classify_miss(segments: &[Segment], gt: &[u32]) -> Miss {
    let (mut best, mut best_len, mut total) = (0usize, 0usize, 0usize);
    for seg in segments {
        let inter = sorted_intersection(&seg.pixels, gt);
        total += inter;
        if inter > best {
            best = inter;
            best_len = seg.pixels.len();
        }
    }
    let half = gt.len().div_ceil(2);
    if best >= half && best_len > 2 * best {
        Miss::Merged
    } else if total >= half {
        Miss::Split
    } else {
        Miss::Lost
    }
}

fn sorted_intersection(a: &[u32], b: &[u32]) -> usize {
    let (mut i, mut j, mut n) = (0, 0, 0);
    while i < a.len() && j < b.len() {
        match a[i].cmp(&b[j]) {
            std::cmp::Ordering::Less => i += 1,
            std::cmp::Ordering::Greater => j += 1,
            std::cmp::Ordering::Equal => {
                n += 1;
                i += 1;
                j += 1;
            }
        }
    }
    n
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::camera::Intrinsics;

    /// Two boxes on a floor at 1 m: one 4 cm tall, one touching it and 3 cm
    /// tall, and a wedge (a convex roof) that must stay one segment.
    fn frame() -> (DepthFrame, Vec<Vec<u32>>) {
        let k = Intrinsics { width: 200, height: 120, fx: 250.0, fy: 250.0, cx: 100.0, cy: 60.0 };
        let mut d = vec![1.0f32; 200 * 120];
        let mut masks = vec![Vec::new(); 3];
        for v in 0..120u32 {
            for u in 0..200u32 {
                let i = (v * 200 + u) as usize;
                let z = if (20..60).contains(&u) && (30..90).contains(&v) {
                    masks[0].push(i as u32);
                    0.96
                } else if (60..100).contains(&u) && (30..90).contains(&v) {
                    masks[1].push(i as u32);
                    0.97
                } else if (130..180).contains(&u) && (30..90).contains(&v) {
                    // A roof: ridge along v = 60, 28° flanks (depth grows
                    // away from the ridge).
                    masks[2].push(i as u32);
                    0.93 + 0.002 * (v as f32 - 60.0).abs()
                } else {
                    1.0
                };
                d[i] = z;
            }
        }
        (DepthFrame::try_new(k, d).expect("valid"), masks)
    }

    #[test]
    fn touching_boxes_split_and_a_roof_stays_whole() {
        let (f, masks) = frame();
        let roi: Vec<bool> = f.depth_m().iter().map(|&z| z < 0.995).collect();
        let segs = segment_depth(&f, &roi, &SegmentParams { min_pixels: 50, ..SegmentParams::default() });
        let (matched, n_seg, n_gt) = segmentation_scores(&segs, &masks, 0.5);
        assert_eq!(n_gt, 3);
        assert_eq!(
            matched,
            3,
            "{} segments: {:?}",
            n_seg,
            segs.iter().map(|s| (s.bbox, s.pixels.len())).collect::<Vec<_>>()
        );
        assert_eq!(n_seg, 3);
    }

    #[test]
    fn a_valley_splits_at_its_boundary_and_a_roof_does_not() {
        let k = Intrinsics { width: 200, height: 120, fx: 1000.0, fy: 1000.0, cx: 100.0, cy: 60.0 };
        // Left: a valley (two flanks at 45° meeting in a right-angled
        // concave crease at v = 60). Right: a roof (a convex ridge, as
        // sharp). About 0.9 mm pixels, depth noise ±0.2 mm.
        let mut d = vec![1.0f32; 200 * 120];
        let (mut valley, mut roof, mut upper) = (Vec::new(), Vec::new(), Vec::new());
        let mut rng = crate::rng::SplitMix64::new(7);
        for v in 20..100u32 {
            for u in 0..200u32 {
                let noise = ((rng.next_f64() - 0.5) * 0.0004) as f32;
                let i = v * 200 + u;
                let dv = (v as f32 - 60.0).abs();
                if (20..90).contains(&u) {
                    valley.push(i);
                    if v < 60 {
                        upper.push(i);
                    }
                    d[i as usize] = 0.95 - 0.00095 * dv + noise;
                } else if (120..190).contains(&u) {
                    roof.push(i);
                    d[i as usize] = 0.80 + 0.0008 * dv + noise;
                }
            }
        }
        let f = DepthFrame::try_new(k, d).expect("valid");
        let params = SegmentParams { min_pixels: 200, ..SegmentParams::default() };
        let pieces = split_by_boundaries(&f, &valley, &params);
        assert_eq!(pieces.len(), 2, "{:?}", pieces.iter().map(|p| p.pixels.len()).collect::<Vec<_>>());
        let (matched, _, _) = segmentation_scores(&pieces, &[upper], 0.8);
        assert_eq!(matched, 1, "one piece is the upper flank");
        let whole = split_by_boundaries(&f, &roof, &params);
        assert_eq!(whole.len(), 1, "{:?}", whole.iter().map(|p| p.pixels.len()).collect::<Vec<_>>());
        assert!(whole[0].pixels.len() * 100 >= roof.len() * 85, "{} of {}", whole[0].pixels.len(), roof.len());
    }

    #[test]
    fn a_speckled_face_stays_one_segment_across_its_dropouts() {
        // A plate at 0.9 m over a floor at 1 m whose sensor drops 45 % of
        // its pixels at random (an oblique metal face): below the square
        // lattice's percolation threshold the four-neighbour links crumble
        // it into specks; linking across up to two missing pixels keeps it.
        let k = Intrinsics { width: 160, height: 120, fx: 300.0, fy: 300.0, cx: 80.0, cy: 60.0 };
        let mut d = vec![1.0f32; 160 * 120];
        let mut plate = Vec::new();
        let mut rng = crate::rng::SplitMix64::new(11);
        for v in 20..100u32 {
            for u in 30..130u32 {
                let i = (v * 160 + u) as usize;
                plate.push(i as u32);
                d[i] = if rng.next_f64() < 0.45 { 0.0 } else { 0.9 };
            }
        }
        let f = DepthFrame::try_new(k, d).expect("valid");
        let roi: Vec<bool> = f.depth_m().iter().map(|&z| z > 0.0 && z < 0.95).collect();
        let plate: Vec<u32> = plate.into_iter().filter(|&i| roi[i as usize]).collect();
        let base = SegmentParams { min_pixels: 100, max_gap_px: 2, ..SegmentParams::default() };
        let bridged = segment_depth(&f, &roi, &base);
        assert_eq!(segmentation_scores(&bridged, std::slice::from_ref(&plate), 0.9).0, 1, "{} segments", bridged.len());
        let crumbled = segment_depth(&f, &roi, &SegmentParams { max_gap_px: 0, ..base });
        assert_eq!(segmentation_scores(&crumbled, &[plate], 0.5).0, 0, "{} segments", crumbled.len());
    }

    #[test]
    fn a_learned_boundary_cuts_two_flush_plates_apart_and_nothing_else() {
        // Two plates side by side, flush at 0.9 m over a floor at 1 m: one
        // smooth surface to the region growing, two parts to a network
        // that sees the seam at u = 80.
        let k = Intrinsics { width: 160, height: 120, fx: 300.0, fy: 300.0, cx: 80.0, cy: 60.0 };
        let mut d = vec![1.0f32; 160 * 120];
        let (mut left, mut right) = (Vec::new(), Vec::new());
        for v in 20..100u32 {
            for u in 30..130u32 {
                let i = v * 160 + u;
                d[i as usize] = 0.9;
                if u < 80 { left.push(i) } else { right.push(i) }
            }
        }
        let f = DepthFrame::try_new(k, d).expect("valid");
        let roi: Vec<bool> = f.depth_m().iter().map(|&z| z < 0.95).collect();
        let params = SegmentParams { min_pixels: 100, ..SegmentParams::default() };
        assert_eq!(segment_depth(&f, &roi, &params).len(), 1, "flush plates are one surface");
        let window = BoundaryMap::window_of([29, 19, 101, 81], 160, 120);
        assert_eq!(window, [28, 18, 102, 82], "even, covering the box");
        let (hw, hh) = (window[2] / 2, window[3] / 2);
        // The seam: the two half-resolution columns either side of u = 80.
        let logits: Vec<f32> = (0..hw * hh)
            .map(|b| {
                let u = window[0] + 2 * (b % hw);
                if (78..82).contains(&u) { 3.0 } else { -3.0 }
            })
            .collect();
        let map = BoundaryMap { window, logits };
        assert_eq!(map.logit_at(160, (40 * 160 + 79) as usize), 3.0);
        assert_eq!(map.logit_at(160, (40 * 160 + 60) as usize), -3.0);
        assert_eq!(map.logit_at(160, 5), f32::NEG_INFINITY, "outside the window");
        let cut = segment_depth_cut(&f, &roi, &params, Some(&map));
        // Each plate loses its silhouette ring and the seam's band.
        assert_eq!(segmentation_scores(&cut, &[left, right], 0.8), (2, 2, 2));
        // A map that sees no boundary changes nothing.
        let quiet = BoundaryMap { window, logits: vec![-3.0; (hw * hh) as usize] };
        assert_eq!(segment_depth_cut(&f, &roi, &params, Some(&quiet)), segment_depth(&f, &roi, &params));
        // Nor does one above the threshold the parameters set.
        let high = SegmentParams { boundary_cut: 5.0, ..params };
        assert_eq!(segment_depth_cut(&f, &roi, &high, Some(&map)).len(), 1);
    }

    #[test]
    fn the_network_input_is_each_blocks_mean_depth_over_pixels_with_depth() {
        let k = Intrinsics { width: 4, height: 2, fx: 1.0, fy: 1.0, cx: 2.0, cy: 1.0 };
        let f = DepthFrame::try_new(k, vec![1.0, 3.0, 0.0, 0.0, 0.0, 2.0, 0.0, 0.0]).expect("valid");
        assert_eq!(BoundaryMap::input(&f, [0, 0, 4, 2]), vec![2.0, 0.0]);
    }

    #[test]
    fn misses_are_told_apart() {
        let seg = |p: Vec<u32>| Segment { pixels: p, bbox: [0; 4], mean_depth_m: 1.0, cuts: Vec::new() };
        let gt: Vec<u32> = (0..10).collect();
        let merged = vec![seg((0..30).collect())];
        assert_eq!(classify_miss(&merged, &gt), Miss::Merged);
        let split = vec![seg((0..4).collect()), seg((4..8).collect())];
        assert_eq!(classify_miss(&split, &gt), Miss::Split);
        let lost = vec![seg((0..3).collect()), seg((20..40).collect())];
        assert_eq!(classify_miss(&lost, &gt), Miss::Lost);
    }

    #[test]
    fn scores_are_one_to_one() {
        let seg = |p: Vec<u32>| Segment { pixels: p, bbox: [0; 4], mean_depth_m: 1.0, cuts: Vec::new() };
        let gt = vec![vec![1, 2, 3, 4], vec![10, 11]];
        let s = vec![seg(vec![1, 2, 3]), seg(vec![1, 2, 3, 4]), seg(vec![20, 21])];
        assert_eq!(segmentation_scores(&s, &gt, 0.5), (1, 3, 2));
    }
}
