//! The multi-scale voxel pyramid with padded neighbour lists: the inputs of
//! the KPConv-FPN backbone, computed on the host.
//!
//! The learned backbone runs as fixed-shape ONNX graphs, so everything with a
//! data-dependent shape is built here: per stage a grid subsampling, radius
//! neighbours within the stage, pooling indices to the next stage and
//! upsampling indices back. Lists are padded to a fixed width with the
//! index `len` of the searched set — a zero "shadow" point appended by the
//! network — exactly as GeoTransformer's `precompute_data_stack_mode` does.
//! Python computes the same lists for training; a golden test keeps the two
//! equal, so neighbour order is fully specified: by distance, ties by index.

use nalgebra::Point3;
use serde::{Deserialize, Serialize};
use thiserror::Error;

use crate::geometry::cloud::{CloudError, voxel_subsample};
use crate::geometry::spatial::KdTree3;

/// Settings of the pyramid. The defaults follow GeoTransformer's
/// object-level configuration, expressed relative to the part diameter
/// (its first voxel 0.05 on a unit-radius object is 2.5 % of the diameter).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PyramidParams {
    /// Edge of the first stage's voxel as a fraction of the part diameter;
    /// each later stage doubles it.
    pub first_voxel_frac: f64,
    /// Neighbour search radius as a multiple of the stage's voxel edge.
    pub radius_factor: f64,
    /// Neighbour-list width of each stage (its length is the stage count).
    pub neighbour_limits: Vec<usize>,
}

impl Default for PyramidParams {
    fn default() -> Self {
        Self { first_voxel_frac: 0.025, radius_factor: 2.5, neighbour_limits: vec![24, 28, 28] }
    }
}

/// Why a pyramid could not be built.
#[derive(Debug, Error, Clone, PartialEq)]
pub enum PyramidError {
    #[error("pyramid needs at least one stage")]
    NoStages,
    #[error("neighbour limit of stage {stage} is zero")]
    ZeroLimit { stage: usize },
    #[error(transparent)]
    Cloud(#[from] CloudError),
    #[error("stage {stage} has no points (input of {input} points)")]
    EmptyStage { stage: usize, input: usize },
}

/// A row-major `rows × width` index matrix; entries equal to `pad` are empty.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct PaddedIndices {
    pub rows: usize,
    pub width: usize,
    /// Index of the shadow point: the length of the searched set.
    pub pad: u32,
    pub data: Vec<u32>,
}

impl PaddedIndices {
    pub fn row(&self, r: usize) -> &[u32] {
        &self.data[r * self.width..(r + 1) * self.width]
    }

    /// Number of real (non-pad) entries in each row.
    pub fn counts(&self) -> Vec<usize> {
        (0..self.rows).map(|r| self.row(r).iter().filter(|&&i| i != self.pad).count()).collect()
    }
}

/// One stage of the pyramid.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PyramidStage {
    pub voxel_m: f64,
    pub radius_m: f64,
    /// Stage points, same frame as the input, metres.
    pub points: Vec<Point3<f64>>,
    /// For each stage point, its neighbours among the stage points.
    pub neighbours: PaddedIndices,
    /// For each point of the next stage, its neighbours among this stage's
    /// points (absent on the last stage).
    pub pooling: Option<PaddedIndices>,
    /// For each point of this stage, its neighbours among the next stage's
    /// points within twice the radius (absent on the last stage).
    pub upsampling: Option<PaddedIndices>,
    /// Untruncated neighbour counts: how often the limit cuts, for choosing it.
    pub neighbour_counts_p80: usize,
}

/// The whole pyramid; stage 0 is the finest.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Pyramid {
    pub stages: Vec<PyramidStage>,
}

/// Radius neighbours of each query among `points`, nearest first, padded or
/// truncated to `width`. Returns the matrix and the 80th percentile of the
/// untruncated counts.
pub fn radius_neighbours(
    queries: &[Point3<f64>],
    points: &[Point3<f64>],
    tree: &KdTree3,
    radius_m: f64,
    width: usize,
) -> (PaddedIndices, usize) {
    let pad = points.len() as u32;
    let mut data = Vec::with_capacity(queries.len() * width);
    let mut counts = Vec::with_capacity(queries.len());
    for q in queries {
        let found = tree.within(q, radius_m);
        counts.push(found.len());
        data.extend(found.iter().take(width).map(|n| n.index as u32));
        data.extend(std::iter::repeat_n(pad, width.saturating_sub(found.len())));
    }
    counts.sort_unstable();
    let p80 = counts.get(counts.len() * 8 / 10).copied().unwrap_or(0);
    (PaddedIndices { rows: queries.len(), width, pad, data }, p80)
}

/// Builds the pyramid over `points` (a dense surface sample or a scene
/// instance, metres) for a part of diameter `diameter_m`.
pub fn build_pyramid(points: &[Point3<f64>], diameter_m: f64, params: &PyramidParams) -> Result<Pyramid, PyramidError> {
    let n_stages = params.neighbour_limits.len();
    if n_stages == 0 {
        return Err(PyramidError::NoStages);
    }
    if let Some(stage) = params.neighbour_limits.iter().position(|&l| l == 0) {
        return Err(PyramidError::ZeroLimit { stage });
    }
    let first_voxel = params.first_voxel_frac * diameter_m;
    let mut stage_points: Vec<Vec<Point3<f64>>> = Vec::with_capacity(n_stages);
    for s in 0..n_stages {
        let voxel = first_voxel * (1u64 << s) as f64;
        let source: &[Point3<f64>] = if s == 0 { points } else { &stage_points[s - 1] };
        let sub = voxel_subsample(source, voxel)?.points;
        if sub.is_empty() {
            return Err(PyramidError::EmptyStage { stage: s, input: points.len() });
        }
        stage_points.push(sub);
    }
    let trees: Vec<KdTree3> = stage_points.iter().map(|p| KdTree3::new(p)).collect();
    let mut stages = Vec::with_capacity(n_stages);
    for s in 0..n_stages {
        let voxel = first_voxel * (1u64 << s) as f64;
        let radius = params.radius_factor * voxel;
        let limit = params.neighbour_limits[s];
        let (neighbours, p80) = radius_neighbours(&stage_points[s], &stage_points[s], &trees[s], radius, limit);
        let (pooling, upsampling) = if s + 1 < n_stages {
            let (pool, _) = radius_neighbours(&stage_points[s + 1], &stage_points[s], &trees[s], radius, limit);
            let next_limit = params.neighbour_limits[s + 1];
            let (up, _) =
                radius_neighbours(&stage_points[s], &stage_points[s + 1], &trees[s + 1], 2.0 * radius, next_limit);
            (Some(pool), Some(up))
        } else {
            (None, None)
        };
        stages.push(PyramidStage {
            voxel_m: voxel,
            radius_m: radius,
            points: stage_points[s].clone(),
            neighbours,
            pooling,
            upsampling,
            neighbour_counts_p80: p80,
        });
    }
    Ok(Pyramid { stages })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::mesh::TriMesh;

    #[test]
    fn stages_shrink_and_indices_are_valid() {
        let mesh = TriMesh::cuboid(Point3::new(0.0, 0.0, 0.0), Point3::new(0.08, 0.05, 0.02));
        let d = mesh.diameter();
        let samples = mesh.sample_surface(20_000, 3).points;
        let pyr = build_pyramid(&samples, d, &PyramidParams::default()).expect("builds");
        assert_eq!(pyr.stages.len(), 3);
        for w in pyr.stages.windows(2) {
            assert!(w[1].points.len() < w[0].points.len() / 2);
        }
        for (s, stage) in pyr.stages.iter().enumerate() {
            let n = stage.points.len() as u32;
            assert_eq!(stage.neighbours.rows, stage.points.len());
            assert_eq!(stage.neighbours.pad, n);
            // Every point is its own nearest neighbour.
            for r in 0..stage.neighbours.rows {
                assert_eq!(stage.neighbours.row(r)[0], r as u32);
                assert!(stage.neighbours.row(r).iter().all(|&i| i <= n));
            }
            if let (Some(pool), Some(up)) = (&stage.pooling, &stage.upsampling) {
                let next = &pyr.stages[s + 1];
                assert_eq!(pool.rows, next.points.len());
                assert_eq!(pool.pad, n);
                assert_eq!(up.rows, stage.points.len());
                assert_eq!(up.pad, next.points.len() as u32);
                // Upsampling within 2r always finds a coarser point.
                assert!(up.counts().iter().all(|&c| c > 0));
            }
        }
        assert!(pyr.stages[2].pooling.is_none());
        let again = build_pyramid(&samples, d, &PyramidParams::default()).expect("builds");
        assert_eq!(pyr, again, "deterministic");
    }

    #[test]
    fn padding_and_truncation() {
        let pts: Vec<_> = (0..5).map(|i| Point3::new(i as f64, 0.0, 0.0)).collect();
        let tree = KdTree3::new(&pts);
        let (m, _) = radius_neighbours(&pts[..1], &pts, &tree, 1.5, 4);
        assert_eq!(m.row(0), &[0, 1, 5, 5]);
        let (m, _) = radius_neighbours(&pts[2..3], &pts, &tree, 10.0, 3);
        // Ties (1 and 3 at distance 1) broken by index.
        assert_eq!(m.row(0), &[2, 1, 3]);
    }

    #[test]
    fn bad_params() {
        let pts = vec![Point3::origin()];
        let mut p = PyramidParams { neighbour_limits: vec![], ..PyramidParams::default() };
        assert_eq!(build_pyramid(&pts, 1.0, &p), Err(PyramidError::NoStages));
        p.neighbour_limits = vec![3, 0];
        assert_eq!(build_pyramid(&pts, 1.0, &p), Err(PyramidError::ZeroLimit { stage: 1 }));
        assert!(matches!(build_pyramid(&pts, 0.0, &PyramidParams::default()), Err(PyramidError::Cloud(_))));
        assert!(matches!(build_pyramid(&[], 1.0, &PyramidParams::default()), Err(PyramidError::EmptyStage { .. })));
    }
}
