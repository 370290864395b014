//! # zerobp-pipeline: the pose method of one frame
//!
//! Depth frame + prepared part + parameters in; verified pose candidates and
//! the chosen pick (or a NoPick reason) out. This is the method itself —
//! bin, segmentation, the two registration passes through one backend seam,
//! near-symmetric twins, verification, duplicate suppression, grasp choice
//! — shared by `zerobp estimate`, the daemon, the benchmarks and the tests.
//!
//! The key decision: **no files, environment or clock.** Everything that
//! touches the world (mesh files, the model store, the camera, ONNX Runtime
//! sessions, timing) stays with the caller and is handed in as plain data;
//! the only threads are scoped ones that end before a call returns, and a
//! cancelled cycle is stopped cooperatively through a `should_stop` poll.
//! Clippy enforces it (`pipeline/clippy.toml`, denied here), and the crate
//! is built for aarch64 like `zerobp-core`.
//!
//! | module | what |
//! |---|---|
//! | [`params`] | every tunable, documented, with defaults; TOML-overridable |
//! | [`part`] | a part ready for registration; the backend chosen once at load |
//! | [`frame`] | bin localisation and segmentation of one frame |
//! | [`passes`] | the two registration passes, near-symmetric twins, verification, the search around a failed pose |
//! | [`pick`] | one frame to one pick: candidates → grasp in the base frame, or NoPick |
//! | [`first`] | the pick-first cycle: segments by pickability, stop at the rank bound |
//! | [`recall`] | reuse across cycles: the last cycle's poses, re-verified on the new depth |
//! | [`judge`] | the simulator's judge of a pick against the true parts (closed loop) |

#![deny(clippy::disallowed_methods, clippy::disallowed_types)]

pub mod first;
pub mod frame;
pub mod judge;
pub mod params;
pub mod part;
pub mod passes;
pub mod pick;
pub mod recall;
#[cfg(test)]
mod testkit;

pub use frame::{BoundarySource, min_segment_pixels, segment_frame};
pub use params::PipelineParams;
pub use part::{Backend, PartError, PartModel, PickSettings, PickablePart, PreparedPart};
pub use passes::{Candidate, Registered, register_segments};
pub use pick::{CycleFrame, FramePick, NoPick, Stage, pick_in_frame};
pub use recall::Recall;
