pub mod cloud;
pub mod icp;
pub mod mesh;
pub mod rng;
pub mod spatial;
pub mod transform;
pub mod wsvd;
