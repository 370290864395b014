//! `zerobp synth`: writes a BOP-format dataset of synthetic bin-picking
//! scenes, for training (procedural parts) or for measuring (CAD parts,
//! including the development suite of the shared parts).

use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::{Context, Result, bail};
use clap::{Args, ValueEnum};
use serde::Serialize;
use zerobp_bop::dataset::{CameraParams, FrameData, GtInfo, GtPose, ModelInfo, SceneWriter};
use zerobp_cad::load::{Units, load_mesh};
use zerobp_cad::store::{PrepareParams, prepare_body};
use zerobp_calibration::Intrinsics;
use zerobp_core::geometry::mesh::TriMesh;
use zerobp_core::geometry::transform::to_bop;
use zerobp_sim::noise::SensorNoise;
use zerobp_sim::physics::BinSpec;
use zerobp_sim::procedural::{Family, generate, generate_family};
use zerobp_sim::scene::{SceneConfig, SimPart, synth_scene};

/// Predefined datasets defined in the repository.
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum Suite {
    /// The development benchmark: every shared part (../shared/data/parts),
    /// 4 images each at 1280×1024, 8–16 parts per bin, seed 2026.
    Dev,
    /// The validation benchmark, which decides nothing: 15 procedural parts
    /// of the five families held out of training (3 of each), 4 images
    /// each, seed 7331, every part under one of five conditions that the
    /// dev suite does not have (a nearly empty bin, a nearly full one, the
    /// camera higher up with the table in view and tilted 5°, a noisier
    /// sensor over a shallow thick-walled bin, a deep thin-walled bin).
    Val,
}

/// The validation suite's conditions, one per part.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
enum Condition {
    /// 2–5 parts in a bin sized for 12.
    NearlyEmpty,
    /// 14–20 parts in a bin sized for 10: piled deep, up to the rim.
    NearlyFull,
    /// Camera 1.5× the distance that frames the rim (table in view),
    /// tilted up to ±5°, 6–14 parts.
    HighTilted,
    /// Sensor noise doubled, 3× the speckle and specular dropout, over a
    /// bin 0.9 part diameters deep with 30 mm walls, 6–12 parts.
    NoisyShallow,
    /// A bin 2.2 part diameters deep with 4 mm walls (sized for 10),
    /// tilted up to ±4°, 10–18 parts.
    DeepThin,
}

impl Condition {
    const ALL: [Condition; 5] = [
        Condition::NearlyEmpty,
        Condition::NearlyFull,
        Condition::HighTilted,
        Condition::NoisyShallow,
        Condition::DeepThin,
    ];

    /// `base` changed to this condition for a part of diameter `d` (m).
    fn apply(self, base: &SceneConfig, d: f64) -> SceneConfig {
        let mut c = *base;
        let sized = |count: usize| BinSpec::for_parts(d, count);
        match self {
            Condition::NearlyEmpty => {
                (c.count_min, c.count_max) = (2, 5);
                c.bin = Some(sized(12));
            }
            Condition::NearlyFull => {
                (c.count_min, c.count_max) = (14, 20);
                c.bin = Some(sized(10));
            }
            Condition::HighTilted => {
                (c.count_min, c.count_max) = (6, 14);
                c.camera_margin = 1.5;
                c.camera_jitter_deg = 5.0;
            }
            Condition::NoisyShallow => {
                (c.count_min, c.count_max) = (6, 12);
                let mut bin = sized(12);
                bin.inner_m[2] = (0.9 * d).max(0.03);
                bin.wall_m = 0.03;
                c.bin = Some(bin);
                let n = &mut c.noise;
                n.sigma0_mm *= 2.0;
                n.sigma_k_mm_per_m2 *= 2.0;
                n.speckle_dropout = (n.speckle_dropout * 3.0).min(0.5);
                n.specular_dropout = (n.specular_dropout * 3.0).min(0.9);
            }
            Condition::DeepThin => {
                (c.count_min, c.count_max) = (10, 18);
                let mut bin = sized(10);
                bin.inner_m[2] = (2.2 * d).clamp(0.06, 0.5);
                bin.wall_m = 0.004;
                c.bin = Some(bin);
                c.camera_jitter_deg = 4.0;
            }
        }
        c
    }
}

#[derive(Debug, Args)]
pub struct SynthArgs {
    /// Output dataset directory (BOP layout).
    #[arg(long)]
    out: PathBuf,
    /// A predefined suite; overrides the part, image and seed options.
    #[arg(long, value_enum)]
    suite: Option<Suite>,
    /// CAD part meshes (one scene each, obj_id = position, from 1).
    #[arg(long = "part")]
    parts: Vec<PathBuf>,
    /// Unit of the part meshes.
    #[arg(long, default_value = "mm")]
    units: Units,
    /// Number of procedural training parts to add after the CAD parts.
    #[arg(long, default_value_t = 0)]
    procedural: u64,
    /// Seed of the first procedural part (part k uses seed start + k).
    #[arg(long, default_value_t = 0)]
    procedural_start: u64,
    /// Images (piles) per part.
    #[arg(long, default_value_t = 4)]
    images: u32,
    /// Parts per bin, as MIN..MAX or N.
    #[arg(long, default_value = "5..20")]
    count: String,
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// BOP split folder.
    #[arg(long, default_value = "test")]
    split: String,
    #[arg(long, default_value_t = 1280)]
    width: u32,
    #[arg(long, default_value_t = 1024)]
    height: u32,
    /// Focal length in pixels (fx = fy).
    #[arg(long, default_value_t = 1083.097)]
    focal: f64,
    /// Principal point x in pixels [default: the image centre].
    #[arg(long)]
    cx: Option<f64>,
    /// Principal point y in pixels [default: the image centre].
    #[arg(long)]
    cy: Option<f64>,
    /// Inner size of the bin as LENGTH,WIDTH,HEIGHT in mm [default: sized
    /// for the part and the largest count].
    #[arg(long, value_delimiter = ',')]
    bin_inner_mm: Option<Vec<f64>>,
    /// Wall thickness of the bin, mm.
    #[arg(long, default_value_t = 10.0)]
    bin_wall_mm: f64,
    /// Random camera tilt, degrees (±), per image.
    #[arg(long, default_value_t = 2.0)]
    camera_jitter_deg: f64,
    /// Depth PNG unit in mm.
    #[arg(long, default_value_t = 0.1)]
    depth_scale: f64,
    /// Render ideal depth (quantisation only).
    #[arg(long)]
    no_noise: bool,
    /// Skip the grayscale intensity image.
    #[arg(long)]
    no_gray: bool,
    /// V-HACD resolution for CAD parts' collision shapes.
    #[arg(long, default_value_t = 32)]
    vhacd_resolution: u32,
    #[arg(long, default_value_t = 2)]
    threads: usize,
}

fn parse_count(s: &str) -> Result<(usize, usize)> {
    let (a, b) = match s.split_once("..") {
        Some((a, b)) => (a.trim(), b.trim().trim_start_matches('=')),
        None => (s.trim(), s.trim()),
    };
    let (a, b): (usize, usize) = (a.parse().context("--count")?, b.parse().context("--count")?);
    if a == 0 || a > b || b > 200 {
        bail!("--count must be N or MIN..MAX with 1 ≤ MIN ≤ MAX ≤ 200, got '{s}'");
    }
    Ok((a, b))
}

struct Part {
    name: String,
    /// The scene settings of this part's images.
    cfg: SceneConfig,
    condition: Option<Condition>,
    mesh: TriMesh,
    sim: SimPart,
    info: ModelInfo,
}

#[derive(Serialize)]
struct SynthRecord<'a> {
    producer: String,
    parts: Vec<(u32, &'a str)>,
    images_per_part: u32,
    count: (usize, usize),
    seed: u64,
    config: &'a SceneConfig,
    /// Per part where a suite varies the scene (obj_id, condition, settings).
    #[serde(skip_serializing_if = "Vec::is_empty")]
    conditions: Vec<(u32, Condition, &'a SceneConfig)>,
}

pub fn run(a: &SynthArgs) -> Result<()> {
    let (mut parts_in, mut images, mut count, mut seed) = (a.parts.clone(), a.images, parse_count(&a.count)?, a.seed);
    let mut held_out: Vec<(Family, u64, Condition)> = Vec::new();
    match a.suite {
        Some(Suite::Dev) => {
            parts_in = crate::paths::shared_parts(&crate::paths::default_parts_dir())
                .context("the dev suite needs the shared parts")?;
            images = 4;
            count = (8, 16);
            seed = 2026;
        }
        Some(Suite::Val) => {
            parts_in.clear();
            images = 4;
            count = (2, 20); // the conditions' range; each part has its own
            seed = 7331;
            // Three parts of each held-out family; each family meets three
            // of the five conditions, each condition three families.
            for (f, family) in Family::HELD_OUT.into_iter().enumerate() {
                for k in 0..3 {
                    held_out.push((family, 7331 + 10 * f as u64 + k as u64, Condition::ALL[(f + k) % 5]));
                }
            }
        }
        None => {}
    }
    if parts_in.is_empty() && a.procedural == 0 && held_out.is_empty() {
        bail!("nothing to synthesise: give --part MESH, --procedural N, --suite dev or --suite val");
    }
    if images == 0 {
        bail!("--images must be at least 1");
    }
    let k = Intrinsics::try_new(
        a.width,
        a.height,
        a.focal,
        a.focal,
        a.cx.unwrap_or(a.width as f64 / 2.0),
        a.cy.unwrap_or(a.height as f64 / 2.0),
    )?;
    let bin = match &a.bin_inner_mm {
        Some(v) => {
            if v.len() != 3
                || v.iter().any(|x| !(x.is_finite() && *x > 0.0))
                || !(a.bin_wall_mm.is_finite() && a.bin_wall_mm > 0.0)
            {
                bail!("--bin-inner-mm needs three positive lengths and --bin-wall-mm a positive thickness");
            }
            Some(BinSpec {
                inner_m: [v[0] / 1000.0, v[1] / 1000.0, v[2] / 1000.0],
                wall_m: a.bin_wall_mm / 1000.0,
                floor_m: 0.02,
            })
        }
        None => None,
    };
    if !(0.0..=20.0).contains(&a.camera_jitter_deg) {
        bail!("--camera-jitter-deg must be in [0, 20], got {}", a.camera_jitter_deg);
    }
    if !(a.depth_scale > 0.0 && a.depth_scale <= 10.0) {
        bail!("--depth-scale must be in (0, 10] mm, got {}", a.depth_scale);
    }
    let noise = if a.no_noise {
        SensorNoise::none(a.depth_scale)
    } else {
        SensorNoise { depth_scale_mm: a.depth_scale, ..SensorNoise::default() }
    };
    let cfg = SceneConfig {
        intrinsics: k,
        bin,
        camera_jitter_deg: a.camera_jitter_deg,
        count_min: count.0,
        count_max: count.1,
        noise,
        intensity: !a.no_gray,
        threads: a.threads.max(1),
        ..SceneConfig::default()
    };

    // Parts: load or generate, prepare (symmetries for models_info), collide.
    let params = PrepareParams::default();
    let mut parts: Vec<Part> = Vec::new();
    for path in &parts_in {
        let t = Instant::now();
        let mesh = load_mesh(path, a.units)?.mesh;
        let body = prepare_body(&mesh, &params).with_context(|| format!("preparing {}", path.display()))?;
        let sim = SimPart::from_cad(&mesh, a.vhacd_resolution)
            .with_context(|| format!("collision shape of {}", path.display()))?;
        eprintln!(
            "part {}: {} ({} convex pieces, {:.2} s)",
            parts.len() + 1,
            path.display(),
            sim.collider_pieces(),
            t.elapsed().as_secs_f64()
        );
        let name = zerobp_cad::store::default_name(path);
        parts.push(Part { name, info: ModelInfo::from_prepared(&body), mesh, sim, cfg, condition: None });
    }
    let procedural = (a.procedural_start..a.procedural_start + a.procedural).map(|s| (generate(s), None));
    let held_out = held_out.iter().map(|&(f, s, c)| (generate_family(f, s), Some(c)));
    for (p, condition) in procedural.chain(held_out) {
        let s = p.seed;
        let body = prepare_body(&p.mesh, &params).with_context(|| format!("preparing procedural part {s}"))?;
        let sim = SimPart::from_procedural(&p)?;
        let part_cfg = condition.map_or(cfg, |c| c.apply(&cfg, sim.diameter_m));
        parts.push(Part {
            name: format!("procedural-{s}-{:?}", p.family).to_lowercase(),
            info: ModelInfo::from_prepared(&body),
            mesh: p.mesh,
            sim,
            cfg: part_cfg,
            condition,
        });
    }

    std::fs::create_dir_all(&a.out).with_context(|| format!("cannot create {}", a.out.display()))?;
    let models: Vec<(u32, &TriMesh, ModelInfo)> =
        parts.iter().enumerate().map(|(i, p)| (i as u32 + 1, &p.mesh, p.info.clone())).collect();
    zerobp_bop::dataset::write_models(&a.out, &models)?;
    write_json(
        &a.out.join("camera.json"),
        &serde_json::json!({
            "cx": k.cx, "cy": k.cy, "fx": k.fx, "fy": k.fy, "width": k.width, "height": k.height, "depth_scale": a.depth_scale,
        }),
    )?;
    let record = SynthRecord {
        producer: format!("zerobp {}", env!("CARGO_PKG_VERSION")),
        parts: parts.iter().enumerate().map(|(i, p)| (i as u32 + 1, p.name.as_str())).collect(),
        images_per_part: images,
        count,
        seed,
        config: &cfg,
        conditions: parts
            .iter()
            .enumerate()
            .filter_map(|(i, p)| p.condition.map(|c| (i as u32 + 1, c, &p.cfg)))
            .collect(),
    };
    write_json(&a.out.join("zerobp_synth.json"), &record)?;

    let total = parts.len() as u32 * images;
    let started = Instant::now();
    let mut done = 0u32;
    for (i, part) in parts.iter().enumerate() {
        let obj_id = i as u32 + 1;
        let mut writer = SceneWriter::create(&a.out, &a.split, obj_id)?;
        let mut bin = None;
        for im_id in 0..images {
            let t = Instant::now();
            let image_seed =
                seed ^ (obj_id as u64).wrapping_mul(0x1000_0000_01b3) ^ (im_id as u64).wrapping_mul(0x9E37_79B9);
            let out = synth_scene(&part.sim, &part.cfg, image_seed)
                .with_context(|| format!("scene of part {obj_id}, image {im_id}"))?;
            bin.get_or_insert(out.bin);
            let (r, t_mm) = to_bop(&out.camera_from_bin);
            let frame = FrameData {
                im_id,
                width: k.width,
                height: k.height,
                depth: out.depth.depth,
                gray: out.gray,
                camera: CameraParams {
                    cam_k: k.cam_k(),
                    depth_scale: a.depth_scale,
                    cam_r_w2c: Some(r),
                    cam_t_w2c: Some(t_mm),
                },
                gt: out
                    .instances
                    .iter()
                    .map(|g| GtPose::from_camera_from_model(obj_id, &g.camera_from_model))
                    .collect(),
                gt_info: out
                    .instances
                    .iter()
                    .map(|g| GtInfo {
                        bbox_obj: g.bbox_obj,
                        bbox_visib: g.bbox_visib,
                        px_count_all: g.px_count_all,
                        px_count_valid: g.px_count_valid,
                        px_count_visib: g.px_count_visib,
                        visib_fract: g.visib_fract,
                    })
                    .collect(),
                masks_visib: out.instances.into_iter().map(|g| g.mask_visib).collect(),
            };
            let top = frame.gt_info.iter().filter(|g| g.visib_fract >= 0.5).count();
            let n = frame.gt.len();
            writer.write_frame(&frame)?;
            done += 1;
            let eta = started.elapsed().as_secs_f64() / done as f64 * (total - done) as f64;
            eprintln!(
                "[{done}/{total}] {}{} image {im_id}: {n} parts ({top} top-layer), {} physics steps{}, {:.2} s, eta {eta:.0} s",
                part.name,
                part.condition.map(|c| format!(" ({c:?})")).unwrap_or_default(),
                out.physics_steps,
                if out.settled { "" } else { " (not settled)" },
                t.elapsed().as_secs_f64()
            );
        }
        writer.finish()?;
        if let Some(b) = bin {
            let scene_bin = zerobp_bop::frames::SceneBin {
                inner_mm: b.inner_m.map(|v| v * 1000.0),
                wall_mm: b.wall_m * 1000.0,
                floor_mm: b.floor_m * 1000.0,
                frame: zerobp_bop::frames::SCENE_BIN_FRAME.into(),
            };
            zerobp_bop::frames::write_scene_bin(
                &zerobp_bop::frames::scene_bin_path(&a.out, &a.split, obj_id),
                &scene_bin,
            )?;
        }
    }
    eprintln!(
        "wrote {total} images of {} parts to {} in {:.1} s",
        parts.len(),
        a.out.display(),
        started.elapsed().as_secs_f64()
    );
    Ok(())
}

fn write_json(path: &Path, value: &impl Serialize) -> Result<()> {
    let text = serde_json::to_string_pretty(value)?;
    zerobp_cad::store::write_atomic(path, text.as_bytes()).with_context(|| format!("cannot write {}", path.display()))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn count_ranges() {
        assert_eq!(parse_count("5..20").expect("ok"), (5, 20));
        assert_eq!(parse_count("7").expect("ok"), (7, 7));
        assert_eq!(parse_count("3..=4").expect("ok"), (3, 4));
        assert!(parse_count("0..3").is_err());
        assert!(parse_count("9..3").is_err());
        assert!(parse_count("x").is_err());
    }
}
