//! # zerobp-calibration: where the camera is and how it projects
//!
//! The key decision: calibration results are plain, validated values
//! ([`Intrinsics`], and `base_from_camera` from hand-eye calibration) that
//! the rest of the system receives at construction; nothing downstream
//! re-reads a vendor file. The intrinsics type itself lives in `zerobp-core`
//! (every pure stage projects with it) and is re-exported here, where the
//! vendor formats (BOP `cam_K`, OpenCV yml) and hand-eye
//! calibration converge on it. Like `zerobp-core`, this crate does no IO:
//! callers hand it text or numbers, and the binary reads the files.
//!
//! | module | what |
//! |---|---|
//! | [`intrinsics`] | OpenCV yml camera files → [`Intrinsics`] (ROBI's: `zerobp_bop::robi`) |
//! | [`handeye`] | AX = XB for eye-to-hand and eye-in-hand: Park–Martin + Levenberg–Marquardt, residuals, degeneracy |
//! | [`files`] | `pairs.json` in, `base_from_camera.toml` out and read back (the one reader of hand-eye files; mm at the boundary) |

pub mod files;
pub mod handeye;
pub mod intrinsics;

pub use zerobp_core::geometry::camera::{Intrinsics, IntrinsicsError};
