//! Procedural workpieces for training: thousands of distinct parts by seed.
//!
//! Zero-shot means the network never sees the test parts, so it is trained
//! on families of shapes that look like what sits in industrial bins —
//! extruded profiles (brackets, perforated plates, gears, washers, nuts),
//! bodies of revolution (bolts, pins, bushings, flanges) and composites of
//! them — with every dimension drawn from the seed. Each part comes with the
//! convex pieces that approximate it for the physics engine (ring segments
//! for rings, so washers and bushings interlock as in a real pile); exact
//! holes and teeth stay in the rendered mesh. The shared ITODD and Siléane
//! parts are never generated here: they are the test set.
//!
//! A second set of families — tube fittings, bent zigzag strips, eye bolts,
//! connector shells on a flange, D-flatted shafts — is held out of training
//! ([`Family::HELD_OUT`]): [`generate`] never draws them, so the validation
//! suite (`zerobp synth --suite val`) holds shapes that neither the network
//! nor any tuning has seen.

use std::f64::consts::TAU;

use nalgebra::{Point3, Vector3};
use serde::{Deserialize, Serialize};
use zerobp_core::geometry::mesh::TriMesh;
use zerobp_core::geometry::transform::Rigid3;
use zerobp_core::rng::SplitMix64;

/// The families of procedural parts.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
pub enum Family {
    Bracket,
    PerforatedPlate,
    Gear,
    Washer,
    Nut,
    Bolt,
    Pin,
    Bushing,
    Flange,
    Composite,
    /// Held out: a tube with a branch (tee) or a bend (elbow).
    TubeFitting,
    /// Held out: a strip bent up and down two to four times.
    Zigzag,
    /// Held out: a ring standing on a round shank.
    EyeBolt,
    /// Held out: a trapezoidal shell on a flange with two mounting holes.
    Connector,
    /// Held out: a shaft with a flat along part of its length — nearly, not
    /// exactly, symmetric about its axis.
    DShaft,
}

impl Family {
    pub const ALL: [Family; 10] = [
        Family::Bracket,
        Family::PerforatedPlate,
        Family::Gear,
        Family::Washer,
        Family::Nut,
        Family::Bolt,
        Family::Pin,
        Family::Bushing,
        Family::Flange,
        Family::Composite,
    ];

    /// Families never generated for training: the validation suite's.
    pub const HELD_OUT: [Family; 5] =
        [Family::TubeFitting, Family::Zigzag, Family::EyeBolt, Family::Connector, Family::DShaft];
}

/// A generated part: its mesh (model frame, metres) and convex pieces
/// (point sets whose hulls approximate it for collision).
#[derive(Debug, Clone)]
pub struct ProceduralPart {
    pub family: Family,
    pub seed: u64,
    pub mesh: TriMesh,
    pub convex_pieces: Vec<Vec<Point3<f64>>>,
}

/// A mesh under construction: vertices, triangles and convex pieces.
#[derive(Debug, Default, Clone)]
struct Builder {
    v: Vec<Point3<f64>>,
    t: Vec<[u32; 3]>,
    pieces: Vec<Vec<Point3<f64>>>,
}

impl Builder {
    fn vertex(&mut self, p: Point3<f64>) -> u32 {
        self.v.push(p);
        (self.v.len() - 1) as u32
    }

    fn quad(&mut self, a: u32, b: u32, c: u32, d: u32) {
        self.t.push([a, b, c]);
        self.t.push([a, c, d]);
    }

    fn append(&mut self, other: Builder, pose: &Rigid3) {
        let offset = self.v.len() as u32;
        self.v.extend(other.v.iter().map(|p| pose * p));
        self.t.extend(other.t.iter().map(|t| t.map(|i| i + offset)));
        self.pieces.extend(other.pieces.into_iter().map(|piece| piece.iter().map(|p| pose * p).collect()));
    }

    fn finish(self, family: Family, seed: u64) -> ProceduralPart {
        // Every builder makes closed surfaces with positive area.
        let mesh = match TriMesh::try_new(self.v, self.t) {
            Ok(m) => m,
            Err(e) => panic!("procedural {family:?} seed {seed} produced an invalid mesh: {e}"),
        };
        ProceduralPart { family, seed, mesh, convex_pieces: self.pieces }
    }
}

/// An extruded star-shaped profile between z0 and z1: the outline has
/// radius `outer[k]` at angle 2πk/n; with `inner` > 0 a round bore of that
/// radius goes through. Rings are split into `segments` convex pieces.
fn extrude_polar(outer: &[f64], inner: f64, z0: f64, z1: f64, segments: usize) -> Builder {
    let n = outer.len();
    let mut b = Builder::default();
    let ang = |k: usize| TAU * k as f64 / n as f64;
    let at = |r: f64, k: usize, z: f64| Point3::new(r * ang(k).cos(), r * ang(k).sin(), z);
    let ob: Vec<u32> = (0..n).map(|k| b.vertex(at(outer[k], k, z0))).collect();
    let ot: Vec<u32> = (0..n).map(|k| b.vertex(at(outer[k], k, z1))).collect();
    for k in 0..n {
        let k1 = (k + 1) % n;
        b.quad(ob[k], ob[k1], ot[k1], ot[k]);
    }
    if inner > 0.0 {
        let ib: Vec<u32> = (0..n).map(|k| b.vertex(at(inner, k, z0))).collect();
        let it: Vec<u32> = (0..n).map(|k| b.vertex(at(inner, k, z1))).collect();
        for k in 0..n {
            let k1 = (k + 1) % n;
            b.quad(ib[k1], ib[k], it[k], it[k1]); // bore faces inward
            b.quad(ob[k1], ob[k], ib[k], ib[k1]); // bottom annulus faces -z
            b.quad(ot[k], ot[k1], it[k1], it[k]); // top annulus faces +z
        }
        let segments = segments.clamp(3, n);
        for s in 0..segments {
            let (k0, k1) = (s * n / segments, ((s + 1) * n / segments).min(n));
            let mut piece = Vec::new();
            for k in k0..=k1 {
                let k = k % n;
                for z in [z0, z1] {
                    piece.push(at(outer[k], k, z));
                    piece.push(at(inner, k, z));
                }
            }
            b.pieces.push(piece);
        }
    } else {
        let cb = b.vertex(Point3::new(0.0, 0.0, z0));
        let ct = b.vertex(Point3::new(0.0, 0.0, z1));
        for k in 0..n {
            let k1 = (k + 1) % n;
            b.t.push([cb, ob[k1], ob[k]]);
            b.t.push([ct, ot[k], ot[k1]]);
        }
        b.pieces.push((0..n).flat_map(|k| [at(outer[k], k, z0), at(outer[k], k, z1)]).collect());
    }
    b
}

fn circle(n: usize, r: f64) -> Vec<f64> {
    vec![r; n]
}

/// A plate `w × h × thick` (z from 0 to thick) centred at the origin, with
/// round holes in some cells of a `cols × rows` grid. Each cell's cap is
/// either two triangles or an annulus from its square outline to its hole.
fn perforated_plate(w: f64, h: f64, thick: f64, cols: usize, rows: usize, holes: &[bool], hole_frac: f64) -> Builder {
    let mut b = Builder::default();
    let (cw, ch) = (w / cols as f64, h / rows as f64);
    let seg = 24;
    for r in 0..rows {
        for c in 0..cols {
            let cx = -w / 2.0 + (c as f64 + 0.5) * cw;
            let cy = -h / 2.0 + (r as f64 + 0.5) * ch;
            if holes[r * cols + c] {
                let radius = hole_frac * 0.5 * cw.min(ch);
                // Square outline sampled along rays from the hole centre.
                let sq: Vec<(f64, f64)> = (0..seg)
                    .map(|k| {
                        let a = TAU * k as f64 / seg as f64;
                        let (dx, dy) = (a.cos(), a.sin());
                        let s = (0.5 * cw / dx.abs().max(1e-12)).min(0.5 * ch / dy.abs().max(1e-12));
                        (cx + s * dx, cy + s * dy)
                    })
                    .collect();
                let hole: Vec<(f64, f64)> = (0..seg)
                    .map(|k| {
                        let a = TAU * k as f64 / seg as f64;
                        (cx + radius * a.cos(), cy + radius * a.sin())
                    })
                    .collect();
                let ring = |z: f64, up: bool, b: &mut Builder| {
                    let o: Vec<u32> = sq.iter().map(|&(x, y)| b.vertex(Point3::new(x, y, z))).collect();
                    let i: Vec<u32> = hole.iter().map(|&(x, y)| b.vertex(Point3::new(x, y, z))).collect();
                    for k in 0..seg {
                        let k1 = (k + 1) % seg;
                        if up {
                            b.quad(o[k], o[k1], i[k1], i[k]);
                        } else {
                            b.quad(o[k1], o[k], i[k], i[k1]);
                        }
                    }
                    i
                };
                let ib = ring(0.0, false, &mut b);
                let it = ring(thick, true, &mut b);
                for k in 0..seg {
                    let k1 = (k + 1) % seg;
                    b.quad(ib[k1], ib[k], it[k], it[k1]);
                }
            } else {
                for (z, up) in [(0.0, false), (thick, true)] {
                    let p = [
                        b.vertex(Point3::new(cx - cw / 2.0, cy - ch / 2.0, z)),
                        b.vertex(Point3::new(cx + cw / 2.0, cy - ch / 2.0, z)),
                        b.vertex(Point3::new(cx + cw / 2.0, cy + ch / 2.0, z)),
                        b.vertex(Point3::new(cx - cw / 2.0, cy + ch / 2.0, z)),
                    ];
                    if up {
                        b.quad(p[0], p[1], p[2], p[3]);
                    } else {
                        b.quad(p[0], p[3], p[2], p[1]);
                    }
                }
            }
        }
    }
    // Outer walls.
    let corners = [(-w / 2.0, -h / 2.0), (w / 2.0, -h / 2.0), (w / 2.0, h / 2.0), (-w / 2.0, h / 2.0)];
    for k in 0..4 {
        let (a, c) = (corners[k], corners[(k + 1) % 4]);
        let p0 = b.vertex(Point3::new(a.0, a.1, 0.0));
        let p1 = b.vertex(Point3::new(c.0, c.1, 0.0));
        let p2 = b.vertex(Point3::new(c.0, c.1, thick));
        let p3 = b.vertex(Point3::new(a.0, a.1, thick));
        b.quad(p0, p1, p2, p3);
    }
    b.pieces.push(corners.iter().flat_map(|&(x, y)| [Point3::new(x, y, 0.0), Point3::new(x, y, thick)]).collect());
    b
}

fn uniform(rng: &mut SplitMix64, lo: f64, hi: f64) -> f64 {
    lo + (hi - lo) * rng.next_f64()
}

fn random_holes(rng: &mut SplitMix64, cells: usize, p: f64) -> Vec<bool> {
    (0..cells).map(|_| rng.next_f64() < p).collect()
}

fn plate(rng: &mut SplitMix64, w: f64, h: f64, t: f64, hole_p: f64) -> Builder {
    let cols = ((w / h * 2.0).round() as usize).clamp(1, 6);
    let rows = ((h / w * cols as f64).round() as usize).clamp(1, 4);
    let holes = random_holes(rng, cols * rows, hole_p);
    perforated_plate(w, h, t, cols, rows, &holes, uniform(rng, 0.3, 0.7))
}

fn pose(t: [f64; 3], axis_angle: [f64; 3]) -> Rigid3 {
    Rigid3::new(Vector3::from(t), Vector3::from(axis_angle))
}

/// A box of half-extents `h` centred at the origin, one convex piece.
fn cuboid(h: [f64; 3]) -> Builder {
    let mut b = Builder::default();
    let corner = |k: usize| {
        Point3::new(
            if k & 1 == 0 { -h[0] } else { h[0] },
            if k & 2 == 0 { -h[1] } else { h[1] },
            if k & 4 == 0 { -h[2] } else { h[2] },
        )
    };
    let v: Vec<u32> = (0..8).map(|k| b.vertex(corner(k))).collect();
    // Each face: the four corners whose bit `axis` is `side`, in a cycle,
    // turned so that the winding faces outward.
    for axis in 0..3 {
        let (a1, a2) = ((axis + 1) % 3, (axis + 2) % 3);
        for side in [0usize, 1] {
            let at = |i: usize, j: usize| (side << axis) | (i << a1) | (j << a2);
            let mut q = [at(0, 0), at(1, 0), at(1, 1), at(0, 1)];
            let n = (corner(q[1]) - corner(q[0])).cross(&(corner(q[2]) - corner(q[0])));
            let outward = if side == 1 { n[axis] > 0.0 } else { n[axis] < 0.0 };
            if !outward {
                q.swap(1, 3);
            }
            b.quad(v[q[0]], v[q[1]], v[q[2]], v[q[3]]);
        }
    }
    b.pieces.push((0..8).map(corner).collect());
    b
}

/// The polar outline (radius at angle 2πk/n) of a convex polygon that holds
/// the origin, for [`extrude_polar`].
fn convex_polar(polygon: &[(f64, f64)], n: usize) -> Vec<f64> {
    (0..n)
        .map(|k| {
            let a = TAU * k as f64 / n as f64;
            let d = (a.cos(), a.sin());
            (0..polygon.len())
                .filter_map(|e| {
                    let (p, q) = (polygon[e], polygon[(e + 1) % polygon.len()]);
                    // Outward normal of edge p→q (counter-clockwise polygon).
                    let nrm = (q.1 - p.1, p.0 - q.0);
                    let along = nrm.0 * d.0 + nrm.1 * d.1;
                    (along > 1e-12).then(|| (nrm.0 * p.0 + nrm.1 * p.1) / along)
                })
                .fold(f64::INFINITY, f64::min)
        })
        .collect()
}

/// A tube of outer radius `r`, bore `bore`, along z from `z0` to `z1`.
fn tube(r: f64, bore: f64, z0: f64, z1: f64) -> Builder {
    extrude_polar(&circle(32, r), bore, z0, z1, 8)
}

fn build(family: Family, rng: &mut SplitMix64) -> Builder {
    let mm = 0.001;
    match family {
        Family::Bracket => {
            let (w, d, h) =
                (uniform(rng, 20.0, 80.0) * mm, uniform(rng, 20.0, 60.0) * mm, uniform(rng, 15.0, 60.0) * mm);
            let t = uniform(rng, 2.0, 6.0) * mm;
            let mut b = Builder::default();
            b.append(plate(rng, w, d, t, 0.4), &Rigid3::identity());
            // Vertical flange along one edge: an L, sometimes a U or a Z.
            let up = pose([0.0, -d / 2.0 + t, h / 2.0], [std::f64::consts::FRAC_PI_2, 0.0, 0.0]);
            b.append(plate(rng, w, h, t, 0.3), &up);
            match rng.below(3) {
                0 => {}
                1 => b.append(
                    plate(rng, w, h, t, 0.3),
                    &pose([0.0, d / 2.0, h / 2.0], [std::f64::consts::FRAC_PI_2, 0.0, 0.0]),
                ),
                _ => b.append(
                    plate(rng, w, d * 0.8, t, 0.3),
                    &pose([0.0, -d / 2.0 - d * 0.4 + t, h - t], [0.0, 0.0, 0.0]),
                ),
            }
            b
        }
        Family::PerforatedPlate => {
            let (w, h) = (uniform(rng, 30.0, 120.0) * mm, uniform(rng, 20.0, 80.0) * mm);
            let t = uniform(rng, 2.0, 8.0) * mm;
            plate(rng, w, h, t, 0.5)
        }
        Family::Gear => {
            let teeth = 8 + rng.below(30);
            let r = uniform(rng, 15.0, 60.0) * mm;
            let depth = r * uniform(rng, 0.08, 0.18);
            let per = 6;
            let outer: Vec<f64> = (0..teeth * per).map(|k| if (k % per) < per / 2 { r } else { r - depth }).collect();
            let bore = r * uniform(rng, 0.15, 0.4);
            let thick = uniform(rng, 5.0, 25.0) * mm;
            let mut b = extrude_polar(&outer, bore, 0.0, thick, 12);
            if rng.next_f64() < 0.5 {
                // A hub on one side.
                let hub = extrude_polar(&circle(32, bore * 1.8), bore, thick, thick + uniform(rng, 4.0, 15.0) * mm, 8);
                b.append(hub, &Rigid3::identity());
            }
            b
        }
        Family::Washer => {
            let r = uniform(rng, 8.0, 40.0) * mm;
            extrude_polar(&circle(48, r), r * uniform(rng, 0.35, 0.7), 0.0, uniform(rng, 1.5, 5.0) * mm, 12)
        }
        Family::Nut => {
            let r = uniform(rng, 6.0, 25.0) * mm;
            extrude_polar(&circle(6, r), r * uniform(rng, 0.4, 0.6), 0.0, r * uniform(rng, 0.6, 1.0), 6)
        }
        Family::Bolt => {
            let shaft_r = uniform(rng, 3.0, 10.0) * mm;
            let len = shaft_r * uniform(rng, 4.0, 12.0);
            let head_r = shaft_r * uniform(rng, 1.6, 2.2);
            let head_h = shaft_r * uniform(rng, 1.0, 1.6);
            let sides = if rng.next_f64() < 0.7 { 6 } else { 32 };
            let mut b = extrude_polar(&circle(sides, head_r), 0.0, 0.0, head_h, 1);
            b.append(extrude_polar(&circle(24, shaft_r), 0.0, head_h, head_h + len, 1), &Rigid3::identity());
            b
        }
        Family::Pin => {
            let r = uniform(rng, 2.0, 8.0) * mm;
            let len = r * uniform(rng, 4.0, 14.0);
            let mut b = extrude_polar(&circle(24, r), 0.0, 0.0, len, 1);
            // A collar makes it a shouldered pin half of the time.
            if rng.next_f64() < 0.5 {
                b.append(extrude_polar(&circle(24, r * 1.5), 0.0, 0.0, r * 1.2, 1), &Rigid3::identity());
            }
            b
        }
        Family::Bushing => {
            let r = uniform(rng, 6.0, 30.0) * mm;
            extrude_polar(&circle(48, r), r * uniform(rng, 0.5, 0.8), 0.0, r * uniform(rng, 0.8, 3.0), 12)
        }
        Family::Flange => {
            let r = uniform(rng, 15.0, 50.0) * mm;
            let bore = r * uniform(rng, 0.25, 0.45);
            let t = uniform(rng, 4.0, 10.0) * mm;
            let mut b = extrude_polar(&circle(48, r), bore, 0.0, t, 12);
            b.append(
                extrude_polar(&circle(48, bore * 1.6), bore, t, t + uniform(rng, 8.0, 25.0) * mm, 8),
                &Rigid3::identity(),
            );
            b
        }
        Family::Composite => {
            let mut b = build(Family::PerforatedPlate, rng);
            let boss_r = uniform(rng, 4.0, 12.0) * mm;
            let boss = extrude_polar(&circle(24, boss_r), 0.0, 0.0, uniform(rng, 8.0, 30.0) * mm, 1);
            let x = uniform(rng, -10.0, 10.0) * mm;
            b.append(boss, &pose([x, 0.0, 0.0], [0.0, 0.0, 0.0]));
            b
        }
        Family::TubeFitting => {
            let r = uniform(rng, 6.0, 20.0) * mm;
            let bore = r * uniform(rng, 0.55, 0.8);
            let along_x = [0.0, std::f64::consts::FRAC_PI_2, 0.0];
            let mut b = Builder::default();
            if rng.next_f64() < 0.5 {
                // Tee: a run along x and a branch up from its middle.
                let run = r * uniform(rng, 4.0, 7.0);
                b.append(tube(r, bore, -run / 2.0, run / 2.0), &pose([0.0, 0.0, 0.0], along_x));
                b.append(tube(r, bore, 0.0, r * uniform(rng, 2.0, 3.5)), &Rigid3::identity());
            } else {
                // Elbow: two legs meeting in a knuckle whose axis is y.
                let (l1, l2) = (r * uniform(rng, 2.0, 4.0), r * uniform(rng, 2.0, 4.0));
                b.append(tube(r, bore, 0.0, l1), &pose([0.0, 0.0, 0.0], along_x));
                b.append(tube(r, bore, 0.0, l2), &Rigid3::identity());
                let knuckle = extrude_polar(&circle(32, r * 1.05), 0.0, -r * 1.05, r * 1.05, 1);
                b.append(knuckle, &pose([0.0, 0.0, 0.0], [std::f64::consts::FRAC_PI_2, 0.0, 0.0]));
            }
            // A hexagonal nut on one end, half of the time.
            if rng.next_f64() < 0.5 {
                let l = r * 1.2;
                b.append(extrude_polar(&circle(6, r * 1.35), bore, -l, 0.0, 6), &Rigid3::identity());
            }
            b
        }
        Family::Zigzag => {
            let (w, t) = (uniform(rng, 8.0, 25.0) * mm, uniform(rng, 1.5, 4.0) * mm);
            let bend = uniform(rng, 25.0, 60.0).to_radians();
            let segments = 3 + rng.below(3);
            let mut b = Builder::default();
            let mut at = Vector3::zeros();
            for s in 0..segments {
                let len = uniform(rng, 15.0, 40.0) * mm;
                let a = if s % 2 == 0 { bend } else { -bend };
                let dir = Vector3::new(a.cos(), 0.0, a.sin());
                // Lengthened by the bend's reach so that the joints close.
                let half = len / 2.0 + t * bend.tan();
                let c = at + dir * (len / 2.0);
                b.append(cuboid([half, w / 2.0, t / 2.0]), &pose([c.x, c.y, c.z], [0.0, -a, 0.0]));
                at += dir * len;
            }
            b
        }
        Family::EyeBolt => {
            let rs = uniform(rng, 3.0, 8.0) * mm;
            let shank = rs * uniform(rng, 4.0, 10.0);
            let ring_out = rs * uniform(rng, 2.5, 3.5);
            let ring_in = ring_out * uniform(rng, 0.55, 0.7);
            let ring_t = rs * uniform(rng, 1.6, 2.4);
            let mut b = extrude_polar(&circle(24, rs), 0.0, 0.0, shank, 1);
            // The ring stands on the shank: its axis along y.
            let ring = extrude_polar(&circle(48, ring_out), ring_in, -ring_t / 2.0, ring_t / 2.0, 10);
            let zc = shank + ring_out - (ring_out - ring_in) * 0.3;
            b.append(ring, &pose([0.0, 0.0, zc], [std::f64::consts::FRAC_PI_2, 0.0, 0.0]));
            // A collar where the ring meets the shank.
            b.append(extrude_polar(&circle(24, rs * 1.7), 0.0, shank - rs, shank + rs * 0.3, 1), &Rigid3::identity());
            b
        }
        Family::Connector => {
            let a = uniform(rng, 15.0, 45.0) * mm;
            let bw = a * uniform(rng, 0.75, 0.9);
            let c = uniform(rng, 6.0, 12.0) * mm;
            let shell_h = uniform(rng, 5.0, 10.0) * mm;
            let flange_t = uniform(rng, 1.5, 3.0) * mm;
            let (fw, fh) = (a / 0.55, c + uniform(rng, 4.0, 8.0) * mm);
            let mut b = perforated_plate(fw, fh, flange_t, 5, 1, &[true, false, false, false, true], 0.5);
            let trapezoid = [(-bw / 2.0, -c / 2.0), (bw / 2.0, -c / 2.0), (a / 2.0, c / 2.0), (-a / 2.0, c / 2.0)];
            b.append(
                extrude_polar(&convex_polar(&trapezoid, 96), 0.0, flange_t, flange_t + shell_h, 1),
                &Rigid3::identity(),
            );
            // The body behind the flange.
            let depth = uniform(rng, 6.0, 15.0) * mm;
            b.append(cuboid([a * 0.4, c * 0.45, depth / 2.0]), &pose([0.0, 0.0, -depth / 2.0], [0.0, 0.0, 0.0]));
            b
        }
        Family::DShaft => {
            let r = uniform(rng, 4.0, 15.0) * mm;
            let len = r * uniform(rng, 5.0, 12.0);
            let flat = r * uniform(rng, 0.6, 0.85);
            let flat_len = len * uniform(rng, 0.3, 0.6);
            let n = 96;
            let d_outline: Vec<f64> = (0..n)
                .map(|k| {
                    let c = (TAU * k as f64 / n as f64).cos();
                    if c > flat / r { flat / c } else { r }
                })
                .collect();
            let mut b = extrude_polar(&circle(n, r), 0.0, 0.0, len - flat_len, 1);
            b.append(extrude_polar(&d_outline, 0.0, len - flat_len, len, 1), &Rigid3::identity());
            b
        }
    }
}

/// Part number `seed`: the family cycles with the seed, dimensions are
/// drawn from it.
pub fn generate(seed: u64) -> ProceduralPart {
    let family = Family::ALL[(seed % Family::ALL.len() as u64) as usize];
    generate_family(family, seed)
}

/// A part of a given family.
pub fn generate_family(family: Family, seed: u64) -> ProceduralPart {
    let mut rng = SplitMix64::new(seed.wrapping_mul(0x9E37_79B9_7F4A_7C15) ^ 0x5107);
    let b = build(family, &mut rng);
    // Centre the part on its bounding box (the model frame of a CAD export
    // is arbitrary; centring keeps the origin inside the part).
    let mut part = b.finish(family, seed);
    let c = part.mesh.aabb().center();
    let to_centre = Rigid3::translation(-c.x, -c.y, -c.z);
    part.mesh = part.mesh.transformed(&to_centre);
    for piece in &mut part.convex_pieces {
        for p in piece.iter_mut() {
            *p = to_centre * *p;
        }
    }
    part
}

#[cfg(test)]
mod tests {
    use super::*;
    use zerobp_core::geometry::mesh::SizeLimits;

    #[test]
    fn every_family_makes_valid_plausible_parts() {
        for seed in 0..200 {
            let p = generate(seed);
            assert!(p.mesh.check_size(SizeLimits::default()).is_ok(), "{:?} {seed}", p.family);
            let d = p.mesh.diameter();
            assert!((0.005..0.3).contains(&d), "{:?} {seed}: {d}", p.family);
            assert!(!p.convex_pieces.is_empty());
            // The pieces cover the part: their bounding box contains the mesh's.
            let all: Vec<Point3<f64>> = p.convex_pieces.iter().flatten().copied().collect();
            let pb = zerobp_core::geometry::mesh::Aabb::of(&all).expect("pieces");
            let mb = p.mesh.aabb();
            assert!((pb.min - mb.min).max() < 1e-9 && (mb.max - pb.max).max() < 1e-9, "{:?} {seed}", p.family);
        }
    }

    /// The signed volume of a closed mesh (divergence theorem): positive
    /// when it is wound outward.
    fn volume(mesh: &TriMesh) -> f64 {
        let v = mesh.vertices();
        mesh.triangles()
            .iter()
            .map(|t| v[t[0] as usize].coords.dot(&v[t[1] as usize].coords.cross(&v[t[2] as usize].coords)) / 6.0)
            .sum()
    }

    #[test]
    fn closed_surfaces_have_outward_normals() {
        for seed in 0..50 {
            let p = generate(seed);
            let vol = volume(&p.mesh);
            assert!(vol > 0.0, "{:?} seed {seed}: volume {vol}", p.family);
        }
    }

    #[test]
    fn held_out_families_make_valid_closed_parts_and_training_never_draws_them() {
        for family in Family::HELD_OUT {
            assert!(!Family::ALL.contains(&family), "{family:?} is held out of training");
            for seed in 0..40 {
                let p = generate_family(family, seed);
                assert!(p.mesh.check_size(SizeLimits::default()).is_ok(), "{family:?} {seed}");
                let d = p.mesh.diameter();
                assert!((0.01..0.3).contains(&d), "{family:?} {seed}: {d}");
                let all: Vec<Point3<f64>> = p.convex_pieces.iter().flatten().copied().collect();
                let pb = zerobp_core::geometry::mesh::Aabb::of(&all).expect("pieces");
                let mb = p.mesh.aabb();
                assert!((pb.min - mb.min).max() < 1e-9 && (mb.max - pb.max).max() < 1e-9, "{family:?} {seed}");
                let vol = volume(&p.mesh);
                assert!(vol > 0.0, "{family:?} seed {seed}: volume {vol}");
            }
        }
        for seed in 0..1000 {
            assert!(!Family::HELD_OUT.contains(&generate(seed).family));
        }
    }

    #[test]
    fn a_cuboid_is_closed_and_outward() {
        let b = cuboid([0.01, 0.02, 0.03]).finish(Family::Zigzag, 0);
        let vol = volume(&b.mesh);
        assert!((vol - 0.02 * 0.04 * 0.06).abs() < 1e-12, "{vol}");
    }

    #[test]
    fn a_convex_polygon_outline_follows_its_edges() {
        let square = [(-1.0, -1.0), (1.0, -1.0), (1.0, 1.0), (-1.0, 1.0)];
        let r = convex_polar(&square, 8);
        assert!((r[0] - 1.0).abs() < 1e-12 && (r[1] - 2f64.sqrt()).abs() < 1e-12 && (r[2] - 1.0).abs() < 1e-12);
    }

    #[test]
    fn deterministic_and_distinct() {
        let a = generate(17);
        assert_eq!(a.mesh, generate(17).mesh);
        assert_ne!(generate(17).mesh, generate(27).mesh, "same family, other dimensions");
    }
}
