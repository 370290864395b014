//! The learned registration of one scene instance to a CAD model
//! (models/IO.md, "Training-time choices the host should mirror").

use std::time::Instant;

use nalgebra::{Point3, Vector3};
use thiserror::Error;
use zerobp_core::geometry::cloud::{normals_pca, voxel_subsample};
use zerobp_core::geometry::spatial::{KdTree3, RadiusGrid};
use zerobp_core::geometry::transform::Rigid3;
use zerobp_core::registration::pac::DescriptorBlock;
use zerobp_core::registration::pac::{
    IcpStarts, PacResult, RefineModel, Registrar, RegistrationError, cosine, directions, dot, patch_hypothesis,
    refine_hypotheses, solve_pairs, top_pairs,
};
use zerobp_core::registration::pyramid::{Pyramid, PyramidError, build_pyramid};
use zerobp_core::rng::SplitMix64;

use crate::graphs::{GraphError, Input, PacGraphs};
use crate::manifest::Precision;
use crate::padding::{PaddingError, backbone_inputs, centre_of, pad_directions, valid_mask};

/// Coarse feature width (`feats_c`, `desc_c`) and fine width (`feats_f`).
const D_COARSE: usize = 128;
const D_FINE: usize = 64;

/// Why a learned registration failed.
#[derive(Debug, Error)]
pub enum LearnedError {
    #[error(transparent)]
    Graph(#[from] GraphError),
    #[error("voxel pyramid: {0}")]
    Pyramid(#[from] PyramidError),
    /// The CAD model's pyramid exceeds the model variant's fixed sizes.
    #[error("CAD model does not fit the network: {0}")]
    ModelTooLarge(PaddingError),
    /// The scene instance still exceeds the scene sizes after the random
    /// subsets were tried.
    #[error("scene instance does not fit the network after {tries} random subsets: {last}")]
    SceneTooLarge { tries: usize, last: PaddingError },
    #[error("scene instance: {0}")]
    Padding(PaddingError),
    /// Too few points for the pyramid or the normals.
    #[error("{found} stage-0 points, at least {required} needed")]
    TooFewPoints { found: usize, required: usize },
    /// No pose could be solved from the correspondences.
    #[error("no pose hypothesis could be solved (degenerate correspondences)")]
    NoHypothesis,
    /// An output has the wrong length (a graph that does not match IO.md).
    #[error("graph output {name} has {found} values, expected {expected}")]
    OutputSize { name: String, found: usize, expected: usize },
}

/// Settings of the host side (the pipeline's `[learned]` section).
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct LearnedParams {
    /// Pairs per weighted SVD (training used 64).
    pub top_k: usize,
    /// Superpoint pairs turned into pose hypotheses.
    pub hypotheses: usize,
    /// Fine refinement steps (each re-runs the fine graphs with the
    /// directions of the best pose so far; the paper's N = 3).
    pub fine_steps: usize,
    /// Stage-0 points per patch (nearest to the superpoint; training: 32).
    pub patch_points: usize,
    /// Inlier distance of hypothesis verification, in stage-0 voxels.
    pub inlier_voxels: f64,
    /// Best distinct hypotheses refined by ICP (the coarse pass)… As for
    /// the handcrafted backend, the hypotheses' ranking is a poor guide: on
    /// the dev suite (calibrated bin, int8) 4 starts gave AR 0.697, 32 with
    /// 8 fine 0.760 (BENCHMARKS.md, "Where dev's AR is lost now").
    pub icp_starts: usize,
    /// …and of those, the ones that agree best after it get the fine pass
    /// (`>= icp_starts`: all of them).
    pub fine_starts: usize,
    /// ICP runs on the scene instance resampled at this voxel (a fraction
    /// of the diameter; 0: the network's stage 0, 0.025). At FPFH's 0.03
    /// it has 0.69× the points, and the coarse ICP pass, most of the
    /// backend's host time, costs that much less; the dev suite's AR is
    /// the same (0.803 against 0.802, BENCHMARKS.md session 33).
    pub icp_voxel_frac: f64,
    /// The pipeline registers with the network's hypotheses pooled with
    /// FPFH's ([`PooledRegistrar`]) instead of the network alone with FPFH
    /// as a second opinion: one ICP pass and one twin judgement per
    /// instance where the second opinion ran both backends in full on most
    /// of them. On the dev suite (bin detected) AR 0.794 and pick
    /// precision 0.983 against 0.803 and 0.967, in 0.87× the time
    /// (BENCHMARKS.md, session 34).
    pub pooled: bool,
    /// The pooled ICP pass's distinct starts (the coarse pass), taken from
    /// the two backends' lists in turn; FPFH's `fine_starts` of them get
    /// the fine pass. 32 gave AR 0.778 on the dev suite, 48 0.794, 64
    /// 0.797 for 1.25× the time of 48.
    pub pooled_starts: usize,
    /// Random subsets tried when a scene instance does not fit.
    pub subset_tries: usize,
    /// Seed of those subsets.
    pub seed: u64,
}

impl Default for LearnedParams {
    fn default() -> Self {
        Self {
            top_k: 64,
            hypotheses: 64,
            fine_steps: 3,
            patch_points: 32,
            inlier_voxels: 1.5,
            icp_starts: 32,
            fine_starts: 8,
            icp_voxel_frac: 0.03,
            pooled: true,
            pooled_starts: 48,
            subset_tries: 6,
            seed: 0x5eed,
        }
    }
}

/// Seconds spent per part of one registration.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct Timings {
    pub pyramid_s: f64,
    pub backbone_s: f64,
    pub pa_s: f64,
    pub fine_s: f64,
    pub icp_s: f64,
}

/// A registration with what it took.
#[derive(Debug, Clone, PartialEq)]
pub struct LearnedReport {
    pub result: PacResult,
    /// Points kept of the input when a random subset had to be used.
    pub subset: Option<(usize, usize)>,
    /// camera_from_model after the initial pose and after each PA layer.
    pub coarse_poses: Vec<Rigid3>,
    pub timings: Timings,
}

/// One side after the backbone: geometry (metres) and padded features.
#[derive(Debug, Clone)]
struct SideFeatures {
    real: [usize; 3],
    feats_c: Vec<f32>,
    desc_c: Vec<f32>,
    feats_f: Vec<f32>,
}

/// The CAD side, computed once per model (backbone included).
#[derive(Debug)]
pub struct LearnedModel {
    pub diameter_m: f64,
    /// Centroid of the real stage-0 points (model frame): origin of the directions.
    pub centre: Point3<f64>,
    pub voxel0_m: f64,
    /// Stage-0 points relative to `centre`, and their outward normals.
    points0: Vec<Point3<f64>>,
    normals0: Vec<Vector3<f64>>,
    /// Stage-2 points relative to `centre`.
    points2: Vec<Point3<f64>>,
    patches: Vec<Vec<usize>>,
    tree0: KdTree3,
    /// `points0` indexed for the hypotheses' inlier counts at the radius of
    /// the parameters the model was made with (the tree answers any other).
    grid0: RadiusGrid,
    features: SideFeatures,
    /// Which network (and precision) computed the features.
    pub network_key: String,
    pub precision: Precision,
}

fn check_len(name: &str, v: &[f32], expected: usize) -> Result<(), LearnedError> {
    if v.len() == expected {
        Ok(())
    } else {
        Err(LearnedError::OutputSize { name: name.into(), found: v.len(), expected })
    }
}

fn take(
    out: &mut std::collections::BTreeMap<String, Vec<f32>>,
    name: &str,
    expected: usize,
) -> Result<Vec<f32>, LearnedError> {
    let v = out.remove(name).unwrap_or_default();
    check_len(name, &v, expected)?;
    Ok(v)
}

fn run_backbone(
    graphs: &PacGraphs,
    graph: &str,
    pyramid: &Pyramid,
    normals0: &[Vector3<f64>],
    centre: &Point3<f64>,
    diameter_m: f64,
    fixed: [usize; 3],
) -> Result<Result<SideFeatures, PaddingError>, LearnedError> {
    let inputs = match backbone_inputs(pyramid, normals0, centre, diameter_m, fixed) {
        Ok(i) => i,
        Err(e) => return Ok(Err(e)),
    };
    let real = inputs.real;
    let mut out = graphs.run(graph, inputs.into_inputs())?;
    Ok(Ok(SideFeatures {
        real,
        feats_c: take(&mut out, "feats_c", fixed[2] * D_COARSE)?,
        desc_c: take(&mut out, "desc_c", fixed[2] * D_COARSE)?,
        feats_f: take(&mut out, "feats_f", fixed[0] * D_FINE)?,
    }))
}

/// Rows of a graph input fed for `real` rows whose largest size is `max`:
/// with dynamic rows the next multiple of this, so that a few shapes recur
/// (ONNX Runtime plans each shape once); otherwise `max`.
pub const ROW_BUCKET: usize = 64;

fn bucket(real: usize, max: usize, dynamic: bool) -> usize {
    if dynamic { (real.div_ceil(ROW_BUCKET).max(1) * ROW_BUCKET).min(max.max(real)) } else { max }
}

/// The fine descriptors of one side (row-major, `D_FINE` wide), from its
/// backbone features `feats_f` and the directions `dirs` of its real rows.
/// `rows`: only those rows are embedded (fed in a bucket of them, never
/// above `fed`; the others stay 0), otherwise all, fed at `fed` rows.
fn fine_descriptors(
    graphs: &PacGraphs,
    graph: &str,
    feats_f: &[f32],
    dirs: &[Vector3<f64>],
    rows: Option<&[usize]>,
    fed: usize,
) -> Result<Vec<f32>, LearnedError> {
    let Some(rows) = rows else {
        let mut out = graphs.run(
            graph,
            vec![("feats_f", Input::F32(feats_f.to_vec())), ("dir_f", Input::F32(pad_directions(dirs, fed)))],
        )?;
        return take(&mut out, "desc_f", fed * D_FINE);
    };
    let n = bucket(rows.len(), fed, true);
    let mut f = Vec::with_capacity(n * D_FINE);
    let mut v = Vec::with_capacity(rows.len());
    for &r in rows {
        f.extend_from_slice(&feats_f[r * D_FINE..(r + 1) * D_FINE]);
        v.push(dirs[r]);
    }
    f.resize(n * D_FINE, 0.0);
    let mut out = graphs.run(graph, vec![("feats_f", Input::F32(f)), ("dir_f", Input::F32(pad_directions(&v, n)))])?;
    let desc = take(&mut out, "desc_f", n * D_FINE)?;
    let mut full = vec![0.0; dirs.len() * D_FINE];
    for (k, &r) in rows.iter().enumerate() {
        full[r * D_FINE..(r + 1) * D_FINE].copy_from_slice(&desc[k * D_FINE..(k + 1) * D_FINE]);
    }
    Ok(full)
}

/// The rows of the `picked` patches, ascending, each once.
fn rows_of(patches: &[Vec<usize>], picked: impl Iterator<Item = usize>) -> Vec<usize> {
    let mut rows: Vec<usize> = picked.flat_map(|k| patches[k].iter().copied()).collect();
    rows.sort_unstable();
    rows.dedup();
    rows
}

fn fixed(v: &[usize]) -> [usize; 3] {
    [v.first().copied().unwrap_or(0), v.get(1).copied().unwrap_or(0), v.get(2).copied().unwrap_or(0)]
}

/// Per stage-2 point, the stage-0 points whose nearest stage-2 point it is,
/// nearest first, at most `limit`.
fn patches_of(points0: &[Point3<f64>], points2: &[Point3<f64>], limit: usize) -> Vec<Vec<usize>> {
    let tree = KdTree3::new(points2);
    let mut patches: Vec<Vec<(f64, usize)>> = vec![Vec::new(); points2.len()];
    for (i, p) in points0.iter().enumerate() {
        if let Some(n) = tree.nearest(p) {
            patches[n.index].push((n.distance, i));
        }
    }
    patches
        .into_iter()
        .map(|mut v| {
            v.sort_by(|a, b| a.0.total_cmp(&b.0).then(a.1.cmp(&b.1)));
            v.into_iter().take(limit).map(|x| x.1).collect()
        })
        .collect()
}

impl LearnedModel {
    /// From the CAD surface samples (model frame, metres; unit outward
    /// normals), e.g. the prepared model's 20 000 samples.
    pub fn new(
        graphs: &PacGraphs,
        samples: &[Point3<f64>],
        sample_normals: &[Vector3<f64>],
        diameter_m: f64,
        params: &LearnedParams,
    ) -> Result<Self, LearnedError> {
        Self::with_cache(graphs, samples, sample_normals, diameter_m, params, &[])
    }

    /// Like [`LearnedModel::new`], taking the backbone features from
    /// `cached` store blocks when they were made by this network.
    pub fn with_cache(
        graphs: &PacGraphs,
        samples: &[Point3<f64>],
        sample_normals: &[Vector3<f64>],
        diameter_m: f64,
        params: &LearnedParams,
        cached: &[DescriptorBlock],
    ) -> Result<Self, LearnedError> {
        let m = &graphs.manifest;
        let pyramid = build_pyramid(samples, diameter_m, &m.pyramid)?;
        let voxel0 = pyramid.stages[0].voxel_m;
        // Per stage-0 voxel, the normalised sum of its samples' normals.
        let vs = voxel_subsample(samples, voxel0).map_err(PyramidError::from)?;
        let mut sums = vec![Vector3::zeros(); vs.points.len()];
        for (i, &a) in vs.assignment.iter().enumerate() {
            if a != u32::MAX
                && let (Some(s), Some(n)) = (sums.get_mut(a as usize), sample_normals.get(i))
            {
                *s += n;
            }
        }
        let normals0: Vec<Vector3<f64>> =
            sums.iter().map(|s| s.try_normalize(1e-12).unwrap_or_else(Vector3::z)).collect();
        let centre = centre_of(&pyramid.stages[0].points);
        let key = m.network_key(graphs.precision);
        let sizes = fixed(&m.sizes.model);
        let features = match features_from_blocks(cached, &key, graphs.precision, sizes, &pyramid) {
            Some(f) => f,
            None => run_backbone(graphs, "backbone_model", &pyramid, &normals0, &centre, diameter_m, sizes)?
                .map_err(LearnedError::ModelTooLarge)?,
        };
        let points0: Vec<Point3<f64>> = pyramid.stages[0].points.iter().map(|p| Point3::from(p - centre)).collect();
        let points2: Vec<Point3<f64>> = pyramid.stages[2].points.iter().map(|p| Point3::from(p - centre)).collect();
        let patches = patches_of(&points0, &points2, params.patch_points);
        let tree0 =
            KdTree3::with_nearest_grid(&points0, zerobp_core::registration::pac::ICP_REACH_FRAC * diameter_m, voxel0);
        let grid0 = RadiusGrid::new(&points0, params.inlier_voxels * voxel0);
        Ok(Self {
            diameter_m,
            centre,
            voxel0_m: voxel0,
            grid0,
            points0,
            normals0,
            points2,
            patches,
            tree0,
            features,
            network_key: key,
            precision: graphs.precision,
        })
    }

    /// Stage-0 points in the model frame and their normals (verification).
    pub fn fine_points_in_model(&self) -> Vec<Point3<f64>> {
        self.points0.iter().map(|p| p + self.centre.coords).collect()
    }

    pub fn fine_normals(&self) -> &[Vector3<f64>] {
        &self.normals0
    }

    /// The backbone outputs as prepared-model store blocks (backend
    /// `pac-fp32/feats_c` etc., version = the network key), so a store can
    /// keep them with the model.
    pub fn descriptor_blocks(&self) -> Vec<DescriptorBlock> {
        let f = &self.features;
        let name = backend_name(self.precision);
        let block = |what: &str, stage: u32, dim: usize, data: &[f32]| DescriptorBlock {
            backend: format!("{name}/{what}"),
            backend_version: self.network_key.clone(),
            stage,
            rows: (data.len() / dim) as u32,
            dim: dim as u32,
            data: data.to_vec(),
        };
        vec![
            block("feats_c", 2, D_COARSE, &f.feats_c),
            block("desc_c", 2, D_COARSE, &f.desc_c),
            block("feats_f", 0, D_FINE, &f.feats_f),
        ]
    }
}

fn backend_name(p: Precision) -> &'static str {
    match p {
        Precision::Fp32 => "pac-fp32",
        Precision::Int8 => "pac-int8",
        Precision::Dyn8 => "pac-dyn8",
    }
}

fn features_from_blocks(
    blocks: &[DescriptorBlock],
    key: &str,
    precision: Precision,
    sizes: [usize; 3],
    pyramid: &Pyramid,
) -> Option<SideFeatures> {
    let name = backend_name(precision);
    let find = |what: &str, rows: usize, dim: usize| {
        blocks
            .iter()
            .find(|b| b.backend == format!("{name}/{what}") && b.backend_version == key)
            .filter(|b| b.rows as usize == rows && b.dim as usize == dim && b.data.len() == rows * dim)
            .map(|b| b.data.clone())
    };
    let real = [pyramid.stages[0].points.len(), pyramid.stages[1].points.len(), pyramid.stages[2].points.len()];
    if real.iter().zip(&sizes).any(|(r, s)| r > s) {
        return None;
    }
    Some(SideFeatures {
        real,
        feats_c: find("feats_c", sizes[2], D_COARSE)?,
        desc_c: find("desc_c", sizes[2], D_COARSE)?,
        feats_f: find("feats_f", sizes[0], D_FINE)?,
    })
}

/// camera_from_centred from the top-K pairs of `sim` (scene rows × model columns).
fn coarse_pose(sim: &[f32], scene2: &[Point3<f64>], model2: &[Point3<f64>], k: usize) -> Option<Rigid3> {
    solve_pairs(&top_pairs(sim, model2.len(), k), scene2, model2)
}

/// The first `n` rows of width `dim` of a padded row-major matrix.
fn rows(m: &[f32], n: usize, dim: usize) -> Vec<&[f32]> {
    m.chunks(dim).take(n).collect()
}

/// The scene pyramid, on a random subset when the instance does not fit:
/// the points within a ball around a random instance point, the ball
/// shrinking each try (an instance wider than the fixed sizes is usually
/// two touching parts). Reported, never silent.
fn scene_pyramid(
    points: &[Point3<f64>],
    diameter_m: f64,
    graphs: &PacGraphs,
    params: &LearnedParams,
) -> Result<(Pyramid, Option<(usize, usize)>), LearnedError> {
    let sizes = fixed(&graphs.manifest.sizes.scene);
    let fits = |p: &Pyramid| -> Result<(), PaddingError> {
        let real = [p.stages[0].points.len(), p.stages[1].points.len(), p.stages[2].points.len()];
        if real.iter().zip(&sizes).any(|(r, s)| r > s) {
            Err(PaddingError::TooLarge { real, fixed: sizes })
        } else {
            Ok(())
        }
    };
    let pyramid = build_pyramid(points, diameter_m, &graphs.manifest.pyramid)?;
    let Err(mut last) = fits(&pyramid) else { return Ok((pyramid, None)) };
    let mut rng = SplitMix64::new(params.seed);
    let mut radius = 0.6 * diameter_m;
    for _ in 0..params.subset_tries {
        let seed = points[rng.below(points.len())];
        let subset: Vec<Point3<f64>> = points.iter().filter(|p| (*p - seed).norm() <= radius).copied().collect();
        radius *= 0.85;
        let Ok(p) = build_pyramid(&subset, diameter_m, &graphs.manifest.pyramid) else { continue };
        match fits(&p) {
            Ok(()) => {
                tracing::warn!(kept = subset.len(), of = points.len(), %last, "scene instance too large for the network: registered a random subset");
                return Ok((p, Some((subset.len(), points.len()))));
            }
            Err(e) => last = e,
        }
    }
    Err(LearnedError::SceneTooLarge { tries: params.subset_tries, last })
}

/// The scene points ICP refines on: stage 0 (`voxel0_m`) resampled at
/// `params.icp_voxel_frac` of the diameter `d` where that is coarser.
fn icp_points<'a>(
    scene0: &'a [Point3<f64>],
    d: f64,
    voxel0_m: f64,
    params: &LearnedParams,
) -> std::borrow::Cow<'a, [Point3<f64>]> {
    let voxel = params.icp_voxel_frac * d;
    match (voxel > voxel0_m).then(|| voxel_subsample(scene0, voxel)) {
        Some(Ok(v)) => std::borrow::Cow::Owned(v.points),
        _ => std::borrow::Cow::Borrowed(scene0),
    }
}

/// Registers the scene instance `scene_points` (camera frame, metres) to
/// `model` with the learned network. Returns `camera_from_model`, as
/// `zerobp_core::registration::pac::register` does.
pub fn register(
    model: &LearnedModel,
    scene_points: &[Point3<f64>],
    graphs: &PacGraphs,
    params: &LearnedParams,
) -> Result<PacResult, LearnedError> {
    register_report(model, scene_points, graphs, params).map(|r| r.result)
}

/// The network's pose hypotheses for the scene instance `scene_points`
/// (camera frame, metres): `camera_from_model`, best first by their
/// inliers on the network's stage 0, before any ICP — for a backend that
/// refines them with hypotheses of its own
/// (`zerobp_core::registration::pac::register_pooled`).
pub fn pose_hypotheses(
    model: &LearnedModel,
    scene_points: &[Point3<f64>],
    graphs: &PacGraphs,
    params: &LearnedParams,
) -> Result<Vec<Rigid3>, LearnedError> {
    let mut t = Timings::default();
    let h = hypotheses(model, scene_points, graphs, params, &mut t)?;
    tracing::debug!(
        points = h.scene0.len(),
        pyramid_ms = 1e3 * t.pyramid_s,
        backbone_ms = 1e3 * t.backbone_s,
        pa_ms = 1e3 * t.pa_s,
        fine_ms = 1e3 * t.fine_s,
        "the network's hypotheses"
    );
    Ok(h.scored.iter().map(|(p, _)| p * h.to_model_frame).collect())
}

/// The network's side of a registration, before ICP.
struct Hypotheses {
    /// The scene instance at stage 0 (camera frame).
    scene0: Vec<Point3<f64>>,
    /// `camera_from_centred` with its inliers on `scene0`, best first.
    scored: Vec<(Rigid3, usize)>,
    /// `centred_from_model`.
    to_model_frame: Rigid3,
    subset: Option<(usize, usize)>,
    coarse_poses: Vec<Rigid3>,
}

/// [`register`] with the subset used, the coarse poses and timings.
pub fn register_report(
    model: &LearnedModel,
    scene_points: &[Point3<f64>],
    graphs: &PacGraphs,
    params: &LearnedParams,
) -> Result<LearnedReport, LearnedError> {
    let mut timings = Timings::default();
    let Hypotheses { scene0, scored, to_model_frame, subset, coarse_poses } =
        hypotheses(model, scene_points, graphs, params, &mut timings)?;
    let d = model.diameter_m;
    let thr = params.inlier_voxels * model.voxel0_m;
    let count = |camera_from_centred: &Rigid3, thr: f64| {
        model.grid0.count_within_or_tree(&model.tree0, &scene0, &camera_from_centred.inverse(), thr)
    };

    // ICP from the best distinct hypotheses; two-sided agreement picks the winner.
    let t4 = Instant::now();
    let refine = RefineModel { points: &model.points0, normals: &model.normals0, tree: &model.tree0 };
    let best = refine_hypotheses(
        &icp_points(&scene0, d, model.voxel0_m, params),
        &refine,
        &scored,
        model.voxel0_m,
        thr,
        d,
        IcpStarts { coarse: params.icp_starts, fine: params.fine_starts },
    )
    .into_iter()
    .next()
    .ok_or(LearnedError::NoHypothesis)?;
    timings.icp_s = t4.elapsed().as_secs_f64();
    let inliers = count(&best.camera_from_centred, thr);
    Ok(LearnedReport {
        result: PacResult {
            camera_from_model: best.camera_from_centred * to_model_frame,
            inliers,
            inlier_fraction: inliers as f64 / scene0.len() as f64,
            icp: best.icp,
        },
        subset,
        coarse_poses,
        timings,
    })
}

fn hypotheses(
    model: &LearnedModel,
    scene_points: &[Point3<f64>],
    graphs: &PacGraphs,
    params: &LearnedParams,
    timings: &mut Timings,
) -> Result<Hypotheses, LearnedError> {
    let d = model.diameter_m;
    if scene_points.len() < 20 {
        return Err(LearnedError::TooFewPoints { found: scene_points.len(), required: 20 });
    }
    let t0 = Instant::now();
    let (pyramid, subset) = scene_pyramid(scene_points, d, graphs, params)?;
    let scene0 = pyramid.stages[0].points.clone();
    let scene2 = pyramid.stages[2].points.clone();
    if scene0.len() < 20 || scene2.len() < 3 {
        return Err(LearnedError::TooFewPoints { found: scene0.len(), required: 20 });
    }
    let normals = normals_pca(&scene0, 10, &Point3::origin()).map_err(|_| LearnedError::NoHypothesis)?;
    let centre = centre_of(&scene0);
    timings.pyramid_s = t0.elapsed().as_secs_f64();

    let t1 = Instant::now();
    // Rows fed to each graph: the fixed sizes, or with dynamic rows the real
    // rows' bucket (the model's cached features are cut to theirs).
    let dynamic = graphs.manifest.dynamic_rows;
    let (smax, msz) = (fixed(&graphs.manifest.sizes.scene), fixed(&graphs.manifest.sizes.model));
    let ssz: [usize; 3] = std::array::from_fn(|s| bucket(pyramid.stages[s].points.len(), smax[s], dynamic));
    let scene =
        run_backbone(graphs, "backbone_scene", &pyramid, &normals, &centre, d, ssz)?.map_err(LearnedError::Padding)?;
    timings.backbone_s = t1.elapsed().as_secs_f64();
    let mf = &model.features;
    let (ns2, no2) = (scene.real[2], mf.real[2]);
    let (ms, mo) = (ssz[2], bucket(no2, msz[2], dynamic));

    // Initial pose from the cosine of desc_c, then the alternate refinement.
    let t2 = Instant::now();
    let to_model_frame = Rigid3::translation(-model.centre.x, -model.centre.y, -model.centre.z);
    let sim0 = cosine(&rows(&scene.desc_c, ns2, D_COARSE), &rows(&mf.desc_c, no2, D_COARSE));
    let mut pose = coarse_pose(&sim0, &scene2, &model.points2, params.top_k);
    let mut coarse_poses: Vec<Rigid3> = pose.iter().map(|p| p * to_model_frame).collect();
    let (mut fs, mut fo) = (scene.feats_c.clone(), mf.feats_c[..mo * D_COARSE].to_vec());
    let mut sim = sim0;
    for layer in 1..=3 {
        let Some(p) = pose else { break };
        let (vs, vo) = directions(&scene2, &model.points2, &p);
        let inputs = vec![
            ("feats_s", Input::F32(fs)),
            ("feats_o", Input::F32(fo)),
            ("dir_s", Input::F32(pad_directions(&vs, ms))),
            ("dir_o", Input::F32(pad_directions(&vo, mo))),
            ("valid_s", Input::F32(valid_mask(ns2, ms))),
            ("valid_o", Input::F32(valid_mask(no2, mo))),
        ];
        let mut out = graphs.run(&format!("pa_layer{layer}"), inputs)?;
        fs = take(&mut out, "feats_s_out", ms * D_COARSE)?;
        fo = take(&mut out, "feats_o_out", mo * D_COARSE)?;
        let full = take(&mut out, "sim", ms * mo)?;
        sim = (0..ns2).flat_map(|i| full[i * mo..i * mo + no2].iter().copied()).collect();
        let next = coarse_pose(&sim, &scene2, &model.points2, params.top_k);
        if next.is_some() {
            pose = next;
        }
        coarse_poses.extend(pose.iter().map(|p| p * to_model_frame));
    }
    timings.pa_s = t2.elapsed().as_secs_f64();
    let Some(coarse) = pose else { return Err(LearnedError::NoHypothesis) };

    // Fine level: hypotheses from the fine correspondences inside matched
    // patches, each step re-embedding with the best pose so far.
    let t3 = Instant::now();
    let scene_patches = patches_of(&scene0, &scene2, params.patch_points);
    let top = top_pairs(&sim, no2, params.hypotheses);
    // The fine graph embeds each row on its own: with dynamic rows only the
    // rows of the matched patches are embedded.
    let rows_s = dynamic.then(|| rows_of(&scene_patches, top.iter().map(|t| t.0)));
    let rows_o = dynamic.then(|| rows_of(&model.patches, top.iter().map(|t| t.1)));
    let thr = params.inlier_voxels * model.voxel0_m;
    // Most hypotheses are wrong and most of their points lie far from the
    // model: the grid answers those from an empty cell, the tree only after
    // a search (exactly the same counts; 90 % of the fine stage before).
    let count = |camera_from_centred: &Rigid3, thr: f64| {
        model.grid0.count_within_or_tree(&model.tree0, &scene0, &camera_from_centred.inverse(), thr)
    };
    let mut current = coarse;
    let mut scored: Vec<(Rigid3, usize)> = vec![(coarse, count(&coarse, thr))];
    for _ in 0..params.fine_steps.max(1) {
        let (vs, vo) = directions(&scene0, &model.points0, &current);
        let desc_s = fine_descriptors(graphs, "fine_scene", &scene.feats_f, &vs, rows_s.as_deref(), ssz[0])?;
        let desc_o = fine_descriptors(graphs, "fine_model", &mf.feats_f, &vo, rows_o.as_deref(), msz[0])?;
        let mut step: Vec<(Rigid3, usize)> = Vec::new();
        for &(i, j, _) in &top {
            let similarity =
                |a: usize, b: usize| dot(&desc_s[a * D_FINE..(a + 1) * D_FINE], &desc_o[b * D_FINE..(b + 1) * D_FINE]);
            let (ps, po) = (&scene_patches[i], &model.patches[j]);
            if let Some(h) = patch_hypothesis(ps, po, &scene0, &model.points0, similarity) {
                step.push((h, count(&h, thr)));
            }
        }
        scored.extend(step);
        // The next step embeds with the best pose so far; stop once it stays.
        let Some(best) = scored.iter().max_by_key(|s| s.1).map(|s| s.0) else { break };
        if best == current {
            break;
        }
        current = best;
    }
    scored.sort_by_key(|s| std::cmp::Reverse(s.1));
    timings.fine_s = t3.elapsed().as_secs_f64();
    Ok(Hypotheses { scene0, scored, to_model_frame, subset, coarse_poses })
}

/// The learned network behind the registration seam: the shared sessions,
/// one part's CAD side and the host settings. Registrations run on the
/// pipeline's threads like FPFH's: each graph's session sits behind its own
/// mutex ([`PacGraphs::run`]), so one registration's host steps (pyramid,
/// hypotheses, ICP: 57 % of its CPU) overlap another's graph runs. With one
/// intra-op thread per graph (the default) the dev suite's learned
/// estimates take 2.8 s per image where they took 5.0 s one at a time on 2
/// cores, bit-identical (BENCHMARKS.md, "The learned backend on the
/// pipeline's threads").
#[derive(Debug)]
pub struct LearnedRegistrar {
    pub graphs: std::sync::Arc<PacGraphs>,
    pub model: LearnedModel,
    pub params: LearnedParams,
    name: String,
}

impl LearnedRegistrar {
    pub fn new(graphs: std::sync::Arc<PacGraphs>, model: LearnedModel, params: LearnedParams) -> Self {
        let name = backend_name(model.precision).to_string();
        Self { graphs, model, params, name }
    }
}

impl Registrar for LearnedRegistrar {
    fn name(&self) -> &str {
        &self.name
    }

    fn register(&self, scene_points: &[Point3<f64>]) -> Result<PacResult, RegistrationError> {
        Ok(register(&self.model, scene_points, &self.graphs, &self.params)?)
    }
}

/// The network and FPFH as one backend: the network's hypotheses
/// ([`pose_hypotheses`]) pooled with FPFH's, refined by one ICP pass on
/// FPFH's side of the part (`zerobp_core::registration::pac::register_pooled`).
/// One registration and one twin judgement per instance, where the learned
/// backend with FPFH's second opinion runs both backends in full on every
/// instance that verifies below `verify.second_opinion_below`. When the
/// network gives nothing (an instance too large for it, degenerate
/// correspondences) this is FPFH's registration, exactly.
#[derive(Debug)]
pub struct PooledRegistrar {
    pub learned: LearnedRegistrar,
    pub fpfh: std::sync::Arc<zerobp_core::registration::pac::FpfhRegistrar>,
    name: String,
}

impl PooledRegistrar {
    pub fn new(learned: LearnedRegistrar, fpfh: std::sync::Arc<zerobp_core::registration::pac::FpfhRegistrar>) -> Self {
        let name = format!("{}+fpfh", learned.name());
        Self { learned, fpfh, name }
    }
}

impl Registrar for PooledRegistrar {
    fn name(&self) -> &str {
        &self.name
    }

    fn register(&self, scene_points: &[Point3<f64>]) -> Result<PacResult, RegistrationError> {
        let l = &self.learned;
        let extra = pose_hypotheses(&l.model, scene_points, &l.graphs, &l.params).unwrap_or_else(|e| {
            tracing::debug!(error = %e, "no learned hypotheses, FPFH's alone");
            Vec::new()
        });
        let f = &self.fpfh;
        let params = zerobp_core::registration::pac::PacParams { icp_starts: l.params.pooled_starts, ..f.params };
        Ok(zerobp_core::registration::pac::register_pooled(
            &f.model,
            scene_points,
            &zerobp_core::registration::pac::FpfhBackend,
            &params,
            &extra,
        )?)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn icp_runs_on_the_scene_resampled_at_its_own_voxel() {
        // A 40 × 40 grid at 2.5 mm (stage 0 of a 0.1 m part at 0.025·d).
        let grid: Vec<_> =
            (0..1600).map(|i| Point3::new(f64::from(i % 40) * 0.0025, f64::from(i / 40) * 0.0025, 0.5)).collect();
        let params = LearnedParams::default();
        let coarse = icp_points(&grid, 0.1, 0.0025, &params);
        // At 3 mm the 2.5 mm rows fall 5 to 6 in a voxel row: 34 × 34.
        assert!(coarse.len() < grid.len() * 3 / 4 && coarse.len() > grid.len() / 2, "{}", coarse.len());
        let off = LearnedParams { icp_voxel_frac: 0.0, ..params };
        assert_eq!(icp_points(&grid, 0.1, 0.0025, &off).len(), grid.len());
        let finer = LearnedParams { icp_voxel_frac: 0.02, ..params };
        assert_eq!(icp_points(&grid, 0.1, 0.0025, &finer).len(), grid.len());
    }

    #[test]
    fn patches_keep_the_nearest() {
        let p0: Vec<_> = (0..6).map(|i| Point3::new(i as f64, 0.0, 0.0)).collect();
        let p2 = vec![Point3::new(0.0, 0.0, 0.0), Point3::new(5.0, 0.0, 0.0)];
        assert_eq!(patches_of(&p0, &p2, 2), vec![vec![0, 1], vec![5, 4]]);
    }
}
