//! Fast Point Feature Histograms (Rusu et al. 2009): the handcrafted
//! descriptor backend of the PAC matcher.
//!
//! 33 bins: 11 each for the Darboux-frame angles α, φ, θ between a point and
//! its neighbours within a radius (SPFH), then each point's SPFH plus the
//! distance-weighted mean of its neighbours' SPFHs. L2-normalised, so the
//! matcher compares descriptors by cosine similarity exactly as it compares
//! learned features.

use nalgebra::{Point3, Vector3};

use crate::geometry::spatial::KdTree3;

/// Descriptor length.
pub const FPFH_DIM: usize = 33;
const BINS: usize = 11;

fn pair_features(p: &Point3<f64>, np: &Vector3<f64>, q: &Point3<f64>, nq: &Vector3<f64>) -> Option<(f64, f64, f64)> {
    let d = q - p;
    let dist = d.norm();
    if dist < 1e-12 {
        return None;
    }
    let d = d / dist;
    // Source is the point whose normal makes the smaller angle with the line.
    let (ns, nt, d) = if np.dot(&d).abs() >= nq.dot(&d).abs() { (np, nq, d) } else { (nq, np, -d) };
    let u = *ns;
    let v = u.cross(&d).try_normalize(1e-12)?;
    let w = u.cross(&v);
    let alpha = v.dot(nt);
    let phi = u.dot(&d);
    let theta = w.dot(nt).atan2(u.dot(nt));
    Some((alpha, phi, theta))
}

fn bin(x: f64, lo: f64, hi: f64) -> usize {
    (((x - lo) / (hi - lo) * BINS as f64).floor() as isize).clamp(0, BINS as isize - 1) as usize
}

/// FPFH of every point. `points`/`normals`: N points and unit normals (any
/// frame, metres); `radius_m`: neighbourhood radius (typically 5 voxels).
pub fn fpfh(points: &[Point3<f64>], normals: &[Vector3<f64>], radius_m: f64) -> Vec<[f32; FPFH_DIM]> {
    let tree = KdTree3::new(points);
    let neighbours: Vec<Vec<(usize, f64)>> = points
        .iter()
        .map(|p| {
            tree.within(p, radius_m).into_iter().filter(|n| n.distance > 0.0).map(|n| (n.index, n.distance)).collect()
        })
        .collect();
    let spfh: Vec<[f64; FPFH_DIM]> = (0..points.len())
        .map(|i| {
            let mut h = [0.0; FPFH_DIM];
            let mut count = 0.0;
            for &(j, _) in &neighbours[i] {
                if let Some((a, f, t)) = pair_features(&points[i], &normals[i], &points[j], &normals[j]) {
                    h[bin(a, -1.0, 1.0)] += 1.0;
                    h[BINS + bin(f, -1.0, 1.0)] += 1.0;
                    h[2 * BINS + bin(t, -std::f64::consts::PI, std::f64::consts::PI)] += 1.0;
                    count += 1.0;
                }
            }
            if count > 0.0 {
                for x in &mut h {
                    *x *= 100.0 / count;
                }
            }
            h
        })
        .collect();
    (0..points.len())
        .map(|i| {
            let mut h = spfh[i];
            let k = neighbours[i].len().max(1) as f64;
            for &(j, dist) in &neighbours[i] {
                for b in 0..FPFH_DIM {
                    h[b] += spfh[j][b] / (k * dist / radius_m);
                }
            }
            let norm = h.iter().map(|x| x * x).sum::<f64>().sqrt().max(1e-12);
            let mut out = [0f32; FPFH_DIM];
            for b in 0..FPFH_DIM {
                out[b] = (h[b] / norm) as f32;
            }
            out
        })
        .collect()
}

/// Cosine similarity of two L2-normalised descriptors.
pub fn cosine(a: &[f32], b: &[f32]) -> f32 {
    a.iter().zip(b).map(|(x, y)| x * y).sum()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::mesh::TriMesh;
    use crate::geometry::transform::Rigid3;

    #[test]
    fn invariant_to_rigid_motion_and_discriminative() {
        let p = Point3::new;
        let mesh = TriMesh::cuboid(p(0.0, 0.0, 0.0), p(0.06, 0.04, 0.02));
        let s = mesh.sample_surface(3000, 1);
        let f = fpfh(&s.points, &s.normals, 0.01);
        let motion = Rigid3::new(Vector3::new(0.3, -0.1, 0.5), Vector3::new(0.4, 1.1, -0.7));
        let moved: Vec<_> = s.points.iter().map(|x| motion * x).collect();
        let moved_n: Vec<_> = s.normals.iter().map(|n| motion.rotation * n).collect();
        let g = fpfh(&moved, &moved_n, 0.01);
        for i in 0..3000 {
            assert!(cosine(&f[i], &g[i]) > 0.999, "point {i}");
        }
        // A face centre and a corner look different.
        let centre = s.points.iter().position(|x| (x - p(0.03, 0.02, 0.02)).norm() < 0.004).expect("face point");
        let corner = s.points.iter().position(|x| (x - p(0.0, 0.0, 0.0)).norm() < 0.004).expect("corner point");
        assert!(cosine(&f[centre], &f[corner]) < 0.9);
    }
}
