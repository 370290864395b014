//! Parts from files, for the pipeline: the prepared model (the store's body,
//! or a mesh prepared on the fly), its learned features, and its grasps —
//! the grasp file found once, the automatic suction grasps chosen once, for
//! the daemon and the grasp benchmark alike.

use std::path::{Path, PathBuf};
use std::sync::Arc;

use anyhow::{Context, Result, bail};
use nalgebra::{Point3, Vector3};
use zerobp_cad::grasps::{DEFAULT_CONTINUOUS_STEPS, GraspFile, read_grasp_file};
use zerobp_cad::load::{Units, load_mesh};
use zerobp_cad::store::{ModelBody, PrepareParams, prepare_body};
use zerobp_core::geometry::mesh::TriMesh;
use zerobp_core::geometry::symmetry::Symmetries;
use zerobp_core::grasp::{ApproachLimits, AutoGraspParams, Grasp, Gripper};
use zerobp_learned::PacGraphs;
use zerobp_pipeline::pick::{AUTO_CUP_LENGTH_M, AUTO_CUP_RADII_M, auto_suction};
use zerobp_pipeline::{PartModel, PipelineParams, PreparedPart};

/// The pipeline's tunables from a TOML file (any subset of `zerobp estimate
/// --print-params`; unknown keys are errors naming the key).
pub fn read_pipeline_params(path: &Path) -> Result<PipelineParams> {
    let text =
        std::fs::read_to_string(path).with_context(|| format!("cannot read the parameter file {}", path.display()))?;
    toml::from_str(&text)
        .with_context(|| format!("{}: not a valid parameter file (see zerobp estimate --print-params)", path.display()))
}

/// The pipeline's view of a prepared body (`mesh`: its validated mesh, for
/// the twin search when the body does not cache the twins).
pub fn prepared_view<'a>(body: &'a ModelBody, mesh: Option<&'a TriMesh>) -> PreparedPart<'a> {
    PreparedPart {
        samples: &body.samples.points,
        normals: &body.samples.normals,
        diameter_m: body.diameter_m,
        symmetries: &body.symmetries,
        mesh,
        descriptors: &body.descriptors,
    }
}

/// The part of a prepared body, with the learned backend when `graphs` is
/// given and the part fits the network (else FPFH, with a warning).
pub fn part_from_body(
    body: &ModelBody,
    params: &PipelineParams,
    graphs: Option<&Arc<PacGraphs>>,
    what: &str,
) -> Result<PartModel> {
    let mesh = body.mesh().ok();
    let view = prepared_view(body, mesh.as_ref());
    let mut part = PartModel::new(&view, params, what)?;
    if let Some(g) = graphs {
        // A part the network cannot take (e.g. its pyramid exceeds the
        // model sizes) keeps the FPFH backend.
        if let Err(e) = part.use_learned(g, &view, params, what) {
            tracing::warn!(part = %what, error = %e, "learned backend unavailable for this part, using FPFH");
        }
    }
    Ok(part)
}

/// The part of a mesh file in millimetres (prepared on the fly, not cached).
pub fn part_from_mesh(path: &Path, params: &PipelineParams, graphs: Option<&Arc<PacGraphs>>) -> Result<PartModel> {
    let mesh = load_mesh(path, Units::Millimetres)?.mesh;
    let body =
        prepare_body(&mesh, &PrepareParams::default()).with_context(|| format!("preparing {}", path.display()))?;
    part_from_body(&body, params, graphs, &path.display().to_string())
}

/// The first grasp file that exists among `candidates` (for an installed
/// part: beside its store artifact, then beside the CAD file it was
/// prepared from), read and validated, with its path.
pub fn find_grasp_file(candidates: &[PathBuf]) -> Result<Option<(GraspFile, PathBuf)>> {
    for path in candidates {
        if path.exists() {
            return Ok(Some((read_grasp_file(path)?, path.clone())));
        }
    }
    Ok(None)
}

/// A part's grasps for one gripper, and where they came from.
#[derive(Debug)]
pub struct PartGrasps {
    pub gripper: Gripper,
    pub grasps: Vec<Grasp>,
    pub approach: ApproachLimits,
    pub continuous_steps: usize,
    /// The grasp file's path, or "automatic suction grasps".
    pub from: String,
}

/// zerobp's own suction cup, when the gripper is "suction" and no grasp
/// file defines it: the radii tried (largest first) and the cup's length.
#[derive(Debug, Clone)]
pub struct OwnCup {
    pub radii_m: Vec<f64>,
    pub length_m: f64,
}

impl Default for OwnCup {
    fn default() -> Self {
        Self { radii_m: AUTO_CUP_RADII_M.to_vec(), length_m: AUTO_CUP_LENGTH_M }
    }
}

/// The grasps of gripper `gripper` for a part with surface samples
/// `points`/`normals`: the grasp file's grasps for that gripper, else, for
/// "suction" without a definition in the file, automatic suction grasps
/// with [`OwnCup`]. A gripper other than "suction" must be defined in the
/// grasp file, with grasps. `approach` applies when no grasp file sets
/// the limits.
pub fn resolve_grasps(
    file: Option<&(GraspFile, PathBuf)>,
    gripper: &str,
    points: &[Point3<f64>],
    normals: &[Vector3<f64>],
    symmetries: &Symmetries,
    own_cup: &OwnCup,
    approach: ApproachLimits,
) -> Result<PartGrasps> {
    let file_gripper = file.and_then(|(f, _)| f.gripper(gripper)).cloned();
    if file_gripper.is_none() && gripper != "suction" {
        bail!(
            "gripper '{gripper}' is not defined in the part's grasp file ({})",
            file.map(|(_, p)| p.display().to_string()).unwrap_or_else(|| "none found".into())
        );
    }
    if let Some((f, path)) = file {
        let grasps: Vec<Grasp> = f.grasps.iter().filter(|x| x.gripper == gripper).cloned().collect();
        if !grasps.is_empty() {
            return Ok(PartGrasps {
                gripper: file_gripper.unwrap_or_else(Gripper::default_suction),
                grasps,
                approach: f.approach,
                continuous_steps: f.continuous_steps,
                from: path.display().to_string(),
            });
        }
        if file_gripper.is_some() {
            bail!("{} has no grasp for gripper '{gripper}'", path.display());
        }
    }
    let approach = file.map(|(f, _)| f.approach).unwrap_or(approach);
    let auto = auto_suction(
        points,
        normals,
        symmetries,
        &own_cup.radii_m,
        own_cup.length_m,
        approach.max_tilt_rad,
        &AutoGraspParams::default(),
    )
    .context("suction cup")?;
    let trials: Vec<String> = auto
        .trials
        .iter()
        .map(|t| format!("{:.1} mm: {} grasps, {:.0} %", t.radius_m * 1e3, t.grasps, t.coverage * 100.0))
        .collect();
    tracing::debug!(cups = %trials.join("; "), "automatic suction cup sizes (grasps, orientations covered)");
    Ok(PartGrasps {
        gripper: auto.gripper,
        grasps: auto.grasps,
        approach,
        continuous_steps: DEFAULT_CONTINUOUS_STEPS,
        from: "automatic suction grasps".into(),
    })
}

/// A suction cup's copies over a part's symmetries keep only those whose
/// disc lies on the part (see `PickModel::retain_supported_cups`).
pub fn drop_unsupported_cups(pick: &mut zerobp_core::grasp::PickModel, gripper: &Gripper, what: &str) {
    if let zerobp_core::grasp::GripperShape::Suction { radius_m, .. } = gripper.shape {
        let dropped = pick.retain_supported_cups(radius_m, zerobp_pipeline::pick::CUP_SUPPORT_TOLERANCE_M);
        if dropped > 0 {
            tracing::debug!(part = %what, dropped, kept = pick.grasps().len(), "symmetric copies of cups off the surface dropped");
        }
    }
}
