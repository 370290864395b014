//! Depth rendering by ray casting: one ray per pixel against per-model BVHs.
//!
//! A z-buffer rasteriser would be faster per triangle, but ray casting gives
//! exactly what the sensor model needs at each pixel — the depth along the
//! pixel's ray, the surface normal (for grazing-angle and specular dropout)
//! and which instance was hit — and it reuses one BVH per part (parry's
//! `TriMesh`) for every copy in the pile: each copy only changes the ray's
//! frame. Each instance is cast over the pixels its bounding box projects
//! to, which also yields its unoccluded silhouette (BOP's `px_count_all`)
//! for free. Rows are split over threads; every pixel is independent, so the
//! output does not depend on the thread count.

use nalgebra::{Point3, Vector3};
use rapier3d::parry::query::{Ray, RayCast};
use rapier3d::parry::shape::{Cuboid, TriMesh as ParryTriMesh};
use rapier3d::prelude::Vector;
use zerobp_calibration::Intrinsics;
use zerobp_core::geometry::mesh::TriMesh;
use zerobp_core::geometry::transform::Rigid3;

use crate::physics::{BinSpec, to_pose};

/// Pixel owner: no surface.
pub const ID_NONE: u32 = u32::MAX;
/// Pixel owner: the bin or the table under it.
pub const ID_BIN: u32 = u32::MAX - 1;

/// A part prepared for rendering (BVH built once).
pub struct RenderMesh {
    bvh: ParryTriMesh,
    corners: Vec<Point3<f64>>,
}

impl std::fmt::Debug for RenderMesh {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("RenderMesh").field("triangles", &self.bvh.indices().len()).finish()
    }
}

impl RenderMesh {
    /// Builds the BVH of a validated mesh (model frame, metres). `None` only
    /// if parry rejects the mesh (it does not for validated meshes).
    pub fn new(mesh: &TriMesh) -> Option<Self> {
        let v: Vec<Vector> = mesh.vertices().iter().map(|p| Vector::new(p.x as f32, p.y as f32, p.z as f32)).collect();
        let bvh = ParryTriMesh::new(v, mesh.triangles().to_vec()).ok()?;
        let b = mesh.aabb();
        let corners = (0..8)
            .map(|k| {
                Point3::new(
                    if k & 1 == 0 { b.min.x } else { b.max.x },
                    if k & 2 == 0 { b.min.y } else { b.max.y },
                    if k & 4 == 0 { b.min.z } else { b.max.z },
                )
            })
            .collect();
        Some(Self { bvh, corners })
    }
}

/// A pinhole camera looking at the bin.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Camera {
    pub intrinsics: Intrinsics,
    pub camera_from_bin: Rigid3,
}

/// What the rays saw.
#[derive(Debug, Clone, PartialEq)]
pub struct RenderedFrame {
    pub width: u32,
    pub height: u32,
    /// Depth along the optical axis, metres; 0 where nothing was hit.
    pub depth_m: Vec<f32>,
    /// Index of the instance that owns each pixel, or [`ID_BIN`] / [`ID_NONE`].
    pub owner: Vec<u32>,
    /// |cos| of the angle between the pixel ray and the surface normal.
    pub cos_incidence: Vec<f32>,
    /// Per instance: pixels of its unoccluded silhouette.
    pub px_count_all: Vec<u64>,
    /// Per instance: bounding box (x, y, w, h) of its unoccluded silhouette,
    /// or (-1, -1, 0, 0) if it is out of view.
    pub bbox_all: Vec<[i32; 4]>,
}

enum Object<'a> {
    Part { mesh: &'a RenderMesh, instance: u32 },
    Box { cuboid: Cuboid },
}

struct Placed<'a> {
    object: Object<'a>,
    /// model_from_camera, f32 for parry.
    model_from_camera: rapier3d::prelude::Pose,
    /// Pixel rectangle [u0, u1) × [v0, v1).
    rect: [u32; 4],
}

/// Projected pixel rectangle of points in the camera frame (None if behind).
fn rect_of(points_in_camera: impl Iterator<Item = Point3<f64>>, k: &Intrinsics) -> Option<[u32; 4]> {
    let (mut u0, mut v0, mut u1, mut v1) = (f64::INFINITY, f64::INFINITY, f64::NEG_INFINITY, f64::NEG_INFINITY);
    for p in points_in_camera {
        let px = k.project(&p)?;
        u0 = u0.min(px.x);
        v0 = v0.min(px.y);
        u1 = u1.max(px.x);
        v1 = v1.max(px.y);
    }
    let clamp = |x: f64, hi: u32| x.clamp(0.0, hi as f64) as u32;
    let r = [
        clamp(u0.floor() - 1.0, k.width),
        clamp(v0.floor() - 1.0, k.height),
        clamp(u1.ceil() + 2.0, k.width),
        clamp(v1.ceil() + 2.0, k.height),
    ];
    (r[0] < r[2] && r[1] < r[3]).then_some(r)
}

/// Renders the parts at `bin_from_model` in `bin` as seen by `camera`.
pub fn render(
    mesh: &RenderMesh,
    bin_from_model: &[Rigid3],
    bin: &BinSpec,
    camera: &Camera,
    threads: usize,
) -> RenderedFrame {
    let k = camera.intrinsics;
    let (w, h) = (k.width, k.height);
    let mut objects: Vec<Placed<'_>> = Vec::new();
    for (i, b_from_m) in bin_from_model.iter().enumerate() {
        let camera_from_model = camera.camera_from_bin * b_from_m;
        if let Some(rect) = rect_of(mesh.corners.iter().map(|c| camera_from_model * c), &k) {
            objects.push(Placed {
                object: Object::Part { mesh, instance: i as u32 },
                model_from_camera: to_pose(&camera_from_model.inverse()),
                rect,
            });
        }
    }
    // Bin floor, four walls and a table under everything.
    let [ix, iy, iz] = bin.inner_m;
    let (wl, fl) = (bin.wall_m, bin.floor_m);
    let boxes = [
        ([ix / 2.0 + wl, iy / 2.0 + wl, fl / 2.0], [0.0, 0.0, -fl / 2.0]),
        ([wl / 2.0, iy / 2.0 + wl, iz / 2.0], [ix / 2.0 + wl / 2.0, 0.0, iz / 2.0]),
        ([wl / 2.0, iy / 2.0 + wl, iz / 2.0], [-ix / 2.0 - wl / 2.0, 0.0, iz / 2.0]),
        ([ix / 2.0 + wl, wl / 2.0, iz / 2.0], [0.0, iy / 2.0 + wl / 2.0, iz / 2.0]),
        ([ix / 2.0 + wl, wl / 2.0, iz / 2.0], [0.0, -iy / 2.0 - wl / 2.0, iz / 2.0]),
        ([10.0, 10.0, 0.05], [0.0, 0.0, -fl - 0.05]),
    ];
    for (half, centre) in boxes {
        let camera_from_box = camera.camera_from_bin * Rigid3::translation(centre[0], centre[1], centre[2]);
        let corners = (0..8).map(|c| {
            Point3::new(
                if c & 1 == 0 { -half[0] } else { half[0] },
                if c & 2 == 0 { -half[1] } else { half[1] },
                if c & 4 == 0 { -half[2] } else { half[2] },
            )
        });
        let corners: Vec<Point3<f64>> = corners.map(|c| camera_from_box * c).collect();
        // The table extends behind the camera's field: cover the whole image.
        let rect = if half[0] > 5.0 { Some([0, 0, w, h]) } else { rect_of(corners.into_iter(), &k) };
        if let Some(rect) = rect {
            objects.push(Placed {
                object: Object::Box {
                    cuboid: Cuboid::new(Vector::new(half[0] as f32, half[1] as f32, half[2] as f32)),
                },
                model_from_camera: to_pose(&camera_from_box.inverse()),
                rect,
            });
        }
    }

    let n_pix = (w * h) as usize;
    let mut depth_m = vec![0f32; n_pix];
    let mut owner = vec![ID_NONE; n_pix];
    let mut cos_incidence = vec![0f32; n_pix];
    let n_inst = bin_from_model.len();
    let threads = threads.clamp(1, 64);
    let band = (h as usize).div_ceil(threads).max(1);
    let mut counts = vec![vec![0u64; n_inst]; threads];
    let mut bboxes = vec![vec![[u32::MAX, u32::MAX, 0u32, 0u32]; n_inst]; threads];
    std::thread::scope(|s| {
        let chunks = depth_m
            .chunks_mut(band * w as usize)
            .zip(owner.chunks_mut(band * w as usize))
            .zip(cos_incidence.chunks_mut(band * w as usize))
            .zip(counts.iter_mut().zip(bboxes.iter_mut()))
            .enumerate();
        for (t, (((dep, own), cosi), (cnt, bbx))) in chunks {
            let objects = &objects;
            s.spawn(move || {
                let v_start = (t * band) as u32;
                let v_end = (v_start + band as u32).min(h);
                for obj in objects {
                    let [u0, v0, u1, v1] = obj.rect;
                    let (va, vb) = (v0.max(v_start), v1.min(v_end));
                    for v in va..vb {
                        for u in u0..u1 {
                            let d_cam =
                                Vector::new(((u as f64 - k.cx) / k.fx) as f32, ((v as f64 - k.cy) / k.fy) as f32, 1.0);
                            let ray =
                                Ray::new(obj.model_from_camera.translation, obj.model_from_camera.rotation * d_cam);
                            let hit = match &obj.object {
                                Object::Part { mesh, .. } => mesh.bvh.cast_local_ray_and_get_normal(&ray, 50.0, true),
                                Object::Box { cuboid } => cuboid.cast_local_ray_and_get_normal(&ray, 50.0, true),
                            };
                            let Some(hit) = hit else { continue };
                            let z = hit.time_of_impact; // d_cam.z = 1: time of impact is depth
                            if z <= 0.0 {
                                continue;
                            }
                            let idx = ((v - v_start) * w + u) as usize;
                            if let Object::Part { instance, .. } = obj.object {
                                let i = instance as usize;
                                cnt[i] += 1;
                                let b = &mut bbx[i];
                                *b = [b[0].min(u), b[1].min(v), b[2].max(u), b[3].max(v)];
                            }
                            if dep[idx] == 0.0 || z < dep[idx] {
                                dep[idx] = z;
                                own[idx] = match obj.object {
                                    Object::Part { instance, .. } => instance,
                                    Object::Box { .. } => ID_BIN,
                                };
                                let n_cam = obj.model_from_camera.rotation.inverse() * hit.normal;
                                cosi[idx] = (n_cam.dot(d_cam) / d_cam.length()).abs();
                            }
                        }
                    }
                }
            });
        }
    });
    let mut px_count_all = vec![0u64; n_inst];
    let mut bbox = vec![[u32::MAX, u32::MAX, 0u32, 0u32]; n_inst];
    for t in 0..threads {
        for i in 0..n_inst {
            px_count_all[i] += counts[t][i];
            let (a, b) = (&mut bbox[i], bboxes[t][i]);
            *a = [a[0].min(b[0]), a[1].min(b[1]), a[2].max(b[2]), a[3].max(b[3])];
        }
    }
    let bbox_all = bbox
        .iter()
        .zip(&px_count_all)
        .map(|(b, &n)| {
            if n == 0 {
                [-1, -1, 0, 0]
            } else {
                [b[0] as i32, b[1] as i32, (b[2] - b[0] + 1) as i32, (b[3] - b[1] + 1) as i32]
            }
        })
        .collect();
    RenderedFrame { width: w, height: h, depth_m, owner, cos_incidence, px_count_all, bbox_all }
}

/// A camera above the bin centre looking straight down, high enough that
/// the whole bin (outer rim) is in view, with its x axis along the bin's.
pub fn camera_above(bin: &BinSpec, intrinsics: Intrinsics, margin: f64) -> Rigid3 {
    let [ix, iy, iz] = bin.inner_m;
    let (ox, oy) = (ix / 2.0 + bin.wall_m, iy / 2.0 + bin.wall_m);
    let k = intrinsics;
    // Distance from the camera to the rim so that the rim fits, with the
    // margin (1.05: 5 % to spare).
    let half_w = (k.cx.min(k.width as f64 - k.cx)) / k.fx;
    let half_h = (k.cy.min(k.height as f64 - k.cy)) / k.fy;
    let dist = margin * (ox / half_w).max(oy / half_h);
    // camera_from_bin: the camera sits at z = iz + dist, optical axis −z_bin,
    // image y along −y_bin (a half turn about x).
    let bin_from_camera = Rigid3::from_parts(
        Vector3::new(0.0, 0.0, iz + dist).into(),
        nalgebra::UnitQuaternion::from_axis_angle(&Vector3::x_axis(), std::f64::consts::PI),
    );
    bin_from_camera.inverse()
}

#[cfg(test)]
mod tests {
    use super::*;

    fn k() -> Intrinsics {
        Intrinsics::try_new(320, 240, 300.0, 300.0, 160.0, 120.0).expect("valid")
    }

    #[test]
    fn a_box_on_the_floor_renders_at_the_right_depth() {
        let bin = BinSpec { inner_m: [0.3, 0.2, 0.1], wall_m: 0.01, floor_m: 0.02 };
        let cube = TriMesh::cuboid(Point3::new(-0.02, -0.02, -0.02), Point3::new(0.02, 0.02, 0.02));
        let mesh = RenderMesh::new(&cube).expect("bvh");
        let cam = Camera { intrinsics: k(), camera_from_bin: camera_above(&bin, k(), 1.05) };
        let on_floor = Rigid3::translation(0.0, 0.0, 0.02);
        let one = render(&mesh, &[on_floor], &bin, &cam, 1);
        let camera_z = cam.camera_from_bin.inverse().translation.vector.z;
        // Image centre: the cube top at z_bin = 0.04.
        let centre = (120 * 320 + 160) as usize;
        assert_eq!(one.owner[centre], 0);
        assert!((one.depth_m[centre] as f64 - (camera_z - 0.04)).abs() < 1e-5);
        assert!((one.cos_incidence[centre] - 1.0).abs() < 1e-4);
        // A floor pixel near the corner of the image is the bin.
        assert_eq!(one.owner[(30 * 320 + 60) as usize], ID_BIN);
        // The silhouette is a square of 4 cm at that depth.
        let side_px = 0.04 * 300.0 / (camera_z - 0.04);
        assert!(
            (one.px_count_all[0] as f64 - side_px * side_px).abs() < 4.0 * side_px + 4.0,
            "{}",
            one.px_count_all[0]
        );
        let visible = one.owner.iter().filter(|&&o| o == 0).count() as u64;
        assert_eq!(visible, one.px_count_all[0], "nothing occludes it");
        // Threads do not change a single pixel.
        assert_eq!(render(&mesh, &[on_floor], &bin, &cam, 3), one);
    }

    #[test]
    fn occlusion_keeps_the_nearest_surface() {
        let bin = BinSpec { inner_m: [0.3, 0.2, 0.1], wall_m: 0.01, floor_m: 0.02 };
        let cube = TriMesh::cuboid(Point3::new(-0.02, -0.02, -0.02), Point3::new(0.02, 0.02, 0.02));
        let mesh = RenderMesh::new(&cube).expect("bvh");
        let cam = Camera { intrinsics: k(), camera_from_bin: camera_above(&bin, k(), 1.05) };
        let low = Rigid3::translation(0.0, 0.0, 0.02);
        let high = Rigid3::translation(0.01, 0.0, 0.06);
        let f = render(&mesh, &[low, high], &bin, &cam, 2);
        let centre = (120 * 320 + 160) as usize;
        assert_eq!(f.owner[centre], 1, "the upper cube hides the lower one");
        let visible_low = f.owner.iter().filter(|&&o| o == 0).count() as u64;
        assert!(visible_low < f.px_count_all[0] / 2);
    }
}
