//! The stages of one depth frame around registration: the validated frame,
//! the bin, the segments, and the verification of a pose against the depth.

pub mod bin;
pub mod depth;
pub mod segment;
pub mod verify;
