//! # zerobp-core: the pure algorithms of zero-shot bin picking
//!
//! The one design decision of this crate: **it does no IO of any kind** — no
//! files, sockets, threads, clocks or environment. Everything here is a
//! function of its arguments, so every stage of a picking cycle (clouds,
//! meshes, symmetry, registration, verification) can be tested alone, replayed
//! byte for byte from a recorded frame, and built for a bare aarch64 target
//! where CI proves that nothing in it reaches for the operating system.
//! Adapters that touch the world (mesh files, the model store, cameras, the
//! PLC, ONNX Runtime) live in other crates and hand plain data in.
//!
//! Conventions, everywhere: lengths in metres and angles in radians;
//! transforms named `a_from_b` ([`transform::Rigid3`]); `model_*` for the CAD
//! side, `scene_*` for the camera side; degenerate geometry is an `Err`,
//! never a NaN; randomness only through a caller-supplied seed.
//!
//! The modules read like the data flow of a cycle:
//!
//! | module | what |
//! |---|---|
//! | [`geometry`] | [`transform`](geometry::transform) rigid transforms and the BOP mm boundary, [`camera`](geometry::camera) pinhole intrinsics, [`spatial`](geometry::spatial) k-nearest and radius search, [`cloud`](geometry::cloud) voxel subsampling, PCA normals, farthest-point sampling, [`wsvd`](geometry::wsvd) weighted Kabsch/SVD, [`plane`](geometry::plane) plane fit and seeded RANSAC, [`mesh`](geometry::mesh) validated triangle meshes, diameter, surface sampling, [`symmetry`](geometry::symmetry) discrete and continuous rotational symmetries |
//! | [`frame`] | [`depth`](frame::depth) depth frames, organised back-projection, image normals → [`bin`](frame::bin) bin localisation: floor, inner rectangle, ROI → [`segment`](frame::segment) zero-shot instance segmentation → [`verify`](frame::verify) pose verification against depth, duplicate suppression |
//! | [`registration`] | [`pac`](registration::pac) PAC: the registration seam, the shared steps, superpoints, position-aware refinement, hypotheses, ICP starts; [`fpfh`](registration::fpfh) the handcrafted descriptors; [`pyramid`](registration::pyramid) KPConv voxel pyramid with padded neighbour lists (the learned backend); [`icp`](registration::icp) point-to-plane ICP with robust kernels |
//! | [`grasp`] | the best pickable grasp of a cycle, or NoPick with the hurdles counted |
//! | [`metrics`] | evaluation: ADD / ADD-S, BOP greedy matching, recall and pick precision |
//! | [`rng`] | the seeded generator every random choice goes through |

#![deny(clippy::disallowed_methods, clippy::disallowed_types)]

pub mod frame;
pub mod geometry;
pub mod grasp;
pub mod metrics;
pub mod registration;
pub mod rng;
