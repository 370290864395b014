//! Triangle meshes of CAD parts: validation, measures (area, bounding box,
//! exact diameter) and seeded area-weighted surface sampling.
//!
//! A `TriMesh` is validated on construction (finite vertices, indices in
//! range, positive area), so every later stage can rely on it; a size check is
//! a separate policy because a 2 m part is legal but usually means the file
//! was exported in the wrong unit, and only the loader knows what the user
//! asked for. Coordinates are metres in the model frame.

use nalgebra::{Point3, Vector3};
use serde::{Deserialize, Serialize};
use thiserror::Error;

use crate::rng::SplitMix64;

/// Why a mesh is unusable.
#[derive(Debug, Error, Clone, PartialEq)]
pub enum MeshError {
    /// The mesh has no vertices or no triangles.
    #[error("mesh is empty ({vertices} vertices, {triangles} triangles)")]
    Empty { vertices: usize, triangles: usize },
    /// A vertex coordinate is NaN or infinite.
    #[error("vertex {index} is not finite ({x}, {y}, {z})")]
    NonFiniteVertex { index: usize, x: f64, y: f64, z: f64 },
    /// A triangle refers to a vertex that does not exist.
    #[error("triangle {triangle} refers to vertex {index}, but there are only {vertices}")]
    IndexOutOfRange { triangle: usize, index: u32, vertices: usize },
    /// Every triangle is degenerate: nothing to sample.
    #[error("all {triangles} triangles have zero area")]
    ZeroArea { triangles: usize },
    /// The coordinates are so large that the surface area is not a finite
    /// number (no real part; a corrupt or mis-scaled file).
    #[error("the surface area is not finite ({area}): the coordinates are far too large")]
    NonFiniteArea { area: f64 },
    /// The largest bounding-box side is outside the plausible range for a
    /// bin-picking part.
    #[error("part is {size_m:.6} m across, outside the plausible {min_m} m to {max_m} m: {hint}")]
    ImplausibleSize { size_m: f64, min_m: f64, max_m: f64, hint: &'static str },
}

/// Axis-aligned bounding box, metres.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Aabb {
    pub min: Point3<f64>,
    pub max: Point3<f64>,
}

impl Aabb {
    pub fn of(points: &[Point3<f64>]) -> Option<Self> {
        let first = *points.first()?;
        let mut b = Aabb { min: first, max: first };
        for p in points {
            b.min = b.min.inf(p);
            b.max = b.max.sup(p);
        }
        Some(b)
    }

    pub fn size(&self) -> Vector3<f64> {
        self.max - self.min
    }

    pub fn center(&self) -> Point3<f64> {
        nalgebra::center(&self.min, &self.max)
    }
}

/// Range of part sizes (largest bounding-box side) accepted without
/// `--units` being questioned.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct SizeLimits {
    pub min_m: f64,
    pub max_m: f64,
}

impl Default for SizeLimits {
    /// 1 mm to 2 m: a part outside this range almost always means a file in
    /// metres read as millimetres, or the other way round.
    fn default() -> Self {
        Self { min_m: 0.001, max_m: 2.0 }
    }
}

/// A validated triangle mesh in the model frame, metres.
#[derive(Debug, Clone, PartialEq)]
pub struct TriMesh {
    vertices: Vec<Point3<f64>>,
    triangles: Vec<[u32; 3]>,
}

/// Points sampled on a mesh surface with the normal of the face each lies on.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SurfaceSamples {
    /// N×3, model frame, metres.
    pub points: Vec<Point3<f64>>,
    /// N unit normals, oriented by the triangle winding (outward for a
    /// consistently wound closed mesh).
    pub normals: Vec<Vector3<f64>>,
}

impl SurfaceSamples {
    /// The samples facing a camera at the origin when the part is at
    /// `camera_from_model`: a partial view as a depth camera sees it, without
    /// occlusion (camera frame, metres). Tests and benchmarks register these.
    pub fn facing_camera(&self, camera_from_model: &crate::geometry::transform::Rigid3) -> Vec<Point3<f64>> {
        self.points
            .iter()
            .zip(&self.normals)
            .map(|(p, n)| (camera_from_model * p, camera_from_model.rotation * n))
            .filter(|(p, n)| n.dot(&p.coords) < 0.0)
            .map(|(p, _)| p)
            .collect()
    }
}

impl TriMesh {
    /// Validates and wraps a mesh. Degenerate triangles are allowed (CAD
    /// exports often have slivers) as long as the total area is positive.
    pub fn try_new(vertices: Vec<Point3<f64>>, triangles: Vec<[u32; 3]>) -> Result<Self, MeshError> {
        if vertices.is_empty() || triangles.is_empty() {
            return Err(MeshError::Empty { vertices: vertices.len(), triangles: triangles.len() });
        }
        if let Some((index, v)) = vertices.iter().enumerate().find(|(_, v)| !v.coords.iter().all(|c| c.is_finite())) {
            return Err(MeshError::NonFiniteVertex { index, x: v.x, y: v.y, z: v.z });
        }
        for (t, tri) in triangles.iter().enumerate() {
            if let Some(&index) = tri.iter().find(|&&i| i as usize >= vertices.len()) {
                return Err(MeshError::IndexOutOfRange { triangle: t, index, vertices: vertices.len() });
            }
        }
        let mesh = Self { vertices, triangles };
        let area = mesh.area();
        if area <= 0.0 {
            return Err(MeshError::ZeroArea { triangles: mesh.triangles.len() });
        }
        if !area.is_finite() {
            return Err(MeshError::NonFiniteArea { area });
        }
        Ok(mesh)
    }

    pub fn vertices(&self) -> &[Point3<f64>] {
        &self.vertices
    }

    pub fn triangles(&self) -> &[[u32; 3]] {
        &self.triangles
    }

    /// Checks the largest bounding-box side against `limits`.
    pub fn check_size(&self, limits: SizeLimits) -> Result<(), MeshError> {
        let size_m = self.aabb().size().max();
        let hint = if size_m > limits.max_m {
            "the file is probably in a smaller unit than assumed (e.g. µm or mm read as mm or m); pass the right --units"
        } else if size_m < limits.min_m {
            "the file is probably in a larger unit than assumed (e.g. m or inches read as mm); pass the right --units"
        } else {
            return Ok(());
        };
        Err(MeshError::ImplausibleSize { size_m, min_m: limits.min_m, max_m: limits.max_m, hint })
    }

    fn corners(&self, t: &[u32; 3]) -> [Point3<f64>; 3] {
        t.map(|i| self.vertices[i as usize])
    }

    /// Area of one triangle, m².
    fn triangle_area(&self, t: &[u32; 3]) -> f64 {
        let [a, b, c] = self.corners(t);
        0.5 * (b - a).cross(&(c - a)).norm()
    }

    /// Total surface area, m².
    pub fn area(&self) -> f64 {
        self.triangles.iter().map(|t| self.triangle_area(t)).sum()
    }

    pub fn aabb(&self) -> Aabb {
        // A validated mesh has at least one vertex.
        Aabb::of(&self.vertices).unwrap_or(Aabb { min: Point3::origin(), max: Point3::origin() })
    }

    /// Area-weighted centroid of the surface (not of the solid), metres.
    /// Every rotational symmetry of the surface fixes this point.
    pub fn surface_centroid(&self) -> Point3<f64> {
        let mut sum = Vector3::zeros();
        let mut total = 0.0;
        for t in &self.triangles {
            let [a, b, c] = self.corners(t);
            let area = 0.5 * (b - a).cross(&(c - a)).norm();
            sum += area * (a.coords + b.coords + c.coords) / 3.0;
            total += area;
        }
        Point3::from(sum / total)
    }

    /// Exact diameter: the largest distance between two vertices (BOP's
    /// definition), metres.
    ///
    /// Vertices are sorted by distance from the bounding-box centre; a pair
    /// (i, j) can only beat the best so far if rᵢ + rⱼ does, which prunes
    /// nearly all pairs while staying exact.
    pub fn diameter(&self) -> f64 {
        let c = self.aabb().center();
        let mut by_radius: Vec<(f64, Point3<f64>)> = self.vertices.iter().map(|v| ((v - c).norm(), *v)).collect();
        by_radius.sort_by(|a, b| b.0.total_cmp(&a.0));
        by_radius.dedup_by(|a, b| a.1 == b.1);
        let mut best2 = 0.0f64;
        let mut best = 0.0f64;
        for i in 0..by_radius.len() {
            let (ri, pi) = by_radius[i];
            if 2.0 * ri <= best {
                break;
            }
            for &(rj, pj) in &by_radius[i + 1..] {
                if ri + rj <= best {
                    break;
                }
                let d2 = (pi - pj).norm_squared();
                if d2 > best2 {
                    best2 = d2;
                    best = d2.sqrt();
                }
            }
        }
        best
    }

    /// `count` points sampled uniformly over the surface area with the face
    /// normal of each, reproducible from `seed`.
    pub fn sample_surface(&self, count: usize, seed: u64) -> SurfaceSamples {
        let mut cumulative = Vec::with_capacity(self.triangles.len());
        let mut total = 0.0;
        for t in &self.triangles {
            total += self.triangle_area(t);
            cumulative.push(total);
        }
        let mut rng = SplitMix64::new(seed);
        let mut points = Vec::with_capacity(count);
        let mut normals = Vec::with_capacity(count);
        for _ in 0..count {
            let target = rng.next_f64() * total;
            // First triangle whose cumulative area exceeds the target: never a
            // zero-area one, since its cumulative value equals its predecessor's.
            let k = cumulative.partition_point(|&c| c <= target).min(self.triangles.len() - 1);
            let [a, b, c] = self.corners(&self.triangles[k]);
            let (r1, r2) = (rng.next_f64().sqrt(), rng.next_f64());
            let p = a.coords * (1.0 - r1) + b.coords * (r1 * (1.0 - r2)) + c.coords * (r1 * r2);
            let n = (b - a).cross(&(c - a)).try_normalize(0.0).unwrap_or_else(Vector3::z);
            points.push(Point3::from(p));
            normals.push(n);
        }
        SurfaceSamples { points, normals }
    }

    /// Signed volume enclosed by the triangles (divergence theorem), m³:
    /// positive for a closed mesh wound outward, negative for one wound
    /// inward.
    pub fn signed_volume(&self) -> f64 {
        self.triangles
            .iter()
            .map(|t| {
                let [a, b, c] = self.corners(t);
                a.coords.dot(&b.coords.cross(&c.coords)) / 6.0
            })
            .sum()
    }

    /// The mesh wound outward: CAD exports with every triangle inside out
    /// (negative volume) are flipped, so face normals point out of the part
    /// — descriptors and visibility tests depend on it.
    pub fn oriented_outward(self) -> Self {
        if self.signed_volume() >= 0.0 {
            return self;
        }
        let triangles = self.triangles.iter().map(|t| [t[0], t[2], t[1]]).collect();
        Self { vertices: self.vertices, triangles }
    }

    /// The mesh with every vertex mapped by `a_from_model`.
    pub fn transformed(&self, a_from_model: &crate::geometry::transform::Rigid3) -> Self {
        Self { vertices: self.vertices.iter().map(|v| a_from_model * v).collect(), triangles: self.triangles.clone() }
    }

    /// The mesh with every vertex multiplied by `factor` (unit conversion).
    pub fn scaled(&self, factor: f64) -> Self {
        Self { vertices: self.vertices.iter().map(|v| v * factor).collect(), triangles: self.triangles.clone() }
    }

    /// Appends another mesh (composite parts, scenes).
    pub fn merged(&self, other: &TriMesh) -> Self {
        let offset = self.vertices.len() as u32;
        let mut vertices = self.vertices.clone();
        vertices.extend_from_slice(&other.vertices);
        let mut triangles = self.triangles.clone();
        triangles.extend(other.triangles.iter().map(|t| t.map(|i| i + offset)));
        Self { vertices, triangles }
    }

    /// An axis-aligned box with outward winding, spanning `min`..`max`.
    /// Panics if the box has zero extent on an axis (a bug in the caller).
    pub fn cuboid(min: Point3<f64>, max: Point3<f64>) -> Self {
        let v = |x: bool, y: bool, z: bool| {
            Point3::new(if x { max.x } else { min.x }, if y { max.y } else { min.y }, if z { max.z } else { min.z })
        };
        let vertices = vec![
            v(false, false, false),
            v(true, false, false),
            v(true, true, false),
            v(false, true, false),
            v(false, false, true),
            v(true, false, true),
            v(true, true, true),
            v(false, true, true),
        ];
        let triangles = vec![
            [0, 2, 1],
            [0, 3, 2], // -z
            [4, 5, 6],
            [4, 6, 7], // +z
            [0, 1, 5],
            [0, 5, 4], // -y
            [2, 3, 7],
            [2, 7, 6], // +y
            [1, 2, 6],
            [1, 6, 5], // +x
            [0, 4, 7],
            [0, 7, 3], // -x
        ];
        match Self::try_new(vertices, triangles) {
            Ok(m) => m,
            Err(e) => panic!("cuboid with zero extent: {e}"),
        }
    }
}

/// Test shapes shared by the crate's unit tests.
#[cfg(test)]
pub(crate) mod fixtures {
    use super::*;

    /// An L-bracket with a boss: no rotational symmetry, 8 cm across.
    pub(crate) fn bracket() -> TriMesh {
        let p = Point3::new;
        TriMesh::cuboid(p(0.0, 0.0, 0.0), p(0.08, 0.04, 0.006))
            .merged(&TriMesh::cuboid(p(0.0, 0.0, 0.0), p(0.006, 0.04, 0.05)))
            .merged(&TriMesh::cuboid(p(0.05, 0.01, 0.006), p(0.065, 0.02, 0.02)))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn unit_box() -> TriMesh {
        TriMesh::cuboid(Point3::new(0.0, 0.0, 0.0), Point3::new(0.03, 0.02, 0.01))
    }

    #[test]
    fn box_measures() {
        let m = unit_box();
        let area = 2.0 * (0.03 * 0.02 + 0.03 * 0.01 + 0.02 * 0.01);
        assert!((m.area() - area).abs() < 1e-15);
        let d = (0.03f64.powi(2) + 0.02f64.powi(2) + 0.01f64.powi(2)).sqrt();
        assert!((m.diameter() - d).abs() < 1e-15);
        assert!((m.surface_centroid() - Point3::new(0.015, 0.01, 0.005)).norm() < 1e-12);
        assert!(m.check_size(SizeLimits::default()).is_ok());
    }

    #[test]
    fn inside_out_meshes_are_flipped() {
        let m = unit_box();
        assert!((m.signed_volume() - 0.03 * 0.02 * 0.01).abs() < 1e-15);
        let inverted =
            TriMesh::try_new(m.vertices().to_vec(), m.triangles().iter().map(|t| [t[0], t[2], t[1]]).collect())
                .expect("valid");
        assert!(inverted.signed_volume() < 0.0);
        let fixed = inverted.oriented_outward();
        assert_eq!(fixed.signed_volume(), m.signed_volume());
        assert_eq!(m.clone().oriented_outward(), m);
    }

    #[test]
    fn diameter_matches_brute_force() {
        let mut rng = SplitMix64::new(4);
        let vertices: Vec<_> =
            (0..600).map(|_| Point3::new(rng.normal(), 0.3 * rng.normal(), 0.1 * rng.next_f64())).collect();
        let triangles: Vec<_> = (0..200u32).map(|i| [3 * i, 3 * i + 1, 3 * i + 2]).collect();
        let m = TriMesh::try_new(vertices.clone(), triangles).expect("valid");
        let mut brute = 0.0f64;
        for a in &vertices {
            for b in &vertices {
                brute = brute.max((a - b).norm());
            }
        }
        assert_eq!(m.diameter(), brute);
    }

    #[test]
    fn samples_lie_on_the_surface_with_outward_normals() {
        let m = unit_box();
        let s = m.sample_surface(5000, 42);
        assert_eq!(s.points.len(), 5000);
        let c = Point3::new(0.015, 0.01, 0.005);
        for (p, n) in s.points.iter().zip(&s.normals) {
            let on_face =
                [p.x, p.y, p.z].iter().zip([0.03, 0.02, 0.01]).any(|(v, hi)| v.abs() < 1e-12 || (v - hi).abs() < 1e-12);
            assert!(on_face, "{p} not on a face");
            assert!((p - c).dot(n) > 0.0, "normal points inward at {p}");
        }
        // Area weighting: the two 3×2 faces hold 6/11 of the area.
        let big = s.points.iter().filter(|p| p.z.abs() < 1e-12 || (p.z - 0.01).abs() < 1e-12).count();
        assert!((big as f64 / 5000.0 - 6.0 / 11.0).abs() < 0.03);
        assert_eq!(m.sample_surface(100, 42), m.sample_surface(100, 42));
        assert_ne!(m.sample_surface(100, 42), m.sample_surface(100, 43));
    }

    #[test]
    fn invalid_meshes_are_named() {
        let p = Point3::new;
        assert!(matches!(TriMesh::try_new(vec![], vec![]), Err(MeshError::Empty { .. })));
        let tri = vec![[0, 1, 2]];
        let nan = vec![p(0., 0., 0.), p(f64::NAN, 0., 0.), p(0., 1., 0.)];
        assert!(matches!(TriMesh::try_new(nan, tri.clone()), Err(MeshError::NonFiniteVertex { index: 1, .. })));
        let flat = vec![p(0., 0., 0.), p(1., 0., 0.), p(2., 0., 0.)];
        assert!(matches!(TriMesh::try_new(flat, tri), Err(MeshError::ZeroArea { triangles: 1 })));
        let ok = vec![p(0., 0., 0.), p(1., 0., 0.), p(0., 1., 0.)];
        assert!(matches!(TriMesh::try_new(ok, vec![[0, 1, 3]]), Err(MeshError::IndexOutOfRange { index: 3, .. })));
        let huge = unit_box().scaled(1000.0);
        assert!(matches!(huge.check_size(SizeLimits::default()), Err(MeshError::ImplausibleSize { .. })));
        let tiny = unit_box().scaled(0.001);
        assert!(matches!(tiny.check_size(SizeLimits::default()), Err(MeshError::ImplausibleSize { .. })));
    }
}
