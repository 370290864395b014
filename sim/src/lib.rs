//! # zerobp-sim: synthetic bins
//!
//! The key decision: synthetic data is made the way a real bin is — parts
//! dropped into a box by a physics engine, seen by a pinhole camera through a
//! sensor model of structured light on metal — rather than by pasting
//! objects into images, because everything downstream (bin localisation,
//! segmentation of touching parts, registration of partial views, the pick
//! choice) depends on realistic piles and realistic depth defects. The crate
//! computes but does not write files: the BOP writer in `zerobp-bop` and the
//! `zerobp synth` command do that.
//!
//! | module | what |
//! |---|---|
//! | [`procedural`] | training parts: brackets, plates, gears, washers, nuts, bolts, pins, bushings, flanges, composites |
//! | [`physics`] | piles by rigid-body simulation (rapier3d), convex pieces or V-HACD |
//! | [`render`] | depth, normals and instance ids by ray casting per-model BVHs |
//! | [`noise`] | the structured-light sensor model and an intensity image |
//! | [`scene`] | one image with BOP ground truth |

pub mod noise;
pub mod physics;
pub mod procedural;
pub mod render;
pub mod scene;
