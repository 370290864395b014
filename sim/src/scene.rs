//! One synthetic bin image: pile → camera → render → sensor → ground truth.

use nalgebra::{UnitQuaternion, Vector3};
use serde::{Deserialize, Serialize};
use thiserror::Error;
use zerobp_calibration::Intrinsics;
use zerobp_core::geometry::mesh::TriMesh;
use zerobp_core::geometry::transform::Rigid3;
use zerobp_core::rng::SplitMix64;

use crate::noise::{SensorDepth, SensorNoise, apply_sensor, intensity_image};
use crate::physics::{BinSpec, LivePile, PartCollider, PhysicsError, PileParams, drop_pile};
use crate::procedural::ProceduralPart;
use crate::render::{Camera, RenderMesh, camera_above, render};

/// Why a scene could not be made.
#[derive(Debug, Error, Clone, PartialEq)]
pub enum SimError {
    #[error(transparent)]
    Physics(#[from] PhysicsError),
    #[error("the part mesh cannot be indexed for rendering")]
    Render,
    #[error("count range {min}..={max} is empty or zero")]
    BadCount { min: usize, max: usize },
}

/// A part ready for simulation: mesh, render BVH and collision shape.
#[derive(Debug)]
pub struct SimPart {
    pub mesh: TriMesh,
    pub diameter_m: f64,
    render: RenderMesh,
    collider: PartCollider,
}

impl SimPart {
    /// From a procedural part (its own convex pieces collide).
    pub fn from_procedural(part: &ProceduralPart) -> Result<Self, SimError> {
        Self::new(part.mesh.clone(), PartCollider::from_pieces(&part.convex_pieces)?)
    }

    /// From a CAD mesh (V-HACD convex decomposition at `resolution`).
    pub fn from_cad(mesh: &TriMesh, resolution: u32) -> Result<Self, SimError> {
        Self::new(mesh.clone(), PartCollider::from_mesh(mesh, resolution)?)
    }

    fn new(mesh: TriMesh, collider: PartCollider) -> Result<Self, SimError> {
        let render = RenderMesh::new(&mesh).ok_or(SimError::Render)?;
        Ok(Self { diameter_m: mesh.diameter(), mesh, render, collider })
    }

    pub fn collider_pieces(&self) -> usize {
        self.collider.pieces()
    }
}

/// Settings of scene synthesis.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct SceneConfig {
    pub intrinsics: Intrinsics,
    /// `None`: sized for the part and the largest count.
    pub bin: Option<BinSpec>,
    pub count_min: usize,
    pub count_max: usize,
    pub noise: SensorNoise,
    /// Random tilt of the camera, degrees (uniform in ±).
    pub camera_jitter_deg: f64,
    /// Random shift of the camera, metres (uniform in ±, each axis).
    pub camera_jitter_m: f64,
    /// How far the camera stands back: 1 frames the bin's outer rim
    /// exactly, more shows the table around it (the camera higher up).
    #[serde(default = "default_camera_margin")]
    pub camera_margin: f64,
    pub intensity: bool,
    pub threads: usize,
    pub pile: PileParams,
}

impl Default for SceneConfig {
    /// ROBI's Ensenso N35 resolution and focal length (1280×1024,
    /// f = 1083 px) with the principal point at the image centre.
    fn default() -> Self {
        Self {
            intrinsics: Intrinsics { width: 1280, height: 1024, fx: 1083.097, fy: 1083.097, cx: 640.0, cy: 512.0 },
            bin: None,
            count_min: 5,
            count_max: 20,
            noise: SensorNoise::default(),
            camera_jitter_deg: 2.0,
            camera_jitter_m: 0.005,
            camera_margin: default_camera_margin(),
            intensity: true,
            threads: 2,
            pile: PileParams::default(),
        }
    }
}

fn default_camera_margin() -> f64 {
    1.05
}

/// Ground truth of one instance.
#[derive(Debug, Clone, PartialEq)]
pub struct InstanceTruth {
    pub camera_from_model: Rigid3,
    /// Visible pixels, width×height, 0 or 255.
    pub mask_visib: Vec<u8>,
    pub px_count_all: u64,
    pub px_count_visib: u64,
    pub px_count_valid: u64,
    pub bbox_obj: [i32; 4],
    pub bbox_visib: [i32; 4],
    pub visib_fract: f64,
}

/// One synthetic image with its ground truth.
#[derive(Debug, Clone)]
pub struct SceneOutput {
    pub intrinsics: Intrinsics,
    pub camera_from_bin: Rigid3,
    pub bin: BinSpec,
    pub depth: SensorDepth,
    pub gray: Option<Vec<u8>>,
    pub instances: Vec<InstanceTruth>,
    /// Physics steps until rest, and whether everything came to rest.
    pub physics_steps: usize,
    pub settled: bool,
}

fn bbox_of(mask: &[u8], w: u32) -> [i32; 4] {
    let (mut u0, mut v0, mut u1, mut v1) = (u32::MAX, u32::MAX, 0, 0);
    for (i, &m) in mask.iter().enumerate() {
        if m > 0 {
            let (u, v) = (i as u32 % w, i as u32 / w);
            u0 = u0.min(u);
            v0 = v0.min(v);
            u1 = u1.max(u);
            v1 = v1.max(v);
        }
    }
    if u0 == u32::MAX { [-1, -1, 0, 0] } else { [u0 as i32, v0 as i32, (u1 - u0 + 1) as i32, (v1 - v0 + 1) as i32] }
}

/// Synthesises image `seed` of `part`.
pub fn synth_scene(part: &SimPart, cfg: &SceneConfig, seed: u64) -> Result<SceneOutput, SimError> {
    let (count, bin, camera_from_bin) = draw_scene(part, cfg, seed)?;
    let pile = drop_pile(&part.collider, part.diameter_m, &bin, &PileParams { count, seed, ..cfg.pile })?;
    Ok(render_scene(part, cfg, &bin, camera_from_bin, &pile.bin_from_model, seed, (pile.steps, pile.settled)))
}

/// What a seed decides before the pile falls: the part count, the bin and
/// the camera, jittered about its nominal pose above the bin.
fn draw_scene(part: &SimPart, cfg: &SceneConfig, seed: u64) -> Result<(usize, BinSpec, Rigid3), SimError> {
    if cfg.count_min == 0 || cfg.count_min > cfg.count_max {
        return Err(SimError::BadCount { min: cfg.count_min, max: cfg.count_max });
    }
    let mut rng = SplitMix64::new(seed ^ 0x5ce7e);
    let count = cfg.count_min + rng.below(cfg.count_max - cfg.count_min + 1);
    let bin = cfg.bin.unwrap_or_else(|| BinSpec::for_parts(part.diameter_m, cfg.count_max));
    let nominal = camera_above(&bin, cfg.intrinsics, cfg.camera_margin);
    let mut jitter = || 2.0 * rng.next_f64() - 1.0;
    let tilt = UnitQuaternion::from_euler_angles(
        jitter() * cfg.camera_jitter_deg.to_radians(),
        jitter() * cfg.camera_jitter_deg.to_radians(),
        jitter() * cfg.camera_jitter_deg.to_radians(),
    );
    let shift = Vector3::new(jitter(), jitter(), jitter()) * cfg.camera_jitter_m;
    Ok((count, bin, Rigid3::from_parts(shift.into(), tilt) * nominal))
}

/// Renders the parts at `bin_from_model` in `bin` from `camera_from_bin`,
/// applies the sensor model (noise seeded by `seed`) and derives the ground
/// truth; `physics`: the pile's steps and whether it came to rest.
fn render_scene(
    part: &SimPart,
    cfg: &SceneConfig,
    bin: &BinSpec,
    camera_from_bin: Rigid3,
    bin_from_model: &[Rigid3],
    seed: u64,
    physics: (usize, bool),
) -> SceneOutput {
    let camera = Camera { intrinsics: cfg.intrinsics, camera_from_bin };
    let frame = render(&part.render, bin_from_model, bin, &camera, cfg.threads);
    let depth = apply_sensor(&frame, &cfg.noise, seed ^ 0xde97);
    let gray = cfg.intensity.then(|| intensity_image(&frame, seed));
    let w = frame.width;
    let instances = bin_from_model
        .iter()
        .enumerate()
        .map(|(i, b_from_m)| {
            let mask: Vec<u8> = frame.owner.iter().map(|&o| if o == i as u32 { 255 } else { 0 }).collect();
            let px_visib = mask.iter().filter(|&&m| m > 0).count() as u64;
            let px_valid = mask.iter().zip(&depth.depth).filter(|&(&m, &d)| m > 0 && d > 0).count() as u64;
            let px_all = frame.px_count_all[i];
            InstanceTruth {
                camera_from_model: camera_from_bin * b_from_m,
                bbox_visib: bbox_of(&mask, w),
                mask_visib: mask,
                px_count_all: px_all,
                px_count_visib: px_visib,
                px_count_valid: px_valid,
                bbox_obj: frame.bbox_all[i],
                visib_fract: if px_all == 0 { 0.0 } else { px_visib as f64 / px_all as f64 },
            }
        })
        .collect();
    SceneOutput {
        intrinsics: cfg.intrinsics,
        camera_from_bin,
        bin: *bin,
        depth,
        gray,
        instances,
        physics_steps: physics.0,
        settled: physics.1,
    }
}

/// A bin that lives on between captures, for the closed-loop cell: one
/// pile under one fixed camera. Each capture renders the pile as it lies
/// now (new sensor noise each time); a good pick takes its part out and the
/// rest settle again before the next capture.
#[derive(Debug)]
pub struct LiveBin {
    part: SimPart,
    cfg: SceneConfig,
    bin: BinSpec,
    camera_from_bin: Rigid3,
    pile: LivePile,
    /// Physics of the last drop or settle: steps, at rest.
    physics: (usize, bool),
}

impl LiveBin {
    /// Drops a pile of `part` as [`synth_scene`] would for `seed` (count,
    /// bin, camera jitter), and keeps it ([`LiveBin::into_part`] gives the
    /// part back for the next bin).
    pub fn new(part: SimPart, cfg: &SceneConfig, seed: u64) -> Result<Self, SimError> {
        let (count, bin, camera_from_bin) = draw_scene(&part, cfg, seed)?;
        let (pile, steps, settled) =
            LivePile::drop(&part.collider, part.diameter_m, &bin, &PileParams { count, seed, ..cfg.pile })?;
        Ok(Self { part, cfg: *cfg, bin, camera_from_bin, pile, physics: (steps, settled) })
    }

    /// Renders the bin as it is now, with sensor noise seeded by `seed`;
    /// the instances' order is that of the returned part indices.
    pub fn capture(&mut self, seed: u64) -> (SceneOutput, Vec<usize>) {
        let parts = self.pile.parts();
        let ids: Vec<usize> = parts.iter().map(|(k, _)| *k).collect();
        let poses: Vec<Rigid3> = parts.iter().map(|(_, p)| *p).collect();
        let out = render_scene(&self.part, &self.cfg, &self.bin, self.camera_from_bin, &poses, seed, self.physics);
        (out, ids)
    }

    /// Parts still in the bin.
    pub fn parts_left(&mut self) -> usize {
        self.pile.parts().len()
    }

    /// A good pick: part `k` leaves the bin and the rest settle.
    pub fn pick(&mut self, k: usize) -> bool {
        let removed = self.pile.remove(k);
        if removed {
            self.physics = self.pile.settle();
        }
        removed
    }

    /// The part, for the next bin.
    pub fn into_part(self) -> SimPart {
        self.part
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::procedural::{Family, generate_family};

    fn small() -> SceneConfig {
        SceneConfig {
            intrinsics: Intrinsics { width: 320, height: 256, fx: 270.0, fy: 270.0, cx: 160.0, cy: 128.0 },
            count_min: 6,
            count_max: 10,
            ..SceneConfig::default()
        }
    }

    #[test]
    fn ground_truth_is_consistent_with_the_depth() {
        let part = SimPart::from_procedural(&generate_family(Family::Bushing, 4)).expect("part");
        let out = synth_scene(&part, &small(), 11).expect("scene");
        assert!((6..=10).contains(&out.instances.len()));
        let k = out.intrinsics;
        let mut checked = 0;
        for inst in &out.instances {
            assert!(inst.px_count_visib <= inst.px_count_all);
            assert!(inst.px_count_valid <= inst.px_count_visib);
            assert!((0.0..=1.0).contains(&inst.visib_fract));
            // Each valid visible pixel back-projects to the model surface.
            let model_from_camera = inst.camera_from_model.inverse();
            let samples = part.mesh.sample_surface(20_000, 1).points;
            let tree = zerobp_core::geometry::spatial::KdTree3::new(&samples);
            for (i, _) in inst.mask_visib.iter().enumerate().filter(|(_, m)| **m > 0).step_by(7).take(40) {
                let d = out.depth.depth[i];
                if d == 0 {
                    continue;
                }
                let z = d as f64 * out.depth.depth_scale_mm / 1000.0;
                let p = k.back_project((i as u32 % k.width) as f64, (i as u32 / k.width) as f64, z);
                let nearest = tree.nearest(&(model_from_camera * p)).expect("samples").distance;
                // Noise (< 1 mm), flying pixels at edges and sample spacing.
                if nearest < 0.003 {
                    checked += 1;
                }
            }
        }
        assert!(checked > 50, "only {checked} pixels landed on their model");
    }

    #[test]
    fn a_live_bin_loses_the_picked_part_and_the_rest_settle() {
        let part = SimPart::from_procedural(&generate_family(Family::Bushing, 4)).expect("part");
        let cfg = small();
        let first = synth_scene(&part, &cfg, 11).expect("scene");
        let mut live = LiveBin::new(part, &cfg, 11).expect("live bin");
        let (out, ids) = live.capture(11);
        // The same pile, camera and noise as the one-shot scene of the seed.
        assert_eq!(out.depth, first.depth);
        assert_eq!(out.camera_from_bin, first.camera_from_bin);
        let n = ids.len();
        assert!(n >= 6 && live.parts_left() == n);
        // Pick the highest part: it is gone, nothing else is.
        let top = (0..n)
            .max_by(|&a, &b| {
                let z = |i: usize| (out.camera_from_bin.inverse() * out.instances[i].camera_from_model).translation.z;
                z(a).total_cmp(&z(b))
            })
            .expect("parts");
        assert!(live.pick(ids[top]));
        assert!(!live.pick(ids[top]), "a part is picked once");
        let (after, ids2) = live.capture(12);
        assert_eq!(ids2.len(), n - 1);
        assert!(!ids2.contains(&ids[top]));
        assert_ne!(after.depth, out.depth);
        // The rest came to rest inside the bin.
        assert!(after.settled, "{}", after.physics_steps);
    }

    #[test]
    fn a_seed_gives_the_same_scene() {
        let part = SimPart::from_procedural(&generate_family(Family::Nut, 2)).expect("part");
        let a = synth_scene(&part, &small(), 5).expect("scene");
        let b = synth_scene(&part, &small(), 5).expect("scene");
        assert_eq!(a.depth, b.depth);
        assert_eq!(a.instances, b.instances);
        let c = synth_scene(&part, &small(), 6).expect("scene");
        assert_ne!(a.depth, c.depth);
    }
}
