//! One frame → verified pose candidates: the stages `zerobp estimate` and
//! the daemon share (bin → segmentation → PAC registration per segment →
//! verification → duplicate suppression).
//!
//! The part's registration model is built once from the prepared-model
//! store's surface samples (or from a mesh file) and kept in memory, so a
//! cycle only pays for the scene side.

use std::path::Path;

use anyhow::{Context, Result};
use nalgebra::{Point3, Vector3};
use zerobp_cad::load::{Units, load_mesh};
use zerobp_cad::store::{ModelBody, PrepareParams, prepare_body};
use zerobp_core::bin::{BinDetection, BinParams, BinPrior, localize_bin};
use zerobp_core::depth::DepthFrame;
use zerobp_core::pac::{FpfhBackend, PacModel, PacParams, register};
use zerobp_core::segment::{Segment, SegmentParams, segment_depth};
use zerobp_core::spatial::KdTree3;
use zerobp_core::symmetry::Symmetries;
use zerobp_core::transform::Rigid3;
use zerobp_core::verify::{suppress_duplicates, verify_pose};
use zerobp_learned::{LearnedModel, LearnedParams, PacGraphs};

/// Which registration backend a part uses.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum Backend {
    /// Handcrafted FPFH descriptors (`zerobp_core::pac`).
    #[default]
    Fpfh,
    /// The learned PAC network through ONNX Runtime (`zerobp_learned`);
    /// `int8`: the static-QDQ int8 graphs.
    Learned { int8: bool },
}

/// The learned side of a part: the shared sessions and the model's
/// backbone features (computed once per CAD model).
#[derive(Debug, Clone)]
pub struct LearnedPart {
    pub graphs: std::sync::Arc<PacGraphs>,
    pub model: std::sync::Arc<LearnedModel>,
    pub params: LearnedParams,
}

impl LearnedPart {
    /// Runs the model-side backbone of `body` on `graphs`.
    pub fn from_body(graphs: &std::sync::Arc<PacGraphs>, body: &ModelBody, what: &str) -> Result<Self> {
        let params = LearnedParams::default();
        let model = LearnedModel::with_cache(
            graphs,
            &body.samples.points,
            &body.samples.normals,
            body.diameter_m,
            &params,
            &body.descriptors,
        )
        .with_context(|| format!("learned model of {what}"))?;
        Ok(Self { graphs: graphs.clone(), model: std::sync::Arc::new(model), params })
    }
}

/// A part ready for registration.
#[derive(Debug)]
pub struct PartModel {
    /// Set: register with the learned backend (FPFH stays the fallback).
    pub learned: Option<LearnedPart>,
    pub pac: PacModel,
    /// Fine points and normals in the model frame, metres: for verification
    /// and overlays.
    pub points: Vec<Point3<f64>>,
    pub normals: Vec<Vector3<f64>>,
    /// k-d tree over `points`.
    pub tree: KdTree3,
    /// The store's dense surface samples (model frame): the fine check that
    /// tells a pose from its near-symmetric twin.
    pub dense_points: Vec<Point3<f64>>,
    pub dense_normals: Vec<Vector3<f64>>,
    pub dense_tree: KdTree3,
    /// Rotations (`model_from_model`) that map most of the surface onto
    /// itself without being symmetries: a hole or a boss on one side only.
    /// A registered pose is checked against each of these twins.
    pub near_symmetries: Vec<Rigid3>,
    pub diameter_m: f64,
    pub symmetries: Symmetries,
}

impl PartModel {
    /// From a prepared body (the store's cache).
    pub fn from_body(body: &ModelBody, params: &PacParams, what: &str) -> Result<Self> {
        // The store caches the CAD side's FPFH descriptors at prepare time.
        let version = zerobp_core::pac::fpfh_cache_version(params);
        let cached: Vec<Vec<f32>> = body
            .descriptors
            .iter()
            .find(|b| b.backend == "fpfh" && b.backend_version == version && b.dim > 0)
            .map(|b| b.data.chunks(b.dim as usize).map(<[f32]>::to_vec).collect())
            .unwrap_or_default();
        let backend = zerobp_core::pac::Precomputed { inner: &FpfhBackend, rows: &cached };
        let pac = PacModel::new(&body.samples.points, &body.samples.normals, body.diameter_m, &backend, params)
            .with_context(|| format!("PAC model of {what}"))?;
        let points = pac.fine_points_in_model();
        let normals = pac.fine_normals().to_vec();
        let near_symmetries = body.mesh().map(|m| near_symmetries(&m, &body.symmetries)).unwrap_or_default();
        tracing::info!(part = %what, near_symmetries = near_symmetries.len(), "registration model ready");
        Ok(Self {
            learned: None,
            pac,
            tree: KdTree3::new(&points),
            dense_tree: KdTree3::new(&body.samples.points),
            dense_points: body.samples.points.clone(),
            dense_normals: body.samples.normals.clone(),
            near_symmetries,
            points,
            normals,
            diameter_m: body.diameter_m,
            symmetries: body.symmetries.clone(),
        })
    }

    /// From a mesh file in millimetres (prepared on the fly, not cached),
    /// with the learned backend attached when `graphs` is given.
    pub fn from_mesh_with(path: &Path, params: &PacParams, graphs: Option<&std::sync::Arc<PacGraphs>>) -> Result<Self> {
        let mesh = load_mesh(path, Units::Millimetres)?.mesh;
        let body =
            prepare_body(&mesh, &PrepareParams::default()).with_context(|| format!("preparing {}", path.display()))?;
        let what = path.display().to_string();
        let mut part = Self::from_body(&body, params, &what)?;
        if let Some(g) = graphs {
            // A part the network cannot take (e.g. its pyramid exceeds the
            // model sizes) keeps the FPFH backend.
            match LearnedPart::from_body(g, &body, &what) {
                Ok(l) => part.learned = Some(l),
                Err(e) => {
                    tracing::warn!(part = %what, error = format!("{e:#}"), "learned backend unavailable for this part, using FPFH")
                }
            }
        }
        Ok(part)
    }
}

/// Sees each registered segment's index and camera-frame points.
pub type SegmentHook<'a> = dyn FnMut(usize, &[Point3<f64>]) -> Result<()> + 'a;

/// A verified pose of one instance.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Candidate {
    pub camera_from_model: Rigid3,
    /// Verification score × √(inlier fraction), 0..1.
    pub score: f64,
}

/// Bin localisation and segmentation; `diameter_m` of the expected part
/// sets the smallest segment (2 % of its projected bounding square at the
/// bin floor's depth).
pub fn segment_frame(
    df: &DepthFrame,
    prior: &BinPrior,
    diameter_m: Option<f64>,
    mut params: SegmentParams,
    what: &str,
) -> Result<(BinDetection, Vec<Segment>)> {
    let det = localize_bin(df, prior, &BinParams::default()).with_context(|| format!("bin of {what}"))?;
    if let Some(d) = diameter_m {
        let z = det.bin.camera_from_bin.translation.vector.norm();
        params.min_pixels = min_segment_pixels(df, d, z, params.min_pixels);
    }
    let segs = segment_depth(df, &det.roi, &params);
    Ok((det, segs))
}

/// The smallest segment worth registering for a part of `diameter_m` at
/// depth `z_m`: 2 % of its projected bounding square, and `floor` pixels.
fn min_segment_pixels(df: &DepthFrame, diameter_m: f64, z_m: f64, floor: usize) -> usize {
    let side_px = diameter_m * df.intrinsics.fx / z_m.max(0.1);
    floor.max((0.02 * side_px * side_px) as usize)
}

/// How one frame's segments are registered.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RegisterParams {
    /// Segments registered in the first pass (largest first).
    pub max_instances: usize,
    /// Further registrations of the second pass: segments merged with the
    /// fragments a pose explains, and the parts of a segment a pose leaves
    /// unexplained.
    pub max_second_pass: usize,
    /// Worker threads for the registrations (FPFH backend; the learned
    /// backend runs one at a time with its own intra-op threads).
    pub threads: usize,
}

impl RegisterParams {
    /// `max_instances` first-pass segments, half as many second-pass
    /// registrations, one thread per core.
    pub fn new(max_instances: usize) -> Self {
        let threads = std::thread::available_parallelism().map_or(1, |n| n.get()).min(8);
        Self { max_instances, max_second_pass: max_instances.div_ceil(2), threads }
    }
}

/// The rotations of `mesh` that pass a loose symmetry test — 90 % of the
/// surface within 3 % of the diameter, or 80 % within 5 % — but are not
/// among its `exact` symmetries.
fn near_symmetries(mesh: &zerobp_core::mesh::TriMesh, exact: &Symmetries) -> Vec<Rigid3> {
    if !exact.continuous.is_empty() {
        return Vec::new();
    }
    let mut out: Vec<Rigid3> = Vec::new();
    for (tolerance_frac, quantile) in [(0.03, 0.9), (0.05, 0.8)] {
        let loose = zerobp_core::symmetry::SymmetryParams {
            tolerance_frac,
            quantile,
            max_order: 12,
            probe_points: 600,
            reference_points: 8000,
            ..Default::default()
        };
        let found = zerobp_core::symmetry::detect_symmetries(mesh, &loose).discrete;
        for s in found.into_iter().chain(zerobp_core::symmetry::principal_turns(mesh, &loose)) {
            let known = |e: &Rigid3| e.rotation.angle_to(&s.rotation) < 0.05;
            if !exact.discrete.iter().any(known) && !out.iter().any(known) {
                out.push(s);
            }
        }
    }
    out
}

/// `pose` or one of its near-symmetric twins (each settled by ICP on
/// `points`), whichever agrees best with the frame at the dense samples'
/// resolution.
fn resolve_near_symmetry(df: &DepthFrame, points: &[Point3<f64>], model: &PartModel, pose: Rigid3) -> Rigid3 {
    if model.near_symmetries.is_empty() {
        return pose;
    }
    let fine = (0.01 * model.diameter_m).max(0.001);
    // Both ways: the model surface the camera resolves (within 70° of the
    // viewing ray) must lie on the measured depth or behind an occluder, and
    // the segment's own points must lie on the model. The first alone cannot
    // see a boss the twin hides on its far side: the real boss then only
    // looks like an occluder.
    let stride = (points.len() / 3000).max(1);
    let probe: Vec<Point3<f64>> = points.iter().step_by(stride).copied().collect();
    let score = |p: &Rigid3| {
        let on_model = model.dense_tree.count_within(&probe, &p.inverse(), fine) as f64 / probe.len().max(1) as f64;
        let v = zerobp_core::verify::verify_pose_facing(df, &model.dense_points, &model.dense_normals, p, fine, 0.34);
        v.score * on_model
    };
    let Ok(target) = zerobp_core::icp::PlaneTarget::new(&model.points, &model.normals) else { return pose };
    // A 4.5 %-of-d voxel grid settles a twin as well as 3 % did (0.479
    // against 0.484 AR on the dev suite) at 45 % of the ICP time.
    let Ok(vs) = zerobp_core::cloud::voxel_subsample(points, 0.045 * model.diameter_m) else { return pose };
    let icp = zerobp_core::icp::IcpParams {
        max_correspondence_m: 0.05 * model.diameter_m,
        ..zerobp_core::icp::IcpParams::for_diameter(model.diameter_m)
    };
    let mut best = (pose, score(&pose));
    for s in &model.near_symmetries {
        let twin = pose * s;
        let twin = zerobp_core::icp::icp_point_to_plane(&vs.points, &target, &twin.inverse(), &icp)
            .map(|r| r.target_from_source.inverse())
            .unwrap_or(twin);
        let sc = score(&twin);
        if sc > best.1 {
            best = (twin, sc);
        }
    }
    best.0
}

/// Registers `pixels` of `df` to `model` and verifies the pose against the
/// frame: (camera_from_model, score), or `None` when registration fails.
fn register_pixels(df: &DepthFrame, pixels: &[u32], model: &PartModel, params: &PacParams) -> Option<(Rigid3, f64)> {
    let pts: Vec<Point3<f64>> = pixels.iter().filter_map(|&i| df.point_at(i as usize)).collect();
    let r = match &model.learned {
        Some(l) => zerobp_learned::register(&l.model, &pts, &l.graphs, &l.params).or_else(|e| {
            tracing::debug!(error = %e, "learned registration failed, using FPFH");
            register(&model.pac, &pts, &FpfhBackend, params)
        }),
        None => register(&model.pac, &pts, &FpfhBackend, params),
    };
    let r = r.ok()?;
    let pose = resolve_near_symmetry(df, &pts, model, r.camera_from_model);
    let tol = (0.02 * model.diameter_m).max(0.002);
    let v = verify_pose(df, &model.points, &model.normals, &pose, tol);
    Some((pose, v.score * r.inlier_fraction.sqrt()))
}

/// `f` over `items` on up to `threads` scoped threads, in order; an item is
/// skipped (`None`) once `should_stop` says so.
fn par_map<T: Sync, R: Send>(
    items: &[T],
    threads: usize,
    should_stop: &(dyn Fn() -> bool + Sync),
    f: &(dyn Fn(&T) -> Option<R> + Sync),
) -> Vec<Option<R>> {
    let threads = threads.clamp(1, items.len().max(1));
    if threads == 1 {
        return items.iter().map(|t| if should_stop() { None } else { f(t) }).collect();
    }
    let next = std::sync::atomic::AtomicUsize::new(0);
    let slots: Vec<std::sync::Mutex<Option<R>>> = items.iter().map(|_| std::sync::Mutex::new(None)).collect();
    std::thread::scope(|scope| {
        for _ in 0..threads {
            scope.spawn(|| {
                loop {
                    let k = next.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
                    if k >= items.len() || should_stop() {
                        break;
                    }
                    let r = f(&items[k]);
                    *slots[k].lock().unwrap_or_else(std::sync::PoisonError::into_inner) = r;
                }
            });
        }
    });
    slots.into_iter().map(|m| m.into_inner().unwrap_or_else(std::sync::PoisonError::into_inner)).collect()
}

/// The pixels of `pixels` whose points lie on the model surface posed at
/// `camera_from_model` (within `tol_m` of a fine model point).
fn explained(df: &DepthFrame, pixels: &[u32], tree: &KdTree3, camera_from_model: &Rigid3, tol_m: f64) -> Vec<bool> {
    let inv = camera_from_model.inverse();
    pixels.iter().map(|&i| df.point_at(i as usize).is_some_and(|p| tree.has_within(&(inv * p), tol_m))).collect()
}

/// 4-connected components of a sorted pixel set, largest first.
fn components(pixels: &[u32], width: u32) -> Vec<Vec<u32>> {
    let index: std::collections::HashMap<u32, usize> = pixels.iter().enumerate().map(|(k, &p)| (p, k)).collect();
    let mut label = vec![usize::MAX; pixels.len()];
    let mut out: Vec<Vec<u32>> = Vec::new();
    let mut stack = Vec::new();
    for start in 0..pixels.len() {
        if label[start] != usize::MAX {
            continue;
        }
        let id = out.len();
        label[start] = id;
        stack.push(start);
        let mut comp = Vec::new();
        while let Some(k) = stack.pop() {
            let p = pixels[k];
            comp.push(p);
            let (u, v) = (p % width, p / width);
            let neighbours =
                [(u > 0).then(|| p - 1), (u + 1 < width).then(|| p + 1), (v > 0).then(|| p - width), Some(p + width)];
            for q in neighbours.into_iter().flatten() {
                if let Some(&j) = index.get(&q)
                    && label[j] == usize::MAX
                {
                    label[j] = id;
                    stack.push(j);
                }
            }
        }
        comp.sort_unstable();
        out.push(comp);
    }
    out.sort_by_key(|c| std::cmp::Reverse(c.len()));
    out
}

/// Sorted union of sorted pixel lists.
fn union_sorted(lists: &[&[u32]]) -> Vec<u32> {
    let mut all: Vec<u32> = lists.iter().flat_map(|l| l.iter().copied()).collect();
    all.sort_unstable();
    all.dedup();
    all
}

/// A first-pass pose scored below this explains too little of its segment:
/// the segment is split at its boundaries for the second pass.
const FAILED_SCORE: f64 = 0.15;
/// The largest pieces of such a split that are registered.
const PIECES_PER_SPLIT: usize = 2;

/// Registers the frame's segments to `model` in two passes, verifies each
/// pose against the depth and drops duplicates.
///
/// Zero-shot segmentation errs both ways: a part with a concave crease
/// splits into fragments, and two parts meeting smoothly stay one segment.
/// A registered pose says which pixels are the part, so the first pass's
/// poses repair both: a segment mostly explained by a better-scored pose of
/// a neighbour is that neighbour's fragment — the two are registered again
/// as one — and the pixels a good pose leaves unexplained, when they form a
/// part-sized piece, are registered as a segment of their own. A segment
/// whose own pose fails verification is split where its boundaries are
/// mostly concave ([`split_by_boundaries`](zerobp_core::segment::split_by_boundaries))
/// and its largest pieces are registered.
///
/// `should_stop` is polled between registrations (a cancelled cycle stops
/// early). Returns the kept candidates, best first, and the number of
/// registrations. `on_segment` sees each first-pass segment's index and
/// camera-frame points (for exports).
pub fn register_segments(
    df: &DepthFrame,
    segs: &[Segment],
    model: &PartModel,
    params: &PacParams,
    rp: &RegisterParams,
    should_stop: &(dyn Fn() -> bool + Sync),
    on_segment: &mut SegmentHook<'_>,
) -> Result<(Vec<Candidate>, usize)> {
    // Every segment may be a fragment; the largest are registered.
    let first: Vec<&[u32]> = segs.iter().map(|s| s.pixels.as_slice()).collect();
    let n_first = first.len().min(rp.max_instances);
    for (k, pixels) in first.iter().take(n_first).enumerate() {
        let pts: Vec<Point3<f64>> = pixels.iter().filter_map(|&i| df.point_at(i as usize)).collect();
        on_segment(k, &pts)?;
    }
    let threads = if model.learned.is_some() { 1 } else { rp.threads };
    let reg = |pixels: &&[u32]| register_pixels(df, pixels, model, params);
    let mut poses: Vec<Option<(Rigid3, f64)>> = par_map(&first[..n_first], threads, should_stop, &reg);
    poses.resize(first.len(), None);
    let mut registrations = poses.iter().filter(|p| p.is_some()).count();

    let centroids: Vec<Vector3<f64>> = first
        .iter()
        .map(|px| {
            let (sum, n) = px
                .iter()
                .filter_map(|&i| df.point_at(i as usize))
                .fold((Vector3::zeros(), 0usize), |(s, n), p| (s + p.coords, n + 1));
            sum / n.max(1) as f64
        })
        .collect();
    // Second pass: merges and remainders, from believable poses only.
    let believable = 0.3;
    let tol = 0.05 * model.diameter_m;
    let mut fragment_of: Vec<Option<usize>> = vec![None; first.len()];
    let mut merged: Vec<Vec<usize>> = vec![Vec::new(); first.len()];
    let mut remainders: Vec<Vec<u32>> = Vec::new();
    let mut order: Vec<usize> = (0..first.len()).filter(|&i| poses[i].is_some_and(|p| p.1 >= believable)).collect();
    order.sort_by(|&a, &b| poses[b].map_or(0.0, |p| p.1).total_cmp(&poses[a].map_or(0.0, |p| p.1)));
    for &i in &order {
        if fragment_of[i].is_some() || should_stop() {
            continue;
        }
        let (pose, score) = poses[i].unwrap_or((Rigid3::identity(), 0.0));
        for j in 0..first.len() {
            if j == i || fragment_of[j].is_some() || poses[j].is_some_and(|p| p.1 >= score) {
                continue;
            }
            // Only segments within reach of the part, probed sparsely.
            if (centroids[j] - pose.translation.vector).norm() > model.diameter_m {
                continue;
            }
            let probe: Vec<u32> = first[j].iter().step_by(4).copied().collect();
            let e = explained(df, &probe, &model.tree, &pose, tol);
            if e.iter().filter(|&&x| x).count() * 10 >= 6 * e.len() {
                fragment_of[j] = Some(i);
                merged[i].push(j);
            }
        }
        // What the pose leaves of its own segment, in connected pieces of at
        // least a fifth of the pixels the pose explains.
        let e = explained(df, first[i], &model.tree, &pose, tol);
        let n_explained = e.iter().filter(|&&x| x).count();
        let rest: Vec<u32> = first[i].iter().zip(&e).filter(|&(_, &x)| !x).map(|(&p, _)| p).collect();
        for c in components(&rest, df.width()) {
            if c.len() * 5 >= n_explained && c.len() >= 150 {
                remainders.push(c);
            }
        }
    }
    // A segment no pose explains (its own registration failed
    // verification) may join several parts: split at its boundaries, while
    // the second pass has room after the merges and remainders.
    let room = rp.max_second_pass.saturating_sub(merged.iter().filter(|m| !m.is_empty()).count() + remainders.len());
    let mut splits: Vec<Vec<u32>> = Vec::new();
    let defaults = SegmentParams::default();
    for i in 0..n_first {
        if splits.len() >= room || should_stop() {
            break;
        }
        if fragment_of[i].is_some() || poses[i].is_some_and(|p| p.1 >= FAILED_SCORE) {
            continue;
        }
        let sp = SegmentParams {
            min_pixels: min_segment_pixels(df, model.diameter_m, segs[i].mean_depth_m, defaults.min_pixels),
            ..defaults
        };
        let pieces = zerobp_core::segment::split_by_boundaries(df, first[i], &sp);
        if pieces.len() >= 2 {
            splits.extend(pieces.into_iter().take(PIECES_PER_SPLIT).map(|p| p.pixels));
        }
    }
    // Each merge competes with the pose it grew from; remainders are new.
    let mut second: Vec<(Option<usize>, Vec<u32>)> = Vec::new();
    for (i, m) in merged.iter().enumerate() {
        if !m.is_empty() {
            let mut lists: Vec<&[u32]> = vec![first[i]];
            lists.extend(m.iter().map(|&j| first[j]));
            second.push((Some(i), union_sorted(&lists)));
        }
    }
    let n_merges = second.len();
    let n_remainders = remainders.len();
    let n_splits = splits.len();
    second.extend(remainders.into_iter().map(|r| (None, r)));
    second.extend(splits.into_iter().map(|r| (None, r)));
    second.truncate(rp.max_second_pass);
    let reg2 = |s: &(Option<usize>, Vec<u32>)| register_pixels(df, &s.1, model, params);
    let again = par_map(&second, threads, should_stop, &reg2);
    registrations += again.iter().filter(|p| p.is_some()).count();
    // A fragment's own pose gives way once its merge was registered.
    for (j, f) in fragment_of.iter().enumerate() {
        if f.is_some_and(|i| second.iter().any(|s| s.0 == Some(i))) {
            poses[j] = None;
        }
    }
    for ((grown_from, _), r) in second.iter().zip(again) {
        let Some(r) = r else { continue };
        match grown_from {
            Some(i) if poses[*i].is_some_and(|p| p.1 >= r.1) => {}
            Some(i) => poses[*i] = Some(r),
            None => poses.push(Some(r)),
        }
    }
    tracing::debug!(
        segments = first.len(),
        registered = n_first,
        merges = n_merges,
        remainders = n_remainders,
        splits = n_splits,
        second_pass = second.len(),
        "registration passes"
    );
    let poses: Vec<(Rigid3, f64)> = poses.into_iter().flatten().collect();
    let keep = suppress_duplicates(
        &poses,
        0.1 * model.diameter_m,
        0.5,
        !model.symmetries.continuous.is_empty(),
        &model.symmetries.discrete,
    );
    let mut out: Vec<Candidate> =
        keep.into_iter().map(|k| Candidate { camera_from_model: poses[k].0, score: poses[k].1 }).collect();
    out.sort_by(|a, b| b.score.total_cmp(&a.score));
    Ok((out, registrations))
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
    let mut img = crate::segment::depth_gray(df, dim);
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

#[cfg(test)]
mod tests {
    use super::*;
    use zerobp_core::camera::Intrinsics;
    use zerobp_core::mesh::TriMesh;

    /// A 60 × 40 × 8 mm plate with a 10 mm boss on one side, off centre: its
    /// half turns map almost all of the surface onto itself.
    fn plate_with_boss() -> TriMesh {
        let mm = |x: f64, y: f64, z: f64| Point3::new(x / 1000.0, y / 1000.0, z / 1000.0);
        TriMesh::cuboid(mm(-30.0, -20.0, -4.0), mm(30.0, 20.0, 4.0))
            .merged(&TriMesh::cuboid(mm(10.0, -5.0, 4.0), mm(20.0, 5.0, 10.0)))
    }

    /// A noise-free depth frame of `mesh` at `camera_from_model` by splatting
    /// a dense surface sample into a z-buffer.
    fn render(mesh: &TriMesh, camera_from_model: &Rigid3) -> DepthFrame {
        let k = Intrinsics { width: 320, height: 240, fx: 600.0, fy: 600.0, cx: 160.0, cy: 120.0 };
        let mut z = vec![0f32; 320 * 240];
        for p in mesh.sample_surface(400_000, 3).points {
            let pc = camera_from_model * p;
            let Some(px) = k.project(&pc) else { continue };
            let (u, v) = (px.x.round(), px.y.round());
            if u < 0.0 || v < 0.0 || u >= 320.0 || v >= 240.0 {
                continue;
            }
            let i = v as usize * 320 + u as usize;
            if z[i] == 0.0 || (pc.z as f32) < z[i] {
                z[i] = pc.z as f32;
            }
        }
        DepthFrame::try_new(k, z).expect("valid depth")
    }

    #[test]
    fn a_flipped_twin_is_turned_back() {
        let mesh = plate_with_boss();
        let body = prepare_body(&mesh, &PrepareParams::default()).expect("prepared");
        let model = PartModel::from_body(&body, &PacParams::default(), "plate").expect("model");
        assert!(body.symmetries.is_asymmetric(), "{}", body.symmetries.summary());
        assert!(!model.near_symmetries.is_empty(), "the half turns of the plate are near-symmetries");
        let truth = Rigid3::from_parts(
            nalgebra::Translation3::new(0.01, -0.005, 0.4),
            // Boss side towards the camera (model +z against the optical axis).
            nalgebra::UnitQuaternion::from_euler_angles(std::f64::consts::PI + 0.3, -0.2, 0.4),
        );
        let df = render(&mesh, &truth);
        let points: Vec<Point3<f64>> = (0..df.depth_m().len()).filter_map(|i| df.point_at(i)).collect();
        for twin in &model.near_symmetries {
            let start = truth * twin;
            let resolved = resolve_near_symmetry(&df, &points, &model, start);
            let angle = resolved.rotation.angle_to(&truth.rotation).to_degrees();
            let shift = (resolved.translation.vector - truth.translation.vector).norm() * 1000.0;
            assert!(angle < 3.0 && shift < 2.0, "from a twin: {angle:.1}° {shift:.1} mm off");
        }
        // The right pose stays.
        let kept = resolve_near_symmetry(&df, &points, &model, truth);
        assert!(kept.rotation.angle_to(&truth.rotation).to_degrees() < 3.0);
    }

    #[test]
    fn components_are_four_connected_and_largest_first() {
        // Width 10: a 2 × 2 block at (0, 0) and a 3-pixel row at (5..8, 3);
        // pixel 9 (end of row 0) does not join 10 (start of row 1).
        let mut pixels = vec![0, 1, 10, 11, 35, 36, 37, 9];
        pixels.sort_unstable();
        let c = components(&pixels, 10);
        assert_eq!(c, vec![vec![0, 1, 10, 11], vec![35, 36, 37], vec![9]]);
        assert_eq!(union_sorted(&[&[1, 3, 5], &[2, 3, 9]]), vec![1, 2, 3, 5, 9]);
    }

    #[test]
    fn par_map_keeps_order_and_stops() {
        let items: Vec<u32> = (0..50).collect();
        let out = par_map(&items, 3, &|| false, &|x: &u32| Some(x * 2));
        assert_eq!(out, items.iter().map(|x| Some(x * 2)).collect::<Vec<_>>());
        let none = par_map(&items, 2, &|| true, &|x: &u32| Some(*x));
        assert!(none.iter().all(Option::is_none));
    }
}
