//! Test scaffolding shared by the pipeline's unit tests: a part model of a
//! mesh, a noise-free rendered depth frame, and a backend that knows the
//! truth.

use nalgebra::{Point3, Vector3};
use zerobp_core::frame::depth::DepthFrame;
use zerobp_core::geometry::camera::Intrinsics;
use zerobp_core::geometry::mesh::TriMesh;
use zerobp_core::geometry::symmetry::{SymmetryParams, detect_symmetries};
use zerobp_core::geometry::transform::Rigid3;
use zerobp_core::registration::pac::{DescriptorBlock, Registrar, RegistrationError};

use crate::params::PipelineParams;
use crate::part::{PartModel, PreparedPart};

pub fn model_of(mesh: &TriMesh) -> PartModel {
    let s = mesh.sample_surface(20_000, 7);
    let symmetries = detect_symmetries(mesh, &SymmetryParams::default());
    let no_blocks: [DescriptorBlock; 0] = [];
    let view = PreparedPart {
        samples: &s.points,
        normals: &s.normals,
        diameter_m: mesh.diameter(),
        symmetries: &symmetries,
        mesh: Some(mesh),
        descriptors: &no_blocks,
    };
    PartModel::new(&view, &PipelineParams::default(), "test part").expect("model")
}

/// A noise-free depth frame of `parts` (mesh, camera_from_model) by
/// splatting dense surface samples into a z-buffer, and each pixel's
/// part (index + 1; 0 = background).
pub fn render(parts: &[(&TriMesh, Rigid3)]) -> (DepthFrame, Vec<u8>) {
    let (w, h) = (320u32, 240u32);
    let k = Intrinsics { width: w, height: h, fx: 600.0, fy: 600.0, cx: 160.0, cy: 120.0 };
    let mut z = vec![0f32; (w * h) as usize];
    let mut owner = vec![0u8; (w * h) as usize];
    for (n, (mesh, pose)) in parts.iter().enumerate() {
        for p in mesh.sample_surface(400_000, 3).points {
            let pc = pose * p;
            let Some(px) = k.project(&pc) else { continue };
            let (u, v) = (px.x.round(), px.y.round());
            if u < 0.0 || v < 0.0 || u >= w as f64 || v >= h as f64 {
                continue;
            }
            let i = v as usize * w as usize + u as usize;
            if z[i] == 0.0 || (pc.z as f32) < z[i] {
                z[i] = pc.z as f32;
                owner[i] = n as u8 + 1;
            }
        }
    }
    (DepthFrame::try_new(k, z).expect("valid depth"), owner)
}

/// A backend that knows the truth: the pose of the part nearest to the
/// instance, with the instance's share of that part's view as its
/// inlier fraction — so the passes' logic is tested apart from any
/// descriptor's accuracy.
#[derive(Debug)]
pub struct Oracle {
    pub truths: Vec<Rigid3>,
    pub centroid_in_model: Point3<f64>,
    pub full_view: Vec<usize>,
}

impl Registrar for Oracle {
    fn name(&self) -> &str {
        "oracle"
    }
    fn register(&self, pts: &[Point3<f64>]) -> Result<zerobp_core::registration::pac::PacResult, RegistrationError> {
        let c = pts.iter().fold(Vector3::zeros(), |s, p| s + p.coords) / pts.len().max(1) as f64;
        let (k, pose) = self
            .truths
            .iter()
            .enumerate()
            .min_by(|a, b| {
                let d = |t: &Rigid3| ((t * self.centroid_in_model).coords - c).norm();
                d(a.1).total_cmp(&d(b.1))
            })
            .ok_or("no truth")?;
        let share = (pts.len() as f64 / self.full_view[k] as f64).min(1.0);
        Ok(zerobp_core::registration::pac::PacResult {
            camera_from_model: *pose,
            inliers: pts.len(),
            inlier_fraction: share,
            icp: None,
        })
    }
}
