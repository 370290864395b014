//! A part ready for registration: its surface at two resolutions, its
//! symmetries and near-symmetric twins, and the one registration backend
//! chosen for it when it was loaded; and a part ready for a cycle: that,
//! its grasps and its gripper ([`PickablePart`]), and how grasps are chosen
//! ([`PickSettings`]).

use std::collections::BTreeMap;
use std::sync::Arc;

use nalgebra::{Matrix3, Point3, Vector3};
use serde::{Deserialize, Serialize};
use zerobp_core::geometry::mesh::TriMesh;
use zerobp_core::geometry::spatial::{KdTree3, RadiusGrid};
use zerobp_core::geometry::symmetry::Symmetries;
use zerobp_core::geometry::transform::Rigid3;
use zerobp_core::geometry::twins::{TWIN_BLOCK, TWIN_ROW, near_symmetries, twins_from_rows};
use zerobp_core::grasp::{Gripper, PickModel, PickParams};
use zerobp_core::registration::pac::{
    DescriptorBlock, FpfhBackend, FpfhRegistrar, PacError, PacModel, Precomputed, Registrar, fpfh_cache_version,
};
use zerobp_learned::{LearnedModel, LearnedRegistrar, PacGraphs, PooledRegistrar};

use crate::params::{PipelineParams, Twins};

/// Which registration backend serves the parts (config `estimator.backend`,
/// CLI `--backend`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Backend {
    /// Handcrafted FPFH descriptors with position-aware reweighting.
    #[default]
    Fpfh,
    /// The learned PAC network, fp32 graphs.
    Learned,
    /// The learned PAC network, static-QDQ int8 graphs.
    LearnedInt8,
    /// The learned PAC network, dynamically quantized int8 graphs (weights
    /// int8, activations quantized per call).
    LearnedDyn8,
}

impl Backend {
    /// The name used in the config and on the command line.
    pub fn as_str(self) -> &'static str {
        match self {
            Backend::Fpfh => "fpfh",
            Backend::Learned => "learned",
            Backend::LearnedInt8 => "learned-int8",
            Backend::LearnedDyn8 => "learned-dyn8",
        }
    }

    /// The learned network's precision, for the learned backends.
    pub fn precision(self) -> Option<zerobp_learned::Precision> {
        match self {
            Backend::Fpfh => None,
            Backend::Learned => Some(zerobp_learned::Precision::Fp32),
            Backend::LearnedInt8 => Some(zerobp_learned::Precision::Int8),
            Backend::LearnedDyn8 => Some(zerobp_learned::Precision::Dyn8),
        }
    }
}

impl std::fmt::Display for Backend {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.as_str())
    }
}

impl std::str::FromStr for Backend {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "fpfh" => Ok(Backend::Fpfh),
            "learned" => Ok(Backend::Learned),
            "learned-int8" => Ok(Backend::LearnedInt8),
            "learned-dyn8" => Ok(Backend::LearnedDyn8),
            other => Err(format!(
                "unknown backend \"{other}\": use \"fpfh\", \"learned\", \"learned-int8\" or \"learned-dyn8\""
            )),
        }
    }
}

/// What the pipeline needs of a prepared CAD model (the store's body, or a
/// mesh prepared on the fly): plain data, no files.
#[derive(Debug, Clone, Copy)]
pub struct PreparedPart<'a> {
    /// Dense surface samples and their outward unit normals (model frame, metres).
    pub samples: &'a [Point3<f64>],
    pub normals: &'a [Vector3<f64>],
    pub diameter_m: f64,
    pub symmetries: &'a Symmetries,
    /// The validated mesh, for the twin search when no cached block fits
    /// (none and no block: no twins).
    pub mesh: Option<&'a TriMesh>,
    /// Blocks cached with the model (FPFH, learned backbone, twins).
    pub descriptors: &'a [DescriptorBlock],
}

/// Why a part cannot be registered.
#[derive(Debug, thiserror::Error)]
pub enum PartError {
    #[error("PAC model of {part}: {source}")]
    Pac { part: String, source: PacError },
    #[error("learned model of {part}: {source}")]
    Learned { part: String, source: zerobp_learned::LearnedError },
}

/// A part ready for registration.
#[derive(Debug)]
pub struct PartModel {
    /// The backend chosen at load: FPFH, or the learned network with FPFH
    /// as its per-instance fallback and second opinion
    /// ([`PartModel::second_opinion`]).
    pub registrar: Box<dyn Registrar>,
    /// Fine points and normals in the model frame, metres: for verification
    /// and overlays.
    pub points: Vec<Point3<f64>>,
    pub normals: Vec<Vector3<f64>>,
    /// k-d tree over `points`.
    pub tree: KdTree3,
    /// The dense surface samples (model frame): the fine check that tells a
    /// pose from its near-symmetric twin.
    pub dense_points: Vec<Point3<f64>>,
    pub dense_normals: Vec<Vector3<f64>>,
    pub dense_tree: KdTree3,
    /// The dense samples again, for the twin judge's count at its
    /// tolerance ([`crate::params::Twins::judge_tol_m`]): the same answers
    /// as `dense_tree`'s, faster.
    pub dense_grid: RadiusGrid,
    /// …and at its coarse tolerance ([`crate::params::Twins::coarse_tol_m`]).
    pub dense_coarse_grid: RadiusGrid,
    /// Rotations (`model_from_model`) that map most of the surface onto
    /// itself without being symmetries: a hole or a boss on one side only.
    /// A registered pose is checked against each of these twins.
    pub near_symmetries: Vec<Rigid3>,
    /// Centroid of `points` and their principal axes (columns, model
    /// frame): the pivot and axes of the search around a failed pose.
    pub centroid: Point3<f64>,
    pub principal_axes: Matrix3<f64>,
    pub diameter_m: f64,
    pub symmetries: Symmetries,
    /// The FPFH side, kept for the learned backend: pooled with it, or its
    /// fallback and second opinion.
    fpfh: Arc<FpfhRegistrar>,
    /// The part runs the network alone, FPFH its fallback and second
    /// opinion (`[learned] pooled = false`).
    pub(crate) fpfh_second_opinion: bool,
}

impl PartModel {
    /// The part with the FPFH backend. `what` names it in errors and logs.
    pub fn new(part: &PreparedPart<'_>, params: &PipelineParams, what: &str) -> Result<Self, PartError> {
        // The store caches the CAD side's FPFH descriptors at prepare time.
        let version = fpfh_cache_version(&params.pac);
        let cached: Vec<Vec<f32>> = part
            .descriptors
            .iter()
            .find(|b| b.backend == "fpfh" && b.backend_version == version && b.dim > 0)
            .map(|b| b.data.chunks(b.dim as usize).map(<[f32]>::to_vec).collect())
            .unwrap_or_default();
        let backend = Precomputed { inner: &FpfhBackend, rows: &cached };
        let pac = PacModel::new(part.samples, part.normals, part.diameter_m, &backend, &params.pac)
            .map_err(|source| PartError::Pac { part: what.to_string(), source })?;
        let points = pac.fine_points_in_model();
        let normals = pac.fine_normals().to_vec();
        let (near_symmetries, twins_cached) = twins_of(part, &params.twins);
        let fpfh = Arc::new(FpfhRegistrar { model: pac, params: params.pac });
        let (centroid, principal_axes) = principal_frame(&points);
        let tree = KdTree3::with_nearest_grid(
            &points,
            zerobp_core::registration::pac::ICP_REACH_FRAC * part.diameter_m,
            params.pac.voxel_frac * part.diameter_m,
        );
        tracing::info!(
            part = %what,
            near_symmetries = near_symmetries.len(),
            twins_cached,
            nearest_grid_kib = tree.nearest_grid_bytes() / 1024,
            "registration model ready"
        );
        Ok(Self {
            centroid,
            principal_axes,
            registrar: Box::new(fpfh.clone()),
            tree,
            dense_tree: KdTree3::new(part.samples),
            dense_grid: RadiusGrid::new(part.samples, params.twins.judge_tol_m(part.diameter_m)).with_band(),
            dense_coarse_grid: RadiusGrid::new(part.samples, params.twins.coarse_tol_m(part.diameter_m)).with_band(),
            dense_points: part.samples.to_vec(),
            dense_normals: part.normals.to_vec(),
            near_symmetries,
            points,
            normals,
            diameter_m: part.diameter_m,
            symmetries: part.symmetries.clone(),
            fpfh,
            fpfh_second_opinion: false,
        })
    }

    /// Switches the part to the learned network (its backbone features from
    /// the part's cached blocks when they were made by this network, else
    /// computed now): pooled with FPFH's hypotheses (`[learned] pooled`,
    /// the default), or alone with FPFH its fallback and second opinion
    /// per instance. An error leaves the part on FPFH.
    pub fn use_learned(
        &mut self,
        graphs: &Arc<PacGraphs>,
        part: &PreparedPart<'_>,
        params: &PipelineParams,
        what: &str,
    ) -> Result<(), PartError> {
        let lp = params.learned;
        let model =
            LearnedModel::with_cache(graphs, part.samples, part.normals, part.diameter_m, &lp, part.descriptors)
                .map_err(|source| PartError::Learned { part: what.to_string(), source })?;
        let learned = LearnedRegistrar::new(graphs.clone(), model, lp);
        self.fpfh_second_opinion = !lp.pooled;
        self.registrar =
            if lp.pooled { Box::new(PooledRegistrar::new(learned, self.fpfh.clone())) } else { Box::new(learned) };
        Ok(())
    }

    /// The backend asked again when the registrar gives no pose (a segment
    /// too large for the network's fixed sizes, degenerate correspondences)
    /// or one that verifies poorly
    /// ([`crate::params::Verify::second_opinion_below`]): FPFH for a part
    /// on the network alone, none for a part on FPFH alone or on the
    /// network pooled with FPFH (which holds FPFH's hypotheses already).
    pub fn second_opinion(&self) -> Option<&dyn Registrar> {
        self.fpfh_second_opinion.then(|| self.fpfh.as_ref() as &dyn Registrar)
    }

    /// The backend serving this part.
    pub fn backend_name(&self) -> &str {
        self.registrar.name()
    }
}

/// Centroid and principal axes (eigenvectors of the covariance,
/// columns) of `points`.
fn principal_frame(points: &[Point3<f64>]) -> (Point3<f64>, Matrix3<f64>) {
    let (centroid, scatter, n) = zerobp_core::geometry::cloud::scatter(points.iter());
    (centroid, (scatter / n.max(1) as f64).symmetric_eigen().eigenvectors)
}

/// The part's twins for `twins`: its cached block when the store made it
/// with this search, else searched on its mesh now (none without a mesh),
/// and whether they came from the cache.
pub fn twins_of(part: &PreparedPart<'_>, twins: &Twins) -> (Vec<Rigid3>, bool) {
    let search = twins.search();
    let version = search.cache_version();
    let cached = part
        .descriptors
        .iter()
        .filter(|b| b.backend == TWIN_BLOCK && b.backend_version == version && b.dim as usize == TWIN_ROW)
        .find_map(|b| twins_from_rows(&b.data));
    match (cached, part.mesh) {
        (Some(t), _) => (t, true),
        (None, Some(m)) => (near_symmetries(m, part.symmetries, &search), false),
        (None, None) => (Vec::new(), false),
    }
}
/// A part ready for a cycle: its registration model, grasps and gripper.
#[derive(Debug)]
pub struct PickablePart {
    pub part: PartModel,
    /// The grasp model under key 0 (the shape `choose_grasp` takes).
    pub pick: BTreeMap<u32, PickModel>,
    pub gripper: Gripper,
}

/// How grasps are chosen.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct PickSettings {
    pub params: PickParams,
    /// Candidates scoring below this are never picked.
    pub min_score: f64,
}

impl Default for PickSettings {
    fn default() -> Self {
        Self { params: PickParams::default(), min_score: 0.2 }
    }
}

#[cfg(test)]
mod tests {
    use super::Backend;
    use zerobp_learned::Precision;

    #[test]
    fn every_backend_name_parses_back_to_it_and_picks_its_precision() {
        let all = [Backend::Fpfh, Backend::Learned, Backend::LearnedInt8, Backend::LearnedDyn8];
        for b in all {
            assert_eq!(b.as_str().parse::<Backend>(), Ok(b));
        }
        let precisions: Vec<Option<Precision>> = all.iter().map(|b| b.precision()).collect();
        assert_eq!(precisions, [None, Some(Precision::Fp32), Some(Precision::Int8), Some(Precision::Dyn8)]);
        let e = "learned-fp16".parse::<Backend>().expect_err("no such backend");
        assert!(e.contains("learned-fp16") && e.contains("learned-dyn8"), "{e}");
    }
}
