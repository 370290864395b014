//! Piles of parts in a bin by rigid-body simulation (rapier3d).
//!
//! Random piles are what make bin picking hard — parts lean on each other,
//! interlock and hide one another — so the synthetic bins are made the way
//! real ones are: parts are dropped into a bin and the physics engine lets
//! them settle. Concave parts collide as a compound of convex pieces
//! (the procedural generator's own pieces, or a V-HACD decomposition of a
//! CAD mesh), continuous collision detection keeps thin parts from tunnelling,
//! and the floor is thick. Runs single-threaded, so a seed gives the same
//! pile every time on one machine.

use nalgebra::{Point3, Quaternion, UnitQuaternion, Vector3};
use rapier3d::parry::transformation::vhacd::VHACDParameters;
use rapier3d::prelude::*;
use serde::{Deserialize, Serialize};
use thiserror::Error;
use zerobp_core::geometry::mesh::TriMesh;
use zerobp_core::geometry::transform::Rigid3;
use zerobp_core::rng::SplitMix64;

/// The bin, in its own frame: origin at the centre of the inner floor,
/// z up, metres.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct BinSpec {
    /// Inner length (x), width (y) and height (z).
    pub inner_m: [f64; 3],
    pub wall_m: f64,
    pub floor_m: f64,
}

impl BinSpec {
    /// A bin sized for `count` parts of diameter `d`: 0.8·√count part
    /// diameters long, three quarters as wide, 1.5 d deep — tight enough
    /// that 20 parts lie two to three deep, as in a real bin.
    pub fn for_parts(d: f64, count: usize) -> Self {
        let x = (0.8 * d * (count as f64).sqrt()).clamp(0.15, 0.9).max(2.2 * d);
        Self { inner_m: [x, 0.75 * x, (1.5 * d).clamp(0.06, 0.4)], wall_m: 0.01, floor_m: 0.02 }
    }
}

/// Why a pile could not be made.
#[derive(Debug, Error, Clone, PartialEq)]
pub enum PhysicsError {
    /// No convex piece of the part has a proper hull (flat or degenerate).
    #[error("the part has no usable convex collision piece")]
    NoCollider,
    #[error("the bin must have positive inner size and wall thickness, got {0:?}")]
    BadBin(BinSpec),
}

/// A part's collision shape, built once and reused for every pile.
#[derive(Clone)]
pub struct PartCollider {
    shape: SharedShape,
    pieces: usize,
}

impl std::fmt::Debug for PartCollider {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("PartCollider").field("pieces", &self.pieces).finish()
    }
}

fn v32(p: &Point3<f64>) -> Vector {
    Vector::new(p.x as f32, p.y as f32, p.z as f32)
}

impl PartCollider {
    /// The compound of the convex hulls of `pieces` (model frame, metres).
    pub fn from_pieces(pieces: &[Vec<Point3<f64>>]) -> Result<Self, PhysicsError> {
        let shapes: Vec<(Pose, SharedShape)> = pieces
            .iter()
            .filter_map(|piece| {
                let pts: Vec<Vector> = piece.iter().map(v32).collect();
                SharedShape::convex_hull(&pts).map(|s| (Pose::IDENTITY, s))
            })
            .collect();
        if shapes.is_empty() {
            return Err(PhysicsError::NoCollider);
        }
        Ok(Self { pieces: shapes.len(), shape: SharedShape::compound(shapes) })
    }

    /// A V-HACD convex decomposition of a CAD mesh (`resolution`: voxels along
    /// the longest side; 32–64 is plenty for piles).
    pub fn from_mesh(mesh: &TriMesh, resolution: u32) -> Result<Self, PhysicsError> {
        let vertices: Vec<Vector> = mesh.vertices().iter().map(v32).collect();
        let params = VHACDParameters { resolution, max_convex_hulls: 24, ..VHACDParameters::default() };
        let shape = SharedShape::convex_decomposition_with_params(&vertices, mesh.triangles(), &params);
        let pieces = shape.as_compound().map_or(0, |c| c.shapes().len());
        if pieces == 0 {
            return Err(PhysicsError::NoCollider);
        }
        Ok(Self { shape, pieces })
    }

    /// Number of convex pieces.
    pub fn pieces(&self) -> usize {
        self.pieces
    }
}

/// Settings of a drop.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct PileParams {
    pub count: usize,
    pub seed: u64,
    /// Simulation step, seconds.
    pub dt_s: f64,
    /// Upper bound on steps before giving up on everything sleeping.
    pub max_steps: usize,
    pub friction: f64,
    pub restitution: f64,
}

impl Default for PileParams {
    fn default() -> Self {
        Self { count: 12, seed: 0, dt_s: 1.0 / 60.0, max_steps: 900, friction: 0.6, restitution: 0.05 }
    }
}

/// A settled pile.
#[derive(Debug, Clone, PartialEq)]
pub struct Pile {
    /// One `bin_from_model` per part still inside the bin.
    pub bin_from_model: Vec<Rigid3>,
    pub steps: usize,
    /// Whether every part came to rest before `max_steps`.
    pub settled: bool,
    /// Parts that ended outside the bin and were removed.
    pub escaped: usize,
}

/// `Rigid3` (f64) as rapier/parry's f32 `Pose`.
pub(crate) fn to_pose(r: &Rigid3) -> Pose {
    let q = r.rotation.coords;
    let t = r.translation.vector;
    Pose::from_parts(
        Vector::new(t.x as f32, t.y as f32, t.z as f32),
        Rotation::from_xyzw(q.x as f32, q.y as f32, q.z as f32, q.w as f32).normalize(),
    )
}

fn from_pose(p: &Pose) -> Rigid3 {
    let q = p.rotation;
    let t = p.translation;
    Rigid3::from_parts(
        Vector3::new(t.x as f64, t.y as f64, t.z as f64).into(),
        UnitQuaternion::new_normalize(Quaternion::new(q.w as f64, q.x as f64, q.y as f64, q.z as f64)),
    )
}

/// A uniformly random rotation (Shoemake).
pub fn random_rotation(rng: &mut SplitMix64) -> UnitQuaternion<f64> {
    let (u1, u2, u3) = (rng.next_f64(), rng.next_f64(), rng.next_f64());
    let (a, b) = ((1.0 - u1).sqrt(), u1.sqrt());
    let tau = std::f64::consts::TAU;
    UnitQuaternion::new_normalize(Quaternion::new(
        a * (tau * u2).sin(),
        a * (tau * u2).cos(),
        b * (tau * u3).sin(),
        b * (tau * u3).cos(),
    ))
}

/// A pile that stays alive between captures: the closed-loop cell removes
/// a picked part and lets the rest settle again, as a real bin does.
pub struct LivePile {
    world: PhysicsWorld,
    /// One body per dropped part; `None` once picked or escaped.
    parts: Vec<Option<RigidBodyHandle>>,
    inner_m: [f64; 3],
    /// Height of the drop column (parts above it have escaped).
    top_m: f64,
    max_steps: usize,
}

impl std::fmt::Debug for LivePile {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("LivePile").field("parts", &self.parts.iter().flatten().count()).finish()
    }
}

impl LivePile {
    /// Drops `params.count` copies of a part of diameter `diameter_m` into
    /// `bin` and lets them settle: [`LivePile::settle`]'s steps and whether
    /// everything came to rest.
    pub fn drop(
        collider: &PartCollider,
        diameter_m: f64,
        bin: &BinSpec,
        params: &PileParams,
    ) -> Result<(Self, usize, bool), PhysicsError> {
        let [ix, iy, iz] = bin.inner_m;
        if !(ix > 0.0 && iy > 0.0 && iz > 0.0 && bin.wall_m > 0.0 && bin.floor_m > 0.0) {
            return Err(PhysicsError::BadBin(*bin));
        }
        let mut world = PhysicsWorld::new();
        world.gravity = Vector::new(0.0, 0.0, -9.81);
        world.integration_parameters.dt = params.dt_s as f32;
        let mut rng = SplitMix64::new(params.seed ^ 0xb1_0b);

        // Layers of drop cells above the rim, one part per cell.
        let cell = 1.1 * diameter_m;
        let nx = ((ix / cell).floor() as usize).max(1);
        let ny = ((iy / cell).floor() as usize).max(1);
        let layers = params.count.div_ceil(nx * ny);
        let top = iz + cell * (layers as f64 + 1.0);

        // The bin: a thick floor and walls; the walls reach above the drop
        // column during the simulation so nothing bounces out.
        let fixed = |world: &mut PhysicsWorld, half: [f64; 3], centre: [f64; 3]| {
            world.insert(
                RigidBodyBuilder::fixed().translation(Vector::new(
                    centre[0] as f32,
                    centre[1] as f32,
                    centre[2] as f32,
                )),
                ColliderBuilder::cuboid(half[0] as f32, half[1] as f32, half[2] as f32)
                    .friction(params.friction as f32),
            );
        };
        let (w, f) = (bin.wall_m, bin.floor_m.max(0.05));
        fixed(&mut world, [ix / 2.0 + w, iy / 2.0 + w, f / 2.0], [0.0, 0.0, -f / 2.0]);
        let wall_h = top + cell;
        fixed(&mut world, [w / 2.0, iy / 2.0 + w, wall_h / 2.0], [ix / 2.0 + w / 2.0, 0.0, wall_h / 2.0]);
        fixed(&mut world, [w / 2.0, iy / 2.0 + w, wall_h / 2.0], [-ix / 2.0 - w / 2.0, 0.0, wall_h / 2.0]);
        fixed(&mut world, [ix / 2.0 + w, w / 2.0, wall_h / 2.0], [0.0, iy / 2.0 + w / 2.0, wall_h / 2.0]);
        fixed(&mut world, [ix / 2.0 + w, w / 2.0, wall_h / 2.0], [0.0, -iy / 2.0 - w / 2.0, wall_h / 2.0]);

        // Cells of each layer in a seeded random order, so a few small parts in
        // a big bin spread over it instead of filling the first row.
        let cells = nx * ny;
        let mut order: Vec<usize> = Vec::with_capacity(params.count);
        for _ in 0..layers {
            let mut perm: Vec<usize> = (0..cells).collect();
            for i in (1..cells).rev() {
                perm.swap(i, rng.below(i + 1));
            }
            order.extend(perm);
        }
        let mut handles = Vec::with_capacity(params.count);
        for k in 0..params.count {
            let layer = k / cells;
            let (cx, cy) = (order[k] % nx, order[k] / nx);
            let jitter = |rng: &mut SplitMix64| (rng.next_f64() - 0.5) * 0.2 * cell;
            let x = -ix / 2.0 + (cx as f64 + 0.5) * (ix / nx as f64) + jitter(&mut rng);
            let y = -iy / 2.0 + (cy as f64 + 0.5) * (iy / ny as f64) + jitter(&mut rng);
            let z = iz + cell * (layer as f64 + 0.8);
            let rot = random_rotation(&mut rng);
            let start = Rigid3::from_parts(Vector3::new(x, y, z).into(), rot);
            let spin = Vector::new(rng.normal() as f32, rng.normal() as f32, rng.normal() as f32) * 2.0;
            let (h, _) = world.insert(
                RigidBodyBuilder::dynamic().pose(to_pose(&start)).ccd_enabled(true).angvel(spin),
                ColliderBuilder::new(collider.shape.clone())
                    .density(7800.0)
                    .friction(params.friction as f32)
                    .restitution(params.restitution as f32),
            );
            handles.push(h);
        }

        let mut pile = Self {
            world,
            parts: handles.into_iter().map(Some).collect(),
            inner_m: bin.inner_m,
            top_m: top,
            max_steps: params.max_steps,
        };
        let (steps, settled) = pile.run_until_rest(30);
        Ok((pile, steps, settled))
    }

    fn run_until_rest(&mut self, min_steps: usize) -> (usize, bool) {
        let mut steps = 0;
        while steps < self.max_steps {
            self.world.step();
            steps += 1;
            if steps > min_steps && self.parts.iter().flatten().all(|h| self.world.bodies[*h].is_sleeping()) {
                return (steps, true);
            }
        }
        (steps, false)
    }

    /// The parts still in the bin: (part index, `bin_from_model`). Parts
    /// that left the bin are dropped from the pile here.
    pub fn parts(&mut self) -> Vec<(usize, Rigid3)> {
        let [ix, iy, _] = self.inner_m;
        let mut out = Vec::new();
        for (k, slot) in self.parts.iter_mut().enumerate() {
            let Some(h) = *slot else { continue };
            let pose = from_pose(self.world.bodies[h].position());
            let t = pose.translation.vector;
            if t.x.abs() < ix / 2.0 && t.y.abs() < iy / 2.0 && t.z > -0.01 && t.z < self.top_m {
                out.push((k, pose));
            } else {
                self.world.remove_body(h);
                *slot = None;
            }
        }
        out
    }

    /// Takes part `k` out of the bin (a good pick); `false` if it is not
    /// there.
    pub fn remove(&mut self, k: usize) -> bool {
        match self.parts.get_mut(k).and_then(Option::take) {
            Some(h) => self.world.remove_body(h).is_some(),
            None => false,
        }
    }

    /// Lets the pile settle after a removal: the steps it took, and whether
    /// everything came to rest within the step budget.
    pub fn settle(&mut self) -> (usize, bool) {
        self.world.wake_up_all(true);
        self.run_until_rest(10)
    }
}

/// Drops `params.count` copies of a part of diameter `diameter_m` into
/// `bin` and lets them settle.
pub fn drop_pile(
    collider: &PartCollider,
    diameter_m: f64,
    bin: &BinSpec,
    params: &PileParams,
) -> Result<Pile, PhysicsError> {
    let (mut live, steps, settled) = LivePile::drop(collider, diameter_m, bin, params)?;
    let dropped = live.parts.len();
    let bin_from_model: Vec<Rigid3> = live.parts().into_iter().map(|(_, p)| p).collect();
    let escaped = dropped - bin_from_model.len();
    Ok(Pile { bin_from_model, steps, settled, escaped })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::procedural::{Family, generate_family};

    #[test]
    fn washers_settle_inside_the_bin() {
        let part = generate_family(Family::Washer, 3);
        let collider = PartCollider::from_pieces(&part.convex_pieces).expect("collider");
        let d = part.mesh.diameter();
        let bin = BinSpec::for_parts(d, 10);
        let pile =
            drop_pile(&collider, d, &bin, &PileParams { count: 10, seed: 1, ..PileParams::default() }).expect("pile");
        assert!(pile.settled, "{pile:?}");
        assert_eq!(pile.bin_from_model.len() + pile.escaped, 10);
        assert!(pile.escaped <= 1);
        for p in &pile.bin_from_model {
            // At rest on the floor or on other parts: below the rim plus a part.
            assert!(p.translation.vector.z < bin.inner_m[2] + d, "{p:?}");
        }
    }

    #[test]
    fn same_seed_same_pile() {
        let part = generate_family(Family::Bracket, 5);
        let collider = PartCollider::from_pieces(&part.convex_pieces).expect("collider");
        let d = part.mesh.diameter();
        let bin = BinSpec::for_parts(d, 6);
        let p = PileParams { count: 6, seed: 9, max_steps: 300, ..PileParams::default() };
        let a = drop_pile(&collider, d, &bin, &p).expect("pile");
        let b = drop_pile(&collider, d, &bin, &p).expect("pile");
        assert_eq!(a, b);
    }

    #[test]
    fn random_rotations_are_unit_and_spread() {
        let mut rng = SplitMix64::new(3);
        let mut mean_z = Vector3::zeros();
        for _ in 0..2000 {
            let q = random_rotation(&mut rng);
            mean_z += q * Vector3::z();
        }
        assert!((mean_z / 2000.0).norm() < 0.06);
    }
}
