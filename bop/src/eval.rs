//! From dataset files to the inputs of the pure evaluator
//! (`zerobp_core::metrics`): ground truth per image, estimates, and per
//! object the model points, diameter and symmetry flag.
//!
//! The decision here is what an object's measuring stick is made of, since
//! it sets every number: the model points are the mesh **vertices** and the
//! diameter and symmetries come from `models_info.json`, as in bop_toolkit,
//! so scores agree with it on BOP data. Only where a dataset has no
//! `models_info.json` (ROBI ships bare STL files) are the diameter (exact,
//! over the vertices) and the symmetries (detected from the geometry, never
//! assumed) derived from the mesh, and the result says so.

use std::collections::{BTreeMap, BTreeSet};
use std::path::{Path, PathBuf};

use zerobp_cad::load::{Units, load_mesh};
use zerobp_core::geometry::symmetry::{Symmetries, SymmetryParams, detect_symmetries};
use zerobp_core::metrics::{Estimate, GtInstance, ImageGt, ObjectModel};

use crate::dataset::{FrameRef, read_models_info};
use crate::error::BopError;
use crate::results::PoseEstimate;
use crate::robi::robi_name;

/// How model files are named in the models directory.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ModelNaming {
    /// `obj_XXXXXX.ply` and a required `models_info.json`.
    Bop,
    /// `<RobiName>.stl` (or `.ply`, or BOP's name), `models_info.json`
    /// optional.
    Robi,
}

/// What the evaluator uses for one object, and where it came from.
#[derive(Debug, Clone, PartialEq)]
pub struct EvalObject {
    pub obj_id: u32,
    pub mesh_path: PathBuf,
    /// Model points (mesh vertices).
    pub points: usize,
    /// The diameter used, metres.
    pub diameter_m: f64,
    /// The exact diameter of the mesh's vertices, metres: far from
    /// `diameter_m` means `models_info.json` and the mesh disagree (units?).
    pub mesh_diameter_m: f64,
    pub symmetries: Symmetries,
    /// The `models_info.json` the diameter and symmetries came from; `None`
    /// when they were derived from the mesh.
    pub info_from: Option<PathBuf>,
}

/// The models of an evaluation: descriptions and the evaluator's models.
#[derive(Debug)]
pub struct EvalModels {
    pub objects: BTreeMap<u32, EvalObject>,
    pub models: BTreeMap<u32, ObjectModel>,
}

/// The objects that have ground-truth instances in `frames`.
pub fn gt_obj_ids(frames: &[FrameRef]) -> BTreeSet<u32> {
    frames.iter().flat_map(|f| f.gt.iter().map(|g| g.obj_id)).collect()
}

fn mesh_candidates(models_dir: &Path, obj_id: u32, naming: ModelNaming) -> Vec<PathBuf> {
    let bop = models_dir.join(format!("obj_{obj_id:06}.ply"));
    match (naming, robi_name(obj_id)) {
        (ModelNaming::Robi, Some(name)) => {
            let mut v: Vec<PathBuf> =
                ["stl", "STL", "ply"].iter().map(|e| models_dir.join(format!("{name}.{e}"))).collect();
            v.push(bop);
            v
        }
        _ => vec![bop],
    }
}

/// Loads the model of every object in `obj_ids` from `models_dir`.
pub fn load_eval_models(
    models_dir: &Path,
    obj_ids: &BTreeSet<u32>,
    naming: ModelNaming,
) -> Result<EvalModels, BopError> {
    let info_path = models_dir.join("models_info.json");
    let infos =
        if naming == ModelNaming::Bop || info_path.exists() { Some(read_models_info(&info_path)?) } else { None };
    let mut out = EvalModels { objects: BTreeMap::new(), models: BTreeMap::new() };
    for &obj_id in obj_ids {
        let candidates = mesh_candidates(models_dir, obj_id, naming);
        let Some(mesh_path) = candidates.iter().find(|p| p.is_file()).cloned() else {
            let names: Vec<String> = candidates.iter().map(|p| p.display().to_string()).collect();
            return Err(BopError::Missing {
                path: candidates[0].clone(),
                what: format!("the model of object {obj_id}, which has ground truth (looked for {})", names.join(", ")),
            });
        };
        let mesh = load_mesh(&mesh_path, Units::Millimetres)?.mesh;
        let mesh_diameter_m = mesh.diameter();
        let (diameter_m, symmetries, info_from) = match &infos {
            Some(infos) => {
                let info = infos.get(&obj_id).ok_or_else(|| BopError::Inconsistent {
                    path: info_path.clone(),
                    detail: format!("object {obj_id} has ground truth but no entry here"),
                })?;
                (info.diameter_m(), info.symmetries(), Some(info_path.clone()))
            }
            None => (mesh_diameter_m, detect_symmetries(&mesh, &SymmetryParams::default()), None),
        };
        let model = ObjectModel::try_new(obj_id, mesh.vertices().to_vec(), diameter_m, !symmetries.is_asymmetric())
            .map_err(|e| BopError::BadModel { obj_id, detail: format!("{}: {e}", mesh_path.display()) })?;
        out.objects.insert(
            obj_id,
            EvalObject {
                obj_id,
                mesh_path,
                points: mesh.vertices().len(),
                diameter_m,
                mesh_diameter_m,
                symmetries,
                info_from,
            },
        );
        out.models.insert(obj_id, model);
    }
    Ok(out)
}

/// The ground truth of each frame, in metres, with the visible fraction
/// where the dataset gives it.
pub fn ground_truth(frames: &[FrameRef]) -> Result<Vec<ImageGt>, BopError> {
    frames
        .iter()
        .map(|f| {
            let instances = f
                .gt
                .iter()
                .enumerate()
                .map(|(k, g)| {
                    let camera_from_model = g.camera_from_model().ok_or_else(|| BopError::Invalid {
                        path: f.depth_path.clone(),
                        detail: format!("instance {k} of this image has a pose that is not a proper rigid transform"),
                    })?;
                    let visib_fract = (f.gt_info.len() == f.gt.len()).then(|| f.gt_info[k].visib_fract);
                    Ok(GtInstance { obj_id: g.obj_id, camera_from_model, visib_fract })
                })
                .collect::<Result<_, BopError>>()?;
            Ok(ImageGt { scene_id: f.scene_id, im_id: f.im_id, instances })
        })
        .collect()
}

/// The estimates of a result file in metres; `path` names it in errors.
pub fn estimates(results: &[PoseEstimate], path: &Path) -> Result<Vec<Estimate>, BopError> {
    results
        .iter()
        .enumerate()
        .map(|(k, e)| {
            let camera_from_model = e.camera_from_model().ok_or_else(|| BopError::Invalid {
                path: path.to_owned(),
                detail: format!("estimate {k} has a pose that is not a proper rigid transform"),
            })?;
            Ok(Estimate {
                scene_id: e.scene_id,
                im_id: e.im_id,
                obj_id: e.obj_id,
                score: e.score,
                camera_from_model,
                time_s: e.time(),
            })
        })
        .collect()
}
