//! Geometry: rigid transforms, the pinhole camera, nearest-neighbour search,
//! point clouds, weighted SVD, planes, validated meshes, their
//! symmetries and near-symmetric twins — what every later stage is built from.

pub mod camera;
pub mod cloud;
pub mod mesh;
pub mod plane;
pub mod rounding;
pub mod spatial;
pub mod symmetry;
pub mod transform;
pub mod twins;
pub mod wsvd;
