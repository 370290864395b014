//! Registration of a scene instance to a CAD model: FPFH descriptors, PAC
//! (the registration seam, the shared steps, the handcrafted backend), the
//! KPConv voxel pyramid of the learned backend, and ICP.

pub mod fpfh;
pub mod icp;
pub mod pac;
pub mod pyramid;
