//! Near-symmetric twins: rotations that map most of a part's surface onto
//! itself without being symmetries (a hole or a boss on one side only, a
//! shaft turned end over end). A registration can land on a twin; the
//! pipeline compares every pose with its twins against the depth.
//!
//! Finding them takes the loose symmetry tests over the whole mesh — about
//! as long as the rest of preparing a part — so the model store computes
//! them at prepare time and keeps them as a descriptor block keyed by
//! [`TwinSearch::cache_version`]. A twin is kept at the block's precision
//! (f32) wherever it comes from, so a part loaded from the cache and one
//! searched on the fly judge poses identically.

use nalgebra::{Quaternion, Translation3, UnitQuaternion};
use serde::{Deserialize, Serialize};

use crate::geometry::mesh::TriMesh;
use crate::geometry::symmetry::{Symmetries, SymmetryParams, detect_symmetries, principal_turns, rotation_about};
use crate::geometry::transform::Rigid3;

/// The descriptor-block backend name the store files twins under.
pub const TWIN_BLOCK: &str = "twins";
/// Values per twin in that block: the unit quaternion (w, i, j, k), then
/// the translation (metres).
pub const TWIN_ROW: usize = 7;

/// One loose symmetry test of the twin search: `quantile` of the surface
/// within `tolerance_frac` of the diameter.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct LooseTest {
    pub tolerance_frac: f64,
    pub quantile: f64,
}

/// Settings of [`near_symmetries`].
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TwinSearch {
    /// A rotation passing any of these tests is a twin.
    pub loose: Vec<LooseTest>,
    /// Highest order of the cyclic groups searched.
    pub max_order: u32,
    /// Probe and reference samples of the loose tests.
    pub probe_points: usize,
    pub reference_points: usize,
    /// An axis that a loose test finds continuous but the exact ones do not
    /// (a shaft whose flats or threads decide its roll) gives the turns
    /// about it every this many degrees, alone and after each of that
    /// test's flips, as twins (0 = none).
    pub continuous_step_deg: f64,
}

impl Default for TwinSearch {
    fn default() -> Self {
        Self {
            loose: vec![
                LooseTest { tolerance_frac: 0.03, quantile: 0.9 },
                LooseTest { tolerance_frac: 0.05, quantile: 0.8 },
                // Half the surface within 12 % of d: the flips whose
                // visible side lies on the true one (an end-over-end shaft,
                // a strip turned over), which ADD-S forgives and ADD not.
                LooseTest { tolerance_frac: 0.12, quantile: 0.5 },
            ],
            max_order: 12,
            probe_points: 600,
            reference_points: 8000,
            // Every 45°: on the dev suite as good as every 20° or 30°
            // (AR 0.597, 0.597, 0.593 against 0.581 without).
            continuous_step_deg: 45.0,
        }
    }
}

impl TwinSearch {
    /// The cache key of the twins this search finds: a cached block with
    /// another key was made by other settings (or another definition) and
    /// is searched again.
    pub fn cache_version(&self) -> String {
        let loose: Vec<String> =
            self.loose.iter().map(|t| format!("{:e}@{:e}", t.tolerance_frac, t.quantile)).collect();
        format!(
            "twins-1;loose={};max_order={};probe={};reference={};seed={:x}{}",
            loose.join(","),
            self.max_order,
            self.probe_points,
            self.reference_points,
            SymmetryParams::default().seed,
            if self.continuous_step_deg > 0.0 {
                format!(";roll={:e}", self.continuous_step_deg)
            } else {
                String::new()
            }
        )
    }
}

/// The rotations of `mesh` that pass one of the loose tests of `search`
/// but are not among its `exact` symmetries (none for a part with a
/// continuous symmetry: its flips are symmetries or too many to judge).
pub fn near_symmetries(mesh: &TriMesh, exact: &Symmetries, search: &TwinSearch) -> Vec<Rigid3> {
    if !exact.continuous.is_empty() {
        return Vec::new();
    }
    let mut out: Vec<Rigid3> = Vec::new();
    for t in &search.loose {
        let loose = SymmetryParams {
            tolerance_frac: t.tolerance_frac,
            quantile: t.quantile,
            max_order: search.max_order,
            probe_points: search.probe_points,
            reference_points: search.reference_points,
            ..Default::default()
        };
        let found = detect_symmetries(mesh, &loose);
        let mut candidates = found.discrete.clone();
        candidates.extend(principal_turns(mesh, &loose));
        if search.continuous_step_deg > 0.0 {
            let n = (360.0 / search.continuous_step_deg).round().max(2.0) as usize;
            for c in &found.continuous {
                for k in 1..n {
                    let roll = rotation_about(&c.axis, &c.point, std::f64::consts::TAU * k as f64 / n as f64);
                    candidates.push(roll);
                    candidates.extend(found.discrete.iter().map(|f| roll * f));
                }
            }
        }
        for s in candidates {
            let known = |e: &Rigid3| e.rotation.angle_to(&s.rotation) < 0.05;
            if !exact.discrete.iter().any(known) && !out.iter().any(known) {
                out.push(s);
            }
        }
    }
    // At the cache's precision, as a cached part has them.
    twins_from_rows(&twins_to_rows(&out)).unwrap_or_default()
}

/// `twins` as the rows of a descriptor block ([`TWIN_ROW`] values each).
pub fn twins_to_rows(twins: &[Rigid3]) -> Vec<f32> {
    let mut out = Vec::with_capacity(twins.len() * TWIN_ROW);
    for t in twins {
        let q = t.rotation.quaternion();
        let v = t.translation.vector;
        out.extend([q.w, q.i, q.j, q.k, v.x, v.y, v.z].map(|x| x as f32));
    }
    out
}

/// The twins of a block's rows, or `None` when they are not whole rows of
/// finite values with a non-zero quaternion (a damaged block: search again).
pub fn twins_from_rows(rows: &[f32]) -> Option<Vec<Rigid3>> {
    if !rows.len().is_multiple_of(TWIN_ROW) || !rows.iter().all(|x| x.is_finite()) {
        return None;
    }
    rows.chunks_exact(TWIN_ROW)
        .map(|row| {
            let r: [f64; TWIN_ROW] = std::array::from_fn(|i| f64::from(row[i]));
            let q = Quaternion::new(r[0], r[1], r[2], r[3]);
            (q.norm() > 0.5)
                .then(|| Rigid3::from_parts(Translation3::new(r[4], r[5], r[6]), UnitQuaternion::from_quaternion(q)))
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::{Point3, Vector3};

    fn keyed_plate() -> TriMesh {
        // A 40 × 40 × 4 mm plate with a 4 × 4 × 2 mm key near one corner on
        // top: no symmetry, but every turn of the square is one loosely.
        let plate = TriMesh::cuboid(Point3::new(-0.02, -0.02, -0.002), Point3::new(0.02, 0.02, 0.002));
        let key = TriMesh::cuboid(Point3::new(0.013, 0.013, 0.002), Point3::new(0.017, 0.017, 0.004));
        plate.merged(&key)
    }

    /// The default search with fewer samples, for the tests' speed.
    fn quick() -> TwinSearch {
        TwinSearch { probe_points: 300, reference_points: 3000, ..TwinSearch::default() }
    }

    #[test]
    fn rows_round_trip_exactly_at_their_precision() {
        let twins = vec![
            rotation_about(&Vector3::new(0.3, -0.2, 0.9), &Point3::new(0.01, 0.02, -0.005), 2.1),
            Rigid3::identity(),
        ];
        let once = twins_from_rows(&twins_to_rows(&twins)).expect("whole rows");
        let twice = twins_from_rows(&twins_to_rows(&once)).expect("whole rows");
        assert_eq!(once, twice, "rounding to the block's precision is idempotent");
        for (a, b) in twins.iter().zip(&once) {
            assert!(a.rotation.angle_to(&b.rotation) < 1e-6);
            assert!((a.translation.vector - b.translation.vector).norm() < 1e-8);
        }
    }

    #[test]
    fn damaged_rows_are_refused() {
        let rows = twins_to_rows(&[Rigid3::identity()]);
        assert!(twins_from_rows(&rows[..6]).is_none(), "a torn row");
        let mut nan = rows.clone();
        nan[2] = f32::NAN;
        assert!(twins_from_rows(&nan).is_none(), "a NaN");
        let zero = vec![0.0f32; TWIN_ROW];
        assert!(twins_from_rows(&zero).is_none(), "no rotation");
        assert_eq!(twins_from_rows(&[]), Some(Vec::new()), "no twins is an answer");
    }

    #[test]
    fn a_keyed_shaft_has_its_rolls_as_twins() {
        // A shaft (r 10 mm, 60 mm long) with a 3 mm key along half its
        // length: continuous only loosely, its roll decided by the key.
        let key = TriMesh::cuboid(Point3::new(0.0095, -0.0015, -0.015), Point3::new(0.0115, 0.0015, 0.015));
        let mesh = crate::geometry::symmetry::tests::prism(180, 0.01, 0.06, Point3::origin()).merged(&key);
        let exact = detect_symmetries(&mesh, &SymmetryParams::default());
        assert!(exact.continuous.is_empty(), "{}", exact.summary());
        let rolls = |twins: &[Rigid3], deg: f64| {
            let r = UnitQuaternion::from_axis_angle(&Vector3::z_axis(), deg.to_radians());
            twins.iter().any(|t| t.rotation.angle_to(&r) < 0.05)
        };
        let without = near_symmetries(&mesh, &exact, &quick());
        let with = near_symmetries(&mesh, &exact, &TwinSearch { continuous_step_deg: 30.0, ..quick() });
        assert!(!rolls(&without, 150.0), "no roll of 150° without the step");
        for deg in [30.0, 60.0, 150.0, 210.0, 330.0] {
            assert!(rolls(&with, deg), "the roll of {deg}° is a twin");
        }
        assert!(with.len() > without.len() + 5, "{} against {}", with.len(), without.len());
        for t in &with {
            assert!(!exact.discrete.iter().any(|e| e.rotation.angle_to(&t.rotation) < 0.05), "not a symmetry");
        }
    }

    #[test]
    fn cache_version_changes_with_every_setting() {
        let d = TwinSearch::default();
        let mut other = d.clone();
        other.loose[2].quantile = 0.55;
        let mut order = d.clone();
        order.max_order = 6;
        let mut fewer = d.clone();
        fewer.loose.pop();
        let mut roll = d.clone();
        roll.continuous_step_deg += 15.0;
        let keys = [
            d.cache_version(),
            other.cache_version(),
            order.cache_version(),
            fewer.cache_version(),
            roll.cache_version(),
        ];
        for (i, a) in keys.iter().enumerate() {
            for b in &keys[i + 1..] {
                assert_ne!(a, b);
            }
        }
    }

    #[test]
    fn a_keyed_plate_has_the_turns_of_its_square_as_twins() {
        let mesh = keyed_plate();
        let exact = detect_symmetries(&mesh, &SymmetryParams::default());
        let twins = near_symmetries(&mesh, &exact, &quick());
        assert!(exact.discrete.is_empty(), "{}", exact.summary());
        assert!(twins.len() >= 3, "the square's turns are twins: {}", twins.len());
        for t in &twins {
            assert!(!exact.discrete.iter().any(|e| e.rotation.angle_to(&t.rotation) < 0.05), "not a symmetry");
        }
        let again = twins_from_rows(&twins_to_rows(&twins)).expect("rows");
        assert_eq!(again, twins, "what is searched is what the cache gives back");
    }
}
