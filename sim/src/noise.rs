//! A noise model of a structured-light depth sensor over bare metal.
//!
//! Textureless, reflective parts are what defeat depth cameras in a bin, and
//! a method trained or tuned on clean depth fails on real data. The model
//! applies, in this order: flying pixels at depth discontinuities (mixed
//! foreground/background returns), missing data at grazing incidence and on
//! specular spots of metal (the projector sits beside the camera, so the
//! mirror direction is the viewing direction), random speckle dropout,
//! axial Gaussian noise growing with z² (triangulation error), and
//! quantisation to the PNG's `depth_scale`. Every parameter is explicit so
//! tests can measure that the output has the statistics the model claims.

use serde::{Deserialize, Serialize};
use zerobp_core::rng::SplitMix64;

use crate::render::{ID_BIN, ID_NONE, RenderedFrame};

/// Parameters of the sensor model; lengths in millimetres, angles degrees.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct SensorNoise {
    /// Axial noise σ(z) = `sigma0_mm` + `sigma_k_mm_per_m2` · z², z in metres.
    pub sigma0_mm: f64,
    pub sigma_k_mm_per_m2: f64,
    /// Dropout probability ramps from 0 at this incidence angle…
    pub grazing_start_deg: f64,
    /// …to 1 at this one.
    pub grazing_end_deg: f64,
    /// Metal surfaces closer than this to facing the camera saturate…
    pub specular_deg: f64,
    /// …and are lost with this probability.
    pub specular_dropout: f64,
    /// A pixel whose 4-neighbour depth jumps by more than this is an edge…
    pub edge_jump_mm: f64,
    /// …and returns a mix of both depths with this probability.
    pub flying_pixel_prob: f64,
    /// Random isolated dropouts.
    pub speckle_dropout: f64,
    /// Depth PNG unit: value × depth_scale = mm.
    pub depth_scale_mm: f64,
}

impl Default for SensorNoise {
    /// Values in the range of an Ensenso-class stereo sensor at 0.5–1.5 m:
    /// σ ≈ 0.1–0.6 mm, dropout on steep flanks and bright spots.
    fn default() -> Self {
        Self {
            sigma0_mm: 0.05,
            sigma_k_mm_per_m2: 0.25,
            grazing_start_deg: 65.0,
            grazing_end_deg: 82.0,
            specular_deg: 5.0,
            specular_dropout: 0.5,
            edge_jump_mm: 5.0,
            flying_pixel_prob: 0.3,
            speckle_dropout: 0.002,
            depth_scale_mm: 0.1,
        }
    }
}

impl SensorNoise {
    /// No noise at all, only quantisation (for tests and ablations).
    pub fn none(depth_scale_mm: f64) -> Self {
        Self {
            sigma0_mm: 0.0,
            sigma_k_mm_per_m2: 0.0,
            grazing_start_deg: 89.9,
            grazing_end_deg: 90.0,
            specular_deg: 0.0,
            specular_dropout: 0.0,
            edge_jump_mm: f64::INFINITY,
            flying_pixel_prob: 0.0,
            speckle_dropout: 0.0,
            depth_scale_mm,
        }
    }

    /// σ at depth `z_m`, mm.
    pub fn sigma_mm(&self, z_m: f64) -> f64 {
        self.sigma0_mm + self.sigma_k_mm_per_m2 * z_m * z_m
    }
}

/// The sensor's depth image: PNG values (× depth_scale = mm, 0 = missing).
#[derive(Debug, Clone, PartialEq)]
pub struct SensorDepth {
    pub depth: Vec<u16>,
    pub depth_scale_mm: f64,
}

/// Applies the sensor model to a rendered frame. Deterministic per `seed`;
/// parts (not the bin) count as metal.
pub fn apply_sensor(frame: &RenderedFrame, noise: &SensorNoise, seed: u64) -> SensorDepth {
    let (w, h) = (frame.width as usize, frame.height as usize);
    let max_units = u16::MAX as f64 - 1.0;
    let cos_start = noise.grazing_start_deg.to_radians().cos();
    let cos_end = noise.grazing_end_deg.to_radians().cos();
    let cos_spec = noise.specular_deg.to_radians().cos();
    let edge_m = noise.edge_jump_mm / 1000.0;
    let mut out = vec![0u16; w * h];
    for v in 0..h {
        // One stream per row: the result does not depend on evaluation order.
        let mut rng = SplitMix64::new(seed ^ (v as u64).wrapping_mul(0x9E37_79B9_7F4A_7C15));
        for u in 0..w {
            let i = v * w + u;
            let mut z = frame.depth_m[i] as f64;
            if z <= 0.0 || frame.owner[i] == ID_NONE {
                continue;
            }
            // Flying pixels: mix with the farthest 4-neighbour across an edge.
            let mut far = z;
            for (du, dv) in [(-1i64, 0i64), (1, 0), (0, -1), (0, 1)] {
                let (x, y) = (u as i64 + du, v as i64 + dv);
                if x >= 0 && y >= 0 && (x as usize) < w && (y as usize) < h {
                    let zn = frame.depth_m[y as usize * w + x as usize] as f64;
                    if zn > far {
                        far = zn;
                    }
                }
            }
            if far - z > edge_m && rng.next_f64() < noise.flying_pixel_prob {
                let t = rng.next_f64();
                z = z * (1.0 - t) + far * t;
            }
            let c = frame.cos_incidence[i] as f64;
            let grazing = if c >= cos_start {
                0.0
            } else if c <= cos_end {
                1.0
            } else {
                (cos_start - c) / (cos_start - cos_end)
            };
            if rng.next_f64() < grazing {
                continue;
            }
            let metal = frame.owner[i] != ID_BIN;
            if metal && c >= cos_spec && rng.next_f64() < noise.specular_dropout {
                continue;
            }
            if rng.next_f64() < noise.speckle_dropout {
                continue;
            }
            let z_mm = z * 1000.0 + noise.sigma_mm(z) * rng.normal();
            let units = (z_mm / noise.depth_scale_mm).round();
            if units >= 1.0 && units <= max_units {
                out[i] = units as u16;
            }
        }
    }
    SensorDepth { depth: out, depth_scale_mm: noise.depth_scale_mm }
}

/// An 8-bit intensity image of the scene lit from the camera: Lambertian
/// shading with a specular highlight on metal, plus sensor noise.
pub fn intensity_image(frame: &RenderedFrame, seed: u64) -> Vec<u8> {
    let mut rng = SplitMix64::new(seed ^ 0x6a7);
    frame
        .owner
        .iter()
        .zip(&frame.cos_incidence)
        .map(|(&o, &c)| {
            let c = c as f64;
            let value = match o {
                ID_NONE => 0.0,
                ID_BIN => 40.0 + 90.0 * c,
                _ => 30.0 + 140.0 * c + 255.0 * c.powi(60),
            };
            (value + 3.0 * rng.normal()).clamp(0.0, 255.0) as u8
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    fn flat(z: f32, w: u32, h: u32, owner: u32, cos: f32) -> RenderedFrame {
        let n = (w * h) as usize;
        RenderedFrame {
            width: w,
            height: h,
            depth_m: vec![z; n],
            owner: vec![owner; n],
            cos_incidence: vec![cos; n],
            px_count_all: vec![],
            bbox_all: vec![],
        }
    }

    #[test]
    fn axial_noise_has_the_modelled_sigma() {
        // depth_scale 0.01 mm (quantisation σ 0.003 mm) limits z to 655 mm.
        for z in [0.3f32, 0.5, 0.65] {
            let noise = SensorNoise { depth_scale_mm: 0.01, ..SensorNoise::default() };
            let frame = flat(z, 200, 200, ID_BIN, 1.0);
            let d = apply_sensor(&frame, &noise, 7);
            let vals: Vec<f64> = d.depth.iter().filter(|&&v| v > 0).map(|&v| v as f64 * 0.01).collect();
            let mean = vals.iter().sum::<f64>() / vals.len() as f64;
            let sd = (vals.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / vals.len() as f64).sqrt();
            let want = noise.sigma_mm(z as f64);
            assert!((mean - z as f64 * 1000.0).abs() < 0.05, "bias at {z}: {mean}");
            assert!((sd / want - 1.0).abs() < 0.05, "σ at {z} m: measured {sd:.4} mm, model {want:.4} mm");
            // Speckle dropout only (the bin is not metal, incidence is normal).
            let lost = 1.0 - vals.len() as f64 / 40_000.0;
            assert!((lost - noise.speckle_dropout).abs() < 0.002, "dropout {lost}");
        }
    }

    #[test]
    fn grazing_and_specular_dropout_rates() {
        let noise = SensorNoise::default();
        let count_valid =
            |f: &RenderedFrame| apply_sensor(f, &noise, 3).depth.iter().filter(|&&v| v > 0).count() as f64 / 40_000.0;
        // Halfway through the grazing ramp: about half lost.
        let mid = ((noise.grazing_start_deg + noise.grazing_end_deg) / 2.0).to_radians().cos() as f32;
        let kept = count_valid(&flat(0.8, 200, 200, 0, mid));
        assert!((kept - 0.5 * (1.0 - noise.speckle_dropout)).abs() < 0.02, "{kept}");
        assert_eq!(count_valid(&flat(0.8, 200, 200, 0, 0.05)), 0.0, "beyond the ramp: nothing");
        // Metal facing the camera: specular dropout.
        let kept = count_valid(&flat(0.8, 200, 200, 0, 1.0));
        assert!((kept - (1.0 - noise.specular_dropout) * (1.0 - noise.speckle_dropout)).abs() < 0.02, "{kept}");
    }

    #[test]
    fn quantisation_and_no_noise() {
        let noise = SensorNoise::none(0.1);
        let d = apply_sensor(&flat(0.81234, 10, 10, ID_BIN, 1.0), &noise, 1);
        assert!(d.depth.iter().all(|&v| v == 8123));
    }

    #[test]
    fn flying_pixels_appear_only_at_edges() {
        let mut f = flat(0.8, 100, 100, ID_BIN, 1.0);
        for v in 0..100 {
            for u in 50..100 {
                f.depth_m[v * 100 + u] = 0.7; // a step 10 cm nearer
                f.owner[v * 100 + u] = 0;
            }
        }
        let noise = SensorNoise {
            flying_pixel_prob: 1.0,
            sigma0_mm: 0.0,
            sigma_k_mm_per_m2: 0.0,
            specular_dropout: 0.0,
            speckle_dropout: 0.0,
            ..SensorNoise::default()
        };
        let d = apply_sensor(&f, &noise, 5);
        for v in 0..100 {
            for u in 0..100 {
                let mm = d.depth[v * 100 + u] as f64 * 0.1;
                if u == 50 {
                    assert!((700.0..=800.0).contains(&mm), "edge pixel {mm}");
                } else {
                    let want = if u > 50 { 700.0 } else { 800.0 };
                    assert!((mm - want).abs() < 0.11, "({u},{v}): {mm}");
                }
            }
        }
    }
}
