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

use crate::geometry::transform::Rigid3;

/// A k-d tree over a fixed set of points; items are indices into that set.
pub struct KdTree3 {
    tree: Option<ImmutableKdTree<f64, 3>>,
    len: usize,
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
        Self { tree, len: points.len() }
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
        self.nearest(query).is_some_and(|n| n.distance <= radius)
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
    fn empty_and_small_trees() {
        let tree = KdTree3::new(&[]);
        assert!(tree.nearest(&Point3::origin()).is_none());
        assert!(tree.knn(&Point3::origin(), 3).is_empty());
        let tree = KdTree3::new(&[Point3::new(1.0, 0.0, 0.0)]);
        assert_eq!(tree.knn(&Point3::origin(), 5).len(), 1);
    }
}
