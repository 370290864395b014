//! Nearest-neighbour and radius search over a static 3D cloud.
//!
//! One thin wrapper over kiddo's immutable k-d tree, so the rest of the crate
//! speaks `Point3<f64>` and metres (not squared distances), results come back
//! sorted by distance with index ties broken by index — which the KPConv
//! neighbour lists need to be reproducible on the Python side — and the crate
//! choice can be revisited in one file.

use std::num::NonZeroUsize;

use kiddo::{ImmutableKdTree, SquaredEuclidean};
use nalgebra::Point3;

use crate::geometry::mesh::Aabb;
use crate::geometry::rounding;
use crate::geometry::transform::Rigid3;

/// A k-d tree over a fixed set of points; items are indices into that set.
pub struct KdTree3 {
    tree: Option<ImmutableKdTree<f64, 3>>,
    len: usize,
    /// Built by [`KdTree3::with_nearest_grid`]: answers
    /// [`KdTree3::nearest_within`] up to its margin.
    grid: Option<Box<NearestGrid>>,
}

impl std::fmt::Debug for KdTree3 {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("KdTree3").field("len", &self.len).finish()
    }
}

/// One neighbour: index into the indexed cloud and Euclidean distance (metres).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Neighbour {
    pub index: usize,
    pub distance: f64,
}

impl KdTree3 {
    /// Indexes `points`. Non-finite points must be filtered out by the caller
    /// (they are never a valid neighbour); an empty cloud gives a tree that
    /// answers every query with nothing.
    pub fn new(points: &[Point3<f64>]) -> Self {
        let coords: Vec<[f64; 3]> = points.iter().map(|p| [p.x, p.y, p.z]).collect();
        let tree = if coords.is_empty() {
            None
        } else {
            // Only fails when the index overflows u32 (> 4 G points).
            ImmutableKdTree::new_from_slice(&coords).ok()
        };
        Self { tree, len: points.len(), grid: None }
    }

    /// [`Self::new`] with a [`NearestGrid`] of `cell_m` cells over `points`
    /// for [`Self::nearest_within`] queries up to `margin_m`: the nearest
    /// point of a model that ICP asks for thousands of times per pose.
    pub fn with_nearest_grid(points: &[Point3<f64>], margin_m: f64, cell_m: f64) -> Self {
        let mut t = Self::new(points);
        t.grid = NearestGrid::new(points, &t, margin_m, cell_m).map(Box::new);
        t
    }

    /// Bytes held by the nearest grid (0 without one).
    pub fn nearest_grid_bytes(&self) -> usize {
        self.grid
            .as_ref()
            .map_or(0, |g| 4 * (g.starts.len() + g.candidates.len() + g.reach.len()) + 24 * g.points.len())
    }

    /// The closest indexed point when it lies within `max_m` (inclusive) of
    /// `query`, else `None`: the same answer as [`Self::nearest`] filtered
    /// by distance, from the nearest grid when one covers `max_m`.
    pub fn nearest_within(&self, query: &Point3<f64>, max_m: f64) -> Option<Neighbour> {
        match &self.grid {
            Some(g) if max_m <= g.margin => g.nearest_within(query, max_m),
            _ => self.nearest(query).filter(|n| n.distance <= max_m),
        }
    }

    pub fn len(&self) -> usize {
        self.len
    }

    pub fn is_empty(&self) -> bool {
        self.len == 0
    }

    /// The closest indexed point, if any.
    pub fn nearest(&self, query: &Point3<f64>) -> Option<Neighbour> {
        let tree = self.tree.as_ref()?;
        let r = tree.query(&[query.x, query.y, query.z]).nearest_one::<SquaredEuclidean<f64>>().execute();
        Some(Neighbour { index: r.item as usize, distance: r.distance.sqrt() })
    }

    /// Whether an indexed point lies within `radius` (inclusive) of `query`.
    pub fn has_within(&self, query: &Point3<f64>, radius: f64) -> bool {
        // The nearest grid's answer where it covers the radius: the same.
        self.nearest_within(query, radius).is_some()
    }

    /// How many of `points`, mapped into the tree's frame by `tree_from_points`,
    /// lie within `radius` of an indexed point: the inlier count of a pose.
    pub fn count_within(&self, points: &[Point3<f64>], tree_from_points: &Rigid3, radius: f64) -> usize {
        points.iter().filter(|p| self.has_within(&(tree_from_points * *p), radius)).count()
    }

    /// The `k` closest points, nearest first.
    pub fn knn(&self, query: &Point3<f64>, k: usize) -> Vec<Neighbour> {
        let (Some(tree), Some(k)) = (self.tree.as_ref(), NonZeroUsize::new(k.min(self.len))) else {
            return Vec::new();
        };
        let mut out: Vec<Neighbour> = tree
            .query(&[query.x, query.y, query.z])
            .nearest_n::<SquaredEuclidean<f64>>(k)
            .execute()
            .into_iter()
            .map(|r| Neighbour { index: r.item as usize, distance: r.distance.sqrt() })
            .collect();
        sort_neighbours(&mut out);
        out
    }

    /// All points within `radius` (inclusive), nearest first.
    pub fn within(&self, query: &Point3<f64>, radius: f64) -> Vec<Neighbour> {
        let mut out = self.within_unordered(query, radius);
        sort_neighbours(&mut out);
        out
    }

    /// The points within `radius` of `query` in the tree's own order (the
    /// same for the same tree and query), for callers that do not need
    /// them by distance: it skips [`Self::within`]'s sort.
    pub fn within_unordered(&self, query: &Point3<f64>, radius: f64) -> Vec<Neighbour> {
        let Some(tree) = self.tree.as_ref() else {
            return Vec::new();
        };
        tree.query(&[query.x, query.y, query.z])
            .within::<SquaredEuclidean<f64>>(radius * radius)
            .unsorted()
            .execute()
            .into_iter()
            .map(|r| Neighbour { index: r.item as usize, distance: r.distance.sqrt() })
            .collect()
    }
}

/// The position of cell `c` in a grid of `dims` cells stored x fastest.
fn cell_index(dims: [usize; 3], c: [usize; 3]) -> usize {
    (c[2] * dims[1] + c[1]) * dims[0] + c[0]
}

/// Exact nearest-point queries up to a margin from a uniform grid: each
/// cell lists the points that can be the nearest of a query inside it (the
/// points within d₀ + 2h of its centre, d₀ the centre's nearest distance, h
/// the cell's half diagonal: the nearest of any query in the cell is no
/// farther than d₀ + h from the query), and none where even the nearest
/// point is beyond the margin from all of the cell. A query scans its
/// cell's list, a few dozen points, instead of descending a tree — nearest
/// the centre first, and stops where the rest lie farther from the centre
/// than the best so far plus the query's own distance from it (the
/// triangle inequality: none of them can be nearer).
#[derive(Clone)]
struct NearestGrid {
    margin: f64,
    origin: [f64; 3],
    cell: f64,
    dims: [usize; 3],
    /// Per cell (x fastest), the start of its candidates in `candidates`;
    /// one more entry closes the last cell.
    starts: Vec<u32>,
    /// Per cell by distance from its centre, then by index.
    candidates: Vec<u32>,
    /// Each candidate's distance from its cell's centre, rounded down.
    reach: Vec<f32>,
    points: Vec<[f64; 3]>,
}

impl NearestGrid {
    /// At most this many cells in all (a larger grid is not built: the
    /// tree answers).
    const MAX_CELLS: usize = 4_000_000;

    fn new(points: &[Point3<f64>], tree: &KdTree3, margin: f64, cell: f64) -> Option<Self> {
        if !(margin.is_finite() && margin > 0.0 && cell.is_finite() && cell > 0.0) {
            return None;
        }
        let Aabb { min: lo, max: hi } = Aabb::of(points)?;
        let origin = [lo[0] - margin, lo[1] - margin, lo[2] - margin];
        let dims: [usize; 3] = std::array::from_fn(|a| ((hi[a] - lo[a] + 2.0 * margin) / cell).floor() as usize + 1);
        if dims.iter().product::<usize>() > Self::MAX_CELLS {
            return None;
        }
        let h = 0.5 * cell * 3f64.sqrt();
        let mut starts = Vec::with_capacity(dims[0] * dims[1] * dims[2] + 1);
        let mut candidates: Vec<u32> = Vec::new();
        let mut reach: Vec<f32> = Vec::new();
        starts.push(0);
        for k in 0..dims[2] {
            for j in 0..dims[1] {
                for i in 0..dims[0] {
                    let c = Point3::new(
                        origin[0] + (i as f64 + 0.5) * cell,
                        origin[1] + (j as f64 + 0.5) * cell,
                        origin[2] + (k as f64 + 0.5) * cell,
                    );
                    let d0 = tree.nearest(&c).map_or(f64::INFINITY, |n| n.distance);
                    if d0 - h <= margin {
                        // A hair wider than d₀ + 2h against rounding.
                        let r = (d0 + 2.0 * h) * (1.0 + 1e-9) + 1e-12;
                        let mut near: Vec<(f64, u32)> = tree
                            .within_unordered(&c, r)
                            .into_iter()
                            .map(|n| ((points[n.index] - c).norm(), n.index as u32))
                            .collect();
                        near.sort_unstable_by(|a, b| a.0.total_cmp(&b.0).then(a.1.cmp(&b.1)));
                        candidates.extend(near.iter().map(|n| n.1));
                        // f32 rounds by less than 1e-7 of the distance:
                        // shrunk by 1e-6 first, never above it.
                        reach.extend(near.iter().map(|n| (n.0 * (1.0 - 1e-6)) as f32));
                    }
                    starts.push(u32::try_from(candidates.len()).ok()?);
                }
            }
        }
        let points = points.iter().map(|p| [p.x, p.y, p.z]).collect();
        Some(Self { margin, origin, cell, dims, starts, candidates, reach, points })
    }

    fn nearest_within(&self, q: &Point3<f64>, max_m: f64) -> Option<Neighbour> {
        let mut idx = [0usize; 3];
        for a in 0..3 {
            // The cell's floor without a call: in range, the cast truncates
            // a non-negative value, as floor would.
            let f = (q[a] - self.origin[a]) / self.cell;
            // Outside the grid: farther than the margin from every point.
            if !(f >= 0.0 && f < self.dims[a] as f64) {
                return None;
            }
            idx[a] = f as usize;
        }
        let c = cell_index(self.dims, idx);
        let (s, e) = (self.starts[c] as usize, self.starts[c + 1] as usize);
        let centre: [f64; 3] = std::array::from_fn(|a| self.origin[a] + (idx[a] as f64 + 0.5) * self.cell);
        let off = ((q.x - centre[0]).powi(2) + (q.y - centre[1]).powi(2) + (q.z - centre[2]).powi(2)).sqrt();
        let mut best: Option<(f64, u32)> = None;
        for (&i, &reach) in self.candidates[s..e].iter().zip(&self.reach[s..e]) {
            if let Some((b, _)) = best {
                // This one and the rest are at least `lower` from q; with
                // a margin far above rounding, strictly farther than the
                // best, so no tie is skipped either.
                let lower = reach as f64 - off;
                if lower > 0.0 && lower * lower > b * (1.0 + 1e-6) {
                    break;
                }
            }
            let p = &self.points[i as usize];
            let (dx, dy, dz) = (p[0] - q.x, p[1] - q.y, p[2] - q.z);
            let d2 = dx * dx + dy * dy + dz * dz;
            // The nearest, the lowest index among equals (the tree's and
            // the index order's answer).
            if best.is_none_or(|(b, bi)| d2 < b || (d2 == b && i < bi)) {
                best = Some((d2, i));
            }
        }
        let (d2, i) = best?;
        let distance = d2.sqrt();
        (distance <= max_m).then_some(Neighbour { index: i as usize, distance })
    }
}

/// A fixed-radius index: whether any of a static set of points lies within
/// the radius it was built for of a query, answered exactly as
/// [`KdTree3::has_within`] answers it (the same distance, the same
/// inclusive test) from a uniform grid of cells just over twice the radius
/// wide. A query looks at the 2 × 2 × 2 cells its ball can reach and stops
/// at the first point inside: several times cheaper than a nearest-point
/// search when, as in an inlier count, most queries lie on the surface.
#[derive(Clone)]
pub struct RadiusGrid {
    radius: f64,
    /// The largest squared distance whose square root is at most `radius`
    /// ([`sqrt_at_most`]): the inclusive test without a square root.
    radius_sq: f64,
    origin: [f64; 3],
    cell: f64,
    dims: [usize; 3],
    /// Per cell (x fastest), the start of its points in `points`; one more
    /// entry closes the last cell.
    starts: Vec<u32>,
    points: Vec<[f64; 3]>,
    /// Voxels that answer without a distance ([`Self::with_band`]).
    band: Option<Band>,
}

/// The states of a [`Band`] voxel.
const BAND_NONE: u8 = 0;
const BAND_MIXED: u8 = 1;
const BAND_ALL: u8 = 2;

/// Voxels finer than the radius, each knowing whether every point inside
/// it has an indexed point within the radius (`BAND_ALL`: one lies within
/// the radius less the voxel's half diagonal of its centre), none has
/// (`BAND_NONE`: none within the radius plus the half diagonal), or it
/// depends on where (`BAND_MIXED`: the cells answer). Both shortcuts hold
/// by the triangle inequality with a margin of 1 % of the radius, far
/// above rounding, so the answers are the cells' own.
#[derive(Clone)]
struct Band {
    origin: [f64; 3],
    voxel: f64,
    dims: [usize; 3],
    states: Vec<u8>,
}

impl Band {
    /// At most this many voxels (a byte each); coarser voxels beyond it
    /// answer fewer queries alone, never differently.
    const MAX_VOXELS: f64 = 4.0e6;

    fn new(points: &[[f64; 3]], lo: [f64; 3], hi: [f64; 3], radius: f64) -> Self {
        let margin = 0.01 * radius;
        // Half the radius wide, unless the box would need too many.
        let pad_for = |voxel: f64| radius + 0.5 * voxel * 3f64.sqrt() + margin + voxel;
        let volume = |voxel: f64| (0..3).map(|a| hi[a] - lo[a] + 2.0 * pad_for(voxel)).product::<f64>();
        let mut voxel = 0.5 * radius;
        while volume(voxel) / voxel.powi(3) > Self::MAX_VOXELS {
            voxel *= 1.25;
        }
        let half_diagonal = 0.5 * voxel * 3f64.sqrt();
        let (inner, outer) = (radius - half_diagonal - margin, radius + half_diagonal + margin);
        let pad = pad_for(voxel);
        let origin = [0, 1, 2].map(|a| lo[a] - pad);
        let dims = [0, 1, 2].map(|a| ((hi[a] - lo[a] + 2.0 * pad) / voxel).ceil() as usize);
        let mut states = vec![BAND_NONE; dims[0] * dims[1] * dims[2]];
        for p in points {
            // The voxels whose centres lie within `outer` of p.
            let range = [0, 1, 2].map(|a| {
                let first = ((p[a] - origin[a] - outer) / voxel - 0.5).floor().max(0.0) as usize;
                let last = (((p[a] - origin[a] + outer) / voxel - 0.5).ceil() as usize).min(dims[a] - 1);
                first..=last
            });
            for z in range[2].clone() {
                let dz = origin[2] + (z as f64 + 0.5) * voxel - p[2];
                for y in range[1].clone() {
                    let dy = origin[1] + (y as f64 + 0.5) * voxel - p[1];
                    for x in range[0].clone() {
                        let dx = origin[0] + (x as f64 + 0.5) * voxel - p[0];
                        let d = (dx * dx + dy * dy + dz * dz).sqrt();
                        let state = &mut states[cell_index(dims, [x, y, z])];
                        if d <= inner {
                            *state = BAND_ALL;
                        } else if d <= outer && *state == BAND_NONE {
                            *state = BAND_MIXED;
                        }
                    }
                }
            }
        }
        Self { origin, voxel, dims, states }
    }

    /// The state of the voxel holding `q`; `BAND_NONE` outside the box
    /// (farther than the radius from every point) and for a non-finite `q`.
    fn state(&self, q: &Point3<f64>) -> u8 {
        let mut c = [0usize; 3];
        for a in 0..3 {
            // The floor by the cast, as in the nearest grid.
            let rel = (q[a] - self.origin[a]) / self.voxel;
            // NaN fails both tests.
            if !(rel >= 0.0 && rel < self.dims[a] as f64) {
                return BAND_NONE;
            }
            c[a] = rel as usize;
        }
        self.states[cell_index(self.dims, c)]
    }
}

impl std::fmt::Debug for RadiusGrid {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("RadiusGrid")
            .field("radius", &self.radius)
            .field("points", &self.points.len())
            .field("dims", &self.dims)
            .field("band", &self.band.as_ref().map(|b| b.dims))
            .finish()
    }
}

impl RadiusGrid {
    /// At most this many cells along an axis (wider cells beyond it: still
    /// exact, a query then scans more points).
    const MAX_CELLS_PER_AXIS: f64 = 160.0;

    /// Indexes `points` (finite, any frame) for queries of `radius` (metres,
    /// finite and positive; otherwise, or with no points, every query
    /// answers no).
    pub fn new(points: &[Point3<f64>], radius: f64) -> Self {
        let empty = Self {
            radius,
            radius_sq: 0.0,
            origin: [0.0; 3],
            cell: 1.0,
            dims: [0; 3],
            starts: vec![0],
            points: Vec::new(),
            band: None,
        };
        if points.is_empty() || !(radius.is_finite() && radius > 0.0) {
            return empty;
        }
        let Some(Aabb { min, max: hi }) = Aabb::of(points) else { return empty };
        let lo = [min.x, min.y, min.z];
        let extent = (0..3).map(|a| hi[a] - lo[a]).fold(0.0, f64::max);
        // Just over 2 r, so that rounding never lets a ball reach past the
        // two cells per axis a query looks at.
        let cell = (2.0 * radius * (1.0 + 1e-6)).max(extent / Self::MAX_CELLS_PER_AXIS);
        let dims = [0, 1, 2].map(|a| ((hi[a] - lo[a]) / cell).floor() as usize + 1);
        let mut grid = Self {
            radius,
            radius_sq: sqrt_at_most(radius),
            origin: lo,
            cell,
            dims,
            starts: Vec::new(),
            points: Vec::new(),
            band: None,
        };
        let keys: Vec<usize> = points
            .iter()
            .map(|p| {
                let c = [0, 1, 2].map(|a| (((p[a] - lo[a]) / cell).floor() as usize).min(dims[a] - 1));
                grid.index(c)
            })
            .collect();
        let cells = dims[0] * dims[1] * dims[2];
        let mut starts = vec![0u32; cells + 1];
        for &k in &keys {
            starts[k + 1] += 1;
        }
        for k in 0..cells {
            starts[k + 1] += starts[k];
        }
        let mut next = starts.clone();
        let mut sorted = vec![[0.0; 3]; points.len()];
        for (p, &k) in points.iter().zip(&keys) {
            sorted[next[k] as usize] = [p.x, p.y, p.z];
            next[k] += 1;
        }
        grid.starts = starts;
        grid.points = sorted;
        grid
    }

    fn index(&self, c: [usize; 3]) -> usize {
        cell_index(self.dims, c)
    }

    /// The same grid with voxels half the radius wide (at most a few
    /// million, a byte each) that answer most queries without a distance:
    /// those well inside the radius of a point, and those well outside it
    /// ([`Band`]). The answers do not change. Worth its build (tens of
    /// milliseconds for 20 k points) for a grid queried millions of times,
    /// as a model's dense samples are.
    pub fn with_band(mut self) -> Self {
        if self.points.is_empty() {
            return self;
        }
        let (mut lo, mut hi) = ([f64::INFINITY; 3], [f64::NEG_INFINITY; 3]);
        for p in &self.points {
            for a in 0..3 {
                lo[a] = lo[a].min(p[a]);
                hi[a] = hi[a].max(p[a]);
            }
        }
        self.band = Some(Band::new(&self.points, lo, hi, self.radius));
        self
    }

    /// The radius the grid answers for.
    pub fn radius(&self) -> f64 {
        self.radius
    }

    /// Whether an indexed point lies within the radius (inclusive) of
    /// `query`.
    pub fn has_within(&self, query: &Point3<f64>) -> bool {
        if self.points.is_empty() {
            return false;
        }
        if let Some(band) = &self.band {
            match band.state(query) {
                BAND_ALL => return true,
                BAND_NONE => return false,
                _ => {}
            }
        }
        // Per axis the query's cell and the neighbour on the side of the
        // cell its ball reaches into.
        let mut span = [[0i64; 2]; 3];
        for a in 0..3 {
            let rel = (query[a] - self.origin[a]) / self.cell;
            if !rel.is_finite() {
                return false;
            }
            let c = rounding::floor(rel);
            let n = if rel - c < 0.5 { c - 1.0 } else { c + 1.0 };
            span[a] = [c.min(n) as i64, c.max(n) as i64];
        }
        let inside = |v: i64, a: usize| v >= 0 && (v as usize) < self.dims[a];
        let q = [query.x, query.y, query.z];
        for z in span[2][0]..=span[2][1] {
            if !inside(z, 2) {
                continue;
            }
            for y in span[1][0]..=span[1][1] {
                if !inside(y, 1) {
                    continue;
                }
                for x in span[0][0]..=span[0][1] {
                    if !inside(x, 0) {
                        continue;
                    }
                    let k = self.index([x as usize, y as usize, z as usize]);
                    let cell = &self.points[self.starts[k] as usize..self.starts[k + 1] as usize];
                    if cell.iter().any(|p| {
                        let (dx, dy, dz) = (p[0] - q[0], p[1] - q[1], p[2] - q[2]);
                        dx * dx + dy * dy + dz * dz <= self.radius_sq
                    }) {
                        return true;
                    }
                }
            }
        }
        false
    }

    /// How many of `points`, mapped into the grid's frame by
    /// `grid_from_points`, lie within the radius of an indexed point.
    pub fn count_within(&self, points: &[Point3<f64>], grid_from_points: &Rigid3) -> usize {
        points.iter().filter(|p| self.has_within(&(grid_from_points * *p))).count()
    }

    /// [`Self::count_within`] at `radius`: this grid's count when it was
    /// built for that radius, else `tree`'s (an index over the same points)
    /// — for callers whose radius may differ from the one prepared.
    pub fn count_within_or_tree(
        &self,
        tree: &KdTree3,
        points: &[Point3<f64>],
        grid_from_points: &Rigid3,
        radius: f64,
    ) -> usize {
        if self.radius == radius {
            self.count_within(points, grid_from_points)
        } else {
            tree.count_within(points, grid_from_points, radius)
        }
    }
}

/// The largest `x` with `x.sqrt() <= r` (r finite and positive): a
/// correctly rounded square root never decreases, so `d2 <= sqrt_at_most(r)`
/// answers `d2.sqrt() <= r` exactly, for every `d2` (NaN fails both).
fn sqrt_at_most(r: f64) -> f64 {
    let mut t = r * r;
    while t > 0.0 && t.sqrt() > r {
        t = t.next_down();
    }
    while t.next_up().sqrt() <= r {
        t = t.next_up();
    }
    t
}

fn sort_neighbours(v: &mut [Neighbour]) {
    v.sort_by(|a, b| a.distance.total_cmp(&b.distance).then(a.index.cmp(&b.index)));
}

/// Brute-force k nearest neighbours: the reference the tree is tested and
/// benchmarked against.
pub fn knn_brute_force(points: &[Point3<f64>], query: &Point3<f64>, k: usize) -> Vec<Neighbour> {
    let mut all: Vec<Neighbour> =
        points.iter().enumerate().map(|(index, p)| Neighbour { index, distance: (p - query).norm() }).collect();
    sort_neighbours(&mut all);
    all.truncate(k);
    all
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::rng::SplitMix64;

    fn cloud(n: usize, seed: u64) -> Vec<Point3<f64>> {
        let mut r = SplitMix64::new(seed);
        (0..n).map(|_| Point3::new(r.next_f64(), r.next_f64(), r.next_f64())).collect()
    }

    #[test]
    fn matches_brute_force() {
        let pts = cloud(2000, 1);
        let tree = KdTree3::new(&pts);
        for q in cloud(50, 2) {
            let a = tree.knn(&q, 8);
            let b = knn_brute_force(&pts, &q, 8);
            assert_eq!(a.iter().map(|n| n.index).collect::<Vec<_>>(), b.iter().map(|n| n.index).collect::<Vec<_>>());
            assert_eq!(tree.nearest(&q).map(|n| n.index), Some(b[0].index));
            let within = tree.within(&q, 0.1);
            let expected = pts.iter().filter(|p| (*p - q).norm() <= 0.1).count();
            assert_eq!(within.len(), expected);
            assert!(within.windows(2).all(|w| w[0].distance <= w[1].distance));
        }
    }

    #[test]
    fn the_nearest_grid_answers_as_the_tree_does() {
        // A surface-like cloud (a thin slab), as ICP's model targets are.
        let pts: Vec<Point3<f64>> =
            cloud(3000, 6).into_iter().map(|p| Point3::new(p.x, 0.5 * p.y, 0.02 * p.z)).collect();
        let plain = KdTree3::new(&pts);
        let gridded = KdTree3::with_nearest_grid(&pts, 0.15, 0.025);
        assert!(gridded.grid.is_some(), "a grid of this size is built");
        let mut agreed = 0;
        for q in cloud(3000, 7) {
            // On, near and far from the slab, inside and outside the margin.
            let q = Point3::new(1.6 * q.x - 0.3, 1.6 * q.y - 0.3, 0.5 * q.z - 0.25);
            for max in [0.01, 0.05, 0.15, 0.4] {
                let want = plain.nearest(&q).filter(|n| n.distance <= max);
                let got = gridded.nearest_within(&q, max);
                assert_eq!(got.map(|n| n.index), want.map(|n| n.index), "{q:?} max {max}");
                assert_eq!(gridded.has_within(&q, max), want.is_some(), "{q:?} max {max}");
                if let (Some(g), Some(w)) = (got, want) {
                    assert_eq!(g.distance, w.distance);
                    agreed += 1;
                }
            }
        }
        assert!(agreed > 3000, "most queries find a point: {agreed}");
        // Without a grid, and beyond its margin, the tree answers.
        assert_eq!(plain.nearest_within(&pts[3], 0.0).map(|n| n.index), Some(3));
        assert!(KdTree3::with_nearest_grid(&[], 0.1, 0.01).nearest_within(&Point3::origin(), 1.0).is_none());
        assert!(gridded.nearest_within(&Point3::new(f64::NAN, 0.0, 0.0), 0.1).is_none());
    }

    #[test]
    fn the_radius_grid_answers_as_the_tree_does() {
        let pts = cloud(3000, 3);
        let tree = KdTree3::new(&pts);
        let mut r = SplitMix64::new(4);
        for radius in [0.004, 0.02, 0.05, 0.3] {
            let grid = RadiusGrid::new(&pts, radius);
            let banded = grid.clone().with_band();
            assert_eq!(grid.radius(), radius);
            // Queries on, near and far outside the cloud.
            for q in cloud(400, 5) {
                let q = Point3::new(1.6 * q.x - 0.3, 1.6 * q.y - 0.3, 1.6 * q.z - 0.3);
                assert_eq!(grid.has_within(&q), tree.has_within(&q, radius), "{q:?} r {radius}");
                assert_eq!(banded.has_within(&q), tree.has_within(&q, radius), "banded {q:?} r {radius}");
            }
            for p in pts.iter().step_by(7) {
                // Points at nearly the radius from an indexed one.
                let d = nalgebra::Vector3::new(r.next_f64() - 0.5, r.next_f64() - 0.5, r.next_f64() - 0.5).normalize();
                for f in [0.999, 1.0, 1.001] {
                    let q = p + d * radius * f;
                    assert_eq!(grid.has_within(&q), tree.has_within(&q, radius), "{q:?} r {radius}");
                    assert_eq!(banded.has_within(&q), tree.has_within(&q, radius), "banded {q:?} r {radius}");
                }
            }
            let pose = Rigid3::new(nalgebra::Vector3::new(0.01, 0.0, -0.02), nalgebra::Vector3::new(0.1, 0.2, 0.0));
            assert_eq!(grid.count_within(&pts, &pose), tree.count_within(&pts, &pose, radius));
            for r2 in [radius, 0.5 * radius] {
                assert_eq!(grid.count_within_or_tree(&tree, &pts, &pose, r2), tree.count_within(&pts, &pose, r2));
            }
        }
        assert!(!RadiusGrid::new(&[], 0.1).has_within(&Point3::origin()));
        assert!(!RadiusGrid::new(&pts, 0.0).has_within(&pts[0]));
        assert!(!RadiusGrid::new(&pts, 0.1).has_within(&Point3::new(f64::NAN, 0.0, 0.0)));
    }

    #[test]
    fn the_band_answers_most_queries_alone_and_never_differently() {
        // A part's dense samples: a thin slab, queried on, near and off it.
        let pts: Vec<Point3<f64>> =
            cloud(20_000, 8).into_iter().map(|p| Point3::new(p.x, 0.5 * p.y, 0.002 * p.z)).collect();
        let radius = 0.01;
        let tree = KdTree3::new(&pts);
        let grid = RadiusGrid::new(&pts, radius).with_band();
        let band = grid.band.as_ref().expect("a band is built");
        let mut r = SplitMix64::new(9);
        let (mut alone, mut all) = (0, 0);
        for q in cloud(20_000, 10) {
            // Within a few radii of the slab, and across its edges.
            let z = 0.001 + (r.next_f64() - 0.5) * 6.0 * radius;
            let q = Point3::new(1.2 * q.x - 0.1, 0.6 * q.y - 0.05, z);
            assert_eq!(grid.has_within(&q), tree.has_within(&q, radius), "{q:?}");
            alone += usize::from(band.state(&q) != BAND_MIXED);
            all += 1;
        }
        assert!(alone * 10 > all * 6, "the band answers {alone} of {all} alone");
        // A band too fine for its cap grows its voxels, still exact.
        let wide = RadiusGrid::new(&[Point3::origin(), Point3::new(50.0, 50.0, 50.0)], 0.01).with_band();
        let b = wide.band.as_ref().expect("a band is built");
        assert!((b.dims.iter().product::<usize>() as f64) <= Band::MAX_VOXELS);
        assert!(wide.has_within(&Point3::new(0.009, 0.0, 0.0)) && !wide.has_within(&Point3::new(0.011, 0.0, 0.0)));
        assert!(!grid.has_within(&Point3::new(f64::NAN, 0.0, 0.0)));
        assert!(!RadiusGrid::new(&[], 0.1).with_band().has_within(&Point3::origin()));
    }

    #[test]
    fn the_squared_test_answers_as_the_square_root_does() {
        let mut r = SplitMix64::new(11);
        for _ in 0..2000 {
            let radius = 1e-4 + r.next_f64() * 0.1;
            let t = sqrt_at_most(radius);
            assert!(t.sqrt() <= radius && t.next_up().sqrt() > radius, "{radius}");
            // Squared distances at and around the boundary, a few ulps apart.
            let mut d2 = (radius * radius).next_down().next_down().next_down();
            for _ in 0..7 {
                assert_eq!(d2 <= t, d2.sqrt() <= radius, "{radius} {d2}");
                d2 = d2.next_up();
            }
        }
        assert_eq!(sqrt_at_most(1e-300), 0.0);
    }

    #[test]
    fn empty_and_small_trees() {
        let tree = KdTree3::new(&[]);
        assert!(tree.nearest(&Point3::origin()).is_none());
        assert!(tree.knn(&Point3::origin(), 3).is_empty());
        let tree = KdTree3::new(&[Point3::new(1.0, 0.0, 0.0)]);
        assert_eq!(tree.knn(&Point3::origin(), 5).len(), 1);
    }
}
