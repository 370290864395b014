//! Position-Aware Correspondence (PAC) registration of a scene instance to
//! a CAD model, behind a descriptor-backend trait.
//!
//! The method (ZeroBP, see REFERENCE.md): coarse superpoints with patch
//! descriptors; an initial pose from the top-K cosine-similar superpoint
//! pairs by weighted SVD; then N alternate refinement steps, each encoding
//! every superpoint by its direction from the object centre under the
//! current pose — v_s = normalize(p_s − t), v_o = normalize(R q_o) — and
//! reweighting the similarity by their consistency (v_s·v_o + 1)/2 before
//! re-solving; then hypothesis-and-verify on fine correspondences inside
//! matched patches (one pose per superpoint pair, the pose with the most
//! inliers wins) and a final point-to-plane ICP.
//!
//! The key decision is the seam: everything with a data-dependent shape
//! (top-K, patches, SVD, verification, ICP) is here, and a backend only
//! supplies descriptors and the position-aware similarity of one layer. The
//! handcrafted backend (FPFH) multiplies cosine similarity by the
//! consistency term; the learned backend runs the PA cross-attention layer
//! there. The CAD side is computed once per model ([`PacModel`]).

use nalgebra::{Point3, Vector3};
use serde::{Deserialize, Serialize};
use thiserror::Error;

use crate::geometry::cloud::{farthest_point_sample, normals_pca, voxel_subsample};
use crate::geometry::spatial::{KdTree3, RadiusGrid};
use crate::geometry::transform::Rigid3;
use crate::geometry::wsvd::wsvd;
use crate::registration::fpfh::fpfh;
use crate::registration::icp::{IcpParams, IcpReport, PlaneTarget, icp_point_to_plane};

/// Direction encodings of one layer: `v_s` per scene superpoint and `v_o`
/// per model superpoint (unit vectors, camera frame).
pub type Directions<'a> = (&'a [Vector3<f64>], &'a [Vector3<f64>]);

/// Descriptors of fine points, and the similarity of one position-aware
/// layer between coarse superpoints: the handcrafted side of [`register`].
pub trait DescriptorBackend {
    /// Backend id, cached with the model's descriptors.
    fn name(&self) -> &str;
    /// L2-normalised descriptors of `points` (with unit `normals`), one row
    /// per point; `voxel_m` is the fine sampling step.
    fn describe(&self, points: &[Point3<f64>], normals: &[Vector3<f64>], voxel_m: f64) -> Vec<Vec<f32>>;
    /// Similarity of scene superpoint i and model superpoint j at layer
    /// `layer` (row-major, `scene.len() × model.len()`), given their
    /// descriptors and direction encodings (`v_s[i]`, `v_o[j]`, unit, camera
    /// frame); `None` directions = the first layer. The default is the
    /// cosine, reweighted by [`position_consistency`] when directions are
    /// given.
    fn layer_similarity(
        &self,
        _layer: usize,
        scene: &[Vec<f32>],
        model: &[Vec<f32>],
        directions: Option<Directions<'_>>,
    ) -> Vec<f32> {
        let mut sim = cosine(scene, model);
        if let Some((vs, vo)) = directions {
            reweight_by_position(&mut sim, vs, vo);
        }
        sim
    }
}

/// The PAC steps both backends share — the handcrafted one here in
/// [`register`], the learned one in `zerobp-learned` — so that each exists
/// once: cosine similarity, top-K pairs, the weighted SVD of pairs, the
/// direction encoding and its consistency, and the fine hypothesis of one
/// matched patch pair.
///
/// Dot product of two descriptor rows (the cosine of L2-normalised rows).
pub fn dot(a: &[f32], b: &[f32]) -> f32 {
    a.iter().zip(b).map(|(x, y)| x * y).sum()
}

/// Row-major `scene.len() × model.len()` matrix of the rows' dot products.
pub fn cosine<A: AsRef<[f32]>, B: AsRef<[f32]>>(scene: &[A], model: &[B]) -> Vec<f32> {
    let mut out = Vec::with_capacity(scene.len() * model.len());
    for a in scene {
        out.extend(model.iter().map(|b| dot(a.as_ref(), b.as_ref())));
    }
    out
}

/// The paper's position-aware factor (v_s·v_o + 1)/2: 1 when the two
/// directions agree, 0 when they are opposite.
pub fn position_consistency(v_s: &Vector3<f64>, v_o: &Vector3<f64>) -> f32 {
    ((v_s.dot(v_o) + 1.0) / 2.0) as f32
}

/// Multiplies `sim` (row-major, `vs.len() × vo.len()`) by the consistency
/// of the direction encodings.
pub fn reweight_by_position(sim: &mut [f32], vs: &[Vector3<f64>], vo: &[Vector3<f64>]) {
    let cols = vo.len();
    for (i, row) in sim.chunks_mut(cols.max(1)).enumerate().take(vs.len()) {
        for (j, s) in row.iter_mut().enumerate() {
            *s *= position_consistency(&vs[i], &vo[j]);
        }
    }
}

/// The directional positional encoding under `pose` (camera_from_centred):
/// v_s = normalize(p − t) per scene point, v_o = normalize(R q) per
/// (centred) model point.
pub fn directions(
    scene: &[Point3<f64>],
    model: &[Point3<f64>],
    pose: &Rigid3,
) -> (Vec<Vector3<f64>>, Vec<Vector3<f64>>) {
    let t = pose.translation.vector;
    let vs = scene.iter().map(|p| (p.coords - t).try_normalize(1e-12).unwrap_or_else(Vector3::z)).collect();
    let vo = model.iter().map(|q| (pose.rotation * q.coords).try_normalize(1e-12).unwrap_or_else(Vector3::z)).collect();
    (vs, vo)
}

/// The `k` largest entries of a row-major matrix with `cols` columns, as
/// (row, column, value), best first; ties by row, then column.
pub fn top_pairs(sim: &[f32], cols: usize, k: usize) -> Vec<(usize, usize, f32)> {
    let cols = cols.max(1);
    let mut all: Vec<(usize, usize, f32)> = sim.iter().enumerate().map(|(n, &s)| (n / cols, n % cols, s)).collect();
    let k = k.min(all.len());
    if k == 0 {
        return Vec::new();
    }
    all.select_nth_unstable_by(k - 1, |a, b| b.2.total_cmp(&a.2));
    all.truncate(k);
    all.sort_by(|a, b| b.2.total_cmp(&a.2).then(a.0.cmp(&b.0)).then(a.1.cmp(&b.1)));
    all
}

/// Weighted SVD with weights max(s, 0), uniform when they all vanish (as
/// the network was trained): `dst ≈ T · src`.
pub fn solve_weighted(src: &[Point3<f64>], dst: &[Point3<f64>], w: &[f64]) -> Option<Rigid3> {
    wsvd(src, dst, Some(w)).or_else(|_| wsvd(src, dst, None)).ok()
}

/// camera_from_centred from `pairs` (scene index, model index, similarity)
/// of `scene` and `model` points by [`solve_weighted`].
pub fn solve_pairs(pairs: &[(usize, usize, f32)], scene: &[Point3<f64>], model: &[Point3<f64>]) -> Option<Rigid3> {
    let src: Vec<Point3<f64>> = pairs.iter().map(|&(_, j, _)| model[j]).collect();
    let dst: Vec<Point3<f64>> = pairs.iter().map(|&(i, _, _)| scene[i]).collect();
    let w: Vec<f64> = pairs.iter().map(|&(_, _, s)| f64::from(s.max(0.0))).collect();
    solve_weighted(&src, &dst, &w)
}

/// The fine hypothesis of one matched patch pair: each scene point of
/// `scene_patch` is matched to its most similar point of `model_patch`
/// (`similarity(scene index, model index)`), and the pairs, weighted by
/// that similarity, are solved by [`solve_weighted`]. `None` when a patch
/// has fewer than 3 points or the pairs are degenerate.
pub fn patch_hypothesis(
    scene_patch: &[usize],
    model_patch: &[usize],
    scene: &[Point3<f64>],
    model: &[Point3<f64>],
    similarity: impl Fn(usize, usize) -> f32,
) -> Option<Rigid3> {
    if scene_patch.len() < 3 || model_patch.len() < 3 {
        return None;
    }
    let mut src = Vec::with_capacity(scene_patch.len());
    let mut dst = Vec::with_capacity(scene_patch.len());
    let mut w = Vec::with_capacity(scene_patch.len());
    for &a in scene_patch {
        let (best, s) = model_patch
            .iter()
            .map(|&b| (b, similarity(a, b)))
            .max_by(|x, y| x.1.total_cmp(&y.1))
            .unwrap_or((model_patch[0], 0.0));
        src.push(model[best]);
        dst.push(scene[a]);
        w.push(f64::from(s.max(0.0)));
    }
    solve_weighted(&src, &dst, &w)
}

/// Descriptors computed earlier for the same points — the CAD side cached
/// in the prepared-model store — with `inner` computing them when the rows
/// do not fit the points (and doing everything else).
pub struct Precomputed<'a> {
    pub inner: &'a dyn DescriptorBackend,
    pub rows: &'a [Vec<f32>],
}

impl std::fmt::Debug for Precomputed<'_> {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Precomputed").field("backend", &self.inner.name()).field("rows", &self.rows.len()).finish()
    }
}

impl DescriptorBackend for Precomputed<'_> {
    fn name(&self) -> &str {
        self.inner.name()
    }

    fn describe(&self, points: &[Point3<f64>], normals: &[Vector3<f64>], voxel_m: f64) -> Vec<Vec<f32>> {
        if self.rows.len() == points.len() { self.rows.to_vec() } else { self.inner.describe(points, normals, voxel_m) }
    }

    fn layer_similarity(
        &self,
        layer: usize,
        scene: &[Vec<f32>],
        model: &[Vec<f32>],
        directions: Option<Directions<'_>>,
    ) -> Vec<f32> {
        self.inner.layer_similarity(layer, scene, model, directions)
    }
}

/// A learned (or handcrafted) descriptor set cached with the model, so the
/// backbone runs once per CAD model, at install time.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct DescriptorBlock {
    /// Which backend produced it (e.g. `fpfh`, `pac-int8`).
    pub backend: String,
    /// The backend's version or model hash: a mismatch means recompute.
    pub backend_version: String,
    /// Pyramid stage the rows belong to.
    pub stage: u32,
    pub rows: u32,
    pub dim: u32,
    /// `rows × dim`, row-major.
    pub data: Vec<f32>,
}

/// The cache key of a model's FPFH descriptors: they depend on the fine
/// voxel (the points they describe) and on the descriptor's definition.
pub fn fpfh_cache_version(params: &PacParams) -> String {
    format!("fpfh-1;voxel_frac={:e}", params.voxel_frac)
}

/// The handcrafted backend: FPFH at 5 voxels.
#[derive(Debug, Clone, Copy, Default)]
pub struct FpfhBackend;

impl DescriptorBackend for FpfhBackend {
    fn name(&self) -> &str {
        "fpfh-v1"
    }
    fn describe(&self, points: &[Point3<f64>], normals: &[Vector3<f64>], voxel_m: f64) -> Vec<Vec<f32>> {
        fpfh(points, normals, 5.0 * voxel_m).into_iter().map(|d| d.to_vec()).collect()
    }
}

/// Settings of the matcher.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct PacParams {
    /// Fine voxel as a fraction of the diameter.
    pub voxel_frac: f64,
    /// Superpoints on the model (the scene gets proportionally fewer).
    pub model_superpoints: usize,
    /// Pairs used by each weighted SVD.
    pub top_k: usize,
    /// Alternate refinement steps (the paper's N = 3).
    pub refine_steps: usize,
    /// The position-consistency reweighting (off = the paper's "no PE").
    pub position_aware: bool,
    /// Superpoint pairs turned into pose hypotheses.
    pub hypotheses: usize,
    /// Inlier distance of hypothesis verification, in voxels.
    pub inlier_voxels: f64,
    /// Best distinct hypotheses refined by ICP (the coarse pass). The
    /// hypotheses' inlier ranking is a poor guide: on the dev suite the
    /// start that ends best is not among the first 8 in 44 % of
    /// registrations, and 8 starts (all fine) gave AR 0.700, 16 0.723, 24
    /// 0.753, 32 0.764, 48 0.762 (BENCHMARKS.md, "ICP from more starts").
    pub icp_starts: usize,
    /// Of those, the ones that agree best after the coarse pass get the
    /// fine pass (`>= icp_starts`: all of them). With 32 coarse starts, 8
    /// fine ones lose nothing on the dev suite (AR 0.764 both) for less
    /// time.
    pub fine_starts: usize,
}

impl Default for PacParams {
    fn default() -> Self {
        Self {
            voxel_frac: 0.03,
            model_superpoints: 96,
            top_k: 64,
            refine_steps: 3,
            position_aware: true,
            hypotheses: 128,
            inlier_voxels: 1.5,
            icp_starts: 32,
            fine_starts: 8,
        }
    }
}

/// Why registration failed.
#[derive(Debug, Error, Clone, PartialEq)]
pub enum PacError {
    #[error("{found} points after voxel subsampling, at least {required} needed")]
    TooFewPoints { found: usize, required: usize },
    #[error("no pose hypothesis could be solved (degenerate correspondences)")]
    NoHypothesis,
    #[error("model has {points} points but {normals} normals")]
    NormalsMismatch { points: usize, normals: usize },
}

/// One side of the matching: fine points, normals, descriptors, superpoints
/// and their patches. Model clouds are centred on their centroid.
#[derive(Debug, Clone)]
struct Side {
    points: Vec<Point3<f64>>,
    normals: Vec<Vector3<f64>>,
    desc: Vec<Vec<f32>>,
    coarse: Vec<usize>,
    patches: Vec<Vec<usize>>,
    coarse_desc: Vec<Vec<f32>>,
}

fn build_side(
    points: Vec<Point3<f64>>,
    normals: Vec<Vector3<f64>>,
    backend: &dyn DescriptorBackend,
    voxel: f64,
    superpoints: usize,
) -> Side {
    let desc = backend.describe(&points, &normals, voxel);
    let coarse = farthest_point_sample(&points, superpoints, 0);
    let coarse_pts: Vec<Point3<f64>> = coarse.iter().map(|&i| points[i]).collect();
    let tree = KdTree3::new(&coarse_pts);
    let mut patches = vec![Vec::new(); coarse.len()];
    for (i, p) in points.iter().enumerate() {
        if let Some(n) = tree.nearest(p) {
            patches[n.index].push(i);
        }
    }
    let dim = desc.first().map_or(0, Vec::len);
    let coarse_desc = patches
        .iter()
        .map(|patch| {
            let mut m = vec![0f32; dim];
            for &i in patch {
                for (a, b) in m.iter_mut().zip(&desc[i]) {
                    *a += b;
                }
            }
            let n = m.iter().map(|x| x * x).sum::<f32>().sqrt().max(1e-12);
            m.iter_mut().for_each(|x| *x /= n);
            m
        })
        .collect();
    Side { points, normals, desc, coarse, patches, coarse_desc }
}

/// The CAD side, prepared once per model and reused for every instance.
#[derive(Debug)]
pub struct PacModel {
    side: Side,
    /// Centroid of the model points (model frame): the origin of the
    /// direction encodings.
    centroid: Point3<f64>,
    pub diameter_m: f64,
    pub voxel_m: f64,
    tree: KdTree3,
    /// The fine points again, for the inlier counts at
    /// `inlier_voxels × voxel` (the same answers as `tree`'s, faster).
    inliers: RadiusGrid,
}

impl PacModel {
    /// From dense surface samples with normals (model frame, metres).
    pub fn new(
        samples: &[Point3<f64>],
        normals: &[Vector3<f64>],
        diameter_m: f64,
        backend: &dyn DescriptorBackend,
        params: &PacParams,
    ) -> Result<Self, PacError> {
        if samples.len() != normals.len() {
            return Err(PacError::NormalsMismatch { points: samples.len(), normals: normals.len() });
        }
        let voxel = params.voxel_frac * diameter_m;
        let vs = voxel_subsample(samples, voxel).map_err(|_| PacError::TooFewPoints { found: 0, required: 20 })?;
        // Each voxel keeps the normal of its first sample (CAD normals are exact).
        let mut vox_normals = vec![None; vs.points.len()];
        for (i, &a) in vs.assignment.iter().enumerate() {
            if a != u32::MAX && vox_normals[a as usize].is_none() {
                vox_normals[a as usize] = Some(normals[i]);
            }
        }
        let normals: Vec<Vector3<f64>> = vox_normals.into_iter().map(|n| n.unwrap_or_else(Vector3::z)).collect();
        if vs.points.len() < 20 {
            return Err(PacError::TooFewPoints { found: vs.points.len(), required: 20 });
        }
        let centroid =
            Point3::from(vs.points.iter().fold(Vector3::zeros(), |s, p| s + p.coords) / vs.points.len() as f64);
        let centred: Vec<Point3<f64>> = vs.points.iter().map(|p| Point3::from(p - centroid)).collect();
        let side = build_side(centred, normals, backend, voxel, params.model_superpoints);
        // ICP's nearest-point queries reach 0.15 d (the coarse pass).
        let tree = KdTree3::with_nearest_grid(&side.points, ICP_REACH_FRAC * diameter_m, voxel);
        let inliers = RadiusGrid::new(&side.points, params.inlier_voxels * voxel);
        Ok(Self { side, centroid, diameter_m, voxel_m: voxel, tree, inliers })
    }

    /// The fine points' descriptors (one row per fine point), for caching.
    pub fn descriptors(&self) -> &[Vec<f32>] {
        &self.side.desc
    }

    /// Fine model points (centred frame) — for ICP and verification.
    pub fn fine_points_in_model(&self) -> Vec<Point3<f64>> {
        self.side.points.iter().map(|p| p + self.centroid.coords).collect()
    }

    pub fn fine_normals(&self) -> &[Vector3<f64>] {
        &self.side.normals
    }
}

/// A registered instance.
#[derive(Debug, Clone, PartialEq)]
pub struct PacResult {
    pub camera_from_model: Rigid3,
    /// Scene fine points within the inlier distance of the model.
    pub inliers: usize,
    pub inlier_fraction: f64,
    pub icp: Option<IcpReport>,
}

/// Registers the scene instance `scene_points` (camera frame, metres) to
/// `model`. Returns `camera_from_model`.
pub fn register(
    model: &PacModel,
    scene_points: &[Point3<f64>],
    backend: &dyn DescriptorBackend,
    params: &PacParams,
) -> Result<PacResult, PacError> {
    let h = hypotheses(model, scene_points, backend, params)?;
    refine(model, &h.points, &h.scored, params)
}

/// [`register`] with `extra` pose hypotheses (`camera_from_model`, best
/// first) from another backend pooled with FPFH's: the two lists taken in
/// turn, `extra`'s first, so that ICP's distinct starts
/// ([`PacParams::icp_starts`]) come about half from each, and one ICP pass
/// and one two-sided agreement decide among them all. With no `extra` it is
/// [`register`], exactly.
pub fn register_pooled(
    model: &PacModel,
    scene_points: &[Point3<f64>],
    backend: &dyn DescriptorBackend,
    params: &PacParams,
    extra: &[Rigid3],
) -> Result<PacResult, PacError> {
    let h = hypotheses(model, scene_points, backend, params)?;
    let from_centred = Rigid3::translation(model.centroid.x, model.centroid.y, model.centroid.z);
    let mut pooled: Vec<(Rigid3, usize)> = Vec::with_capacity(h.scored.len() + extra.len());
    let mut ours = h.scored.iter();
    let mut theirs = extra.iter().map(|camera_from_model| (camera_from_model * from_centred, 0));
    loop {
        match (theirs.next(), ours.next()) {
            (None, None) => break,
            (a, b) => pooled.extend(a.into_iter().chain(b.copied())),
        }
    }
    refine(model, &h.points, &pooled, params)
}

/// FPFH's pose hypotheses for one scene instance, before ICP.
struct Hypotheses {
    /// The instance at the model's voxel (camera frame).
    points: Vec<Point3<f64>>,
    /// `camera_from_centred` with its inliers among a few hundred probes,
    /// best first.
    scored: Vec<(Rigid3, usize)>,
}

fn hypotheses(
    model: &PacModel,
    scene_points: &[Point3<f64>],
    backend: &dyn DescriptorBackend,
    params: &PacParams,
) -> Result<Hypotheses, PacError> {
    let voxel = model.voxel_m;
    let vs = voxel_subsample(scene_points, voxel).map_err(|_| PacError::TooFewPoints { found: 0, required: 20 })?;
    if vs.points.len() < 20 {
        return Err(PacError::TooFewPoints { found: vs.points.len(), required: 20 });
    }
    let normals = normals_pca(&vs.points, 10, &Point3::origin()).map_err(|_| PacError::NoHypothesis)?;
    let n_coarse = (params.model_superpoints * vs.points.len() / model.side.points.len().max(1))
        .clamp(8, params.model_superpoints);
    let scene = build_side(vs.points, normals, backend, voxel, n_coarse);
    let m = &model.side;

    // Initial pose from plain similarity, then the alternate refinement.
    let scene_coarse: Vec<Point3<f64>> = scene.coarse.iter().map(|&i| scene.points[i]).collect();
    let model_coarse: Vec<Point3<f64>> = m.coarse.iter().map(|&j| m.points[j]).collect();
    let cols = m.coarse_desc.len();
    let mut sim = backend.layer_similarity(0, &scene.coarse_desc, &m.coarse_desc, None);
    let mut pose = solve_pairs(&top_pairs(&sim, cols, params.top_k), &scene_coarse, &model_coarse);
    if params.position_aware {
        for layer in 1..=params.refine_steps {
            let Some(p) = pose else { break };
            let (v_s, v_o) = directions(&scene_coarse, &model_coarse, &p);
            sim = backend.layer_similarity(layer, &scene.coarse_desc, &m.coarse_desc, Some((&v_s, &v_o)));
            pose = solve_pairs(&top_pairs(&sim, cols, params.top_k), &scene_coarse, &model_coarse).or(pose);
        }
    }

    // Hypotheses: one per top superpoint pair from its fine correspondences.
    let mut hypotheses: Vec<Rigid3> = pose.into_iter().collect();
    for (i, j, _) in top_pairs(&sim, cols, params.hypotheses) {
        let similarity = |a: usize, b: usize| dot(&scene.desc[a], &m.desc[b]);
        if let Some(h) = patch_hypothesis(&scene.patches[i], &m.patches[j], &scene.points, &m.points, similarity) {
            hypotheses.push(h);
        }
    }
    let thr = params.inlier_voxels * voxel;
    // Ranking the hypotheses needs no more than a few hundred probes.
    let stride = (scene.points.len() / 400).max(1);
    let probe: Vec<Point3<f64>> = scene.points.iter().step_by(stride).copied().collect();
    let count = |points: &[Point3<f64>], model_from_scene: &Rigid3| {
        model.inliers.count_within_or_tree(&model.tree, points, model_from_scene, thr)
    };
    // None at all is [`refine`]'s `NoHypothesis`.
    let mut scored: Vec<(Rigid3, usize)> = hypotheses.iter().map(|h| (*h, count(&probe, &h.inverse()))).collect();
    scored.sort_by_key(|s| std::cmp::Reverse(s.1));
    Ok(Hypotheses { points: scene.points, scored })
}

/// ICP from the hypotheses `scored` (`camera_from_centred`, best first) on
/// the instance `points` at the model's voxel; the best refined start.
fn refine(
    model: &PacModel,
    points: &[Point3<f64>],
    scored: &[(Rigid3, usize)],
    params: &PacParams,
) -> Result<PacResult, PacError> {
    let voxel = model.voxel_m;
    let thr = params.inlier_voxels * voxel;
    let m = &model.side;
    let refine = RefineModel { points: &m.points, normals: &m.normals, tree: &model.tree };
    let best = refine_hypotheses(
        points,
        &refine,
        scored,
        voxel,
        thr,
        model.diameter_m,
        IcpStarts { coarse: params.icp_starts, fine: params.fine_starts },
    )
    .into_iter()
    .next()
    .ok_or(PacError::NoHypothesis)?;
    let to_model = Rigid3::translation(-model.centroid.x, -model.centroid.y, -model.centroid.z);
    let inliers_final =
        model.inliers.count_within_or_tree(&model.tree, points, &best.camera_from_centred.inverse(), thr);
    Ok(PacResult {
        camera_from_model: best.camera_from_centred * to_model,
        inliers: inliers_final,
        inlier_fraction: inliers_final as f64 / points.len() as f64,
        icp: best.icp,
    })
}

/// Why a registration failed, from whichever backend ran it.
pub type RegistrationError = Box<dyn std::error::Error + Send + Sync>;

/// **The registration seam**: one backend with its CAD side prepared,
/// registering scene instances to that part. The handcrafted FPFH backend
/// ([`FpfhRegistrar`]) and the learned network (`zerobp_learned`) implement
/// it; the pipeline picks one per part when the part is loaded and never
/// looks at which it is again.
pub trait Registrar: Send + Sync + std::fmt::Debug {
    /// Backend id for logs and reports (e.g. `fpfh`, `pac-int8`).
    fn name(&self) -> &str;
    /// Registers the scene instance `scene_points` (camera frame, metres):
    /// `camera_from_model` with its inliers.
    /// Called from several of the pipeline's threads at once (the trait is
    /// `Sync`): a backend with state that cannot be shared guards it itself.
    fn register(&self, scene_points: &[Point3<f64>]) -> Result<PacResult, RegistrationError>;
}

/// A shared backend is a backend (one part's FPFH side serving both as its
/// registrar and as the learned backend's fallback).
impl<T: Registrar + ?Sized> Registrar for std::sync::Arc<T> {
    fn name(&self) -> &str {
        (**self).name()
    }

    fn register(&self, scene_points: &[Point3<f64>]) -> Result<PacResult, RegistrationError> {
        (**self).register(scene_points)
    }
}

/// The handcrafted backend behind the seam: FPFH descriptors with
/// position-aware reweighting ([`register`]).
#[derive(Debug)]
pub struct FpfhRegistrar {
    pub model: PacModel,
    pub params: PacParams,
}

impl Registrar for FpfhRegistrar {
    fn name(&self) -> &str {
        "fpfh"
    }

    fn register(&self, scene_points: &[Point3<f64>]) -> Result<PacResult, RegistrationError> {
        Ok(register(&self.model, scene_points, &FpfhBackend, &self.params)?)
    }
}

/// The farthest nearest-point query of [`refine_hypotheses`]' ICP (its
/// coarse pass), as a fraction of the diameter: model trees built with a
/// [`KdTree3::with_nearest_grid`] of this margin answer every one.
pub const ICP_REACH_FRAC: f64 = 0.15;

/// The coarse pass of [`refine_hypotheses`] ends when a step rotates less
/// than this (radians) and moves less than [`COARSE_MIN_STEP_M`]. It only
/// has to bring each start into its basin and rank it; the starts it keeps
/// are settled by the fine pass to [`IcpParams::for_diameter`]'s 10⁻⁴ rad
/// and 10 µm. At those tolerances the coarse pass was most of a
/// registration's ICP (dev scene 1, FPFH: 3 154 coarse runs of 14.8
/// iterations on average against 921 fine runs of 5.0); at these the dev
/// suite's AR is the same, in less time (BENCHMARKS.md, "The coarse ICP
/// pass stops sooner").
pub const COARSE_MIN_STEP_RAD: f64 = 1e-3;
/// See [`COARSE_MIN_STEP_RAD`]: 0.1 mm.
pub const COARSE_MIN_STEP_M: f64 = 1e-4;

/// The model side of [`refine_hypotheses`]: fine points and normals in the
/// centred model frame, and the k-d tree over those points.
#[derive(Debug, Clone, Copy)]
pub struct RefineModel<'a> {
    pub points: &'a [Point3<f64>],
    pub normals: &'a [Vector3<f64>],
    pub tree: &'a KdTree3,
}

/// How many distinct hypotheses [`refine_hypotheses`] refines: all of
/// `coarse` get the coarse ICP pass, the `fine` best of them the fine one.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct IcpStarts {
    pub coarse: usize,
    pub fine: usize,
}

/// ICP from the best few distinct hypotheses (`scored`: `camera_from_centred`
/// with its inlier count, best first; a flipped or slid start can have
/// nearly as many loose inliers as the right one). Each start gets a Huber
/// pass with wide correspondences, then the robust pass; the refined pose
/// with the best two-sided agreement wins. `scene_points`: camera frame,
/// metres; `voxel_m` the fine voxel, `inlier_m` the inlier distance. Shared
/// by the handcrafted and the learned backend, and by the pipeline's search
/// around a failed pose, which judges the refined starts against the frame.
///
/// Every start of the fine pass comes back, best agreement first (the first
/// of equal ones in start order); empty when the model surface is unusable
/// or there is no hypothesis.
pub fn refine_hypotheses(
    scene_points: &[Point3<f64>],
    model: &RefineModel<'_>,
    scored: &[(Rigid3, usize)],
    voxel_m: f64,
    inlier_m: f64,
    diameter_m: f64,
    starts: IcpStarts,
) -> Vec<Refined> {
    let IcpStarts { coarse: icp_starts, fine: fine_starts } = starts;
    let thr = inlier_m;
    let Ok(target) = PlaneTarget::with_tree(model.points, model.normals, model.tree) else { return Vec::new() };
    let icp_params = IcpParams { max_correspondence_m: 3.0 * thr, ..IcpParams::for_diameter(diameter_m) };
    let icp_coarse = IcpParams {
        max_correspondence_m: ICP_REACH_FRAC * diameter_m,
        kernel: crate::registration::icp::RobustKernel::Huber { scale_m: thr },
        min_step_rotation_rad: COARSE_MIN_STEP_RAD,
        min_step_translation_m: COARSE_MIN_STEP_M,
        ..icp_params
    };
    let tight = 0.5 * voxel_m;
    let on_model =
        |camera_from_centred: &Rigid3| model.tree.count_within(scene_points, &camera_from_centred.inverse(), tight);
    // Two-sided agreement: the share of scene points on the model, times the
    // share of camera-facing model points with a scene point near them (a
    // flipped plate explains the scene but predicts surface where none is).
    let scene_grid = RadiusGrid::new(scene_points, thr);
    let agreement = |camera_from_centred: &Rigid3| {
        let on_model = on_model(camera_from_centred) as f64 / scene_points.len() as f64;
        let (mut facing, mut covered) = (0usize, 0usize);
        for (p, n) in model.points.iter().zip(model.normals) {
            let pc = camera_from_centred * p;
            if (camera_from_centred.rotation * n).dot(&pc.coords) < 0.0 {
                facing += 1;
                if scene_grid.has_within(&pc) {
                    covered += 1;
                }
            }
        }
        on_model * covered as f64 / facing.max(1) as f64
    };
    let mut tried: Vec<Rigid3> = Vec::new();
    // Coarse then fine: a Huber pass with wide correspondences pulls the
    // whole part into its basin, the robust pass then settles it. Every
    // start gets the coarse pass; only the `fine_starts` that agree best
    // after it get the fine one (each in its original order, so that with
    // `fine_starts >= icp_starts` this is exactly coarse + fine for all).
    let mut coarse: Vec<(Rigid3, f64)> = Vec::new();
    for (h, _) in scored {
        if tried.len() >= icp_starts.max(1) {
            break;
        }
        // Skip starts within 2° and a voxel of one already refined.
        if tried.iter().any(|t| {
            t.rotation.angle_to(&h.rotation) < 0.035 && (t.translation.vector - h.translation.vector).norm() < voxel_m
        }) {
            continue;
        }
        tried.push(*h);
        let c = icp_point_to_plane(scene_points, &target, &h.inverse(), &icp_coarse)
            .map(|r| r.target_from_source)
            .unwrap_or_else(|_| h.inverse());
        // Only ranked when there is a choice to make.
        let a = if fine_starts < icp_starts { agreement(&c.inverse()) } else { 0.0 };
        coarse.push((c, a));
    }
    let mut order: Vec<usize> = (0..coarse.len()).collect();
    order.sort_by(|&i, &j| coarse[j].1.total_cmp(&coarse[i].1).then(i.cmp(&j)));
    order.truncate(fine_starts.max(1));
    order.sort_unstable();
    let mut refined: Vec<Refined> = order
        .into_iter()
        .map(|i| {
            let c = coarse[i].0;
            let (camera_from_centred, icp) = match icp_point_to_plane(scene_points, &target, &c, &icp_params) {
                Ok(r) => (r.target_from_source.inverse(), Some(r)),
                Err(_) => (c.inverse(), None),
            };
            Refined { camera_from_centred, agreement: agreement(&camera_from_centred), icp }
        })
        .collect();
    // Stable: of equal agreements the earlier start stays first.
    refined.sort_by(|a, b| b.agreement.total_cmp(&a.agreement));
    refined
}

/// One start refined by [`refine_hypotheses`].
#[derive(Debug, Clone, PartialEq)]
pub struct Refined {
    pub camera_from_centred: Rigid3,
    /// Share of scene points on the model × share of camera-facing model
    /// points with a scene point near them.
    pub agreement: f64,
    pub icp: Option<IcpReport>,
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::mesh::TriMesh;
    use crate::geometry::mesh::fixtures::bracket;

    /// The camera-facing half of the part at `camera_from_model`.
    fn view(mesh: &TriMesh, camera_from_model: &Rigid3) -> Vec<Point3<f64>> {
        mesh.sample_surface(6000, 9).facing_camera(camera_from_model)
    }

    /// Three views of the bracket, 0.6–0.7 m from the camera.
    fn poses() -> [Rigid3; 3] {
        [
            Rigid3::new(Vector3::new(0.01, -0.02, 0.6), Vector3::new(0.3, 2.0, -0.4)),
            Rigid3::new(Vector3::new(-0.05, 0.0, 0.7), Vector3::new(-1.2, 0.2, 0.9)),
            Rigid3::new(Vector3::new(0.0, 0.03, 0.65), Vector3::new(2.5, -0.5, 0.1)),
        ]
    }

    /// The bracket and its FPFH side at `params`.
    fn bracket_model(params: &PacParams) -> (TriMesh, PacModel) {
        let mesh = bracket();
        let samples = mesh.sample_surface(20_000, 1);
        let model =
            PacModel::new(&samples.points, &samples.normals, mesh.diameter(), &FpfhBackend, params).expect("model");
        (mesh, model)
    }

    #[test]
    fn cached_descriptors_give_the_same_model_and_the_same_pose() {
        let mesh = bracket();
        let d = mesh.diameter();
        let samples = mesh.sample_surface(20_000, 1);
        let p = PacParams::default();
        let fresh = PacModel::new(&samples.points, &samples.normals, d, &FpfhBackend, &p).expect("model");
        let rows = fresh.descriptors().to_vec();
        let cached = Precomputed { inner: &FpfhBackend, rows: &rows };
        let again = PacModel::new(&samples.points, &samples.normals, d, &cached, &p).expect("model");
        assert_eq!(again.descriptors(), fresh.descriptors());
        let truth = Rigid3::new(Vector3::new(0.01, -0.02, 0.6), Vector3::new(0.3, 2.0, -0.4));
        let scene = view(&mesh, &truth);
        let a = register(&fresh, &scene, &FpfhBackend, &p).expect("registers");
        let b = register(&again, &scene, &FpfhBackend, &p).expect("registers");
        assert_eq!(a.camera_from_model, b.camera_from_model);
        // Rows that do not fit the points (another voxel) are recomputed.
        let wrong = Precomputed { inner: &FpfhBackend, rows: &rows[..10] };
        let third = PacModel::new(&samples.points, &samples.normals, d, &wrong, &p).expect("model");
        assert_eq!(third.descriptors(), fresh.descriptors());
    }

    #[test]
    fn registers_a_partial_view_of_an_asymmetric_part() {
        let (mesh, model) = bracket_model(&PacParams::default());
        let d = mesh.diameter();
        let mut ok = 0;
        for truth in poses() {
            let scene = view(&mesh, &truth);
            let r = register(&model, &scene, &FpfhBackend, &PacParams::default()).expect("registers");
            // The benchmark's criterion: ADD below 10 % of the diameter.
            let add = crate::metrics::add(mesh.vertices(), &r.camera_from_model, &truth);
            if add < 0.1 * d {
                ok += 1;
            }
        }
        assert!(ok >= 2, "only {ok} of 3 views registered");
    }

    /// Descriptors that say nothing: every scene point alike, so FPFH's
    /// matches (and its hypotheses) are arbitrary.
    struct Blind;

    impl DescriptorBackend for Blind {
        fn name(&self) -> &str {
            "blind"
        }

        fn describe(&self, points: &[Point3<f64>], _: &[Vector3<f64>], _: f64) -> Vec<Vec<f32>> {
            vec![vec![1.0, 0.0]; points.len()]
        }
    }

    #[test]
    fn pooled_hypotheses_are_refined_with_fpfhs_own() {
        let p = PacParams::default();
        let (mesh, model) = bracket_model(&p);
        let d = mesh.diameter();
        let right =
            |r: &PacResult, truth: &Rigid3| crate::metrics::add(mesh.vertices(), &r.camera_from_model, truth) < 0.1 * d;
        let (mut blind_alone, mut blind_pooled, mut misled) = (0, 0, 0);
        for truth in poses() {
            let scene = view(&mesh, &truth);
            // Nothing pooled: FPFH's registration, exactly.
            let plain = register(&model, &scene, &FpfhBackend, &p).expect("registers");
            assert_eq!(register_pooled(&model, &scene, &FpfhBackend, &p, &[]).expect("registers"), plain);
            // Descriptors that match nothing, and one hypothesis 6° and
            // 5 mm off the truth from the other backend: ICP settles it.
            let near = truth * Rigid3::new(Vector3::new(0.005, 0.0, 0.0), Vector3::new(0.0, 0.1, 0.0));
            blind_alone += usize::from(register(&model, &scene, &Blind, &p).is_ok_and(|r| right(&r, &truth)));
            let pooled = register_pooled(&model, &scene, &Blind, &p, &[near]).expect("registers");
            blind_pooled += usize::from(right(&pooled, &truth));
            // Turned far off in place, the other backend's hypotheses do
            // not displace FPFH's right answer: one agreement judges them all.
            let far: Vec<Rigid3> = (0..40)
                .map(|k| {
                    truth
                        * Rigid3::new(Vector3::new(0.0, 0.0, 0.001 * k as f64), Vector3::new(0.1 * k as f64, 2.0, 0.0))
                })
                .collect();
            let pooled = register_pooled(&model, &scene, &FpfhBackend, &p, &far).expect("registers");
            misled += usize::from(right(&plain, &truth) && !right(&pooled, &truth));
        }
        assert_eq!(blind_pooled, 3, "the other backend's near hypothesis was lost");
        assert!(blind_alone < 3, "blind descriptors registered every view: the test proves nothing");
        assert_eq!(misled, 0, "far-off hypotheses displaced FPFH's right answer");
    }

    #[test]
    fn top_pairs_are_sorted_and_bounded() {
        let sim = vec![0.1, 0.9, 0.5, 0.7];
        assert_eq!(top_pairs(&sim, 2, 2), vec![(0, 1, 0.9), (1, 1, 0.7)]);
        assert_eq!(top_pairs(&sim, 2, 10).len(), 4);
        assert!(top_pairs(&sim, 2, 0).is_empty());
    }

    #[test]
    fn the_position_aware_factor_changes_the_similarities() {
        // Two equal cosines; the direction encodings agree for the first
        // model superpoint and oppose for the second: the reweighting must
        // tell them apart (the FPFH backend's default layer).
        let scene = vec![vec![1.0f32, 0.0]];
        let model = vec![vec![1.0f32, 0.0], vec![1.0f32, 0.0]];
        let vs = [Vector3::x()];
        let vo = [Vector3::x(), -Vector3::x()];
        let plain = FpfhBackend.layer_similarity(0, &scene, &model, None);
        let aware = FpfhBackend.layer_similarity(1, &scene, &model, Some((&vs, &vo)));
        assert_eq!(plain, vec![1.0, 1.0]);
        assert_eq!(aware, vec![1.0, 0.0]);
    }

    #[test]
    fn too_small_an_instance_is_an_error() {
        let mesh = bracket();
        let s = mesh.sample_surface(5000, 1);
        let model =
            PacModel::new(&s.points, &s.normals, mesh.diameter(), &FpfhBackend, &PacParams::default()).expect("model");
        let few = vec![Point3::new(0.0, 0.0, 0.5); 5];
        assert!(matches!(
            register(&model, &few, &FpfhBackend, &PacParams::default()),
            Err(PacError::TooFewPoints { .. })
        ));
    }
}
