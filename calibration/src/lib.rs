//! # zerobp-calibration: where the camera is and how it projects
//!
//! The key decision: calibration results are plain, validated values
//! ([`Intrinsics`], and with issue [pick] `base_from_camera` from hand-eye
//! calibration) that the rest of the system receives at construction;
//! nothing downstream re-reads a vendor file. The intrinsics type itself
//! lives in `zerobp-core` (every pure stage projects with it) and is
//! re-exported here, where the vendor formats (BOP `cam_K`, ROBI and OpenCV
//! yml) and hand-eye calibration converge on it. Like `zerobp-core`, this
//! crate does no IO: callers hand it text or numbers.

pub use zerobp_core::camera::{Intrinsics, IntrinsicsError};
